"""Geofence and rally points as the mission protocol stores them (MISSION_TYPE_FENCE / _RALLY).

Items (MISSION_ITEM_INT, as QGroundControl and MAVSDK send them; frames GLOBAL (0, 5) or
GLOBAL_RELATIVE_ALT (3, 6), x / y in degE7):

- MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION (5001) / _EXCLUSION (5002): one vertex; param1 = the
  polygon's vertex count, the same on each of its vertices, which follow one another; param2 (the
  inclusion group) is kept.
- MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION (5003) / _EXCLUSION (5004): the centre; param1 = radius (m).
- MAV_CMD_NAV_FENCE_RETURN_POINT (5000): where to go on a breach (at most one).
- MAV_CMD_NAV_RALLY_POINT (5100): a safe point for Return (RTL_TYPE).

What is refused, with the MISSION_ACK result: a command of another kind (UNSUPPORTED), another frame
(UNSUPPORTED_FRAME), a latitude / longitude out of range (INVALID_PARAM5_X / 6_Y) — as each item
arrives; then for the whole fence, as PX4's mavlink_mission.cpp and navigator/geofence.cpp do: a
polygon of fewer than 3 vertices ("Fence: too few vertices", MAV_MISSION_ERROR, as PX4), a polygon
whose items do not run as its vertex count says (fewer items follow, or another command or count in
between: what PX4's Geofence::_updateFence would read as a different polygon), a circle whose radius is
not a positive number (INVALID_PARAM1; PX4 takes it and the area never contains anything), a second
return point (ERROR). More than :data:`FENCE_ITEMS_MAX` / :data:`RALLY_ITEMS_MAX` items: NO_SPACE, at
the MISSION_COUNT (PX4's dataman limits DM_KEY_FENCE_POINTS_MAX / DM_KEY_SAFE_POINTS_MAX).

What the autopilot reads: :class:`Geofence` — polygons, circles, the return point — with
:meth:`Geofence.inside`, PX4's rule (Geofence::checkPolygons): inside at least one inclusion area if
there are any, and outside every exclusion area; and the :class:`RallyPoint` s. Both are defined in
:mod:`mavsitl.autopilot.geofence`, which enforces them (GF_ACTION, RTL_TYPE).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

# The geometry lives with the autopilot, which enforces it (the link layer sits above the autopilot).
from mavsitl.autopilot.geofence import (  # noqa: F401 (re-exported)
    EARTH_RADIUS_M,
    FenceCircle,
    FencePolygon,
    Geofence,
    RallyPoint,
    distance_m,
    inside_polygon,
)

FENCE_ITEMS_MAX = 64
RALLY_ITEMS_MAX = 8

VERTEX_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
VERTEX_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
CIRCLE_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
CIRCLE_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
RETURN_POINT = mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT
RALLY_POINT = mavlink.MAV_CMD_NAV_RALLY_POINT
FENCE_COMMANDS = frozenset({VERTEX_INCLUSION, VERTEX_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION,
                            RETURN_POINT})
FRAMES_AMSL = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})
FRAMES_RELATIVE = frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                             mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})


class FenceRejected(ValueError):
    """An item or a whole fence the vehicle refuses: ``result`` is the MISSION_ACK's MAV_MISSION_RESULT."""

    def __init__(self, message: str, result: int) -> None:
        super().__init__(message)
        self.result = result


def _latlon(item: Any) -> tuple[float, float]:
    return item.x * 1e-7, item.y * 1e-7


def check_item(item: Any, mission_type: int) -> None:
    """One fence or rally item's own rules, as it arrives (FenceRejected)."""
    allowed = FENCE_COMMANDS if mission_type == mavlink.MAV_MISSION_TYPE_FENCE else {RALLY_POINT}
    kind = "fence" if mission_type == mavlink.MAV_MISSION_TYPE_FENCE else "rally"
    if item.command not in allowed:
        raise FenceRejected(f"command {item.command} is not a {kind} item", mavlink.MAV_MISSION_UNSUPPORTED)
    if item.frame not in FRAMES_AMSL | FRAMES_RELATIVE:
        raise FenceRejected(f"unsupported frame {item.frame} (use 0/5 AMSL or 3/6 relative)",
                            mavlink.MAV_MISSION_UNSUPPORTED_FRAME)
    lat, lon = _latlon(item)
    if not -90.0 <= lat <= 90.0:
        raise FenceRejected(f"x (latitude) {lat:g} is out of range", mavlink.MAV_MISSION_INVALID_PARAM5_X)
    if not -180.0 <= lon <= 180.0:
        raise FenceRejected(f"y (longitude) {lon:g} is out of range", mavlink.MAV_MISSION_INVALID_PARAM6_Y)


def fence_from_items(items: Sequence[Any]) -> Geofence:
    """The fence of a complete upload, checked as a whole (FenceRejected naming the item at fault)."""
    polygons: list[FencePolygon] = []
    circles: list[FenceCircle] = []
    ret = None
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in (VERTEX_INCLUSION, VERTEX_EXCLUSION):
            n = round(it.param1) if math.isfinite(it.param1) else 0
            if n < 3:
                # PX4 (handle_mission_item_both): "Fence: too few vertices", MAV_MISSION_ERROR.
                raise FenceRejected(f"Fence: too few vertices (item {i}: a polygon of {n})",
                                    mavlink.MAV_MISSION_ERROR)
            group = items[i:i + n]
            for k, v in enumerate(group):
                if v.command != it.command or (round(v.param1) if math.isfinite(v.param1) else 0) != n:
                    raise FenceRejected(
                        f"Fence: item {i + k} breaks the polygon of {n} vertices starting at item {i}",
                        mavlink.MAV_MISSION_ERROR)
            if len(group) < n:
                raise FenceRejected(
                    f"Fence: the polygon starting at item {i} has {len(group)} of its {n} vertices",
                    mavlink.MAV_MISSION_ERROR)
            grp = int(it.param2) if math.isfinite(it.param2) else 0
            vertices = tuple(_latlon(v) for v in group)
            polygons.append(FencePolygon(it.command == VERTEX_INCLUSION, vertices, grp))
            i += n
            continue
        if it.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
            if not (math.isfinite(it.param1) and it.param1 > 0.0):
                raise FenceRejected(f"Fence: item {i}: circle radius {it.param1:g} m is not > 0",
                                    mavlink.MAV_MISSION_INVALID_PARAM1)
            lat, lon = _latlon(it)
            grp = int(it.param2) if math.isfinite(it.param2) else 0
            circles.append(FenceCircle(it.command == CIRCLE_INCLUSION, lat, lon, float(it.param1), grp))
        elif it.command == RETURN_POINT:
            if ret is not None:
                raise FenceRejected(f"Fence: item {i} is a second return point", mavlink.MAV_MISSION_ERROR)
            ret = (*_latlon(it), float(it.z))
        i += 1
    return Geofence(tuple(polygons), tuple(circles), ret)


def rally_from_items(items: Sequence[Any]) -> tuple[RallyPoint, ...]:
    return tuple(RallyPoint(*_latlon(it), float(it.z), it.frame in FRAMES_RELATIVE) for it in items)


def _plan_latlon(v: Any, where: str, n: int = 2) -> tuple[float, ...]:
    ok = isinstance(v, list | tuple) and len(v) == n and all(
        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    if not ok:
        raise ValueError(f"{where}: expected [{', '.join(('lat', 'lon', 'alt')[:n])}] numbers, got {v!r}")
    lat, lon = float(v[0]), float(v[1])
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ValueError(f"{where}: latitude {lat:g} / longitude {lon:g} out of range")
    return tuple(float(x) for x in v)


def _plan_list(obj: dict, key: str, where: str) -> list:
    """obj[key] as a list (absent or null: empty); ValueError naming where.key otherwise."""
    v = obj.get(key)
    if v is None:
        return []
    if not isinstance(v, list):
        raise ValueError(f"{where}.{key}: expected a list, got {v!r}")
    return v


def plan_items(plan: Any) -> tuple[list, list]:
    """The fence and rally items of a QGroundControl .plan document (its "geoFence": "polygons" of
    {"inclusion", "polygon": [[lat, lon], ...]}, "circles" of {"circle": {"center": [lat, lon],
    "radius"}, "inclusion"}, an optional "breachReturn" [lat, lon, alt]; its "rallyPoints": "points" of
    [lat, lon, alt above home]), as QGroundControl uploads them: fence items in frame GLOBAL, a vertex's
    param1 its polygon's vertex count, a circle's its radius; rally points GLOBAL_RELATIVE_ALT.
    ValueError naming the key at fault; the whole fence's rules are :func:`fence_from_items`'s."""
    from mavsitl.link.mission_server import WireItem

    if not isinstance(plan, dict):
        raise ValueError("not a .plan document (expected a JSON object)")
    nan = math.nan

    def wire(seq: int, frame: int, command: int, p1: float, lat: float, lon: float, z: float, mtype: int):
        return WireItem(seq, frame, command, 0, 1, p1, 0.0 if command != RALLY_POINT else nan, nan, nan,
                        round(lat * 1e7), round(lon * 1e7), float(z), mtype)

    fence: list = []
    gf = {} if plan.get("geoFence") is None else plan["geoFence"]
    if not isinstance(gf, dict):
        raise ValueError(f"geoFence: expected an object, got {gf!r}")
    fr, ft = mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_MISSION_TYPE_FENCE
    for k, poly in enumerate(_plan_list(gf, "polygons", "geoFence")):
        where = f"geoFence.polygons[{k}]"
        if not isinstance(poly, dict) or not isinstance(poly.get("polygon"), list):
            raise ValueError(f"{where}: expected {{\"inclusion\": bool, \"polygon\": [[lat, lon], ...]}}")
        incl = poly.get("inclusion", True)
        if not isinstance(incl, bool):
            raise ValueError(f"{where}.inclusion: expected true or false, got {incl!r}")
        pts = [_plan_latlon(v, f"{where}.polygon[{i}]") for i, v in enumerate(poly["polygon"])]
        cmd = VERTEX_INCLUSION if incl else VERTEX_EXCLUSION
        n0 = len(fence)
        fence += [wire(n0 + i, fr, cmd, float(len(pts)), la, lo, 0.0, ft) for i, (la, lo) in enumerate(pts)]
    for k, c in enumerate(_plan_list(gf, "circles", "geoFence")):
        where = f"geoFence.circles[{k}]"
        circle = c.get("circle") if isinstance(c, dict) else None
        if not isinstance(circle, dict):
            raise ValueError(f"{where}: expected {{\"circle\": {{\"center\": [lat, lon], \"radius\": m}}, "
                             "\"inclusion\": bool}")
        incl = c.get("inclusion", True)
        if not isinstance(incl, bool):
            raise ValueError(f"{where}.inclusion: expected true or false, got {incl!r}")
        la, lo = _plan_latlon(circle.get("center"), f"{where}.circle.center")
        r = circle.get("radius")
        if isinstance(r, bool) or not isinstance(r, int | float) or not math.isfinite(r):
            raise ValueError(f"{where}.circle.radius: expected a finite number of metres, got {r!r}")
        cmd = CIRCLE_INCLUSION if incl else CIRCLE_EXCLUSION
        fence.append(wire(len(fence), fr, cmd, float(r), la, lo, 0.0, ft))
    if gf.get("breachReturn") is not None:
        la, lo, alt = _plan_latlon(gf["breachReturn"], "geoFence.breachReturn", 3)
        fence.append(wire(len(fence), fr, RETURN_POINT, nan, la, lo, alt, ft))
    rp = {} if plan.get("rallyPoints") is None else plan["rallyPoints"]
    if not isinstance(rp, dict):
        raise ValueError(f"rallyPoints: expected an object, got {rp!r}")
    rally = []
    for k, v in enumerate(_plan_list(rp, "points", "rallyPoints")):
        la, lo, alt = _plan_latlon(v, f"rallyPoints.points[{k}]", 3)
        rally.append(wire(k, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, RALLY_POINT, nan, la, lo, alt,
                          mavlink.MAV_MISSION_TYPE_RALLY))
    if len(fence) > FENCE_ITEMS_MAX:
        raise ValueError(f"geoFence: {len(fence)} fence items, at most {FENCE_ITEMS_MAX} (PX4's)")
    if len(rally) > RALLY_ITEMS_MAX:
        raise ValueError(f"rallyPoints: {len(rally)} points, at most {RALLY_ITEMS_MAX} (PX4's)")
    return fence, rally


def plan_geofence(plan: Any) -> tuple[Geofence, tuple[RallyPoint, ...]]:
    """The fence and the rally points of a .plan document (ValueError naming what is wrong)."""
    fence_items, rally_items = plan_items(plan)
    return fence_from_items(fence_items), rally_from_items(rally_items)
