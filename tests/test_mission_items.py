"""Missions with the items PX4 takes beyond the ones the navigator flies (camera, gimbal, ROI, servo,
CONDITION_YAW): uploaded with pymavlink, accepted, downloaded identical, flown with the camera, mount
and servo items acted on and the others skipped with a warning, as PX4's navigator skips them."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_flight import flight_session, same_item, upload
from test_gcs_helpers import exchange, of_type, texts
from test_mission_protocol import same
from test_mission_protocol import upload as upload_rig

from mavsitl.geodesy import LocalFrame

NAN = math.nan
LAT0, LON0 = 47.397742, 8.545594
REL, MIS = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_FRAME_MISSION
ALT_M = 8.0


def item(mav, seq, frame, command, p=(0.0, 0.0, 0.0, 0.0), x=0, y=0, z=0.0):
    """current = 1 on item 0: a download marks the current item, as it is before the mission runs."""
    return mav.mission_item_int_encode(1, 1, seq, frame, command, int(seq == 0), 1, *p, x, y, z)


def payload_mission(mav, frame: LocalFrame | None = None) -> list:
    """Takeoff, mount to -45° pitch / 30° yaw, one photo, CONDITION_YAW, servo 2 to 1800 µs, an ROI,
    a waypoint 12 m north, trigger every 4 m with one photo at once, a waypoint back, trigger off,
    a gimbal-manager pitch, RTL. Unused params as MAVSDK and QGroundControl send them (NaN, 0)."""

    def at(n, e):
        if frame is None:
            return round((LAT0 + n * 9e-6) * 1e7), round((LON0 + e * 1.3e-5) * 1e7)
        lat, lon, _ = frame.to_geodetic(n, e, 0.0)
        return round(lat * 1e7), round(lon * 1e7)

    roi = at(30.0, 30.0)
    return [
        item(mav, 0, REL, m2.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, NAN), *at(0.0, 0.0), ALT_M),
        item(mav, 1, MIS, m2.MAV_CMD_DO_MOUNT_CONTROL, (-45.0, 0.0, 30.0, 0.0), 0, 0,
             m2.MAV_MOUNT_MODE_MAVLINK_TARGETING),
        item(mav, 2, MIS, m2.MAV_CMD_DO_DIGICAM_CONTROL, (0.0, 0.0, 0.0, 0.0), 1, 0, 0.0),
        item(mav, 3, MIS, m2.MAV_CMD_CONDITION_YAW, (90.0, 20.0, 1.0, 0.0)),
        item(mav, 4, MIS, m2.MAV_CMD_DO_SET_SERVO, (2.0, 1800.0, NAN, NAN)),
        item(mav, 5, REL, m2.MAV_CMD_DO_SET_ROI_LOCATION, (0.0, 0.0, 0.0, 0.0), *roi, 2.0),
        item(mav, 6, REL, m2.MAV_CMD_NAV_WAYPOINT, (0.0, 1.0, 0.0, NAN), *at(12.0, 0.0), ALT_M),
        item(mav, 7, MIS, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST, (4.0, 0.0, 1.0, 0.0)),
        item(mav, 8, REL, m2.MAV_CMD_NAV_WAYPOINT, (0.0, 1.0, 0.0, NAN), *at(0.0, 0.0), ALT_M),
        item(mav, 9, MIS, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST, (0.0, 0.0, 0.0, 0.0)),
        item(mav, 10, MIS, m2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, (-90.0, NAN, NAN, NAN), 0, 0, 0.0),
        item(mav, 11, MIS, m2.MAV_CMD_NAV_RETURN_TO_LAUNCH),
    ]


def download(link, gs) -> list:
    n = of_type(exchange(link, gs, gs.mav.mission_request_list_encode(1, 1, 0)), "MISSION_COUNT")[0].count
    out = []
    for i in range(n):
        out += of_type(exchange(link, gs, gs.mav.mission_request_int_encode(1, 1, i, 0)), "MISSION_ITEM_INT")
    return out


def test_a_mission_with_camera_gimbal_roi_servo_and_yaw_items_uploads_and_downloads_identical(rig):
    veh, link, gs = rig
    its = payload_mission(gs.mav)
    got = upload_rig(link, gs, its)
    acks = of_type(got, "MISSION_ACK")
    assert [a.type for a in acks] == [m2.MAV_MISSION_ACCEPTED], texts(got)
    down = download(link, gs)
    assert len(down) == len(its) and all(same(a, b) for a, b in zip(down, its, strict=True))
    # The float form carries them too (QGroundControl's MISSION_ITEM for MISSION-frame items).
    f = of_type(exchange(link, gs, gs.mav.mission_request_encode(1, 1, 2, 0)), "MISSION_ITEM")[0]
    assert (f.command, f.x, f.frame) == (m2.MAV_CMD_DO_DIGICAM_CONTROL, 1.0, MIS)


@pytest.mark.parametrize(
    ("seq_item", "result", "needle"),
    [
        (lambda mav: item(mav, 1, MIS, m2.MAV_CMD_DO_SET_SERVO, (2.0, 3000.0, 0.0, 0.0)),
         m2.MAV_MISSION_INVALID_PARAM2, "PWM param2 = 3000.0 is not a pulse width"),
        (lambda mav: item(mav, 1, MIS, m2.MAV_CMD_DO_SET_SERVO, (2.5, 1500.0, 0.0, 0.0)),
         m2.MAV_MISSION_INVALID_PARAM1, "servo param1 = 2.5"),
        # PX4's parse_mavlink_mission_item has DO_SET_ROI_LOCATION in its global-frame switch only, so
        # in MAV_FRAME_MISSION it falls to that branch's default: MAV_MISSION_UNSUPPORTED.
        (lambda mav: item(mav, 1, MIS, m2.MAV_CMD_DO_SET_ROI_LOCATION, (0.0, 0.0, 0.0, 0.0), 1, 1, 0.0),
         m2.MAV_MISSION_UNSUPPORTED, "DO_SET_ROI_LOCATION is not taken in frame MAV_FRAME_MISSION"),
        (lambda mav: item(mav, 1, MIS, m2.MAV_CMD_DO_MOUNT_CONTROL, (0.0, 0.0, 0.0, 0.0), 0, 0, 9.0),
         m2.MAV_MISSION_INVALID_PARAM7, "mount mode z (param7) = 9.0"),
        (lambda mav: item(mav, 1, MIS, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST, (math.inf, 0.0, 0.0, 0.0)),
         m2.MAV_MISSION_INVALID_PARAM1, "distance param1 = inf"),
        (lambda mav: item(mav, 1, MIS, m2.MAV_CMD_DO_SET_ROI, (7.0, 0.0, 0.0, 0.0)),
         m2.MAV_MISSION_INVALID_PARAM1, "ROI mode param1 = 7.0"),
        (lambda mav: item(mav, 1, REL, m2.MAV_CMD_NAV_LOITER_TURNS, (1.0, 0.0, 5.0, 0.0),
                          round(LAT0 * 1e7), round(LON0 * 1e7), 10.0),
         m2.MAV_MISSION_UNSUPPORTED, "unsupported command MAV_CMD_NAV_LOITER_TURNS"),
    ],
)
def test_a_bad_param_of_a_new_item_is_refused_at_the_item_naming_it(rig, seq_item, result, needle):
    veh, link, gs = rig
    its = [payload_mission(gs.mav)[0], seq_item(gs.mav)]
    got = upload_rig(link, gs, its)
    assert of_type(got, "MISSION_ACK")[-1].type == result
    assert any("mission item 1: " in t and needle in t for t in texts(got)), texts(got)


# End to end: the built-in autopilot flies it, a pymavlink ground station watches. --------------------

@pytest.fixture(scope="module")
def flown():
    """One flight of :func:`payload_mission`, everything the ground station received."""
    with flight_session(seed=7, link_name="gcs") as f:
        gs = f.gs
        frame = LocalFrame(f.sim.home)
        items = payload_mission(gs.mav, frame)
        f.until(lambda ms: any(m.onboard_control_sensors_health & m2.MAV_SYS_STATUS_PREARM_CHECK
                               for m in of_type(ms, "SYS_STATUS")), 30.0, "SYS_STATUS pre-arm check")
        result = upload(f, items)
        gs.send(gs.mav.mission_request_list_encode(1, 1, 0))
        f.until(lambda ms: of_type(ms, "MISSION_COUNT"), 0.5, "MISSION_COUNT")
        for i in range(len(items)):
            gs.send(gs.mav.mission_request_int_encode(1, 1, i, 0))
        down = of_type(f.until(lambda ms: len(of_type(ms, "MISSION_ITEM_INT")) >= len(items), 0.5, "items"),
                       "MISSION_ITEM_INT")
        assert f.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m2.MAV_RESULT_ACCEPTED
        assert f.command(m2.MAV_CMD_MISSION_START, 0, len(items) - 1).result == m2.MAV_RESULT_ACCEPTED
        disarmed = m2.MAV_MODE_FLAG_SAFETY_ARMED
        f.until(lambda ms: any(not m.base_mode & disarmed for m in of_type(ms, "HEARTBEAT")), 150.0,
                "disarmed after RTL")
        yield {"f": f, "items": items, "result": result, "down": sorted(down, key=lambda m: m.seq),
               "frame": frame}


def test_the_flight_acts_on_camera_mount_and_servo_items_and_skips_the_others(flown):
    f, items = flown["f"], flown["items"]
    assert flown["result"] == m2.MAV_MISSION_ACCEPTED
    assert all(same_item(a, b) for a, b in zip(flown["down"], items, strict=True))
    # Every item reached in order but the RTL, which hands over to Return (it has no "reached").
    assert f.sim.autopilot.reached_since(0) == list(range(len(items) - 1))
    all_texts = texts(f.all)
    assert "Mission item 3: CONDITION_YAW skipped" in all_texts
    assert "Mission item 5: DO_SET_ROI_LOCATION skipped" in all_texts
    assert not any("skipped" in t and any(f"item {s}:" in t for s in (1, 2, 4, 7, 9, 10)) for t in all_texts)
    pl = f.sim.autopilot.payload
    # One photo at item 2 (at the takeoff altitude), one at item 7 at the first waypoint, then every
    # 4 m on the 12 m leg back: at 4, 8 and 12 m from it (the last at the waypoint or not, within the
    # acceptance radius of 1 m): 4 or 5 in all.
    home = f.sim.home
    tr = list(pl.triggers)
    assert [t.seq for t in tr] == list(range(len(tr))) and len(tr) in (5, 6), tr
    assert tr[0].alt_msl_m - home.alt_msl_m == pytest.approx(ALT_M, abs=1.0)
    frame = flown["frame"]
    n1, e1, _ = frame.to_ned(tr[1].lat_deg, tr[1].lon_deg, tr[1].alt_msl_m)
    assert math.hypot(n1 - 12.0, e1) < 1.5  # at the waypoint 12 m north (acceptance radius 1 m)
    for a, b in zip(tr[1:], tr[2:], strict=False):
        na, ea, _ = frame.to_ned(a.lat_deg, a.lon_deg, a.alt_msl_m)
        nb, eb, _ = frame.to_ned(b.lat_deg, b.lon_deg, b.alt_msl_m)
        # the estimate's position at 250 Hz: a few cm past each 4 m mark at ~5 m/s
        assert 4.0 <= math.hypot(nb - na, eb - ea) < 4.3
    assert pl.servo_pwm_us == {2: 1800}
    # DO_GIMBAL_MANAGER_PITCHYAW at item 10 (-90° pitch, yaw unchanged) after DO_MOUNT_CONTROL's -45 / 30.
    assert (pl.mount_pitch_deg, pl.mount_roll_deg, pl.mount_yaw_deg) == (-90.0, 0.0, 30.0)


def test_the_flight_reports_camera_trigger_mount_orientation_and_aux_servo_on_the_wire(flown):
    """CAMERA_TRIGGER per photo, MOUNT_ORIENTATION and SERVO_OUTPUT_RAW port 1 as PX4 streams them
    (the builders of mavsitl.link.gcs_streams, sent by the GCS link)."""
    f = flown["f"]
    pl = f.sim.autopilot.payload
    cams = of_type(f.all, "CAMERA_TRIGGER")
    assert [(c.seq, c.time_usec) for c in cams] == [(t.seq, t.t_us) for t in pl.triggers]
    mounts = of_type(f.all, "MOUNT_ORIENTATION")
    assert any((m.pitch, m.yaw) == pytest.approx((-45.0, 30.0), abs=1e-4) for m in mounts)
    assert (mounts[-1].pitch, mounts[-1].yaw) == pytest.approx((-90.0, 30.0), abs=1e-4)
    # Landed and still at the end: the heading of the last ATTITUDE is the one the last MOUNT_ORIENTATION
    # was built with (to the estimator's heading noise).
    head = math.degrees(of_type(f.all, "ATTITUDE")[-1].yaw)
    diff = (mounts[-1].yaw_absolute - (head + 30.0) + 180.0) % 360.0 - 180.0
    assert 0.0 <= mounts[-1].yaw_absolute < 360.0 and abs(diff) < 1.0
    aux = [s for s in of_type(f.all, "SERVO_OUTPUT_RAW") if s.port == 1]
    assert aux and aux[-1].servo3_raw == 1800


def test_camera_and_mount_commands_outside_a_mission_are_acted_on_and_reported(rig):
    """COMMAND_LONG DO_DIGICAM_CONTROL (shoot) and DO_MOUNT_CONTROL are ACCEPTED and reach the wire as
    CAMERA_TRIGGER and MOUNT_ORIENTATION, as PX4's camera_trigger and gimbal modules answer them; a
    vehicle without a payload says UNSUPPORTED."""
    from mavsitl.autopilot.payload import Payload

    veh, link, gs = rig

    def ack(got, command):
        return [a.result for a in of_type(got, "COMMAND_ACK") if a.command == command]

    veh.payload = None
    got = exchange(link, gs, gs.mav.command_long_encode(1, 1, m2.MAV_CMD_DO_DIGICAM_CONTROL, 0,
                                                          0, 0, 0, 0, 1, 0, 0))
    assert ack(got, m2.MAV_CMD_DO_DIGICAM_CONTROL) == [m2.MAV_RESULT_UNSUPPORTED]
    veh.payload = Payload()
    t0 = link._t_us
    got = exchange(link, gs, gs.mav.command_long_encode(1, 1, m2.MAV_CMD_DO_DIGICAM_CONTROL, 0,
                                                          0, 0, 0, 0, 1, 0, 0))
    got += exchange(link, gs)
    assert ack(got, m2.MAV_CMD_DO_DIGICAM_CONTROL) == [m2.MAV_RESULT_ACCEPTED]
    cams = of_type(got, "CAMERA_TRIGGER")
    expected = [(t.seq, t.t_us) for t in veh.payload.triggers]
    assert [(c.seq, c.time_usec) for c in cams] == [(0, t0)] == expected
    got = exchange(link, gs, gs.mav.command_long_encode(1, 1, m2.MAV_CMD_DO_MOUNT_CONTROL, 0,
                                                          -30.0, 0, 20.0, 0, 0, 0,
                                                          m2.MAV_MOUNT_MODE_MAVLINK_TARGETING))
    assert ack(got, m2.MAV_CMD_DO_MOUNT_CONTROL) == [m2.MAV_RESULT_ACCEPTED]
    # MOUNT_ORIENTATION is a 10 Hz stream: let 0.3 s of vehicle time pass.
    mounts = []
    for k in range(1, 4):
        mounts += of_type(exchange(link, gs, t_us=t0 + k * 100_000), "MOUNT_ORIENTATION")
    assert mounts and (mounts[-1].pitch, mounts[-1].roll, mounts[-1].yaw) == pytest.approx(
        (-30.0, 0.0, 20.0), abs=1e-4)
