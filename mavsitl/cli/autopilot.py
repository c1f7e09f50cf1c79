"""`mavsitl autopilot --hil URI`: the built-in autopilot as a separate process on the HIL link, as PX4.

Wire protocol: the autopilot side of :mod:`mavsitl.link.hil` (PX4's simulator MAVLink API).

    receives  HIL_SENSOR (the clock: one per 4 ms block), HIL_GPS, HIL_STATE_QUATERNION (with --truth,
              requested every block by COMMAND_LONG SET_MESSAGE_INTERVAL), HEARTBEAT, COMMAND_ACK
    sends     HEARTBEAT (1 Hz wall, and once at start so a ``udpin`` simulator learns the peer),
              one HIL_ACTUATOR_CONTROLS per HIL_SENSOR with ``time_usec`` of that HIL_SENSOR,
              motors 0..1 in PX4 output order, mode = CUSTOM_MODE_ENABLED | SAFETY_ARMED when armed,
              flags = LOCKSTEP.

Lockstep tick: a HIL_SENSOR(time_usec = t) and the HIL_GPS / HIL_STATE_QUATERNION that follow it in
the same block are one tick: ``Autopilot.update(t, readings)`` (GPS stamped with t; the estimator
applies EKF2_GPS_DELAY itself), then the scripted flight's step, then HIL_ACTUATOR_CONTROLS(t). This
is the in-process Simulator's tick, so the same seed flies the same trajectory both ways (up to
MAVLink's float32, degE7 and mm rounding).

URIs (see :mod:`mavsitl.link.transport`): ``tcp:127.0.0.1:4560`` connects to ``mavsitl run --autopilot
px4`` (its default ``tcpin:127.0.0.1:4560``), as PX4 does; ``udpout:HOST:PORT`` sends to a simulator
listening on ``udpin``; ``udpin:HOST:PORT`` binds for a simulator on ``udpout``. ``--instance N`` is
PX4's ``-i N``: the HIL port + N (the simulator's ``--instance N`` listens there), system id 1 + N on
both links.

Ground stations: the same MAVLink vehicle as ``mavsitl run`` (:mod:`mavsitl.link.gcs`, opened by
:func:`mavsitl.link.gcs.open_link` from the same ``--gcs-udp``, ``--no-gcs``, ``--params-file`` and
``--mission`` options): PX4's two default links (to 127.0.0.1:14550 from 18570 + N, to
127.0.0.1:14540 + N from 14580 + N), the PX4 identity in HEARTBEAT (the HIL link keeps its own
HEARTBEAT, MAV_AUTOPILOT_GENERIC, as before), streams, commands, missions and parameters, so MAVSDK
and QGroundControl fly this process as they fly PX4. The link is serviced once per tick, right after
that tick's HIL_ACTUATOR_CONTROLS (the simulator steps its physics meanwhile), with the tick's
HIL_SENSOR time as its clock: its streams are in simulated time, a command accepted in tick t acts
from tick t + 1, as the in-process simulator's on_step hook does. A simulator that stops sending
HIL_SENSOR stops the link too (no ticks, no telemetry), as PX4 in lockstep stops. What differs from
``mavsitl run``: there is no battery model in this process (no physics), so SYS_STATUS claims no
battery and reports its voltage, current and charge as unknown, BATTERY_STATUS is not sent and there
are no BAT1_* parameters; GPS_RAW_INT is the last HIL_GPS received (NO_FIX before the first).
``--param NAME=VALUE`` sets a start-up value (as PX4's ``param set-default``); a ``--params-file``
loaded over it wins. ``--mission FILE`` is loaded at start, as ``mavsitl run --mission`` loads it (a
ground station downloads it), and it is what ``--fly`` flies.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavsitl.cli import (
    UserError,
    check_gcs_options,
    check_instance,
    check_number,
    check_output_file,
    check_seconds,
    check_seed,
    parse_home,
)
from mavsitl.sensors.samples import SensorReadings

DEFAULT_URI = "tcp:127.0.0.1:4560"


class _Truth:
    """Ground truth decoded from HIL_STATE_QUATERNION into the local NED frame."""

    __slots__ = ("p_ned_m", "v_ned_m_s", "a_ned_m_s2", "q_nb_wxyz", "w_frd_rad_s")

    def __init__(self, sample, frame) -> None:
        self.p_ned_m = np.array(frame.to_ned(sample.lat_deg, sample.lon_deg, sample.alt_msl_m))
        self.v_ned_m_s = np.asarray(sample.v_ned_m_s, dtype=float)
        self.a_ned_m_s2 = np.asarray(sample.a_ned_m_s2, dtype=float)
        q = np.asarray(sample.q_nb_wxyz, dtype=float)
        self.q_nb_wxyz = q / np.linalg.norm(q)
        self.w_frd_rad_s = np.asarray(sample.w_frd_rad_s, dtype=float)


def add_autopilot_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--hil",
        default=DEFAULT_URI,
        metavar="URI",
        help=f"HIL link to the simulator (default {DEFAULT_URI}: connect as PX4 does; "
        "udpout:HOST:PORT to a simulator on udpin; udpin:HOST:PORT for one on udpout)",
    )
    parser.add_argument(
        "--airframe",
        default="iris",
        metavar="NAME|FILE",
        help="the airframe the simulator flies (default iris, as `mavsitl run --autopilot px4`)",
    )
    parser.add_argument(
        "--level",
        default=None,
        choices=("base", "simple", "full"),
        help="model level of the simulated vehicle (default: the airframe's)",
    )
    parser.add_argument(
        "--truth",
        action="store_true",
        help="fly on the simulator's ground truth (HIL_STATE_QUATERNION) instead of the estimator",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="accepted for symmetry with `mavsitl run`; the autopilot draws no random numbers",
    )
    parser.add_argument(
        "--home",
        default=None,
        metavar="LAT,LON,ALT",
        help="origin of the local frame: where the simulator starts the vehicle "
        "(default: mavsitl's home, PX4's Zurich SITL home)",
    )
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set an autopilot parameter (PX4 name), repeatable",
    )
    parser.add_argument(
        "--instance",
        type=int,
        default=0,
        metavar="N",
        help="vehicle instance, as PX4's -i N: the --hil port + N, the ground-station ports + N, "
        "system id 1 + N",
    )
    parser.add_argument(
        "--fly",
        action="store_true",
        help="scripted flight: arm when the pre-arm checks pass, take off to --takeoff-alt, "
        "hold --hold seconds, fly the --mission loaded at start (default: a 50 m square, then RTL), "
        "exit after the landing disarms",
    )
    parser.add_argument(
        "--takeoff-alt", type=float, default=10.0, metavar="M", help="scripted takeoff altitude"
    )
    parser.add_argument("--hold", type=float, default=30.0, metavar="S", help="scripted hold after takeoff")
    parser.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="exit with an error after S wall seconds without HIL_SENSOR (default 10)",
    )
    parser.add_argument(
        "--max-time",
        type=float,
        default=None,
        metavar="S",
        help="exit after S simulated seconds (default: never; with --fly: when done)",
    )
    parser.add_argument(
        "--report",
        default=None,
        metavar="FILE",
        help="write a JSON summary (ticks, last time, script state) at exit",
    )
    from mavsitl.link import gcs

    # The ground-station options of `mavsitl run` (--gcs-udp, --no-gcs, --params-file, --mission),
    # with the same meaning here.
    gcs.add_arguments(parser)


def _parse_params(pairs: list[str]) -> dict[str, float]:
    out = {}
    for p in pairs:
        name, sep, value = p.partition("=")
        if not sep:
            raise ValueError(f"--param: expected NAME=VALUE, got {p!r}")
        try:
            out[name.strip()] = float(value) if any(c in value for c in ".eE") else int(value)
        except ValueError:
            raise ValueError(f"--param {name}: expected a number, got {value!r}") from None
    return out


class _EventTap:
    """The autopilot as the GCS link sees it: every attribute is the autopilot's, but the events the
    link takes (for STATUSTEXT) are also kept for ``--report``, which used to pop them itself."""

    def __init__(self, autopilot, keep: bool) -> None:
        self._ap = autopilot
        self._keep = keep
        self.kept: list = []

    def __getattr__(self, name: str):
        return getattr(self._ap, name)

    def pop_events(self) -> list:
        out = self._ap.pop_events()
        if self._keep:
            self.kept.extend(out)
        return out


def main_autopilot(args: argparse.Namespace) -> int:
    """Run until the link times out, --max-time, SIGTERM, or (with --fly) the scripted flight is done."""
    from mavsitl.autopilot.autopilot import Autopilot
    from mavsitl.autopilot.params import ParamError, ParameterStore, default_params
    from mavsitl.autopilot.script import FlightPlan, FlightScript, square_mission
    from mavsitl.cli import stop_on_sigterm
    from mavsitl.config import ConfigError
    from mavsitl.geodesy import LocalFrame
    from mavsitl.link import gcs, hil
    from mavsitl.link.transport import TransportError, UriError, open_transport, parse_uri
    from mavsitl.physics.airframe import load_airframe

    def fail(msg: str) -> int:
        print(f"mavsitl autopilot: error: {msg}", file=sys.stderr)
        return 2

    instance = int(args.instance)
    try:
        # Every option before anything opens: a bad one is one line, never a traceback mid-flight.
        check_instance(instance)
        check_seed(args.seed)
        check_seconds(args.timeout, "--timeout")
        check_seconds(args.max_time, "--max-time")
        check_seconds(args.hold, "--hold", zero=True)
        check_number(args.takeoff_alt, "--takeoff-alt", "an altitude > 0 m", lambda v: v > 0)
        check_output_file(args.report, "--report")
        check_gcs_options(args)
        home = parse_home(args.home)
        overrides = _parse_params(args.param)
        # PX4's -i N: the simulator port + N (as `mavsitl run --instance N` listens on it).
        uri = parse_uri(args.hil).with_port_offset(instance)
        if not 0 <= uri.port <= 65535:
            return fail(f"--hil port {uri.port} (base + instance {instance}): expected 0-65535")
        gcs_opts = gcs.options_from_args(args)
    except (ValueError, UserError) as exc:  # UriError and ConfigError are ValueErrors
        return fail(str(exc))
    try:
        af = load_airframe(args.airframe)
    except ConfigError as exc:
        return fail(str(exc))
    level = args.level or af.model
    store = ParameterStore(default_params(af, level))
    try:
        store.set_many(overrides)
    except ParamError as exc:
        return fail(str(exc))
    ap = Autopilot(af, store.values, home, level)
    vehicle = _EventTap(ap, keep=bool(args.report))
    last_gps: list = [None]  # the last HIL_GPS, for GPS_RAW_INT
    try:
        link = gcs.open_link(vehicle, gcs_opts, n_rotors=af.n_rotors, origin=home, gps=lambda: last_gps[0])
    except OSError as exc:  # its text names the link and the port; the errno number adds nothing
        return fail(f"ground-station link: {exc.strerror or exc}")
    except ConfigError as exc:  # the parameter file or the mission file
        return fail(str(exc))
    script = None
    if args.fly:
        mission = tuple(ap.mission) if args.mission else square_mission(home, alt_rel_m=args.takeoff_alt)
        script = FlightScript(FlightPlan(takeoff_alt_m=args.takeoff_alt, hold_s=args.hold, mission=mission))
    try:
        tr = open_transport(uri)
    except (UriError, TransportError) as exc:
        link.close()
        return fail(str(exc))
    frame = LocalFrame(home)
    codec = hil.HilCodec(gcs_opts.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1)
    heartbeat = mavlink.MAVLink_heartbeat_message(
        hil.mav_type_for_rotors(af.n_rotors),
        mavlink.MAV_AUTOPILOT_GENERIC,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        0,
        mavlink.MAV_STATE_STANDBY,
        3,
    )
    print(_startup_block(args, af, level, uri, gcs_opts.sysid, link), flush=True)
    ticks = 0
    last_t = -1
    truth = None
    max_us = None if args.max_time is None else int(args.max_time * 1e6)
    pending: list = []  # [t_us, imu, mag, baro, gps]
    late_gps = None
    exit_code = 0
    reason = ""
    stop = [False]

    def send_hb() -> None:
        tr.send(codec.pack(heartbeat))

    def finish_tick() -> None:
        nonlocal ticks, last_t
        t, imu, mag, baro, gps = pending
        pending.clear()
        u = ap.update(t, SensorReadings(imu, mag, baro, gps), truth if args.truth else None)
        if script is not None:
            before = script.state
            script.step(ap)
            if script.state == "mission" and before != "mission":
                # The script loaded its mission into the autopilot: a ground station downloads that one.
                link.missions.set_items([gcs.mission_item_to_wire(it) for it in script.plan.mission])
        tr.send(
            codec.pack(
                hil.to_mavlink_hil_actuator_controls(
                    t, u, ap.armed, mode=mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                )
            )
        )
        # After the actuators went out, so the simulator steps its physics while the link is serviced.
        link.service(t)
        vehicle.pop_events()  # what the link did not take (--no-gcs): kept for --report, never piled up
        ticks += 1
        last_t = t

    try:
        with stop_on_sigterm(lambda: stop.__setitem__(0, True)):
            send_hb()
            if args.truth:
                tr.send(codec.pack(hil.to_mavlink_set_message_interval(hil.MSG_HIL_STATE_QUATERNION, 4000)))
            last_rx = time.monotonic()
            next_hb = last_rx + 1.0
            while True:
                if stop[0]:
                    reason = "stopped by SIGTERM"
                    break
                data = tr.recv(0.05)
                now = time.monotonic()
                if now >= next_hb:
                    send_hb()
                    next_hb = now + 1.0
                if not data:
                    if now - last_rx > args.timeout:
                        reason = f"no HIL_SENSOR for {args.timeout:g} s (last time_usec {last_t})"
                        exit_code = 1
                        break
                    continue
                for msg in codec.feed(data, datagram=tr.is_datagram):
                    mid = msg._header.msgId
                    if mid == hil.MSG_HIL_SENSOR:
                        if pending:
                            finish_tick()
                        d = hil.from_mavlink_hil_sensor(msg)
                        pending[:] = [d.time_usec, d.imu, d.mag, d.baro, late_gps]
                        late_gps = None
                        last_rx = now
                    elif mid == hil.MSG_HIL_GPS:
                        g = hil.from_mavlink_hil_gps(msg, t_us=pending[0] if pending else max(last_t, 0))
                        last_gps[0] = g
                        if pending:
                            pending[4] = g
                        else:
                            # A stream transport split the block after HIL_SENSOR: the fix joins
                            # the next tick.
                            late_gps = g
                    elif mid == hil.MSG_HIL_STATE_QUATERNION:
                        truth = _Truth(hil.from_mavlink_hil_state_quaternion(msg), frame)
                if pending:
                    finish_tick()
                if script is not None and script.done:
                    reason = f"scripted flight {script.state}" + (
                        f": {script.failure}" if script.failure else ""
                    )
                    exit_code = 0 if script.state == "done" else 1
                    break
                if max_us is not None and last_t >= max_us:
                    reason = "--max-time reached"
                    break
    except KeyboardInterrupt:
        reason = "interrupted"
        exit_code = 130
    finally:
        tr.close()
        link.close()
    if args.report:
        import json

        Path(args.report).write_text(
            json.dumps(
                {
                    "ticks": ticks,
                    "last_time_usec": last_t,
                    "reason": reason,
                    "script_state": script.state if script else None,
                    "script_failure": script.failure if script else "",
                    "armed": ap.armed,
                    "mode": ap.mode.px4_name,
                    "reached": [[s, t, d] for s, t, d in ap.reached_log],
                    "events": [[e.t_us, e.severity, e.text] for e in vehicle.kept],
                    "system_id": gcs_opts.sysid,
                    "gcs_links": link.counters(),
                }
            )
        )
    print(f"mavsitl autopilot: {reason}; {ticks} ticks, t = {max(last_t, 0) * 1e-6:.3f} s", file=sys.stderr)
    return exit_code


def _startup_block(args: argparse.Namespace, af, level: str, uri, sysid: int, link) -> str:
    """Where the simulator and the ground stations connect (stdout, once, before the first tick)."""
    lines = [
        f"mavsitl autopilot: airframe '{af.name}' ({af.n_rotors} rotors, model {level}) on "
        f"{'ground truth' if args.truth else 'its estimator'}, instance {args.instance}, system id {sysid}"
        + (", scripted flight (--fly)" if args.fly else ""),
        f"  HIL: {uri} (MAVLink 2, lockstep on HIL_SENSOR)",
    ]
    if link.local_addresses:
        lines.extend("  " + x for x in link.startup_lines())
    else:
        lines.append("  ground-station links: none (--no-gcs)")
    return "\n".join(lines)
