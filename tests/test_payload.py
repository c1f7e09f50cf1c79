"""The payload a mission's DO_ items drive (mavsitl.autopilot.payload) and its telemetry builders
(mavsitl.link.gcs_streams): trigger counts and positions, mount angles, PWM, against hand-computed
values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2

from mavsitl import mission as missionlib
from mavsitl.autopilot.payload import ACTED_ON, STATUSTEXT_LEN, Payload, short_name
from mavsitl.frames import quat_from_euler
from mavsitl.geodesy import Home, LocalFrame
from mavsitl.link import gcs_streams as xs
from mavsitl.mission import MissionItem

HOME = Home(47.397742, 8.545594, 488.0)
Q0 = (1.0, 0.0, 0.0, 0.0)
MISSION = m2.MAV_FRAME_MISSION


def do(seq, cmd, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0, frame=MISSION):
    return MissionItem(seq, frame, cmd, p1, p2, p3, p4, x, y, z)


def run(pl: Payload, item, t_us=0, lat=HOME.lat_deg, lon=HOME.lon_deg, alt=HOME.alt_msl_m, q=Q0):
    return pl.execute(item, t_us=t_us, lat_deg=lat, lon_deg=lon, alt_msl_m=alt, q_nb_wxyz=q)


def test_digicam_shoot_triggers_once_with_time_position_and_attitude():
    pl = Payload()
    q = quat_from_euler(0.0, 0.1, 0.5)
    assert run(pl, do(3, m2.MAV_CMD_DO_DIGICAM_CONTROL, x=0)) is None  # param5 0: no shot
    assert pl.trigger_count == 0
    assert run(pl, do(4, m2.MAV_CMD_DO_DIGICAM_CONTROL, x=1), t_us=12_345_678, lat=47.4, lon=8.5,
               alt=510.5, q=q) is None
    assert run(pl, do(5, m2.MAV_CMD_DO_DIGICAM_CONTROL, x=1), t_us=13_000_000) is None
    assert pl.trigger_count == 2 and pl.image_index == 2
    first = pl.triggers[0]
    assert (first.seq, first.t_us, first.lat_deg, first.lon_deg, first.alt_msl_m) == (
        0, 12_345_678, 47.4, 8.5, 510.5)
    assert np.allclose(first.q_nb_wxyz, q, atol=0.0)
    assert pl.last_trigger.seq == 1 and pl.last_trigger.t_us == 13_000_000


def test_trigger_distance_shoots_every_distance_along_the_track():
    """DO_SET_CAM_TRIGG_DIST 10 m, shoot now (param3 1), then a straight line north in 0.1 m steps:
    images at 0, 10, 20, 30 m (each within one step past the mark; WGS-84 vs the mean sphere differ
    by < 0.1 % of 10 m here), none after the distance is set to 0."""
    pl = Payload()
    frame = LocalFrame(HOME)
    run(pl, do(1, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 10.0, 0.0, 1.0))
    assert pl.trigger_count == 1 and pl.trigger_distance_m == 10.0
    north = [k * 0.1 for k in range(1, 351)]
    made = 0
    for k, n in enumerate(north):
        lat, lon, alt = frame.to_geodetic(n, 0.0, -20.0)
        made += pl.update(t_us=(k + 1) * 10_000, lat_deg=lat, lon_deg=lon, alt_msl_m=alt, q_nb_wxyz=Q0)
    assert made == 3 and pl.trigger_count == 4
    for tr, mark in zip(list(pl.triggers)[1:], (10.0, 20.0, 30.0), strict=True):
        n, e, _ = frame.to_ned(tr.lat_deg, tr.lon_deg, tr.alt_msl_m)
        assert mark - 1e-6 <= n <= mark + 0.1 + 0.02 and abs(e) < 1e-6
    run(pl, do(2, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 0.0))
    lat, lon, alt = frame.to_geodetic(100.0, 0.0, -20.0)
    assert pl.update(t_us=5_000_000, lat_deg=lat, lon_deg=lon, alt_msl_m=alt, q_nb_wxyz=Q0) == 0
    # Switched on again 100 m away without a photo (param3 0): the first one 10 m from there, not at
    # once for being 70 m from the last photo.
    run(pl, do(3, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 10.0, 0.0, 0.0), lat=lat, lon=lon, alt=alt)
    shots = []
    for k in range(1, 120):
        la, lo, al = frame.to_geodetic(100.0 + k * 0.1, 0.0, -20.0)
        if pl.update(t_us=6_000_000 + k, lat_deg=la, lon_deg=lo, alt_msl_m=al, q_nb_wxyz=Q0):
            shots.append(frame.to_ned(la, lo, al)[0])
    assert len(shots) == 1 and 110.0 - 1e-6 <= shots[0] <= 110.12


def test_image_start_capture_single_and_interval_and_stop():
    pl = Payload()
    run(pl, do(1, m2.MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0), t_us=1_000_000)  # one image
    assert [t.t_us for t in pl.triggers] == [1_000_000]
    # Every 2 s, 3 images: at the item, +2 s, +4 s, then no more (updates every 100 ms for 10 s).
    run(pl, do(2, m2.MAV_CMD_IMAGE_START_CAPTURE, 0.0, 2.0, 3.0), t_us=2_000_000)
    for k in range(1, 101):
        pl.update(t_us=2_000_000 + k * 100_000, lat_deg=HOME.lat_deg, lon_deg=HOME.lon_deg,
                  alt_msl_m=HOME.alt_msl_m, q_nb_wxyz=Q0)
    assert [t.t_us for t in pl.triggers] == [1_000_000, 2_000_000, 4_000_000, 6_000_000]
    # Until stopped (count 0), at 0.5 s; IMAGE_STOP_CAPTURE ends it.
    run(pl, do(3, m2.MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.5, 0.0), t_us=20_000_000)
    for k in range(1, 11):
        pl.update(t_us=20_000_000 + k * 100_000, lat_deg=0, lon_deg=0, alt_msl_m=0, q_nb_wxyz=Q0)
    run(pl, do(4, m2.MAV_CMD_IMAGE_STOP_CAPTURE), t_us=21_050_000)
    for k in range(11, 30):
        pl.update(t_us=20_000_000 + k * 100_000, lat_deg=0, lon_deg=0, alt_msl_m=0, q_nb_wxyz=Q0)
    assert [t.t_us for t in pl.triggers][4:] == [20_000_000, 20_500_000, 21_000_000]
    assert [t.seq for t in pl.triggers] == list(range(7))


def test_trigger_control_disables_and_resets_the_index():
    pl = Payload()
    run(pl, do(1, m2.MAV_CMD_DO_DIGICAM_CONTROL, x=1))
    run(pl, do(2, m2.MAV_CMD_DO_TRIGGER_CONTROL, 0.0))
    sev, text = run(pl, do(3, m2.MAV_CMD_DO_DIGICAM_CONTROL, x=1))
    assert sev == m2.MAV_SEVERITY_WARNING and "3" in text and len(text) <= STATUSTEXT_LEN
    assert pl.trigger_count == 1
    run(pl, do(4, m2.MAV_CMD_DO_TRIGGER_CONTROL, 1.0, 1.0))  # enable, reset the image index
    run(pl, do(5, m2.MAV_CMD_DO_DIGICAM_CONTROL, x=1))
    assert [t.seq for t in pl.triggers] == [0, 0] and pl.trigger_count == 2


def test_mount_control_angles_and_yaw_absolute():
    pl = Payload()
    assert pl.mount_t_us is None
    run(pl, do(1, m2.MAV_CMD_DO_MOUNT_CONTROL, -45.0, 5.0, 30.0, z=m2.MAV_MOUNT_MODE_MAVLINK_TARGETING),
        t_us=7_000)
    assert pl.mount_t_us == 7_000
    assert pl.mount_orientation_deg(math.radians(100.0)) == pytest.approx((5.0, -45.0, 30.0, 130.0), abs=1e-9)
    # heading -170 deg + 30 = -140 deg, wrapped to [0, 360): 220
    assert pl.mount_orientation_deg(math.radians(-170.0))[3] == pytest.approx(220.0, abs=1e-9)
    # NaN leaves an angle as it was (MAVSDK sends unused params as NaN)
    run(pl, do(2, m2.MAV_CMD_DO_MOUNT_CONTROL, math.nan, math.nan, -10.0, z=math.nan))
    assert pl.mount_orientation_deg(0.0) == pytest.approx((5.0, -45.0, -10.0, 350.0), abs=1e-9)
    run(pl, do(3, m2.MAV_CMD_DO_MOUNT_CONTROL, -45.0, 5.0, 30.0, z=m2.MAV_MOUNT_MODE_RETRACT))
    assert pl.mount_orientation_deg(0.0) == (0.0, 0.0, 0.0, 0.0)


def test_gimbal_manager_pitchyaw_body_and_earth_locked_yaw():
    pl = Payload()
    run(pl, do(1, m2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -90.0, 45.0, math.nan, math.nan, x=0))
    assert pl.mount_orientation_deg(math.radians(10.0)) == pytest.approx((0.0, -90.0, 45.0, 55.0), abs=1e-9)
    run(pl, do(2, m2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30.0, 45.0, x=m2.GIMBAL_MANAGER_FLAGS_YAW_LOCK))
    for head in (0.0, 90.0, -120.0):
        roll, pitch, yaw, yaw_abs = pl.mount_orientation_deg(math.radians(head))
        assert (pitch, yaw_abs) == pytest.approx((-30.0, 45.0), abs=1e-9)
        assert yaw == pytest.approx((45.0 - head + 180.0) % 360.0 - 180.0, abs=1e-9)


def test_set_servo_keeps_the_pwm_per_output_and_reports_it_on_aux():
    pl = Payload()
    run(pl, do(1, m2.MAV_CMD_DO_SET_SERVO, 3.0, 1700.0))
    run(pl, do(2, m2.MAV_CMD_DO_SET_SERVO, 0.0, 1100.0))
    run(pl, do(3, m2.MAV_CMD_DO_SET_SERVO, 3.0, 1250.0))
    assert pl.servo_pwm_us == {3: 1250, 0: 1100}
    mav = m2.MAVLink(None, 1, 1)
    msg = xs.servo_output_raw_aux(mav, 5_000_000, pl)
    assert msg.port == 1 and msg.time_usec == 5_000_000
    raw = [getattr(msg, f"servo{k}_raw") for k in range(1, 17)]
    assert raw == [1100, 0, 0, 1250] + [0] * 12
    assert xs.servo_output_raw_aux(mav, 0, Payload()) is None


def test_every_item_not_acted_on_is_skipped_with_a_warning_that_fits_a_statustext():
    pl = Payload()
    others = sorted(missionlib.DO_COMMANDS - ACTED_ON - {m2.MAV_CMD_DO_CHANGE_SPEED, m2.MAV_CMD_DO_JUMP})
    assert m2.MAV_CMD_CONDITION_YAW in others and m2.MAV_CMD_DO_SET_ROI_LOCATION in others
    for cmd in others:
        sev, text = run(pl, do(1234, cmd))
        assert sev == m2.MAV_SEVERITY_WARNING
        assert len(text.encode()) <= STATUSTEXT_LEN and "1234" in text and short_name(cmd) in text, text
    assert run(pl, do(7, m2.MAV_CMD_CONDITION_YAW)) == (
        m2.MAV_SEVERITY_WARNING, "Mission item 7: CONDITION_YAW skipped")
    assert pl.trigger_count == 0 and pl.mount_t_us is None and not pl.servo_pwm_us


def _wire(mav, msg):
    """Pack and parse again: the numbers as a ground station reads them."""
    raw = msg.pack(mav)
    return m2.MAVLink(None).parse_char(raw)


def test_camera_trigger_one_message_per_trigger_per_link_in_order():
    mav = m2.MAVLink(None, 1, 1)

    class Vehicle:
        payload = Payload()

    veh = Vehicle()
    a, b = {}, {}
    assert xs.camera_trigger_messages(mav, veh, a) == []
    for k in range(3):
        run(veh.payload, do(k, m2.MAV_CMD_DO_DIGICAM_CONTROL, x=1), t_us=1_000_000 * (k + 1))
    got_a = [_wire(mav, m) for m in xs.camera_trigger_messages(mav, veh, a)]
    assert [(g.seq, g.time_usec) for g in got_a] == [(0, 1_000_000), (1, 2_000_000), (2, 3_000_000)]
    assert xs.camera_trigger_messages(mav, veh, a) == []
    run(veh.payload, do(3, m2.MAV_CMD_DO_DIGICAM_CONTROL, x=1), t_us=4_000_000)
    assert [_wire(mav, m).seq for m in xs.camera_trigger_messages(mav, veh, a)] == [3]
    # The other link has its own memory: it gets all four.
    assert [_wire(mav, m).seq for m in xs.camera_trigger_messages(mav, veh, b)] == [0, 1, 2, 3]
    assert xs.camera_trigger_messages(mav, object(), {}) == []  # no payload: nothing


def test_mount_orientation_message_fields():
    mav = m2.MAVLink(None, 1, 1)

    class Vehicle:
        payload = Payload()

    veh = Vehicle()
    mo = m2.MAVLINK_MSG_ID_MOUNT_ORIENTATION
    q = quat_from_euler(0.0, 0.0, math.radians(-90.0))
    assert xs.payload_message(mo, mav, 3_500_000, veh, {}, q) is None  # never commanded: no gimbal
    run(veh.payload, do(1, m2.MAV_CMD_DO_MOUNT_CONTROL, -60.0, 0.0, 20.0, z=2.0))
    got = _wire(mav, xs.payload_message(mo, mav, 3_500_000, veh, {}, q))
    assert got.time_boot_ms == 3500
    assert (got.roll, got.pitch, got.yaw) == pytest.approx((0.0, -60.0, 20.0), abs=1e-5)
    assert got.yaw_absolute == pytest.approx(290.0, abs=1e-4)  # -90 + 20 wrapped


def test_payload_commands_outside_a_mission_act_as_the_items_do():
    """COMMAND_LONG's params 5..7 are the item's x, y, z (DO_DIGICAM_CONTROL's shoot is param5)."""
    pl = Payload()
    where = dict(t_us=2_000_000, lat_deg=47.4, lon_deg=8.5, alt_msl_m=500.0, q_nb_wxyz=Q0)
    nan = math.nan
    assert pl.command(m2.MAV_CMD_DO_DIGICAM_CONTROL, (nan, nan, nan, nan, 1.0, nan, nan), **where)
    assert [(t.seq, t.t_us, t.lat_deg) for t in pl.triggers] == [(0, 2_000_000, 47.4)]
    assert pl.command(m2.MAV_CMD_DO_MOUNT_CONTROL, (-30.0, 0.0, 15.0, 0.0, 0.0, 0.0, 2.0), **where)
    assert pl.mount_orientation_deg(0.0) == pytest.approx((0.0, -30.0, 15.0, 15.0), abs=1e-9)
    assert pl.command(m2.MAV_CMD_DO_SET_SERVO, (1.0, 1500.0), **where) and pl.servo_pwm_us == {1: 1500}
    assert not pl.command(m2.MAV_CMD_CONDITION_YAW, (90.0, 0.0, 1.0, 0.0), **where)
    assert pl.trigger_count == 1


@pytest.mark.parametrize("p3,photos", [(1.0, 1), (0.5, 1), (2.0, 1), (0.0, 0), (-1.0, 0), (math.nan, 0)])
def test_trigger_distance_shoots_at_once_for_any_param3_above_0(p3, photos):
    """PX4's camera_trigger schedules the immediate photo when cmd.param3 > 0.0f (not == 1); NaN is
    not above 0."""
    pl = Payload()
    run(pl, do(1, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 10.0, 0.0, p3))
    assert pl.trigger_count == photos and pl.trigger_distance_m == 10.0


def test_gimbal_manager_configure_is_acted_on_silently_and_keeps_the_primary_control():
    """MAVSDK sends DO_GIMBAL_MANAGER_CONFIGURE before each gimbal item: PX4's gimbal module takes it
    (no skip warning); the primary control is who it names, a negative id changes nothing."""
    MissionItem = missionlib.MissionItem
    pl = Payload()
    cfg = m2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE
    where = dict(t_us=1_000_000, lat_deg=47.0, lon_deg=8.0, alt_msl_m=500.0, q_nb_wxyz=(1.0, 0.0, 0.0, 0.0))
    assert pl.execute(MissionItem(3, m2.MAV_FRAME_MISSION, cfg, 245.0, 190.0, -1.0, -1.0), **where) is None
    assert pl.gimbal_primary_control == (245, 190)
    assert pl.execute(MissionItem(4, m2.MAV_FRAME_MISSION, cfg, -1.0, -1.0, -1.0, -1.0), **where) is None
    assert pl.gimbal_primary_control == (245, 190)
