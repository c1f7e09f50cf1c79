"""Waypoints flown through as PX4 does (issue #19): legs against the analytic trapezoid and PX4's corner
speed rule, the corner inside the acceptance radius, a hold time that stops, a continuous setpoint."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavsitl.autopilot import control as C
from mavsitl.autopilot.autopilot import FlightMode
from mavsitl.autopilot.trajectory import CORNER_ACC_SCALE, Segment
from mavsitl.engine.simulator import Simulator
from mavsitl.mission import MissionItem

ALT_M = 10.0
CRUISE = 5.0  # MPC_XY_CRUISE default
ACC = 3.0  # MPC_ACC_HOR default
DT = 0.004  # the autopilot's tick


def _corner_speed(turn_rad: float, d: float) -> float:
    """PX4's TrajMath computeMaxSpeedInWaypoint(alpha, accel, d) = sqrt(accel·d·tan(alpha/2)), alpha the
    angle between the legs at the waypoint (π − the turn), accel the corner's (CORNER_ACC_SCALE·MPC_ACC_HOR;
    PX4 plans with MPC_XY_TRAJ_P·MPC_ACC_HOR); capped at the cruise speed."""
    alpha = math.pi - turn_rad
    return min(CRUISE, math.sqrt(CORNER_ACC_SCALE * ACC * d * math.tan(alpha / 2.0)))


def _fly(points_ne, *, acceptance_m: float, holds=None, max_s: float = 200.0, wind=None, params=None,
         jumps=None, hook=None, delays=None, speeds=None):
    """Take off to ALT_M, then a mission through ``points_ne`` (m north, east of home, and the altitude
    above home where a point has a third number) on the truth.

    ``jumps``: {index in points_ne: (target index, repeat)}, a DO_JUMP inserted after that waypoint
    (the targets counted in the mission's items); ``delays``: {index: s}, a NAV_DELAY after it;
    ``speeds``: {index: m/s}, a DO_CHANGE_SPEED (ground speed) after it;
    ``hook(sim)`` runs every step during the mission.
    Returns (ap, rec, t_start_us): rec rows are (t_us, truth p, truth v, setpoint p, v, a)."""
    sim = Simulator.from_options(airframe="iris", seed=3, log_rate_hz=0, truth=True, wind=wind,
                                 params={"MIS_TAKEOFF_ALT": ALT_M, **(params or {})})
    ap = sim.autopilot
    holds = holds or {}
    jumps = jumps or {}
    delays = delays or {}
    speeds = speeds or {}
    items = []
    for k, pt in enumerate(points_ne):
        alt = pt[2] if len(pt) > 2 else ALT_M
        lat, lon, _ = ap.frame.to_geodetic(pt[0], pt[1], -alt)
        items.append(MissionItem.waypoint(len(items), lat, lon, alt, hold_s=holds.get(k, 0.0),
                                          acceptance_radius_m=acceptance_m))
        if k in jumps:
            items.append(MissionItem.jump(len(items), *jumps[k]))
        if k in delays:
            items.append(MissionItem(len(items), mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_NAV_DELAY,
                                     float(delays[k])))
        if k in speeds:
            items.append(MissionItem(len(items), mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_DO_CHANGE_SPEED,
                                     1.0, float(speeds[k]), -1.0))
    assert ap.load_mission(items).accepted
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff(ALT_M).accepted and ap.arm().accepted
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LOITER, max_us=sim.t_us + 30_000_000)
    sim.run(until_us=sim.t_us + 2_000_000)  # settle in the hold
    rec = []

    def sample(s):
        if s.t_us % 4000 == 0:
            sp = ap.setpoint[C.S_POS : C.S_ACC + 3]
            rec.append((s.t_us, *s.vehicle.p_ned_m, *s.vehicle.v_ned_m_s, *sp))

    sim.on_step.append(sample)
    if hook is not None:
        sim.on_step.append(hook)
    t_start = sim.t_us
    assert ap.start_mission().accepted
    last = len(items) - 1
    sim.run(predicate=lambda s: any(seq == last for seq, _, _ in ap.reached_log),
            max_us=sim.t_us + int(max_s * 1e6))
    sim.run(until_us=sim.t_us + 2_000_000)
    sim.close()
    return ap, np.array(rec), t_start


def test_collinear_waypoints_are_flown_at_cruise_with_ramps_at_the_ends_only():
    pts = [(30.0, 0.0), (60.0, 0.0), (90.0, 0.0), (120.0, 0.0)]
    ap, rec, t0 = _fly(pts, acceptance_m=2.0)
    reached = {seq: t for seq, t, _ in ap.reached_log}
    assert sorted(reached) == [0, 1, 2, 3]
    # One trapezoid over the whole line: L / v plus v / (2a) for each of the two ramps. The last item is
    # reached once the setpoint has stopped there (and the vehicle is inside), the same instant; 0.1 s
    # covers the tick the mission starts on and the reach test's tick.
    expected = 120.0 / CRUISE + CRUISE / ACC
    assert (reached[3] - t0) * 1e-6 == pytest.approx(expected, abs=0.1)
    # Through the middle waypoints at cruise: the vehicle's speed where it passes them (truth).
    t = rec[:, 0]
    p = rec[:, 1:4]
    v = rec[:, 4:7]
    for n, _ in pts[:-1]:
        i = int(np.argmin(np.abs(p[:, 0] - n) + (t < t0) * 1e9))
        assert np.hypot(*v[i, :2]) == pytest.approx(CRUISE, rel=0.03), f"at {n} m north"


@pytest.mark.parametrize("acceptance_m", [2.0, 10.0])
def test_square_legs_match_the_corner_speed_rule_and_corners_stay_inside_the_acceptance_radius(acceptance_m):
    side = 50.0
    pts = [(side, 0.0), (side, side), (0.0, side), (0.0, 0.0)]
    ap, rec, _ = _fly(pts, acceptance_m=acceptance_m)
    reached = [(seq, t) for seq, t, _ in ap.reached_log]
    assert [s for s, _ in reached] == [0, 1, 2, 3]
    # A middle leg runs from the middle of one 90° corner to the middle of the next: half of each arc
    # (radius R = d / tan(45°), at the corner speed v_c), the straight between the tangent points
    # (L − 2d at cruise) and the deceleration to v_c and the acceleration from it, each costing
    # (v − v_c)² / (2 a v) over the same distance at cruise.
    d = acceptance_m
    vc = _corner_speed(math.pi / 2, d)
    arc = (math.pi / 2) * d / math.tan(math.pi / 4)
    expected = arc / vc + (side - 2 * d) / CRUISE + (CRUISE - vc) ** 2 / (ACC * CRUISE)
    for (_, ta), (_, tb) in zip(reached[:2], reached[1:3], strict=True):
        # 0.1 s: the reach is the first tick with the setpoint past the arc's middle and the vehicle inside.
        assert (tb - ta) * 1e-6 == pytest.approx(expected, abs=0.1)
    # Faster than stopping at every waypoint, which costs v / a on top of L / v: by 0.75 s at 2 m (the
    # corner at 2.45 m/s), 2.5 s at 10 m (at cruise on a 10 m radius).
    stop_leg = side / CRUISE + CRUISE / ACC
    assert (reached[2][1] - reached[1][1]) * 1e-6 < stop_leg - 0.5
    # The vehicle (truth) comes within the acceptance radius of every corner; the setpoint's arc comes
    # to d·tan(θ/4) of it.
    p = rec[:, 1:4]
    sp = rec[:, 7:10]
    for n, e in pts[:3]:
        closest = np.min(np.hypot(p[:, 0] - n, p[:, 1] - e))
        assert closest <= acceptance_m
        sp_closest = np.min(np.hypot(sp[:, 0] - n, sp[:, 1] - e))
        assert sp_closest == pytest.approx(d * math.tan(math.pi / 8), abs=0.02)
    # The corner speed itself, the setpoint's speed at the arc's middle.
    vsp = np.hypot(rec[:, 10], rec[:, 11])
    i = int(np.argmin(np.hypot(sp[:, 0] - side, sp[:, 1])))
    assert vsp[i] == pytest.approx(vc, rel=0.01)


def test_a_waypoint_with_a_hold_time_stops_there():
    hold_s = 3.0
    pts = [(20.0, 0.0), (40.0, 0.0), (60.0, 0.0)]
    ap, rec, _ = _fly(pts, acceptance_m=2.0, holds={1: hold_s})
    reached = {seq: t for seq, t, _ in ap.reached_log}
    t = rec[:, 0]
    v = np.linalg.norm(rec[:, 4:7], axis=1)
    # The reach is the setpoint at rest there with the vehicle inside the acceptance radius, still
    # braking behind it (PX4's hold time counts from the same instant); it is still within a second.
    settle_us = 1_000_000
    during = (t >= reached[1] + settle_us) & (t < reached[1] + hold_s * 1e6)
    assert during.sum() > 0.9 * (hold_s - 1.0) / DT
    assert v[during].max() < 0.2
    braking = (t >= reached[1]) & (t < reached[1] + settle_us)
    assert np.all(np.diff(v[braking]) < 0.01)
    # The waypoint before it is flown through (PX4 brakes for the hold, not before): the setpoint
    # passes it at cruise.
    sp = rec[:, 7:10]
    i = int(np.argmin(np.abs(sp[:, 0] - 20.0)))
    assert np.hypot(*rec[i, 10:12]) == pytest.approx(CRUISE, rel=1e-9)
    # The next leg starts when the hold is over (one tick to notice it).
    assert reached[2] - reached[1] >= hold_s * 1e6


def test_the_setpoint_is_continuous_through_the_corners():
    side = 50.0
    pts = [(side, 0.0), (side, side), (0.0, side), (0.0, 0.0)]
    ap, rec, t0 = _fly(pts, acceptance_m=2.0)
    t_last = max(t for seq, t, _ in ap.reached_log if seq == 3)
    m = (rec[:, 0] > t0) & (rec[:, 0] <= t_last)
    sp, sv, sa = rec[m, 7:10], rec[m, 10:13], rec[m, 13:16]
    assert np.all(np.isfinite(sp)) and np.all(np.isfinite(sv))
    # Position: each tick's step is the mean of the two velocities times the tick (no jump); 1 mm.
    step_err = np.linalg.norm(np.diff(sp, axis=0) - 0.5 * (sv[1:] + sv[:-1]) * DT, axis=1)
    assert step_err.max() < 1e-3
    # Velocity: no step larger than the acceleration limit allows in a tick (+ 10 % for the ticks that
    # join a straight and an arc), but the last leg's stop: a trapezoid in ticks ends within two ticks'
    # braking of rest and snaps to it.
    dv = np.linalg.norm(np.diff(sv, axis=0), axis=1)
    stop = int(np.argmax(np.linalg.norm(sv[1:], axis=1) == 0.0))  # the tick it comes to rest
    assert stop > 0.9 * len(dv)
    assert np.delete(dv, stop).max() <= 1.1 * ACC * DT
    assert dv[stop] <= 2.2 * ACC * DT
    # Acceleration: within MPC_ACC_HOR; on the arcs the centripetal v²/R = CORNER_ACC_SCALE·MPC_ACC_HOR.
    assert np.linalg.norm(sa, axis=1).max() <= ACC + 1e-9


@pytest.mark.parametrize("turn_deg", [0.0, 45.0, 90.0, 135.0])
def test_corner_geometry_on_the_segment_alone(turn_deg):
    """The setpoint alone (no vehicle): arc radius, closest approach d·tan(θ/4), centripetal acceleration,
    exit point and speed, against the geometry of PX4's corner rule."""
    d = 3.0
    th = math.radians(turn_deg)
    a = np.array([0.0, 0.0, -10.0])
    b = np.array([40.0, 0.0, -10.0])
    c = b + 40.0 * np.array([math.cos(th), math.sin(th), 0.0])
    kw = dict(v_xy=CRUISE, v_up=3.0, v_dn=1.5, acc_xy=ACC, acc_z=2.0)
    seg = Segment(a, b, **kw, corner_to=c, acc_rad_m=d)
    vc = _corner_speed(th, d)
    u2 = (c - b) / np.linalg.norm(c - b)
    assert seg.corner is not None and seg.v_end == pytest.approx(vc, rel=1e-12)
    # The next leg, chained as the mission chains it at the reach: the arc hands over to it at its end.
    seg.successor = Segment(seg.corner.p2, c, **kw)
    S = C.empty_setpoint()
    pos, vel, acc = [], [], []
    while not seg.done:
        seg.step(DT, S)
        pos.append(S[C.S_POS : C.S_POS + 3].copy())
        vel.append(S[C.S_VEL : C.S_VEL + 3].copy())
        acc.append(S[C.S_ACC : C.S_ACC + 3].copy())
    pos, vel, acc = np.array(pos), np.array(vel), np.array(acc)
    # The arc ends d past the waypoint on the next leg, at the corner speed along it.
    np.testing.assert_allclose(pos[-1], b + d * u2, atol=vc * DT + 1e-9)
    np.testing.assert_allclose(vel[-1], vc * u2, atol=1e-9)
    closest = np.min(np.linalg.norm(pos - b, axis=1))
    assert closest == pytest.approx(d * math.tan(th / 4), abs=vc * DT)
    if turn_deg > 0:
        radius = d / math.tan(th / 2)
        mid = int(np.argmin(np.linalg.norm(pos - b, axis=1)))
        assert np.linalg.norm(acc[mid]) == pytest.approx(vc**2 / radius, rel=1e-9)
        assert vc**2 / radius <= CORNER_ACC_SCALE * ACC + 1e-9
    # A successor chained now starts where the arc ends, at its speed: no jump at the handover.
    start, v0 = seg.exit_state()
    np.testing.assert_allclose(start, pos[-1], atol=1e-9)
    assert v0 == pytest.approx(vc, rel=1e-12)


def test_a_near_reversal_is_stopped_at():
    d = 2.0
    a, b = np.zeros(3), np.array([30.0, 0.0, 0.0])
    c = b + 30.0 * np.array([math.cos(math.radians(178)), math.sin(math.radians(178)), 0.0])
    seg = Segment(a, b, v_xy=CRUISE, v_up=3.0, v_dn=1.5, acc_xy=ACC, acc_z=2.0, corner_to=c, acc_rad_m=d)
    # sqrt(3·2·tan(1°)) = 0.32 m/s: below the fly-through minimum, so a stop at b as before.
    assert _corner_speed(math.radians(178), d) < 0.5
    assert seg.corner is None and seg.length == pytest.approx(30.0)


def _check_limits_and_passes(ap, rec, pts, acceptance_m):
    """Setpoint acceleration within MPC_ACC_HOR (5 % for the ticks joining a straight and an arc) and
    the vehicle (truth) inside the acceptance radius of every waypoint, each reached from inside."""
    sa = rec[:, 13:16]
    assert np.nanmax(np.hypot(sa[:, 0], sa[:, 1])) <= 1.05 * ACC
    p = rec[:, 1:4]
    for n, e in pts:
        assert np.min(np.hypot(p[:, 0] - n, p[:, 1] - e)) <= acceptance_m, (n, e)
    assert [q for q, _, _ in ap.reached_log] == list(range(len(pts)))
    assert max(dd for _, _, dd in ap.reached_log) <= acceptance_m


def test_a_short_leg_after_a_straight_on_waypoint_is_braked_for_before_it():
    # (40, 0) straight on, then a 4 m leg into a 90° corner: that corner's arc (d = 1 m, half of what is
    # left of the leg after the first arc) is flown at sqrt(a·d) = 1.73 m/s, so the straight-on waypoint
    # at most at sqrt(1.73² + 2·a·(4 − 2 − 1)) = 3 m/s, not at cruise (then 19 m/s² on the arc).
    pts = [(40.0, 0.0), (44.0, 0.0), (44.0, 40.0)]
    ap, rec, _ = _fly(pts, acceptance_m=2.0)
    _check_limits_and_passes(ap, rec, pts, 2.0)
    sp = rec[:, 7:10]
    i = int(np.argmin(np.hypot(sp[:, 0] - 40.0, sp[:, 1])))
    assert np.hypot(*rec[i, 10:12]) == pytest.approx(math.sqrt(ACC * 1.0 + 2 * ACC * 1.0), rel=0.01)


def test_a_zigzag_of_short_legs_keeps_to_the_acceleration_limit():
    # 4 m legs at 90° after a straight-on waypoint: every corner at sqrt(a·2 m) = 2.45 m/s, with no straight
    # between the arcs, so the straight-on one no faster either.
    pts = [(30.0, 0.0), (34.0, 0.0), (34.0, 4.0), (38.0, 4.0), (38.0, 8.0), (42.0, 8.0), (42.0, 12.0),
           (70.0, 12.0)]
    ap, rec, _ = _fly(pts, acceptance_m=2.0)
    _check_limits_and_passes(ap, rec, pts, 2.0)


def test_a_corner_entered_too_fast_is_flown_wider_at_the_acceleration_limit():
    # Only the next leg's end known (no look-ahead), 5 m/s at the start of a 2 m straight before a
    # 1.73 m/s arc: it can brake to 3.9 m/s, and flies R = v²/a instead of R = 1 m.
    kw = dict(v_xy=CRUISE, v_up=3.0, v_dn=1.5, acc_xy=ACC, acc_z=2.0)
    b, c = np.array([4.0, 0.0, -10.0]), np.array([4.0, 40.0, -10.0])
    seg = Segment(np.array([2.0, 0.0, -10.0]), b, **kw, v0=5.0, corner_to=c, acc_rad_m=1.0)
    S = C.empty_setpoint()
    acc = []
    while seg._piece < 2:
        seg.step(DT, S)
        acc.append(np.linalg.norm(S[C.S_ACC : C.S_ACC + 3]))
    v_in = math.sqrt(5.0**2 - 2 * ACC * 1.0)
    assert seg.corner.speed == pytest.approx(v_in, abs=2 * ACC * DT)
    assert seg.corner.radius == pytest.approx(seg.corner.speed**2 / ACC, rel=1e-9)
    assert max(acc) <= ACC * (1 + 1e-9)


def test_an_estimator_reset_before_a_corner_keeps_the_flythrough():
    pts = [(50.0, 0.0), (50.0, 50.0), (0.0, 50.0)]
    done = []

    def reset(s):
        ap = s.autopilot
        # An xy reset (no step) on leg 0's straight, 20 m before the corner, through the reset handler.
        if not done and ap.mission_current == 0 and s.vehicle.p_ned_m[0] > 30.0:
            ap.ekf.reset_count_xy += 1
            ap.ekf.reset_delta_xy_m[:] = 0.0
            ap._estimator_resets()
            done.append(s.t_us)

    ap, rec, _ = _fly(pts, acceptance_m=2.0, hook=reset)
    assert done
    vc = _corner_speed(math.pi / 2, 2.0)
    sp = rec[:, 7:10]
    i = int(np.argmin(np.hypot(sp[:, 0] - 50.0, sp[:, 1])))
    assert np.hypot(*rec[i, 10:12]) == pytest.approx(vc, rel=0.01)
    p, v = rec[:, 1:4], rec[:, 4:7]
    near = np.hypot(p[:, 0] - 50.0, p[:, 1]) < 3.0
    assert np.linalg.norm(v[near], axis=1).min() >= 0.95 * vc


def test_a_corner_into_a_steep_climb_keeps_to_the_vertical_acceleration_limit():
    # Level, then 20 m up over 4 m: the arc's normal is vertical at its start, so it is flown at
    # MPC_ACC_UP_MAX/2 = 2 m/s², not MPC_ACC_HOR.
    acc_z = 2.0
    pts = [(30.0, 0.0, ALT_M), (34.0, 0.0, ALT_M + 20.0), (60.0, 0.0, ALT_M + 20.0)]
    ap, rec, _ = _fly(pts, acceptance_m=2.0)
    sa = rec[:, 13:16]
    assert np.nanmax(np.abs(sa[:, 2])) <= 1.05 * acc_z
    assert np.nanmax(np.hypot(sa[:, 0], sa[:, 1])) <= 1.05 * ACC
    assert [q for q, _, _ in ap.reached_log] == [0, 1, 2]
    kw = dict(v_xy=CRUISE, v_up=3.0, v_dn=1.5, acc_xy=ACC, acc_z=acc_z)
    a, b, c = np.array([0.0, 0, -10]), np.array([30.0, 0, -10]), np.array([34.0, 0, -30])
    seg = Segment(a, b, **kw, corner_to=c, acc_rad_m=2.0)
    assert seg.corner_acc == pytest.approx(acc_z, rel=1e-12)


def test_a_lagging_vehicle_is_never_reported_at_a_waypoint_outside_its_radius():
    # A 10 m/s wind from the west across the first leg and a slow position loop: the vehicle lags its
    # corner's arc by more than the 1 m radius (reported at 2.3 m before). It flies to the waypoint.
    acc = 1.0
    pts = [(30.0, 0.0), (30.0, 30.0), (0.0, 30.0)]
    ap, rec, _ = _fly(pts, acceptance_m=acc, wind={"speed_m_s": 10.0, "from_deg": 270.0},
                      params={"MPC_XY_P": 0.2})
    assert [q for q, _, _ in ap.reached_log] == [0, 1, 2]
    t, p = rec[:, 0], rec[:, 1:4]
    for seq, t_us, dd in ap.reached_log:
        assert dd <= acc + 1e-9
        i = int(np.argmin(np.abs(t - t_us)))
        assert np.hypot(p[i, 0] - pts[seq][0], p[i, 1] - pts[seq][1]) <= acc + 0.05  # truth, ± a tick


def test_a_nested_do_jump_mission_turns_each_corner_onto_the_leg_then_flown():
    # 0 P0, 1 P1, 2 P2, 3 JUMP→1 ×1, 4 P4, 5 P5, 6 P6, 7 JUMP→3 ×1, 8 P8: flown P0 P1 P2 P1 P2 P4 P5 P6
    # P1 P2 P4 P5 P6 P8; at the first P6 the outer jump restarts the inner one's counter, so the
    # corner turns towards P1, not P4 (the look-ahead that kept the inner counter turned to P4).
    pts = [(15.0, 0.0), (15.0, 15.0), (0.0, 15.0), (0.0, 30.0), (15.0, 45.0), (30.0, 30.0), (30.0, 0.0)]
    jumps = {2: (1, 1), 5: (3, 1)}
    changes = []

    def watch(s):
        seg = s.autopilot._segment
        if not changes or changes[-1][0] is not seg:
            changes.append((seg, seg.a.copy() if seg is not None else None))

    ap, rec, t0 = _fly(pts, acceptance_m=2.0, jumps=jumps, hook=watch, max_s=300)
    flown = [q for q, _, _ in ap.reached_log if ap.mission[q].command == 16]
    assert flown == [0, 1, 2, 1, 2, 4, 5, 6, 1, 2, 4, 5, 6, 8]
    # Every segment that turned a corner handed over to the leg its corner turned onto.
    for (prev, _), (seg, _) in zip(changes[:-1], changes[1:], strict=True):
        if prev is not None and prev.corner is not None:
            assert prev.successor is seg
            np.testing.assert_allclose(seg.b, prev.corner.to, atol=1e-9)
    t_last = max(t for q, t, _ in ap.reached_log if q == 8)
    m = (rec[:, 0] > t0) & (rec[:, 0] <= t_last)
    sp, sv = rec[m, 7:10], rec[m, 10:13]
    step_err = np.linalg.norm(np.diff(sp, axis=0) - 0.5 * (sv[1:] + sv[:-1]) * DT, axis=1)
    assert step_err.max() < 1e-3
    # Velocity: within a tick's acceleration (+ 10 % for the ticks that join a straight and an arc); a
    # restart mid-arc would step it by the corner speed (~2 m/s). The stops (at P2, before the reversal
    # to P1; at the end) snap the trapezoid's last ticks of braking to rest, v ≈ sqrt(2a·v·dt) = 2a·dt
    # and up to a tick more with the tick's phase.
    dv = np.linalg.norm(np.diff(sv, axis=0), axis=1)
    stops = np.linalg.norm(sv[1:], axis=1) == 0.0
    assert dv[~stops].max() <= 1.1 * ACC * DT
    assert dv[stops].max() <= 3.0 * ACC * DT


def test_a_nav_delay_stops_at_the_waypoint_before_it_and_waits_there():
    delay_s = 3.0
    pts = [(20.0, 0.0), (40.0, 0.0), (40.0, 20.0)]
    ap, rec, _ = _fly(pts, acceptance_m=2.0, delays={1: delay_s})
    reached = {seq: t for seq, t, _ in ap.reached_log}
    assert [it.command for it in ap.mission] == [16, 16, mavlink.MAV_CMD_NAV_DELAY, 16]
    assert list(ap._reached_seqs)[-4:] == [0, 1, 2, 3]  # the delay's reach as its wait ends
    # PX4 (NAV_DELAY) holds for param1 s: the waypoint before it is stopped at, not flown through (the
    # setpoint at rest there), and the next leg starts delay_s after that reach (+ a tick).
    t, sv = rec[:, 0], np.linalg.norm(rec[:, 10:13], axis=1)
    sp = rec[:, 7:10]
    wp = ap._legs[1].target_ned  # (40, 0) as the mission's degE7 put it (within 1 cm)
    i = int(np.argmin(np.linalg.norm(sp - wp, axis=1)))
    assert sv[i] == 0.0 and np.linalg.norm(sp[i] - wp) < 1e-6
    during = (t >= reached[1]) & (t < reached[1] + delay_s * 1e6)
    assert during.sum() > 0.9 * delay_s / DT and sv[during].max() == 0.0
    moving = t[(t > reached[1]) & (sv > 0)]
    assert (moving[0] - reached[1]) * 1e-6 == pytest.approx(delay_s, abs=2 * DT)


def test_a_corner_entered_too_fast_is_reached_at_its_closest_approach_with_no_turn_back():
    # The review's case in a mission: 5 m/s at the start of a 2 m straight before a 1 m corner (as a
    # restart can start one), flown as the wider arc R = v²/a. Its middle is 3.9 m from the waypoint; the
    # reach is at the arc's closest approach instead, and the setpoint never heads back to the waypoint.
    pts = [(30.0, 0.0), (30.0, 40.0)]
    done = []

    def hook(s):
        ap = s.autopilot
        if not done and ap.mission_current == 0 and ap.setpoint[C.S_POS] >= 27.0:
            seg = ap._segment
            corner_to, acc_rad_m, ahead = seg.plan
            p = ap.params.values
            ap._segment = Segment(ap._sp_pos.copy(), seg.b, v_xy=ap.cruise_speed_m_s,
                                  v_up=ap.climb_speed_m_s, v_dn=ap.descent_speed_m_s, acc_xy=p.MPC_ACC_HOR,
                                  acc_z=p.MPC_ACC_UP_MAX * 0.5, v0=5.0, corner_to=corner_to,
                                  acc_rad_m=acc_rad_m, ahead=ahead)
            done.append(s.t_us)

    ap, rec, _ = _fly(pts, acceptance_m=1.0, hook=hook)
    assert done
    m = rec[:, 0] > done[0]
    t, sp, sv = rec[m, 0], rec[m, 7:9], rec[m, 10:12]
    to_wp = np.array(pts[0]) - sp
    dist = np.hypot(to_wp[:, 0], to_wp[:, 1])
    i = int(np.argmax(dist < 0.2))  # the arc passes within 0.2 m of it (0.12 m)
    assert dist[i] < 0.2
    i += int(np.argmax(np.diff(dist[i:]) > 0))  # its closest approach
    reached = {seq: (tt, dd) for seq, tt, dd in ap.reached_log}
    assert sorted(reached) == [0, 1]
    # Reached inside the radius within 0.5 s of the setpoint's closest approach (the vehicle lags it).
    assert reached[0][1] <= 1.0
    assert 0.0 <= (reached[0][0] - t[i]) * 1e-6 <= 0.5
    # No turn back: after the closest approach no velocity setpoint points towards the waypoint.
    toward = np.einsum("ij,ij->i", sv[i + 1 :], to_wp[i + 1 :])
    assert toward.max() <= 0.0


def test_do_change_speed_between_flown_through_waypoints_brakes_at_the_acceleration_limit():
    # DO_CHANGE_SPEED 1 m/s after (30, 0), flown through at 2.45 m/s: the next leg starts at the arc's
    # speed and brakes to 1 m/s at MPC_ACC_HOR (it stepped to 1 m/s in one tick, 362 m/s²).
    pts = [(30.0, 0.0), (30.0, 30.0), (0.0, 30.0)]
    ap, rec, t0 = _fly(pts, acceptance_m=2.0, speeds={0: 1.0}, max_s=150.0)
    assert [q for q, _, _ in ap.reached_log] == [0, 2, 3]  # seq 1 the DO_CHANGE_SPEED
    t_last = max(t for seq, t, _ in ap.reached_log if seq == 3)
    m = (rec[:, 0] > t0) & (rec[:, 0] <= t_last)
    sv, sa = rec[m, 10:13], rec[m, 13:16]
    assert np.nanmax(np.linalg.norm(sa, axis=1)) <= 1.05 * ACC
    dv = np.linalg.norm(np.diff(sv, axis=0), axis=1)
    stop = int(np.argmax(np.linalg.norm(sv[1:], axis=1) == 0.0))  # the last stop snaps to rest
    assert stop > 0.9 * len(dv)
    assert np.delete(dv, stop).max() <= 1.05 * ACC * DT
    # 1 m/s on the legs after the change, within 1 %.
    t1 = next(t for seq, t, _ in ap.reached_log if seq == 0)
    after = np.linalg.norm(sv[rec[m, 0] > t1 + 5e6], axis=1)
    assert after.max() == pytest.approx(1.0, rel=0.01)


def test_an_estimator_reset_on_a_corner_arc_shifts_it_with_no_velocity_step():
    pts = [(50.0, 0.0), (50.0, 50.0), (0.0, 50.0)]
    done = []

    def reset(s):
        ap = s.autopilot
        seg = ap._segment
        # An xy reset with no step 20 % into the first corner's arc, through the reset handler.
        if (not done and ap.mission_current == 0 and seg is not None and seg._piece == 1
                and seg._sigma > 0.2 * seg.corner.length):
            ap.ekf.reset_count_xy += 1
            ap.ekf.reset_delta_xy_m[:] = 0.0
            ap._estimator_resets()
            done.append(s.t_us)

    ap, rec, _ = _fly(pts, acceptance_m=2.0, hook=reset)
    assert done
    assert [q for q, _, _ in ap.reached_log] == [0, 1, 2]
    k = int(np.searchsorted(rec[:, 0], done[0]))
    sv = rec[k - 50 : k + 50, 10:13]
    assert np.linalg.norm(np.diff(sv, axis=0), axis=1).max() <= 1.1 * ACC * DT
