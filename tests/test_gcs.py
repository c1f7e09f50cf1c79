"""The GCS link's identity, telemetry and commands, against a fake vehicle over a real loopback socket."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import FakeVehicle, GroundStation, exchange, make_link, of_type, texts

from mavsitl.frames import quat_from_euler
from mavsitl.geodesy import Home, LocalFrame
from mavsitl.link import gcs
from mavsitl.link.gcs import GcsOptions, parse_endpoint, px4_custom_mode, px4_mode_name

HOME = Home()
NAN = math.nan


def cmd_long(gs, command, *p, target=(1, 1)):
    p = list(p) + [0.0] * (7 - len(p))
    return gs.mav.command_long_encode(target[0], target[1], command, 0, *p)


def cmd_int(gs, command, frame, p1=NAN, p2=NAN, p3=NAN, p4=NAN, x=0, y=0, z=NAN, target=(1, 1)):
    return gs.mav.command_int_encode(target[0], target[1], frame, command, 0, 0, p1, p2, p3, p4, x, y, z)


def acks(msgs, command=None):
    return [m for m in of_type(msgs, "COMMAND_ACK") if command is None or m.command == command]


# Identity ----------------------------------------------------------------------------------------------


def test_heartbeat_identity_is_px4_quadrotor_from_1_1_in_mavlink2(rig):
    veh, link, gs = rig
    msgs = exchange(link, gs, t_us=0)
    hb = of_type(msgs, "HEARTBEAT")
    assert len(hb) == 1
    h = hb[0]
    assert (h.get_srcSystem(), h.get_srcComponent()) == (1, 1)
    assert h.get_msgbuf()[0] == 0xFD  # MAVLink 2 magic
    assert h.type == m2.MAV_TYPE_QUADROTOR and h.autopilot == m2.MAV_AUTOPILOT_PX4
    assert h.base_mode & m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not h.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED
    assert h.custom_mode == 50593792  # AUTO.LOITER, the reference table's value
    assert h.system_status == m2.MAV_STATE_STANDBY

    veh.snap = dataclasses.replace(
        veh.snap, armed=True, mode="AUTO.MISSION", custom_mode=px4_custom_mode("AUTO.MISSION")
    )
    h = of_type(exchange(link, gs, t_us=1_000_000), "HEARTBEAT")[0]
    assert h.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED and h.system_status == m2.MAV_STATE_ACTIVE
    assert h.custom_mode == 67371008


@pytest.mark.parametrize(
    "n, mav_type", [(4, m2.MAV_TYPE_QUADROTOR), (6, m2.MAV_TYPE_HEXAROTOR), (8, m2.MAV_TYPE_OCTOROTOR)]
)
def test_mav_type_by_rotor_count(n, mav_type):
    assert gcs.mav_type_for_rotors(n) == mav_type


def test_px4_custom_mode_table_matches_the_reference():
    # The reference document's §2 table.
    table = {
        "MANUAL": 65536,
        "ALTCTL": 131072,
        "POSCTL": 196608,
        "AUTO.READY": 17039360,
        "AUTO.TAKEOFF": 33816576,
        "AUTO.LOITER": 50593792,
        "AUTO.MISSION": 67371008,
        "AUTO.RTL": 84148224,
        "AUTO.LAND": 100925440,
        "AUTO.FOLLOW_TARGET": 134479872,
        "ACRO": 327680,
        "OFFBOARD": 393216,
        "STABILIZED": 458752,
    }
    for name, value in table.items():
        assert px4_custom_mode(name) == value
        assert px4_mode_name(value) == name
    assert px4_mode_name(99 << 16) is None


def test_autopilot_version_on_request_message_and_legacy_request(rig):
    veh, link, gs = rig
    for msg in (
        cmd_long(gs, m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
        cmd_long(gs, m2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1),
    ):
        msgs = exchange(link, gs, msg)
        kinds = [m.get_type() for m in msgs if m.get_type() in ("COMMAND_ACK", "AUTOPILOT_VERSION")]
        assert kinds == ["COMMAND_ACK", "AUTOPILOT_VERSION"]  # the ACK first, then the message
        ack = acks(msgs)[0]
        assert ack.result == m2.MAV_RESULT_ACCEPTED and (ack.target_system, ack.target_component) == (
            255,
            190,
        )
        av = of_type(msgs, "AUTOPILOT_VERSION")[0]
        for cap in (
            m2.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
            m2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
            m2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
            m2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
            m2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
            m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
            m2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,  # QGC transfers fence and rally only with these
            m2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
        ):
            assert av.capabilities & cap
        # FTP is answered (PX4's NAKs, test_gcs_ftp.py) but serves no file, so it is not advertised.
        assert not av.capabilities & m2.MAV_PROTOCOL_CAPABILITY_FTP
        assert av.flight_sw_version == (1 << 24) | (15 << 16) | 255  # v1.15.0 official


def test_home_position_on_request_and_on_legacy_get_home(rig):
    veh, link, gs = rig
    veh.snap = dataclasses.replace(veh.snap, home_ned_m=np.array([3.0, 4.0, -1.0]))
    lat, lon, alt = LocalFrame(HOME).to_geodetic(3.0, 4.0, -1.0)
    for msg in (
        cmd_long(gs, m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_HOME_POSITION),
        cmd_long(gs, m2.MAV_CMD_GET_HOME_POSITION),
    ):
        msgs = exchange(link, gs, msg)
        assert acks(msgs)[0].result == m2.MAV_RESULT_ACCEPTED
        hp = of_type(msgs, "HOME_POSITION")[-1]
        assert (hp.latitude, hp.longitude, hp.altitude) == (
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1e3),
        )
        assert (hp.x, hp.y, hp.z) == pytest.approx((3.0, 4.0, -1.0))


def test_request_message_of_an_unknown_message_is_unsupported_and_nan_is_denied(rig):
    veh, link, gs = rig
    assert (
        acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_REQUEST_MESSAGE, 435)))[0].result
        == m2.MAV_RESULT_UNSUPPORTED
    )  # AVAILABLE_MODES: QGC moves on at once
    assert (
        acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_REQUEST_MESSAGE, NAN)))[0].result
        == m2.MAV_RESULT_DENIED
    )


# Telemetry scheduling ----------------------------------------------------------------------------------


def count_over(link, gs, t0_us: int, t1_us: int, step_us: int = 10_000) -> dict[str, int]:
    gs.drain()
    counts: dict[str, int] = {}
    for t in range(t0_us, t1_us + 1, step_us):
        link.service(t)
        if t % 200_000 == 0:
            for m in gs.drain():
                counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    for m in gs.drain():
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def test_default_rates_are_kept_in_simulated_time(rig):
    veh, link, gs = rig
    c = count_over(link, gs, 0, 5_000_000)
    # t = 0 .. 5 s inclusive: n = 5·rate + 1 messages for each stream.
    assert c["HEARTBEAT"] == 6
    assert c["ATTITUDE"] == 51
    assert c["GLOBAL_POSITION_INT"] == 26
    assert c["SYS_STATUS"] == 6 and c["EXTENDED_SYS_STATE"] == 6 and c["MISSION_CURRENT"] == 6
    assert c["HOME_POSITION"] == 3  # 0.5 Hz: t = 0, 2, 4 s
    assert "BATTERY_STATUS" not in c and "GPS_RAW_INT" not in c  # no battery model / GPS given here


def test_set_message_interval_changes_disables_and_restores_a_stream(rig):
    veh, link, gs = rig
    att = m2.MAVLINK_MSG_ID_ATTITUDE
    ack = acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, att, 250_000), t_us=0))[0]
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    assert count_over(link, gs, 10_000, 4_010_000)["ATTITUDE"] == 16  # 4 Hz over 4 s
    exchange(link, gs, cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1))
    assert "ATTITUDE" not in count_over(link, gs, 4_020_000, 6_000_000)
    exchange(link, gs, cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0))
    assert count_over(link, gs, 6_010_000, 7_000_000)["ATTITUDE"] == 10  # back to the default 10 Hz
    # MAVSDK's Action plugin asks for EXTENDED_SYS_STATE at 1 Hz:
    assert (
        acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 1e6)))[0].result
        == m2.MAV_RESULT_ACCEPTED
    )
    for bad in ((31337, 1e5), (NAN, NAN), (att, -5)):
        assert (
            acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, *bad)))[0].result
            == m2.MAV_RESULT_DENIED
        )


def test_telemetry_values_against_the_state(rig):
    veh, link, gs = rig
    q = quat_from_euler(0.1, -0.2, 1.0)
    veh.snap = dataclasses.replace(
        veh.snap,
        p_ned_m=np.array([10.0, -5.0, -20.0]),
        v_ned_m_s=np.array([3.0, 4.0, -1.5]),
        q_nb_wxyz=q,
        w_frd_rad_s=np.array([0.01, -0.02, 0.3]),
        landed_state=m2.MAV_LANDED_STATE_IN_AIR,
        throttle=0.55,
    )
    msgs = exchange(link, gs, t_us=0)
    g = of_type(msgs, "GLOBAL_POSITION_INT")[0]
    lat, lon, alt = LocalFrame(HOME).to_geodetic(10.0, -5.0, -20.0)
    assert (g.lat, g.lon) == (round(lat * 1e7), round(lon * 1e7))
    assert g.alt == round(alt * 1e3) and alt == pytest.approx(HOME.alt_msl_m + 20.0, abs=1e-4)
    assert g.relative_alt == 20000
    assert (g.vx, g.vy, g.vz) == (300, 400, -150)
    assert g.hdg == round(math.degrees(1.0) * 100)
    a = of_type(msgs, "ATTITUDE")[0]
    assert (a.roll, a.pitch, a.yaw) == pytest.approx((0.1, -0.2, 1.0), abs=1e-6)
    assert (a.rollspeed, a.pitchspeed, a.yawspeed) == pytest.approx((0.01, -0.02, 0.3), abs=1e-7)
    aq = of_type(msgs, "ATTITUDE_QUATERNION")[0]
    assert (aq.q1, aq.q2, aq.q3, aq.q4) == pytest.approx(tuple(q), abs=1e-7)
    lp = of_type(msgs, "LOCAL_POSITION_NED")[0]
    assert (lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz) == pytest.approx(
        (10.0, -5.0, -20.0, 3.0, 4.0, -1.5), abs=1e-6
    )
    hud = of_type(msgs, "VFR_HUD")[0]
    assert hud.groundspeed == pytest.approx(5.0) and hud.climb == pytest.approx(1.5) and hud.throttle == 55
    assert hud.alt == pytest.approx(HOME.alt_msl_m + 20.0)
    assert of_type(msgs, "EXTENDED_SYS_STATE")[0].landed_state == m2.MAV_LANDED_STATE_IN_AIR


def test_sys_status_sensor_bits_and_prearm(rig):
    veh, link, gs = rig
    s = of_type(exchange(link, gs, t_us=0), "SYS_STATUS")[0]
    for bit in (
        m2.MAV_SYS_STATUS_SENSOR_3D_GYRO,
        m2.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
        m2.MAV_SYS_STATUS_SENSOR_3D_MAG,
        m2.MAV_SYS_STATUS_SENSOR_GPS,
        m2.MAV_SYS_STATUS_PREARM_CHECK,
    ):
        assert s.onboard_control_sensors_present & bit and s.onboard_control_sensors_health & bit
    assert s.onboard_control_sensors_health & m2.MAV_SYS_STATUS_GEOFENCE  # silences MAVProxy's "fence breach"
    veh.snap = dataclasses.replace(veh.snap, armable=False, gps_ok=False)
    s = of_type(exchange(link, gs, t_us=1_000_000), "SYS_STATUS")[0]
    assert not s.onboard_control_sensors_health & m2.MAV_SYS_STATUS_PREARM_CHECK
    # Still present and enabled: QGroundControl updates "Ready to Fly" only while the bit is enabled.
    assert s.onboard_control_sensors_present & m2.MAV_SYS_STATUS_PREARM_CHECK
    assert s.onboard_control_sensors_enabled & m2.MAV_SYS_STATUS_PREARM_CHECK
    assert s.onboard_control_sensors_present & m2.MAV_SYS_STATUS_SENSOR_GPS
    assert not s.onboard_control_sensors_health & m2.MAV_SYS_STATUS_SENSOR_GPS


def test_sys_status_geofence_bit_follows_an_enforcing_vehicle(rig):
    """A mavsitl extension (PX4's SYS_STATUS leaves the bit clear): MAVProxy's fence module reads a
    clear bit as a breach."""
    veh, link, gs = rig
    fence = m2.MAV_SYS_STATUS_GEOFENCE
    for t, breached in ((0, False), (1_000_000, True)):
        veh.snap = dataclasses.replace(veh.snap, geofence_breached=breached)
        s = of_type(exchange(link, gs, t_us=t), "SYS_STATUS")[0]
        assert s.onboard_control_sensors_present & fence and s.onboard_control_sensors_enabled & fence
        assert bool(s.onboard_control_sensors_health & fence) is not breached


def test_events_become_statustext_and_long_texts_are_chunked(rig):
    veh, link, gs = rig
    long_text = "Mission rejected: mission item 3: unsupported command MAV_CMD_31000 (31000); more text"
    veh.events = [(m2.MAV_SEVERITY_INFO, "Armed by external command"), (m2.MAV_SEVERITY_WARNING, long_text)]
    st = of_type(exchange(link, gs, t_us=0), "STATUSTEXT")
    assert st[0].text == "Armed by external command" and st[0].severity == m2.MAV_SEVERITY_INFO
    chunks = [m for m in st[1:] if m.id != 0]
    assert [c.chunk_seq for c in chunks] == [0, 1]
    assert "".join(c.text for c in chunks) == long_text and all(
        c.severity == m2.MAV_SEVERITY_WARNING for c in chunks
    )


def test_mission_current_on_change_and_item_reached_once_per_item(rig):
    veh, link, gs = rig
    exchange(link, gs, t_us=0)
    veh.snap = dataclasses.replace(
        veh.snap,
        mission_count=4,
        mission_current=1,
        mission_reached=0,
        mission_state=m2.MISSION_STATE_ACTIVE,
        mode="AUTO.MISSION",
    )
    msgs = exchange(link, gs, t_us=10_000)
    mc = of_type(msgs, "MISSION_CURRENT")
    assert len(mc) == 1 and (mc[0].seq, mc[0].total, mc[0].mission_state, mc[0].mission_mode) == (1, 4, 3, 1)
    assert [m.seq for m in of_type(msgs, "MISSION_ITEM_REACHED")] == [0]
    msgs = exchange(link, gs, t_us=20_000)
    assert not of_type(msgs, "MISSION_ITEM_REACHED") and not of_type(msgs, "MISSION_CURRENT")
    # Out of mission mode: mission_mode 2 (suspended), as PX4; 0 would be "unknown".
    veh.snap = dataclasses.replace(veh.snap, mode="AUTO.LOITER", mission_current=2)
    mc = of_type(exchange(link, gs, t_us=30_000), "MISSION_CURRENT")
    assert [(m.seq, m.mission_mode) for m in mc] == [(2, 2)]


def test_sys_status_rc_receiver_bits_follow_the_sticks_as_px4(rig):
    """PX4 1.14+: present and healthy while sticks are fresh; without them unhealthy but enabled
    ("No manual control input"); a vehicle that takes no manual input sets none of the bits."""
    veh, link, gs = rig
    rc = m2.MAV_SYS_STATUS_SENSOR_RC_RECEIVER

    def bits(t_us):
        s = of_type(exchange(link, gs, t_us=t_us), "SYS_STATUS")[0]
        return tuple(
            bool(v & rc)
            for v in (
                s.onboard_control_sensors_present,
                s.onboard_control_sensors_enabled,
                s.onboard_control_sensors_health,
            )
        )

    assert bits(0) == (False, False, False)  # manual_input None
    veh.snap = dataclasses.replace(veh.snap, manual_input=False)
    assert bits(1_000_000) == (False, True, False)
    veh.snap = dataclasses.replace(veh.snap, manual_input=True)
    assert bits(2_000_000) == (True, True, True)
    veh.snap = dataclasses.replace(veh.snap, manual_input=False)
    assert bits(3_000_000) == (False, True, False)


class CountingVehicle(FakeVehicle):
    """A vehicle that counts reaches (Autopilot.reached_since semantics) and keeps them in order."""

    def __init__(self) -> None:
        super().__init__()
        self.reaches: list[int] = []

    def reach(self, *seqs: int) -> None:
        self.reaches.extend(seqs)
        self.snap = dataclasses.replace(
            self.snap, mission_reached=seqs[-1], mission_reached_count=len(self.reaches)
        )

    def reached_since(self, count: int) -> list[int]:
        return self.reaches[count:]


def test_item_reached_once_per_reach_in_order_with_a_reach_count():
    gs = GroundStation()
    veh = CountingVehicle()
    veh.snap = dataclasses.replace(veh.snap, mission_count=6, mission_reached_count=0)
    link = make_link(veh, gs)
    try:
        assert not of_type(exchange(link, gs, t_us=0), "MISSION_ITEM_REACHED")
        # A takeoff and the DO_CHANGE_SPEED after it in one tick: both (a seq comparison saw only 1).
        veh.reach(0, 1)
        assert [m.seq for m in of_type(exchange(link, gs, t_us=4000), "MISSION_ITEM_REACHED")] == [0, 1]
        veh.reach(2)
        veh.reach(3)
        assert [m.seq for m in of_type(exchange(link, gs, t_us=8000), "MISSION_ITEM_REACHED")] == [2, 3]
        # A DO_JUMP back: 2 and 3 again, and 3 is also the last seq announced before.
        veh.reach(2, 3)
        assert [m.seq for m in of_type(exchange(link, gs, t_us=12000), "MISSION_ITEM_REACHED")] == [2, 3]
        assert not of_type(exchange(link, gs, t_us=16000), "MISSION_ITEM_REACHED")
    finally:
        link.close()
        gs.close()


def test_a_link_opened_after_reaches_announces_only_the_latest():
    gs = GroundStation()
    veh = CountingVehicle()
    veh.reach(0, 1, 2)
    link = make_link(veh, gs)
    try:
        assert [m.seq for m in of_type(exchange(link, gs, t_us=0), "MISSION_ITEM_REACHED")] == [2]
        veh.reach(3)
        assert [m.seq for m in of_type(exchange(link, gs, t_us=4000), "MISSION_ITEM_REACHED")] == [3]
    finally:
        link.close()
        gs.close()


# Commands ----------------------------------------------------------------------------------------------


def test_every_command_gets_an_ack_to_its_sender_and_unknown_ones_are_unsupported(rig):
    veh, link, gs = rig
    msgs = exchange(link, gs, cmd_long(gs, 31000, 1, 2, 3))
    a = acks(msgs)
    assert len(a) == 1 and a[0].command == 31000 and a[0].result == m2.MAV_RESULT_UNSUPPORTED
    assert (a[0].target_system, a[0].target_component) == (255, 190)
    assert (a[0].get_srcSystem(), a[0].get_srcComponent()) == (1, 1)


def test_arm_disarm_and_a_rejection_with_its_reason(rig):
    veh, link, gs = rig
    assert (
        acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)))[0].result
        == m2.MAV_RESULT_ACCEPTED
    )
    assert veh.calls == [("arm", False)]
    veh.answers["disarm"] = (False, "Disarming denied: not landed")
    msgs = exchange(link, gs, cmd_long(gs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    assert acks(msgs)[0].result == m2.MAV_RESULT_DENIED
    assert texts(msgs) == ["COMPONENT_ARM_DISARM rejected: Disarming denied: not landed"]
    exchange(link, gs, cmd_long(gs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196))
    assert veh.calls[-1] == ("disarm", True)


def test_retries_are_acked_again_but_executed_once(rig):
    veh, link, gs = rig
    msg = cmd_long(gs, m2.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7)
    gs.send(msg)
    gs.send(msg)  # MAVSDK re-sends after 0.5 s with confirmation still 0
    msgs = exchange(link, gs)
    assert [a.result for a in acks(msgs)] == [m2.MAV_RESULT_ACCEPTED] * 2
    assert veh.calls == [("takeoff", None)]


def test_a_repeat_is_a_new_command_after_a_refusal_or_once_the_state_moved_on(rig):
    veh, link, gs = rig
    offboard = cmd_long(gs, m2.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    # Refused (no setpoint stream yet), then asked again a moment later: executed again, now accepted.
    veh.answers["set_mode"] = (False, "Switching to OFFBOARD denied: no offboard setpoint stream")
    assert acks(exchange(link, gs, offboard))[0].result == m2.MAV_RESULT_DENIED
    del veh.answers["set_mode"]
    assert acks(exchange(link, gs, offboard))[0].result == m2.MAV_RESULT_ACCEPTED
    assert veh.calls == [("set_mode", "OFFBOARD"), ("set_mode", "OFFBOARD")]
    # Accepted: Hold; the vehicle then leaves Hold by itself (a mission resumed); Hold again is executed.
    hold = cmd_long(gs, m2.MAV_CMD_DO_SET_MODE, 129, 4, 3)
    veh.snap = dataclasses.replace(veh.snap, mode="AUTO.LOITER", custom_mode=px4_custom_mode("AUTO.LOITER"))
    exchange(link, gs, hold)
    exchange(link, gs, hold)  # a retry: the state is what the first one left
    assert veh.calls[2:] == [("set_mode", "AUTO.LOITER")]
    veh.snap = dataclasses.replace(veh.snap, mode="AUTO.MISSION", custom_mode=px4_custom_mode("AUTO.MISSION"))
    assert acks(exchange(link, gs, hold))[0].result == m2.MAV_RESULT_ACCEPTED
    assert veh.calls[2:] == [("set_mode", "AUTO.LOITER")] * 2


def test_commands_for_another_system_or_component_fail_and_do_nothing(rig):
    veh, link, gs = rig
    for target in ((42, 1), (1, 154)):
        a = acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=target)))
        assert a[0].result == m2.MAV_RESULT_FAILED
    # Broadcast (0/0) is for us.
    assert (
        acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_NAV_LAND, target=(0, 0))))[0].result
        == m2.MAV_RESULT_ACCEPTED
    )
    assert veh.calls == [("land",)]


def test_nan_everywhere(rig):
    veh, link, gs = rig
    expect = {
        m2.MAV_CMD_COMPONENT_ARM_DISARM: m2.MAV_RESULT_DENIED,
        m2.MAV_CMD_NAV_TAKEOFF: m2.MAV_RESULT_ACCEPTED,  # NaN altitude: MIS_TAKEOFF_ALT
        m2.MAV_CMD_NAV_LAND: m2.MAV_RESULT_ACCEPTED,
        m2.MAV_CMD_NAV_RETURN_TO_LAUNCH: m2.MAV_RESULT_ACCEPTED,
        m2.MAV_CMD_DO_SET_MODE: m2.MAV_RESULT_DENIED,
        m2.MAV_CMD_DO_REPOSITION: m2.MAV_RESULT_ACCEPTED,  # all NaN: stop here
        m2.MAV_CMD_MISSION_START: m2.MAV_RESULT_ACCEPTED,
        m2.MAV_CMD_DO_CHANGE_SPEED: m2.MAV_RESULT_ACCEPTED,  # no change
        m2.MAV_CMD_SET_MESSAGE_INTERVAL: m2.MAV_RESULT_DENIED,
        m2.MAV_CMD_REQUEST_MESSAGE: m2.MAV_RESULT_DENIED,
    }
    for command, result in expect.items():
        a = acks(exchange(link, gs, cmd_long(gs, command, *[NAN] * 7)), command)
        assert len(a) == 1 and a[0].result == result, mavlink_name(command)
    assert ("takeoff", None) in veh.calls
    rep = [c for c in veh.calls if c[0] == "reposition"][0]
    assert all(math.isnan(v) for v in rep[1:])
    assert not any(c[0] in ("arm", "disarm", "set_mode", "change_speed") for c in veh.calls)


def mavlink_name(command: int) -> str:
    return m2.enums["MAV_CMD"][command].name


def test_takeoff_altitude_frames():
    gs = GroundStation()
    veh = FakeVehicle()
    link = make_link(veh, gs)
    try:
        amsl = HOME.alt_msl_m + 10.0
        cases = [
            cmd_long(gs, m2.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, NAN, NAN, NAN, amsl),  # QGC: p7 AMSL
            cmd_int(gs, m2.MAV_CMD_NAV_TAKEOFF, 0, z=amsl),
            cmd_int(gs, m2.MAV_CMD_NAV_TAKEOFF, 5, z=amsl),
            cmd_int(gs, m2.MAV_CMD_NAV_TAKEOFF, 3, z=10.0),
            cmd_int(gs, m2.MAV_CMD_NAV_TAKEOFF, 6, z=10.0),
        ]
        for msg in cases:
            link._cmd_cache.clear()
            assert acks(exchange(link, gs, msg))[0].result == m2.MAV_RESULT_ACCEPTED
        alts = [c[1] for c in veh.calls]
        assert alts == pytest.approx([10.0] * 5, abs=1e-4)
        for bad in (
            cmd_int(gs, m2.MAV_CMD_NAV_TAKEOFF, m2.MAV_FRAME_LOCAL_NED, z=10.0),
            cmd_long(gs, m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, 10.0),
        ):  # 10 m AMSL: underground
            msgs = exchange(link, gs, bad)
            assert acks(msgs)[0].result == m2.MAV_RESULT_DENIED
            assert of_type(msgs, "STATUSTEXT")
        assert len(veh.calls) == 5
    finally:
        link.close()
        gs.close()


def test_reposition_frames_and_yaw(rig):
    veh, link, gs = rig
    lat, lon = 47.3980, 8.5460
    x, y = round(lat * 1e7), round(lon * 1e7)
    amsl = HOME.alt_msl_m + 15.0
    for frame, z in ((0, amsl), (5, amsl), (3, 15.0), (6, 15.0)):
        link._cmd_cache.clear()
        a = acks(exchange(link, gs, cmd_int(gs, m2.MAV_CMD_DO_REPOSITION, frame, NAN, 1, NAN, 0.5, x, y, z)))
        assert a[0].result == m2.MAV_RESULT_ACCEPTED
    for c in veh.calls:
        assert c[0] == "reposition"
        assert c[1:] == pytest.approx((x * 1e-7, y * 1e-7, amsl, 0.5), abs=1e-6)
    # COMMAND_LONG (QGC without COMMAND_INT): degrees in p5/p6, AMSL in p7; speed in p1.
    veh.calls.clear()
    exchange(link, gs, cmd_long(gs, m2.MAV_CMD_DO_REPOSITION, 4.0, 1, 0, NAN, lat, lon, amsl))
    assert veh.calls[0] == ("change_speed", 4.0)
    assert veh.calls[1][1:3] == pytest.approx((lat, lon)) and veh.calls[1][3] == pytest.approx(amsl)
    a = acks(exchange(link, gs, cmd_int(gs, m2.MAV_CMD_DO_REPOSITION, 0, x=int(95e7), y=y, z=amsl)))
    assert a[0].result == m2.MAV_RESULT_DENIED


def test_mode_changes_by_command_and_by_set_mode_message(rig):
    veh, link, gs = rig
    # MAVSDK / MAVProxy: DO_SET_MODE p1 = base mode, p2 main, p3 sub.
    for (main, sub), name in (
        ((4, 4), "AUTO.MISSION"),
        ((4, 5), "AUTO.RTL"),
        ((4, 3), "AUTO.LOITER"),
        ((6, 0), "OFFBOARD"),
        ((3, 0), "POSCTL"),
        ((2, 0), "ALTCTL"),
    ):
        a = acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_DO_SET_MODE, 129, main, sub)))
        assert a[0].result == m2.MAV_RESULT_ACCEPTED
        assert veh.calls[-1] == ("set_mode", name)
    for bad in ((129, 4, 77), (129, 99, 0), (0, 4, 4)):
        assert (
            acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_DO_SET_MODE, *bad)))[0].result
            == m2.MAV_RESULT_DENIED
        )
    n = len(veh.calls)
    # QGroundControl: the SET_MODE message with the full custom_mode, never ACKed.
    msgs = exchange(link, gs, gs.mav.set_mode_encode(1, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 84148224))
    assert veh.calls[n] == ("set_mode", "AUTO.RTL") and not acks(msgs)
    exchange(link, gs, gs.mav.set_mode_encode(7, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 84148224))  # not us
    veh.answers["set_mode"] = (False, "Switching to AUTO.MISSION denied: no mission loaded")
    msgs = exchange(link, gs, gs.mav.set_mode_encode(1, 1, 67371008))
    assert any("no mission loaded" in t for t in texts(msgs))
    assert len(veh.calls) == n + 2


def test_change_speed_mission_start_and_set_current(rig):
    veh, link, gs = rig
    assert (
        acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_DO_CHANGE_SPEED, 1, 7.5, -1, 0)))[0].result
        == m2.MAV_RESULT_ACCEPTED
    )
    assert veh.calls[-1] == ("change_speed", 7.5)
    # Climb (2) and descent (3) speeds, and -2 (back to the default), go to the vehicle with their type.
    for kind, speed, call in ((2, 1.0, ("change_speed", 1.0, 2)), (3, -2.0, ("change_speed", -2.0, 3)),
                              (1, -2.0, ("change_speed", -2.0))):
        assert (acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_DO_CHANGE_SPEED, kind, speed)))[0].result
                == m2.MAV_RESULT_ACCEPTED)
        assert veh.calls[-1] == call
    n = len(veh.calls)
    for kind, speed in ((1, -3.0), (7, 2.0), (1.5, 2.0), (1, math.inf)):
        assert (acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_DO_CHANGE_SPEED, kind, speed)))[0].result
                == m2.MAV_RESULT_DENIED)
    assert len(veh.calls) == n
    exchange(link, gs, cmd_long(gs, m2.MAV_CMD_MISSION_START, 2, 3))
    assert veh.calls[-2:] == [("set_mission_current", 2), ("start_mission",)]
    veh.answers["set_mission_current"] = (False, "Set mission current denied: item 9 does not exist")
    a = acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_MISSION_START, 9, 9)))
    assert a[0].result == m2.MAV_RESULT_DENIED and veh.calls[-1] == ("set_mission_current", 9)


def test_offboard_setpoints_with_type_masks(rig):
    veh, link, gs = rig
    # MAVSDK set_position_ned: mask 2552 (ignore velocity, acceleration, yaw rate).
    exchange(
        link,
        gs,
        gs.mav.set_position_target_local_ned_encode(
            0, 1, 1, m2.MAV_FRAME_LOCAL_NED, 2552, 1.0, 2.0, -3.0, 9, 9, 9, 9, 9, 9, 0.5, 9
        ),
    )
    sp = veh.calls[-1][1]
    assert sp.position_ned_m == (1.0, 2.0, -3.0) and sp.velocity_ned_m_s is None
    assert sp.acceleration_ned_m_s2 is None and sp.yaw_rad == 0.5 and math.isnan(sp.yaw_rate_rad_s)
    # set_velocity_ned: mask 2503 (ignore position, acceleration, yaw rate).
    exchange(
        link,
        gs,
        gs.mav.set_position_target_local_ned_encode(
            0, 1, 1, m2.MAV_FRAME_LOCAL_NED, 2503, 9, 9, 9, 1.0, -1.0, 0.5, 9, 9, 9, 0.0, 9
        ),
    )
    sp = veh.calls[-1][1]
    assert sp.position_ned_m is None and sp.velocity_ned_m_s == (1.0, -1.0, 0.5)
    # BODY_NED velocity rotates by the heading: yaw 90° → forward is east.
    veh.snap = dataclasses.replace(veh.snap, q_nb_wxyz=quat_from_euler(0.0, 0.0, math.pi / 2))
    exchange(
        link,
        gs,
        gs.mav.set_position_target_local_ned_encode(
            0, 1, 1, m2.MAV_FRAME_BODY_NED, 3527, 9, 9, 9, 2.0, 0.0, 0.0, 9, 9, 9, 9, 9
        ),
    )
    assert veh.calls[-1][1].velocity_ned_m_s == pytest.approx((0.0, 2.0, 0.0), abs=1e-12)
    # GLOBAL_INT relative altitude → local NED at the home origin.
    lat, lon = 47.3979, 8.5458
    exchange(
        link,
        gs,
        gs.mav.set_position_target_global_int_encode(
            0,
            1,
            1,
            m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            3576,
            round(lat * 1e7),
            round(lon * 1e7),
            12.0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        ),
    )
    n, e, d = LocalFrame(HOME).to_ned(round(lat * 1e7) * 1e-7, round(lon * 1e7) * 1e-7, HOME.alt_msl_m + 12.0)
    assert veh.calls[-1][1].position_ned_m == pytest.approx((n, e, d), abs=1e-6)
    # SET_ATTITUDE_TARGET: attitude + thrust, rates ignored (mask 7).
    q = quat_from_euler(0.1, 0.0, 0.0)
    exchange(link, gs, gs.mav.set_attitude_target_encode(0, 1, 1, 7, list(q), 0, 0, 0, 0.6))
    sp = veh.calls[-1][1]
    assert sp.attitude_q_nb_wxyz == pytest.approx(tuple(q)) and sp.thrust == pytest.approx(0.6)
    n_calls = len(veh.calls)
    exchange(link, gs, gs.mav.set_attitude_target_encode(0, 1, 1, 7, [0, 0, 0, 0], 0, 0, 0, 0.6))
    exchange(
        link,
        gs,
        gs.mav.set_position_target_local_ned_encode(0, 5, 1, 1, 2552, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0),
    )
    assert len(veh.calls) == n_calls  # an invalid quaternion, and a setpoint for system 5


def test_attitude_target_body_rates_and_yaw_rate_feed_forward(rig):
    veh, link, gs = rig
    att_ignore = m2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    q = quat_from_euler(0.0, 0.1, 0.0)

    def send(mask, rates, thrust=0.55, quat=(1.0, 0.0, 0.0, 0.0)):
        n = len(veh.calls)
        exchange(link, gs, gs.mav.set_attitude_target_encode(0, 1, 1, mask, list(quat), *rates, thrust))
        return veh.calls[-1][1] if len(veh.calls) > n else None

    # Attitude ignored (MAVSDK set_attitude_rate): body rates + thrust, no attitude.
    sp = send(att_ignore, (0.25, -0.5, 1.0))
    assert sp.attitude_q_nb_wxyz is None and sp.rates_frd_rad_s == (0.25, -0.5, 1.0)
    assert sp.thrust == pytest.approx(0.55)
    # Ignored rates are NaN (held at 0 by the rate controller).
    sp = send(att_ignore | 0b011, (0.25, -0.5, 1.0))
    assert math.isnan(sp.rates_frd_rad_s[0]) and math.isnan(sp.rates_frd_rad_s[1])
    assert sp.rates_frd_rad_s[2] == 1.0
    # Attitude given: the body yaw rate is the feed-forward; ignored, none.
    sp = send(0, (0.0, 0.0, 0.75), quat=q)
    assert sp.attitude_q_nb_wxyz == pytest.approx(tuple(q)) and sp.rates_frd_rad_s is None
    assert sp.yaw_rate_rad_s == 0.75
    sp = send(0b111, (0.0, 0.0, 0.75), quat=q)
    assert math.isnan(sp.yaw_rate_rad_s)
    # Throttle ignored: passed on as NaN, the vehicle's "keep the last thrust" (PX4's THROTTLE_IGNORE),
    # whatever the thrust field says.
    sp = send(att_ignore | m2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE, (0.0, 0.0, 0.5), thrust=7.0)
    assert math.isnan(sp.thrust) and sp.rates_frd_rad_s == (0.0, 0.0, 0.5)
    # Nothing to fly, a thrust outside [0, 1]: refused with one warning each.
    for mask, thrust in ((att_ignore | 0b111, 0.5), (att_ignore, 1.5)):
        assert send(mask, (0.0, 0.0, 0.5), thrust=thrust) is None
    assert send(att_ignore, (0.0, 0.0, 0.5), thrust=1.5) is None  # the same warning is not repeated
    warnings = [t for t in texts(gs.received) if t.startswith("SET_ATTITUDE_TARGET")]
    assert len(warnings) == 2, warnings
    assert "nothing to fly" in warnings[0] and "thrust 1.5" in warnings[1]


def test_ping_is_answered_and_garbage_is_survived(rig):
    veh, link, gs = rig
    gs.send_raw(b"\xfd\x09\x00\x00garbage" + bytes(range(40)))
    msgs = exchange(link, gs, gs.mav.ping_encode(123456, 7, 0, 0))
    p = of_type(msgs, "PING")
    assert len(p) == 1 and (p[0].time_usec, p[0].seq, p[0].target_system, p[0].target_component) == (
        123456,
        7,
        255,
        190,
    )
    assert acks(exchange(link, gs, cmd_long(gs, m2.MAV_CMD_NAV_LAND)))[0].result == m2.MAV_RESULT_ACCEPTED


# Options -----------------------------------------------------------------------------------------------


def test_px4_default_ports_and_instance_shift():
    d0 = GcsOptions.px4_defaults(0)
    assert [(e.remote_port, e.local_port) for e in d0] == [(14550, 18570), (14540, 14580)]
    d2 = GcsOptions.px4_defaults(2)
    assert [(e.remote_port, e.local_port) for e in d2] == [(14550, 18572), (14542, 14582)]


def test_options_from_the_command_line(tmp_path):
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("--instance", type=int, default=0)
    gcs.add_arguments(p)
    o = gcs.options_from_args(p.parse_args([]))
    assert o.enabled and o.sysid == 1 and [e.remote_port for e in o.endpoints] == [14550, 14540]
    o = gcs.options_from_args(
        p.parse_args(
            [
                "--instance",
                "3",
                "--gcs-udp",
                "127.0.0.1:15000",
                "--gcs-udp",
                "127.0.0.1:15001:16001",
                "--params-file",
                "x.params",
                "--mission",
                "m.plan",
            ]
        )
    )
    assert o.sysid == 4 and [(e.remote_port, e.local_port) for e in o.endpoints] == [
        (15000, 0),
        (15001, 16001),
    ]
    assert o.params_file == "x.params" and o.mission_file == "m.plan"
    assert not gcs.options_from_args(p.parse_args(["--no-gcs"])).enabled
    for bad, why in (
        ("localhost", "expected HOST:PORT"),
        ("h:abc", "not a number"),
        ("h:70000", "out of range"),
        ("h:0", "must not be 0"),
    ):
        with pytest.raises(ValueError, match=why):
            parse_endpoint(bad)


def test_a_busy_local_port_is_reported_with_the_link_name():
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        opts = GcsOptions(endpoints=(gcs.Endpoint("gcs", "127.0.0.1", 14550, "127.0.0.1", port),))
        with pytest.raises(OSError, match=f"GCS link 'gcs': local UDP port 127.0.0.1:{port} is in use"):
            gcs.GcsLink(FakeVehicle(), opts).open()
    finally:
        s.close()


def test_timesync_answers_in_simulated_time_as_px4(rig):
    """TIMESYNC with tc1 = 0 is answered with tc1 = the vehicle's clock in ns — the simulated one, as
    PX4's in SITL — and the request's ts1 echoed, so a companion's offset estimate works at any speed."""
    veh, link, gs = rig
    t_us = 123_456_789
    exchange(link, gs, t_us=t_us)
    got = of_type(exchange(link, gs, gs.mav.timesync_encode(0, 42_000), t_us=t_us), "TIMESYNC")
    assert [(m.tc1, m.ts1) for m in got] == [(t_us * 1000, 42_000)]
    # An answer (tc1 ≠ 0) is not answered again.
    assert of_type(exchange(link, gs, gs.mav.timesync_encode(5, 6), t_us=t_us), "TIMESYNC") == []


def test_every_frame_carries_the_next_sequence_number(rig):
    """A ground station counts gaps in the MAVLink sequence as lost messages (QGroundControl's link
    quality, mavutil's mav_loss): the frames of a link number 0, 1, 2, ... mod 256, none repeated."""
    veh, link, gs = rig
    msgs = []
    for k in range(80):
        msgs += exchange(link, gs, t_us=k * 100_000)
    seqs = [m.get_seq() for m in msgs]
    assert len(seqs) > 256  # the counter wraps within the test
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:], strict=False)), seqs[:20]


class SnapshotCountingVehicle(FakeVehicle):
    """A fake vehicle with the autopilot's mission attributes, counting the snapshots taken."""

    def __init__(self) -> None:
        super().__init__()
        self.snapshots = 0
        self.mission_current, self.mission_state = 0, m2.MISSION_STATE_NO_MISSION
        self.mission_reached, self.mission_reached_count = -1, 0

    @property
    def status(self):
        self.snapshots += 1
        return dataclasses.replace(self.snap, mission_current=self.mission_current)


def test_a_quiet_service_takes_no_snapshot_and_a_mission_change_does():
    """The autopilot's status is the dearest part of a service: it is read when a stream is due, a
    request came in, or what MISSION_CURRENT follows moved (read from the autopilot's attributes)."""
    gs = GroundStation()
    veh = SnapshotCountingVehicle()
    link = make_link(veh, gs)
    try:
        link.service(0)  # t = 0: every stream is due
        gs.drain()
        n = veh.snapshots
        for t in range(4000, 100_000, 4000):  # ATTITUDE (10 Hz) is next due at 100 ms
            link.service(t)
        assert veh.snapshots == n and gs.drain() == []
        veh.mission_current = 3
        link.service(100_000 - 2000)
        assert veh.snapshots == n + 1
        assert [m.seq for m in of_type(gs.drain(), "MISSION_CURRENT")] == [3]  # announced on the change
    finally:
        link.close()
        gs.close()
