"""The geofence as PX4 enforces it, and Return's destination among home and the rally points.

System state:  the fence (:class:`Geofence`: inclusion / exclusion polygons and circles) and the rally
               points the autopilot was given; :class:`FenceMonitor`'s breach flags (which limits the
               last check found crossed), when it last checked, and whether the breach was acted on.
System input:  every tick :meth:`FenceMonitor.update` with the time, the estimated position (lat, lon,
               height above home), the horizontal / vertical velocity (for GF_PREDICT), home, armed
               and in the air; the parameters, read when used.
System output: at the tick a breach begins, armed in the air, a :class:`Breach`: the PX4 texts to send
               and the failsafe action GF_ACTION asks for ("Hold", "Return", "Land", "Terminate", or
               None for a warning only); :attr:`FenceMonitor.breached` (Status.geofence_breached,
               SYS_STATUS's MAV_SYS_STATUS_GEOFENCE health); :func:`prearm_reason`;
               :func:`rtl_destination`.
Parameters:    GF_ACTION, GF_MAX_HOR_DIST, GF_MAX_VER_DIST, GF_PREDICT, RTL_TYPE, MPC_ACC_HOR,
               MPC_ACC_UP_MAX (:class:`~mavsitl.autopilot.params.AutopilotParams`).

PX4 v1.15 (navigator's geofence_breach_check, commander's failsafe and geofenceCheck):

- The fence is checked every 200 ms (GEOFENCE_CHECK_INTERVAL_US) on the global position estimate.
  Three limits, each its own flag: farther than GF_MAX_HOR_DIST from home (horizontal, 0: off), higher
  than GF_MAX_VER_DIST above home (0: off), outside the polygons and circles (Geofence.inside: inside
  one inclusion area at least if there are any, outside every exclusion area).
- GF_PREDICT 1 (PX4's experimental pre-emptive trigger) checks the stopping point instead of the
  position: the horizontal velocity's braking distance v²/(2·MPC_ACC_HOR) ahead along the track, and
  a climb's v²/(2·MPC_ACC_UP_MAX) above; a Hold then stops near the edge instead of past it.
- GF_ACTION: 0 none (no check at all), 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land (PX4's
  default 2). The failsafe is a condition's rising edge (PX4's CHECK_FAILSAFE): the action is taken
  once when the breach begins; a mode switch of the pilot ends it (PX4's OnModeChangeOrDisarm) and
  does not bring it back while the vehicle is still outside; back inside, the next breach acts again.
  Disarmed nothing acts, but the flags are kept, so arming outside (forced) does not act either.
- Hold is mavsitl's Hold: it stops at the stopping point, v²/(2·MPC_ACC_HOR) past where the breach
  was seen. PX4's navigator (GF_PREDICT 0) repositions to the position at the breach instead, which
  the vehicle brakes past and flies back to: PX4 ends nearer the edge, after the same overshoot.
- The breach is told with PX4's texts ("Geofence: exceeding maximum distance to Home", "Geofence:
  exceeding maximum altitude above Home", "Geofence: approaching or outside geofence"), critical.
- Pre-arm: with GF_ACTION ≠ 0, a vehicle outside the fence may not arm; PX4's text, "Preflight Fail:"
  before it as mavsitl's other pre-arm failures.

RTL_TYPE (PX4 v1.15 rtl_params.c): 0 (default) the closest of home and the rally points; 1 the closest
rally point, home only if there is none; 2 home (PX4: a mission landing over the mission path, rally
points not considered; mavsitl flies no mission landing pattern, so home); 3 the closest of home and
the rally points (PX4 also counts a mission landing pattern's start, which mavsitl does not have).
Closest is the horizontal distance from the vehicle; the destination's height is the rally point's
(above home), as PX4 takes a safe point's altitude for the destination's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH, for the circles' distances
CHECK_PERIOD_US = 200_000  # PX4 navigator's GEOFENCE_CHECK_INTERVAL_US

# GF_ACTION → the failsafe action under _failsafe_action's names (None: a warning only).
GF_ACTIONS: dict[int, str | None] = {1: None, 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"}

TEXT_MAX_DIST = "Geofence: exceeding maximum distance to Home"
TEXT_MAX_ALT = "Geofence: exceeding maximum altitude above Home"
TEXT_FENCE = "Geofence: approaching or outside geofence"


# The stored fence (the mission protocol's MISSION_TYPE_FENCE / _RALLY, see mavsitl.link.geofence) -----


@dataclasses.dataclass(frozen=True, slots=True)
class FencePolygon:
    inclusion: bool
    vertices: tuple[tuple[float, float], ...]  # (lat, lon) degrees, in upload order
    group: int = 0  # the inclusion group (param2), as uploaded


@dataclasses.dataclass(frozen=True, slots=True)
class FenceCircle:
    inclusion: bool
    lat_deg: float
    lon_deg: float
    radius_m: float
    group: int = 0


@dataclasses.dataclass(frozen=True, slots=True)
class RallyPoint:
    lat_deg: float
    lon_deg: float
    alt_m: float
    relative: bool  # True: alt_m above home (GLOBAL_RELATIVE_ALT); False: AMSL


@dataclasses.dataclass(frozen=True, slots=True)
class Geofence:
    """The stored fence, read-only; empty when none was uploaded."""

    polygons: tuple[FencePolygon, ...] = ()
    circles: tuple[FenceCircle, ...] = ()
    return_point: tuple[float, float, float] | None = None  # (lat, lon deg, alt m as its frame says)

    @property
    def empty(self) -> bool:
        return not self.polygons and not self.circles

    def inside(self, lat_deg: float, lon_deg: float) -> bool:
        """PX4's Geofence::checkPolygons: inside one inclusion area at least (when there are any) and
        outside every exclusion area. Polygons by ray casting on latitude / longitude as PX4's
        insidePolygon; circles by the great-circle distance to the centre."""
        had_inclusion = inside_inclusion = False
        for area in (*self.polygons, *self.circles):
            if isinstance(area, FencePolygon):
                hit = inside_polygon(area.vertices, lat_deg, lon_deg)
            else:
                hit = distance_m(lat_deg, lon_deg, area.lat_deg, area.lon_deg) < area.radius_m
            if area.inclusion:
                had_inclusion = True
                inside_inclusion = inside_inclusion or hit
            elif hit:
                return False
        return inside_inclusion or not had_inclusion


def inside_polygon(vertices: Sequence[tuple[float, float]], lat: float, lon: float) -> bool:
    """Ray casting (PX4's Geofence::insidePolygon: even-odd rule on lat / lon)."""
    inside = False
    n = len(vertices)
    j = n - 1
    for i in range(n):
        yi, xi = vertices[i]
        yj, xj = vertices[j]
        if (yi > lat) != (yj > lat) and lon < (xj - xi) * (lat - yi) / (yj - yi) + xi:
            inside = not inside
        j = i
    return inside


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance (haversine), as PX4's get_distance_to_next_waypoint."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2.0 * EARTH_RADIUS_M * math.atan2(math.sqrt(a), math.sqrt(max(0.0, 1.0 - a)))


def offset_deg(lat: float, lon: float, north_m: float, east_m: float) -> tuple[float, float]:
    """The point north_m / east_m away on the sphere of EARTH_RADIUS_M (small offsets: the test point)."""
    dlat = math.degrees(north_m / EARTH_RADIUS_M)
    dlon = math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat))))
    return lat + dlat, lon + dlon


# The check ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class Violations:
    """Which limits a point is past (PX4's geofence_result triggered flags)."""

    max_dist: bool = False
    max_alt: bool = False
    fence: bool = False

    def __bool__(self) -> bool:
        return self.max_dist or self.max_alt or self.fence

    def texts(self) -> list[str]:
        return [t for on, t in ((self.max_dist, TEXT_MAX_DIST), (self.max_alt, TEXT_MAX_ALT),
                                (self.fence, TEXT_FENCE)) if on]

    def __or__(self, other: Violations) -> Violations:
        return Violations(self.max_dist or other.max_dist, self.max_alt or other.max_alt,
                          self.fence or other.fence)


def violations(fence: Geofence, lat: float, lon: float, alt_rel_m: float, home_lat: float,
               home_lon: float, max_hor_m: float, max_ver_m: float) -> Violations:
    """The limits the point (lat, lon, height above home) is past; a limit of 0 is off (PX4)."""
    return Violations(
        max_dist=max_hor_m > 0.0 and distance_m(home_lat, home_lon, lat, lon) > max_hor_m,
        max_alt=max_ver_m > 0.0 and alt_rel_m > max_ver_m,
        fence=not fence.inside(lat, lon),
    )


def predicted_point(lat: float, lon: float, alt_rel_m: float, v_ned_m_s: Sequence[float], acc_hor_m_s2: float,
               acc_up_m_s2: float) -> tuple[float, float, float]:
    """GF_PREDICT's point: where braking at the trajectory's accelerations would stop, v²/(2a) ahead
    along the horizontal velocity and above a climb (a descent is not predicted: PX4 has no floor)."""
    vn, ve, vd = (float(x) for x in v_ned_m_s)
    vh = math.hypot(vn, ve)
    lat_t, lon_t = lat, lon
    if vh > 1e-6:
        d = vh * vh / (2.0 * acc_hor_m_s2)
        lat_t, lon_t = offset_deg(lat, lon, vn / vh * d, ve / vh * d)
    up = max(0.0, -vd)
    return lat_t, lon_t, alt_rel_m + up * up / (2.0 * acc_up_m_s2)


def enforcing(fence: Geofence, params) -> bool:
    """Whether there is anything to check: GF_ACTION ≠ 0 and a fence or a distance limit."""
    return bool(params.GF_ACTION) and (not fence.empty or params.GF_MAX_HOR_DIST > 0.0
                                       or params.GF_MAX_VER_DIST > 0.0)


def prearm_reason(fence: Geofence, params, lat: float, lon: float, alt_rel_m: float, home_lat: float,
                  home_lon: float) -> str:
    """"" when arming is allowed, else PX4's text (geofenceCheck.cpp) for the first limit crossed."""
    if not enforcing(fence, params):
        return ""
    got = violations(fence, lat, lon, alt_rel_m, home_lat, home_lon, params.GF_MAX_HOR_DIST,
                     params.GF_MAX_VER_DIST)
    return f"Preflight Fail: {got.texts()[0]}" if got else ""


@dataclasses.dataclass(frozen=True, slots=True)
class Breach:
    """A breach that began: the texts to send (critical) and the action (None: a warning only)."""

    texts: tuple[str, ...]
    action: str | None
    violations: Violations


class FenceMonitor:
    """The fence, the rally points and the breach state; one :meth:`update` per tick."""

    def __init__(self) -> None:
        self.fence = Geofence()
        self.rally: tuple[RallyPoint, ...] = ()
        self.current = Violations()
        self._next_check_us: int | None = None
        self._enforcing = False

    def set_geofence(self, fence: Geofence | None, rally: Sequence[RallyPoint] | None = None) -> None:
        """Replace the fence (None: keep it) and the rally points (None: keep them). A new fence is
        checked afresh at the next tick: its breach, if the vehicle is outside it, is a new one."""
        if fence is not None:
            self.fence = fence
            self.current = Violations()
            self._next_check_us = None
        if rally is not None:
            self.rally = tuple(rally)

    def enforcing(self, params) -> bool:
        return enforcing(self.fence, params)

    def due(self, t_us: int, params) -> bool:
        """Whether :meth:`update` would check at t_us (the caller then computes the position); while
        nothing is enforced the breach state is cleared, so enforcing again starts from inside."""
        if not enforcing(self.fence, params):
            self.current = Violations()
            self._next_check_us = None
            return False
        return self._next_check_us is None or t_us >= self._next_check_us

    def prearm_reason(self, params, lat: float, lon: float) -> str:
        """Arming here (home becomes here, so only the polygons and circles can refuse it)."""
        return prearm_reason(self.fence, params, lat, lon, 0.0, lat, lon)

    def breached(self, params) -> bool | None:
        """None: nothing enforced (GF_ACTION 0, or no fence and no distance limit); else whether the
        last check found a limit crossed (Status.geofence_breached)."""
        if not enforcing(self.fence, params):
            return None
        return bool(self.current)

    def update(self, t_us: int, params, *, lat: float, lon: float, alt_rel_m: float,
               v_ned_m_s: Sequence[float], home_lat: float, home_lon: float, armed: bool,
               in_air: bool) -> Breach | None:
        """Check every CHECK_PERIOD_US; a Breach at the check a breach begins, armed and in the air."""
        if not self.due(t_us, params):
            return None
        self._next_check_us = t_us + CHECK_PERIOD_US
        if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt_rel_m)):
            return None  # PX4: no valid position, no check
        if params.GF_PREDICT:
            lat, lon, alt_rel_m = predicted_point(lat, lon, alt_rel_m, v_ned_m_s, params.MPC_ACC_HOR,
                                             params.MPC_ACC_UP_MAX)
        before = self.current
        now = violations(self.fence, lat, lon, alt_rel_m, home_lat, home_lon, params.GF_MAX_HOR_DIST,
                         params.GF_MAX_VER_DIST)
        self.current = now
        if not now or before or not (armed and in_air):
            return None
        return Breach(tuple(now.texts()), GF_ACTIONS.get(int(params.GF_ACTION)), now)


# Return's destination ------------------------------------------------------------------------------------


def rally_heights_above_home(rally: Sequence[RallyPoint], home_alt_msl_m: float) -> list[float]:
    return [p.alt_m if p.relative else p.alt_m - home_alt_msl_m for p in rally]


def rtl_destination(rtl_type: int, position_ne_m: Sequence[float], home_ne_m: Sequence[float],
                    rally_ne_m: Sequence[Sequence[float]]) -> int:
    """Which destination Return flies to: -1 home, i ≥ 0 the i-th rally point (north / east in metres
    in one local frame). RTL_TYPE 0 and 3: the closest of home and the rally points; 1: the closest
    rally point, home without any; 2: home. A tie goes to home, then to the first rally point."""
    if rtl_type == 2 or not rally_ne_m:
        return -1
    n, e = float(position_ne_m[0]), float(position_ne_m[1])
    best, best_d = -1, math.inf
    if rtl_type != 1:
        best_d = math.hypot(home_ne_m[0] - n, home_ne_m[1] - e)
    for i, p in enumerate(rally_ne_m):
        d = math.hypot(p[0] - n, p[1] - e)
        if d < best_d:
            best, best_d = i, d
    return best


def return_destination(params, rally: Sequence[RallyPoint], p_ned_m: Sequence[float],
                       home_ned_m: Sequence[float], frame, home_alt_msl_m: float) -> tuple[list[float], int]:
    """Return's destination by RTL_TYPE, in the local NED frame ``frame`` (a LocalFrame): the point and
    its index (-1 home, else the rally point's). Its down coordinate is the destination's ground: home's,
    or the rally point's height above home (RTL_RETURN_ALT and RTL_DESCEND_ALT are counted from it)."""
    heights = rally_heights_above_home(rally, home_alt_msl_m)
    pts = []
    for r, h in zip(rally, heights, strict=True):
        n, e, _ = frame.to_ned(r.lat_deg, r.lon_deg, home_alt_msl_m)
        pts.append([float(n), float(e), float(home_ned_m[2]) - h])
    i = rtl_destination(int(params.RTL_TYPE), p_ned_m, home_ned_m, pts)
    return (pts[i] if i >= 0 else [float(x) for x in home_ned_m]), i
