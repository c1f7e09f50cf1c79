"""`mavsitl run` with the built-in autopilot: the simulator, the ground-station links and the Zenoh mirror.

The Simulator (physics + sensors + autopilot) owns the clock; the GCS link and the mirror hang on its
``on_step`` hooks, so neither can change what the vehicle does except through the autopilot's
command surface. Everything binds to 127.0.0.1 unless the user asks for another address.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("built-in autopilot (--autopilot builtin, the default)")
    g.add_argument("--model", choices=("base", "simple", "full"), default=None,
                   help="model level: full (motor voltages, the presets' default), simple (rotor speeds), "
                        "base (wrench)")
    g.add_argument("--truth", action="store_true", help="fly on ground truth instead of the estimator")
    g.add_argument("--demo", action="store_true",
                   help="arm at start and fly a demo mission (take off to 10 m, a 20 m square, return, land)")
    from mavsitl.link import gcs

    gcs.add_arguments(p)


def _write_log_atomically(path: str, log: Any) -> None:
    """The whole log or nothing: write a temporary file beside the target, then rename."""
    import dataclasses

    target = Path(path)
    arrays = {f.name: getattr(log, f.name) for f in dataclasses.fields(log)}
    fd, tmp = tempfile.mkstemp(prefix=target.name + ".", suffix=".npz", dir=target.parent or ".")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
        items.append(MissionItem(seq=len(items), frame=rel, command=mav.MAV_CMD_NAV_WAYPOINT,
                                 x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=alt_m))
    items.append(MissionItem(seq=len(items), frame=rel, command=mav.MAV_CMD_NAV_RETURN_TO_LAUNCH))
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


def run_builtin(args: argparse.Namespace) -> int:
    from mavsitl.cli import UserError, stop_on_sigterm
    from mavsitl.link import gcs, zenoh_mirror
    from mavsitl.sim import Simulator

    from mavsitl.physics.airframe import airframe_path, load_airframe
    from mavsitl.sensors.config import sensor_config_for_run

    airframe = load_airframe(args.airframe)
    sensors = sensor_config_for_run(airframe_path(args.airframe), args.sensors)
    options = {"airframe": airframe, "level": args.model, "seed": args.seed, "sensors": sensors,
               "truth": args.truth, "home": getattr(args, "home_obj", None)}
    _compile_ahead(Simulator, options)
    sim = Simulator.from_options(**options)
    sim.tick()
    try:
        gcs_opts = gcs.options_from_args(args)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    try:
        link = gcs.attach(sim, gcs_opts)
    except OSError as exc:
        raise UserError(f"ground-station link: {exc}") from None
    mirror = detach_mirror = None
    try:
        zopts = zenoh_mirror.options_from_args(args, args.instance)
        if zopts.enabled:
            run_cfg = {"autopilot": "builtin", "seed": args.seed, "speed": args.speed, "model": sim.level,
                       "instance": args.instance, "truth": args.truth}
            mirror = zenoh_mirror.ZenohMirror.open(zopts, zenoh_mirror.make_info(sim.airframe, run_cfg),
                                                   home=sim.home)
        if mirror is not None:
            detach_mirror = zenoh_mirror.attach_simulator(mirror, sim, battery=getattr(link, "battery", None),
                                                          links=getattr(link, "counters", None))
        print(_startup_block(sim, link, mirror, args), flush=True)
        gc.freeze()  # the simulator's long-lived objects, out of the collector's scans (see cli.main)
        if args.demo:
            _demo_mission(sim)
        until = None if args.duration is None else sim.t_us + int(round(args.duration * 1e6))
        wall0 = time.monotonic()
        try:
            with stop_on_sigterm(sim.stop):
                sim.run(until_us=until, predicate=None if until is not None else (lambda s: False),
                        speed=args.speed_factor)
        except KeyboardInterrupt:
            pass
        wall = max(time.monotonic() - wall0, 1e-9)
        print(f"mavsitl: stopped at t = {sim.t_s:.3f} s simulated, {wall:.1f} s wall "
              f"(real-time factor {sim.t_s / wall:.2f}); {sim.physics_steps} physics steps", flush=True)
        if args.log:
            _write_log_atomically(args.log, sim.log)
            print(f"mavsitl: log written to {args.log}", flush=True)
        return 0
    finally:
        link.close()
        if detach_mirror is not None:
            detach_mirror()  # the last ticks' sensor samples reach the mirror's final flush
        if mirror is not None:
            mirror.close()
        sim.close()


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
