"""What a run leaves: the JSON report, JUnit XML, the log file and the plot."""

from __future__ import annotations

import dataclasses
import math
import shlex
import time
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl.files import write_atomically
from mavsitl.scenario.checks import CheckResult, RunResult, expected_items, planned_path_ne_m
from mavsitl.scenario.spec import Scenario

# Reports ---------------------------------------------------------------------------------------------


def _clean(v: Any) -> Any:
    """JSON-safe: NaN/Inf → None, numpy scalars → Python."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def verdict(scn: Scenario, run: RunResult, checks: Sequence[CheckResult]) -> tuple[bool, str]:
    """(passed, why) of a run: every check passed and the run completed, or, for ``expect = "fail"``,
    something failed (``why`` names what)."""
    problems = run.run_problems()
    failed = [c for c in checks if not c.passed]
    if scn.spec.expect == "pass":
        return not problems and not failed, ""
    hard = _hard_problems(run)
    if hard:
        # A negative test is about its checks: a run that timed out, diverged or lost its autopilot
        # did not show the failure it was written for.
        return False, ("expected a failed check (expect = \"fail\"), but the run itself failed: "
                       + "; ".join(hard))
    if not failed:
        return False, "expected a failed check (expect = \"fail\"), but every check passed"
    return True, "failed as expected: " + "; ".join(f"{c.name} ({_failure_message(c)})" for c in failed)


def _hard_problems(run: RunResult) -> list[str]:
    """The run's problems but a crash (what a negative test may be written to show)."""
    from mavsitl.scenario.checks import RunEnd

    crash = RunEnd.CRASHED.value
    return [p for p in run.run_problems() if not p.startswith(crash)]


def run_id(scn: Scenario, seed: int) -> str:
    """The run's name in file names and test names: ``<name>.seed<N>``."""
    return f"{scn.name}.seed{seed}"


def build_report(scn: Scenario, run: RunResult, checks: Sequence[CheckResult], *,
                 draw: dict[str, float] | None = None) -> dict:
    """The JSON report: scenario, run information, every check, actions, events, touchdowns, and
    the run's dispersion draws (``draw``: quantity → drawn value)."""
    import mavsitl

    problems = run.run_problems()
    spec = scn.spec
    passed, why = verdict(scn, run, checks)
    return _clean({
        "mavsitl_version": mavsitl.__version__,
        "scenario": {"file": str(scn.path), "name": scn.name, "description": spec.description},
        "run_id": run_id(scn, run.seed),
        # One run of a sweep alone, its draws included (they come from the seed).
        "rerun": f"mavsitl mission {shlex.quote(str(scn.path))} --seed {run.seed}",
        "passed": passed,
        "expect": spec.expect,
        "verdict": why,
        "notes": list(scn.notes),
        "dispersions": [{"quantity": d.target, "distribution": d.describe(),
                         "drawn": (draw or {}).get(d.target)} for d in scn.dispersions],
        "checks_passed": sum(c.passed for c in checks),
        "checks_total": len(checks),
        "run": {
            "outcome": run.outcome.name.lower(),
            "outcome_text": run.outcome.value,
            "problems": problems,
            "end_condition": spec.end,
            "finished_s": run.finished_s,
            "sim_time_s": run.t_end_s,
            "duration_limit_s": spec.duration_s,
            "wall_time_s": run.wall_s,
            "real_time_factor": run.real_time_factor,
            "speed": "max" if run.speed is None else run.speed,
            "seed": run.seed,
            "airframe": scn.airframe.name,
            "model": scn.level,
            "truth": spec.truth,
            "home": dataclasses.asdict(scn.home),
            "params": dict(scn.param_overrides),
            "physics_steps": run.physics_steps,
            "log_rate_hz": spec.log_rate_hz,
            "log_rows": run.log.n,
        },
        "checks": [dataclasses.asdict(c) for c in checks],
        "mission": {
            "items": len(scn.mission),
            "expected": expected_items(scn.mission),
            "reached": {str(k): v for k, v in sorted(run.items_reached.items())},
            # every time each item was reached (a DO_JUMP loop reaches its items once per pass)
            "reached_all": {str(k): list(v) for k, v in sorted(run.items_reached_all.items())},
        },
        "milestones": run.milestones,
        "actions": [
            {"index": a.index, "do": a.do, "trigger": a.trigger, "due_s": a.due_s, "fired_s": a.fired_s,
             "accepted": a.accepted, "reason": a.reason, "expect": a.expect, "as_expected": a.as_expected}
            for a in run.actions
        ],
        "touchdowns": list(run.touchdowns),
        "faults": list(run.faults),
        "event_gusts": list(run.gusts),
        "events": list(run.events),
    })


def _fmt(v: float | bool | None, unit: str) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    u = "" if unit == "1" else f" {unit}"
    v = v + 0.0  # -0.0 prints as 0
    return f"{v:.3g}{u}" if abs(v) < 1e-3 and v != 0 else f"{v:.3f}".rstrip("0").rstrip(".") + u


def check_line(c: CheckResult) -> str:
    lim = "" if c.limit is None else f"  (limit {_fmt(c.limit, c.unit)})"
    where = (f"worst at t = {c.worst_t_s:.3f} s" if not c.passed and c.worst_t_s is not None
             and "t = " not in c.detail else "")
    detail = "; ".join(x for x in (c.detail, where) if x)
    detail = f"  [{detail}]" if detail else ""
    return f"{'PASS' if c.passed else 'FAIL'}  {c.name:<28} {_fmt(c.measured, c.unit):>14}{lim}{detail}"


def _failure_message(c: CheckResult) -> str:
    if c.limit is None:
        return f"{c.check}: {c.detail or 'failed'}"
    got = _fmt(c.measured, c.unit)
    at = f" at t = {c.worst_t_s:.3f} s" if c.worst_t_s is not None and "t = " not in c.detail else ""
    return f"{c.check}: measured {got}{at}, limit {_fmt(c.limit, c.unit)}" + (
        f" ({c.detail})" if c.detail else "")


def junit_suite(scn: Scenario, run: RunResult, checks: Sequence[CheckResult], *,
                draw: dict[str, float] | None = None) -> ET.Element:
    """One run as a JUnit testsuite named ``mavsitl.mission.<name>.seed<N>``: the testcase ``run`` (the
    run itself), then one per check. Under ``expect = "fail"`` what failed is a skipped testcase
    ("expected failure", as pytest's xfail), and a run where nothing failed gets a failing
    ``expect_fail`` testcase."""
    suite_name = f"mavsitl.mission.{run_id(scn, run.seed)}"
    problems = run.run_problems()
    xfail = scn.spec.expect == "fail"
    passed, why = verdict(scn, run, checks)
    cases: list[tuple[str, str, str | None, str, str]] = []  # name, time, kind, message, text
    run_msg = problems[0] if problems else ""
    run_kind = None
    if problems:
        run_kind = "skipped" if xfail and not _hard_problems(run) else "failure"
    cases.append(("run", f"{run.wall_s:.3f}", run_kind, run_msg, "\n".join(problems)))
    for c in checks:
        kind = None if c.passed else ("skipped" if xfail else "failure")
        cases.append((c.name, "0", kind, _failure_message(c) if not c.passed else "", check_line(c)))
    if xfail and not passed:
        cases.append(("expect_fail", "0", "failure", why, why))
    n_fail = sum(k == "failure" for _, _, k, _, _ in cases)
    n_skip = sum(k == "skipped" for _, _, k, _, _ in cases)
    suite = ET.Element("testsuite", {"name": suite_name, "tests": str(len(cases)), "failures": str(n_fail),
                                     "errors": "0", "skipped": str(n_skip), "time": f"{run.wall_s:.3f}",
                                     "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S")})
    props = ET.SubElement(suite, "properties")
    for k, v in (("file", str(scn.path)), ("seed", str(run.seed)), ("airframe", scn.airframe.name),
                 ("model", scn.level), ("sim_time_s", f"{run.t_end_s:.3f}"),
                 ("real_time_factor", f"{run.real_time_factor:.1f}"), ("outcome", run.outcome.name.lower()),
                 ("expect", scn.spec.expect),
                 *((f"draw.{q}", repr(float(x))) for q, x in (draw or {}).items())):
        ET.SubElement(props, "property", {"name": k, "value": v})
    for name, t, kind, message, text in cases:
        case = ET.SubElement(suite, "testcase", {"classname": suite_name, "name": name, "time": t})
        if kind == "failure":
            kind_name = "CheckFailure" if name != "run" else "ScenarioRunFailure"
            f = ET.SubElement(case, "failure", {"message": message, "type": kind_name})
            f.text = text
        elif kind == "skipped":
            f = ET.SubElement(case, "skipped", {"message": f"expected failure: {message}", "type": "xfail"})
            f.text = text
    out = ET.SubElement(suite, "system-out")
    out.text = "\n".join([f"{e['t_s']:9.3f} s  {e['text']}" for e in run.events]
                         + [f"note: {n}" for n in scn.notes])
    return suite


def junit_error_suite(file: str, name: str, message: str) -> ET.Element:
    """A scenario that could not be loaded or run, as a testsuite with one errored testcase, so that it
    stays in the CI report instead of vanishing from it."""
    suite_name = f"mavsitl.mission.{name}"
    suite = ET.Element("testsuite", {"name": suite_name, "tests": "1", "failures": "0", "errors": "1",
                                     "skipped": "0", "time": "0",
                                     "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S")})
    props = ET.SubElement(suite, "properties")
    ET.SubElement(props, "property", {"name": "file", "value": file})
    case = ET.SubElement(suite, "testcase", {"classname": suite_name, "name": "load", "time": "0"})
    e = ET.SubElement(case, "error", {"message": message, "type": "ScenarioError"})
    e.text = message
    return suite


def junit_document(suites: Sequence[ET.Element]) -> bytes:
    """The testsuites in one JUnit XML document, their counts summed in ``<testsuites>``."""
    root = ET.Element("testsuites", {
        "name": "mavsitl.mission",
        **{k: str(sum(int(s.get(k, "0")) for s in suites))
           for k in ("tests", "failures", "errors", "skipped")},
        "time": f"{sum(float(s.get('time', '0')) for s in suites):.3f}"})
    root.extend(suites)
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def junit_xml(scn: Scenario, run: RunResult, checks: Sequence[CheckResult], *,
              draw: dict[str, float] | None = None) -> bytes:
    """JUnit XML of one run (see :func:`junit_suite`)."""
    return junit_document([junit_suite(scn, run, checks, draw=draw)])


def write_log(path: str | Path, log: Any, *, scn: Scenario | None = None, run: RunResult | None = None,
              checks: Sequence[CheckResult] = ()) -> None:
    """The SimLog in the format of ``path``'s extension (.npz, .csv, .mcap, .tlog): the columns of
    ``mavsitl run --log`` with the scenario's and the run's metadata (events, actions, faults,
    touchdowns, checks). Written after the run from the rows kept for the checks, so it holds no raw
    sensor samples (``mavsitl run --log`` does). ValueError naming a path it cannot write."""
    from mavsitl.engine.core import log_schema
    from mavsitl.engine.recorder import open_log_writer

    schema = log_schema(int(log.u.shape[1]) if log.u.ndim == 2 else 4)
    meta, end = _log_metadata(scn, run, checks)
    cols = [getattr(log, name) for name in schema.names]
    with open_log_writer(path, schema, meta) as w:
        for i in range(log.n):
            w.add(tuple(c[i] for c in cols))
        w.end_metadata(**end)


def _log_metadata(scn: Scenario | None, run: RunResult | None,
                  checks: Sequence[CheckResult]) -> tuple[dict, dict]:
    """(metadata known at the start, what the run added) of a scenario's log, JSON-safe."""
    import mavsitl

    meta: dict[str, Any] = {"mavsitl_version": mavsitl.__version__}
    end: dict[str, Any] = {}
    if scn is not None:
        from mavsitl.engine.runlog import file_sha256
        from mavsitl.physics.airframe import airframe_path

        spec = scn.spec
        local = scn.path.parent / spec.airframe
        af_file = local if local.suffix == ".toml" and local.is_file() else airframe_path(spec.airframe)
        try:
            digest = file_sha256(af_file)
        except OSError:
            digest = None
        meta.update({"airframe": scn.airframe.name, "airframe_file": str(af_file), "airframe_sha256": digest,
                     "model_level": scn.level, "autopilot": spec.autopilot, "seed": spec.seed,
                     "home": dataclasses.asdict(scn.home), "log_rate_hz": spec.log_rate_hz,
                     "scenario": {"file": str(scn.path), "name": scn.name, "description": spec.description}})
    if run is not None:
        meta["seed"] = run.seed
        meta["start_unix_us"] = int((time.time() - run.wall_s) * 1e6)
        meta["speed"] = "max" if run.speed is None else run.speed
        end = {"outcome": run.outcome.name.lower(), "end_t_s": run.t_end_s,
               "touchdowns": list(run.touchdowns), "events": list(run.events),
               "milestones": run.milestones, "faults": list(run.faults),
               "actions": [{"do": a.do, "trigger": a.trigger, "fired_s": a.fired_s, "accepted": a.accepted,
                            "reason": a.reason} for a in run.actions],
               "checks": [dataclasses.asdict(c) for c in checks],
               "passed": verdict(scn, run, checks)[0] if scn is not None else (
                   not run.run_problems() and all(c.passed for c in checks))}
    meta.setdefault("start_unix_us", int(time.time() * 1e6))
    return _clean(meta), _clean(end)


def write_plot(path: str | Path | None, scn: Scenario, run: RunResult,
               checks: Sequence[CheckResult] = ()) -> bytes:
    """The run's panels as a PNG (the HTML report's too, :func:`mavsitl.report.figure_png`): plan vs
    flown track with waypoints and home, altitude with setpoint and limits, speed, tilt, estimator
    error, motor commands, battery, wind, the time of every action, event and fault; a failed check
    red where it failed. Written to ``path`` (None: only returned).

    Raises ImportError when matplotlib (the ``plot`` extra) is missing. Uses the object-oriented
    API with the Agg canvas, so it neither needs a display nor touches pyplot's global state.
    """
    from mavsitl.report import figure_png

    plan = planned_path_ne_m(scn.mission, scn.home)
    pts = [p for seg in plan for p in np.asarray(seg)]
    wps: list = []
    for p in pts:
        if (wps and np.allclose(p, wps[-1])) or np.allclose(p, 0.0):
            continue
        wps.append(p)
    marks = ([(a.fired_s, f"{a.do} ({a.trigger})", "action") for a in run.actions]
             + [(e["t_s"], e["text"], "event") for e in run.events]
             + [(f["start_s"], f"{f['unit']}:{f['kind']}", "fault") for f in run.faults])
    passed = not run.run_problems() and all(c.passed for c in checks)
    n_fail = sum(not c.passed for c in checks)
    title = (f"{scn.name}: {'PASSED' if passed else 'FAILED'} — run {run.outcome.value}"
             + (f", {n_fail} of {len(checks)} checks failed" if n_fail else
                f", {len(checks)} checks passed" if checks else "") + f" (seed {run.seed})")
    png = figure_png({"name": scn.name, "title": title, "passed": passed, "log": run.log, "plan": plan,
                      "waypoints_ne_m": np.array(wps).reshape(-1, 2), "checks": list(checks),
                      "marks": sorted(marks, key=lambda m: math.inf if m[0] is None else m[0])})
    if path is not None:
        write_atomically(path, lambda fh: fh.write(png))
    return png

