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
               see mavsitl.link.gcs for SYS_STATUS); :func:`prearm_reason`;
               :func:`rtl_destination`.
Parameters:    GF_ACTION, GF_MAX_HOR_DIST, GF_MAX_VER_DIST, GF_PREDICT, RTL_TYPE, MPC_ACC_HOR,
               MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX (:class:`~mavsitl.autopilot.params.AutopilotParams`).

PX4 v1.15 (navigator's geofence_breach_check, commander's failsafe and geofenceCheck):

- The fence is checked every 200 ms (GEOFENCE_CHECK_INTERVAL_US) on the global position estimate.
  Three limits, each its own flag, each breached on PX4's !(d < limit), so a point on the limit is out:
  not closer than GF_MAX_HOR_DIST to home (horizontal, 0: off), not lower than GF_MAX_VER_DIST above
  home (0: off), outside the polygons and circles (Geofence.inside, PX4's isInsidePolygonOrCircle:
  inside every inclusion area AND outside every exclusion area).
- A fence is filtered when it is loaded (PX4's Geofence::_updateFence): an area home does not satisfy
  on its own is discarded ("Geofence invalid, doesn't contain Home position"), and so is, with
  GF_ACTION ≠ 0 and the vehicle not landed, an area the vehicle's position does not satisfy
  ("Geofence invalid, doesn't contain current vehicle position"); both texts critical. Without a
  valid home, landed, nothing is discarded (:func:`load_fence`).
- GF_PREDICT 1 (PX4's experimental pre-emptive trigger) checks a test point instead of the position
  (GeofenceBreachAvoidance): the horizontal braking distance v²/(2·MPC_ACC_HOR) + 0.2 s·v ahead along
  the track, and the vertical one above a climb (braked at MPC_ACC_DOWN_MAX) or below a descent
  (braked at MPC_ACC_UP_MAX), v²/(2a) + 0.2 s·|v|; the 0.2 s is the check interval's travel. PX4
  brakes a jerk-limited profile (VelocitySmoothing with MPC_JERK_AUTO, starting at the full
  acceleration), which is longer; mavsitl omits the jerk phase, so its test point is nearer.
- GF_ACTION: 0 none (no check at all), 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land (PX4's
  default 2). The failsafe is a condition's rising edge (PX4's CHECK_FAILSAFE): the action is taken
  once when the breach begins; a mode switch of the pilot ends it (PX4's OnModeChangeOrDisarm) and
  does not bring it back while the vehicle is still outside; back inside, the next breach acts again.
  Disarmed nothing acts, but the flags are kept, so arming outside (forced) does not act either.
- Hold: with GF_PREDICT 0 the vehicle holds where it was at the breach check, as PX4's navigator
  repositions to the check's position (:attr:`Breach.position`): it brakes past that point and flies
  back to it. With GF_PREDICT 1 it holds at mavsitl's stopping point (PX4 computes a loiter point
  from the braking distance and the edge, generateLoiterPointForMultirotor; not modelled).
- The breach is told with PX4's texts ("Geofence: exceeding maximum distance to Home", "Geofence:
  exceeding maximum altitude above Home", "Geofence: approaching or outside geofence"), critical.
- Pre-arm: with GF_ACTION ≠ 0, a vehicle outside the fence may not arm (PX4's geofenceCheck text;
  the "Preflight Fail: " prefix is mavsitl's convention for all its pre-arm failures, PX4 sends the
  check's text alone).

RTL_TYPE (PX4 v1.15 rtl_params.c): 0 (default) the closest of home and the rally points; 1 the closest
rally point, home only if there is none; 2 home (PX4: a mission landing over the mission path, rally
points not considered; mavsitl flies no mission landing pattern, so home); 3 the closest of home and
the rally points (PX4 also counts a mission landing pattern's start, which mavsitl does not have).
Closest is the horizontal distance from the vehicle, as PX4's findRtlDestination: a rally point wins
only if its distance + MIN_DIST_THRESHOLD (2 m) is less than the best so far, and a rally point within
MAX_DIST_FROM_HOME_FOR_LAND_APPROACHES (10 m) of home is ignored. The destination's height is the
rally point's (above home), as PX4 takes a safe point's altitude for the destination's.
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
    # The circles' projection reference (PX4's Geofence::_projection_reference, initialised at the first
    # point a circle is tested with and kept); None: each circle is projected about its own centre.
    projection_ref: tuple[float, float] | None = None

    @property
    def empty(self) -> bool:
        return not self.polygons and not self.circles

    def areas(self) -> tuple[FencePolygon | FenceCircle, ...]:
        return (*self.polygons, *self.circles)

    def area_ok(self, area: FencePolygon | FenceCircle, lat_deg: float, lon_deg: float) -> bool:
        """PX4's checkPointAgainstPolygonCircle: inside an inclusion area, outside an exclusion area."""
        if isinstance(area, FencePolygon):
            hit = inside_polygon(area.vertices, lat_deg, lon_deg)
        else:
            hit = inside_circle(area, lat_deg, lon_deg, self.projection_ref)
        return hit if area.inclusion else not hit

    def inside(self, lat_deg: float, lon_deg: float) -> bool:
        """PX4 v1.15's Geofence::isInsidePolygonOrCircle: every area's check ANDed, i.e. inside every
        inclusion area and outside every exclusion area (an empty fence contains everything)."""
        return all(self.area_ok(a, lat_deg, lon_deg) for a in self.areas())


def inside_polygon(vertices: Sequence[tuple[float, float]], lat: float, lon: float) -> bool:
    """PX4's Geofence::insidePolygon (PNPOLY, even-odd rule) with its comparisons: an edge is crossed
    where (lon_i >= lon) != (lon_j >= lon) and lat <= the edge's latitude there, so a point on the
    polygon's southern or western edge counts as inside as in PX4."""
    inside = False
    n = len(vertices)
    j = n - 1
    for i in range(n):
        lat_i, lon_i = vertices[i]
        lat_j, lon_j = vertices[j]
        if (lon_i >= lon) != (lon_j >= lon) and (
                lat <= (lat_j - lat_i) * (lon - lon_i) / (lon_j - lon_i) + lat_i):
            inside = not inside
        j = i
    return inside


def project(ref_lat: float, ref_lon: float, lat: float, lon: float) -> tuple[float, float]:
    """PX4's MapProjection::project (azimuthal equidistant about ref): (north, east) in metres."""
    rl, rn = math.radians(ref_lat), math.radians(ref_lon)
    la, lo = math.radians(lat), math.radians(lon)
    sin_lat, cos_lat, cos_d_lon = math.sin(la), math.cos(la), math.cos(lo - rn)
    arg = max(-1.0, min(1.0, math.sin(rl) * sin_lat + math.cos(rl) * cos_lat * cos_d_lon))
    c = math.acos(arg)
    k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
    x = k * (math.cos(rl) * sin_lat - math.sin(rl) * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    y = k * cos_lat * math.sin(lo - rn) * EARTH_RADIUS_M
    return x, y


def inside_circle(circle: FenceCircle, lat: float, lon: float,
                  ref: tuple[float, float] | None = None) -> bool:
    """PX4's Geofence::insideCircle: both points projected (MapProjection) about ref, inside when the
    projected distance² < radius² (a point on the circle is outside). Not the haversine: about a
    reference other than the centre the projected distance differs from the great-circle one (by
    parts in 10⁵ a few km from the reference). ref None: about the centre."""
    ref_lat, ref_lon = ref if ref is not None else (circle.lat_deg, circle.lon_deg)
    x1, y1 = project(ref_lat, ref_lon, lat, lon)
    x2, y2 = project(ref_lat, ref_lon, circle.lat_deg, circle.lon_deg)
    return (x1 - x2) ** 2 + (y1 - y2) ** 2 < circle.radius_m ** 2


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance (haversine), as PX4's get_distance_to_next_waypoint and the horizontal
    distance of get_distance_to_point_global_wgs84 (GF_MAX_HOR_DIST)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2.0 * EARTH_RADIUS_M * math.atan2(math.sqrt(a), math.sqrt(max(0.0, 1.0 - a)))


TEXT_INVALID_HOME = "Geofence invalid, doesn't contain Home position"
TEXT_INVALID_POSITION = "Geofence invalid, doesn't contain current vehicle position"


def load_fence(fence: Geofence, *, home: tuple[float, float] | None, position: tuple[float, float] | None,
               landed: bool, gf_action: int) -> tuple[Geofence, list[str]]:
    """PX4's Geofence::_updateFence: the fence with the areas it discards, and its texts (critical).

    An area is discarded when home is valid (not None) and does not satisfy it on its own
    (checkHomeRequirementsForGeofence), or when GF_ACTION ≠ 0, the vehicle is not landed and its
    position does not satisfy it (checkCurrentPositionRequirementsForGeofence); both checks are made,
    each with its text. The circles' projection reference is set here, at the first point tested,
    as PX4's is. (PX4 walks the areas in upload order; mavsitl's fence keeps polygons and circles
    apart, so the texts come polygons first.)"""
    ref = fence.projection_ref
    if ref is None and fence.circles:
        first = home if home is not None else (position if gf_action and not landed else None)
        ref = first
    fence = dataclasses.replace(fence, projection_ref=ref)
    texts: list[str] = []
    keep_p: list[FencePolygon] = []
    keep_c: list[FenceCircle] = []
    for area in fence.areas():
        ok_home = home is None or fence.area_ok(area, *home)
        if not ok_home:
            texts.append(TEXT_INVALID_HOME)
        ok_pos = not gf_action or landed or position is None or fence.area_ok(area, *position)
        if not ok_pos:
            texts.append(TEXT_INVALID_POSITION)
        if ok_home and ok_pos:
            (keep_p if isinstance(area, FencePolygon) else keep_c).append(area)  # type: ignore[arg-type]
    return dataclasses.replace(fence, polygons=tuple(keep_p), circles=tuple(keep_c)), texts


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
    """The limits the point (lat, lon, height above home) is past; a limit of 0 is off (PX4). PX4's
    isCloserThanMaxDistToHome / isBelowMaxAltitude: inside while d < limit, so d = limit is a breach."""
    return Violations(
        max_dist=max_hor_m > 0.0 and not distance_m(home_lat, home_lon, lat, lon) < max_hor_m,
        max_alt=max_ver_m > 0.0 and not alt_rel_m < max_ver_m,
        fence=not fence.inside(lat, lon),
    )


def braking_distance_m(v_m_s: float, acc_m_s2: float) -> float:
    """GeofenceBreachAvoidance's braking distance without its jerk phase: v²/(2a) braking at acc, plus
    the travel during one check interval (GEOFENCE_CHECK_INTERVAL_US · v)."""
    v = abs(v_m_s)
    return v * v / (2.0 * acc_m_s2) + CHECK_PERIOD_US * 1e-6 * v


def predicted_point(lat: float, lon: float, alt_rel_m: float, v_ned_m_s: Sequence[float], acc_hor_m_s2: float,
                    acc_up_m_s2: float, acc_down_m_s2: float) -> tuple[float, float, float]:
    """GF_PREDICT's test point (PX4's computeBrakingDistanceMultirotor and
    computeVerticalBrakingDistanceMultirotor, jerk phase omitted): braking_distance_m ahead along the
    horizontal velocity at MPC_ACC_HOR; vertically a climb braked at MPC_ACC_DOWN_MAX (the test point
    above), a descent at MPC_ACC_UP_MAX (below)."""
    vn, ve, vd = (float(x) for x in v_ned_m_s)
    vh = math.hypot(vn, ve)
    lat_t, lon_t = lat, lon
    if vh > 1e-6:
        d = braking_distance_m(vh, acc_hor_m_s2)
        lat_t, lon_t = offset_deg(lat, lon, vn / vh * d, ve / vh * d)
    climb = -vd
    if climb > 0.0:
        alt_rel_m += braking_distance_m(climb, acc_down_m_s2)
    elif climb < 0.0:
        alt_rel_m -= braking_distance_m(climb, acc_up_m_s2)
    return lat_t, lon_t, alt_rel_m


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
    """A breach that began: the texts to send (critical) and the action (None: a warning only), and
    where the vehicle was at the check (lat, lon, height above home: PX4's Hold repositions there)."""

    texts: tuple[str, ...]
    action: str | None
    violations: Violations
    position: tuple[float, float, float] = (math.nan, math.nan, math.nan)


class FenceMonitor:
    """The fence, the rally points and the breach state; one :meth:`update` per tick."""

    def __init__(self) -> None:
        self.fence = Geofence()
        self.rally: tuple[RallyPoint, ...] = ()
        self.current = Violations()
        self._next_check_us: int | None = None
        self._projection_ref: tuple[float, float] | None = None

    def set_geofence(self, fence: Geofence | None, rally: Sequence[RallyPoint] | None = None, *,
                     home: tuple[float, float] | None = None,
                     position: tuple[float, float] | None = None, landed: bool = True,
                     gf_action: int = 0) -> list[str]:
        """Replace the fence (None: keep it) and the rally points (None: keep them); the texts of the
        areas discarded at load (:func:`load_fence`: home None is no valid home; GF_ACTION, landed and
        the position for the current-position check), to send critical. The circles' projection
        reference, once set, is kept across fences as PX4's. A new fence is checked afresh at the
        next tick: its breach, if the vehicle is outside it, is a new one."""
        texts: list[str] = []
        if fence is not None:
            if fence.projection_ref is None and self._projection_ref is not None:
                fence = dataclasses.replace(fence, projection_ref=self._projection_ref)
            fence, texts = load_fence(fence, home=home, position=position, landed=landed,
                                      gf_action=gf_action)
            self._projection_ref = self._projection_ref or fence.projection_ref
            self.fence = fence
            self.current = Violations()
            self._next_check_us = None
        if rally is not None:
            self.rally = tuple(rally)
        return texts

    def enforcing(self, params) -> bool:
        return enforcing(self.fence, params)

    def due(self, t_us: int, params) -> bool:
        """Whether :meth:`update` would check at t_us (the caller then computes the position); while
        nothing is enforced the breach state is cleared, so enforcing again starts from inside."""
        if not enforcing(self.fence, params):
            if self.current or self._next_check_us is not None:  # once, not a new object every tick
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
        if self.fence.circles and self.fence.projection_ref is None:
            self._projection_ref = (lat, lon)  # PX4: the first point a circle is tested with
            self.fence = dataclasses.replace(self.fence, projection_ref=self._projection_ref)
        here = (lat, lon, alt_rel_m)
        if params.GF_PREDICT:
            lat, lon, alt_rel_m = predicted_point(lat, lon, alt_rel_m, v_ned_m_s, params.MPC_ACC_HOR,
                                                  params.MPC_ACC_UP_MAX, params.MPC_ACC_DOWN_MAX)
        before = self.current
        now = violations(self.fence, lat, lon, alt_rel_m, home_lat, home_lon, params.GF_MAX_HOR_DIST,
                         params.GF_MAX_VER_DIST)
        self.current = now
        if not now or before or not (armed and in_air):
            return None
        return Breach(tuple(now.texts()), GF_ACTIONS.get(int(params.GF_ACTION)), now, here)


# Return's destination ------------------------------------------------------------------------------------


def rally_heights_above_home(rally: Sequence[RallyPoint], home_alt_msl_m: float) -> list[float]:
    return [p.alt_m if p.relative else p.alt_m - home_alt_msl_m for p in rally]


MIN_DIST_THRESHOLD_M = 2.0  # PX4 rtl.cpp MIN_DIST_THRESHOLD: a rally point must be this much closer
MAX_DIST_FROM_HOME_FOR_LAND_APPROACHES_M = 10.0  # PX4 rtl.cpp: rally points nearer home are ignored


def rtl_destination(rtl_type: int, position_ne_m: Sequence[float], home_ne_m: Sequence[float],
                    rally_ne_m: Sequence[Sequence[float]]) -> int:
    """Which destination Return flies to: -1 home, i ≥ 0 the i-th rally point (north / east in metres
    in one local frame), as PX4 v1.15's RTL::findRtlDestination. RTL_TYPE 0 and 3: home unless a
    rally point is closer; 1: the closest rally point, home without any; 2: home. A rally point not
    farther than 10 m from home is ignored (MAX_DIST_FROM_HOME_FOR_LAND_APPROACHES, strict >), and one
    wins only if its distance + 2 m (MIN_DIST_THRESHOLD) is less than the best so far."""
    if rtl_type == 2 or not rally_ne_m:
        return -1
    n, e = float(position_ne_m[0]), float(position_ne_m[1])
    best, best_d = -1, math.inf
    if rtl_type != 1:
        best_d = math.hypot(home_ne_m[0] - n, home_ne_m[1] - e)
    for i, p in enumerate(rally_ne_m):
        from_home = math.hypot(p[0] - home_ne_m[0], p[1] - home_ne_m[1])
        if not from_home > MAX_DIST_FROM_HOME_FOR_LAND_APPROACHES_M:
            continue
        d = math.hypot(p[0] - n, p[1] - e)
        if d + MIN_DIST_THRESHOLD_M < best_d:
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
