"""Suites: many scenario files × seeds, in this process, a local process pool or a Dask cluster.

:func:`expand_paths` turns files, directories and globs into scenario files; :func:`plan` loads each
once (a bad file becomes a :class:`LoadError`, kept in the reports) and makes one :class:`Job` per
seed; :func:`execute` runs the jobs and yields an :class:`Outcome` per run as it finishes;
:func:`statistics` sums a sweep up. A job carries the loaded scenario, not its file name, so a Dask
worker on another machine needs mavsitl installed but none of the suite's files; every file is
written by the caller from what the outcomes bring back.
"""

from __future__ import annotations

import dataclasses
import glob
import math
import os
import time
import tomllib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from mavsitl.config import ConfigError
from mavsitl.scenario.spec import Scenario, load_scenario, safe_name

_GLOB_CHARS = frozenset("*?[")
# Keys only a scenario file has (an airframe has mass_kg, a sensor file its units' tables).
_SCENARIO_KEYS = frozenset({"actions", "assert", "mission", "mission_file", "expect", "seeds", "dispersions",
                            "end", "faults"})
_POLL_S = 0.2  # how often a waiting suite looks at its stop event


@dataclasses.dataclass(frozen=True, slots=True)
class LoadError:
    """A scenario file that could not be loaded (it is reported as an errored test, not dropped)."""

    file: str
    name: str
    message: str


@dataclasses.dataclass(frozen=True, slots=True)
class Job:
    index: int
    scenario: Scenario
    seed: int
    speed: float | None | str = "scenario"
    plot: str = "none"  # the PNG panels, drawn in the worker: "all", "failed" (runs that fail), "none"
    keep_result: bool = False  # bring the whole Result back (in this process only: it holds the log)
    timeout_s: float | None = None  # wall seconds the run may take in a pool worker (None: no limit)


@dataclasses.dataclass(slots=True)
class Outcome:
    """What one run brings back: enough for every report, and small enough to send over the wire."""

    index: int
    file: str
    name: str  # <scenario name>.seed<N>
    scenario: str
    seed: int
    passed: bool
    error: str = ""  # the run could not be made (a bad draw, an internal error)
    verdict: str = ""
    failed: tuple[str, ...] = ()  # the failing checks and run problems, as one line each
    report: dict | None = None
    junit: bytes = b""  # the run's <testsuite> element
    png: bytes | None = None
    png_problem: str = ""
    wall_s: float = 0.0
    sim_s: float = 0.0
    draw: dict = dataclasses.field(default_factory=dict)
    measured: dict = dataclasses.field(default_factory=dict)  # check name → number, for the statistics
    notes: tuple[str, ...] = ()
    result: Any = None  # mavsitl.scenario.api.Result, when the job asked to keep it
    written: bool = False  # its report and page section are on disk (the caller's to say)

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf


def expand_paths(args: Sequence[str]) -> tuple[list[Path], list[str], list[str]]:
    """(scenario files, problems, notes) of the command line's PATHs: a file as given; a directory,
    every ``*.toml`` below it that is a scenario (has ``duration_s``; airframe and sensor files beside
    the scenarios are skipped), sorted; a glob, what it matches (directories expanded). A PATH that
    gives nothing is a problem, named."""
    files: list[Path] = []
    problems, notes = [], []
    for a in args:
        if not a:
            problems.append("PATH '': expected a scenario file, a directory or a glob")
            continue
        if _GLOB_CHARS & set(a):
            matches = sorted(glob.glob(os.path.expanduser(a), recursive=True))
            got = []
            for m in matches:
                got += _scenarios_below(Path(m), notes) if Path(m).is_dir() else [Path(m)]
            if not got:
                problems.append(f"{a}: matches no file")
            files += got
        elif Path(a).expanduser().is_dir():
            got = _scenarios_below(Path(a).expanduser(), notes)
            if not got:
                problems.append(f"{a}: a directory with no scenario file (*.toml with duration_s) below it")
            files += got
        elif Path(a).expanduser().exists():
            files.append(Path(a).expanduser())
        else:
            problems.append(f"{a}: file not found")
    seen: set[Path] = set()
    unique = []
    for f in files:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return unique, problems, notes


def _scenarios_below(d: Path, notes: list[str]) -> list[Path]:
    out = []
    for p in sorted(d.rglob("*.toml")):
        if any(part.startswith(".") for part in p.relative_to(d).parts) or not p.is_file():
            continue
        try:
            table = tomllib.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            out.append(p)  # a broken file is reported as the error it is
            continue
        # A scenario that forgot duration_s is a load error, not a silent skip: only a file with none of
        # a scenario's keys (an airframe, a sensor file) is left out.
        if "duration_s" in table or _SCENARIO_KEYS & set(table):
            out.append(p)
        else:
            notes.append(f"{p}: skipped (not a scenario file: no duration_s, actions, assert or mission)")
    return out


def run_timeout_s(scn: Scenario, speed: float | None | str) -> float:
    """The default wall limit of one run: twice its simulated limit at its pace (real time when it
    runs as fast as possible, which any machine beats), plus 5 minutes of start-up and slack."""
    pace = scn.speed if speed == "scenario" else speed
    return 300.0 + 2.0 * scn.spec.duration_s / min(1.0, pace or 1.0)


def plan(files: Sequence[Path], *, seeds: Sequence[int] | None = None, speed: float | None | str = "scenario",
         plot: str = "none", run_timeout: float | None = None) -> tuple[list[Job], list[LoadError]]:
    """One job per file × seed (``seeds`` over the files' own ``seeds``, over their ``seed``); each
    with a wall limit (``run_timeout``, default :func:`run_timeout_s`)."""
    jobs: list[Job] = []
    errors: list[LoadError] = []
    names: dict[str, str] = {}
    for f in files:
        try:
            scn = load_scenario(f)
        except ConfigError as exc:
            errors.append(LoadError(str(f), safe_name(f.stem), str(exc)))
            continue
        if scn.name in names:
            errors.append(LoadError(str(f), scn.name, f"{f}: scenario name {scn.name!r} is also "
                                    f"{names[scn.name]}'s: their reports would overwrite each other; "
                                    "give one a `name`"))
            continue
        names[scn.name] = str(f)
        for seed in seeds or scn.seeds or (scn.spec.seed,):
            jobs.append(Job(len(jobs), scn, int(seed), speed, plot,
                            timeout_s=run_timeout_s(scn, speed) if run_timeout is None else run_timeout))
    return jobs, errors


def run_job(job: Job) -> Outcome:
    """One run, start to reports; never raises for what the run met (the suite goes on)."""
    scn = job.scenario
    base = dict(index=job.index, file=str(scn.path), name=f"{scn.name}.seed{job.seed}", scenario=scn.name,
                seed=job.seed, notes=scn.notes)
    try:
        return _run_job(job, base)
    except ConfigError as exc:
        return Outcome(**base, passed=False, error=str(exc), failed=(str(exc),))
    except Exception as exc:  # noqa: BLE001 — one broken run must not end a 10,000-run sweep
        return Outcome(**base, passed=False, error=f"internal error: {type(exc).__name__}: {exc}",
                       failed=(f"internal error: {type(exc).__name__}: {exc}",))


def _run_job(job: Job, base: dict) -> Outcome:
    import xml.etree.ElementTree as ET

    from mavsitl.scenario.api import run
    from mavsitl.scenario.results import _failure_message, junit_suite, verdict, write_plot

    res = run(job.scenario, seed=job.seed, speed=job.speed)

    passed, why = verdict(res.scenario, res.run, res.checks)
    png, problem = None, ""
    if job.plot == "all" or (job.plot == "failed" and not passed):
        try:
            png = write_plot(None, res.scenario, res.run, res.checks)
        except ImportError:
            problem = "matplotlib is not installed (pip install 'mavsitl[plot]')"
    failed = tuple([f"{c.name}: {_failure_message(c)}" for c in res.failed_checks]
                   + [f"run: {p}" for p in res.run.run_problems()])
    measured = {c.name: float(c.measured) for c in res.checks
                if isinstance(c.measured, int | float) and not isinstance(c.measured, bool)
                and math.isfinite(c.measured)}
    return Outcome(**base, passed=passed, verdict=why, failed=failed, report=res.report(),
                   junit=ET.tostring(junit_suite(res.scenario, res.run, res.checks, draw=res.draw)),
                   png=png, png_problem=problem, wall_s=res.run.wall_s, sim_s=res.run.t_end_s,
                   draw=dict(res.draw), measured=measured, result=res if job.keep_result else None)


def execute(jobs: Sequence[Job], *, workers: int = 1, dask: str | None = None, stop: Any = None,
            on_submit: Any = None) -> Iterator[Outcome]:
    """Run the jobs and yield each outcome as it finishes (in finishing order). ``workers`` > 1: a
    local process pool; ``dask``: the scheduler address of a Dask cluster. ``stop`` (a
    threading.Event) cancels what has not started and ends the workers."""
    if not jobs:
        return
    if dask is not None:
        yield from _execute_dask(jobs, dask, stop)
    elif len(jobs) == 1 or any(j.keep_result for j in jobs):
        # In this process (the whole Result comes back): no isolation, no wall limit.
        for j in jobs:
            if stop is not None and stop.is_set():
                return
            yield run_job(j)
    else:
        # A pool even of one: a run that dies or hangs costs that run, not the suite.
        yield from _execute_pool(jobs, max(1, min(workers, len(jobs))), stop)


def _worker_init() -> None:
    import signal

    # Ctrl-C reaches the whole process group: the parent stops the suite; a worker's own
    # KeyboardInterrupt would only print a traceback per worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


_POOL_RESTARTS_MAX = 3  # a worker that dies (OOM, a crash) costs a new pool, this many times a suite


def _execute_pool(jobs: Sequence[Job], workers: int, stop: Any) -> Iterator[Outcome]:
    import concurrent.futures as cf
    import multiprocessing as mp

    # fork: a worker starts with every module the parent imported (numpy, the numba kernels), where
    # spawn would pay the ~1 s import per worker again. The CLI's parent has no threads of its own.
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    todo = [dataclasses.replace(j, keep_result=False) for j in jobs]
    restarts = 0
    while todo:
        pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
        pending = {pool.submit(run_job, j): j for j in todo}
        todo, broken, killed = [], "", False
        started: dict[Any, float] = {}
        try:
            while pending:
                done, _ = cf.wait(pending, timeout=_POLL_S, return_when=cf.FIRST_COMPLETED)
                now = time.monotonic()
                late = []
                for fut, job in pending.items():
                    if fut not in done and fut.running():
                        t0 = started.setdefault(fut, now)
                        if job.timeout_s is not None and now - t0 > job.timeout_s:
                            late.append(fut)
                if late and not killed:
                    # A hung run: its worker cannot be told to stop, so the pool goes, and the other
                    # unfinished runs run again in a new one.
                    for fut in late:
                        job = pending.pop(fut)
                        yield _lost(job, f"no result within {job.timeout_s:g} s wall (--run-timeout)")
                    for proc in list((getattr(pool, "_processes", None) or {}).values()):
                        proc.terminate()
                    killed = True
                for fut in done:
                    job = pending.pop(fut)
                    try:
                        yield fut.result()
                    except cf.process.BrokenProcessPool as exc:
                        # Every unfinished future of a broken pool fails, not only the dead worker's:
                        # they run again in a new pool.
                        todo.append(job)
                        broken = str(exc)
                    except Exception as exc:  # noqa: BLE001 — e.g. a result that would not pickle
                        yield _lost(job, f"{type(exc).__name__}: {exc}")
                if stop is not None and stop.is_set():
                    return
        finally:
            procs = list((getattr(pool, "_processes", None) or {}).values())
            for fut in pending:
                fut.cancel()
            if pending:
                for proc in procs:  # the pool's own workers only, not the caller's other children
                    if proc.is_alive():
                        proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
        if todo and not killed:
            restarts += 1
            if restarts > _POOL_RESTARTS_MAX:
                for job in todo:
                    yield _lost(job, f"worker processes died {restarts} times ({broken})")
                return


def _lost(job: Job, why: str) -> Outcome:
    scn = job.scenario
    return Outcome(job.index, str(scn.path), f"{scn.name}.seed{job.seed}", scn.name, job.seed, False,
                   error=f"the run was lost: {why}", failed=(f"the run was lost: {why}",))


_DASK_CONNECT_S = 15.0  # a scheduler's answer, or not one (a wrong port can accept and never answer)
_DASK_WORKERS_S = 60.0  # for a first worker, and for every worker to say its mavsitl version


def _in_thread(fn: Any, deadline_s: float, what: str) -> Any:
    """fn() in a daemon thread, or a ConfigError after ``deadline_s``: distributed's own timeouts do not
    cover a peer that accepts a connection and says nothing."""
    import threading

    box: list = []

    def target() -> None:
        try:
            box.append((True, fn()))
        except BaseException as exc:  # noqa: BLE001 — handed to the caller
            box.append((False, exc))

    t = threading.Thread(target=target, name="mavsitl-dask-connect", daemon=True)
    t.start()
    t.join(deadline_s)
    if not box:
        raise ConfigError(f"{what}: no answer within {deadline_s:g} s")
    ok, value = box[0]
    if not ok:
        raise ConfigError(f"{what}: {type(value).__name__}: {value}")
    return value


def _connect_dask(address: str) -> Any:
    """A client of the scheduler at ``address`` whose workers (at least one) run this mavsitl version;
    ConfigError naming what is wrong otherwise."""
    import importlib.metadata

    try:
        from distributed import Client
    except ImportError:
        raise ConfigError("--dask: the Dask client is not installed (pip install 'mavsitl[dask]')") from None
    client = _in_thread(lambda: Client(address, timeout=10, set_as_default=False), _DASK_CONNECT_S,
                        f"--dask {address}: cannot reach the scheduler")
    try:
        _in_thread(lambda: client.wait_for_workers(1, timeout=_DASK_WORKERS_S), _DASK_WORKERS_S + 5,
                   f"--dask {address}: the cluster has no worker")
        # Run by value (cloudpickle), so a worker without mavsitl answers with its ImportError instead
        # of failing to unpickle the task and being restarted for ever.
        versions = _in_thread(lambda: client.run(lambda: __import__("importlib.metadata").metadata.version(
            "mavsitl"), on_error="return"), _DASK_WORKERS_S, f"--dask {address}: asking the workers' mavsitl")
        here = importlib.metadata.version("mavsitl")
        bad = {w: v for w, v in versions.items() if v != here}
        if bad:
            w, v = next(iter(bad.items()))
            got = f"{type(v).__name__}: {v}" if isinstance(v, BaseException) else f"mavsitl {v}"
            raise ConfigError(f"--dask {address}: {len(bad)} of {len(versions)} workers do not run mavsitl "
                              f"{here} (e.g. {w}: {got}); install this version on every worker")
    except BaseException:
        _close_quietly(client)
        raise
    return client


def _close_quietly(client: Any) -> None:
    try:
        _in_thread(lambda: client.close(timeout=10), 15.0, "closing the Dask client")
    except ConfigError:
        pass


def _execute_dask(jobs: Sequence[Job], address: str, stop: Any) -> Iterator[Outcome]:
    client = _connect_dask(address)
    try:
        futures = client.map(run_job, [dataclasses.replace(j, keep_result=False) for j in jobs], pure=False)
        pending = dict(zip(futures, jobs, strict=True))
        while pending:
            if stop is not None and stop.is_set():
                client.cancel(list(pending))
                return
            # Polling the futures' states: as_completed would need this client as the process's default.
            done = [f for f in pending if f.done()]
            if not done:
                time.sleep(_POLL_S)
            for fut in done:
                job = pending.pop(fut)
                if fut.status == "finished":
                    yield fut.result()
                else:
                    yield _lost(job, f"the cluster reported it {fut.status} ({fut.exception()})")
    finally:
        _close_quietly(client)


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a pass rate k/n (95 % for the default z): unlike p ± z·σ it stays
    in [0, 1] and is not zero-width at 0/n or n/n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def _percentile(sorted_values: list[float], q: float) -> float:
    """Linear interpolation between closest ranks (numpy's default, without numpy for a few values)."""
    pos = (len(sorted_values) - 1) * q
    lo = math.floor(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


def statistics(outcomes: Sequence[Outcome]) -> dict[str, dict]:
    """Per scenario: runs, passed, pass rate with its Wilson 95 % interval, and per numeric check
    min / p50 / p95 / max of the measured values over the runs."""
    by: dict[str, list[Outcome]] = {}
    for o in outcomes:
        by.setdefault(o.scenario, []).append(o)
    out = {}
    for name, runs in by.items():
        k = sum(o.passed for o in runs)
        lo, hi = wilson_interval(k, len(runs))
        checks: dict[str, list[float]] = {}
        for o in runs:
            for c, v in o.measured.items():
                checks.setdefault(c, []).append(v)
        out[name] = {
            "runs": len(runs), "passed": k, "pass_rate": k / len(runs), "pass_rate_wilson95": [lo, hi],
            "checks": {c: {"n": len(v), "min": min(v), "p50": _percentile(sorted(v), 0.5),
                           "p95": _percentile(sorted(v), 0.95), "max": max(v)}
                       for c, v in checks.items()},
        }
    return out
