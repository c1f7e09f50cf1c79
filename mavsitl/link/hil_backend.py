"""Any autopilot over the PX4 simulator MAVLink API (PX4 SITL, `mavsitl autopilot --hil`) as an engine
backend.

System state:  the link (transport, codec, peer generation), lockstep on or off, the HIL_SENSOR times
               sent and not yet answered, the motor commands ``u`` and the armed flag last received,
               counters.
System input:  HIL_ACTUATOR_CONTROLS (u ∈ [0, 1] in PX4 output order, ``mode & 128`` armed,
               ``flags & 1`` lockstep), HEARTBEAT, COMMAND_LONG SET_MESSAGE_INTERVAL, from the transport.
System output: per block HIL_SENSOR (mag and baro flagged when new), HIL_GPS when new,
               HIL_STATE_QUATERNION at the requested interval, HEARTBEAT at 1 Hz simulated.
Parameters:    :class:`HilOptions`.

Clock, as PX4's simulator interface means it:
- Link opens → HIL_SENSOR streams at once, free-running at the run's speed (real time for ``max``, so
  PX4's boot, which runs on wall time, sees a sane clock).
- An actuator message with the lockstep flag → lockstep: from then on each block's HIL_SENSOR waits
  for its answer, the HIL_ACTUATOR_CONTROLS whose ``time_usec`` is that block's; answers to older
  HIL_SENSORs (sent while free-running, or a second answer to the same one) are applied in order as
  they arrive but never count as the new block's answer, so an autopilot that answers twice cannot
  build up latency. An autopilot whose ``time_usec`` is on its own clock (not one of ours) is answered
  by any message.
- Actuator messages without the flag → free-run at the pace, applying the newest message each block.
- A lockstep wait longer than ``lockstep_timeout_s`` is logged with the HIL_SENSOR time it waits to
  be answered. If answers kept coming in that time, none stamped with the awaited time, the autopilot is
  taken to run on its own clock (any message answers from then on). Over TCP the next HIL_SENSOR then
  goes out anyway (one lost answer would otherwise hold both sides for ever; a paused PX4 sees one
  block per timeout and resumes; a dead one closes the socket). Over UDP, where a dead peer is silent,
  the link falls back to free-running so a restarted one can boot.
- Peer lost (TCP) → the engine holds the vehicle as it was, motors off, until a new connection starts
  a new free-run. PX4 itself never reconnects: restart PX4 after restarting mavsitl.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from mavsitl.clock import Pacer
from mavsitl.link import hil
from mavsitl.link.transport import Transport, open_transport, parse_uri

log = logging.getLogger("mavsitl.hil")

DEFAULT_TCP_URI = "tcpin:127.0.0.1:4560"
BLOCK_US = hil.HIL_SENSOR_PERIOD_US
SPIN_WAIT_S = 5e-4  # --speed max: busy-poll this long for the actuator answer before blocking
WAIT_SLICE_S = 0.05  # the longest a single wait may take before the engine checks its stop flag
MAX_UNANSWERED = 256


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class HilOptions:
    hil_uri: str = DEFAULT_TCP_URI  # base URI; its port is shifted by ``instance``
    instance: int = 0  # PX4's -i N: port + N, system id 1 + N
    speed: float | None = 1.0  # simulated s per wall s; None = as fast as the autopilot answers
    seed: int = 0
    airframe: str = "iris"
    lockstep_timeout_s: float = 5.0
    truth_interval_us: int = 5000  # HIL_STATE_QUATERNION default interval (0 = off) until asked
    status_interval_s: float = 10.0  # wall s between status lines (0 = only at exit)
    heartbeat_interval_us: int = 1_000_000
    duration_s: float | None = None  # simulated s, None = until stopped
    utc_epoch_us: int | None = None  # UNIX µs of simulated t = 0 for HIL_GPS; None = wall clock at start
    physics_dt_us: int = 1000
    home: Any = None  # geodesy.Home; None = PX4's default home
    sensors_file: str | None = None  # applied over the airframe file's [sensors] table
    level: str | None = None  # model level; None = the airframe's

    def __post_init__(self) -> None:
        parse_uri(self.hil_uri)
        if not 0 <= self.instance <= 253:  # system id 255 is the ground stations' own
            raise ValueError(
                f"instance: expected an integer from 0 to 253 (system id 1 + N), got {self.instance}")
        if self.speed is not None and not self.speed > 0:
            raise ValueError(f"speed: expected a number > 0 or None (max), got {self.speed}")
        if not self.lockstep_timeout_s > 0:
            raise ValueError(f"lockstep_timeout_s: expected a number > 0, got {self.lockstep_timeout_s}")
        if self.truth_interval_us < 0:
            raise ValueError(f"truth_interval_us: expected >= 0 (0 = off), got {self.truth_interval_us}")
        if BLOCK_US % self.physics_dt_us:
            raise ValueError(f"physics_dt_us: expected a divisor of {BLOCK_US}, got {self.physics_dt_us}")

    @property
    def link_uri(self):
        u = parse_uri(self.hil_uri).with_port_offset(self.instance)
        if not 0 <= u.port <= 65535:
            raise ValueError(f"--hil port {u.port} (base + instance {self.instance}): expected 0-65535")
        return u

    @property
    def system_id(self) -> int:
        return 1 + self.instance


@dataclasses.dataclass(slots=True)
class HilCounters:
    blocks: int = 0
    sensor_sent: int = 0
    mag_flagged: int = 0
    baro_flagged: int = 0
    gps_sent: int = 0
    truth_sent: int = 0
    heartbeats_sent: int = 0
    actuators_received: int = 0
    actuator_time_mismatch: int = 0  # lockstep answers on the autopilot's own clock, not ours
    stale_answers: int = 0  # answers to an older HIL_SENSOR than the one awaited (applied, not counted as it)
    answered: int = 0  # lockstep blocks whose own answer came
    heartbeats_received: int = 0
    commands_received: int = 0
    bad_commands: int = 0
    other_messages: int = 0
    lockstep_timeouts: int = 0
    bad_input: int = 0  # input that failed to decode or to be handled (dropped, logged once per kind)
    free_run_blocks: int = 0
    lockstep_blocks: int = 0


def _zero_imu(t_us: int):
    from mavsitl.sensors.samples import ImuSample

    return ImuSample(t_us, np.zeros(3), np.zeros(3))


class HilBackend:
    """The simulator side of the HIL link, driven by the engine one block at a time."""

    name = "px4"
    mode_name = "EXTERNAL"
    mission_item = None

    def __init__(
        self,
        options: HilOptions,
        *,
        n_motors: int,
        home: Any,
        transport: Transport | None = None,
        status: Callable[[str], None] | None = None,
    ) -> None:
        from mavsitl.geodesy import LocalFrame

        self.options = options
        self.home = home
        self._frame = LocalFrame(home)
        self._status = status
        self._transport = transport
        self.codec = hil.HilCodec(options.system_id, 51)  # 51: a free component id, as jMAVSim
        self.counters = HilCounters()
        self.control_counters = hil.ControlCounters()
        self.n_motors = n_motors
        self.u = np.zeros(n_motors)
        self.armed = False
        self.lockstep = False
        self._pending: collections.deque = collections.deque()  # actuator messages not yet applied
        self._unanswered: collections.deque = collections.deque(maxlen=MAX_UNANSWERED)
        self._recent_answers: collections.deque = collections.deque(maxlen=8)  # for repeated answers
        self._own_clock = False  # the autopilot stamps its own times: any message answers
        self._generation = -1
        self._truth_interval_us = options.truth_interval_us
        self._next_truth_us = 0
        self._next_heartbeat_us = 0
        self._last_sensor_t_us = -1
        self._utc_epoch_us = options.utc_epoch_us
        self.free_pacer = Pacer(options.speed if options.speed is not None else 1.0)
        self._imu = None
        self._heartbeat = hil.to_mavlink_heartbeat(hil.mav_type_for_rotors(n_motors))
        self._wall_start: float | None = None
        self._sim_start_us: int | None = None
        self._last_status_wall = 0.0
        self._last_status_sim_us = 0
        self._t_us = 0
        self._engine: Any = None
        self.bad_input = hil.BadInputLog(log)

    # Lifecycle ----------------------------------------------------------------------------------------

    @property
    def transport(self) -> Transport:
        if self._transport is None:
            self._transport = open_transport(self.options.link_uri,
                                             peer_timeout_s=self.options.lockstep_timeout_s)
        return self._transport

    def open(self) -> HilBackend:
        """Open the transport now (raises UriError/TransportError) rather than at the first block."""
        _ = self.transport
        return self

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()

    # Engine interface ---------------------------------------------------------------------------------

    def ready(self, engine: Any) -> bool:
        tr = self.transport
        self._engine = engine
        self._t_us = engine.t_us
        if self._wall_start is None:
            self._wall_start = self._last_status_wall = time.perf_counter()
            self._sim_start_us = self._last_status_sim_us = engine.t_us
        if self._utc_epoch_us is None:
            self._utc_epoch_us = int(time.time() * 1e6) - engine.t_us
        if not tr.connected:
            self._on_peer_lost()
            self._process(tr.recv(WAIT_SLICE_S), tr)
            return False
        if tr.generation != self._generation:
            self._on_new_peer(tr.generation, engine.t_us)
        return True

    def exchange(self, engine: Any, readings: Any) -> np.ndarray:
        tr = self.transport
        t = engine.t_us
        self._t_us = t
        imu = readings.imu if readings.imu is not None else self._imu
        if imu is None:
            imu = _zero_imu(t)
        self._imu = imu
        c = self.counters
        c.blocks += 1
        out = self._messages(engine, t, imu, readings.mag, readings.baro, readings.gps)
        pacer = engine.pacer
        if self.lockstep:
            c.lockstep_blocks += 1
        else:
            c.free_run_blocks += 1
            if pacer is None:  # max speed, free-running: real time, as the autopilot's boot needs
                pacer = self.free_pacer
                pacer.wait_until(t)
        tr.send(out)
        if pacer is not None:
            pacer.record(t)
        self._last_sensor_t_us = t
        self._unanswered.append(t)
        c.sensor_sent += 1
        if self.lockstep:
            self._await_answer(engine, tr, t)
        else:
            self._drain(engine, tr)
        self._report()
        return self.u

    def log_values(self) -> tuple:
        nan3 = np.full(3, math.nan)
        return (nan3, nan3, np.full(4, math.nan), nan3, nan3, math.nan, 0, 0)

    # The link -----------------------------------------------------------------------------------------

    def _on_new_peer(self, generation: int, t_us: int) -> None:
        self._generation = generation
        self.codec.reset()
        self._pending.clear()
        self._unanswered.clear()
        self._recent_answers.clear()
        self._own_clock = False
        self.lockstep = False
        self.free_pacer.reanchor(t_us)
        self._next_heartbeat_us = t_us

    def _on_peer_lost(self) -> None:
        if self.lockstep or self.armed or self.u.any():
            self.lockstep = False
            self.armed = False
            self.u[:] = 0.0
            if self._engine is not None:
                self._engine.u[:] = 0.0
                self._engine.vehicle.set_motor_commands(self._engine.u)

    def _drain(self, engine: Any, tr: Transport) -> None:
        """Free-run: take whatever arrived and apply the newest command; its lockstep flag starts the
        lockstep (the HIL_SENSORs sent since the one it answers are answered first, as stale)."""
        data = tr.recv(0.0)
        while data:
            self._process(data, tr)
            data = tr.recv(0.0)
        pending = self._pending
        if not pending:
            return
        msg = pending[-1]
        pending.clear()
        self._apply(msg)
        t_msg = int(msg.time_usec)
        un = self._unanswered
        if un and un[0] <= t_msg <= un[-1]:
            self._answered(t_msg)  # the HIL_SENSORs after it are still in flight
        else:
            un.clear()  # an autopilot on its own clock: never hold the simulation on our times
        if int(msg.flags) & hil.LOCKSTEP_FLAG:
            self.lockstep = True
            if engine.pacer is not None:
                engine.pacer.reanchor(engine.t_us)
            log.info("lockstep on at t = %.3f s (HIL_ACTUATOR_CONTROLS with the lockstep flag)",
                     engine.t_us * 1e-6)

    def _take(self, t: int) -> bool:
        """Apply the pending messages in order; True once one answers the HIL_SENSOR of time t."""
        pending = self._pending
        while pending:
            msg = pending.popleft()
            kind = self._classify(int(msg.time_usec), t)
            self._apply(msg)
            if kind != "stale":
                if kind == "foreign":
                    self.counters.actuator_time_mismatch += 1
                pending_rest = list(pending)
                pending.clear()
                # What came after the answer in the same read is newer still: apply it, never hold it
                # over as the next block's answer.
                for later in pending_rest:
                    self._apply(later)
                    if self._classify(int(later.time_usec), t) != "answer":
                        self.counters.stale_answers += 1
                return True
            self.counters.stale_answers += 1
        return False

    def _classify(self, t_msg: int, t: int) -> str:
        """'answer' (to t), 'stale' (to an older HIL_SENSOR of ours, or a repeated answer to one) or
        'foreign' (not on our clock: the autopilot stamps its own time, and any message answers)."""
        if t_msg == t:
            return "answer"
        if self._own_clock:
            return "foreign"
        un = self._unanswered
        if un and un[0] <= t_msg < t and (t_msg - un[0]) % BLOCK_US == 0:
            return "stale"
        if t_msg in self._recent_answers:
            return "stale"
        return "foreign"

    def _await_answer(self, engine: Any, tr: Transport, t: int) -> None:
        """Wait for the answer to the HIL_SENSOR of time t (bounded slices; the engine's stop, a lost
        peer or, over UDP, the lockstep timeout end the wait)."""
        if self._take(t):
            self._answered(t)
            return
        if engine.pacer is None:
            # As fast as possible: poll a little before blocking. A blocked thread's wake-up costs
            # ~50 µs on a VM, a large part of the ~100 µs exchange; at a set speed the wait is free.
            spin_end = time.perf_counter() + SPIN_WAIT_S
            while time.perf_counter() < spin_end:
                data = tr.recv(0.0)
                if data:
                    self._process(data, tr)
                    if self._take(t):
                        self._answered(t)
                        return
        t0 = time.monotonic()
        timeout = self.options.lockstep_timeout_s
        next_report = t0 + timeout
        stale_before = self.counters.stale_answers
        while True:
            data = tr.recv(WAIT_SLICE_S)
            if data:
                self._process(data, tr)
                if self._take(t):
                    self._answered(t)
                    return
            if not tr.connected or tr.generation != self._generation or engine.stop_requested():
                return
            now = time.monotonic()
            if now >= next_report:
                self.counters.lockstep_timeouts += 1
                if self.counters.stale_answers > stale_before:
                    # Answers keep coming, none stamped with the awaited time (a clock that lags ours by
                    # whole blocks): the autopilot is on its own clock; from now on any message answers.
                    self._own_clock = True
                    log.warning("lockstep: %d answers in %.1f s, none stamped time_usec=%d: the autopilot "
                                "runs on its own clock; any HIL_ACTUATOR_CONTROLS answers from now on",
                                self.counters.stale_answers - stale_before, now - t0, t)
                    return
                log.warning(
                    "lockstep: no HIL_ACTUATOR_CONTROLS for %.1f s; awaiting the answer to HIL_SENSOR "
                    "time_usec=%d (t = %.3f s) from %s", now - t0, t, t * 1e-6, tr.describe())
                if not tr.is_datagram:
                    # One lost answer would hold both sides for ever (the autopilot waits for the next
                    # HIL_SENSOR): send it. A paused autopilot then sees one block per timeout.
                    log.warning("lockstep: sending the next HIL_SENSOR without the answer")
                    return
                if tr.is_datagram:
                    log.warning("lockstep: UDP peer presumed gone; "
                                "free-running until the next actuator message")
                    tr.drop_peer()
                    self._on_peer_lost()
                    if tr.connected:
                        self._generation = tr.generation
                        self.codec.reset()
                        self.free_pacer.reanchor(t)
                    return

    def _answered(self, t: int) -> None:
        un = self._unanswered
        while un and un[0] <= t:
            un.popleft()
        self._recent_answers.append(t)
        self.counters.answered += 1

    def _process(self, data: bytes, tr: Transport) -> None:
        if not data:
            return
        c = self.counters
        try:
            msgs = self.codec.feed_fast(data, datagram=tr.is_datagram)
        except Exception as exc:  # pymavlink's decoder on input it did not expect: drop these bytes
            self.codec.reset()
            c.bad_input += 1
            self.bad_input.note(f"parse: {type(exc).__name__}",
                                f"HIL link: undecodable input dropped: {type(exc).__name__}: {exc}",
                                exc_info=exc)
            return
        for msg in msgs:
            mid = msg.get_msgId()
            if mid == hil.MSG_HIL_ACTUATOR_CONTROLS:
                self._pending.append(msg)
                c.actuators_received += 1
            elif mid == hil.MSG_HEARTBEAT:
                c.heartbeats_received += 1
            elif mid == hil.MSG_COMMAND_LONG:
                c.commands_received += 1
                try:
                    self._command(msg, tr)
                except Exception as exc:  # nothing an autopilot sends may stop the simulator
                    c.bad_input += 1
                    self.bad_input.note(f"COMMAND_LONG: {type(exc).__name__}",
                                        f"HIL link: error handling COMMAND_LONG {msg.command}: "
                                        f"{type(exc).__name__}: {exc}", exc_info=exc)
            else:
                c.other_messages += 1

    def _command(self, msg: Any, tr: Transport) -> None:
        from pymavlink.dialects.v20 import common as m2

        p1, p2 = float(msg.param1), float(msg.param2)
        if msg.command == m2.MAV_CMD_SET_MESSAGE_INTERVAL and not (math.isfinite(p1) and math.isfinite(p2)):
            self.counters.bad_commands += 1
            result = m2.MAV_RESULT_DENIED  # an interval that is not a number cannot be honoured
            self.bad_input.note("SET_MESSAGE_INTERVAL: not a number",
                                f"HIL link: SET_MESSAGE_INTERVAL({p1}, {p2}) refused: not a number")
        elif msg.command == m2.MAV_CMD_SET_MESSAGE_INTERVAL and round(p1) == hil.MSG_HIL_STATE_QUATERNION:
            # param1 rounded as PX4's receiver does; an interval below 1 µs is 1 µs (as often as
            # possible), not 0 ("off" would need -1).
            if p2 < 0:
                self._truth_interval_us = 0
            elif p2 == 0:
                self._truth_interval_us = self.options.truth_interval_us
            else:
                self._truth_interval_us = max(1, int(min(p2, 3.6e9)))
            self._next_truth_us = self._t_us
            log.info("HIL_STATE_QUATERNION interval set to %d µs", self._truth_interval_us)
            result = m2.MAV_RESULT_ACCEPTED
        else:
            result = m2.MAV_RESULT_UNSUPPORTED
        tr.send(self.codec.pack(hil.to_mavlink_command_ack(msg.command, result)))

    def _apply(self, msg: Any) -> None:
        self.armed = bool(msg.mode & hil.ARMED_FLAG)
        if self.armed:
            hil.sanitize_motor_controls(msg.controls, self.n_motors, self.u, self.control_counters)
        else:
            self.u[:] = 0.0

    def _messages(self, engine: Any, t: int, imu: Any, mag: Any, baro: Any, gps: Any) -> bytes:
        c = self.counters
        codec = self.codec
        # The codec's own encoders: pymavlink's bytes (tests/test_hil_codec_fast.py) without its
        # message objects, most of the per-block cost of the exchange.
        out = codec.pack_hil_sensor(t, imu, mag, baro)
        if mag is not None:
            c.mag_flagged += 1
        if baro is not None:
            c.baro_flagged += 1
        if gps is not None:
            out += codec.pack_hil_gps(self._utc_epoch_us + gps.t_us, gps)
            c.gps_sent += 1
        if self._truth_interval_us and t >= self._next_truth_us:
            out += codec.pack_hil_state_quaternion(self._truth(engine.vehicle))
            c.truth_sent += 1
            self._next_truth_us += self._truth_interval_us
            if self._next_truth_us <= t:
                self._next_truth_us = t + self._truth_interval_us
        if t >= self._next_heartbeat_us:
            out += codec.pack_heartbeat(self._heartbeat)
            c.heartbeats_sent += 1
            self._next_heartbeat_us = t + self.options.heartbeat_interval_us
        return out

    def _truth(self, v: Any) -> hil.TruthSample:
        p = v.p_ned_m
        lat, lon, alt = self._frame.to_geodetic(float(p[0]), float(p[1]), float(p[2]))
        vel = v.v_ned_m_s
        return hil.TruthSample(
            t_us=v.t_us,
            q_nb_wxyz=v.q_nb_wxyz,
            w_frd_rad_s=v.w_frd_rad_s,
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=alt,
            v_ned_m_s=vel,
            a_ned_m_s2=v.a_ned_m_s2,
            airspeed_m_s=float(np.sqrt(vel @ vel)),
        )

    # Reporting ------------------------------------------------------------------------------------------

    def _report(self) -> None:
        every = self.options.status_interval_s
        if every > 0 and self._status is not None:
            now = time.perf_counter()
            if now - self._last_status_wall >= every:
                self._status(self.status_line(now))

    def snapshot(self) -> dict:
        """All counters as one flat dict (link, stream, controls, clock)."""
        d = dataclasses.asdict(self.counters)
        d.update({f"link_{k}": v for k, v in dataclasses.asdict(self.codec.stream.counters).items()})
        d.update({f"controls_{k}": v for k, v in dataclasses.asdict(self.control_counters).items()})
        if self._transport is not None:
            d.update({f"transport_{k}": v for k, v in dataclasses.asdict(self._transport.counters).items()})
        d["t_us"] = self._t_us
        d["lockstep"] = self.lockstep
        d["armed"] = self.armed
        return d

    def realtime_factor(self) -> float:
        if self._wall_start is None:
            return float("nan")
        wall = time.perf_counter() - self._wall_start
        return (self._t_us - self._sim_start_us) * 1e-6 / wall if wall > 0 else float("nan")

    def status_line(self, now: float | None = None) -> str:
        now = time.perf_counter() if now is None else now
        dwall = now - self._last_status_wall
        dsim = (self._t_us - self._last_status_sim_us) * 1e-6
        self._last_status_wall, self._last_status_sim_us = now, self._t_us
        c, sc, cc = self.counters, self.codec.stream.counters, self.control_counters
        tc = self._transport.counters if self._transport is not None else None
        rtf = dsim / dwall if dwall > 0 else float("nan")
        connected = self._transport is not None and self._transport.connected
        mode = "lockstep" if self.lockstep else ("free-run" if connected else "waiting for autopilot")
        parts = [
            f"t={self._t_us * 1e-6:.3f}s",
            f"rtf={rtf:.2f} (avg {self.realtime_factor():.2f})",
            mode,
            "armed" if self.armed else "disarmed",
            f"sent sensor={c.sensor_sent} gps={c.gps_sent} truth={c.truth_sent} hb={c.heartbeats_sent}",
            f"recv actuator={c.actuators_received} hb={c.heartbeats_received} cmd={c.commands_received}",
            f"link-errors crc={sc.bad_crc} unknown={sc.unknown} truncated={sc.truncated} "
            f"garbage-bytes={sc.garbage_bytes}",
            f"controls nan={cc.non_finite} clamped={cc.clamped}",
            f"lockstep-timeouts={c.lockstep_timeouts}",
        ]
        if tc is not None:
            parts.append(f"connections={tc.connections} refused={tc.refused_peers + tc.foreign_datagrams}")
        pacer = self._engine.pacer if self._engine is not None else None
        if pacer is not None and pacer.realtime:
            parts.append(f"jitter p99={pacer.jitter.percentile_ms(99):.3f}ms")
        return "  ".join(parts)
