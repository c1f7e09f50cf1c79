"""`mavsitl mission FILE`: scripted missions for CI — headless, faster than real time, with checks.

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

Exit codes of :func:`main`: 0 every check passed and the run completed; 1 a check failed, an action
was not answered as expected, the vehicle crashed or diverged, or the time limit passed; 2 a bad
scenario file or option (one line on stderr, no traceback).

Frames and units: positions NED in m from home (the NED origin where the vehicle powers up, on the
ground plane z = 0), so altitude above home is −p_D; times are simulated seconds unless named
``wall``.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import re
import time
import types
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl import config
from mavsitl.config import ConfigError, in_range, non_negative, one_of, param, positive
from mavsitl.engine.faults import FaultSpec
from mavsitl.files import write_atomically
from mavsitl.physics.wind import WindConfig

_LOG_RATES_HZ = (250.0, 125.0, 50.0, 25.0, 10.0, 5.0, 2.0, 1.0)  # divisors of the 250 Hz tick
_END_CONDITIONS = ("disarmed", "landed", "mission_complete", "duration")
_EVENTS = (
    "prearm_ok",
    "armed",
    "airborne",
    "takeoff_complete",
    "mission_started",
    "item_reached",
    "mission_complete",
    "landed",
    "disarmed",
)
_ACTIONS = (
    "arm",
    "disarm",
    "terminate",
    "takeoff",
    "start_mission",
    "set_mode",
    "land",
    "rtl",
    "hold",
    "change_speed",
    "set_param",
)
_ITEM_COMMANDS = ("takeoff", "waypoint", "loiter_time", "loiter_unlim", "land", "rtl", "change_speed", "jump")
# The autopilot's STATUSTEXT for MISSION_ITEM_REACHED; two items can be reached in one tick (a
# takeoff and the DO_CHANGE_SPEED after it), which Status.mission_reached alone would merge.
_REACHED_RE = re.compile(r"^Mission item (\d+) reached$")


# The file ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class HomeSpec:
    lat_deg: float = param(47.397742, unit="deg", doc="home latitude (WGS-84)", check=in_range(-89.9, 89.9))
    lon_deg: float = param(8.545594, unit="deg", doc="home longitude (WGS-84)", check=in_range(-180.0, 180.0))
    # The barometer's ISA troposphere: a home outside it fails at the first baro sample.
    alt_msl_m: float = param(488.0, unit="m", doc="home altitude above mean sea level",
                             check=in_range(-1000.0, 11000.0))


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ItemSpec:
    """One inline mission item; positions either local (north/east of home) or geodetic."""

    command: str = param(unit="1", doc="mission command", check=one_of(*_ITEM_COMMANDS))
    north_m: float | None = param(None, unit="m", doc="position north of home", check=config.finite())
    east_m: float | None = param(None, unit="m", doc="position east of home", check=config.finite())
    lat_deg: float | None = param(None, unit="deg", doc="latitude", check=in_range(-90.0, 90.0))
    lon_deg: float | None = param(None, unit="deg", doc="longitude", check=in_range(-180.0, 180.0))
    alt_m: float | None = param(None, unit="m", doc="altitude above home", check=config.finite())
    hold_s: float | None = param(None, unit="s", doc="waypoint hold / loiter time", check=non_negative())
    acceptance_m: float | None = param(None, unit="m", doc="waypoint acceptance radius", check=positive())
    yaw_deg: float | None = param(None, unit="deg", doc="waypoint heading (none: face the leg)",
                                  check=config.finite())
    speed_m_s: float | None = param(None, unit="m/s", doc="change_speed: horizontal speed", check=positive())
    target: int | None = param(None, unit="1", doc="jump: index of the item to jump to", check=non_negative())
    repeat: int | None = param(None, unit="1", doc="jump: repeat count (-1: forever)",
                               check=in_range(-1, 1e9))


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class MissionSpec:
    items: tuple[ItemSpec, ...] = param((), unit="1", doc="the mission items, in order")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ActionSpec:
    """One step of the timeline: ``do`` at sim time ``at_s``, or ``delay_s`` after event ``on``."""

    do: str = param(unit="1", doc="the command", check=one_of(*_ACTIONS))
    at_s: float | None = param(None, unit="s", doc="simulated time to act at", check=non_negative())
    on: str | None = param(None, unit="1", doc="scenario event to act on", check=one_of(*_EVENTS))
    item: int | None = param(None, unit="1", doc="on = item_reached: the mission item (seq)",
                             check=non_negative())
    delay_s: float = param(0.0, unit="s", doc="act this long after the event", check=non_negative())
    alt_m: float | None = param(None, unit="m", doc="takeoff: altitude above home", check=positive())
    mode: str | None = param(None, unit="1", doc="set_mode: PX4 mode name (AUTO.LOITER, POSCTL, ...)")
    speed_m_s: float | None = param(None, unit="m/s", doc="change_speed: horizontal speed", check=positive())
    value: float | None = param(None, unit="1", doc="set_param: value (in the parameter's unit)",
                                check=config.finite())
    expect: str = param("accepted", unit="1", doc="the answer the command must get",
                        check=one_of("accepted", "rejected"))
    # Last: the field's name shadows config.param inside the class body.
    param: str | None = param(None, unit="1", doc="set_param: PX4 parameter name")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class FaultTrigger:
    """A ``[[faults]]`` entry that starts on a scenario event instead of at ``start_s``."""

    on: str = param(unit="1", doc="scenario event the fault starts on", check=one_of(*_EVENTS))
    item: int | None = param(None, unit="1", doc="on = item_reached: the mission item (seq)",
                             check=non_negative())
    delay_s: float = param(0.0, unit="s", doc="start this long after the event", check=non_negative())


_TRIGGER_KEYS = ("on", "item", "delay_s")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class AssertSpec:
    """One check evaluated on the run (``[[assert]]``)."""

    check: str = param(unit="1", doc="what to check (see mavsitl.scenario.CHECKS)")
    limit: float | None = param(None, unit="the check's unit", doc="the limit the measured value is held to",
                                check=config.finite())
    name: str | None = param(None, unit="1", doc="test name in the reports (default: the check)")
    from_s: float | None = param(None, unit="s", doc="evaluate log rows from this time on",
                                 check=non_negative())
    to_s: float | None = param(None, unit="s", doc="evaluate log rows up to this time", check=non_negative())
    text: str | None = param(None, unit="1", doc="failsafe checks: a regular expression the autopilot's "
                             "message must match (default: any failsafe message)")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ScenarioSpec:
    """The top level of a scenario file (``sensors``, ``params`` and ``[[assert]]`` are read apart)."""

    name: str | None = param(None, unit="1", doc="scenario name (default: the file's stem)")
    description: str = param("", unit="1", doc="one line for the report")
    airframe: str = param("pelican", unit="1", doc="airframe preset or TOML file (relative to this file)")
    model: str | None = param(None, unit="1", doc="model level (default: the airframe's)",
                              check=one_of("base", "simple", "full"))
    seed: int = param(0, unit="1", doc="seed of every random draw", check=in_range(0, config.SEED_MAX))
    truth: bool = param(False, unit="1", doc="fly on ground truth instead of the estimator")
    home: HomeSpec = param(HomeSpec(), unit="1", doc="home: origin of NED, where the vehicle powers up")
    duration_s: float = param(unit="s", doc="time limit of the run (simulated)", check=positive())
    speed: float | str = param("max", unit="1", doc="pacing: 'max' or a factor of real time")
    end: str = param("disarmed", unit="1", doc="what ends the run", check=one_of(*_END_CONDITIONS))
    log_rate_hz: float = param(50.0, unit="Hz", doc="log rate", check=one_of(*_LOG_RATES_HZ))
    mission_file: str | None = param(None, unit="1", doc="QGC .plan or WPL 110 file (relative to this file)")
    mission: MissionSpec | None = param(None, unit="1", doc="inline mission ([[mission.items]])")
    actions: tuple[ActionSpec, ...] = param((), unit="1", doc="the timeline ([[actions]])")
    autopilot: str = param("builtin", unit="1", doc="who flies: the built-in autopilot, or an external one "
                           "over the PX4 simulator API (px4)", check=one_of("builtin", "px4"))
    wind: WindConfig = param(WindConfig(), unit="1", doc="the air: mean wind, profile, turbulence, gusts "
                             "([wind], docs/environment.md)")
    faults: tuple[FaultSpec, ...] = param((), unit="1",
                                          doc="injected faults ([[faults]], docs/environment.md)")


@dataclasses.dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario: the file's spec and everything resolved from it."""

    path: Path
    name: str
    spec: ScenarioSpec
    checks: tuple[AssertSpec, ...]
    airframe: Any  # mavsitl.physics.airframe.Airframe
    level: str
    sensors: Any  # mavsitl.sensors.config.SensorConfig
    params: Any  # mavsitl.autopilot.params.AutopilotParams
    param_overrides: tuple[tuple[str, float], ...]
    home: Any  # mavsitl.geodesy.Home
    mission: tuple[Any, ...]  # mavsitl.mission.MissionItem
    speed: float | None  # None: as fast as possible
    # Per [[faults]] entry: None (at its start_s) or the event it starts on.
    fault_triggers: tuple[FaultTrigger | None, ...] = ()
    battery: Any = None  # mavsitl.physics.battery.BatterySpec (None: the airframe voltage's default)
    # The [wind] gusts that start on an event (taken out of spec.wind), with their triggers.
    event_gusts: tuple[tuple[Any, FaultTrigger], ...] = ()

    def check_names(self) -> list[str]:
        return [c.name or c.check for c in self.checks]


# Checks ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class CheckResult:
    name: str
    check: str
    measured: float | bool | None
    limit: float | None
    unit: str
    passed: bool
    detail: str = ""
    worst_t_s: float | None = None  # when the worst (or, for a reached-at-least check, best) value was


@dataclasses.dataclass(frozen=True, slots=True)
class _CheckKind:
    unit: str
    needs_limit: bool
    windowed: bool
    doc: str
    fn: Callable[..., tuple[float | bool | None, bool, str]]


def _rows(log, spec: AssertSpec, *, from_first_arm: bool = False) -> np.ndarray:
    m = np.ones(log.n, dtype=bool)
    if spec.from_s is not None:
        m &= log.t_s >= spec.from_s - 1e-9
    if spec.to_s is not None:
        m &= log.t_s <= spec.to_s + 1e-9
    if from_first_arm:
        armed = np.nonzero(log.armed)[0]
        if armed.size:
            m[: armed[0]] = False
    return m


def _extreme(values: np.ndarray, t_s: np.ndarray, spec: AssertSpec, *,
             at_least: bool = False, lowest: bool = False) -> tuple[float | None, bool, str, float | None]:
    """The window's highest value (``lowest``: its lowest) and when it was; passed when it is within
    the limit (``at_least``: at or above it)."""
    ok = np.isfinite(values)
    if not ok.any():
        return None, False, "no log rows in the window", None
    values, t_s = values[ok], t_s[ok]
    k = int(np.argmin(values) if lowest else np.argmax(values))
    v = float(values[k])
    return v, (v >= spec.limit) if at_least else (v <= spec.limit), "", float(t_s[k])


def tilt_rad(q_nb_wxyz: np.ndarray) -> np.ndarray:
    """Angle between body z (down) and NED z per row: cos(tilt) = 1 − 2(x² + y²)."""
    q = np.asarray(q_nb_wxyz, dtype=float)
    c = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)
    return np.arccos(np.clip(c, -1.0, 1.0))


def _check_landed_near_home(scn, run, spec):
    lg = run.log
    if lg.n == 0:
        return None, False, "empty log"
    d = float(math.hypot(lg.p_ned_m[-1, 0], lg.p_ned_m[-1, 1]))
    t_end = float(lg.t_s[-1])
    # The truth, for every autopilot: at rest on the ground in the last row.
    if not bool(lg.on_ground[-1]):
        return d, False, "not landed at the end", t_end
    return d, d <= spec.limit, "", t_end


def _check_disarmed(scn, run, spec):
    lg = run.log
    disarmed = bool(lg.n) and not bool(lg.armed[-1])
    return disarmed, disarmed, "" if disarmed else "still armed at the end"


def _check_items(scn, run, spec):
    expected = expected_items(scn.mission)
    if not expected:
        return 0.0, False, "the scenario has no mission"
    got = sorted(s for s in run.items_reached if s in expected)
    missing = [s for s in expected if s not in run.items_reached]
    detail = f"{len(got)} of {len(expected)} reached" + (f"; missing {missing}" if missing else "")
    return float(len(got)), not missing, detail


def _check_max_alt(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec)
    return _extreme(-lg.p_ned_m[m, 2], lg.t_s[m], spec)


def _check_min_alt(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec)
    return _extreme(-lg.p_ned_m[m, 2], lg.t_s[m], spec, at_least=True, lowest=True)


def _check_max_tilt(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec)
    return _extreme(np.degrees(tilt_rad(lg.q_nb_wxyz[m])), lg.t_s[m], spec)


def _check_path_error(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec)
    segs = planned_path_ne_m(scn.mission, scn.home)
    return _extreme(distance_to_path_m(lg.p_ned_m[m, :2], segs), lg.t_s[m], spec)


def _check_tracking(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec, from_first_arm=True)
    d = np.hypot(*(lg.p_ned_m[m, :2] - lg.sp_p_ned_m[m, :2]).T)
    return _extreme(d, lg.t_s[m], spec)


def _check_speed(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec)
    return _extreme(np.hypot(lg.v_ned_m_s[m, 0], lg.v_ned_m_s[m, 1]), lg.t_s[m], spec)


def _check_speed_reached(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec)
    return _extreme(np.hypot(lg.v_ned_m_s[m, 0], lg.v_ned_m_s[m, 1]), lg.t_s[m], spec, at_least=True)


def _check_airborne(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec)
    if m.sum() < 2:
        return None, False, "fewer than two log rows in the window", None
    # Each row stands for the log period up to the next one.
    dt_s = 1.0 / scn.spec.log_rate_hz
    air = ~lg.on_ground[m].astype(bool)
    v = float(air.sum() * dt_s)
    first = float(lg.t_s[m][air][0]) if air.any() else None
    return v, v >= spec.limit - 1e-9, "", first


def _check_touchdown(scn, run, spec):
    if not run.touchdowns:
        return None, False, "no touchdown", None
    worst = max(run.touchdowns, key=lambda td: td["speed_m_s"])
    v = worst["speed_m_s"]
    return v, v <= spec.limit, f"{len(run.touchdowns)} touchdown(s)", worst["t_s"]


def _check_no_crash(scn, run, spec):
    n = sum(1 for td in run.touchdowns if td["crashed"])
    if run.outcome is RunEnd.DIVERGED:
        return float(n), False, f"physics diverged: {run.failure}", run.t_end_s
    if n:
        first = next(td for td in run.touchdowns if td["crashed"])
        return (float(n), False, f"crashed at t = {first['t_s']:.3f} s, {first['speed_m_s']:.2f} m/s",
                first["t_s"])
    return 0.0, True, ""


def is_failsafe_event(ev: Mapping[str, Any], pattern: str | None = None) -> bool:
    """A STATUSTEXT that reports a failsafe: ``pattern`` when given, else one that says so (PX4's
    "Failsafe activated" with every failsafe action). Not every CRITICAL message: "Arming denied" is
    one, and a motor failure with COM_ACT_FAIL_ACT 0 is a warning that triggers nothing."""
    if pattern is not None:
        return re.search(pattern, ev["text"]) is not None
    return "failsafe" in ev["text"].lower()


def _failsafe_reference_s(run, spec) -> float:
    """from_s, else when the first fault began, else 0."""
    if spec.from_s is not None:
        return spec.from_s
    return min((f["start_s"] for f in run.faults), default=0.0)


def _check_failsafe_within(scn, run, spec):
    t0 = _failsafe_reference_s(run, spec)
    hi = math.inf if spec.to_s is None else spec.to_s + 1e-9
    after = [e for e in run.events if t0 - 1e-9 <= e["t_s"] <= hi and is_failsafe_event(e, spec.text)]
    if not after:
        return None, False, f"no failsafe after t = {t0:.3f} s", None
    first = after[0]
    v = first["t_s"] - t0
    return v, v <= spec.limit, f"{first['text']!r} at t = {first['t_s']:.3f} s", first["t_s"]


def _check_no_failsafe(scn, run, spec):
    lo = -math.inf if spec.from_s is None else spec.from_s - 1e-9
    hi = math.inf if spec.to_s is None else spec.to_s + 1e-9
    hits = [e for e in run.events if lo <= e["t_s"] <= hi and is_failsafe_event(e, spec.text)]
    if hits:
        return False, False, f"{hits[0]['text']!r} at t = {hits[0]['t_s']:.3f} s", hits[0]["t_s"]
    return True, True, ""


def _check_finished(scn, run, spec):
    if run.finished_s is None:
        return None, False, f"did not finish: {run.outcome.value}", run.t_end_s
    return run.finished_s, run.finished_s <= spec.limit, f"end condition '{scn.spec.end}'", run.finished_s


def _check_ekf_rms(scn, run, spec):
    lg = run.log
    m = _rows(lg, spec, from_first_arm=True)
    if not m.any():
        return None, False, "no log rows in the window", None
    e2 = np.sum((lg.est_p_ned_m[m] - lg.p_ned_m[m]) ** 2, axis=1)
    v = float(np.sqrt(np.mean(e2)))
    # An RMS has no one worst instant; the largest error is where to look.
    return v, v <= spec.limit, "", float(lg.t_s[m][int(np.argmax(e2))])


CHECKS: Mapping[str, _CheckKind] = types.MappingProxyType({
    "no_crash": _CheckKind("crashes", False, False, "no touchdown faster than the airframe's crash speed, "
                           "no divergence", _check_no_crash),
    "disarmed_at_end": _CheckKind("1", False, False, "disarmed in the last log row", _check_disarmed),
    "all_items_reached": _CheckKind("items", False, False, "every mission item reached (DO_JUMP "
                                    "excluded; RTL/LAND: landed while it was current)", _check_items),
    "landed_within_m_of_home": _CheckKind("m", True, False, "landed, horizontally this close to home",
                                          _check_landed_near_home),
    "finished_before_s": _CheckKind("s", True, False, "the end condition held by this time", _check_finished),
    "max_altitude_m": _CheckKind("m", True, True, "altitude above home (truth)", _check_max_alt),
    "min_altitude_m": _CheckKind("m", True, True, "lowest altitude above home in the window (truth); at "
                                 "least the limit", _check_min_alt),
    "max_tilt_deg": _CheckKind("deg", True, True, "tilt of body z from vertical (truth)", _check_max_tilt),
    "max_horizontal_error_m": _CheckKind("m", True, True, "horizontal distance from the planned path",
                                         _check_path_error),
    "max_tracking_error_m": _CheckKind("m", True, True, "horizontal distance from the position setpoint, "
                                       "from arming on", _check_tracking),
    "max_horizontal_speed_m_s": _CheckKind("m/s", True, True, "ground speed (truth)", _check_speed),
    "reached_horizontal_speed_m_s": _CheckKind("m/s", True, True, "highest ground speed in the window "
                                               "(truth); at least the limit", _check_speed_reached),
    "min_airborne_s": _CheckKind("s", True, True, "time in the air within the window (truth); at least "
                                 "the limit", _check_airborne),
    "failsafe_within_s": _CheckKind("s", True, True, "the first failsafe message came this soon after "
                                    "from_s (default: the first fault's start)", _check_failsafe_within),
    "no_failsafe": _CheckKind("1", False, True, "no failsafe message in the window", _check_no_failsafe),
    "max_touchdown_speed_m_s": _CheckKind("m/s", True, False, "fastest touchdown (vertical speed)",
                                          _check_touchdown),
    "estimator_position_rms_m": _CheckKind("m", True, True, "RMS of |estimated − true position|, "
                                           "from arming on", _check_ekf_rms),
})


def expected_items(mission: Sequence[Any]) -> list[int]:
    """The seqs :func:`all_items_reached` expects: every item but DO_JUMP."""
    from pymavlink.dialects.v20 import common as mav

    return [it.seq for it in mission if it.command != mav.MAV_CMD_DO_JUMP]


def planned_path_ne_m(mission: Sequence[Any], home: Any) -> np.ndarray:
    """The planned horizontal path as segments (M, 2, 2) [[n0, e0], [n1, e1]], in m from home.

    It starts at home; an item with a position adds a leg to it, RTL a leg back home; takeoff and
    land without a position stay where the vehicle is; DO_JUMP adds the leg back to its target.
    Without a mission the path is home itself (a zero-length segment): the check is then the
    distance from home.
    """
    from pymavlink.dialects.v20 import common as mav

    from mavsitl.geodesy import LocalFrame

    frame = LocalFrame(home)

    def pos(it) -> tuple[float, float] | None:
        if it.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return (0.0, 0.0)
        if not it.is_nav or not it.has_position:
            return None
        n, e, _ = frame.to_ned(it.lat_deg, it.lon_deg, home.alt_msl_m)
        return (n, e)

    def first_pos_from(k: int) -> tuple[float, float] | None:
        for it in mission[k:]:
            p = pos(it)
            if p is not None:
                return p
        return None

    cur = (0.0, 0.0)
    segs = [(cur, cur)]
    for it in mission:
        if it.command == mav.MAV_CMD_DO_JUMP:
            p = first_pos_from(int(it.param1))
            if p is not None:
                segs.append((cur, p))
            continue
        p = pos(it)
        if p is not None:
            segs.append((cur, p))
            cur = p
    return np.array(segs, dtype=float)


def distance_to_path_m(points_ne: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Horizontal distance of each point (N, 2) to the nearest of the segments (M, 2, 2)."""
    p = np.asarray(points_ne, dtype=float)[:, None, :]
    a, b = segments[None, :, 0, :], segments[None, :, 1, :]
    ab = b - a
    den = np.sum(ab * ab, axis=2)
    s = np.where(den > 0, np.sum((p - a) * ab, axis=2) / np.where(den > 0, den, 1.0), 0.0)
    q = a + np.clip(s, 0.0, 1.0)[..., None] * ab
    d = np.sqrt(np.sum((p - q) ** 2, axis=2))
    return d.min(axis=1) if d.size else np.zeros(p.shape[0])


# Loading ---------------------------------------------------------------------------------------------


def _err(file: str, where: str, what: str) -> ConfigError:
    return ConfigError(f"{file}: field '{where}': {what}")


def _rel(base: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ConfigError naming the file and the field."""
    from mavsitl.autopilot.params import ParamError, ParameterStore, default_params
    from mavsitl.geodesy import Home
    from mavsitl.physics.airframe import load_airframe, preset_names
    from mavsitl.sensors.config import SensorConfig, load_sensor_config

    p = Path(path)
    file = str(p)
    table = dict(config.load_toml(p))
    base = p.parent
    known = {f.name for f in dataclasses.fields(ScenarioSpec)} | {"assert", "params", "sensors", "battery"}
    unknown = sorted(set(table) - known)
    if unknown:
        raise _err(file, unknown[0], f"unknown key (expected one of: {', '.join(sorted(known))})")
    raw_asserts = table.pop("assert", [])
    raw_params = table.pop("params", {})
    raw_sensors = table.pop("sensors", None)
    raw_battery = table.pop("battery", {})
    triggers = _fault_triggers(table, file)
    gust_triggers = _gust_triggers(table, file)
    spec: ScenarioSpec = config.build(ScenarioSpec, table, file=file)
    # Gusts on an event join the air when the event comes (the monitor adds them), not at t = 0.
    event_gusts = tuple((g, trig) for g, trig in zip(spec.wind.gusts, gust_triggers or (None,) * len(
        spec.wind.gusts), strict=True) if trig is not None)
    if event_gusts:
        timed = tuple(g for g, trig in zip(spec.wind.gusts, gust_triggers, strict=True) if trig is None)
        spec = dataclasses.replace(spec, wind=dataclasses.replace(spec.wind, gusts=timed))

    speed = _scenario_speed(spec.speed, file)
    try:
        home = Home(spec.home.lat_deg, spec.home.lon_deg, spec.home.alt_msl_m)
    except ValueError as exc:
        raise ConfigError(f"{file}: home: {exc}") from None

    af_name = spec.airframe
    try:
        airframe = load_airframe(af_name if af_name in preset_names() else _rel(base, af_name))
    except ConfigError as exc:
        raise _err(file, "airframe", str(exc)) from None
    if airframe.thrust_to_weight <= 1.0:
        # A scenario on such an airframe can only time out on the ground; refuse it as the bad input it is.
        raise _err(file, "airframe", f"'{af_name}': thrust-to-weight ratio {airframe.thrust_to_weight:.3f} "
                                     "<= 1: its rotors cannot lift its weight")
    level = spec.model or airframe.model
    battery = _battery_spec(raw_battery, airframe, file)

    if raw_sensors is None:
        sensors = load_sensor_config(None)
    elif isinstance(raw_sensors, str):
        sensors = load_sensor_config(_rel(base, raw_sensors))
    elif isinstance(raw_sensors, Mapping):
        sensors = config.build(SensorConfig, raw_sensors, file=file, prefix="sensors")
    else:
        raise _err(file, "sensors", f"expected a file name or a table, got {raw_sensors!r}")

    if not isinstance(raw_params, Mapping):
        raise _err(file, "params", f"expected a table of PX4 parameter names, got {raw_params!r}")
    store = ParameterStore(default_params(airframe, level))
    overrides = []
    for name, value in raw_params.items():
        try:
            overrides.append((name, store.set(name, value, check_order=False)))
        except ParamError as exc:
            raise _err(file, f"params.{name}", str(exc)) from None
    try:
        store.check_order()  # the table as a whole, in whatever order the file lists it
    except ParamError as exc:
        raise _err(file, "params", str(exc)) from None

    mission = _load_mission(spec, file, base, home)
    _check_actions(spec, store, mission, file)
    _check_fault_triggers(spec, triggers, mission, file)
    for k, trig in enumerate(gust_triggers):
        if trig is not None:
            _check_item_trigger(trig.on, trig.item, mission, file, f"wind.gusts[{k}]")

    checks = _load_asserts(raw_asserts, spec, mission, file)
    return Scenario(
        path=p,
        name=spec.name or p.stem,
        spec=spec,
        checks=checks,
        airframe=airframe,
        level=level,
        sensors=sensors,
        params=store.values,
        param_overrides=tuple(overrides),
        home=home,
        mission=tuple(mission),
        speed=speed,
        fault_triggers=triggers,
        battery=battery,
        event_gusts=event_gusts,
    )


def _scenario_speed(value: float | str, file: str) -> float | None:
    if isinstance(value, str):
        if value.strip().lower() == "max":
            return None
    elif config.SPEED_MIN <= value <= config.SPEED_MAX:
        return float(value)
    raise _err(file, "speed", f"expected a positive number or 'max' (a factor from {config.SPEED_MIN:g} to "
                              f"{config.SPEED_MAX:g}), got {value!r}")


def _load_mission(spec: ScenarioSpec, file: str, base: Path, home: Any) -> list:
    from mavsitl.mission import MissionError, load_mission_file, validate_mission

    if spec.mission_file is not None and spec.mission is not None:
        raise _err(file, "mission", "give either mission_file or [[mission.items]], not both")
    if spec.mission_file is not None:
        path = _rel(base, spec.mission_file)
        try:
            config.read_text(path)  # a directory, a binary file: one line here, not the loader's OSError
            return load_mission_file(path)
        except ConfigError as exc:
            raise _err(file, "mission_file", str(exc)) from None
        except MissionError as exc:
            raise _err(file, "mission_file", exc.problem if exc.index is None else str(exc)) from None
        except (ValueError, TypeError, KeyError, AttributeError, IndexError) as exc:
            # A .plan whose fields have the wrong types: the loader trusts them.
            raise _err(file, "mission_file", f"{path}: not a mission file mavsitl can read "
                                             f"({type(exc).__name__}: {exc})") from None
    if spec.mission is None:
        return []
    items = [_item(i, it, file, home) for i, it in enumerate(spec.mission.items)]
    try:
        return validate_mission(items)
    except MissionError as exc:
        where = f"mission.items[{exc.index}]" if exc.index is not None else "mission.items"
        raise _err(file, where, exc.problem) from None


def _item(i: int, it: ItemSpec, file: str, home: Any):
    from pymavlink.dialects.v20 import common as mav

    from mavsitl.geodesy import LocalFrame
    from mavsitl.mission import MissionItem

    where = f"mission.items[{i}]"
    local = (it.north_m, it.east_m)
    geo = (it.lat_deg, it.lon_deg)
    for pair, names in ((local, ("north_m", "east_m")), (geo, ("lat_deg", "lon_deg"))):
        if (pair[0] is None) != (pair[1] is None):
            given, other = (names[0], names[1]) if pair[0] is not None else (names[1], names[0])
            raise _err(file, f"{where}.{other}", f"missing (given {given}: a position needs both)")
    if all(v is not None for v in local) and all(v is not None for v in geo):
        raise _err(file, f"{where}.lat_deg", "give north_m/east_m or lat_deg/lon_deg, not both")
    has_pos = all(v is not None for v in local) or all(v is not None for v in geo)
    lat = lon = 0.0
    if all(v is not None for v in local):
        lat, lon, _ = LocalFrame(home).to_geodetic(it.north_m, it.east_m, 0.0)
    elif has_pos:
        lat, lon = it.lat_deg, it.lon_deg

    allowed = {
        "takeoff": {"alt_m", "north_m", "east_m", "lat_deg", "lon_deg"},
        "waypoint": {"alt_m", "north_m", "east_m", "lat_deg", "lon_deg", "hold_s", "acceptance_m", "yaw_deg"},
        "loiter_time": {"alt_m", "north_m", "east_m", "lat_deg", "lon_deg", "hold_s"},
        "loiter_unlim": {"alt_m", "north_m", "east_m", "lat_deg", "lon_deg"},
        "land": {"north_m", "east_m", "lat_deg", "lon_deg"},
        "rtl": set(),
        "change_speed": {"speed_m_s"},
        "jump": {"target", "repeat"},
    }[it.command]
    for f in dataclasses.fields(ItemSpec):
        if f.name != "command" and getattr(it, f.name) is not None and f.name not in allowed:
            raise _err(file, f"{where}.{f.name}", f"not used by a '{it.command}' item "
                       f"(it takes: {', '.join(sorted(allowed)) or 'nothing'})")
    required = {
        "waypoint": ("alt_m", "position"),
        "loiter_time": ("alt_m", "position", "hold_s"),
        "loiter_unlim": ("alt_m", "position"),
        "takeoff": ("alt_m",),
        "change_speed": ("speed_m_s",),
        "jump": ("target", "repeat"),
    }.get(it.command, ())
    for r in required:
        if r == "position" and not has_pos:
            raise _err(file, f"{where}.north_m", f"missing: a '{it.command}' item needs north_m/east_m "
                       "or lat_deg/lon_deg")
        if r != "position" and getattr(it, r) is None:
            raise _err(file, f"{where}.{r}", f"missing: a '{it.command}' item needs it")

    if it.command == "takeoff" and not it.alt_m > 0:
        raise _err(file, f"{where}.alt_m", f"a takeoff altitude must be above home (> 0 m), got {it.alt_m}")
    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    nan = math.nan
    e7 = (int(round(lat * 1e7)), int(round(lon * 1e7)))
    if it.command == "takeoff":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, nan, *e7, it.alt_m)
    if it.command == "waypoint":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_WAYPOINT, it.hold_s or 0.0, it.acceptance_m or 0.0, 0.0,
                           nan if it.yaw_deg is None else it.yaw_deg, *e7, it.alt_m)
    if it.command == "loiter_time":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_LOITER_TIME, it.hold_s, 0.0, 0.0, nan, *e7, it.alt_m)
    if it.command == "loiter_unlim":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_LOITER_UNLIM, 0.0, 0.0, 0.0, nan, *e7, it.alt_m)
    if it.command == "land":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, nan, *e7, 0.0)
    if it.command == "rtl":
        return MissionItem.return_to_launch(i)
    if it.command == "change_speed":
        return MissionItem.change_speed(i, it.speed_m_s)
    return MissionItem.jump(i, it.target, it.repeat)


def _spec_fields(spec: Any) -> dict:
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}


def _battery_spec(raw: Any, airframe: Any, file: str) -> Any:
    """The ``[battery]`` table: BatterySpec fields over the airframe's own pack (its file's, else the
    cells for its voltage and the defaults)."""
    from mavsitl.physics.battery import BatterySpec, spec_for_airframe

    if not isinstance(raw, Mapping):
        raise _err(file, "battery", f"expected a table of battery fields, got {raw!r}")
    default = spec_for_airframe(airframe)
    return config.build(BatterySpec, {**_spec_fields(default), **raw}, file=file, prefix="battery")


def _fault_triggers(table: dict, file: str) -> tuple[FaultTrigger | None, ...]:
    """Take ``on`` / ``item`` / ``delay_s`` out of each ``[[faults]]`` table (the rest is a FaultSpec)."""
    return _take_triggers(table, "faults", file, "faults")


def _gust_triggers(table: dict, file: str) -> tuple[FaultTrigger | None, ...]:
    """The same for the ``[wind]`` table's gusts: a gust at a time, or on an event (start_s then 0)."""
    wind = table.get("wind")
    if not isinstance(wind, Mapping):
        return ()
    wind = dict(wind)
    triggers = _take_triggers(wind, "gusts", file, "wind.gusts", start_default=True)
    table["wind"] = wind
    return triggers


def _take_triggers(table: dict, key: str, file: str, where: str, *,
                   start_default: bool = False) -> tuple[FaultTrigger | None, ...]:
    raw = table.get(key)
    if not isinstance(raw, list):
        return ()
    out: list[FaultTrigger | None] = []
    cleaned = []
    for k, t in enumerate(raw):
        if not isinstance(t, Mapping):
            return ()  # config.build names what is wrong with it
        t = dict(t)
        trig = {name: t.pop(name) for name in _TRIGGER_KEYS if name in t}
        if trig:
            if "start_s" in t:
                raise _err(file, f"{where}[{k}].start_s", "give either start_s (a time) or on (an event: "
                           + ", ".join(_EVENTS) + "), not both")
            if start_default:
                t["start_s"] = 0.0  # replaced by the event's time + delay_s when it comes
            out.append(config.build(FaultTrigger, trig, file=file, prefix=f"{where}[{k}]"))
        else:
            out.append(None)
        cleaned.append(t)
    table[key] = cleaned
    return tuple(out)


def _check_fault_triggers(spec: ScenarioSpec, triggers: Sequence[FaultTrigger | None], mission: list,
                          file: str) -> None:
    for k, trig in enumerate(triggers):
        if trig is None:
            continue
        _check_item_trigger(trig.on, trig.item, mission, file, f"faults[{k}]")


def _check_item_trigger(on: str | None, item: int | None, mission: list, file: str, where: str) -> None:
    """``item`` goes with ``on = "item_reached"`` and names an item the mission reaches."""
    if on == "item_reached":
        if item is None:
            raise _err(file, f"{where}.item", "missing: on = 'item_reached' needs the item's seq")
        if item not in expected_items(mission):
            raise _err(file, f"{where}.item", f"the mission has no reachable item {item} "
                       f"(items: {expected_items(mission)})")
    elif item is not None:
        raise _err(file, f"{where}.item", "only with on = 'item_reached'")


def _check_actions(spec: ScenarioSpec, store: Any, mission: list, file: str) -> None:
    from mavsitl.autopilot.modes import FlightMode
    from mavsitl.autopilot.params import ParamError

    needs = {"takeoff": set(), "set_mode": {"mode"}, "change_speed": {"speed_m_s"},
             "set_param": {"param", "value"}}
    optional = {"takeoff": {"alt_m"}}
    payload = ("alt_m", "mode", "speed_m_s", "param", "value")
    for i, a in enumerate(spec.actions):
        where = f"actions[{i}]"
        if (a.at_s is None) == (a.on is None):
            raise _err(file, f"{where}.at_s", "give exactly one of at_s (a time) or on (an event: "
                       + ", ".join(_EVENTS) + ")")
        if a.at_s is not None and a.at_s >= spec.duration_s:
            raise _err(file, f"{where}.at_s", f"{a.at_s} s is not before duration_s = {spec.duration_s} s")
        if a.at_s is not None and a.delay_s:
            raise _err(file, f"{where}.delay_s", "only with on (at_s is already a time)")
        _check_item_trigger(a.on, a.item, mission, file, where)
        if a.do == "start_mission" and not mission:
            raise _err(file, f"{where}.do", "start_mission, but the scenario has no mission")
        wanted = needs.get(a.do, set())
        for name in payload:
            v = getattr(a, name)
            if name in wanted and v is None:
                raise _err(file, f"{where}.{name}", f"missing: '{a.do}' needs it")
            if v is not None and name not in wanted and name not in optional.get(a.do, set()):
                raise _err(file, f"{where}.{name}", f"not used by '{a.do}'")
        if a.do == "set_mode":
            try:
                FlightMode.from_name(a.mode)
            except ValueError as exc:
                raise _err(file, f"{where}.mode", str(exc)) from None
        if a.do == "set_param":
            try:
                store.get(a.param)
                probe = type(store)(store.values)  # check the value without changing the scenario's
                probe.set(a.param, a.value)
            except ParamError as exc:
                raise _err(file, f"{where}.param", str(exc)) from None


def _load_asserts(raw: Any, spec: ScenarioSpec, mission: list, file: str) -> tuple[AssertSpec, ...]:
    if not isinstance(raw, list) or not all(isinstance(t, Mapping) for t in raw):
        raise _err(file, "assert", "expected [[assert]] tables")
    out = []
    seen: dict[str, int] = {}
    for i, t in enumerate(raw):
        where = f"assert[{i}]"
        a: AssertSpec = config.build(AssertSpec, t, file=file, prefix=where)
        kind = CHECKS.get(a.check)
        if kind is None:
            raise _err(file, f"{where}.check", f"unknown check {a.check!r} (expected one of: "
                       + ", ".join(CHECKS) + ")")
        if kind.needs_limit and a.limit is None:
            raise _err(file, f"{where}.limit", f"missing: '{a.check}' needs a limit in {kind.unit}")
        if not kind.needs_limit and a.limit is not None:
            raise _err(file, f"{where}.limit", f"'{a.check}' takes no limit")
        if not kind.windowed and (a.from_s is not None or a.to_s is not None):
            raise _err(file, f"{where}.from_s", f"'{a.check}' is not evaluated over a time window")
        if a.from_s is not None and a.to_s is not None and a.to_s < a.from_s:
            raise _err(file, f"{where}.to_s", f"{a.to_s} s is before from_s = {a.from_s} s")
        if a.text is not None:
            if a.check not in ("failsafe_within_s", "no_failsafe"):
                raise _err(file, f"{where}.text", f"'{a.check}' takes no text (only the failsafe checks)")
            try:
                re.compile(a.text)
            except re.error as exc:
                raise _err(file, f"{where}.text", f"not a regular expression: {exc}") from None
        if a.check == "all_items_reached" and not mission:
            raise _err(file, f"{where}.check", "all_items_reached, but the scenario has no mission")
        name = a.name or a.check
        if name in seen or name == "run":
            why = (f"test name {name!r} is already used by assert[{seen[name]}]" if name in seen
                   else "'run' is the name of the run's own testcase")
            raise _err(file, f"{where}.name", why)
        seen[name] = i
        out.append(a)
    return tuple(out)


# Running ---------------------------------------------------------------------------------------------


class RunEnd(enum.Enum):
    """How a scenario run ended."""

    COMPLETED = "completed"
    TIME_LIMIT = "time limit reached before the end condition"
    CRASHED = "the vehicle crashed"
    DIVERGED = "the physics diverged"
    AUTOPILOT_FAILED = "the external autopilot failed"
    STOPPED = "stopped before its end (SIGTERM or Ctrl-C)"


@dataclasses.dataclass(slots=True)
class ActionRecord:
    index: int
    do: str
    trigger: str
    expect: str
    due_s: float | None = None
    fired_s: float | None = None
    accepted: bool | None = None
    reason: str = ""
    pending: Any = None  # an external autopilot's answer still in flight (link.gcs_client.Pending)

    @property
    def as_expected(self) -> bool:
        return self.accepted is not None and self.accepted == (self.expect == "accepted")


@dataclasses.dataclass(frozen=True, slots=True)
class RunResult:
    outcome: RunEnd
    failure: str  # why, when not completed
    t_end_s: float  # simulated time at the stop (the log's last row)
    finished_s: float | None  # when the end condition first held
    wall_s: float
    seed: int
    speed: float | None
    physics_steps: int
    log: Any  # mavsitl.engine.simulator.SimLog
    actions: tuple[ActionRecord, ...]
    events: tuple[dict, ...]  # autopilot STATUSTEXTs {t_s, severity, text}
    milestones: dict[str, float]  # first time of each scenario event
    items_reached: dict[int, float]  # seq → first time reached
    touchdowns: tuple[dict, ...]  # {t_s, speed_m_s, crashed}
    faults: tuple[dict, ...] = ()  # {index, unit, kind, instance, start_s, trigger}, in start order
    gusts: tuple[dict, ...] = ()  # gusts started by an event: {start_s, duration_s, peak_m_s, from_deg}

    @property
    def real_time_factor(self) -> float:
        return self.t_end_s / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def completed(self) -> bool:
        return self.outcome is RunEnd.COMPLETED

    def run_problems(self) -> list[str]:
        """Why the run itself failed (empty: it completed and every action got its expected answer)."""
        out = [] if self.completed else [self.outcome.value + (f": {self.failure}" if self.failure else "")]
        for a in self.actions:
            if a.fired_s is None:
                out.append(f"action {a.index} ({a.do} {a.trigger}) never fired")
            elif a.accepted is None:
                out.append(f"action {a.index} ({a.do} {a.trigger}) at t = {a.fired_s:.3f} s: never answered")
            elif not a.as_expected:
                got = "accepted" if a.accepted else f"rejected ({a.reason})"
                out.append(f"action {a.index} ({a.do} {a.trigger}) at t = {a.fired_s:.3f} s: expected "
                           f"{a.expect}, {got}")
        return out


def _trigger_text(a: ActionSpec) -> str:
    if a.at_s is not None:
        return f"at {a.at_s:g} s"
    ev = f"item_reached {a.item}" if a.on == "item_reached" else a.on
    return f"on {ev}" + (f" + {a.delay_s:g} s" if a.delay_s else "")


def _fire(ap: Any, a: ActionSpec) -> Any:
    """The action's command; its answer as (accepted, reason), or a Pending an external autopilot
    answers later."""
    from mavsitl.autopilot.params import ParamError

    if a.do == "arm":
        r = ap.arm()
    elif a.do == "disarm":
        r = ap.disarm()
    elif a.do == "terminate":
        # Flight termination (PX4's kill switch): motors off wherever the vehicle is.
        r = ap.disarm(force=True)
    elif a.do == "takeoff":
        r = ap.takeoff(a.alt_m)
    elif a.do == "start_mission":
        r = ap.start_mission()
    elif a.do == "set_mode":
        r = ap.set_mode(a.mode)
    elif a.do == "land":
        r = ap.land()
    elif a.do == "rtl":
        r = ap.return_to_launch()
    elif a.do == "hold":
        r = ap.hold()
    elif a.do == "change_speed":
        r = ap.change_speed(a.speed_m_s)
    else:
        try:
            r = ap.params.set(a.param, a.value)
        except ParamError as exc:
            return False, str(exc)
        return r if hasattr(r, "resolve") else (True, "")
    return r if hasattr(r, "resolve") else (bool(r[0]), str(r[1]))


class _Monitor:
    """The per-tick hook: scenario events, actions, crash and end detection."""

    def __init__(self, scn: Scenario, sim: Any, ap: Any, faults: Sequence[dict] = ()) -> None:
        from pymavlink.dialects.v20 import common as mav

        self.scn = scn
        self.engine = sim
        self.faults: list[dict] = list(faults)
        triggers = scn.fault_triggers or (None,) * len(scn.spec.faults)
        self._event_faults = [(k, spec, trig) for k, (spec, trig)
                              in enumerate(zip(scn.spec.faults, triggers, strict=True)) if trig is not None]
        self._event_gusts = list(scn.event_gusts)
        self.gusts: list[dict] = []  # the event gusts as they started
        self.end = scn.spec.end
        self.every = int(round(250.0 / scn.spec.log_rate_hz))
        self.actions = [ActionRecord(i, a.do, _trigger_text(a), a.expect)
                        for i, a in enumerate(scn.spec.actions)]
        for rec, a in zip(self.actions, scn.spec.actions, strict=True):
            if a.at_s is not None:
                rec.due_s = a.at_s
        self.events: list[dict] = []
        self.milestones: dict[str, float] = {}
        self.items: dict[int, float] = {}
        self.finished_s: float | None = None
        self.crash_s: float | None = None
        self.ap = ap  # the built-in Autopilot, or an external one's telemetry view (_RemoteAutopilot)
        self._armed, self._landed, self._mode = ap.armed, ap.landed, ap.mode
        self._mstate = ap.mission_state
        self._reached = ap.mission_reached
        self._terminal = frozenset({mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_NAV_LAND})

    def _mark(self, name: str, t_s: float) -> None:
        if name in self.milestones:
            return
        self.milestones[name] = t_s
        for rec, a in zip(self.actions, self.scn.spec.actions, strict=True):
            if rec.due_s is None and a.on == name:
                rec.due_s = t_s + a.delay_s
        self._start_faults(name, None, t_s)

    def _start_faults(self, event: str, item: int | None, t_s: float) -> None:
        """Inject the faults waiting on this event (each once), starting ``delay_s`` after it."""
        waiting = []
        for k, spec, trig in self._event_faults:
            if trig.on == event and trig.item == item:
                start = dataclasses.replace(spec, start_s=t_s + trig.delay_s)
                self.engine.inject_fault(start)
                on = f"item_reached {item}" if item is not None else event
                self.faults.append(_fault_record(k, start, f"on {on}" + (
                    f" + {trig.delay_s:g} s" if trig.delay_s else "")))
            else:
                waiting.append((k, spec, trig))
        self._event_faults = waiting
        gusts = []
        for gust, trig in self._event_gusts:
            if trig.on == event and trig.item == item:
                start = dataclasses.replace(gust, start_s=t_s + trig.delay_s)
                self.engine.add_gust(start)
                self.gusts.append({"start_s": start.start_s, "duration_s": start.duration_s,
                                   "peak_m_s": start.peak_m_s, "from_deg": start.from_deg})
            else:
                gusts.append((gust, trig))
        self._event_gusts = gusts

    def _item(self, seq: int, t_s: float) -> None:
        if seq in self.items:
            return
        self.items[seq] = t_s
        self.milestones.setdefault(f"item_reached {seq}", t_s)
        for rec, a in zip(self.actions, self.scn.spec.actions, strict=True):
            if rec.due_s is None and a.on == "item_reached" and a.item == seq:
                rec.due_s = t_s + a.delay_s
        self._start_faults("item_reached", seq, t_s)

    def _end_holds(self, sim: Any) -> bool:
        if self.end == "duration" or self.end not in self.milestones:
            return False
        if self.end == "disarmed":
            # Disarmed in the air (terminate) is not the end: the fall and its touchdown are.
            return not self.ap.armed and sim.vehicle.on_ground
        return True

    def __call__(self, sim: Any) -> None:
        t_s = sim.t_us * 1e-6
        # An action can cause an event at once (arm → armed): observe again after firing, so the
        # actions waiting on it are due at this tick, as `delay_s` after the event says.
        self._observe(sim, t_s)
        self._resolve(t_s)
        while self._fire_due(self.ap, t_s):
            self._observe(sim, t_s)
        if self.crash_s is None and sim.vehicle.crashed:
            self.crash_s = t_s
        if self.finished_s is None and self._end_holds(sim):
            self.finished_s = t_s
        if (self.crash_s is not None or self.finished_s is not None) and sim.ticks % self.every == 0:
            sim.stop()

    def _fire_due(self, ap: Any, t_s: float) -> bool:
        fired = False
        for rec, a in zip(self.actions, self.scn.spec.actions, strict=True):
            if rec.fired_s is None and rec.due_s is not None and t_s >= rec.due_s - 1e-9:
                rec.fired_s = t_s
                answer = _fire(ap, a)
                if hasattr(answer, "resolve"):
                    rec.pending = answer
                else:
                    rec.accepted, rec.reason = answer
                fired = True
        return fired

    def _resolve(self, t_s: float) -> None:
        """The answers of an external autopilot that arrived since the last block."""
        for rec in self.actions:
            p = rec.pending
            if p is not None and p.accepted is not None:
                rec.accepted, rec.reason, rec.pending = p.accepted, p.reason, None

    def _observe(self, sim: Any, t_s: float) -> None:
        from mavsitl.autopilot.autopilot import MissionState
        from mavsitl.autopilot.modes import FlightMode

        ap = self.ap
        for seq, t_us in ap.pop_reached() if hasattr(ap, "pop_reached") else ():
            self._item(seq, t_us * 1e-6)
        for ev in ap.pop_events():
            self.events.append({"t_s": ev.t_us * 1e-6, "severity": int(ev.severity), "text": ev.text})
            m = _REACHED_RE.match(ev.text)
            if m:
                self._item(int(m.group(1)), ev.t_us * 1e-6)
        if ap.mission_reached != self._reached and ap.mission_reached >= 0:
            self._item(int(ap.mission_reached), t_s)
        self._reached = ap.mission_reached
        if "prearm_ok" not in self.milestones and not ap.armed and ap.prearm_check()[0]:
            self._mark("prearm_ok", t_s)
        if ap.armed and not self._armed:
            self._mark("armed", t_s)
        if self._armed and not ap.armed:
            self._mark("disarmed", t_s)
        if self._landed and not ap.landed:
            self._mark("airborne", t_s)
        if not self._landed and ap.landed:
            self._mark("landed", t_s)
            cur = ap.mission_current
            if ("mission_started" in self.milestones and 0 <= cur < len(ap.mission)
                    and ap.mission[cur].command in self._terminal):
                self._item(cur, t_s)
        if self._mode == FlightMode.AUTO_TAKEOFF and ap.mode == FlightMode.AUTO_LOITER and ap.armed:
            self._mark("takeoff_complete", t_s)
        if ap.mission_state != self._mstate:
            if ap.mission_state == MissionState.ACTIVE:
                self._mark("mission_started", t_s)
            elif ap.mission_state == MissionState.COMPLETE:
                self._mark("mission_complete", t_s)
        self._armed, self._landed, self._mode, self._mstate = ap.armed, ap.landed, ap.mode, ap.mission_state


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ExternalAutopilot:
    """How `mavsitl mission --autopilot px4` reaches an external autopilot (PX4 SITL, `mavsitl
    autopilot --hil`): its HIL link, its ground-station link, and optionally the command that starts it."""

    hil_uri: str = "tcpin:127.0.0.1:4560"  # base URI; + instance, as PX4's -i N
    instance: int = 0
    gcs_bind: tuple[str, int] | None = None  # where its telemetry comes; default 127.0.0.1:14540 + N
    command: str | None = None  # started once the HIL port is open, ended with the run
    connect_timeout_s: float = 60.0  # wall seconds for the autopilot to connect (HIL and telemetry)
    lockstep_timeout_s: float = 5.0

    @property
    def gcs_address(self) -> tuple[str, int]:
        return self.gcs_bind if self.gcs_bind is not None else ("127.0.0.1", 14540 + self.instance)


# Checks that read the built-in autopilot's own state: an external one's estimate and setpoints are not
# in the truth log.
_BUILTIN_ONLY_CHECKS = ("estimator_position_rms_m", "max_tracking_error_m")


def check_external(scn: Scenario) -> None:
    """ConfigError if the scenario asks what only the built-in autopilot can give."""
    bad = sorted({c.check for c in scn.checks if c.check in _BUILTIN_ONLY_CHECKS})
    if bad:
        raise ConfigError(f"{scn.path}: check {', '.join(bad)} needs the built-in autopilot's estimate or "
                          "setpoints; an external autopilot's are not in the truth log")
    if scn.spec.truth:
        raise ConfigError(f"{scn.path}: truth = true flies the built-in autopilot on ground truth; "
                          "an external autopilot takes HIL_STATE_QUATERNION on its own terms")


class _RemoteAutopilot:
    """An external autopilot as its telemetry shows it, with the command surface of the built-in
    :class:`~mavsitl.autopilot.autopilot.Autopilot` that the scenario's actions use; its commands
    return a :class:`~mavsitl.link.gcs_client.Pending` answered while the simulation goes on."""

    def __init__(self, client: Any, scn: Scenario) -> None:
        self.client = client
        self.mission = list(scn.mission)
        self._home_alt_msl_m = scn.home.alt_msl_m
        self._events_seen = 0
        self._reached_seen = 0
        self.params = self  # params.set(name, value), as the built-in's ParameterStore

    @property
    def armed(self) -> bool:
        return self.client.armed

    @property
    def landed(self) -> bool:
        from pymavlink.dialects.v20 import common as mav

        # Until EXTENDED_SYS_STATE says otherwise the vehicle is where it powered up: on the ground.
        return self.client.landed_state in (mav.MAV_LANDED_STATE_ON_GROUND, mav.MAV_LANDED_STATE_UNDEFINED)

    @property
    def mode(self) -> Any:
        from mavsitl.autopilot.modes import FlightMode
        from mavsitl.link.gcs import px4_mode_name

        name = px4_mode_name(self.client.custom_mode)
        try:
            return FlightMode.from_name(name) if name else None
        except ValueError:
            return None

    @property
    def mission_current(self) -> int:
        return self.client.mission_current

    @property
    def mission_reached(self) -> int:
        return self.client.reached[-1][0] if self.client.reached else -1

    @property
    def mission_state(self) -> Any:
        from mavsitl.autopilot.autopilot import MissionState
        from mavsitl.autopilot.modes import FlightMode

        said = self.client.mission_state
        if said in MissionState._value2member_map_:
            return MissionState(said)
        if not self.mission:
            return MissionState.NO_MISSION
        last = len(self.mission) - 1
        if any(seq == last for seq, _ in self.client.reached):
            return MissionState.COMPLETE
        if self.armed and self.mode == FlightMode.AUTO_MISSION:
            return MissionState.ACTIVE
        return MissionState.NOT_STARTED

    def pop_events(self) -> list:
        new = self.client.events[self._events_seen:]
        self._events_seen += len(new)
        return new

    def pop_reached(self) -> list:
        new = self.client.reached[self._reached_seen:]
        self._reached_seen += len(new)
        return new

    def prearm_check(self) -> tuple[bool, str]:
        return self.client.prearm_ok, "" if self.client.prearm_ok else "the autopilot's pre-arm checks fail"

    def _cmd(self, what: str, command: int, *params: float) -> Any:
        return self.client.command(what, command, *params)

    def arm(self, force: bool = False) -> Any:
        from mavsitl.link.gcs_client import FORCE_MAGIC, mav

        return self._cmd("arm", mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_MAGIC if force else 0)

    def disarm(self, force: bool = False) -> Any:
        from mavsitl.link.gcs_client import FORCE_MAGIC, mav

        return self._cmd("disarm", mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_MAGIC if force else 0)

    def takeoff(self, alt_m: float | None = None) -> Any:
        from mavsitl.link.gcs_client import mav

        # param7 is AMSL; NaN lets the autopilot use its own takeoff altitude (MIS_TAKEOFF_ALT).
        alt = math.nan if alt_m is None else self._home_alt_msl_m + alt_m
        return self._cmd("takeoff", mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)

    def start_mission(self) -> Any:
        from mavsitl.link.gcs_client import mav

        return self._cmd("start_mission", mav.MAV_CMD_MISSION_START, 0, 0)

    def set_mode(self, name: str) -> Any:
        from mavsitl.autopilot.modes import FlightMode
        from mavsitl.link.gcs_client import mav

        try:
            m = FlightMode.from_name(name)
        except ValueError as exc:
            return False, str(exc)
        return self._cmd(f"set_mode {m.px4_name}", mav.MAV_CMD_DO_SET_MODE,
                         mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, m.main_mode, m.sub_mode)

    def land(self) -> Any:
        from mavsitl.link.gcs_client import mav

        return self._cmd("land", mav.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    def return_to_launch(self) -> Any:
        from mavsitl.link.gcs_client import mav

        return self._cmd("rtl", mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def hold(self) -> Any:
        return self.set_mode("AUTO.LOITER")

    def change_speed(self, speed_m_s: float) -> Any:
        from mavsitl.link.gcs_client import mav

        return self._cmd("change_speed", mav.MAV_CMD_DO_CHANGE_SPEED, 1, speed_m_s, -1)

    def set(self, name: str, value: float) -> Any:
        return self.client.set_param(name, value)


def _start_autopilot(command: str, log_path: Path) -> Any:
    """The autopilot's process, its output in ``log_path``; its own session, so that ending it ends
    whatever it started too (a shell script's children, PX4's)."""
    import shlex
    import subprocess

    try:
        argv = shlex.split(command)
    except ValueError as exc:
        raise ConfigError(f"--autopilot-cmd {command!r}: {exc}") from None
    if not argv:
        raise ConfigError("--autopilot-cmd: empty command")
    out = open(log_path, "wb")  # noqa: SIM115 — closed by _stop_autopilot
    try:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    except OSError as exc:
        out.close()
        raise ConfigError(f"--autopilot-cmd {command!r}: cannot start it: {exc.strerror or exc}") from None
    proc._mavsitl_log = out  # type: ignore[attr-defined]
    return proc


def _stop_autopilot(proc: Any, timeout_s: float = 5.0) -> None:
    """SIGTERM to the autopilot's process group (it is ours: started in its own session), then SIGKILL."""
    import signal
    import subprocess

    try:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout_s)
    finally:
        proc._mavsitl_log.close()


def _tail(path: Path, n: int = 5) -> str:
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def _run_external(scn: Scenario, seed: int, pace: float | None, ext: ExternalAutopilot,
                  stop: Any = None) -> RunResult:
    """The scenario against an external autopilot: the engine with the HIL backend, a ground station on
    the autopilot's MAVLink link for the mission, the parameters and the actions, every check from the
    truth log."""
    import tempfile
    import threading

    from mavsitl.engine.core import BLOCK_US
    from mavsitl.engine.hil_server import HilOptions, build_server
    from mavsitl.link.gcs import mission_item_to_wire
    from mavsitl.link.gcs_client import GcsClient
    from mavsitl.link.transport import TransportError, UriError
    from mavsitl.physics.model import DivergenceError

    check_external(scn)
    try:
        opts = HilOptions(hil_uri=ext.hil_uri, instance=ext.instance, speed=pace, seed=seed,
                          airframe=scn.airframe.name, lockstep_timeout_s=ext.lockstep_timeout_s,
                          status_interval_s=0, home=scn.home, level=scn.level)
        _ = opts.link_uri
    except (UriError, ValueError) as exc:
        raise ConfigError(f"--hil: {exc}") from None
    server = build_server(opts, airframe=scn.airframe, sensor_config=scn.sensors,
                          log_rate_hz=scn.spec.log_rate_hz, keep_log=True, wind_config=scn.spec.wind,
                          battery_spec=scn.battery)
    try:
        fault_records = _inject_faults(scn, server.engine)
    except ConfigError:
        server.close()
        raise
    try:
        server.open()
    except (UriError, TransportError) as exc:
        server.close()
        raise ConfigError(str(exc)) from None
    engine = server.engine
    try:
        client = GcsClient(ext.gcs_address, target_system=opts.system_id)
    except OSError as exc:
        server.close()
        raise ConfigError(str(exc)) from None
    ap = _RemoteAutopilot(client, scn)
    mon = _Monitor(scn, engine, ap, fault_records)
    stop = stop or threading.Event()
    problem: list[str] = []
    setup: list[Any] = []
    phase = ["connect"]

    def hook(e: Any) -> None:
        client.service(e.t_us)
        if phase[0] == "fly":
            mon(e)
        elif phase[0] == "connect" and client.connected:
            setup.extend(client.set_param(n, v) for n, v in scn.param_overrides)
            if scn.mission:
                setup.append(client.upload_mission([mission_item_to_wire(it) for it in scn.mission]))
            phase[0] = "setup"
        if phase[0] == "setup" and all(p.accepted is not None for p in setup):
            refused = [f"{p.what}: {p.reason}" for p in setup if not p.accepted]
            if refused:
                problem.append("the autopilot refused the set-up: " + "; ".join(refused))
                e.stop()
            else:
                phase[0] = "fly"

    engine.on_step.append(hook)
    done = threading.Event()
    log_dir = ap_log = proc = None
    counters = server.backend.counters

    def watchdog() -> None:
        deadline = time.monotonic() + ext.connect_timeout_s
        progress, since = None, time.monotonic()
        while not done.wait(0.1):
            if proc is not None and proc.poll() is not None:
                problem.append(f"the autopilot exited with code {proc.returncode}"
                               + (f" ({_tail(ap_log)})" if _tail(ap_log) else ""))
                stop.set()
                return
            now = time.monotonic()
            if phase[0] == "connect":
                if now > deadline:
                    what = ("HIL link" if not server.transport.connected else
                            f"telemetry on UDP {ext.gcs_address[0]}:{ext.gcs_address[1]}")
                    problem.append(f"no autopilot within {ext.connect_timeout_s:g} s "
                                   f"(waiting for its {what})")
                    stop.set()
                    return
                continue
            # Connected: blocks must keep being answered (a lost link or a hung autopilot would hold
            # the run, and the CI job, for ever).
            mark = (counters.answered, counters.free_run_blocks, server.transport.connected)
            if mark != progress:
                progress, since = mark, now
            elif now - since > ext.connect_timeout_s:
                problem.append(f"the autopilot stopped answering at t = {engine.t_s:.3f} s (no block "
                               f"answered for {ext.connect_timeout_s:g} s; HIL link "
                               f"{'up' if server.transport.connected else 'lost'})")
                stop.set()
                return

    guard = threading.Thread(target=watchdog, name="mavsitl-autopilot-watchdog", daemon=True)
    period_us = BLOCK_US * mon.every
    limit_us = -(-int(round(scn.spec.duration_s * 1e6)) // period_us) * period_us
    failure = ""
    try:
        log_dir = tempfile.mkdtemp(prefix="mavsitl-autopilot-")
        ap_log = Path(log_dir) / "autopilot.log"
        proc = _start_autopilot(ext.command, ap_log) if ext.command is not None else None
        guard.start()
        wall0 = time.perf_counter()
        try:
            how = engine.run(until_us=limit_us, stop_event=stop, speed=pace)
        except DivergenceError as exc:
            how, failure = None, str(exc)
        wall = time.perf_counter() - wall0
        done.set()
        guard.join(2.0)
        if problem:
            return _result(scn, engine, mon, RunEnd.AUTOPILOT_FAILED, problem[0], wall, seed, pace)
        return _result(scn, engine, mon, how, failure, wall, seed, pace)
    finally:
        done.set()
        if proc is not None:
            _stop_autopilot(proc)
        client.close()
        server.close()
        if ap_log is not None:
            ap_log.unlink(missing_ok=True)
        if log_dir is not None:
            os.rmdir(log_dir)


def _result(scn: Scenario, sim: Any, mon: _Monitor, how: Any, failure: str, wall: float, seed: int,
            pace: float | None) -> RunResult:
    """The run record of an engine run (either backend); ``how`` None: diverged; a RunEnd: that."""
    from mavsitl.engine.core import RunOutcome

    if isinstance(how, RunEnd):
        outcome = how
    elif how is RunOutcome.STOPPED and mon.crash_s is None and mon.finished_s is None:
        outcome, failure = RunEnd.STOPPED, f"at t = {sim.t_s:.3f} s"
    elif how is None:
        outcome = RunEnd.DIVERGED
    elif mon.crash_s is not None:
        outcome, failure = RunEnd.CRASHED, f"at t = {mon.crash_s:.3f} s"
    elif scn.spec.end == "duration" or mon.finished_s is not None:
        outcome = RunEnd.COMPLETED
    else:
        outcome, failure = RunEnd.TIME_LIMIT, f"duration_s = {scn.spec.duration_s:g} s"
    touchdowns = tuple({"t_s": e.t_us * 1e-6, "speed_m_s": float(e.speed_m_s), "crashed": bool(e.crashed)}
                       for e in sim.vehicle.events)
    return RunResult(
        outcome=outcome,
        failure=failure,
        t_end_s=sim.t_s,
        finished_s=None if outcome is not RunEnd.COMPLETED else (
            sim.t_s if scn.spec.end == "duration" else mon.finished_s),
        wall_s=wall,
        seed=seed,
        speed=pace,
        physics_steps=sim.physics_steps,
        log=sim.log,
        actions=tuple(mon.actions),
        events=tuple(mon.events),
        milestones=dict(mon.milestones),
        items_reached=dict(mon.items),
        touchdowns=touchdowns,
        faults=tuple(sorted(mon.faults, key=lambda f: f["start_s"])),
        gusts=tuple(mon.gusts),
    )


def _fault_record(k: int, spec: FaultSpec, trigger: str) -> dict:
    return {"index": k, "unit": spec.unit, "kind": spec.kind, "instance": spec.instance,
            "start_s": spec.start_s, "duration_s": spec.duration_s, "trigger": trigger}


def _inject_faults(scn: Scenario, engine: Any) -> list[dict]:
    """Inject the faults that start at a time; check the ones that start on an event against this
    engine now (a battery fault on a run without a battery), so that a bad one fails before the flight,
    not in it. Returns the records of the injected ones."""
    from mavsitl.engine.faults import Faults

    probe = Faults(engine, np.random.default_rng(0))  # validates, changes nothing of the engine
    records = []
    triggers = scn.fault_triggers or (None,) * len(scn.spec.faults)
    for k, (spec, trig) in enumerate(zip(scn.spec.faults, triggers, strict=True)):
        try:
            if trig is None:
                engine.inject_fault(spec)
                records.append(_fault_record(k, spec, f"at {spec.start_s:g} s"))
            else:
                probe.inject(spec)
        except ValueError as exc:
            raise ConfigError(f"{scn.path}: faults[{k}]: {exc}") from None
    return records


def run_scenario(
    scn: Scenario, *, seed: int | None = None, speed: float | None | str = "scenario",
    external: ExternalAutopilot | None = None, stop: Any = None,
) -> RunResult:
    """Fly the scenario; ``seed`` and ``speed`` (None = as fast as possible) override the file's;
    ``external`` flies it against an external autopilot (also what ``autopilot = "px4"`` in the file
    means, with the default ports). ``stop`` (a threading.Event) ends the run early, as the time
    limit does."""
    from mavsitl.engine.simulator import BLOCK_US, Simulator
    from mavsitl.physics.model import DivergenceError

    seed = scn.spec.seed if seed is None else int(seed)
    pace = scn.speed if speed == "scenario" else speed
    if external is None and scn.spec.autopilot == "px4":
        external = ExternalAutopilot()
    if external is not None:
        return _run_external(scn, seed, pace, external, stop=stop)
    from mavsitl.physics.battery import Battery, spec_for_airframe

    af = scn.airframe
    battery = Battery(scn.battery or spec_for_airframe(af))
    sim = Simulator.from_options(airframe=af, level=scn.level, seed=seed, sensors=scn.sensors,
                                 params=scn.params, home=scn.home, truth=scn.spec.truth,
                                 log_rate_hz=scn.spec.log_rate_hz, battery=battery, wind=scn.spec.wind)
    with sim:
        fault_records = _inject_faults(scn, sim)
        ap = sim.autopilot
        if scn.mission:
            ok, reason = ap.load_mission(list(scn.mission))[:2]
            if not ok:
                raise ConfigError(f"{scn.path}: the autopilot rejected the mission: {reason}")
        mon = _Monitor(scn, sim, ap, fault_records)
        sim.on_step.append(mon)
        # The limit on a logged tick, so the last row is the state at the limit.
        period_us = BLOCK_US * mon.every
        limit_us = -(-int(round(scn.spec.duration_s * 1e6)) // period_us) * period_us
        failure = ""
        wall0 = time.perf_counter()
        try:
            how = sim.run(until_us=limit_us, speed=pace, stop_event=stop)
        except DivergenceError as exc:
            how, failure = None, str(exc)
        return _result(scn, sim, mon, how, failure, time.perf_counter() - wall0, seed, pace)


def evaluate_checks(scn: Scenario, run: RunResult) -> list[CheckResult]:
    """Every ``[[assert]]`` of the scenario, measured on the run."""
    out = []
    for spec in scn.checks:
        kind = CHECKS[spec.check]
        measured, passed, detail, *worst = kind.fn(scn, run, spec)
        out.append(CheckResult(spec.name or spec.check, spec.check, measured, spec.limit, kind.unit,
                               bool(passed), detail, worst[0] if worst else None))
    return out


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


def build_report(scn: Scenario, run: RunResult, checks: Sequence[CheckResult]) -> dict:
    """The JSON report: scenario, run information, every check, actions, events, touchdowns."""
    import mavsitl

    problems = run.run_problems()
    spec = scn.spec
    return _clean({
        "mavsitl_version": mavsitl.__version__,
        "scenario": {"file": str(scn.path), "name": scn.name, "description": spec.description},
        "passed": not problems and all(c.passed for c in checks),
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


def junit_xml(scn: Scenario, run: RunResult, checks: Sequence[CheckResult]) -> bytes:
    """JUnit XML: one testsuite, the testcase ``run`` (the run itself), then one per check."""
    suite_name = f"mavsitl.mission.{scn.name}"
    problems = run.run_problems()
    n_fail = sum(not c.passed for c in checks) + (1 if problems else 0)
    n_tests = len(checks) + 1
    attrs = {"name": suite_name, "tests": str(n_tests), "failures": str(n_fail), "errors": "0",
             "skipped": "0", "time": f"{run.wall_s:.3f}"}
    root = ET.Element("testsuites", attrs)
    suite = ET.SubElement(root, "testsuite", {**attrs, "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S")})
    props = ET.SubElement(suite, "properties")
    for k, v in (("file", str(scn.path)), ("seed", str(run.seed)), ("airframe", scn.airframe.name),
                 ("model", scn.level), ("sim_time_s", f"{run.t_end_s:.3f}"),
                 ("real_time_factor", f"{run.real_time_factor:.1f}"), ("outcome", run.outcome.name.lower())):
        ET.SubElement(props, "property", {"name": k, "value": v})
    case = ET.SubElement(suite, "testcase",
                         {"classname": suite_name, "name": "run", "time": f"{run.wall_s:.3f}"})
    if problems:
        f = ET.SubElement(case, "failure", {"message": problems[0], "type": "ScenarioRunFailure"})
        f.text = "\n".join(problems)
    for c in checks:
        case = ET.SubElement(suite, "testcase", {"classname": suite_name, "name": c.name, "time": "0"})
        if not c.passed:
            f = ET.SubElement(case, "failure", {"message": _failure_message(c), "type": "CheckFailure"})
            f.text = check_line(c)
    out = ET.SubElement(suite, "system-out")
    out.text = "\n".join(f"{e['t_s']:9.3f} s  {e['text']}" for e in run.events)
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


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
               "passed": not run.run_problems() and all(c.passed for c in checks)}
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


# CLI -------------------------------------------------------------------------------------------------
