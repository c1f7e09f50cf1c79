"""The built-in autopilot: full flights on every preset (sensor-based estimation), commander, modes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from mavsitl.autopilot.autopilot import FlightMode, OffboardSetpoint
from mavsitl.bench.mission import fly_standard_mission
from mavsitl.engine.simulator import Simulator
from mavsitl.mission import MissionError, MissionItem

PRESETS = ["pelican", "iris", "hexa_x", "octa_x"]
SEED = 7


@pytest.fixture(scope="module", params=PRESETS)
def flight(request):
    sim, script = fly_standard_mission(request.param, seed=SEED, hold_s=30.0, log_rate_hz=50.0)
    return request.param, sim, script


def test_takeoff_and_hold(flight):
    _, sim, script = flight
    lg = sim.log
    hold = lg.between(script.t_hold_start_us * 1e-6, script.t_mission_start_us * 1e-6)
    assert hold.t_s[-1] - hold.t_s[0] >= 29.9
    target = hold.sp_p_ned_m[0]
    assert target[2] == pytest.approx(-10.0, abs=0.05)  # 10 m above home (home z = 0 at arming)
    horiz = np.hypot(hold.p_ned_m[:, 0] - target[0], hold.p_ned_m[:, 1] - target[1])
    assert horiz.max() <= 0.5
    assert np.abs(hold.p_ned_m[:, 2] - target[2]).max() <= 0.3


def test_every_waypoint_reached_within_its_acceptance_radius(flight):
    _, sim, _ = flight
    reached = sim.autopilot.reached_log
    assert [seq for seq, _, _ in reached] == [0, 1, 2, 3]
    for seq, _, d in reached:
        assert d <= 2.0, f"waypoint {seq} reached at {d:.2f} m"
    # Against the truth too: where the vehicle really was when the autopilot declared the waypoint.
    lg = sim.log
    for (_, t_us, _), item in zip(reached, sim.autopilot.mission, strict=False):
        i = int(np.argmin(np.abs(lg.t_s - t_us * 1e-6)))
        target = np.array(sim.autopilot.frame.to_ned(item.lat_deg, item.lon_deg, sim.home.alt_msl_m + item.z))
        assert np.hypot(*(lg.p_ned_m[i, :2] - target[:2])) <= 2.0


def test_returns_lands_near_home_and_disarms(flight):
    _, sim, script = flight
    ap = sim.autopilot
    assert script.state == "done" and not ap.armed
    assert sim.vehicle.on_ground and not sim.vehicle.crashed
    assert np.hypot(*sim.vehicle.p_ned_m[:2]) <= 1.0
    texts = [e.text for e in ap.events]
    for expected in (
        "Armed by external command",
        "Takeoff detected",
        "Mission item 3 reached",
        "RTL: returning home",
        "Landing detected",
        "Disarmed by landing",
    ):
        assert expected in texts
    # Disarmed COM_DISARM_LAND (2 s) after the landing was detected.
    t = {e.text: e.t_us for e in ap.events}
    assert t["Disarmed by landing"] - t["Landing detected"] == 2_000_000


def test_estimator_against_truth_over_the_flight(flight):
    _, sim, _ = flight
    lg = sim.log
    m = lg.armed.astype(bool)
    att = np.degrees(np.sqrt(np.mean(lg.attitude_error_rad()[m] ** 2)))
    pos = np.sqrt(np.mean(np.sum((lg.est_p_ned_m[m] - lg.p_ned_m[m]) ** 2, axis=1)))
    vel = np.sqrt(np.mean(np.sum((lg.est_v_ned_m_s[m] - lg.v_ned_m_s[m]) ** 2, axis=1)))
    assert att <= 1.0
    assert pos <= 0.5
    assert vel <= 0.2


# Commander, modes and commands -------------------------------------------------------------------


def test_custom_mode_encoding_matches_px4_table():
    # gcs-vehicle-protocol.md §2, and pymavlink's own PX4 mode map.
    table = {
        "MANUAL": 65536,
        "ALTCTL": 131072,
        "POSCTL": 196608,
        "AUTO.TAKEOFF": 33816576,
        "AUTO.LOITER": 50593792,
        "AUTO.MISSION": 67371008,
        "AUTO.RTL": 84148224,
        "AUTO.LAND": 100925440,
        "OFFBOARD": 393216,
    }
    for name, custom in table.items():
        m = FlightMode.from_name(name)
        assert m.custom_mode == custom
        assert FlightMode.from_custom_mode(custom) is m
        key = {
            "AUTO.LOITER": "LOITER",
            "AUTO.MISSION": "MISSION",
            "AUTO.RTL": "RTL",
            "AUTO.LAND": "LAND",
            "AUTO.TAKEOFF": "TAKEOFF",
        }.get(name, name)
        _, main, sub = mavutil.px4_map[key]
        assert (m.main_mode, m.sub_mode) == (main, sub)
    with pytest.raises(ValueError, match="unknown flight mode 'AUTO.FLIP'"):
        FlightMode.from_name("AUTO.FLIP")


def _sim(**kw):
    return Simulator.from_options(airframe="iris", seed=3, log_rate_hz=0, **kw)


def test_arming_with_an_unhealthy_sensor_is_refused_with_a_reason():
    sim = _sim(sensors={"mag": {"enabled": False}})
    sim.run(until_us=3_000_000)
    ok, why = sim.autopilot.arm()
    assert not ok
    assert "Compass Sensor 0 missing" in why
    assert sim.autopilot.pop_events()[-1].severity == mavlink.MAV_SEVERITY_CRITICAL
    sim = _sim(sensors={"gps": {"time_to_first_fix_s": 100.0}})
    sim.run(until_us=3_000_000)
    ok, why = sim.autopilot.arm()
    assert not ok and "no GPS data" in why
    ok, why = sim.autopilot.arm(force=True)
    assert ok  # PX4's force-arm (21196) skips the checks


def test_arming_before_the_estimate_converged_is_refused():
    sim = _sim()
    sim.run(until_us=500_000)
    ok, why = sim.autopilot.arm()
    assert not ok and "estimator still aligning" in why


def test_takeoff_accepted_while_disarmed_then_climbs_on_arming():
    sim = _sim(params={"MIS_TAKEOFF_ALT": 4.0})
    ap = sim.autopilot
    sim.run(until_us=3_000_000)
    assert ap.takeoff() == (True, "")
    assert ap.mode is FlightMode.AUTO_TAKEOFF and not ap.armed
    assert ap.arm().accepted
    sim.run(predicate=lambda s: ap.mode is FlightMode.AUTO_LOITER, max_us=20_000_000)
    assert -sim.vehicle.p_ned_m[2] == pytest.approx(4.0, abs=0.3)
    assert ap.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    assert ap.disarm() == (False, "Disarming denied: not landed")


def test_preflight_auto_disarm():
    sim = _sim(params={"COM_DISARM_PRFLT": 2.0})
    ap = sim.autopilot
    sim.run(until_us=3_000_000)
    ap.set_mode("AUTO.LOITER")
    assert ap.arm().accepted
    sim.run(until_us=4_900_000)
    assert ap.armed
    sim.run(until_us=5_200_000)
    assert not ap.armed
    assert "Disarmed by auto preflight disarming" in [e.text for e in ap.pop_events()]


def test_offboard_needs_a_stream_and_is_left_when_it_stops():
    sim = _sim(params={"MIS_TAKEOFF_ALT": 5.0})
    ap = sim.autopilot
    sim.run(until_us=3_000_000)
    ap.arm()
    ap.takeoff()
    sim.run(predicate=lambda s: ap.mode is FlightMode.AUTO_LOITER, max_us=20_000_000)
    ok, why = ap.set_mode("OFFBOARD")
    assert not ok and "no offboard setpoint stream" in why
    target = (3.0, -2.0, -6.0)

    def stream(s):
        if s.t_us < t_stop_us and s.ticks % 10 == 0:  # 25 Hz
            ap.set_offboard_position(target, yaw_rad=0.5)

    t_stop_us = sim.t_us + 8_000_000
    sim.on_step.append(stream)
    sim.run_for(0.1)
    assert ap.set_mode("OFFBOARD").accepted
    sim.run(until_us=t_stop_us)
    assert ap.mode is FlightMode.OFFBOARD
    np.testing.assert_allclose(sim.vehicle.p_ned_m, target, atol=0.3)
    # Setpoints stop: after COM_OF_LOSS_T (1 s) the vehicle holds where it is.
    sim.run(until_us=t_stop_us + 1_100_000)
    assert ap.mode is FlightMode.AUTO_LOITER
    assert "Offboard signal lost: switching to Hold" in [e.text for e in ap.pop_events()]
    sim.run_for(3.0)
    np.testing.assert_allclose(sim.vehicle.p_ned_m, target, atol=0.4)


def test_invalid_mission_is_rejected_by_the_autopilot_with_the_reason():
    sim = _sim()
    bad = [MissionItem.takeoff(0, 5.0), MissionItem.jump(1, 5, 1)]
    ok, why = sim.autopilot.load_mission(bad)
    assert not ok
    assert (
        why
        == "Mission rejected: mission item 1: DO_JUMP: target item 5 does not exist (mission has items 0..1)"
    )
    assert sim.autopilot.mission == []
    # The same check with the MAV_MISSION_RESULT for the upload's MISSION_ACK; also what only the
    # vehicle knows (a takeoff altitude not above home).
    with pytest.raises(MissionError, match="target item 5 does not exist") as exc:
        sim.autopilot.validate_mission(bad)
    assert exc.value.result == mavlink.MAV_MISSION_INVALID
    low = [MissionItem.takeoff(0, -2.0)]
    with pytest.raises(MissionError, match="NAV_TAKEOFF: altitude -2.0 m is not above home") as exc:
        sim.autopilot.validate_mission(low)
    assert exc.value.result == mavlink.MAV_MISSION_INVALID_PARAM7 and exc.value.index == 0
    assert sim.autopilot.validate_mission([MissionItem.takeoff(0, 5.0)]) == [MissionItem.takeoff(0, 5.0)]


def test_mission_with_jump_loiter_and_land_on_truth():
    # DO_JUMP repeats, NAV_LOITER_TIME waits, DO_CHANGE_SPEED applies, NAV_LAND ends the mission.
    sim = _sim(truth=True, params={"MIS_TAKEOFF_ALT": 5.0})
    ap = sim.autopilot
    fr = ap.frame
    lat1, lon1, _ = fr.to_geodetic(8.0, 0.0, -5.0)
    lat2, lon2, _ = fr.to_geodetic(8.0, 8.0, -5.0)
    items = [
        MissionItem.takeoff(0, 5.0),
        MissionItem.change_speed(1, 2.0),
        MissionItem.waypoint(2, lat1, lon1, 5.0, acceptance_radius_m=1.0),
        MissionItem(
            3,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink.MAV_CMD_NAV_LOITER_TIME,
            2.0,
            x=int(round(lat2 * 1e7)),
            y=int(round(lon2 * 1e7)),
            z=5.0,
        ),
        MissionItem.jump(4, 2, 1),
        MissionItem.land(5),
    ]
    assert ap.load_mission(items).accepted
    sim.run(until_us=1_500_000)
    assert ap.arm().accepted
    assert ap.start_mission().accepted
    announced = []  # what a GCS sends as MISSION_ITEM_REACHED: one per reach, by the count
    ticks_with_two = []

    def watch(s):
        new = ap.reached_since(len(announced))
        assert len(announced) + len(new) == ap.status.mission_reached_count
        if len(new) > 1:
            ticks_with_two.append(s.t_us)
        announced.extend(new)

    sim.on_step.append(watch)
    sim.run(predicate=lambda s: not ap.armed, max_us=200_000_000)
    seqs = [s for s, _, _ in ap.reached_log]
    assert seqs == [2, 3, 2, 3]  # the jump repeated items 2..3 once
    # Takeoff and DO_CHANGE_SPEED are reached too; the repeated 2 and 3 count again.
    assert announced == [0, 1, 2, 3, 2, 3]
    assert len(ticks_with_two) == 1  # takeoff, then DO_CHANGE_SPEED on the spot, in one tick
    assert ap.reached_since(6) == [] and ap.reached_since(4) == [2, 3]
    assert ap.status.mission_reached_count == 6 and ap.status.mission_reached == 3
    assert ap.cruise_speed_m_s == 2.0
    # NAV_LOITER_TIME: the next item starts no earlier than 2 s after the loiter point was reached.
    (_, t_loiter, _), (_, t_next, _) = ap.reached_log[1], ap.reached_log[2]
    assert t_next - t_loiter >= 2_000_000 + 8.0 / 2.0 * 1e6
    assert np.hypot(*(sim.vehicle.p_ned_m[:2] - (8.0, 8.0))) < 0.5  # landed at the loiter point
    texts = [e.text for e in ap.events]
    assert "Mission finished, landed" in texts


def _step_metrics(t_s, y, target, band=0.05):
    """(overshoot fraction, time of entering the ±band·target tube for good) of a step response."""
    over = (y.max() - target) / target
    outside = np.nonzero(np.abs(y - target) > band * abs(target))[0]
    settle = 0.0 if len(outside) == 0 else t_s[outside[-1] + 1] if outside[-1] + 1 < len(t_s) else math.inf
    return over, settle


def test_offboard_yaw_rate_step_settles_without_overshoot_and_hovers_on_normalized_thrust():
    # The ground station's case: pelican hovering on the sensors' estimate, OFFBOARD body rates
    # (0, 0, 0.5 rad/s) streamed at 25 Hz with thrust = weight / maximum collective (PX4's normalized
    # thrust). The yaw rate must settle like a well-damped loop (measured: overshoot +3.0 % at 2.5 s,
    # inside 5 % from 0.96 s; with the yaw I gain scaled like kp it was +9.2 % and 3.8 s), the
    # altitude hold on that thrust alone (measured |v_z| 0.02 m/s: the estimate's tilt), and
    # Status.thrust (VFR_HUD throttle) must report the setpoint's own number.
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0, params={"MIS_TAKEOFF_ALT": 8.0})
    ap = sim.autopilot
    sim.run(until_us=2_000_000)
    assert ap.arm().accepted and ap.takeoff().accepted
    sim.run(predicate=lambda s: ap.mode is FlightMode.AUTO_LOITER, max_us=30_000_000)
    sim.run_for(2.0)
    hover = sim.airframe.weight_N / ap.controller.max_thrust_N

    def stream(s):
        if s.ticks % 10 == 0:
            assert ap.set_offboard_rates((0.0, 0.0, 0.5), hover).accepted

    sim.on_step.append(stream)
    sim.run_for(0.1)
    assert ap.set_mode("OFFBOARD").accepted
    rec = []
    sim.on_step.append(lambda s: rec.append((s.t_us, s.vehicle.w_frd_rad_s[2], s.vehicle.v_ned_m_s[2])))
    sim.run_for(4.0)
    r = np.array(rec)
    t_s = (r[:, 0] - r[0, 0]) * 1e-6 + 0.004  # the first sample is one tick after the switch
    over, settle = _step_metrics(t_s, r[:, 1], 0.5)
    assert over <= 0.05
    assert settle <= 1.5
    assert np.abs(r[t_s >= 3.0, 2]).max() <= 0.05
    assert ap.status.thrust == pytest.approx(hover, rel=1e-12)
    assert ap.controller.thrust_N == pytest.approx(sim.airframe.weight_N, rel=1e-12)


def test_offboard_body_rates_are_flown_with_the_given_thrust():
    # SET_ATTITUDE_TARGET with the attitude ignored: body rates + thrust (PX4 vehicle_rates_setpoint).
    sim = _sim(truth=True, params={"MIS_TAKEOFF_ALT": 8.0})
    ap = sim.autopilot
    sim.run(until_us=2_000_000)
    ap.arm()
    ap.takeoff()
    sim.run(predicate=lambda s: ap.mode is FlightMode.AUTO_LOITER, max_us=20_000_000)
    hover = sim.airframe.weight_N / ap.controller.max_thrust_N  # normalized thrust: of the maximum
    sp = OffboardSetpoint(rates_frd_rad_s=(math.nan, 0.0, 0.5), thrust=hover)  # NaN: held at 0

    def stream(s):
        if s.ticks % 10 == 0:
            assert ap.set_offboard_setpoint(sp).accepted

    sim.on_step.append(stream)
    sim.run_for(0.1)
    assert ap.set_mode("OFFBOARD").accepted
    w = []
    sim.on_step.append(lambda s: w.append(s.vehicle.w_frd_rad_s.copy()))
    sim.run_for(3.0)
    w = np.array(w[int(1.5 / 0.004) :])
    # The yaw rate loop's I tail (≈ +1.8 % at 1.3 s on iris, decaying) is inside 5 %.
    assert np.abs(w[:, 2] - 0.5).max() <= 0.05 * 0.5
    assert np.abs(w[:, :2]).max() <= 0.01
    assert ap.controller.thrust_N == pytest.approx(sim.airframe.weight_N, rel=1e-12)
    assert ap.status.thrust == pytest.approx(hover, rel=1e-12)  # VFR_HUD throttle: the same scale
    assert abs(sim.vehicle.v_ned_m_s[2]) < 0.5  # hover thrust, level: no big climb or sink
    # A rate setpoint without a thrust (THROTTLE_IGNORE) keeps the last one's, as PX4.
    assert ap.set_offboard_setpoint(OffboardSetpoint(rates_frd_rad_s=(0.0, 0.0, 0.0))).accepted
    assert ap._offboard.thrust == pytest.approx(hover, rel=1e-12)
    # A thrust outside [0, 1] is refused.
    assert ap.set_offboard_rates((0.1, 0.0, 0.0), 1.5) == (
        False,
        "Offboard body-rate setpoint denied: thrust 1.5 outside [0, 1]",
    )


def test_a_bad_change_speed_item_in_a_mission_set_in_code_is_skipped_with_a_warning():
    """The link refuses such an item on upload (test_mission_validation); one that reaches the mission
    by another path (code) must not stop the flight: it is reached, skipped and said."""
    sim = _sim(truth=True, params={"MIS_TAKEOFF_ALT": 5.0})
    ap = sim.autopilot
    assert ap.load_mission([MissionItem.takeoff(0, 5.0), MissionItem.change_speed(1, 2.0, 2),
                            MissionItem.land(2)]).accepted
    ap.mission[1] = MissionItem(1, mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_DO_CHANGE_SPEED, 2.0, 0.1)
    up_before = ap.params.values.MPC_Z_VEL_MAX_UP
    sim.run(until_us=1_500_000)
    assert ap.arm().accepted and ap.start_mission().accepted
    sim.run(predicate=lambda s: not ap.armed, max_us=120_000_000)
    assert ap.params.values.MPC_Z_VEL_MAX_UP == up_before
    warned = [e for e in ap.pop_events() if "Mission item 1: speed not changed" in e.text]
    assert len(warned) == 1 and warned[0].severity == mavlink.MAV_SEVERITY_WARNING
    assert ap.landed  # the flight went on to its landing


def test_a_first_rate_setpoint_without_a_thrust_is_refused():
    """THROTTLE_IGNORE keeps the last thrust; with no earlier attitude or rate setpoint there is none."""
    sim = Simulator.from_options(airframe="iris", seed=1, log_rate_hz=0)
    ok, why = sim.autopilot.set_offboard_setpoint(OffboardSetpoint(rates_frd_rad_s=(0.0, 0.0, 0.0)))
    assert not ok and why == ("Offboard body-rate setpoint denied: thrust ignored, and no earlier "
                              "attitude or rate setpoint to keep it from")
    sim.close()


def _leg_speed_m_s(sim, ap, north_m: float) -> float:
    """Fly to ``north_m`` north of here at 10 m; the median ground speed of the leg's middle third."""
    start = sim.vehicle.p_ned_m[0]
    lat, lon, alt = ap.frame.to_geodetic(start + north_m, 0.0, -10.0)
    assert ap.reposition(lat, lon, alt).accepted
    speeds = []

    def sample(s):
        d = s.vehicle.p_ned_m[0] - start
        if north_m / 3 < d < 2 * north_m / 3:
            speeds.append(float(np.hypot(*s.vehicle.v_ned_m_s[:2])))

    sim.on_step.append(sample)
    sim.run(predicate=lambda s: abs(s.vehicle.p_ned_m[0] - start - north_m) < 0.5
            and np.hypot(*s.vehicle.v_ned_m_s[:2]) < 0.3, max_us=sim.t_us + 120_000_000)
    sim.on_step.remove(sample)
    return float(np.median(speeds))


def test_cruise_speed_follows_the_parameter_when_set_and_do_change_speed_until_reset():
    """MPC_XY_CRUISE set in flight is the next leg's speed (it was read once at start); DO_CHANGE_SPEED
    overrides it as run state, not by rewriting the parameter; -2 returns to the parameter."""
    sim = _sim(truth=True, params={"MIS_TAKEOFF_ALT": 10.0})
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff(10.0).accepted and ap.arm().accepted
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LOITER, max_us=sim.t_us + 30_000_000)
    ap.params.set("MPC_XY_CRUISE", 3.0)
    assert _leg_speed_m_s(sim, ap, 40.0) == pytest.approx(3.0, rel=0.05)
    assert ap.change_speed(6.0).accepted and ap.params.values.MPC_XY_CRUISE == 3.0
    assert _leg_speed_m_s(sim, ap, 60.0) == pytest.approx(6.0, rel=0.05)
    assert ap.change_speed(-2.0).accepted
    assert _leg_speed_m_s(sim, ap, 40.0) == pytest.approx(3.0, rel=0.05)
    # Climb and descent: overrides within the parameters' ranges, the parameters untouched.
    up, dn = ap.params.values.MPC_Z_VEL_MAX_UP, ap.params.values.MPC_Z_VEL_MAX_DN
    assert ap.change_speed(1.5, 2).accepted and ap.climb_speed_m_s == 1.5
    assert ap.change_speed(99.0, 3).accepted and ap.descent_speed_m_s == 4.0  # the range's top
    assert not ap.change_speed(0.1, 2).accepted  # below the range
    assert (ap.params.values.MPC_Z_VEL_MAX_UP, ap.params.values.MPC_Z_VEL_MAX_DN) == (up, dn)
    assert ap.change_speed(-2.0, 2).accepted and ap.climb_speed_m_s == up
    sim.close()


def test_rtl_descends_to_rtl_descend_alt_and_waits_rtl_land_delay_there():
    """PX4's Return: climb to RTL_RETURN_ALT, fly home, descend to RTL_DESCEND_ALT, wait RTL_LAND_DELAY
    there, land. From 30 m with RTL_DESCEND_ALT 15 and a 3 s delay: the hover over home is at 15 m
    (within 0.5 m) for 3 s (within one 0.25 s sample), then the landing."""
    sim = _sim(truth=True, params={"MIS_TAKEOFF_ALT": 30.0, "RTL_RETURN_ALT": 30.0, "RTL_DESCEND_ALT": 15.0,
                                   "RTL_LAND_DELAY": 3.0, "MPC_TKO_SPEED": 3.0})
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff().accepted and ap.arm().accepted
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LOITER, max_us=sim.t_us + 60_000_000)
    assert ap.return_to_launch().accepted
    alts, ts = [], []
    sim.on_step.append(lambda s: (alts.append(-s.vehicle.p_ned_m[2]), ts.append(s.t_s)))
    texts = []
    sim.on_step.append(lambda s: texts.extend((s.t_s, e.text) for e in ap.pop_events()))
    sim.run(predicate=lambda s: not ap.armed, max_us=sim.t_us + 120_000_000)
    t_desc = next(t for t, x in texts if x == "RTL: descending to 15.0 m above home")
    t_land = next(t for t, x in texts if x == "RTL: landing")
    alts, ts = np.array(alts), np.array(ts)
    held = (ts > t_land - 3.0) & (ts < t_land)
    assert np.abs(alts[held] - 15.0).max() <= 0.5
    assert t_land - t_desc >= 3.0
    # Before the descent it flew at the return altitude; it ends on the ground.
    assert np.abs(alts[(ts > t_desc - 1.0) & (ts < t_desc)] - 30.0).max() <= 0.5
    assert sim.vehicle.on_ground
    sim.close()


def test_com_arm_wo_gps_decides_whether_a_mode_without_position_needs_the_gps():
    """PX4's COM_ARM_WO_GPS: 1 (default) does not ask for the GPS in a mode that needs no position
    (ALTCTL); 0 asks for it in every mode."""
    for allow, want_gps_failure in ((1, False), (0, True)):
        sim = _sim(sensors={"gps": {"time_to_first_fix_s": 100.0}}, params={"COM_ARM_WO_GPS": allow})
        ap = sim.autopilot
        assert ap.set_mode("ALTCTL").accepted
        sim.run(until_us=5_000_000)
        ok, why = ap.prearm_check()
        # (With the GPS check passed, the estimator's own convergence check is the next one asked.)
        assert not ok and ("no GPS data" in why) == want_gps_failure, why
        sim.close()


def test_mission_do_items_go_to_the_payload_and_unknown_navigation_items_fly_as_waypoints():
    """A camera item triggers the payload at once, an item nobody acts on is skipped with the payload's
    warning; LOITER_TO_ALT (flown as a waypoint) is flown to its position; each is reached in order."""
    from mavsitl.autopilot import control as C

    sim = _sim(truth=True, params={"MIS_TAKEOFF_ALT": 5.0})
    ap = sim.autopilot
    fr = ap.frame
    lat1, lon1, _ = fr.to_geodetic(8.0, 0.0, -5.0)
    lat2, lon2, _ = fr.to_geodetic(8.0, 8.0, -5.0)
    items = [
        MissionItem.takeoff(0, 5.0),
        MissionItem(1, mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_DO_DIGICAM_CONTROL, x=1),
        MissionItem.waypoint(2, lat1, lon1, 5.0, acceptance_radius_m=1.0),
        MissionItem(3, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_LOITER_TO_ALT, 1.0,
                    x=int(round(lat2 * 1e7)), y=int(round(lon2 * 1e7)), z=5.0),
        MissionItem(4, mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_CONDITION_YAW, 90.0),
        MissionItem.land(5),
    ]
    assert ap.load_mission(items).accepted
    sim.run(until_us=1_500_000)
    assert ap.arm().accepted and ap.start_mission().accepted
    in_flight = []

    def watch(s):
        if ap.status.alt_rel_m > 2.0 and not in_flight:
            in_flight.append((ap.control_mode, ap.trajectory_setpoint(), ap.setpoint))

    sim.on_step.append(watch)
    sim.run(predicate=lambda s: not ap.armed, max_us=120_000_000)
    assert ap.reached_since(0) == [0, 1, 2, 3, 4]
    assert ap.payload.trigger_count == 1
    texts = [e.text for e in ap.events]
    assert any("CONDITION_YAW" in t and "skipped" in t for t in texts)
    assert "Mission finished, landed" in texts
    # The LOITER_TO_ALT's position was flown to: landed there (the land item is "here").
    assert np.hypot(*(sim.vehicle.p_ned_m[:2] - (8.0, 8.0))) < 0.5
    # The accessors the link's streams read: the controller mode, and a copy of the setpoint.
    mode, sp_copy, sp_live = in_flight[0]
    assert mode == C.CTRL_POS
    assert sp_copy is not sp_live and sp_copy.shape == sp_live.shape
    sim.close()
