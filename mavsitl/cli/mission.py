"""`mavsitl mission PATH...`: the command line of the scripted missions (:mod:`mavsitl.scenario`).

One run prints its actions and checks; a suite (several files, a directory, a glob, ``--seeds``)
runs in a process pool (``--jobs``) or on a Dask cluster (``--dask``), shows its progress, and ends
with a summary table, the statistics of each sweep and the command that re-runs each failed run.

Exit codes: 0 every run passed; 1 a check failed, an action was not answered as expected, the vehicle
crashed or diverged, the autopilot failed, or the time limit passed (in any run); 2 a bad scenario
file or option (one line on stderr, no traceback; in a suite, the other files still run and the bad
one is an errored testcase in the JUnit file).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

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
    check_external,
    check_line,
    junit_xml,
    write_plot,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="scenario files (TOML; see docs/scenarios.md), directories (every scenario *.toml "
                        "below, sorted) or globs")
    p.add_argument("--jobs", "-j", type=int, default=None, metavar="N",
                   help="runs at a time, each in a process of its own (default: the number of cores)")
    p.add_argument("--seeds", default=None, metavar="A..B|A,B,...",
                   help="run each scenario once per seed (over the files' own seeds)")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="send the runs to the Dask scheduler at ADDRESS (tcp://host:8786; needs "
                        "pip install 'mavsitl[dask]'); results come back, files are written here")
    p.add_argument("--run-timeout", type=float, default=None, metavar="S",
                   help="wall seconds a run of a suite may take before it is ended and reported lost "
                        "(default: 300 + twice its duration_s at its pace)")
    p.add_argument("--quiet", "-q", action="store_true",
                   help="no progress and no per-run lines; the summary and the result only")
    p.add_argument("--report-dir", default=None, metavar="DIR",
                   help="write DIR/<name>.report.json and DIR/index.html, one self-contained page of every "
                        "run reported to DIR (and DIR/<name>.png with --plot); created if missing")
    p.add_argument("--junit", default=None, metavar="FILE",
                   help="write JUnit XML: a testsuite per scenario and seed, a testcase per check")
    p.add_argument("--log", default=None, metavar="FILE",
                   help="write the log of the run; .npz, .csv, .mcap or .tlog (docs/logs.md)")
    p.add_argument("--plot", action="store_true",
                   help="write a PNG of the run's panels: track, altitude, speed, tilt, estimator, motors, "
                        "battery, wind, events (needs matplotlib: pip install mavsitl[plot])")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed (one run per file)")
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


_PANELS_FOR_EVERY_RUN_MAX = 50


def _default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _output_dir(value: str | None, opt: str) -> Path | None:
    """A directory the results go to, created with its parents (refused if it is a file)."""
    if value is None:
        return None
    if not value:
        raise UserError(f"{opt}: expected a directory name, got ''")
    d = Path(value).expanduser()
    if d.exists() and not d.is_dir():
        raise UserError(f"{opt}: {value} is a file, expected a directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{opt}: {value}: {exc.strerror or exc}") from None
    return d


def _output_file(value: str | None, opt: str) -> None:
    """A result file: its directory is created (as --report-dir's is), then checked writable."""
    if value:
        parent = Path(value).expanduser().parent
        if parent.exists() and not parent.is_dir():
            raise UserError(f"{opt}: {parent} is a file, expected a directory")
        if not parent.exists():
            _output_dir(str(parent), opt)
    check_output_file(value, opt)


def main(args: argparse.Namespace) -> int:
    # The options first (no file read yet), then the files, then what the results are written to: all
    # before the first flight, so that a bad one is one line now, not a suite whose results are lost.
    from mavsitl.config import ConfigError
    from mavsitl.scenario.spec import parse_seeds
    from mavsitl.scenario.suite import expand_paths, plan

    if args.seed is not None:
        check_seed(args.seed)
        if args.seeds is not None:
            raise UserError("--seed and --seeds: give one (--seeds A..B runs each scenario once per seed)")
    try:
        seeds = (args.seed,) if args.seed is not None else (
            None if args.seeds is None else parse_seeds(args.seeds, "--seeds"))
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"--jobs: expected a number of processes >= 1, got {args.jobs}")
    if args.dask is not None and not args.dask.strip():
        raise UserError("--dask: expected a scheduler address (tcp://host:8786), got ''")
    speed: float | None | str = "scenario" if args.speed is None else parse_speed(args.speed)
    files, problems, skipped = expand_paths(args.paths)
    if problems:
        raise UserError("; ".join(problems))
    _output_file(args.junit, "--junit")
    _output_file(args.log, "--log")
    check_log_output(args.log, "--log")
    report_dir = _output_dir(args.report_dir, "--report-dir")

    if args.run_timeout is not None and not (args.run_timeout > 0 and math.isfinite(args.run_timeout)):
        raise UserError(f"--run-timeout: expected wall seconds > 0, got {args.run_timeout}")
    jobs, load_errors = plan(files, seeds=seeds, speed=speed, run_timeout=args.run_timeout,
                             plot="all" if args.plot or report_dir is not None else "none")
    if report_dir is not None and not args.plot and len(jobs) > _PANELS_FOR_EVERY_RUN_MAX:
        # A sweep's page shows the panels of its failed runs: 10,000 inline PNGs would be ~1 GB.
        jobs = [dataclasses.replace(j, plot="failed") for j in jobs]
    if len(jobs) + len(load_errors) == 1:
        if load_errors:
            _write_junit(args.junit, [], load_errors)
            raise UserError(load_errors[0].message)
        return _single(args, jobs[0], report_dir)
    return _suite(args, jobs, load_errors, skipped, report_dir)


def _single(args: argparse.Namespace, job: Any, report_dir: Path | None) -> int:
    """One run, in this process: its actions and checks line by line, as before there were suites."""
    import threading

    from mavsitl.scenario.api import run

    scn = job.scenario
    external = external_from_args(args, scn)
    if external is not None:
        check_external(scn)
    pace = scn.speed if job.speed == "scenario" else job.speed
    print(f"mavsitl mission {scn.path}: '{scn.name}', airframe {scn.airframe.name} ({scn.level}), seed "
          f"{job.seed}, {'as fast as possible' if pace is None else f'{pace:g}x real time'}"
          + ("" if external is None else f", external autopilot on {external.hil_uri} (instance "
             f"{external.instance}), its telemetry on UDP "
             f"{external.gcs_address[0]}:{external.gcs_address[1]}"),
          flush=True)
    for n in scn.notes:
        print(f"  note: {n}")
    stop = threading.Event()
    # SIGTERM held off until the results are written: the run is over, its files are not yet.
    with stop_on_sigterm(stop.set):
        res = run(scn, seed=job.seed, speed=job.speed, external=external, stop=stop, log=args.log)
        log_error = None
        try:
            run_rec, checks = res.run, res.checks
            for q, v in res.draw.items():
                print(f"  drawn: {q} = {v:.6g}")
            for a in run_rec.actions:
                when = "never" if a.fired_s is None else f"t = {a.fired_s:8.3f} s"
                answer = "" if a.accepted is None else ("accepted" if a.accepted else f"rejected: {a.reason}")
                flag = "" if a.as_expected else f"   <-- expected {a.expect}"
                print(f"  {when}  {a.do} ({a.trigger}) {answer}{flag}")
            problems = run_rec.run_problems()
            print(f"{'PASS' if not problems else 'FAIL'}  {'run':<28} {run_rec.outcome.name.lower():>14}"
                  + (f"  [{'; '.join(problems)}]" if problems else ""))
            for c in checks:
                print(check_line(c))
            print(f"run: {run_rec.outcome.value} at t = {run_rec.t_end_s:.3f} s simulated "
                  f"(end: {scn.spec.end}), {run_rec.wall_s:.2f} s wall, real-time factor "
                  f"{run_rec.real_time_factor:.1f}")
            report = res.report()
            try:
                png, no_png = None, ""
                if args.plot or report_dir is not None:
                    ppath = (report_dir or Path(".")) / f"{res.name}.png" if args.plot else None
                    try:
                        png = write_plot(ppath, res.scenario, run_rec, checks)
                        if ppath is not None:
                            print(f"plot: {ppath}")
                    except ImportError:
                        no_png = "matplotlib is not installed (pip install 'mavsitl[plot]')"
                        if args.plot:
                            print(f"mavsitl mission: --plot: {no_png}; no plot written", file=sys.stderr)
                if report_dir is not None:
                    print(f"report: {_write_report(report_dir, res.name, report)}")
                    from mavsitl.report import write_html

                    print(f"report: {write_html(report_dir, report, png, no_png)}")
                if args.junit is not None:
                    xml = junit_xml(res.scenario, run_rec, checks, draw=res.draw)
                    write_atomically(args.junit, lambda fh: fh.write(xml))
                    print(f"junit: {args.junit}")
            except OSError as exc:
                raise UserError(f"writing the results: {exc}") from None
        finally:
            # Whatever happened to the reports (a Ctrl-C, a full disk), the log is closed whole; and a
            # log that could not be written does not cost the JUnit and the reports (written first).
            if args.log is not None:
                try:
                    res.finish_log()
                except (ValueError, OSError) as exc:
                    log_error = exc
        if log_error is not None:
            raise UserError(f"--log: {log_error}")
        if args.log is not None:
            print(f"log: {args.log}")

    n_fail = len(res.failed_checks)
    passed = report["passed"]
    why = f"; {report['verdict']}" if report["verdict"] else ""
    print(f"result: {'PASSED' if passed else 'FAILED'} ({len(checks) - n_fail} of {len(checks)} checks passed"
          + ("" if not problems else "; the run failed") + why + ")")
    return 0 if passed else 1


def _write_report(report_dir: Path, run_name: str, report: dict) -> Path:
    path = report_dir / f"{run_name}.report.json"
    text = json.dumps(report, indent=2, allow_nan=False).encode()
    write_atomically(path, lambda fh: fh.write(text))
    return path


def _n(k: int, what: str) -> str:
    return f"{k} {what}{'' if k == 1 else 's'}"


def _keep_files(o: Any, report_dir: Path | None, plot: bool) -> None:
    """The run's report, page section and PNG written as it arrives, and dropped from the outcome: a
    10,000-run sweep keeps only what the summary needs."""
    o.written = False
    if report_dir is not None and o.report is not None:
        from mavsitl.report import write_html

        _write_report(report_dir, o.name, o.report)
        write_html(report_dir, o.report, o.png, o.png_problem, rebuild=False)
        o.written = True
    if plot and o.png is not None:
        png = o.png
        write_atomically((report_dir or Path(".")) / f"{o.name}.png", lambda fh: fh.write(png))
    o.png = o.report = None


def _write_junit(path: str | None, outcomes: Sequence[Any], load_errors: Sequence[Any],
                 not_run: Sequence[Any] = ()) -> None:
    if path is None:
        return
    import xml.etree.ElementTree as ET

    from mavsitl.scenario.results import junit_document, junit_error_suite

    suites = [junit_error_suite(e.file, e.name, e.message) for e in load_errors]
    for o in sorted(outcomes, key=lambda o: o.index):
        suites.append(ET.fromstring(o.junit) if o.junit else
                      junit_error_suite(o.file, o.name, o.error or "the run gave no result"))
    # A stopped suite's runs that did not finish stay in the report, as errors: reporters would
    # otherwise show a green stage of fewer tests.
    for j in not_run:
        suites.append(junit_error_suite(str(j.scenario.path), f"{j.scenario.name}.seed{j.seed}",
                                        "not run: the suite was stopped (SIGTERM or Ctrl-C) before this "
                                        "run ended"))
    xml = junit_document(suites)
    write_atomically(path, lambda fh: fh.write(xml))


def _rerun_command(args: argparse.Namespace, o: Any) -> str:
    import shlex

    extra = "" if args.speed is None else f" --speed {shlex.quote(args.speed)}"
    return f"mavsitl mission {shlex.quote(o.file)} --seed {o.seed}{extra}"


def _suite(args: argparse.Namespace, jobs: list, load_errors: list, skipped: list[str],
           report_dir: Path | None) -> int:
    import threading

    from mavsitl.cli.suite_display import SuiteProgress, print_statistics, print_summary
    from mavsitl.config import ConfigError
    from mavsitl.scenario.suite import execute, statistics

    if args.log is not None:
        raise UserError(f"--log: one log file for {len(jobs)} runs; log one run (one file and --seed N; "
                        "the summary prints the command that re-runs a failed one)")
    # Any run with an external autopilot (its file, or --autopilot): one HIL port cannot serve a pool.
    external = next((x for x in (external_from_args(args, j.scenario) for j in jobs) if x is not None),
                    None)
    if external is not None:
        if args.dask is not None:
            raise UserError("--dask: an external autopilot runs on this machine's HIL port; "
                            "fly it without --dask")
        raise UserError(f"--autopilot px4: one run at a time on one HIL port; give one scenario and one seed "
                        f"(this suite has {len(jobs)} runs)")
    workers = 1 if args.dask is not None else (args.jobs or _default_jobs())
    n_scn = len({j.scenario.name for j in jobs})
    where = f"on the Dask cluster at {args.dask}" if args.dask else f"{min(workers, len(jobs))} at a time"
    print(f"mavsitl mission: {_n(len(jobs), 'run')} of {_n(n_scn, 'scenario')}, {where}"
          + (f"; {_n(len(load_errors), 'file')} could not be loaded" if load_errors else ""), flush=True)
    if not args.quiet:
        for s in skipped:
            print(f"  {s}")
    for e in load_errors:
        # The message names the file already (ConfigError's form: "FILE: field ...").
        print(f"ERROR {e.message if e.message.startswith(e.file) else e.file + ': ' + e.message}",
              file=sys.stderr)

    stop = threading.Event()
    outcomes = []
    progress = SuiteProgress(len(jobs), min(workers, len(jobs)) if args.dask is None else None,
                             quiet=args.quiet)
    try:
        with stop_on_sigterm(stop.set):
            for o in execute(jobs, workers=workers, dask=args.dask, stop=stop):
                progress.finished(o)
                _keep_files(o, report_dir, args.plot)
                outcomes.append(o)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    except KeyboardInterrupt:
        stop.set()
    finally:
        progress.close()
    not_run = [j for j in jobs if j.index not in {o.index for o in outcomes}]
    if not_run:
        print(f"stopped: {len(not_run)} of {len(jobs)} runs did not run", file=sys.stderr)

    try:
        if report_dir is not None:
            from mavsitl.report import rebuild_index

            # This suite's runs only: a report left in DIR by an earlier suite is not one of them.
            print(f"report: {rebuild_index(report_dir, run_ids=[o.name for o in outcomes if o.written])}")
        _write_junit(args.junit, outcomes, load_errors, not_run)
        if args.junit is not None:
            print(f"junit: {args.junit}")
    except OSError as exc:
        raise UserError(f"writing the results: {exc}") from None

    print_summary(outcomes, load_errors)
    stats = statistics(outcomes)
    if report_dir is not None:
        summary = {"runs": [{"name": o.name, "file": o.file, "seed": o.seed, "passed": o.passed,
                             "failed": list(o.failed), "wall_s": o.wall_s, "sim_s": o.sim_s, "draw": o.draw}
                            for o in sorted(outcomes, key=lambda o: o.index)],
                   "load_errors": [{"file": e.file, "message": e.message} for e in load_errors],
                   "statistics": stats}
        text = json.dumps(summary, indent=2, allow_nan=False).encode()
        try:
            write_atomically(report_dir / "suite.json", lambda fh: fh.write(text))
        except OSError as exc:
            raise UserError(f"writing the results: {exc}") from None
    print_statistics(stats)
    failed = [o for o in sorted(outcomes, key=lambda o: o.index) if not o.passed]
    if failed:
        print("re-run a failed run alone:")
        for o in failed[:20]:
            print(f"  {_rerun_command(args, o)}")
        if len(failed) > 20:
            print(f"  ... and {len(failed) - 20} more (each report names its seed)")
    n_ok = len(outcomes) - len(failed)
    ok = not failed and not load_errors and len(outcomes) == len(jobs)
    print(f"result: {'PASSED' if ok else 'FAILED'} ({n_ok} of {_n(len(jobs), 'run')} passed"
          + (f"; {_n(len(load_errors), 'file')} could not be loaded" if load_errors else "")
          + (f"; {len(not_run)} not run" if not_run else "") + ")")
    if load_errors:
        return 2
    return 0 if ok else 1
