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
listening on ``udpin``; ``udpin:HOST:PORT`` binds for a simulator on ``udpout``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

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
        "--fly",
        action="store_true",
        help="scripted flight: arm when the pre-arm checks pass, take off to --takeoff-alt, "
        "hold --hold seconds, fly --mission (default: a 50 m square, then RTL), exit "
        "after the landing disarms",
    )
    parser.add_argument(
        "--takeoff-alt", type=float, default=10.0, metavar="M", help="scripted takeoff altitude"
    )
    parser.add_argument("--hold", type=float, default=30.0, metavar="S", help="scripted hold after takeoff")
    parser.add_argument(
        "--mission", default=None, metavar="FILE", help="mission for --fly: a QGC .plan or WPL 110 file"
    )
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


def _parse_home(text: str | None):
    from mavsitl.geodesy import Home

    if text is None:
        return Home()
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--home: expected LAT,LON,ALT in degrees and metres, got {text!r}") from None
    return Home(lat, lon, alt)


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


def main_autopilot(args: argparse.Namespace) -> int:
    """Run until the link times out, --max-time, or (with --fly) the scripted flight is done."""
    from mavsitl.autopilot.autopilot import Autopilot
    from mavsitl.autopilot.params import ParamError, ParameterStore, default_params
    from mavsitl.autopilot.script import FlightPlan, FlightScript, square_mission
    from mavsitl.geodesy import LocalFrame
    from mavsitl.link import hil
    from mavsitl.link.transport import TransportError, UriError, open_transport
    from mavsitl.mission import MissionError, load_mission_file
    from mavsitl.physics.airframe import load_airframe

    def fail(msg: str) -> int:
        print(f"mavsitl autopilot: error: {msg}", file=sys.stderr)
        return 2

    try:
        home = _parse_home(args.home)
        overrides = _parse_params(args.param)
    except ValueError as exc:
        return fail(str(exc))
    af = load_airframe(args.airframe)
    level = args.level or af.model
    store = ParameterStore(default_params(af, level))
    try:
        for name, value in overrides.items():
            store.set(name, value)
    except ParamError as exc:
        return fail(str(exc))
    ap = Autopilot(af, store.values, home, level)
    script = None
    if args.fly:
        try:
            mission = (
                tuple(load_mission_file(args.mission))
                if args.mission
                else square_mission(home, alt_rel_m=args.takeoff_alt)
            )
        except MissionError as exc:
            return fail(str(exc))
        script = FlightScript(FlightPlan(takeoff_alt_m=args.takeoff_alt, hold_s=args.hold, mission=mission))
    try:
        tr = open_transport(args.hil)
    except (UriError, TransportError) as exc:
        return fail(str(exc))
    frame = LocalFrame(home)
    codec = hil.HilCodec(1, mavlink.MAV_COMP_ID_AUTOPILOT1)
    heartbeat = mavlink.MAVLink_heartbeat_message(
        hil.mav_type_for_rotors(af.n_rotors),
        mavlink.MAV_AUTOPILOT_GENERIC,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        0,
        mavlink.MAV_STATE_STANDBY,
        3,
    )
    ticks = 0
    last_t = -1
    events: list = []
    truth = None
    max_us = None if args.max_time is None else int(args.max_time * 1e6)
    pending: list = []  # [t_us, imu, mag, baro, gps]
    late_gps = None
    exit_code = 0
    reason = ""

    def send_hb() -> None:
        tr.send(codec.pack(heartbeat))

    def finish_tick() -> None:
        nonlocal ticks, last_t
        t, imu, mag, baro, gps = pending
        pending.clear()
        u = ap.update(t, SensorReadings(imu, mag, baro, gps), truth if args.truth else None)
        if script is not None:
            script.step(ap)
        if ap.events and args.report:
            events.extend(ap.pop_events())
        tr.send(
            codec.pack(
                hil.to_mavlink_hil_actuator_controls(
                    t, u, ap.armed, mode=mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                )
            )
        )
        ticks += 1
        last_t = t

    try:
        send_hb()
        if args.truth:
            tr.send(codec.pack(hil.to_mavlink_set_message_interval(hil.MSG_HIL_STATE_QUATERNION, 4000)))
        last_rx = time.monotonic()
        next_hb = last_rx + 1.0
        while True:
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
                    if pending:
                        pending[4] = g
                    else:
                        # A stream transport split the block after HIL_SENSOR: the fix joins the next tick.
                        late_gps = g
                elif mid == hil.MSG_HIL_STATE_QUATERNION:
                    truth = _Truth(hil.from_mavlink_hil_state_quaternion(msg), frame)
            if pending:
                finish_tick()
            if script is not None and script.done:
                reason = f"scripted flight {script.state}" + (f": {script.failure}" if script.failure else "")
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
                    "events": [[e.t_us, e.severity, e.text] for e in events],
                }
            )
        )
    print(f"mavsitl autopilot: {reason}; {ticks} ticks, t = {max(last_t, 0) * 1e-6:.3f} s", file=sys.stderr)
    return exit_code
