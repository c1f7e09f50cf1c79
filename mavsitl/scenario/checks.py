"""The checks of ``[[assert]]``: each measured from the log and the run record."""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import types
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from mavsitl.scenario.spec import AssertSpec, Scenario





# The run record -------------------------------------------------------------------------------------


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
    items_reached_all: dict[int, tuple[float, ...]] = dataclasses.field(default_factory=dict)  # every time
    log_handle: Any = None  # mavsitl.engine.runlog.LogHandle of a log streamed while it flew (run(log=...))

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


# Checks --------------------------------------------------------------------------------------------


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


def evaluate_checks(scn: Scenario, run: RunResult) -> list[CheckResult]:
    """Every ``[[assert]]`` of the scenario, measured on the run."""
    out = []
    for spec in scn.checks:
        kind = CHECKS[spec.check]
        measured, passed, detail, *worst = kind.fn(scn, run, spec)
        out.append(CheckResult(spec.name or spec.check, spec.check, measured, spec.limit, kind.unit,
                               bool(passed), detail, worst[0] if worst else None))
    return out
