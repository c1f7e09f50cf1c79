"""The geofence's checks, its breach logic and Return's destination (mavsitl.autopilot.geofence), against
hand-computed distances and PX4's rules (navigator geofence_breach_check, commander failsafe,
geofenceCheck, rtl_params RTL_TYPE)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from mavsitl.autopilot import geofence as g
from mavsitl.autopilot.params import AutopilotParams, ParameterStore
from mavsitl.geodesy import Home, LocalFrame

LAT0, LON0 = 47.397742, 8.545594
# 1e-3 degrees of latitude on PX4's sphere: 2π·6371 km/360·1e-3.
M_PER_MDEG = 2 * math.pi * g.EARTH_RADIUS_M / 360 * 1e-3  # 111.195 m
D = 1e-3


def params(**kw):
    return dataclasses.replace(AutopilotParams(), **kw)


def square(half_deg=D, inclusion=True):
    v = ((LAT0 - half_deg, LON0 - half_deg), (LAT0 - half_deg, LON0 + half_deg),
         (LAT0 + half_deg, LON0 + half_deg), (LAT0 + half_deg, LON0 - half_deg))
    return g.Geofence(polygons=(g.FencePolygon(inclusion, v),))


def test_px4_defaults_and_ranges_of_the_new_parameters():
    p = AutopilotParams()
    got = (p.GF_ACTION, p.GF_MAX_HOR_DIST, p.GF_MAX_VER_DIST, p.GF_PREDICT, p.RTL_TYPE)
    assert got == (2, 0.0, 0.0, 0, 0)
    store = ParameterStore(p)
    assert store.range_of("GF_ACTION") == (0, 5) and store.range_of("RTL_TYPE") == (0, 3)
    assert store.range_of("GF_MAX_HOR_DIST") == (0.0, 10000.0) == store.range_of("GF_MAX_VER_DIST")


def test_violations_max_distance_altitude_and_fence():
    far = LAT0 + D  # 111.195 m north of home
    kw = dict(home_lat=LAT0, home_lon=LON0)
    assert g.distance_m(LAT0, LON0, far, LON0) == pytest.approx(M_PER_MDEG, rel=1e-9)
    empty = g.Geofence()
    got = g.violations(empty, far, LON0, 10.0, max_hor_m=111.0, max_ver_m=0.0, **kw)
    assert got == g.Violations(max_dist=True)
    assert not g.violations(empty, far, LON0, 10.0, max_hor_m=111.4, max_ver_m=0.0, **kw)
    assert not g.violations(empty, far + 10 * D, LON0, 1e4, max_hor_m=0.0, max_ver_m=0.0, **kw)  # 0: off
    got = g.violations(empty, LAT0, LON0, 50.01, max_hor_m=0, max_ver_m=50.0, **kw)
    assert got == g.Violations(max_alt=True)
    # On the limit is a breach: PX4's isBelowMaxAltitude / isCloserThanMaxDistToHome are inside while
    # d < limit.
    got = g.violations(empty, LAT0, LON0, 50.0, max_hor_m=0, max_ver_m=50.0, **kw)
    assert got == g.Violations(max_alt=True)
    assert not g.violations(empty, LAT0, LON0, 49.99, max_hor_m=0, max_ver_m=50.0, **kw)
    on = g.distance_m(LAT0, LON0, far, LON0)
    assert g.violations(empty, far, LON0, 0.0, max_hor_m=on, max_ver_m=0, **kw) == g.Violations(max_dist=True)
    got = g.violations(square(), LAT0 + 1.01 * D, LON0, 0.0, max_hor_m=0, max_ver_m=0, **kw)
    assert got == g.Violations(fence=True) and got.texts() == [g.TEXT_FENCE]
    assert g.Violations(True, True, True).texts() == [g.TEXT_MAX_DIST, g.TEXT_MAX_ALT, g.TEXT_FENCE]


def test_the_predicted_point_is_px4s_braking_distance():
    # PX4's GeofenceBreachAvoidance (jerk phase omitted): v²/2a + 0.2 s·v. v = (3, 4) m/s horizontal,
    # MPC_ACC_HOR 2.5: 25/5 + 0.2·5 = 6 m ahead, 3.6 m north and 4.8 m east.
    # A climb of 2 m/s is braked at MPC_ACC_DOWN_MAX 3: 4/6 + 0.4 = 1.0667 m above.
    lat, lon, alt = g.predicted_point(LAT0, LON0, 20.0, (3.0, 4.0, -2.0), 2.5, 4.0, 3.0)
    # offset_deg is a flat offset on the sphere: off by about d²/R·tan φ = 6e-6 m.
    assert g.distance_m(LAT0, LON0, lat, lon) == pytest.approx(6.0, abs=1e-5)
    assert math.radians(lat - LAT0) * g.EARTH_RADIUS_M == pytest.approx(3.6, abs=1e-6)
    # East measured on the parallel 3.6 m north of the one the offset used: tan φ · 3.6 m/R ≈ 6e-7 of it.
    assert g.distance_m(lat, LON0, lat, lon) == pytest.approx(4.8, abs=1e-5)
    assert alt == pytest.approx(20.0 + 4 / 6 + 0.4, abs=1e-12)
    # A descent of 3 m/s is braked at MPC_ACC_UP_MAX 4: 9/8 + 0.6 = 1.725 m below.
    assert g.predicted_point(LAT0, LON0, 20.0, (0.0, 0.0, 3.0), 2.5, 4.0, 3.0) == (
        LAT0, LON0, pytest.approx(20.0 - 1.725, abs=1e-12))
    assert g.braking_distance_m(10.0, 3.0) == pytest.approx(100 / 6 + 2.0, abs=1e-12)


def run(mon, p, t_us, lat, lon=LON0, alt=10.0, v=(0.0, 0.0, 0.0), armed=True, in_air=True):
    return mon.update(t_us, p, lat=lat, lon=lon, alt_rel_m=alt, v_ned_m_s=v, home_lat=LAT0, home_lon=LON0,
                      armed=armed, in_air=in_air)


def test_a_breach_acts_once_at_its_start_and_again_only_after_coming_back_inside():
    mon = g.FenceMonitor()
    mon.set_geofence(square())
    p = params(GF_ACTION=3)
    out = LAT0 + 1.1 * D
    assert run(mon, p, 0, LAT0) is None and mon.breached(p) is False
    b = run(mon, p, 200_000, out)
    assert b == g.Breach((g.TEXT_FENCE,), "Return", g.Violations(fence=True), (out, LON0, 10.0))
    assert mon.breached(p) is True
    # Still outside: no new action (the pilot may have switched modes since), at any later check.
    assert all(run(mon, p, t, out) is None for t in range(400_000, 2_000_001, 200_000))
    assert run(mon, p, 2_200_000, LAT0) is None and mon.breached(p) is False
    assert run(mon, p, 2_400_000, out).action == "Return"


def test_the_fence_is_checked_every_200_ms_as_px4s_navigator():
    mon = g.FenceMonitor()
    mon.set_geofence(square())
    p = params(GF_ACTION=2)
    out = LAT0 + 1.1 * D
    assert run(mon, p, 0, LAT0) is None
    assert run(mon, p, 4_000, out) is None and run(mon, p, 196_000, out) is None  # not checked yet
    assert mon.breached(p) is False
    assert run(mon, p, 200_000, out).action == "Hold"


@pytest.mark.parametrize("action, expected", [(1, None), (2, "Hold"), (3, "Return"), (4, "Terminate"),
                                              (5, "Land")])
def test_gf_action_names_px4s_action(action, expected):
    mon = g.FenceMonitor()
    p = params(GF_ACTION=action, GF_MAX_VER_DIST=30.0)
    b = run(mon, p, 0, LAT0, alt=31.0)
    assert b is not None and b.action == expected and b.texts == (g.TEXT_MAX_ALT,)


def test_gf_action_none_checks_nothing_and_disarmed_or_landed_nothing_acts():
    mon = g.FenceMonitor()
    mon.set_geofence(square())
    p0 = params(GF_ACTION=0)
    assert run(mon, p0, 0, LAT0 + 2 * D) is None and mon.breached(p0) is None
    p = params(GF_ACTION=2)
    assert run(mon, p, 200_000, LAT0 + 2 * D, armed=False) is None and mon.breached(p) is True
    # Armed outside (forced): the breach began while disarmed, so it does not act (PX4: rising edge).
    assert run(mon, p, 400_000, LAT0 + 2 * D) is None
    mon2 = g.FenceMonitor()
    mon2.set_geofence(square())
    assert run(mon2, p, 0, LAT0 + 2 * D, in_air=False) is None
    # Nothing to enforce: no fence and no limit is "not enforced" (SYS_STATUS: no geofence bit).
    assert g.FenceMonitor().breached(p) is None


def test_gf_predict_triggers_on_the_stopping_point():
    # Inside by 5.6 m (the edge is 111.2 m north), flying north at 6 m/s with MPC_ACC_HOR 3:
    # it stops 6 m further, past the edge: the predicted breach acts now, the plain check does not.
    lat = LAT0 + D - 5.6 / M_PER_MDEG * D
    for predict, acts in ((0, False), (1, True)):
        mon = g.FenceMonitor()
        mon.set_geofence(square())
        p = params(GF_ACTION=2, GF_PREDICT=predict, MPC_ACC_HOR=3.0)
        assert (run(mon, p, 0, lat, v=(6.0, 0.0, 0.0)) is not None) is acts


def test_a_new_fence_is_checked_afresh():
    mon = g.FenceMonitor()
    p = params(GF_ACTION=5)
    mon.set_geofence(square())
    assert run(mon, p, 0, LAT0 + 2 * D).action == "Land"
    here = (LAT0 + 2 * D, LON0)
    ctx = dict(home=(LAT0, LON0), position=here, landed=False, gf_action=5)
    assert mon.set_geofence(square(half_deg=3 * D), **ctx) == []  # now inside
    assert run(mon, p, 4_000, LAT0 + 2 * D) is None and mon.breached(p) is False
    # A fence the flying vehicle is outside of is discarded at load (PX4's
    # checkCurrentPositionRequirementsForGeofence), so it does not act at once: nothing is left.
    assert mon.set_geofence(square(half_deg=0.5 * D), **ctx) == [g.TEXT_INVALID_POSITION]
    assert mon.fence.empty and run(mon, p, 8_000, LAT0 + 2 * D) is None
    # Without a valid home and landed (PX4 before its first fix), nothing is discarded: it acts once flying.
    ctx = dict(home=None, position=here, landed=True, gf_action=5)
    assert mon.set_geofence(square(half_deg=0.5 * D), **ctx) == []
    assert run(mon, p, 12_000, LAT0 + 2 * D).action == "Land"
    mon.set_geofence(None, [g.RallyPoint(LAT0, LON0, 0.0, True)])  # rally points only: the fence stays
    assert mon.breached(p) is True and len(mon.rally) == 1


def test_inside_is_every_area_anded_as_px4_v1_15():
    # Two overlapping inclusion squares, A about home and B 1.5·D north: PX4's isInsidePolygonOrCircle
    # ANDs every area, so only the overlap is inside.
    a = square().polygons[0]
    b = g.FencePolygon(True, tuple((la + 1.5 * D, lo) for la, lo in a.vertices))
    both = g.Geofence(polygons=(a, b))
    assert not both.inside(LAT0, LON0) and both.inside(LAT0 + 0.8 * D, LON0)
    assert not both.inside(LAT0 + 2 * D, LON0)
    # An inclusion circle and an exclusion circle inside it: the ring between them is inside.
    ring = g.Geofence(circles=(g.FenceCircle(True, LAT0, LON0, 100.0),
                               g.FenceCircle(False, LAT0, LON0, 20.0)))
    north = lambda m: LAT0 + m / M_PER_MDEG * D  # noqa: E731
    assert [ring.inside(north(m), LON0) for m in (10.0, 50.0, 150.0)] == [False, True, False]


def test_areas_home_or_the_flying_vehicle_is_not_in_are_discarded_at_load():
    a = square().polygons[0]
    b = g.FencePolygon(True, tuple((la + 1.5 * D, lo) for la, lo in a.vertices))  # home not in it
    excl = g.FenceCircle(False, LAT0, LON0, 20.0)  # home in it
    fence = g.Geofence(polygons=(a, b), circles=(excl,))
    home = (LAT0, LON0)
    kept, texts = g.load_fence(fence, home=home, position=home, landed=True, gf_action=2)
    assert kept.polygons == (a,) and kept.circles == () and texts == [g.TEXT_INVALID_HOME] * 2
    assert texts[0] == "Geofence invalid, doesn't contain Home position"
    # In the air at 0.8·D north (in A and B, outside the circle): home still discards B and the circle.
    air = (LAT0 + 0.8 * D, LON0)
    kept, texts = g.load_fence(fence, home=home, position=air, landed=False, gf_action=2)
    assert kept.polygons == (a,) and texts == [g.TEXT_INVALID_HOME] * 2
    # In the air at 2·D north (in B only): A fails the position, B and the circle fail home.
    kept, texts = g.load_fence(fence, home=home, position=(LAT0 + 2 * D, LON0), landed=False, gf_action=2)
    assert kept.empty and texts == [g.TEXT_INVALID_POSITION, g.TEXT_INVALID_HOME, g.TEXT_INVALID_HOME]
    assert g.TEXT_INVALID_POSITION == "Geofence invalid, doesn't contain current vehicle position"
    # GF_ACTION 0 or landed: no position check; no valid home: no home check.
    assert g.load_fence(fence, home=None, position=(LAT0 + 2 * D, LON0), landed=False, gf_action=0) == (
        dataclasses.replace(fence, projection_ref=None), [])
    kept, texts = g.load_fence(fence, home=None, position=air, landed=True, gf_action=2)
    assert kept.polygons == fence.polygons and kept.circles == fence.circles and texts == []


def test_polygon_edges_and_circles_as_px4s_comparisons():
    # PNPOLY with PX4's (lon_i >= lon) != (lon_j >= lon) and lat <= edge (the ray runs north): on a
    # lat/lon-aligned square the northern and eastern edges are inside, the southern and western ones
    # outside.
    v = square().polygons[0].vertices
    assert g.inside_polygon(v, LAT0 + D, LON0) and g.inside_polygon(v, LAT0, LON0 + D)
    assert not g.inside_polygon(v, LAT0 - D, LON0) and not g.inside_polygon(v, LAT0, LON0 - D)
    # Circles: projected distance² < radius² (the circle itself is outside). About its centre the
    # projection is equidistant: 1e-4° north is 11.1195 m.
    c = g.FenceCircle(True, LAT0, LON0, M_PER_MDEG / 10)
    assert not g.inside_circle(c, LAT0 + D / 10, LON0)
    assert g.inside_circle(c, LAT0 + D / 10 * (1 - 1e-9), LON0)
    # About another reference (PX4's first tested point) the projected distance is not the
    # great-circle one: 10 km east of a circle 10 km north of the reference, the projected distance
    # is longer by (10 km)²/(2 R²)·10 km ≈ 0.012 m, and less than 0.05 m.
    north = math.degrees(1e4 / g.EARTH_RADIUS_M)
    east = math.degrees(1e4 / (g.EARTH_RADIUS_M * math.cos(math.radians(LAT0 + north))))
    far = g.FenceCircle(True, LAT0 + north, LON0, 1.0)
    x1, y1 = g.project(LAT0, LON0, LAT0 + north, LON0 + east)
    x2, y2 = g.project(LAT0, LON0, LAT0 + north, LON0)
    d_proj = math.hypot(x1 - x2, y1 - y2)
    d_gc = g.distance_m(LAT0 + north, LON0, LAT0 + north, LON0 + east)
    assert 1e-3 < abs(d_proj - d_gc) < 0.05
    assert far.radius_m == 1.0


def test_prearm_refuses_outside_with_px4s_text():
    p = params(GF_ACTION=2)
    assert g.prearm_reason(square(), p, LAT0 + 2 * D, LON0, 0.0, LAT0 + 2 * D, LON0) == (
        "Preflight Fail: Geofence: approaching or outside geofence")
    assert g.prearm_reason(square(), p, LAT0, LON0, 0.0, LAT0, LON0) == ""
    assert g.prearm_reason(square(), params(GF_ACTION=0), LAT0 + 2 * D, LON0, 0.0, LAT0, LON0) == ""
    far = params(GF_ACTION=1, GF_MAX_HOR_DIST=100.0)
    assert g.prearm_reason(g.Geofence(), far, LAT0 + D, LON0, 0.0, LAT0, LON0) == (
        "Preflight Fail: Geofence: exceeding maximum distance to Home")


def test_rtl_type_chooses_among_home_and_the_rally_points():
    home = (0.0, 0.0)
    rally = [(100.0, 0.0), (0.0, -40.0)]
    # At (10, -30): home 31.6 m, rally 0 98.5 m, rally 1 14.1 m.
    assert g.rtl_destination(0, (10.0, -30.0), home, rally) == 1
    assert g.rtl_destination(3, (10.0, -30.0), home, rally) == 1
    assert g.rtl_destination(2, (10.0, -30.0), home, rally) == -1
    # At (5, 5): home is closest (7.1 m); RTL_TYPE 1 still takes a rally point, the closer one (45.3 m).
    assert g.rtl_destination(0, (5.0, 5.0), home, rally) == -1
    assert g.rtl_destination(1, (5.0, 5.0), home, rally) == 1
    assert g.rtl_destination(1, (5.0, 5.0), home, []) == -1


def test_rtl_destination_thresholds_as_px4s_find_rtl_destination():
    home = (0.0, 0.0)
    # MIN_DIST_THRESHOLD 2 m: a rally point must be closer than home by more than 2 m.
    at = (0.0, 40.0)  # home 40 m away
    assert g.rtl_destination(0, at, home, [(0.0, 40.0 + 39.0)]) == -1  # 39 m: 39 + 2 ≥ 40
    assert g.rtl_destination(0, at, home, [(0.0, 40.0 + 38.0)]) == -1  # 38 m: 38 + 2 = 40, not <
    assert g.rtl_destination(0, at, home, [(0.0, 40.0 + 37.9)]) == 0  # 37.9 + 2 < 40
    # And among rally points: the second must be 2 m closer than the first.
    assert g.rtl_destination(1, at, home, [(0.0, 70.0), (0.0, 11.0 + 0.5)]) == 0  # 30 m vs 28.5 m
    assert g.rtl_destination(1, at, home, [(0.0, 70.0), (0.0, 12.1)]) == 1  # 30 m vs 27.9 m
    # MAX_DIST_FROM_HOME_FOR_LAND_APPROACHES 10 m: a rally point not farther than that from home is
    # ignored, even by RTL_TYPE 1 and next to the vehicle.
    assert g.rtl_destination(0, (0.0, 5.0), home, [(0.0, 5.0)]) == -1
    assert g.rtl_destination(1, (50.0, 0.0), home, [(0.0, 5.0)]) == -1
    assert g.rtl_destination(1, (50.0, 0.0), home, [(0.0, 10.0)]) == -1  # 10 m: not > 10
    assert g.rtl_destination(1, (50.0, 0.0), home, [(0.0, 10.01)]) == 0


def test_return_destination_in_the_local_frame():
    home = Home(LAT0, LON0, 488.0)
    frame = LocalFrame(home)
    # WGS-84's meridian radius at 47.4°: a(1-e²)/(1-e² sin²φ)^1.5 = 6370.13 km, so 1e-3° is 111.18 m.
    rally = (g.RallyPoint(LAT0 + D, LON0, 30.0, True), g.RallyPoint(LAT0 - D, LON0, 488.0 + 12.0, False))
    p = params(RTL_TYPE=1)
    dest, i = g.return_destination(p, rally, (-80.0, 0.0, -20.0), (0.0, 0.0, 0.0), frame, 488.0)
    assert i == 1 and dest[0] == pytest.approx(-111.18, abs=0.05) and dest[1] == pytest.approx(0.0, abs=1e-6)
    assert dest[2] == pytest.approx(-12.0, abs=1e-9)  # 12 m above home (AMSL 500 m)
    dest, i = g.return_destination(p, rally, (80.0, 0.0, -20.0), (0.0, 0.0, 0.0), frame, 488.0)
    assert i == 0 and dest[0] == pytest.approx(111.18, abs=0.05) and dest[2] == pytest.approx(-30.0)
    p0 = params(RTL_TYPE=0)
    dest, i = g.return_destination(p0, rally, (5.0, 0.0, -20.0), (1.0, 2.0, 0.5), frame, 488.0)
    assert i == -1 and dest == [1.0, 2.0, 0.5]
