"""Flying a scenario: the per-tick monitor, the built-in and the external autopilot."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl.config import ConfigError
from mavsitl.engine.faults import FaultSpec
from mavsitl.scenario.checks import ActionRecord, RunEnd, RunResult
from mavsitl.scenario.spec import ActionSpec, Scenario

# The autopilot's STATUSTEXT for MISSION_ITEM_REACHED; two items can be reached in one tick (a
# takeoff and the DO_CHANGE_SPEED after it), which Status.mission_reached alone would merge.
REACHED_RE = re.compile(r"^Mission item (\d+) reached$")
_SAME_REACH_S = 0.1

# Running ---------------------------------------------------------------------------------------------


def _trigger_text(a: ActionSpec) -> str:
    if a.at_s is not None:
        return f"at {a.at_s:g} s"
    ev = f"item_reached {a.item}" if a.on == "item_reached" else a.on
    return f"on {ev}" + (f" + {a.delay_s:g} s" if a.delay_s else "")


def _fire(ap: Any, a: ActionSpec) -> Any:
    """The action's command; its answer as (accepted, reason), or a Pending an external autopilot
    answers later."""
    from mavsitl.autopilot.params import ParamError

    if a.do == "arm":
        r = ap.arm()
    elif a.do == "disarm":
        r = ap.disarm()
    elif a.do == "terminate":
        # Flight termination (PX4's kill switch): motors off wherever the vehicle is.
        r = ap.disarm(force=True)
    elif a.do == "takeoff":
        r = ap.takeoff(a.alt_m)
    elif a.do == "start_mission":
        r = ap.start_mission()
    elif a.do == "set_mode":
        r = ap.set_mode(a.mode)
    elif a.do == "land":
        r = ap.land()
    elif a.do == "rtl":
        r = ap.return_to_launch()
    elif a.do == "hold":
        r = ap.hold()
    elif a.do == "change_speed":
        r = ap.change_speed(a.speed_m_s)
    else:
        try:
            r = ap.params.set(a.param, a.value)
        except ParamError as exc:
            return False, str(exc)
        return r if hasattr(r, "resolve") else (True, "")
    return r if hasattr(r, "resolve") else (bool(r[0]), str(r[1]))


class _Monitor:
    """The per-tick hook: scenario events, actions, crash and end detection."""

    def __init__(self, scn: Scenario, sim: Any, ap: Any, faults: Sequence[dict] = ()) -> None:
        from pymavlink.dialects.v20 import common as mav

        self.scn = scn
        self.engine = sim
        self.faults: list[dict] = list(faults)
        triggers = scn.fault_triggers or (None,) * len(scn.spec.faults)
        self._event_faults = [(k, spec, trig) for k, (spec, trig)
                              in enumerate(zip(scn.spec.faults, triggers, strict=True)) if trig is not None]
        self._event_gusts = list(scn.event_gusts)
        self.gusts: list[dict] = []  # the event gusts as they started
        self.end = scn.spec.end
        self.every = int(round(250.0 / scn.spec.log_rate_hz))
        self.actions = [ActionRecord(i, a.do, _trigger_text(a), a.expect)
                        for i, a in enumerate(scn.spec.actions)]
        for rec, a in zip(self.actions, scn.spec.actions, strict=True):
            if a.at_s is not None:
                rec.due_s = a.at_s
        self.events: list[dict] = []
        self.milestones: dict[str, float] = {}
        self.items: dict[int, float] = {}
        self.reached_times: dict[int, list[float]] = {}
        self.finished_s: float | None = None
        self.crash_s: float | None = None
        self.ap = ap  # the built-in Autopilot, or an external one's telemetry view (_RemoteAutopilot)
        self._armed, self._landed, self._mode = ap.armed, ap.landed, ap.mode
        self._mstate = ap.mission_state
        self._reached = ap.mission_reached
        self._terminal = frozenset({mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_NAV_LAND})

    def _mark(self, name: str, t_s: float) -> None:
        if name in self.milestones:
            return
        self.milestones[name] = t_s
        for rec, a in zip(self.actions, self.scn.spec.actions, strict=True):
            if rec.due_s is None and a.on == name:
                rec.due_s = t_s + a.delay_s
        self._start_faults(name, None, t_s)

    def _start_faults(self, event: str, item: int | None, t_s: float) -> None:
        """Inject the faults waiting on this event (each once), starting ``delay_s`` after it."""
        waiting = []
        for k, spec, trig in self._event_faults:
            if trig.on == event and trig.item == item:
                start = dataclasses.replace(spec, start_s=t_s + trig.delay_s)
                self.engine.inject_fault(start)
                on = f"item_reached {item}" if item is not None else event
                self.faults.append(_fault_record(k, start, f"on {on}" + (
                    f" + {trig.delay_s:g} s" if trig.delay_s else "")))
            else:
                waiting.append((k, spec, trig))
        self._event_faults = waiting
        gusts = []
        for gust, trig in self._event_gusts:
            if trig.on == event and trig.item == item:
                start = dataclasses.replace(gust, start_s=t_s + trig.delay_s)
                self.engine.add_gust(start)
                self.gusts.append({"start_s": start.start_s, "duration_s": start.duration_s,
                                   "peak_m_s": start.peak_m_s, "from_deg": start.from_deg})
            else:
                gusts.append((gust, trig))
        self._event_gusts = gusts

    def _item(self, seq: int, t_s: float) -> None:
        times = self.reached_times.setdefault(seq, [])
        # One reach comes by up to three ways (MISSION_ITEM_REACHED, its STATUSTEXT, the status) within
        # a tick; a DO_JUMP loop comes back seconds later.
        if not times or t_s - times[-1] > _SAME_REACH_S:
            times.append(t_s)
        if seq in self.items:
            return
        self.items[seq] = t_s
        self.milestones.setdefault(f"item_reached {seq}", t_s)
        for rec, a in zip(self.actions, self.scn.spec.actions, strict=True):
            if rec.due_s is None and a.on == "item_reached" and a.item == seq:
                rec.due_s = t_s + a.delay_s
        self._start_faults("item_reached", seq, t_s)

    def _end_holds(self, sim: Any) -> bool:
        if self.end == "duration" or self.end not in self.milestones:
            return False
        if self.end == "disarmed":
            # Disarmed in the air (terminate) is not the end: the fall and its touchdown are.
            return not self.ap.armed and sim.vehicle.on_ground
        return True

    def __call__(self, sim: Any) -> None:
        t_s = sim.t_us * 1e-6
        # An action can cause an event at once (arm → armed): observe again after firing, so the
        # actions waiting on it are due at this tick, as `delay_s` after the event says.
        self._observe(sim, t_s)
        self._resolve(t_s)
        while self._fire_due(self.ap, t_s):
            self._observe(sim, t_s)
        if self.crash_s is None and sim.vehicle.crashed:
            self.crash_s = t_s
        if self.finished_s is None and self._end_holds(sim):
            self.finished_s = t_s
        if (self.crash_s is not None or self.finished_s is not None) and sim.ticks % self.every == 0:
            sim.stop()

    def _fire_due(self, ap: Any, t_s: float) -> bool:
        fired = False
        for rec, a in zip(self.actions, self.scn.spec.actions, strict=True):
            if rec.fired_s is None and rec.due_s is not None and t_s >= rec.due_s - 1e-9:
                rec.fired_s = t_s
                answer = _fire(ap, a)
                if hasattr(answer, "resolve"):
                    rec.pending = answer
                else:
                    rec.accepted, rec.reason = answer
                fired = True
        return fired

    def _resolve(self, t_s: float) -> None:
        """The answers of an external autopilot that arrived since the last block."""
        for rec in self.actions:
            p = rec.pending
            if p is not None and p.accepted is not None:
                rec.accepted, rec.reason, rec.pending = p.accepted, p.reason, None

    def _observe(self, sim: Any, t_s: float) -> None:
        from mavsitl.autopilot.autopilot import MissionState
        from mavsitl.autopilot.modes import FlightMode

        ap = self.ap
        for seq, t_us in ap.pop_reached() if hasattr(ap, "pop_reached") else ():
            self._item(seq, t_us * 1e-6)
        for ev in ap.pop_events():
            self.events.append({"t_s": ev.t_us * 1e-6, "severity": int(ev.severity), "text": ev.text})
            m = REACHED_RE.match(ev.text)
            if m:
                self._item(int(m.group(1)), ev.t_us * 1e-6)
        if ap.mission_reached != self._reached and ap.mission_reached >= 0:
            self._item(int(ap.mission_reached), t_s)
        self._reached = ap.mission_reached
        if "prearm_ok" not in self.milestones and not ap.armed and ap.prearm_check()[0]:
            self._mark("prearm_ok", t_s)
        if ap.armed and not self._armed:
            self._mark("armed", t_s)
        if self._armed and not ap.armed:
            self._mark("disarmed", t_s)
        if self._landed and not ap.landed:
            self._mark("airborne", t_s)
        if not self._landed and ap.landed:
            self._mark("landed", t_s)
            cur = ap.mission_current
            if ("mission_started" in self.milestones and 0 <= cur < len(ap.mission)
                    and ap.mission[cur].command in self._terminal):
                self._item(cur, t_s)
        if self._mode == FlightMode.AUTO_TAKEOFF and ap.mode == FlightMode.AUTO_LOITER and ap.armed:
            self._mark("takeoff_complete", t_s)
        if ap.mission_state != self._mstate:
            if ap.mission_state == MissionState.ACTIVE:
                self._mark("mission_started", t_s)
            elif ap.mission_state == MissionState.COMPLETE:
                self._mark("mission_complete", t_s)
        self._armed, self._landed, self._mode, self._mstate = ap.armed, ap.landed, ap.mode, ap.mission_state


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ExternalAutopilot:
    """How `mavsitl mission --autopilot px4` reaches an external autopilot (PX4 SITL, `mavsitl
    autopilot --hil`): its HIL link, its ground-station link, and optionally the command that starts it."""

    hil_uri: str = "tcpin:127.0.0.1:4560"  # base URI; + instance, as PX4's -i N
    instance: int = 0
    gcs_bind: tuple[str, int] | None = None  # where its telemetry comes; default 127.0.0.1:14540 + N
    command: str | None = None  # started once the HIL port is open, ended with the run
    connect_timeout_s: float = 60.0  # wall seconds for the autopilot to connect (HIL and telemetry)
    lockstep_timeout_s: float = 5.0

    @property
    def gcs_address(self) -> tuple[str, int]:
        return self.gcs_bind if self.gcs_bind is not None else ("127.0.0.1", 14540 + self.instance)


# Checks that read the built-in autopilot's own state: an external one's estimate and setpoints are not
# in the truth log.
_BUILTIN_ONLY_CHECKS = ("estimator_position_rms_m", "max_tracking_error_m")


def check_external(scn: Scenario) -> None:
    """ConfigError if the scenario asks what only the built-in autopilot can give."""
    bad = sorted({c.check for c in scn.checks if c.check in _BUILTIN_ONLY_CHECKS})
    if bad:
        raise ConfigError(f"{scn.path}: check {', '.join(bad)} needs the built-in autopilot's estimate or "
                          "setpoints; an external autopilot's are not in the truth log")
    if scn.spec.truth:
        raise ConfigError(f"{scn.path}: truth = true flies the built-in autopilot on ground truth; "
                          "an external autopilot takes HIL_STATE_QUATERNION on its own terms")
    if scn.geofence is not None or scn.rally:
        key = "fence_file" if scn.spec.fence_file is not None else "mission_file's geoFence / rallyPoints"
        raise ConfigError(f"{scn.path}: {key}: the fence and rally points are given to the built-in "
                          "autopilot only (mavsitl uploads an external autopilot's mission, not its fence)")


class _RemoteAutopilot:
    """An external autopilot as its telemetry shows it, with the command surface of the built-in
    :class:`~mavsitl.autopilot.autopilot.Autopilot` that the scenario's actions use; its commands
    return a :class:`~mavsitl.link.gcs_client.Pending` answered while the simulation goes on."""

    def __init__(self, client: Any, scn: Scenario) -> None:
        self.client = client
        self.mission = list(scn.mission)
        self._home_alt_msl_m = scn.home.alt_msl_m
        self._events_seen = 0
        self._reached_seen = 0
        self.params = self  # params.set(name, value), as the built-in's ParameterStore

    @property
    def armed(self) -> bool:
        return self.client.armed

    @property
    def landed(self) -> bool:
        from pymavlink.dialects.v20 import common as mav

        # Until EXTENDED_SYS_STATE says otherwise the vehicle is where it powered up: on the ground.
        return self.client.landed_state in (mav.MAV_LANDED_STATE_ON_GROUND, mav.MAV_LANDED_STATE_UNDEFINED)

    @property
    def mode(self) -> Any:
        from mavsitl.autopilot.modes import FlightMode
        from mavsitl.link.gcs import px4_mode_name

        name = px4_mode_name(self.client.custom_mode)
        try:
            return FlightMode.from_name(name) if name else None
        except ValueError:
            return None

    @property
    def mission_current(self) -> int:
        return self.client.mission_current

    @property
    def mission_reached(self) -> int:
        return self.client.reached[-1][0] if self.client.reached else -1

    @property
    def mission_state(self) -> Any:
        from mavsitl.autopilot.autopilot import MissionState
        from mavsitl.autopilot.modes import FlightMode

        said = self.client.mission_state
        if said in MissionState._value2member_map_:
            return MissionState(said)
        if not self.mission:
            return MissionState.NO_MISSION
        last = len(self.mission) - 1
        if any(seq == last for seq, _ in self.client.reached):
            return MissionState.COMPLETE
        if self.armed and self.mode == FlightMode.AUTO_MISSION:
            return MissionState.ACTIVE
        return MissionState.NOT_STARTED

    def pop_events(self) -> list:
        new = self.client.events[self._events_seen:]
        self._events_seen += len(new)
        return new

    def pop_reached(self) -> list:
        new = self.client.reached[self._reached_seen:]
        self._reached_seen += len(new)
        return new

    def prearm_check(self) -> tuple[bool, str]:
        return self.client.prearm_ok, "" if self.client.prearm_ok else "the autopilot's pre-arm checks fail"

    def _cmd(self, what: str, command: int, *params: float) -> Any:
        return self.client.command(what, command, *params)

    def arm(self, force: bool = False) -> Any:
        from mavsitl.link.gcs_client import FORCE_MAGIC, mav

        return self._cmd("arm", mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_MAGIC if force else 0)

    def disarm(self, force: bool = False) -> Any:
        from mavsitl.link.gcs_client import FORCE_MAGIC, mav

        return self._cmd("disarm", mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_MAGIC if force else 0)

    def takeoff(self, alt_m: float | None = None) -> Any:
        from mavsitl.link.gcs_client import mav

        # param7 is AMSL; NaN lets the autopilot use its own takeoff altitude (MIS_TAKEOFF_ALT).
        alt = math.nan if alt_m is None else self._home_alt_msl_m + alt_m
        return self._cmd("takeoff", mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)

    def start_mission(self) -> Any:
        from mavsitl.link.gcs_client import mav

        return self._cmd("start_mission", mav.MAV_CMD_MISSION_START, 0, 0)

    def set_mode(self, name: str) -> Any:
        from mavsitl.autopilot.modes import FlightMode
        from mavsitl.link.gcs_client import mav

        try:
            m = FlightMode.from_name(name)
        except ValueError as exc:
            return False, str(exc)
        return self._cmd(f"set_mode {m.px4_name}", mav.MAV_CMD_DO_SET_MODE,
                         mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, m.main_mode, m.sub_mode)

    def land(self) -> Any:
        from mavsitl.link.gcs_client import mav

        return self._cmd("land", mav.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    def return_to_launch(self) -> Any:
        from mavsitl.link.gcs_client import mav

        return self._cmd("rtl", mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def hold(self) -> Any:
        return self.set_mode("AUTO.LOITER")

    def change_speed(self, speed_m_s: float) -> Any:
        from mavsitl.link.gcs_client import mav

        return self._cmd("change_speed", mav.MAV_CMD_DO_CHANGE_SPEED, 1, speed_m_s, -1)

    def set(self, name: str, value: float) -> Any:
        return self.client.set_param(name, value)


def _start_autopilot(command: str, log_path: Path) -> Any:
    """The autopilot's process, its output in ``log_path``; its own session, so that ending it ends
    whatever it started too (a shell script's children, PX4's)."""
    import shlex
    import subprocess

    try:
        argv = shlex.split(command)
    except ValueError as exc:
        raise ConfigError(f"--autopilot-cmd {command!r}: {exc}") from None
    if not argv:
        raise ConfigError("--autopilot-cmd: empty command")
    out = open(log_path, "wb")  # noqa: SIM115 — closed by _stop_autopilot
    try:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    except OSError as exc:
        out.close()
        raise ConfigError(f"--autopilot-cmd {command!r}: cannot start it: {exc.strerror or exc}") from None
    proc._mavsitl_log = out  # type: ignore[attr-defined]
    return proc


def _stop_autopilot(proc: Any, timeout_s: float = 5.0) -> None:
    """SIGTERM to the autopilot's process group (it is ours: started in its own session), then SIGKILL."""
    import signal
    import subprocess

    try:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout_s)
    finally:
        proc._mavsitl_log.close()


def _tail(path: Path, n: int = 5) -> str:
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def _attach_log(scn: Scenario, engine: Any, log: str | Path | None, system_id: int = 1) -> Any:
    """A log streaming from the engine while it flies (rows and raw sensor samples, as ``mavsitl run
    --log``), or None; the handle's ``finish`` adds the outcome and the checks after the run."""
    if log is None:
        return None
    from mavsitl.engine.runlog import attach_log_writer
    from mavsitl.scenario.results import _log_metadata

    meta, _ = _log_metadata(scn, None, ())
    # Only the scenario over the run's own metadata: the file's seed is not necessarily the run's.
    try:
        return attach_log_writer(engine, log, {"scenario": meta["scenario"]},
                                 airframe_file=meta["airframe_file"], system_id=system_id)
    except ValueError as exc:
        raise ConfigError(f"--log: {exc}") from None


def _with_log(result: RunResult, handle: Any) -> RunResult:
    if handle is None:
        return result
    handle.detach()  # open past the engine: the checks are judged after the run
    return dataclasses.replace(result, log_handle=handle)


def _run_external(scn: Scenario, seed: int, pace: float | None, ext: ExternalAutopilot,
                  stop: Any = None, log: str | Path | None = None) -> RunResult:
    """The scenario against an external autopilot: the engine with the HIL backend, a ground station on
    the autopilot's MAVLink link for the mission, the parameters and the actions, every check from the
    truth log."""
    import tempfile
    import threading

    from mavsitl.engine.core import BLOCK_US
    from mavsitl.engine.hil_server import HilOptions, build_server
    from mavsitl.link.gcs import mission_item_to_wire
    from mavsitl.link.gcs_client import GcsClient
    from mavsitl.link.transport import TransportError, UriError
    from mavsitl.physics.model import DivergenceError

    check_external(scn)
    try:
        opts = HilOptions(hil_uri=ext.hil_uri, instance=ext.instance, speed=pace, seed=seed,
                          airframe=scn.airframe.name, lockstep_timeout_s=ext.lockstep_timeout_s,
                          status_interval_s=0, home=scn.home, level=scn.level)
        _ = opts.link_uri
    except (UriError, ValueError) as exc:
        raise ConfigError(f"--hil: {exc}") from None
    server = build_server(opts, airframe=scn.airframe, sensor_config=scn.sensors,
                          log_rate_hz=scn.spec.log_rate_hz, keep_log=True, wind_config=scn.spec.wind,
                          battery_spec=scn.battery)
    try:
        fault_records = _inject_faults(scn, server.engine)
    except ConfigError:
        server.close()
        raise
    try:
        server.open()
    except (UriError, TransportError) as exc:
        server.close()
        raise ConfigError(str(exc)) from None
    engine = server.engine
    try:
        client = GcsClient(ext.gcs_address, target_system=opts.system_id)
    except OSError as exc:
        server.close()
        raise ConfigError(str(exc)) from None
    try:
        log_handle = _attach_log(scn, engine, log, opts.system_id)
    except ConfigError:
        client.close()
        server.close()
        raise
    ap = _RemoteAutopilot(client, scn)
    mon = _Monitor(scn, engine, ap, fault_records)
    stop = stop or threading.Event()
    problem: list[str] = []
    setup: list[Any] = []
    phase = ["connect"]

    def hook(e: Any) -> None:
        client.service(e.t_us)
        if phase[0] == "fly":
            mon(e)
        elif phase[0] == "connect" and client.connected:
            setup.extend(client.set_param(n, v) for n, v in scn.param_overrides)
            if scn.mission:
                setup.append(client.upload_mission([mission_item_to_wire(it) for it in scn.mission]))
            phase[0] = "setup"
        if phase[0] == "setup" and all(p.accepted is not None for p in setup):
            refused = [f"{p.what}: {p.reason}" for p in setup if not p.accepted]
            if refused:
                problem.append("the autopilot refused the set-up: " + "; ".join(refused))
                e.stop()
            else:
                phase[0] = "fly"

    engine.on_step.append(hook)
    done = threading.Event()
    log_dir = ap_log = proc = None
    counters = server.backend.counters

    def watchdog() -> None:
        deadline = time.monotonic() + ext.connect_timeout_s
        progress, since = None, time.monotonic()
        while not done.wait(0.1):
            if proc is not None and proc.poll() is not None:
                problem.append(f"the autopilot exited with code {proc.returncode}"
                               + (f" ({_tail(ap_log)})" if _tail(ap_log) else ""))
                stop.set()
                return
            now = time.monotonic()
            if phase[0] == "connect":
                if now > deadline:
                    what = ("HIL link" if not server.transport.connected else
                            f"telemetry on UDP {ext.gcs_address[0]}:{ext.gcs_address[1]}")
                    problem.append(f"no autopilot within {ext.connect_timeout_s:g} s "
                                   f"(waiting for its {what})")
                    stop.set()
                    return
                continue
            # Connected: blocks must keep being answered (a lost link or a hung autopilot would hold
            # the run, and the CI job, for ever).
            mark = (counters.answered, counters.free_run_blocks, server.transport.connected)
            if mark != progress:
                progress, since = mark, now
            elif now - since > ext.connect_timeout_s:
                problem.append(f"the autopilot stopped answering at t = {engine.t_s:.3f} s (no block "
                               f"answered for {ext.connect_timeout_s:g} s; HIL link "
                               f"{'up' if server.transport.connected else 'lost'})")
                stop.set()
                return

    guard = threading.Thread(target=watchdog, name="mavsitl-autopilot-watchdog", daemon=True)
    period_us = BLOCK_US * mon.every
    limit_us = -(-int(round(scn.spec.duration_s * 1e6)) // period_us) * period_us
    failure = ""
    try:
        log_dir = tempfile.mkdtemp(prefix="mavsitl-autopilot-")
        ap_log = Path(log_dir) / "autopilot.log"
        proc = _start_autopilot(ext.command, ap_log) if ext.command is not None else None
        guard.start()
        wall0 = time.perf_counter()
        try:
            how = engine.run(until_us=limit_us, stop_event=stop, speed=pace)
        except DivergenceError as exc:
            how, failure = None, str(exc)
        wall = time.perf_counter() - wall0
        done.set()
        guard.join(2.0)
        if problem:
            return _with_log(_result(scn, engine, mon, RunEnd.AUTOPILOT_FAILED, problem[0], wall, seed, pace),
                             log_handle)
        return _with_log(_result(scn, engine, mon, how, failure, wall, seed, pace), log_handle)
    finally:
        done.set()
        if proc is not None:
            _stop_autopilot(proc)
        client.close()
        server.close()
        if ap_log is not None:
            ap_log.unlink(missing_ok=True)
        if log_dir is not None:
            os.rmdir(log_dir)


def _result(scn: Scenario, sim: Any, mon: _Monitor, how: Any, failure: str, wall: float, seed: int,
            pace: float | None) -> RunResult:
    """The run record of an engine run (either backend); ``how`` None: diverged; a RunEnd: that."""
    from mavsitl.engine.core import RunOutcome

    if isinstance(how, RunEnd):
        outcome = how
    elif how is RunOutcome.STOPPED and mon.crash_s is None and mon.finished_s is None:
        outcome, failure = RunEnd.STOPPED, f"at t = {sim.t_s:.3f} s"
    elif how is None:
        outcome = RunEnd.DIVERGED
    elif mon.crash_s is not None:
        outcome, failure = RunEnd.CRASHED, f"at t = {mon.crash_s:.3f} s"
    elif scn.spec.end == "duration" or mon.finished_s is not None:
        outcome = RunEnd.COMPLETED
    else:
        outcome, failure = RunEnd.TIME_LIMIT, f"duration_s = {scn.spec.duration_s:g} s"
    touchdowns = tuple({"t_s": e.t_us * 1e-6, "speed_m_s": float(e.speed_m_s), "crashed": bool(e.crashed)}
                       for e in sim.vehicle.events)
    return RunResult(
        outcome=outcome,
        failure=failure,
        t_end_s=sim.t_s,
        finished_s=None if outcome is not RunEnd.COMPLETED else (
            sim.t_s if scn.spec.end == "duration" else mon.finished_s),
        wall_s=wall,
        seed=seed,
        speed=pace,
        physics_steps=sim.physics_steps,
        log=sim.log,
        actions=tuple(mon.actions),
        events=tuple(mon.events),
        milestones=dict(mon.milestones),
        items_reached=dict(mon.items),
        items_reached_all={k: tuple(v) for k, v in mon.reached_times.items()},
        touchdowns=touchdowns,
        faults=tuple(sorted(mon.faults, key=lambda f: f["start_s"])),
        gusts=tuple(mon.gusts),
    )


def _fault_record(k: int, spec: FaultSpec, trigger: str) -> dict:
    return {"index": k, "unit": spec.unit, "kind": spec.kind, "instance": spec.instance,
            "start_s": spec.start_s, "duration_s": spec.duration_s, "trigger": trigger}


def _inject_faults(scn: Scenario, engine: Any) -> list[dict]:
    """Inject the faults that start at a time; check the ones that start on an event against this
    engine now (a battery fault on a run without a battery), so that a bad one fails before the flight,
    not in it. Returns the records of the injected ones."""
    from mavsitl.engine.faults import Faults

    probe = Faults(engine, np.random.default_rng(0))  # validates, changes nothing of the engine
    records = []
    triggers = scn.fault_triggers or (None,) * len(scn.spec.faults)
    for k, (spec, trig) in enumerate(zip(scn.spec.faults, triggers, strict=True)):
        try:
            if trig is None:
                engine.inject_fault(spec)
                records.append(_fault_record(k, spec, f"at {spec.start_s:g} s"))
            else:
                probe.inject(spec)
        except ValueError as exc:
            raise ConfigError(f"{scn.path}: faults[{k}]: {exc}") from None
    return records


def run_scenario(
    scn: Scenario, *, seed: int | None = None, speed: float | None | str = "scenario",
    external: ExternalAutopilot | None = None, stop: Any = None, log: str | Path | None = None,
) -> RunResult:
    """Fly the scenario; ``seed`` and ``speed`` (None = as fast as possible) override the file's;
    ``external`` flies it against an external autopilot (also what ``autopilot = "px4"`` in the file
    means, with the default ports). ``stop`` (a threading.Event) ends the run early, as the time
    limit does. ``log`` streams the run's log to that file (.npz, .csv, .mcap, .tlog) while it flies;
    ``RunResult.log_handle.finish(**end)`` closes it with the outcome (else the engine closes it)."""
    from mavsitl.engine.simulator import BLOCK_US, Simulator
    from mavsitl.physics.model import DivergenceError

    seed = scn.spec.seed if seed is None else int(seed)
    pace = scn.speed if speed == "scenario" else speed
    if external is None and scn.spec.autopilot == "px4":
        external = ExternalAutopilot()
    if external is not None:
        return _run_external(scn, seed, pace, external, stop=stop, log=log)
    from mavsitl.physics.battery import Battery, spec_for_airframe

    af = scn.airframe
    battery = Battery(scn.battery or spec_for_airframe(af))
    sim = Simulator.from_options(airframe=af, level=scn.level, seed=seed, sensors=scn.sensors,
                                 params=scn.params, home=scn.home, truth=scn.spec.truth,
                                 log_rate_hz=scn.spec.log_rate_hz, battery=battery, wind=scn.spec.wind,
                                 autopilot_airframe=scn.nominal_airframe)
    with sim:
        fault_records = _inject_faults(scn, sim)
        ap = sim.autopilot
        if scn.mission:
            ok, reason = ap.load_mission(list(scn.mission))[:2]
            if not ok:
                raise ConfigError(f"{scn.path}: the autopilot rejected the mission: {reason}")
        if scn.geofence is not None or scn.rally:
            ap.set_geofence(scn.geofence, scn.rally)
        mon = _Monitor(scn, sim, ap, fault_records)
        sim.on_step.append(mon)
        log_handle = _attach_log(scn, sim, log)
        # The limit on a logged tick, so the last row is the state at the limit.
        period_us = BLOCK_US * mon.every
        limit_us = -(-int(round(scn.spec.duration_s * 1e6)) // period_us) * period_us
        failure = ""
        wall0 = time.perf_counter()
        try:
            how = sim.run(until_us=limit_us, speed=pace, stop_event=stop)
        except DivergenceError as exc:
            how, failure = None, str(exc)
        wall = time.perf_counter() - wall0
        return _with_log(_result(scn, sim, mon, how, failure, wall, seed, pace), log_handle)


