"""Offboard control through the real simulator: SET_POSITION_TARGET_LOCAL_NED streamed by a pymavlink
ground station (10 Hz simulated, with MAVSDK's type masks), followed, and left when the stream stops.

The simulator ticks in the test thread (see test_gcs_flight.Flight); the setpoint is sent between
ticks, so timing is exact in simulated time. The checks are on the simulator's truth against the
setpoint, with the controller's settling tolerance stated per check, and on the wire (HEARTBEAT mode,
COMMAND_ACK, STATUSTEXT).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_flight import Flight, flight_session
from test_gcs_helpers import of_type, texts

from mavsitl.frames import euler_from_quat
from mavsitl.link import gcs

NAN = math.nan
MASK_POSITION_YAW = 2552  # MAVSDK set_position_ned: ignore velocity, acceleration, yaw rate
MASK_VELOCITY_YAW = 2503  # MAVSDK set_velocity_ned: ignore position, acceleration, yaw rate
SETPOINT_TICKS = 25  # one setpoint per 25 ticks = 0.1 s simulated (10 Hz; PX4 needs >= 2 Hz)
OFFBOARD = gcs.px4_custom_mode("OFFBOARD")
HOLD = gcs.px4_custom_mode("AUTO.LOITER")


@pytest.fixture
def flight():
    # The offboard API link (MAVSDK's, 14540 in PX4 SITL).
    with flight_session(seed=5, link_name="api") as f:
        yield f


def setpoint(gs, mask: int, p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), yaw: float = 0.0):
    return gs.mav.set_position_target_local_ned_encode(
        0, 1, 1, m2.MAV_FRAME_LOCAL_NED, mask, *p, *v, 0.0, 0.0, 0.0, yaw, 0.0
    )


def stream(f: Flight, msg, duration_s: float) -> list:
    """Send ``msg`` every SETPOINT_TICKS for ``duration_s`` simulated seconds; the messages received."""
    got = []
    for _ in range(int(round(duration_s / (SETPOINT_TICKS * 0.004)))):
        f.gs.send(msg)
        got.extend(f.step(SETPOINT_TICKS))
    return got


def heading_deg(sim) -> float:
    return math.degrees(float(euler_from_quat(sim.vehicle.q_nb_wxyz)[2]))


def test_offboard_follows_setpoints_and_leaves_when_they_stop(flight):
    f, gs, sim = flight, flight.gs, flight.sim
    ap = sim.autopilot
    mav = gs.mav
    f.until(lambda ms: of_type(ms, "HEARTBEAT"), 2.0, "HEARTBEAT")
    # Take off to 5 m and hold.
    gs.send(mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 5.0, m2.MAV_PARAM_TYPE_REAL32))
    f.until(lambda ms: of_type(ms, "PARAM_VALUE"), 0.5, "PARAM_VALUE echo")

    def prearm(ms):
        return any(
            m.onboard_control_sensors_health & m2.MAV_SYS_STATUS_PREARM_CHECK
            for m in of_type(ms, "SYS_STATUS")
        )

    f.until(prearm, 40.0, "pre-arm")
    assert f.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m2.MAV_RESULT_ACCEPTED
    assert f.command(m2.MAV_CMD_NAV_TAKEOFF).result == m2.MAV_RESULT_ACCEPTED
    f.until(
        lambda ms: any(m.custom_mode == HOLD and m.base_mode & 128 for m in of_type(ms, "HEARTBEAT")),
        30.0,
        "Hold",
    )
    f.step(500)

    # OFFBOARD without a setpoint stream is refused, with the reason (PX4 behaves so).
    before = len(f.all)
    ack = f.command(m2.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    assert ack.result == m2.MAV_RESULT_DENIED
    f.step(2)
    assert any("OFFBOARD denied" in t for t in texts(f.all[before:]))

    # Position setpoint (MAVSDK's mask): stream 1 s, switch, fly there, hold heading 90°.
    target = np.array([10.0, 5.0, -6.0])
    pos_sp = setpoint(gs, MASK_POSITION_YAW, p=tuple(target), yaw=math.pi / 2)
    stream(f, pos_sp, 1.0)
    assert ap.status.mode_name == "AUTO.LOITER"  # a stream alone does not change the mode
    gs.send(pos_sp)
    assert f.command(m2.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == m2.MAV_RESULT_ACCEPTED
    got = stream(f, pos_sp, 15.0)
    assert all(m.custom_mode == OFFBOARD for m in of_type(got, "HEARTBEAT"))
    assert np.linalg.norm(sim.vehicle.p_ned_m - target) < 0.3  # settled: controller tolerance
    assert np.linalg.norm(sim.vehicle.v_ned_m_s) < 0.2
    assert heading_deg(sim) == pytest.approx(90.0, abs=3.0)
    lp = of_type(got, "LOCAL_POSITION_NED")[-1]  # what the GCS sees: the estimate, 1 m accuracy
    assert np.linalg.norm(np.array([lp.x, lp.y, lp.z]) - target) < 1.0

    # Velocity setpoint: 1.5 m/s north, level, for 6 s; heading held at 90°.
    vel = np.array([1.5, 0.0, 0.0])
    p0 = sim.vehicle.p_ned_m.copy()
    stream(f, setpoint(gs, MASK_VELOCITY_YAW, v=tuple(vel), yaw=math.pi / 2), 4.0)
    vs = []
    for _ in range(20):  # the last 2 s: steady state
        stream(f, setpoint(gs, MASK_VELOCITY_YAW, v=tuple(vel), yaw=math.pi / 2), 0.1)
        vs.append(sim.vehicle.v_ned_m_s.copy())
    assert np.max(np.linalg.norm(np.array(vs) - vel, axis=1)) < 0.2
    moved = sim.vehicle.p_ned_m - p0
    # ∫v dt over 6 s, less the ~1 s acceleration ramp: 7.5..9 m north, nothing sideways or vertical.
    assert 7.5 < moved[0] < 9.0 and abs(moved[1]) < 0.5 and abs(moved[2]) < 0.5
    assert ap.status.mode_name == "OFFBOARD"

    # The stream stops: COM_OF_LOSS_T after the last setpoint the vehicle switches to Hold by itself.
    t_last_sp = sim.t_s - SETPOINT_TICKS * 0.004  # sent before the last block of ticks
    loss_s = ap.params.get("COM_OF_LOSS_T")
    before = len(f.all)
    while ap.status.mode_name == "OFFBOARD" and sim.t_s < t_last_sp + loss_s + 1.0:
        f.step(1)
    assert ap.status.mode_name == "AUTO.LOITER"
    assert sim.t_s - t_last_sp == pytest.approx(loss_s, abs=0.02)  # within a few 4 ms ticks
    f.until(lambda ms: any(m.custom_mode == HOLD for m in of_type(ms, "HEARTBEAT")), 1.5, "Hold HEARTBEAT")
    assert any("Offboard signal lost" in t for t in texts(f.all[before:]))
    f.step(250 * 6)
    p_hold = sim.vehicle.p_ned_m.copy()
    f.step(250 * 2)
    assert np.linalg.norm(sim.vehicle.v_ned_m_s) < 0.2
    assert np.linalg.norm(sim.vehicle.p_ned_m - p_hold) < 0.3
    # It braked from 1.5 m/s: it stops a few metres past where the stream ended, not back at a setpoint.
    assert 0.0 < p_hold[0] - (p0[0] + moved[0]) < 6.0


def test_body_rate_setpoints_yaw_at_the_commanded_rate(flight):
    """SET_ATTITUDE_TARGET with the attitude ignored (MAVSDK set_attitude_rate's mask): yaw rate
    0.5 rad/s, roll and pitch rates 0, hover thrust, streamed at 10 Hz in OFFBOARD. The truth's
    body rates over 4 s of steady state: yaw 0.5 rad/s ± 5 %, roll and pitch within 0.02 rad/s, the
    heading advancing at the same rate, the altitude held by the hover thrust to 0.5 m."""

    f, gs, sim = flight, flight.gs, flight.sim
    ap = sim.autopilot
    mav = gs.mav
    f.until(lambda ms: of_type(ms, "HEARTBEAT"), 2.0, "HEARTBEAT")
    gs.send(mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 8.0, m2.MAV_PARAM_TYPE_REAL32))
    f.until(lambda ms: of_type(ms, "PARAM_VALUE"), 0.5, "PARAM_VALUE echo")
    f.until(
        lambda ms: any(
            m.onboard_control_sensors_health & m2.MAV_SYS_STATUS_PREARM_CHECK
            for m in of_type(ms, "SYS_STATUS")
        ),
        40.0,
        "pre-arm",
    )
    assert f.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m2.MAV_RESULT_ACCEPTED
    assert f.command(m2.MAV_CMD_NAV_TAKEOFF).result == m2.MAV_RESULT_ACCEPTED
    f.until(
        lambda ms: any(m.custom_mode == HOLD and m.base_mode & 128 for m in of_type(ms, "HEARTBEAT")),
        30.0,
        "Hold",
    )
    f.step(500)

    yaw_rate = 0.5
    # Offboard thrust is normalized to the maximum collective thrust: hover is weight / maximum.
    hover = sim.airframe.weight_N / ap.controller.max_thrust_N
    rates_sp = gs.mav.set_attitude_target_encode(
        0, 1, 1, m2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, yaw_rate, hover
    )
    stream(f, rates_sp, 0.5)
    gs.send(rates_sp)
    assert f.command(m2.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == m2.MAV_RESULT_ACCEPTED
    # Spin-up and settling: the yaw-rate step overshoots by ~3 % and settles within 5 % in about 1 s.
    stream(f, rates_sp, 6.0)
    z0 = sim.vehicle.p_ned_m[2]
    w, yaws, ts = [], [], []
    for _ in range(40):  # 4 s
        stream(f, rates_sp, 0.1)
        w.append(sim.vehicle.w_frd_rad_s.copy())
        yaws.append(float(euler_from_quat(sim.vehicle.q_nb_wxyz)[2]))
        ts.append(sim.t_s)
    w = np.array(w)
    assert ap.status.mode_name == "OFFBOARD"
    assert np.all(np.abs(w[:, 2] - yaw_rate) <= 0.05 * yaw_rate), w[:, 2]
    assert np.max(np.abs(w[:, :2])) <= 0.02, np.max(np.abs(w[:, :2]))
    heading = np.unwrap(yaws)
    assert (heading[-1] - heading[0]) / (ts[-1] - ts[0]) == pytest.approx(yaw_rate, rel=0.05)
    assert abs(sim.vehicle.p_ned_m[2] - z0) < 0.5
    # THROTTLE_IGNORE with a thrust field of 0: PX4 keeps the last thrust, so the vehicle neither
    # drops nor climbs, and the rates still fly.
    keep_sp = gs.mav.set_attitude_target_encode(
        0, 1, 1, m2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | m2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE,
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, yaw_rate, 0.0,
    )
    stream(f, keep_sp, 3.0)
    assert ap.status.mode_name == "OFFBOARD"
    assert abs(sim.vehicle.p_ned_m[2] - z0) < 0.5
    assert sim.vehicle.w_frd_rad_s[2] == pytest.approx(yaw_rate, rel=0.05)


def test_mavsdk_offboard_position_then_velocity_then_stop():
    """MAVSDK's Offboard plugin (in-process libmavsdk) on the simulator ticking at test_mavsdk.SPEED:
    its 20 Hz wall-clock stream is 4 Hz simulated, above PX4's 2 Hz."""
    from test_mavsdk import NativeClient, Vehicle

    v = Vehicle()
    c = None
    try:
        v.loop.start()
        c = NativeClient(v.client_port)
        from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityNedYaw

        sim, ap, off = v.sim, v.sim.autopilot, Offboard(c.system)
        v.loop.wait(lambda: c.health().is_armable and c.health().is_home_position_ok, 40.0, "armable")
        c.set_takeoff_altitude(5.0)
        c.arm()
        c.takeoff()
        v.loop.wait(lambda: c.flight_mode() == "HOLD" and -v.p_ned()[2] > 4.5, 30.0, "Hold at 5 m")

        target = np.array([8.0, -4.0, -7.0])
        off.set_position_ned(PositionNedYaw(*target, 45.0))
        off.start()  # DO_SET_MODE OFFBOARD; MAVSDK waits for the ACK
        v.loop.wait(lambda: c.flight_mode() == "OFFBOARD", 2.0, "OFFBOARD mode")

        def settled():
            return np.linalg.norm(v.p_ned() - target) < 0.3 and np.linalg.norm(sim.vehicle.v_ned_m_s) < 0.2

        v.loop.wait(settled, 20.0, "at the position setpoint")
        assert heading_deg(sim) == pytest.approx(45.0, abs=3.0)

        off.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 45.0))
        t0 = sim.t_s
        v.loop.wait(lambda: sim.t_s > t0 + 4.0, 6.0, "4 s of velocity setpoints")
        assert np.linalg.norm(sim.vehicle.v_ned_m_s - np.array([0.0, 1.0, 0.0])) < 0.2
        assert c.flight_mode() == "OFFBOARD"

        off.stop()  # MAVSDK: stop streaming, then DO_SET_MODE Hold
        v.loop.wait(lambda: c.flight_mode() == "HOLD", 2.0, "HOLD after offboard.stop()")
        v.loop.wait(lambda: np.linalg.norm(sim.vehicle.v_ned_m_s) < 0.1, 8.0, "stopped in Hold")
        assert ap.status.mode_name == "AUTO.LOITER" and ap.armed
    finally:
        if c is not None:
            c.close()
        v.close()
