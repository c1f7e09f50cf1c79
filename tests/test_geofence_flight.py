"""The geofence and rally points flown end to end with the built-in autopilot (lockstep, on truth so the
distances are the vehicle's): PX4's GF_ACTION at a polygon's edge, past GF_MAX_HOR_DIST and
GF_MAX_VER_DIST, GF_PREDICT, the pre-arm refusal over pymavlink, Return to a rally point (RTL_TYPE),
a fence uploaded by MAVSDK (both packages) and then breached, and a scenario with a .plan's fence.

Where the vehicle stops: the fence is checked every 200 ms (PX4's navigator), so the breach is seen
up to v·0.2 s past the edge; Hold (GF_PREDICT 0) then brakes and flies back to where the vehicle was
at that check, as PX4's navigator repositions there; it settles within HOLD_M of it. With GF_PREDICT
1 it stops at the stopping point, v²/(2·MPC_ACC_HOR) past the check, which the position loop
overshoots by 1.0 m from 5 m/s (measured on iris, seed 3: TRACK_M keeps half a metre more).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2

from mavsitl.autopilot import geofence as g
from mavsitl.autopilot.autopilot import FlightMode
from mavsitl.engine.simulator import Simulator
from mavsitl.geodesy import Home
from mavsitl.link.gcs import snapshot_of, to_mavlink_sys_status

V = 5.0  # MPC_XY_CRUISE's default, the speed flown towards the fence
A = 3.0  # MPC_ACC_HOR's default
STOP_M = V * V / (2 * A)  # 4.17 m
LATE_M = V * g.CHECK_PERIOD_US * 1e-6  # 1 m: one check period at V
TRACK_M = 1.5
HOLD_M = 0.3  # position hold error, settled, back at the breach check's position


def _sim(**params):
    return Simulator.from_options(airframe="iris", seed=3, log_rate_hz=0, truth=True,
                                  params={"MIS_TAKEOFF_ALT": 10.0, **params})


def _airborne(sim):
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff().accepted and ap.arm().accepted
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LOITER and abs(s.vehicle.p_ned_m[2] + 10) < 0.3,
            max_us=sim.t_us + 30_000_000)
    return ap


def _texts(sim):
    out = []
    sim.on_step.append(lambda s: out.extend(e.text for e in s.autopilot.pop_events()))
    return out


def _square(home, half_deg):
    lat, lon = home.lat_deg, home.lon_deg
    v = ((lat - half_deg, lon - half_deg), (lat - half_deg, lon + half_deg),
         (lat + half_deg, lon + half_deg), (lat + half_deg, lon - half_deg))
    return g.Geofence(polygons=(g.FencePolygon(True, v),))


def _north_edge_m(sim, half_deg):
    return sim.autopilot.frame.to_ned(sim.home.lat_deg + half_deg, sim.home.lon_deg, sim.home.alt_msl_m)[0]


def _go_north(sim, north_m):
    ap = sim.autopilot
    lat, lon, alt = ap.frame.to_geodetic(north_m, 0.0, -10.0)
    assert ap.reposition(lat, lon, alt).accepted


def _stopped(s):
    return np.hypot(*s.vehicle.v_ned_m_s[:2]) < 0.1


def _sys_status_fence_bits(ap):
    mav = m2.MAVLink(None, 1, 1)
    msg = to_mavlink_sys_status(mav, snapshot_of(ap.status), None)
    bit = m2.MAV_SYS_STATUS_GEOFENCE
    return (bool(msg.onboard_control_sensors_present & bit), bool(msg.onboard_control_sensors_enabled & bit),
            bool(msg.onboard_control_sensors_health & bit))


def test_hold_at_a_polygon_edge_acts_once_per_breach_and_reports_it():
    half = 0.5e-3  # the square's north edge is 55.6 m north of home
    sim = _sim(GF_ACTION=2)
    ap = sim.autopilot
    ap.set_geofence(_square(sim.home, half))
    _airborne(sim)
    assert ap.status.geofence_breached is False and _sys_status_fence_bits(ap) == (True, True, True)
    texts = _texts(sim)
    edge = _north_edge_m(sim, half)
    _go_north(sim, edge + 60.0)
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LOITER and ap.status.geofence_breached,
            max_us=sim.t_us + 40_000_000)
    at_check = sim.vehicle.p_ned_m[0]  # truth: the estimate the check used, the same tick
    assert 0.0 <= at_check - edge <= LATE_M + 0.05, at_check - edge
    # It brakes past that point (v²/2a = STOP_M at most) and flies back to it (PX4's reposition).
    furthest = [at_check]
    sim.on_step.append(lambda s: furthest.__setitem__(0, max(furthest[0], s.vehicle.p_ned_m[0])))
    sim.run(until_us=sim.t_us + 12_000_000)
    sim.on_step.pop()
    back = sim.vehicle.p_ned_m[0] - at_check
    assert _stopped(sim) and abs(back) <= HOLD_M, back
    # Past it by the braking distance: 2.66 m measured (the position loop brakes a setpoint behind the
    # vehicle harder than MPC_ACC_HOR), at most the Hold's STOP_M plus its overshoot.
    assert 1.0 <= furthest[0] - at_check <= STOP_M + TRACK_M, furthest[0] - at_check
    assert g.TEXT_FENCE in texts and "Failsafe activated: switching to Hold" in texts
    assert ap.status.failsafe and _sys_status_fence_bits(ap) == (True, True, False)
    # The pilot takes over (POSCTL, sticks centred: it holds); still outside, nothing acts again.
    assert ap.set_mode("POSCTL").accepted
    texts.clear()
    sim.run(until_us=sim.t_us + 3_000_000)
    assert ap.mode == FlightMode.POSCTL and g.TEXT_FENCE not in texts and not ap.status.failsafe
    # Back inside the breach is over; out again, it acts again.
    _go_north(sim, edge - 20.0)
    sim.run(predicate=lambda s: s.vehicle.p_ned_m[0] < edge - 19.0 and _stopped(s),
            max_us=sim.t_us + 40_000_000)
    assert ap.status.geofence_breached is False
    _go_north(sim, edge + 60.0)
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LOITER and ap.status.geofence_breached,
            max_us=sim.t_us + 40_000_000)
    assert texts.count(g.TEXT_FENCE) == 1
    sim.close()


def test_gf_predict_holds_at_the_edge():
    half = 0.5e-3
    sim = _sim(GF_ACTION=2, GF_PREDICT=1)
    ap = sim.autopilot
    ap.set_geofence(_square(sim.home, half))
    _airborne(sim)
    edge = _north_edge_m(sim, half)
    _go_north(sim, edge + 60.0)
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LOITER and ap.status.geofence_breached,
            max_us=sim.t_us + 40_000_000)
    # Seen when the test point, STOP_M + LATE_M ahead at V, had crossed the edge within the last check.
    short = edge - sim.vehicle.p_ned_m[0]
    assert STOP_M - 0.1 <= short <= STOP_M + LATE_M + 0.1, short
    sim.run(predicate=_stopped, max_us=sim.t_us + 10_000_000)
    # PX4's test point is STOP_M + LATE_M ahead (v²/2a plus one check interval's travel, jerk phase
    # omitted): it crossed the edge at most one check (LATE_M) before the breach was seen, when the
    # vehicle was STOP_M + LATE_M .. STOP_M short of the edge; the Hold's stopping point is STOP_M
    # further, so it stops LATE_M short of the edge to on it, plus the overshoot. Without the
    # prediction it was STOP_M past (the test above).
    past = sim.vehicle.p_ned_m[0] - edge
    assert -LATE_M - 0.1 <= past <= TRACK_M, past
    sim.close()


def test_a_fence_the_flying_vehicle_is_outside_of_is_discarded_with_px4s_text():
    sim = _sim(GF_ACTION=2)
    ap = sim.autopilot
    _airborne(sim)
    _go_north(sim, 60.0)
    sim.run(predicate=lambda s: abs(s.vehicle.p_ned_m[0] - 60.0) < 0.3 and _stopped(s),
            max_us=sim.t_us + 40_000_000)
    texts = _texts(sim)
    # A square of 33 m half side about home: home in it, the vehicle 60 m north not.
    ap.set_geofence(_square(sim.home, 0.3e-3))
    sim.run(until_us=sim.t_us + 1_000_000)
    fence_texts = lambda: [t for t in texts if t.startswith("Geofence")]  # noqa: E731
    assert fence_texts() == [g.TEXT_INVALID_POSITION] and ap.fence.fence.empty
    assert ap.mode == FlightMode.AUTO_LOITER and not ap.status.failsafe and not ap.status.geofence_breached
    # One about the vehicle only: home is not in it either, both texts for the one area.
    texts.clear()
    here = ap.frame.to_geodetic(*sim.vehicle.p_ned_m)
    ap.set_geofence(_square(Home(here[0] + 0.2e-3, here[1], 0.0), 0.1e-3))
    sim.run(until_us=sim.t_us + 1_000_000)
    assert fence_texts() == [g.TEXT_INVALID_HOME, g.TEXT_INVALID_POSITION] and ap.fence.fence.empty
    # One containing both is kept.
    ap.set_geofence(_square(sim.home, 1e-3))
    sim.run(until_us=sim.t_us + 1_000_000)
    assert len(ap.fence.fence.polygons) == 1 and ap.status.geofence_breached is False
    sim.close()


def test_max_horizontal_distance_returns_home():
    sim = _sim(GF_ACTION=3, GF_MAX_HOR_DIST=40.0, RTL_RETURN_ALT=10.0)
    ap = sim.autopilot
    _airborne(sim)
    texts = _texts(sim)
    _go_north(sim, 100.0)
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_RTL, max_us=sim.t_us + 40_000_000)
    # The breach is seen within one check of crossing 40 m (PX4's sphere and WGS-84 differ by < 0.1 %).
    assert 40.0 - 0.1 <= sim.vehicle.p_ned_m[0] <= 40.0 + LATE_M + 0.1
    assert g.TEXT_MAX_DIST in texts and "Failsafe activated: switching to Return" in texts
    sim.run(predicate=lambda s: not ap.armed, max_us=sim.t_us + 120_000_000)
    assert np.hypot(*sim.vehicle.p_ned_m[:2]) <= 1.0 and sim.vehicle.on_ground
    sim.close()


def test_max_altitude_lands_and_a_warning_only_warns():
    sim = _sim(GF_ACTION=5, GF_MAX_VER_DIST=6.0)
    ap = sim.autopilot
    texts = _texts(sim)
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff().accepted and ap.arm().accepted
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LAND, max_us=sim.t_us + 30_000_000)
    # Climbing at MPC_TKO_SPEED (1.5 m/s): seen within 0.3 m of 6 m, and it never got near 10 m.
    assert 6.0 <= -sim.vehicle.p_ned_m[2] <= 6.0 + 1.5 * 0.2 + 0.05
    assert g.TEXT_MAX_ALT in texts and "Failsafe activated: switching to Land" in texts
    sim.run(predicate=lambda s: not ap.armed, max_us=sim.t_us + 60_000_000)
    assert sim.vehicle.on_ground and np.hypot(*sim.vehicle.p_ned_m[:2]) <= 1.0
    sim.close()

    sim = _sim(GF_ACTION=1, GF_MAX_VER_DIST=6.0)
    ap = sim.autopilot
    texts = _texts(sim)
    _airborne(sim)
    assert texts.count(g.TEXT_MAX_ALT) == 1 and not any("switching to" in t for t in texts)
    assert ap.mode == FlightMode.AUTO_LOITER and ap.status.geofence_breached and not ap.status.failsafe
    sim.close()


def test_return_to_the_closest_rally_point_lands_there():
    sim = _sim(RTL_RETURN_ALT=10.0)
    ap = sim.autopilot
    far = ap.frame.to_geodetic(-80.0, 0.0, 0.0)
    near = ap.frame.to_geodetic(60.0, 30.0, 0.0)
    ap.set_geofence(None, [g.RallyPoint(far[0], far[1], 0.0, True),
                           g.RallyPoint(near[0], near[1], 0.0, True)])
    _airborne(sim)
    texts = _texts(sim)
    _go_north(sim, 45.0)  # home 45 m away, the near rally point 33.5 m, the far one 125 m
    sim.run(predicate=lambda s: abs(s.vehicle.p_ned_m[0] - 45.0) < 0.3 and _stopped(s),
            max_us=sim.t_us + 40_000_000)
    assert ap.return_to_launch().accepted
    sim.run(predicate=lambda s: not ap.armed, max_us=sim.t_us + 120_000_000)
    assert "RTL: returning to rally point 2" in texts
    assert np.hypot(sim.vehicle.p_ned_m[0] - 60.0, sim.vehicle.p_ned_m[1] - 30.0) <= 1.0
    assert sim.vehicle.on_ground
    sim.close()


def test_rtl_type_2_returns_home_past_a_closer_rally_point():
    sim = _sim(RTL_RETURN_ALT=10.0, RTL_TYPE=2)
    ap = sim.autopilot
    near = ap.frame.to_geodetic(50.0, 0.0, 0.0)
    ap.set_geofence(None, [g.RallyPoint(near[0], near[1], 0.0, True)])
    _airborne(sim)
    _go_north(sim, 45.0)
    sim.run(predicate=lambda s: abs(s.vehicle.p_ned_m[0] - 45.0) < 0.3 and _stopped(s),
            max_us=sim.t_us + 40_000_000)
    assert ap.return_to_launch().accepted
    sim.run(predicate=lambda s: not ap.armed, max_us=sim.t_us + 120_000_000)
    assert np.hypot(*sim.vehicle.p_ned_m[:2]) <= 1.0
    sim.close()


def test_arming_outside_the_fence_is_denied_over_mavlink():
    from test_gcs_geofence import final_ack, item, upload
    from test_gcs_helpers import GroundStation, exchange, make_link, of_type, texts

    sim = _sim(GF_ACTION=2)
    gs = GroundStation()
    link = make_link(sim.autopilot, gs)
    ap = sim.autopilot
    try:
        home = sim.home
        # An exclusion circle of 20 m around home, uploaded before the first position estimate (PX4:
        # no valid home yet, so _updateFence discards nothing): the vehicle stands inside it.
        fence = [item(gs, 0, m2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, home.lat_deg, home.lon_deg, p1=20.0)]
        assert not ap.estimate.valid
        assert final_ack(upload(link, gs, fence)).type == m2.MAV_MISSION_ACCEPTED
        assert len(ap.fence.fence.circles) == 1
        sim.run(predicate=lambda s: "Geofence" in s.autopilot.status.prearm_reason, max_us=30_000_000)
        arm = gs.mav.command_long_encode(1, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        got = exchange(link, gs, arm, rounds=6)
        (ack,) = of_type(got, "COMMAND_ACK")
        assert ack.command == m2.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == m2.MAV_RESULT_DENIED
        assert "Arming denied: Preflight Fail: Geofence: approaching or outside geofence" in texts(got)
        assert not ap.armed
        # GF_ACTION 0: the fence is not checked, arming is allowed.
        disarm = gs.mav.command_long_encode(1, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
        ap.params.set("GF_ACTION", 0)
        got = exchange(link, gs, arm, rounds=6)
        assert of_type(got, "COMMAND_ACK")[0].result == m2.MAV_RESULT_ACCEPTED and ap.armed
        exchange(link, gs, disarm, rounds=6)
        assert not ap.armed
        ap.params.set("GF_ACTION", 2)
        # The same fence uploaded with a valid home: PX4 discards the area home is in and says so
        # (checkHomeRequirementsForGeofence), so nothing refuses arming.
        got = upload(link, gs, fence)
        assert final_ack(got).type == m2.MAV_MISSION_ACCEPTED
        assert "Geofence invalid, doesn't contain Home position" in texts(got) and ap.fence.fence.empty
        assert len(link.geofence.circles) == 1  # the link keeps what was uploaded, as PX4's dataman
        got = exchange(link, gs, arm, rounds=6)
        assert of_type(got, "COMMAND_ACK")[0].result == m2.MAV_RESULT_ACCEPTED and ap.armed
    finally:
        link.close()
        gs.close()
        sim.close()


def _back_at_the_breach_check(sim):
    """Stopped where Hold (GF_PREDICT 0) flies back to: where the check saw the breach, 0 .. LATE_M past
    the 30 m circle, within HOLD_M (the braking past it passes through zero speed farther out)."""
    def back():
        past = np.hypot(*sim.vehicle.p_ned_m[:2]) - 30.0
        return _stopped(sim) and -HOLD_M <= past <= LATE_M + HOLD_M
    return back


def _mavsdk_breach_setup(sim):
    home = sim.home
    return home, home.lat_deg + math.degrees(60.0 / g.EARTH_RADIUS_M)  # 60 m north


def test_mavsdk_uploads_a_fence_then_the_vehicle_holds_at_its_breach():
    mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python 4.x (pip install mavsdk) not installed")
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.geofence import Circle, FenceType, Geofence, GeofenceData, Point
    from test_gcs_helpers import SimThread, free_udp_port

    from mavsitl.link import gcs

    port = free_udp_port()
    sim = _sim(GF_ACTION=2)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("api", "127.0.0.1", port),)))
    loop = SimThread(sim, 4.0).start()
    client = None
    ap = sim.autopilot
    try:
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        client = mavsdk.Mavsdk(cfg)
        client.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = client.first_autopilot(15.0)
        assert system is not None, "no autopilot discovered within 15 s"
        loop.wait(lambda: ap.status.prearm_ok, 30.0, "pre-arm checks")  # past start-up, see test_gcs_geofence
        home, north = _mavsdk_breach_setup(sim)
        data = GeofenceData(polygons=[], circles=[Circle(point=Point(latitude_deg=home.lat_deg,
                                                                     longitude_deg=home.lon_deg),
                                                         radius=30.0, fence_type=FenceType.INCLUSION)])
        Geofence(system).upload_geofence(data)
        assert ap.fence.fence.circles[0].radius_m == pytest.approx(30.0)
        loop.wait(lambda: ap.status.prearm_ok, 30.0, "pre-arm checks")
        action = Action(system)
        action.set_takeoff_altitude(10.0)
        action.arm()
        action.takeoff()
        loop.wait(lambda: ap.mode == FlightMode.AUTO_LOITER and ap.status.alt_rel_m > 9.7, 30.0, "takeoff")
        action.goto_location(north, home.lon_deg, home.alt_msl_m + 10.0, 0.0)
        loop.wait(lambda: ap.status.geofence_breached and ap.mode == FlightMode.AUTO_LOITER, 40.0, "breach")
        loop.wait(_back_at_the_breach_check(sim), 15.0, "stopped back where the breach was seen")
    finally:
        try:
            loop.close()
        finally:
            if client is not None:
                client.destroy()
            link.close()
            sim.close()


def test_mavsdk_grpc_uploads_a_fence_then_the_vehicle_holds_at_its_breach(tmp_path):
    """The same through mavsdk_server (mavsdk-grpc); and the breach's STATUSTEXT reaches it."""
    from test_gcs_helpers import SimThread, free_udp_port
    from test_mavsdk import GrpcClient

    from mavsitl.link import gcs

    port = free_udp_port()
    sim = _sim(GF_ACTION=2)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("api", "127.0.0.1", port),)))
    loop = SimThread(sim, 4.0).start()
    client = None
    ap = sim.autopilot
    try:
        client = GrpcClient(port, tmp_path / "mavsdk_server.log")
        from mavsdk_grpc.geofence import Circle, FenceType, GeofenceData, Point

        loop.wait(lambda: ap.status.prearm_ok, 30.0, "pre-arm checks")  # past start-up, see test_gcs_geofence
        home, north = _mavsdk_breach_setup(sim)
        data = GeofenceData([], [Circle(Point(home.lat_deg, home.lon_deg), 30.0, FenceType.INCLUSION)])
        client.run(client.drone.geofence.upload_geofence(data))
        assert ap.fence.fence.circles[0].radius_m == pytest.approx(30.0)
        loop.wait(lambda: ap.status.prearm_ok, 30.0, "pre-arm checks")
        act = client.drone.action
        client.run(act.set_takeoff_altitude(10.0))
        client.run(act.arm())
        client.run(act.takeoff())
        loop.wait(lambda: ap.mode == FlightMode.AUTO_LOITER and ap.status.alt_rel_m > 9.7, 30.0, "takeoff")
        client.run(act.goto_location(north, home.lon_deg, home.alt_msl_m + 10.0, 0.0))
        loop.wait(lambda: ap.status.geofence_breached and ap.mode == FlightMode.AUTO_LOITER, 40.0, "breach")
        loop.wait(_back_at_the_breach_check(sim), 15.0, "stopped back where the breach was seen")

        def text_arrived():
            client.idle(0.02)  # the client's event loop reads its streams only while it runs
            return g.TEXT_FENCE in client.texts

        loop.wait(text_arrived, 5.0, "the breach's STATUSTEXT at the client")
    finally:
        try:
            if client is not None:
                client.close()
        finally:
            try:
                loop.close()
            finally:
                link.close()
                sim.close()


def test_a_scenario_flies_its_plan_fence_and_returns_at_the_breach(tmp_path):
    """A scenario whose .plan has a fence: the waypoint beyond it is not reached, GF_ACTION 3 returns
    home, and the failsafe check finds the breach's text."""
    import json

    from mavsitl import scenario as S

    lat0, lon0 = 47.397742, 8.545594
    half = 0.3e-3  # the circle's radius: 33.4 m on PX4's sphere
    plan = {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2,
                        "plannedHomePosition": [lat0, lon0, 488], "items": [
                            {"type": "SimpleItem", "autoContinue": True, "command": 22, "doJumpId": 1,
                             "frame": 3, "params": [0, 0, 0, None, lat0, lon0, 10]},
                            {"type": "SimpleItem", "autoContinue": True, "command": 16, "doJumpId": 2,
                             "frame": 3, "params": [0, 0, 0, None, lat0 + 3 * half, lon0, 10]}]},
            "geoFence": {"version": 2, "polygons": [], "circles": [
                {"circle": {"center": [lat0, lon0], "radius": half * math.pi / 180 * g.EARTH_RADIUS_M},
                 "inclusion": True, "version": 1}]},
            "rallyPoints": {"version": 2, "points": []}}
    (tmp_path / "m.plan").write_text(json.dumps(plan))
    scn = S.load_scenario({
        "duration_s": 120.0, "truth": True, "airframe": "iris", "mission_file": "m.plan",
        "params": {"GF_ACTION": 3, "RTL_RETURN_ALT": 10.0},
        "actions": [{"at_s": 3.0, "do": "arm"}, {"on": "armed", "do": "start_mission"}],
        "assert": [{"check": "failsafe_within_s", "limit": 60.0, "text": "^Geofence: approaching"},
                   {"check": "landed_within_m_of_home", "limit": 1.5},
                   {"check": "max_horizontal_speed_m_s", "limit": 6.0}],
    }, base_dir=tmp_path)
    assert scn.geofence.circles[0].radius_m == pytest.approx(33.36, abs=0.01)
    run = S.run_scenario(scn)
    checks = S.evaluate_checks(scn, run)
    assert run.run_problems() == [] and all(c.passed for c in checks), [S.check_line(c) for c in checks]
    texts = [e["text"] for e in run.events]
    assert "Failsafe activated: switching to Return" in texts and "Mission item 1 reached" not in texts
