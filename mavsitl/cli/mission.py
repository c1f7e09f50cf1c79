"""`mavsitl mission FILE`: the command line of the scripted missions (:mod:`mavsitl.scenario`).

Exit codes: 0 every check passed and the run completed; 1 a check failed, an action was not answered
as expected, the vehicle crashed or diverged, the autopilot failed, or the time limit passed; 2 a bad
scenario file or option (one line on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from mavsitl.cli import (
    UserError,
    check_instance,
    check_log_output,
    check_output_file,
    check_seed,
    parse_speed,
    stop_on_sigterm,
)
from mavsitl.files import write_atomically
from mavsitl.scenario import (
    ExternalAutopilot,
    Scenario,
    build_report,
    check_external,
    check_line,
    evaluate_checks,
    junit_xml,
    load_scenario,
    run_scenario,
    write_log,
    write_plot,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="scenario file (TOML; see docs/scenarios.md)")
    p.add_argument("--report-dir", default=None, metavar="DIR",
                   help="write DIR/<name>.report.json and DIR/index.html, one self-contained page of every "
                        "run reported to DIR (and DIR/<name>.png with --plot); created if missing")
    p.add_argument("--junit", default=None, metavar="FILE", help="write JUnit XML (one testcase per check)")
    p.add_argument("--log", default=None, metavar="FILE",
                   help="write the log of the run; .npz, .csv, .mcap or .tlog (docs/logs.md)")
    p.add_argument("--plot", action="store_true",
                   help="write a PNG of the run's panels: track, altitude, speed, tilt, estimator, motors, "
                        "battery, wind, events (needs matplotlib: pip install mavsitl[plot])")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--speed", default=None, metavar="X|max",
                   help="override the scenario's pacing: a factor of real time, or 'max' (the default)")
    g = p.add_argument_group(
        "an external autopilot (--autopilot px4)",
        "mavsitl listens on the HIL port and flies the scenario as a ground station on the autopilot's "
        "MAVLink link: the mission by the mission protocol, the actions as commands, the events from its "
        "telemetry; every check is computed from the truth log.")
    g.add_argument("--autopilot", choices=("builtin", "px4"), default=None,
                   help="who flies: the built-in autopilot (default) or an external one over the PX4 "
                        "simulator API (PX4 SITL, `mavsitl autopilot --hil`); overrides the file's autopilot")
    g.add_argument("--autopilot-cmd", default=None, metavar="CMD",
                   help="start the autopilot with this command once the HIL port is open, and end it with "
                        "the run (also on failure and SIGTERM), e.g. \"px4 -i 0 ...\"")
    g.add_argument("--hil", default=None, metavar="URI",
                   help="the HIL link (default tcpin:127.0.0.1:4560; + --instance)")
    g.add_argument("--instance", type=int, default=None, metavar="N",
                   help="the autopilot's instance: HIL port + N, system id 1 + N, telemetry on 14540 + N")
    g.add_argument("--autopilot-gcs", default=None, metavar="HOST:PORT",
                   help="where the autopilot's telemetry arrives (default 127.0.0.1:14540 + N, where PX4 "
                        "sends its offboard-API link from 14580 + N)")
    g.add_argument("--autopilot-timeout", type=float, default=None, metavar="S",
                   help="wall seconds to wait for the autopilot to connect (default 60)")


def external_from_args(args: argparse.Namespace, scn: Scenario) -> ExternalAutopilot | None:
    """The external autopilot the options and the file ask for (None: the built-in one)."""
    who = getattr(args, "autopilot", None) or scn.spec.autopilot
    if who != "px4":
        given = [f for f, v in (("--autopilot-cmd", args.autopilot_cmd), ("--hil", args.hil),
                                ("--autopilot-gcs", args.autopilot_gcs), ("--instance", args.instance),
                                ("--autopilot-timeout", args.autopilot_timeout)) if v is not None]
        if given:
            raise UserError(f"{', '.join(given)}: for an external autopilot only (--autopilot px4)")
        return None
    if args.autopilot_cmd is not None and not args.autopilot_cmd.strip():
        raise UserError("--autopilot-cmd: empty command")
    instance = 0 if args.instance is None else args.instance
    timeout_s = 60.0 if args.autopilot_timeout is None else args.autopilot_timeout
    if not (timeout_s > 0 and math.isfinite(timeout_s)):
        raise UserError(f"--autopilot-timeout: expected a number of seconds > 0, got {timeout_s}")
    check_instance(instance)
    gcs_bind = None
    if args.autopilot_gcs is not None:
        host, sep, port = args.autopilot_gcs.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise UserError(f"--autopilot-gcs: expected HOST:PORT, got {args.autopilot_gcs!r}")
        gcs_bind = (host, int(port))
    return ExternalAutopilot(hil_uri=args.hil or "tcpin:127.0.0.1:4560", instance=instance,
                             gcs_bind=gcs_bind, command=args.autopilot_cmd, connect_timeout_s=timeout_s)


def main(args: argparse.Namespace) -> int:
    # The options first (no file read yet), then the file, then what the results are written to: all
    # before the flight, so that a bad one is one line now, not a run whose results are lost.
    if args.seed is not None:
        check_seed(args.seed)
    speed: float | None | str = "scenario" if args.speed is None else parse_speed(args.speed)
    if args.file == "":
        raise UserError("FILE: expected a scenario file, got ''")
    scn = load_scenario(args.file)
    external = external_from_args(args, scn)
    if external is not None:
        check_external(scn)
    check_output_file(args.junit, "--junit")
    check_log_output(args.log, "--log")
    report_dir = None
    if args.report_dir is not None:
        if not args.report_dir:
            raise UserError("--report-dir: expected a directory name, got ''")
        report_dir = Path(args.report_dir).expanduser()
        if report_dir.exists() and not report_dir.is_dir():
            raise UserError(f"--report-dir: {args.report_dir} is a file, expected a directory")
        try:
            report_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"--report-dir: {args.report_dir}: {exc.strerror or exc}") from None

    pace = scn.speed if speed == "scenario" else speed
    print(f"mavsitl mission {scn.path}: '{scn.name}', airframe {scn.airframe.name} ({scn.level}), seed "
          f"{scn.spec.seed if args.seed is None else args.seed}, "
          f"{'as fast as possible' if pace is None else f'{pace:g}x real time'}"
          + ("" if external is None else f", external autopilot on {external.hil_uri} (instance "
             f"{external.instance}), its telemetry on UDP "
             f"{external.gcs_address[0]}:{external.gcs_address[1]}"),
          flush=True)
    import threading

    stop = threading.Event()
    with stop_on_sigterm(stop.set):
        run = run_scenario(scn, seed=args.seed, speed=speed, external=external, stop=stop)
    checks = evaluate_checks(scn, run)
    report = build_report(scn, run, checks)

    for a in run.actions:
        when = "never" if a.fired_s is None else f"t = {a.fired_s:8.3f} s"
        answer = "" if a.accepted is None else ("accepted" if a.accepted else f"rejected: {a.reason}")
        flag = "" if a.as_expected else f"   <-- expected {a.expect}"
        print(f"  {when}  {a.do} ({a.trigger}) {answer}{flag}")
    problems = run.run_problems()
    print(f"{'PASS' if not problems else 'FAIL'}  {'run':<28} {run.outcome.name.lower():>14}"
          + (f"  [{'; '.join(problems)}]" if problems else ""))
    for c in checks:
        print(check_line(c))
    n_fail = sum(not c.passed for c in checks)
    print(f"run: {run.outcome.value} at t = {run.t_end_s:.3f} s simulated (end: {scn.spec.end}), "
          f"{run.wall_s:.2f} s wall, real-time factor {run.real_time_factor:.1f}")

    try:
        if args.log is not None:
            try:
                write_log(args.log, run.log, scn=scn, run=run, checks=checks)
            except ValueError as exc:
                raise UserError(f"--log: {exc}") from None
            print(f"log: {args.log}")
        if report_dir is not None:
            rpath = report_dir / f"{scn.name}.report.json"
            text = json.dumps(report, indent=2, allow_nan=False).encode()
            write_atomically(rpath, lambda fh: fh.write(text))
            print(f"report: {rpath}")
        if args.junit is not None:
            xml = junit_xml(scn, run, checks)
            write_atomically(args.junit, lambda fh: fh.write(xml))
            print(f"junit: {args.junit}")
        png, no_png = None, ""
        if args.plot or report_dir is not None:
            ppath = (report_dir or Path(".")) / f"{scn.name}.png" if args.plot else None
            try:
                png = write_plot(ppath, scn, run, checks)
                if ppath is not None:
                    print(f"plot: {ppath}")
            except ImportError:
                no_png = "matplotlib is not installed (pip install 'mavsitl[plot]')"
                if args.plot:
                    print(f"mavsitl mission: --plot: {no_png}; no plot written", file=sys.stderr)
        if report_dir is not None:
            from mavsitl.report import write_html

            page = write_html(report_dir, report, png, no_png)
            print(f"report: {page}")
    except OSError as exc:
        raise UserError(f"writing the results: {exc}") from None

    passed = report["passed"]
    print(f"result: {'PASSED' if passed else 'FAILED'} ({len(checks) - n_fail} of {len(checks)} checks passed"
          + ("" if not problems else "; the run failed") + ")")
    return 0 if passed else 1
