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
    assert not g.violations(empty, LAT0, LON0, 50.0, max_hor_m=0, max_ver_m=50.0, **kw)
    got = g.violations(square(), LAT0 + 1.01 * D, LON0, 0.0, max_hor_m=0, max_ver_m=0, **kw)
    assert got == g.Violations(fence=True) and got.texts() == [g.TEXT_FENCE]
    assert g.Violations(True, True, True).texts() == [g.TEXT_MAX_DIST, g.TEXT_MAX_ALT, g.TEXT_FENCE]


def test_the_predicted_point_is_the_stopping_point():
    # v = (3, 4) m/s horizontal, a = 2.5 m/s²: v²/2a = 25/5 = 5 m ahead, 3 m north and 4 m east;
    # a climb of 2 m/s at 4 m/s²: 4/8 = 0.5 m above. A descent is not predicted.
    lat, lon, alt = g.predicted_point(LAT0, LON0, 20.0, (3.0, 4.0, -2.0), 2.5, 4.0)
    assert g.distance_m(LAT0, LON0, lat, lon) == pytest.approx(5.0, abs=1e-6)
    assert math.radians(lat - LAT0) * g.EARTH_RADIUS_M == pytest.approx(3.0, abs=1e-6)
    # East measured on the parallel 3 m north of the one the offset used: tan φ · 3 m/R ≈ 5e-7 of it.
    assert g.distance_m(lat, LON0, lat, lon) == pytest.approx(4.0, abs=1e-5)
    assert alt == pytest.approx(20.5, abs=1e-12)
    assert g.predicted_point(LAT0, LON0, 20.0, (0.0, 0.0, 3.0), 2.5, 4.0) == (LAT0, LON0, 20.0)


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
    assert b == g.Breach((g.TEXT_FENCE,), "Return", g.Violations(fence=True)) and mon.breached(p) is True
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
    mon.set_geofence(square(half_deg=3 * D))  # now inside
    assert run(mon, p, 4_000, LAT0 + 2 * D) is None and mon.breached(p) is False
    mon.set_geofence(square(half_deg=0.5 * D))
    assert run(mon, p, 8_000, LAT0 + 2 * D).action == "Land"
    mon.set_geofence(None, [g.RallyPoint(LAT0, LON0, 0.0, True)])  # rally points only: the fence stays
    assert mon.breached(p) is True and len(mon.rally) == 1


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
