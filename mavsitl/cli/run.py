"""`mavsitl run`: the engine with the chosen autopilot backend, and everything attached to it.

One path for every backend: the engine (physics, sensors, clock, battery) runs the built-in autopilot
in process or an external one (PX4 SITL, `mavsitl autopilot --hil`) over the PX4 simulator API; the
log (``--log``) and the Zenoh mirror are attached to the engine, so they work for both; the
ground-station links and the demo mission are the built-in autopilot's (PX4 opens its own). An option
that cannot apply to the chosen backend is refused with one line naming it, never ignored.
Everything binds to 127.0.0.1 unless the user asks for another address.
"""

from __future__ import annotations

import argparse
import gc
import sys
import threading
import time
from typing import Any

from mavsitl.link.hil_backend import DEFAULT_TCP_URI, HilOptions


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("built-in autopilot (--autopilot builtin, the default)")
    g.add_argument("--model", choices=("base", "simple", "full"), default=None,
                   help="model level: full (motor voltages, the presets' default), simple (rotor speeds), "
                        "base (wrench)")
    g.add_argument("--truth", action="store_true", help="fly on ground truth instead of the estimator")
    g.add_argument("--demo", action="store_true",
                   help="arm at start and fly a demo mission (take off to 10 m, a 20 m square, return, land)")
    w = p.add_argument_group("the world (every autopilot; docs/environment.md)")
    w.add_argument("--wind-speed", type=float, default=0.0, metavar="M/S",
                   help="mean wind at 10 m (acts through the airframe's drag)")
    w.add_argument("--wind-from", type=float, default=0.0, metavar="DEG",
                   help="direction the wind blows from, clockwise from north (METAR)")
    w.add_argument("--turbulence", choices=("none", "light", "moderate", "severe", "wind"), default="none",
                   help="Dryden turbulence (MIL-F-8785C): a level, or 'wind' for the mean wind's")
    w.add_argument("--fault", action="append", default=[], metavar="UNIT:KIND[:k=v,...]",
                   help="inject a fault, e.g. motor:off:instance=1,start_s=20 or gps:no_fix:start_s=30 "
                        "(repeatable)")
    from mavsitl.link import gcs

    gcs.add_arguments(p)
    add_hil_arguments(p)


def world_from_args(args: argparse.Namespace) -> tuple[Any, list]:
    """(WindConfig, [FaultSpec]) of the command line; UserError naming the option otherwise."""
    from mavsitl.cli import UserError
    from mavsitl.config import ConfigError
    from mavsitl.engine.faults import parse_fault
    from mavsitl.physics.wind import build_wind

    try:
        wind = build_wind({"speed_m_s": args.wind_speed, "from_deg": args.wind_from,
                           "turbulence": args.turbulence}, file="the command line")
        faults = [parse_fault(text) for text in args.fault]
    except ConfigError as exc:
        msg = str(exc).replace("field 'wind.speed_m_s'", "--wind-speed").replace(
            "field 'wind.from_deg'", "--wind-from")
        raise UserError(msg) from None
    return wind, faults


def _inject(engine: Any, faults: list) -> None:
    from mavsitl.cli import UserError

    for spec in faults:
        try:
            engine.inject_fault(spec)
        except ValueError as exc:
            raise UserError(f"--fault {spec.unit}:{spec.kind}: {exc}") from None


def demo_mission_items(home: Any, side_m: float = 20.0, alt_m: float = 10.0) -> list:
    """Take off, fly a square of side_m at alt_m above home, return and land."""
    from pymavlink.dialects.v20 import common as mav

    from mavsitl.geodesy import LocalFrame
    from mavsitl.mission import MissionItem

    frame = LocalFrame(home)
    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items = [MissionItem(seq=0, frame=rel, command=mav.MAV_CMD_NAV_TAKEOFF, z=alt_m)]
    for n, e in ((side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)):
        lat, lon, _ = frame.to_geodetic(n, e, 0.0)
        # Acceptance 2 m, as examples/square.toml's NAV_ACC_RAD: PX4's 10 m default flies through the
        # 20 m square's corners 4 m inside them.
        items.append(MissionItem(seq=len(items), frame=rel, command=mav.MAV_CMD_NAV_WAYPOINT, param2=2.0,
                                 x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=alt_m))
    items.append(MissionItem.return_to_launch(len(items)))  # MAV_FRAME_MISSION: PX4 takes RTL in no other
    return items


def _demo_mission(sim: Any) -> None:
    """Load the demo mission now; arm and start it as soon as the pre-arm checks pass (as a pilot would)."""
    ap = sim.autopilot
    ok, reason = ap.load_mission(demo_mission_items(sim.home))[:2]
    if not ok:
        print(f"mavsitl: demo mission: {reason}", file=sys.stderr, flush=True)
        return
    started = [False]

    def hook(s: Any) -> None:
        if started[0] or not ap.status.prearm_ok:
            return
        started[0] = True
        for step in (ap.arm, ap.start_mission):
            ok, reason = step()[:2]
            if not ok:
                print(f"mavsitl: demo mission: {reason}", file=sys.stderr, flush=True)
                return
        print(f"mavsitl: demo mission started at t = {s.t_s:.2f} s", flush=True)

    sim.on_step.append(hook)


def _compile_ahead(simulator: Any, options: dict) -> None:
    """Fly a scratch copy of the vehicle through its pre-arm checks, a take-off and 2 s of climb before
    the clock starts, so that numba compiles (first run after an install) or loads from its cache
    (later runs, ~60 ms) every kernel a flight calls: compiled lazily, the estimator's and the
    controllers' kernels stalled a fresh install's first 20 s of `mavsitl run` to 0.91x real time."""
    try:
        scratch = simulator.from_options(**options, log_rate_hz=0)
    except Exception:  # noqa: BLE001 — the real simulator is built next and reports any error itself
        return
    try:
        ap = scratch.autopilot
        scratch.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
        if ap.arm().accepted and ap.takeoff(3.0).accepted:
            scratch.run_for(2.0)
    except Exception:  # noqa: BLE001 — an airframe that cannot take off still runs; only the warm-up is lost
        pass
    finally:
        scratch.close()


# Options that belong to one backend: (attribute, flag, the default that means "not given").
BUILTIN_ONLY = (("truth", "--truth", False), ("demo", "--demo", False), ("gcs_udp", "--gcs-udp", None),
                ("no_gcs", "--no-gcs", False), ("params_file", "--params-file", None),
                ("mission", "--mission", None))
EXTERNAL_ONLY = (("hil", "--hil", None), ("lockstep_timeout", "--lockstep-timeout", None),
                 ("truth_interval", "--truth-interval", None), ("status_interval", "--status-interval", None))


def refuse_inapplicable(args: argparse.Namespace) -> None:
    """One UserError naming every option the chosen backend cannot honour."""
    from mavsitl.cli import UserError

    external = args.autopilot == "px4"
    others = BUILTIN_ONLY if external else EXTERNAL_ONLY
    given = [flag for name, flag, unset in others if getattr(args, name, unset) not in (unset, [])]
    if not given:
        return
    names, verb = ", ".join(given), "applies" if len(given) == 1 else "apply"
    if external:
        raise UserError(f"{names} {verb} to the built-in autopilot only (PX4 opens its own ground-station "
                        "links on UDP 14550 and 14540 + N and keeps its own parameters and missions)")
    raise UserError(f"{names} {verb} to an external autopilot only (--autopilot px4)")


def check_log_path(path: str | None) -> None:
    """Refuse a log the run could not write, before the first block (not after an hour of flight)."""
    if path is None:
        return
    from mavsitl.cli import check_log_output

    check_log_output(path, "--log")


# MAVLink's SET_MESSAGE_INTERVAL carries the interval as an int32 of µs.
TRUTH_INTERVAL_MAX_US = 2**31 - 1


def check_options(args: argparse.Namespace) -> None:
    """The options the common checks of the CLI do not cover, before anything is built: files the run
    reads or writes, the HIL numbers, the mirror's options, the airframe (and whether it can fly)."""
    from mavsitl.cli import (
        UserError,
        check_gcs_options,
        check_number,
        check_seconds,
        check_text_file,
        warn_thrust_to_weight,
    )
    from mavsitl.config import ConfigError
    from mavsitl.link import zenoh_mirror
    from mavsitl.physics.airframe import load_airframe

    check_seconds(args.lockstep_timeout, "--lockstep-timeout")
    check_seconds(args.status_interval, "--status-interval", zero=True)
    check_number(args.truth_interval, "--truth-interval",
                 f"0 (off) to {TRUTH_INTERVAL_MAX_US} µs", lambda v: 0 <= v <= TRUTH_INTERVAL_MAX_US)
    check_text_file(args.sensors, "--sensors")
    check_gcs_options(args)
    try:
        zenoh_mirror.options_from_args(args, args.instance)
    except (ConfigError, ValueError) as exc:
        raise UserError(str(exc)) from None
    world_from_args(args)
    warn_thrust_to_weight(load_airframe(args.airframe), args.airframe, "mavsitl run")


def run(args: argparse.Namespace) -> int:
    """`mavsitl run` for either backend; the exit code (user errors raise UserError)."""
    from mavsitl.cli import UserError

    refuse_inapplicable(args)
    check_log_path(args.log)
    check_options(args)
    if args.autopilot == "px4":
        engine, handle = _build_external(args)
    else:
        engine, handle = _build_builtin(args)
    log_writer = None
    mirror = detach_mirror = None
    try:
        if args.log:
            log_writer = _open_log(args, engine, handle)
        # Opened only now, next to the engine's first tick: a subscriber that connected to a session
        # opened before the build would see the attach instant's sample, off the mirror's time grid.
        mirror = _open_mirror(args, engine)
        if mirror is not None:
            detach_mirror = _attach_mirror(mirror, engine, handle)
        print(handle.startup_block(mirror), flush=True)
        gc.freeze()  # the run's long-lived objects, out of the collector's scans (see cli.main)
        handle.before_run()
        from mavsitl.cli import stop_on_sigterm

        until = None if args.duration is None else engine.t_us + int(round(args.duration * 1e6))
        stop = threading.Event()
        wall0 = time.monotonic()
        progress = None
        if until is not None and args.speed_factor is None:
            from mavsitl.cli.progress import engine_progress

            progress = engine_progress(engine, until, "simulating")
        try:
            with stop_on_sigterm(stop.set):
                engine.run(until_us=until, stop_event=stop, speed=args.speed_factor)
        except KeyboardInterrupt:
            pass
        finally:
            if progress is not None:
                progress()
        wall = max(time.monotonic() - wall0, 1e-9)
        print(handle.summary(wall), flush=True)
        return 0
    except (OSError, ValueError) as exc:
        raise UserError(str(exc)) from None
    finally:
        handle.close()
        if detach_mirror is not None:
            detach_mirror()  # the last blocks' sensor samples reach the mirror's final flush
        if mirror is not None:
            mirror.close()
        if log_writer is not None and not log_writer.closed:
            _end_log(log_writer, engine)
        engine.close()  # closes the log: written whole, also after Ctrl-C or SIGTERM
        if log_writer is not None and log_writer.closed:
            print(f"mavsitl: log written to {args.log} ({log_writer.n} rows)", flush=True)


def _open_log(args: argparse.Namespace, engine: Any, handle: Any) -> Any:
    """The --log writer on the engine (any backend), with the ground-station frames for a .tlog."""
    from mavsitl.cli import UserError
    from mavsitl.engine.recorder import log_format
    from mavsitl.engine.runlog import open_run_log
    from mavsitl.physics.airframe import airframe_path

    link = getattr(handle, "link", None)
    taps = log_format(args.log) == ".tlog" and _gcs_first_link(link) is not None
    try:
        # The vehicle's system id in the tlog's frames, as on its links: 1 + the PX4 instance.
        writer = open_run_log(engine, args.log, airframe_file=airframe_path(args.airframe),
                              vehicle_frames=taps, speed=args.speed_factor,
                              system_id=1 + int(getattr(args, "instance", 0) or 0))
    except ValueError as exc:
        raise UserError(f"--log: {exc}") from None
    if taps:
        _tap_gcs(link, engine, writer)
    return writer


def _gcs_first_link(link: Any) -> Any:
    links = getattr(link, "_links", None)
    return links[0] if links else None


def _tap_gcs(link: Any, engine: Any, writer: Any) -> None:
    """Every datagram the vehicle sends on its first ground-station link (the one QGroundControl
    listens to, UDP 14550) goes to the log too, stamped with the simulated time.

    GcsLink has no public hook for its outgoing frames, so this wraps the one method every send goes
    through (``_Link.send_bytes``: one call per frame, whatever the number of destinations), on this
    instance only; tests/test_log_formats.py checks the frames against a client's. A public hook on
    GcsLink would replace it."""
    ln = _gcs_first_link(link)
    send, add = ln.send_bytes, writer.add_frame

    def send_bytes(buf: bytes, addrs: Any) -> None:
        add(engine.t_us, buf)
        send(buf, addrs)

    ln.send_bytes = send_bytes


def _end_log(writer: Any, engine: Any) -> None:
    """What a log can say only at the end: the touchdowns (crashes among them) and where it stopped."""
    events = getattr(engine.vehicle, "events", ())
    writer.end_metadata(end_t_s=engine.t_s, touchdowns=[
        {"t_s": e.t_us * 1e-6, "speed_m_s": float(e.speed_m_s), "crashed": bool(e.crashed)} for e in events])


def _run_config(args: argparse.Namespace, airframe: Any) -> dict:
    """The run's settings in the mirror's info (mavsitl/<vehicle>/info)."""
    if args.autopilot == "px4":
        return {"autopilot": "external (HIL)", "hil_uri": _arg(args, "hil", DEFAULT_TCP_URI),
                "seed": args.seed, "speed": args.speed_factor, "instance": args.instance}
    return {"autopilot": "builtin", "seed": args.seed, "speed": args.speed,
            "model": args.model or airframe.model, "instance": args.instance, "truth": args.truth}


def _open_mirror(args: argparse.Namespace, engine: Any) -> Any:
    """The Zenoh mirror, or None (--no-zenoh; or --zenoh-optional and Zenoh failed)."""
    from mavsitl.config import ConfigError
    from mavsitl.link import zenoh_mirror

    try:
        zopts = zenoh_mirror.options_from_args(args, args.instance)
    except (ConfigError, ValueError) as exc:
        from mavsitl.cli import UserError

        raise UserError(str(exc)) from None
    if not zopts.enabled:
        return None
    # A mirror the user asked for (a port, a configuration) and cannot have is an error, as a busy HIL
    # or ground-station port is; --zenoh-optional makes it the warning it used to be.
    info = zenoh_mirror.make_info(engine.airframe, _run_config(args, engine.airframe))
    return zenoh_mirror.ZenohMirror.open(zopts, info, home=engine.home,
                                         required=not getattr(args, "zenoh_optional", False))


def _attach_mirror(mirror: Any, engine: Any, handle: Any) -> Any:
    """Feed the mirror from the engine; returns the function that detaches it."""
    from mavsitl.link import zenoh_mirror

    backend = engine.backend
    battery = engine.battery

    def status() -> dict:
        return {
            "armed": bool(backend.armed),
            "mode": str(backend.mode_name),
            "mission_item": backend.mission_item,
            "battery_voltage_V": None if battery is None else float(battery.voltage_V),
            "battery_current_A": None if battery is None else float(battery.current_A),
            "battery_remaining_pct": None if battery is None else float(battery.remaining) * 100.0,
        }

    return zenoh_mirror.attach_simulator(mirror, engine, battery=battery, links=handle.link_counters,
                                         status=status)


class _Builtin:
    """What `mavsitl run` adds to the engine for the built-in autopilot: its ground-station links and
    the demo mission."""

    def __init__(self, args: argparse.Namespace, sim: Any, link: Any) -> None:
        self.args, self.sim, self.link = args, sim, link

    def link_counters(self) -> dict:
        return self.link.counters() if hasattr(self.link, "counters") else {}

    def startup_block(self, mirror: Any) -> str:
        return _startup_block(self.sim, self.link, mirror, self.args)

    def before_run(self) -> None:
        if self.args.demo:
            _demo_mission(self.sim)

    def summary(self, wall: float) -> str:
        sim = self.sim
        return (f"mavsitl: stopped at t = {sim.t_s:.3f} s simulated, {wall:.1f} s wall "
                f"(real-time factor {sim.t_s / wall:.2f}); {sim.physics_steps} physics steps")

    def close(self) -> None:
        self.link.close()


def _build_builtin(args: argparse.Namespace) -> tuple[Any, _Builtin]:
    from mavsitl.cli import UserError
    from mavsitl.engine.faults import ground_station_injector
    from mavsitl.engine.simulator import Simulator
    from mavsitl.link import gcs
    from mavsitl.physics.airframe import airframe_path, load_airframe
    from mavsitl.physics.battery import Battery, spec_for_airframe
    from mavsitl.sensors.config import sensor_config_for_run

    airframe = load_airframe(args.airframe)
    sensors = sensor_config_for_run(airframe_path(args.airframe), args.sensors)
    options = {"airframe": airframe, "level": args.model, "seed": args.seed, "sensors": sensors,
               "truth": args.truth, "home": getattr(args, "home_obj", None)}
    try:
        gcs_opts = gcs.options_from_args(args)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    _compile_ahead(Simulator, options)
    battery = Battery(spec_for_airframe(airframe))
    wind, faults = world_from_args(args)
    sim = Simulator.from_options(**options, log_rate_hz=50.0 if args.log else 0.0, battery=battery, wind=wind)
    try:
        _inject(sim, faults)
    except BaseException:
        sim.close()
        raise
    sim.tick()
    try:
        link = gcs.attach(sim, gcs_opts, inject_failure=ground_station_injector(sim))
    except OSError as exc:
        sim.close()
        raise UserError(f"ground-station link: {exc}") from None
    except BaseException:
        sim.close()
        raise
    return sim, _Builtin(args, sim, link)


class _External:
    """What `mavsitl run --autopilot px4` adds to the engine: the HIL link's start lines and counters."""

    def __init__(self, args: argparse.Namespace, server: Any, options: HilOptions) -> None:
        self.args, self.server, self.options = args, server, options

    def link_counters(self) -> dict:
        return {"hil": self.server.snapshot()}

    def startup_block(self, mirror: Any) -> str:
        return _external_startup_block(self.server, self.options, mirror)

    def before_run(self) -> None:
        pass

    def summary(self, wall: float) -> str:
        return "final: " + self.server.status_line()

    def close(self) -> None:
        pass  # the backend's transport closes with the engine


def _build_external(args: argparse.Namespace) -> tuple[Any, _External]:
    from mavsitl.cli import UserError
    from mavsitl.config import ConfigError
    from mavsitl.engine.hil_server import build_server
    from mavsitl.link.transport import TransportError, UriError

    try:
        options = hil_options_from_args(args)
        _ = options.link_uri
    except (UriError, ValueError) as exc:
        raise UserError(str(exc)) from None
    wind, faults = world_from_args(args)
    try:
        server = build_server(options, status=print, log_rate_hz=50.0 if args.log else 0.0, wind_config=wind)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    try:
        _inject(server.engine, faults)
    except BaseException:
        server.close()
        raise
    try:
        server.open()
    except (UriError, TransportError) as exc:
        server.close()
        raise UserError(str(exc)) from None
    return server.engine, _External(args, server, options)


def _external_startup_block(server: Any, options: HilOptions, mirror: Any) -> str:
    tr = server.transport
    host, port = (
        tr.local_address
        if options.link_uri.scheme in ("tcpin", "udpin")
        else (options.link_uri.host, options.link_uri.port)
    )
    speed = (
        "max (lockstep, as fast as the autopilot answers)" if options.speed is None else f"{options.speed:g}x"
    )
    af = server.vehicle.airframe
    lines = [
        f"mavsitl {options.airframe} ({af.n_rotors} rotors, model {server.vehicle.level}) for an external "
        f"autopilot, instance {options.instance}, system id {options.system_id}, speed {speed}, "
        f"seed {options.seed}"
    ]
    if options.link_uri.scheme == "tcpin":
        lines.append(f"  HIL: listening on TCP {host}:{port} (MAVLink 2; HIL_SENSOR 250 Hz, HIL_GPS, "
                     f"HIL_STATE_QUATERNION in; HIL_ACTUATOR_CONTROLS out of the autopilot)")
    elif options.link_uri.scheme == "udpout":
        lines.append(f"  HIL: sending to UDP {host}:{port} from {tr.local_address[0]}:{tr.local_address[1]} "
                     "(MAVLink 2)")
    else:
        lines.append(f"  HIL: bound to UDP {host}:{port}; answering the sender (MAVLink 2)")
    lines.extend(px4_start_hint(options, port))
    lines.append("  Ctrl-C stops; counters every "
                 + (f"{options.status_interval_s:g} s" if options.status_interval_s > 0 else "run (at exit)"))
    lines.append("  Zenoh mirror: " + ("on (mavsitl echo --list to see it)" if mirror is not None else "off"))
    return "\n".join(lines)


def add_hil_arguments(parser: argparse.ArgumentParser) -> None:
    """The HIL-only options of `mavsitl run --autopilot px4` (the common ones are the CLI's)."""
    g = parser.add_argument_group(
        "PX4 / external autopilot over HIL (--autopilot px4)",
        "PX4 SITL's simulator MAVLink API over TCP or UDP, MAVLink 2, lockstep. The port in --hil is the "
        "base: --instance N adds N (PX4 'px4 -i N' connects to TCP 4560+N). PX4 never reconnects: restart "
        "PX4 after restarting mavsitl. For --speed X, start PX4 with PX4_SIM_SPEED_FACTOR=X.",
    )
    g.add_argument(
        "--hil",
        default=None,
        metavar="URI",
        help="HIL link: tcpin:HOST:PORT (default tcpin:127.0.0.1:4560: mavsitl listens, PX4 "
        "connects), udpout:HOST:PORT (send to the port the autopilot binds, PX4's "
        "'simulator_mavlink start -u 14560') or udpin:HOST:PORT (bind, answer the sender)",
    )
    g.add_argument(
        "--lockstep-timeout",
        type=float,
        default=None,
        metavar="S",
        help="log a lockstep wait for HIL_ACTUATOR_CONTROLS longer than S wall seconds; over UDP "
        "the peer is then presumed gone and mavsitl free-runs (default 5)",
    )
    g.add_argument(
        "--truth-interval",
        type=int,
        default=None,
        metavar="US",
        help="HIL_STATE_QUATERNION interval in µs until the autopilot asks with "
        "SET_MESSAGE_INTERVAL (default 5000, as PX4 asks; 0 = off)",
    )
    g.add_argument(
        "--status-interval",
        type=float,
        default=None,
        metavar="S",
        help="print counters and the real-time factor every S wall seconds (default 10; 0 = only at exit)",
    )


def _arg(args: argparse.Namespace, name: str, default: Any) -> Any:
    v = getattr(args, name, None)
    return default if v is None else v


def hil_options_from_args(args: argparse.Namespace) -> HilOptions:
    speed = getattr(args, "speed_factor", None) if hasattr(args, "speed_factor") else 1.0
    return HilOptions(
        hil_uri=_arg(args, "hil", DEFAULT_TCP_URI),
        instance=_arg(args, "instance", 0),
        speed=speed,
        seed=_arg(args, "seed", 0),
        airframe=_arg(args, "airframe", "iris"),
        lockstep_timeout_s=_arg(args, "lockstep_timeout", 5.0),
        truth_interval_us=_arg(args, "truth_interval", 5000),
        status_interval_s=_arg(args, "status_interval", 10.0),
        duration_s=getattr(args, "duration", None),
        home=getattr(args, "home_obj", None),
        sensors_file=getattr(args, "sensors", None),
        level=getattr(args, "model", None),
    )


def px4_start_hint(options: HilOptions, port: int) -> list[str]:
    """The lines that tell a user how to start PX4 against this link."""
    u = options.link_uri
    n = options.instance
    speed_env = f"PX4_SIM_SPEED_FACTOR={options.speed:g} " if options.speed not in (None, 1.0) else ""
    lines = []
    if u.scheme == "tcpin":
        host_env = "" if u.host in ("127.0.0.1", "localhost", "0.0.0.0") else f"PX4_SIM_HOSTNAME={u.host} "
        if port != 4560 + n:
            lines.append(
                f"  note: PX4 -i {n} connects to TCP {4560 + n}; this link listens on {port} "
                f"(use --instance {port - 4560} or the default port)"
                if port >= 4560
                else f"  note: PX4 connects to TCP 4560+N; this link listens on {port}"
            )
        lines.append(
            f"  start PX4:  {speed_env}{host_env}make px4_sitl none_iris"
            + (
                ""
                if n == 0
                else f"   (instance {n}: {speed_env}{host_env}./build/px4_sitl_default/bin/px4 -i {n})"
            )
        )
    elif u.scheme == "udpout":
        lines.append(
            f"  start PX4 in UDP mode: it must bind UDP {port}: in PX4's shell, instead of the "
            f"default TCP: simulator_mavlink start -u {port}"
        )
        if speed_env:
            lines.append(f"  and set {speed_env.strip()} in PX4's environment")
    else:
        lines.append(
            f"  the autopilot sends to UDP {u.host}:{port} first; mavsitl answers the sender "
            f"(e.g. mavsitl autopilot --hil udpout:{u.host}:{port})"
        )
    if options.speed is None:
        lines.append(
            "  --speed max: lockstep as fast as the autopilot answers; PX4's wall-clock link "
            "timeouts do not scale (set PX4_SIM_SPEED_FACTOR to the expected factor)"
        )
    return lines



def _startup_block(sim: Any, link: Any, mirror: Any, args: argparse.Namespace) -> str:
    af = sim.airframe
    pace = "as fast as possible" if args.speed_factor is None else f"{args.speed_factor:g}x real time"
    lines = [
        f"mavsitl {__import__('mavsitl').__version__}: airframe '{af.name}' ({af.n_rotors} rotors, "
        f"{af.mass_kg} kg, model {sim.level}), built-in autopilot on "
        f"{'ground truth' if args.truth else 'its estimator'}, {pace}, seed {args.seed}",
        f"home {sim.home.lat_deg:.6f} N, {sim.home.lon_deg:.6f} E, {sim.home.alt_msl_m:.1f} m AMSL",
        *link.startup_lines(),
    ]
    if mirror is not None:
        lines.append(f"Zenoh mirror: {mirror.describe()}" if hasattr(mirror, "describe")
                     else "Zenoh mirror: on (mavsitl echo --list to see it)")
    else:
        lines.append("Zenoh mirror: off")
    lines.append("Ctrl-C stops the simulator.")
    return "\n".join(lines)
