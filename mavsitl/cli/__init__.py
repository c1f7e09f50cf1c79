"""The `mavsitl` command line.

Subcommands import their modules lazily, so `mavsitl --help` and `mavsitl airframes` stay fast and a
broken optional part (say, Zenoh) cannot stop the others. User errors (a bad airframe file, a wrong
URI, a busy port) print one line and exit with code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence

from mavsitl import __version__

EXIT_USAGE = 2


class UserError(Exception):
    """An error the user can fix; printed as one line, exit code 2."""


@contextlib.contextmanager
def stop_on_sigterm(stop: Callable[[], None]) -> Iterator[None]:
    """While inside, SIGTERM (``docker stop``, systemd, a CI timeout, ``Popen.terminate``) calls
    ``stop`` as Ctrl-C ends a run: the loop ends at its next step and the run closes its links, writes
    its log and drains its mirror, where the default action would kill it with all of that undone.
    Only the main thread can own a signal handler; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: stop())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _cmd_airframes(args: argparse.Namespace) -> int:
    from mavsitl.physics.airframe import load_airframe, preset_names

    names = args.files or preset_names()
    rows = [load_airframe(n).summary() for n in names]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    hdr = (f"{'name':<10} {'rotors':>6} {'mass kg':>8} {'hover Ω rad/s':>14} {'hover u':>8} {'T/W':>6}"
           "  description")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['name']:<10} {r['rotors']:>6} {r['mass_kg']:>8.3f} {r['hover_rotor_speed_rad_s']:>14.2f} "
              f"{r['hover_command']:>8.3f} {r['thrust_to_weight']:>6.2f}  {r['description']}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from mavsitl import bench

    figures = bench.run(only=args.only, quick=args.quick)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        for k, v in figures.items():
            print(f"{k:<32} {v}")
    return 0


def _add_common_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--airframe", default=None, metavar="NAME|FILE",
                   help="airframe preset or TOML file (default: pelican built-in, iris with --autopilot px4)")
    p.add_argument("--speed", default="1", metavar="X|max",
                   help="pacing: 1 = real time (default), a factor such as 5, or 'max' (as fast as possible)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (default 0)")
    p.add_argument("--instance", type=int, default=0, metavar="N",
                   help="vehicle instance: shifts every port by N and uses system id 1+N, as PX4's -i N")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S simulated seconds (default: run until Ctrl-C)")
    p.add_argument("--log", default=None, metavar="FILE", help="write a log of the run to FILE")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT",
                   help="home (where the vehicle starts): latitude and longitude in degrees, "
                        "altitude AMSL in m (default PX4's 47.397742,8.545594,488)")
    p.add_argument("--sensors", default=None, metavar="FILE",
                   help="sensor configuration TOML (tables imu, mag, baro, gps, at top level or under "
                        "[sensors]); applied over the airframe file's own [sensors] table")


def parse_speed(text: str) -> float | None:
    """'max' → None (as fast as possible); a positive number → that factor of real time."""
    if text.strip().lower() == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"--speed: expected a positive number or 'max', got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise UserError(f"--speed: expected a positive number or 'max', got {text!r}")
    return value


def parse_home(text: str | None):
    """'LAT,LON,ALT' → geodesy.Home; None → PX4's default home."""
    from mavsitl.geodesy import Home

    if text is None:
        return Home()
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise UserError(f"--home: expected LAT,LON,ALT in degrees, degrees and m, got {text!r}") from None
    try:
        return Home(lat_deg=lat, lon_deg=lon, alt_msl_m=alt)
    except ValueError as exc:
        raise UserError(f"--home: {exc}") from None


def _cmd_run(args: argparse.Namespace) -> int:
    args.speed_factor = parse_speed(args.speed)
    args.home_obj = parse_home(args.home)
    if args.airframe is None:
        args.airframe = "iris" if args.autopilot == "px4" else "pelican"
    from mavsitl.cli import run as runner

    return runner.run(args)


def _build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    parser = argparse.ArgumentParser(
        prog="mavsitl",
        description="MAVLink software-in-the-loop simulator for multicopters.",
    )
    parser.add_argument("--version", action="version", version=f"mavsitl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    handlers: dict[str, Callable[[argparse.Namespace], int]] = {}

    p = sub.add_parser("airframes", help="list the airframe presets (or check airframe files)",
                       description="List the airframe presets with rotor count, mass, hover rotor speed, "
                                   "hover command u and thrust-to-weight; or load and check the given files.")
    p.add_argument("files", nargs="*", metavar="NAME|FILE",
                   help="presets or TOML files to show (default: all presets)")
    p.add_argument("--json", action="store_true", help="print JSON")
    handlers["airframes"] = _cmd_airframes

    p = sub.add_parser("bench", help="measure the performance figures",
                       description="Measure mavsitl's performance figures on this machine and print them.")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--only", action="append", metavar="GROUP",
                   help="measure only this group (physics, sensors, hil, mission, zenoh, soak); repeatable")
    p.add_argument("--quick", action="store_true", help="shorter measurements (noisier figures)")
    handlers["bench"] = _cmd_bench

    p = sub.add_parser("run", help="run the simulator (the main job)",
                       description="Run the simulator in real time with the built-in autopilot (default), or "
                                   "attach an external autopilot such as PX4 SITL over the HIL link.")
    p.add_argument("--autopilot", choices=("builtin", "px4"), default="builtin",
                   help="builtin: the in-process PD autopilot (default); px4: an external autopilot over HIL")
    _add_common_run_arguments(p)
    _add_optional_arguments(p)
    handlers["run"] = _cmd_run

    _add_optional_subcommands(sub, handlers)
    return parser, handlers


def _optional_module(modname: str):
    """The module, or None if that part of mavsitl is not installed (an error inside it still raises)."""
    from importlib import import_module

    try:
        return import_module(modname)
    except ModuleNotFoundError as exc:
        if exc.name != modname:
            raise
        return None


def _add_optional_arguments(p: argparse.ArgumentParser) -> None:
    """Options contributed by the link, autopilot and mirror modules (each imported only for its parser)."""
    for modname in ("mavsitl.cli.run", "mavsitl.link.zenoh_mirror"):
        mod = _optional_module(modname)
        if mod is not None:
            mod.add_arguments(p)


def _add_optional_subcommands(sub, handlers) -> None:
    specs = (
        ("autopilot", "mavsitl.cli.autopilot", "add_autopilot_arguments", "main_autopilot",
         "run the built-in autopilot as a separate process over the HIL link (as PX4 does)"),
        ("echo", "mavsitl.link.zenoh_echo", "add_arguments", "main", "print the Zenoh mirror"),
        ("mission", "mavsitl.cli.mission", "add_arguments", "main",
         "fly a scripted mission headless, faster than real time, with assertions and an exit code"),
        ("fig10", "mavsitl.cli.fig10", "add_arguments", "main",
         "repeat the paper's Fig. 10 experiment and write a PNG"),
    )
    for name, modname, add_fn, main_fn, help_text in specs:
        mod = _optional_module(modname)
        if mod is None:
            continue
        p = sub.add_parser(name, help=help_text, description=help_text[0].upper() + help_text[1:] + ".")
        getattr(mod, add_fn)(p)
        handlers[name] = getattr(mod, main_fn)


def main(argv: Sequence[str] | None = None) -> int:
    parser, handlers = _build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return EXIT_USAGE
    from mavsitl.config import ConfigError

    # Everything imported so far lives for the whole run. Moved out of the collector's sight, it is not
    # re-scanned by every full collection the loop's small allocations trigger (one such scan of the
    # imported heap cost the sensor loop ~40 ms, a third of its measured speed).
    gc.freeze()
    try:
        return int(handlers[args.command](args) or 0)
    except (ConfigError, UserError) as exc:
        print(f"mavsitl {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (`mavsitl ... | head`): not an error of ours; silence the flush at exit.
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
