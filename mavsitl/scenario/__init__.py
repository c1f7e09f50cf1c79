"""`mavsitl mission PATH...`: scripted missions for CI — headless, faster than real time, with checks.

A scenario file (TOML) names the vehicle and its set-up, the mission, a timeline of actions and the
checks; see ``docs/scenarios.md`` for every field. The run:

1. :func:`load_scenario` validates the whole file before anything flies (airframe, sensors, PX4
   parameters, the mission through :func:`mavsitl.mission.validate_mission`, the actions and the
   checks); a bad file raises :class:`~mavsitl.config.ConfigError` naming the file and the field.
2. :func:`run_scenario` builds a :class:`~mavsitl.engine.simulator.Simulator`, uploads the mission (as a
   ground station would, before arming) and ticks it. After every 4 ms tick a hook drains the autopilot's
   events, detects the scenario events (``armed``, ``takeoff_complete``, ...), fires the actions that
   are due through the autopilot's command surface, and watches for a crash and the end condition.
   The run stops at the first logged tick after the end condition, a crash or a divergence, or at
   ``duration_s`` (the time limit), so the log's last row is the vehicle's final state.
3. :func:`evaluate_checks` computes every check from the log and the run record — the same numbers
   anyone can recompute from the ``.npz`` log — and :func:`build_report` makes the JSON report;
   :func:`junit_xml` the JUnit XML (one testcase per check, plus ``run`` for the run itself).

The API (:mod:`mavsitl.scenario.api`): :func:`load` a file or a dict, :func:`run` one run in this
process, a :class:`Result` back. Suites (:mod:`mavsitl.scenario.suite`): many files × seeds with the
per-seed draws of :mod:`mavsitl.scenario.dispersions`, in a process pool or on a Dask cluster.

Frames and units: positions NED in m from home (the NED origin where the vehicle powers up, on the
ground plane z = 0), so altitude above home is −p_D; times are simulated seconds unless named
``wall``.
"""

from mavsitl.scenario.api import Result, load, run
from mavsitl.scenario.checks import (
    CHECKS,
    ActionRecord,
    CheckResult,
    RunEnd,
    RunResult,
    distance_to_path_m,
    evaluate_checks,
    expected_items,
    is_failsafe_event,
    planned_path_ne_m,
    tilt_rad,
)
from mavsitl.scenario.results import build_report, check_line, junit_xml, write_log, write_plot
from mavsitl.scenario.runner import ExternalAutopilot, check_external, run_scenario
from mavsitl.scenario.spec import (
    ActionSpec,
    AssertSpec,
    FaultTrigger,
    HomeSpec,
    ItemSpec,
    MissionSpec,
    Scenario,
    ScenarioSpec,
    load_scenario,
)

__all__ = [
    "Result", "load", "run",
    "CHECKS", "ActionRecord", "ActionSpec", "AssertSpec", "CheckResult", "ExternalAutopilot", "FaultTrigger",
    "HomeSpec", "ItemSpec", "MissionSpec", "RunEnd", "RunResult", "Scenario", "ScenarioSpec", "build_report",
    "check_external", "check_line", "distance_to_path_m", "evaluate_checks", "expected_items",
    "is_failsafe_event", "junit_xml", "load_scenario", "planned_path_ne_m", "run_scenario", "tilt_rad",
    "write_log", "write_plot",
]
