"""The Python API of scenarios: :func:`load`, :func:`run` and the :class:`Result` they give.

    from mavsitl import scenario

    result = scenario.run("examples/square.toml", seed=3)
    assert result.passed, result.summary()
    print(result.check("max_tilt_deg").measured)   # degrees

:func:`run` takes a file, a table of the file's fields (a dict, as TOML would read it) or a loaded
:class:`~mavsitl.scenario.spec.Scenario`; it flies one run in this process, with the seed's
dispersion draws (``[dispersions]``) applied, and evaluates every check. The same numbers as
``mavsitl mission FILE --seed N``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mavsitl.scenario import dispersions as _dispersions
from mavsitl.scenario.checks import CheckResult, RunResult, evaluate_checks
from mavsitl.scenario.results import build_report, check_line, run_id, verdict
from mavsitl.scenario.spec import Scenario, load_scenario


@dataclasses.dataclass(frozen=True, slots=True)
class Result:
    """One run of a scenario: the scenario as flown (with its draws), the run record, the checks."""

    scenario: Scenario  # with the dispersion draws applied
    run: RunResult  # outcome, times, the log (SimLog: numpy arrays at the log rate), events, actions
    checks: tuple[CheckResult, ...]
    draw: dict[str, float]  # dispersion quantity → drawn value (factors for *_pct, else the unit's)

    @property
    def passed(self) -> bool:
        """Every check passed and the run completed (for ``expect = "fail"``: something failed)."""
        return verdict(self.scenario, self.run, self.checks)[0]

    @property
    def seed(self) -> int:
        return self.run.seed

    @property
    def name(self) -> str:
        """``<scenario name>.seed<N>``, as in report and test names."""
        return run_id(self.scenario, self.run.seed)

    @property
    def failed_checks(self) -> tuple[CheckResult, ...]:
        return tuple(c for c in self.checks if not c.passed)

    def check(self, name: str) -> CheckResult:
        """The check named ``name`` (its ``name``, else its kind); KeyError listing the names."""
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(f"no check {name!r} (checks: {', '.join(c.name for c in self.checks)})")

    def report(self) -> dict:
        """The JSON report ``mavsitl mission --report-dir`` writes."""
        return build_report(self.scenario, self.run, self.checks, draw=self.draw)

    def finish_log(self) -> None:
        """Close the log ``run(log=...)`` streamed, with the outcome, events and checks in its
        metadata (written whole; nothing to do without a log)."""
        if self.run.log_handle is not None:
            from mavsitl.scenario.results import _log_metadata

            self.run.log_handle.finish(**_log_metadata(self.scenario, self.run, self.checks)[1])

    def summary(self) -> str:
        """The lines ``mavsitl mission`` prints for the run: verdict, run problems, every check."""
        ok, why = verdict(self.scenario, self.run, self.checks)
        lines = [f"{self.name}: {'PASSED' if ok else 'FAILED'} ({self.run.outcome.value}"
                 f"{', ' + why if why else ''})"]
        lines += [f"  run: {p}" for p in self.run.run_problems()]
        lines += ["  " + check_line(c) for c in self.checks]
        return "\n".join(lines)


def load(source: str | Path | Mapping[str, Any] | Scenario, *,
         base_dir: str | Path | None = None) -> Scenario:
    """A validated scenario from a file, a table of its fields or (returned as is) a Scenario;
    :class:`~mavsitl.config.ConfigError` naming the file and the field."""
    if isinstance(source, Scenario):
        return source
    return load_scenario(source, base_dir=base_dir)


def run(source: str | Path | Mapping[str, Any] | Scenario, *, seed: int | None = None,
        speed: float | None | str = "scenario", base_dir: str | Path | None = None,
        external: Any = None, stop: Any = None, log: str | Path | None = None) -> Result:
    """Fly one run: ``seed`` overrides the file's (and picks the dispersion draws); ``speed`` a factor
    of real time, None for as fast as possible, ``"scenario"`` for the file's; ``external`` an
    :class:`~mavsitl.scenario.runner.ExternalAutopilot`; ``stop`` a threading.Event that ends the
    run early; ``log`` a log file streamed while it flies (see :meth:`Result.finish_log`)."""
    from mavsitl.scenario.runner import run_scenario

    scn = load(source, base_dir=base_dir)
    seed = scn.spec.seed if seed is None else int(seed)
    draw = _dispersions.draw(scn.dispersions, seed)
    flown = _dispersions.apply(scn, draw)
    record = run_scenario(flown, seed=seed, speed=speed, external=external, stop=stop, log=log)
    try:
        checks = tuple(evaluate_checks(flown, record))
    except BaseException:
        if record.log_handle is not None:
            record.log_handle.finish()  # whole, without the checks it did not get
        raise
    return Result(flown, record, checks, draw)
