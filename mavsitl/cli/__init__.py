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
import math
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence

from mavsitl import __version__

EXIT_USAGE = 2


class UserError(Exception):
    """An error the user can fix; printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors (a wrong type, an unknown option, a missing argument) as the one line
    every other user error is, instead of a usage block of a dozen lines above it."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# A system id is one byte and 0 is the broadcast id: instance N flies as system 1 + N. 255 is the
# default id of QGroundControl and MAVProxy, which ignore a vehicle with their own id.
INSTANCE_MAX = 253


def check_instance(value: int, opt: str = "--instance") -> int:
    if not 0 <= value <= INSTANCE_MAX:
        raise UserError(f"{opt}: expected an integer from 0 to {INSTANCE_MAX} (system id 1 + N), got {value}")
    return value


def check_seed(value: int, opt: str = "--seed") -> int:
    from mavsitl.config import check_seed as check  # the scenario files' seed has the same range

    return check(value, opt)


def check_seconds(value: float | None, opt: str, *, zero: bool = False) -> float | None:
    """A finite number of seconds, > 0 (or >= 0 with ``zero``); None passes (the option's default)."""
    if value is None:
        return None
    if not math.isfinite(value) or value < 0 or (value == 0 and not zero):
        raise UserError(f"{opt}: expected a finite number of seconds {'>=' if zero else '>'} 0, "
                        f"got {value:g}")
    return value


def check_number(value: float | None, opt: str, what: str, ok: Callable[[float], bool]) -> float | None:
    """``value`` if ``ok(value)`` (and finite), else a UserError naming ``opt`` and ``what`` it expects."""
    if value is None:
        return None
    if not (math.isfinite(value) and ok(value)):
        raise UserError(f"{opt}: expected {what}, got {value:g}")
    return value


def check_input_file(path: str | None, opt: str) -> None:
    """A file the run reads: refused now, naming the option, if it cannot be read."""
    if path is None:
        return
    from mavsitl.config import file_problem

    problem = file_problem(path)
    if problem is not None:
        raise UserError(f"{opt}: {path}: {problem}" if path else f"{opt}: {problem}")


def check_log_output(path: str | None, opt: str) -> None:
    """A log file to write: writable (check_output_file) and of a format mavsitl writes, else one
    UserError naming the option."""
    if path is None:
        return
    from mavsitl.engine.recorder import check_log_file

    check_output_file(path, opt)
    try:
        check_log_file(path)
    except ValueError as exc:
        raise UserError(f"{opt}: {exc}") from None


def check_output_file(path: str | None, opt: str) -> None:
    """A file the run writes (at the end, or on every change): refused before the first tick, naming
    the option, if it could not be written, instead of losing it after the run."""
    if path is None:
        return
    import os
    from pathlib import Path

    if not path:
        raise UserError(f"{opt}: expected a file name, got ''")
    p = Path(path).expanduser()
    if p.is_dir():
        raise UserError(f"{opt}: {path} is a directory, expected a file name")
    parent = p.resolve().parent
    if not parent.is_dir():
        raise UserError(f"{opt}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{opt}: directory {parent} is not writable")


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


def check_text_file(path: str | None, opt: str) -> None:
    """An input file that must be UTF-8 text (TOML, a .plan, a .params): one line naming the option."""
    if path is None:
        return
    check_input_file(path, opt)
    from mavsitl.config import ConfigError, read_text

    try:
        read_text(path)
    except ConfigError as exc:
        raise UserError(f"{opt}: {exc}") from None


def check_gcs_options(args: argparse.Namespace) -> None:
    """What the ground-station link uses only once it is up: its files (``--params-file``,
    ``--mission``), refused if they cannot be read or a mission file is not one, and the hosts of
    ``--gcs-udp``, refused if they do not resolve (the link would send every message to nowhere)."""
    import socket
    from pathlib import Path

    from mavsitl.link.gcs import parse_endpoint

    for i, spec in enumerate(getattr(args, "gcs_udp", None) or ()):
        try:
            host = parse_endpoint(spec, i).remote_host
        except ValueError as exc:
            raise UserError(str(exc)) from None
        try:
            socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)
        except (OSError, UnicodeError) as exc:
            raise UserError(f"--gcs-udp: {spec}: cannot resolve host {host!r} "
                            f"({getattr(exc, 'strerror', None) or exc})") from None
    params = getattr(args, "params_file", None)
    if params is not None:
        # Loaded at start if it exists, written on every change: both must work.
        if params and Path(params).exists():
            check_text_file(params, "--params-file")
        check_output_file(params, "--params-file")
    mission = getattr(args, "mission", None)
    if mission is not None:
        check_text_file(mission, "--mission")
        from mavsitl.mission import MissionError, load_mission_file

        try:
            load_mission_file(mission)
        except MissionError:
            pass  # the link's loader reports it, naming the item
        except (ValueError, TypeError, KeyError, AttributeError, IndexError) as exc:
            # A .plan whose fields have the wrong types: the loader trusts them.
            raise UserError(f"--mission: {mission}: not a mission file mavsitl can read "
                            f"({type(exc).__name__}: {exc})") from None


def thrust_to_weight_problem(airframe) -> str | None:
    """Why the airframe cannot fly (its rotors at Ω_max lift no more than its weight), or None."""
    ratio = airframe.thrust_to_weight
    if ratio > 1.0:
        return None
    return (f"airframe '{airframe.name}': thrust-to-weight ratio {ratio:.3f} <= 1: "
            "its rotors cannot lift its weight, it will not take off")


def warn_thrust_to_weight(airframe, given: str, prog: str) -> None:
    """A run (interactive: someone may want to watch it fail) warns; a scenario refuses."""
    problem = thrust_to_weight_problem(airframe)
    if problem is not None:
        print(f"{prog}: warning: {problem} (--airframe {given})", file=sys.stderr, flush=True)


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

    unknown = sorted(set(args.only or ()) - set(bench.GROUPS))
    if unknown:
        raise UserError(f"--only {unknown[0]}: unknown group (expected one of {', '.join(bench.GROUPS)})")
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
    p.add_argument("--log", default=None, metavar="FILE",
                   help="write a log of the run to FILE; the extension picks the format: .npz, .csv, "
                        ".mcap (Foxglove, PlotJuggler) or .tlog (MAVExplorer, QGroundControl); "
                        "see docs/logs.md")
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
    from mavsitl.config import SPEED_MAX, SPEED_MIN

    try:
        value = float(text)
    except ValueError:
        raise UserError(f"--speed: expected a positive number or 'max' (a factor from {SPEED_MIN:g} to "
                        f"{SPEED_MAX:g}), got {text!r}") from None
    if not SPEED_MIN <= value <= SPEED_MAX:
        raise UserError(f"--speed: expected a positive number or 'max' (a factor from {SPEED_MIN:g} to "
                        f"{SPEED_MAX:g}), got {text!r}")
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
        home = Home(lat_deg=lat, lon_deg=lon, alt_msl_m=alt)
    except ValueError as exc:
        raise UserError(f"--home: {exc}") from None
    from mavsitl.sensors.atmosphere import TROPOPAUSE_M

    # The barometer's atmosphere ends there; a home outside it fails at the first baro sample.
    if not -1000.0 <= alt <= TROPOPAUSE_M:
        raise UserError(f"--home: altitude {alt:g} m: expected -1000 to {TROPOPAUSE_M:g} m AMSL "
                        "(the barometer's ISA troposphere)")
    return home


def _cmd_run(args: argparse.Namespace) -> int:
    # Every option a run reads is checked here, before any simulator exists: a bad one is one line in
    # well under a second, not an error (or a traceback, or a lost log) after the warm-up or the run.
    check_seconds(args.duration, "--duration", zero=True)
    check_seed(args.seed)
    check_instance(args.instance)
    args.speed_factor = parse_speed(args.speed)
    args.home_obj = parse_home(args.home)
    if args.airframe is None:
        args.airframe = "iris" if args.autopilot == "px4" else "pelican"
    from mavsitl.cli import run as runner

    return runner.run(args)


def _build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    parser = _Parser(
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
                   help="measure only this group (physics, sensors, hil, mission, zenoh, soak, logs); "
                        "repeatable")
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
        ("log", "mavsitl.cli.log", "add_arguments", "main",
         "summarize a log (.npz, .csv, .mcap, .tlog) or convert it to another format"),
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
    args, extra = parser.parse_known_args(argv)
    if extra:
        # argparse would blame the top-level parser; the options belong to the subcommand.
        prog = f"mavsitl {args.command}" if args.command else "mavsitl"
        print(f"{prog}: error: unrecognized arguments: {' '.join(extra)} (see {prog} --help)",
              file=sys.stderr)
        return EXIT_USAGE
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
