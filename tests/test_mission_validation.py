"""Issue #15 item 4: every field of every uploaded mission item is checked as the item arrives, and
nothing that is stored can fail to download.

The results are MAVLink's MAV_MISSION_RESULT for the field at fault, as PX4's
``MavlinkMissionManager::parse_mavlink_mission_item`` / ``handle_mission_item_both``
(src/modules/mavlink/mavlink_mission.cpp) answer the item they cannot take: the upload ends at that item
with the result, and the mission stored before stays. What arrives is decoded by pymavlink at a
loopback ground station.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import exchange, of_type, texts

from mavsitl.link.gcs import mission_item_to_wire
from mavsitl.mission import (
    DO_COMMANDS,
    FLOWN_AS,
    MissionError,
    MissionItem,
    load_wpl,
    validate_item,
    validate_mission,
)

NAN, INF = math.nan, math.inf
F32_MAX = 3.4e38
LAT0, LON0 = 47.397742, 8.545594
R = m2


def takeoff(gs, seq=0):
    return gs.mav.mission_item_int_encode(
        1, 1, seq, R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, R.MAV_CMD_NAV_TAKEOFF, 0, 1, 0, 0, 0, NAN, 0, 0, 10.0
    )


def wp_int(gs, seq=1, *, frame=R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=R.MAV_CMD_NAV_WAYPOINT, **f):
    v = dict(p1=0.0, p2=0.0, p3=0.0, p4=NAN, x=round(LAT0 * 1e7), y=round(LON0 * 1e7), z=20.0, mission_type=0)
    v.update(f)
    return gs.mav.mission_item_int_encode(
        1,
        1,
        seq,
        frame,
        command,
        0,
        1,
        v["p1"],
        v["p2"],
        v["p3"],
        v["p4"],
        v["x"],
        v["y"],
        v["z"],
        v["mission_type"],
    )


def wp_float(gs, seq=1, *, frame=R.MAV_FRAME_GLOBAL_RELATIVE_ALT, command=R.MAV_CMD_NAV_WAYPOINT, **f):
    v = dict(p1=0.0, p2=0.0, p3=0.0, p4=NAN, x=LAT0, y=LON0, z=20.0)
    v.update(f)
    return gs.mav.mission_item_encode(
        1, 1, seq, frame, command, 0, 1, v["p1"], v["p2"], v["p3"], v["p4"], v["x"], v["y"], v["z"]
    )


def upload(link, gs, msgs, count=None):
    """COUNT, then the items one by one (each only once); everything the vehicle sent back."""
    got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, len(msgs) if count is None else count, 0))
    for m in msgs:
        got += exchange(link, gs, m)
    return got


def download(link, gs):
    n = of_type(exchange(link, gs, gs.mav.mission_request_list_encode(1, 1, 0)), "MISSION_COUNT")[0].count
    out = []
    for i in range(n):
        out += of_type(exchange(link, gs, gs.mav.mission_request_int_encode(1, 1, i, 0)), "MISSION_ITEM_INT")
    return out


def test_the_issue_item_frame_2_with_x_y_at_flt_max_is_refused_at_the_item(rig, caplog):
    """The report: DO_CHANGE_SPEED and RTL in MAV_FRAME_MISSION with x = y = 3.4e38 were accepted,
    then no MISSION_REQUEST_INT for them got a reply. Now: MISSION_ACK INVALID_PARAM5_X at the item, no
    further request, the previous mission still downloads in full."""
    veh, link, gs = rig
    good = [takeoff(gs), wp_int(gs, 1)]
    assert of_type(upload(link, gs, good), "MISSION_ACK")[-1].type == R.MAV_MISSION_ACCEPTED
    before = len(veh.calls)
    for command, params in (
        (R.MAV_CMD_DO_CHANGE_SPEED, (1.0, 5.0, -1.0, 0.0)),
        (R.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0.0, 0.0, 0.0, 0.0)),
    ):
        bad = gs.mav.mission_item_encode(
            1, 1, 1, R.MAV_FRAME_MISSION, command, 0, 1, *params, F32_MAX, F32_MAX, 0
        )
        got = upload(link, gs, [takeoff(gs), bad], count=3)
        acks = of_type(got, "MISSION_ACK")
        assert [a.type for a in acks] == [R.MAV_MISSION_INVALID_PARAM5_X]
        assert [r.seq for r in of_type(got, "MISSION_REQUEST_INT")] == [0, 1]  # none for item 2
        assert any("mission item 1: x (param5) = 3.4e+38" in t for t in texts(got)), texts(got)
    assert not any(c[0] == "load_mission" for c in veh.calls[before:])
    down = download(link, gs)
    assert [(d.seq, d.command, d.x, d.y, d.z) for d in down] == [
        (0, R.MAV_CMD_NAV_TAKEOFF, 0, 0, 10.0),
        (1, R.MAV_CMD_NAV_WAYPOINT, round(LAT0 * 1e7), round(LON0 * 1e7), 20.0),
    ]
    assert not [r for r in caplog.records if r.exc_info or "error handling" in r.getMessage()]


def test_frame_2_params_5_and_6_travel_unscaled_as_px4_rounds_them(rig):
    """PX4's format_mavlink_mission_item: MAV_FRAME_MISSION items carry params 5/6 as round(params[4]),
    not metres·1e4. A float item's param5 = 1234 comes back as 1234 in both download forms; a NaN (an
    unused param) as 0; z (param7) as the float32 it was, FLT_MAX included."""
    veh, link, gs = rig
    speed = gs.mav.mission_item_encode(
        1,
        1,
        1,
        R.MAV_FRAME_MISSION,
        R.MAV_CMD_DO_CHANGE_SPEED,
        0,
        1,
        1.0,
        5.0,
        -1.0,
        0.0,
        1234.0,
        NAN,
        F32_MAX,
    )
    got = upload(link, gs, [takeoff(gs), speed])
    assert of_type(got, "MISSION_ACK")[-1].type == R.MAV_MISSION_ACCEPTED
    item_int = of_type(exchange(link, gs, gs.mav.mission_request_int_encode(1, 1, 1, 0)), "MISSION_ITEM_INT")[
        0
    ]
    item = of_type(exchange(link, gs, gs.mav.mission_request_encode(1, 1, 1, 0)), "MISSION_ITEM")[0]
    assert (item_int.x, item_int.y, item_int.z) == (1234, 0, np.float32(F32_MAX))
    assert (item.x, item.y, item.z) == (1234.0, 0.0, np.float32(F32_MAX))


# Every field, the result that names it -----------------------------------------------------------------

CASES = [
    # (id, builder, expected MAV_MISSION_RESULT)
    ("lat 95 deg", lambda gs: wp_int(gs, x=int(95e7)), R.MAV_MISSION_INVALID_PARAM5_X),
    ("lat -2^31", lambda gs: wp_int(gs, x=-(2**31)), R.MAV_MISSION_INVALID_PARAM5_X),
    ("lon 181 deg", lambda gs: wp_int(gs, y=int(181e7)), R.MAV_MISSION_INVALID_PARAM6_Y),
    ("lon 2^31-1", lambda gs: wp_int(gs, y=2**31 - 1), R.MAV_MISSION_INVALID_PARAM6_Y),
    ("alt NaN", lambda gs: wp_int(gs, z=NAN), R.MAV_MISSION_INVALID_PARAM7),
    ("alt inf", lambda gs: wp_int(gs, z=INF), R.MAV_MISSION_INVALID_PARAM7),
    ("alt FLT_MAX", lambda gs: wp_int(gs, z=F32_MAX), R.MAV_MISSION_INVALID_PARAM7),
    ("alt 200 km", lambda gs: wp_int(gs, z=2e5), R.MAV_MISSION_INVALID_PARAM7),
    ("hold -1 s", lambda gs: wp_int(gs, p1=-1.0), R.MAV_MISSION_INVALID_PARAM1),
    ("hold inf", lambda gs: wp_int(gs, p1=INF), R.MAV_MISSION_INVALID_PARAM1),
    ("radius inf", lambda gs: wp_int(gs, p2=INF), R.MAV_MISSION_INVALID_PARAM2),
    ("yaw -inf", lambda gs: wp_int(gs, p4=-INF), R.MAV_MISSION_INVALID_PARAM4),
    ("float lat NaN", lambda gs: wp_float(gs, x=NAN), R.MAV_MISSION_INVALID_PARAM5_X),
    ("float lat FLT_MAX", lambda gs: wp_float(gs, x=F32_MAX), R.MAV_MISSION_INVALID_PARAM5_X),
    ("float lon inf", lambda gs: wp_float(gs, y=INF), R.MAV_MISSION_INVALID_PARAM6_Y),
    ("float lat 91", lambda gs: wp_float(gs, x=91.0), R.MAV_MISSION_INVALID_PARAM5_X),
    (
        "loiter time NaN",
        lambda gs: wp_int(gs, command=R.MAV_CMD_NAV_LOITER_TIME, p1=NAN),
        R.MAV_MISSION_INVALID_PARAM1,
    ),
    *[
        (f"speed {name}", lambda gs, p=p: wp_int(gs, frame=2, command=178, x=0, y=0, **p), res)
        for name, p, res in (
            ("type NaN", dict(p1=NAN, p2=5.0), R.MAV_MISSION_INVALID_PARAM1),
            ("type 7", dict(p1=7.0, p2=5.0), R.MAV_MISSION_INVALID_PARAM1),
            ("type inf", dict(p1=INF, p2=5.0), R.MAV_MISSION_INVALID_PARAM1),
            ("NaN", dict(p1=1.0, p2=NAN), R.MAV_MISSION_INVALID_PARAM2),
            ("0", dict(p1=1.0, p2=0.0), R.MAV_MISSION_INVALID_PARAM2),
            ("climb 0.1", dict(p1=2.0, p2=0.1), R.MAV_MISSION_INVALID_PARAM2),
            ("descent 0.4", dict(p1=3.0, p2=0.4), R.MAV_MISSION_INVALID_PARAM2),
        )
    ],
    (
        "jump target 0.5",
        lambda gs: wp_int(gs, frame=2, command=177, x=0, y=0, p1=0.5, p2=1.0),
        R.MAV_MISSION_INVALID_PARAM1,
    ),
    (
        "jump target 65539",
        lambda gs: wp_int(gs, frame=2, command=177, x=0, y=0, p1=65539.0, p2=1.0),
        R.MAV_MISSION_INVALID_PARAM1,
    ),
    (
        "jump repeat -3",
        lambda gs: wp_int(gs, frame=2, command=177, x=0, y=0, p1=0.0, p2=-3.0),
        R.MAV_MISSION_INVALID_PARAM2,
    ),
    (
        "jump repeat NaN",
        lambda gs: wp_int(gs, frame=2, command=177, x=0, y=0, p1=0.0, p2=NAN),
        R.MAV_MISSION_INVALID_PARAM2,
    ),
    (
        "rtl float x FLT_MAX",
        lambda gs: wp_float(gs, frame=2, command=20, x=F32_MAX),
        R.MAV_MISSION_INVALID_PARAM5_X,
    ),
    (
        "rtl float y -inf",
        lambda gs: wp_float(gs, frame=2, command=20, x=0.0, y=-INF),
        R.MAV_MISSION_INVALID_PARAM6_Y,
    ),
    ("unknown command", lambda gs: wp_int(gs, command=31000), R.MAV_MISSION_UNSUPPORTED),
    ("unknown command 65535", lambda gs: wp_int(gs, command=65535), R.MAV_MISSION_UNSUPPORTED),
    # PX4 takes MAV_FRAME_MISSION, but NAV_WAYPOINT is not in that branch's switch: UNSUPPORTED.
    ("waypoint in frame 2", lambda gs: wp_int(gs, frame=2), R.MAV_MISSION_UNSUPPORTED),
    (
        "waypoint local NED",
        lambda gs: wp_int(gs, frame=R.MAV_FRAME_LOCAL_NED),
        R.MAV_MISSION_UNSUPPORTED_FRAME,
    ),
    ("frame 255", lambda gs: wp_int(gs, frame=255), R.MAV_MISSION_UNSUPPORTED_FRAME),
    ("rally item in a mission", lambda gs: wp_int(gs, mission_type=2), R.MAV_MISSION_ERROR),
]


@pytest.mark.parametrize("build,result", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_each_bad_field_is_refused_at_its_item_with_the_result_naming_it(rig, caplog, build, result):
    veh, link, gs = rig
    got = upload(link, gs, [takeoff(gs), build(gs)], count=3)
    acks = of_type(got, "MISSION_ACK")
    assert [a.type for a in acks] == [result], R.enums["MAV_MISSION_RESULT"][acks[0].type].name
    assert (acks[0].target_system, acks[0].target_component) == (255, 190)
    assert [r.seq for r in of_type(got, "MISSION_REQUEST_INT")] == [0, 1]
    assert any(t.startswith("Mission rejected: mission item 1: ") for t in texts(got)), texts(got)
    assert not any(c[0] == "load_mission" for c in veh.calls)
    assert download(link, gs) == []
    assert not [r for r in caplog.records if r.exc_info or "error handling" in r.getMessage()]


def test_the_same_fields_within_range_are_accepted_and_come_back_unchanged(rig):
    """The boundaries themselves: ±90° / ±180°, ±100 km, NaN in the params a waypoint leaves unset."""
    veh, link, gs = rig
    edge = [
        takeoff(gs),
        wp_int(gs, 1, x=int(90e7), y=int(-180e7), z=1e5, p1=NAN, p2=NAN, p4=NAN),
        wp_int(gs, 2, x=int(-90e7), y=int(180e7), z=-1e5, p1=0.0, p2=0.0, p4=720.0),
        wp_int(gs, 3, frame=2, command=178, x=0, y=0, p1=2.0, p2=0.5, p3=-1.0, p4=0.0),
        wp_int(gs, 4, frame=2, command=177, x=0, y=0, p1=0.0, p2=65535.0),
    ]
    assert of_type(upload(link, gs, edge), "MISSION_ACK")[-1].type == R.MAV_MISSION_ACCEPTED
    down = download(link, gs)
    for sent, back in zip(edge, down, strict=True):
        a = [
            sent.frame,
            sent.command,
            sent.param1,
            sent.param2,
            sent.param3,
            sent.param4,
            sent.x,
            sent.y,
            sent.z,
        ]
        b = [
            back.frame,
            back.command,
            back.param1,
            back.param2,
            back.param3,
            back.param4,
            back.x,
            back.y,
            back.z,
        ]
        np.testing.assert_array_equal(np.array(a, dtype=float), np.array(b, dtype=float))  # NaN == NaN


# Mission files get the same rules -----------------------------------------------------------------------


def test_a_mission_file_with_an_undownloadable_item_is_refused_when_loaded(tmp_path):
    """QGC WPL rows carry params 5/6 as given: a frame-2 DO_CHANGE_SPEED with 3.4e38 in them was loaded,
    and then its download failed. Now the file is refused naming the item and the field."""
    p = tmp_path / "m.waypoints"
    p.write_text(
        "QGC WPL 110\n"
        "0\t0\t3\t22\t0\t0\t0\tnan\t0\t0\t10\t1\n"
        "1\t0\t2\t178\t1\t5\t-1\t0\t3.4e38\t3.4e38\t0\t1\n"
    )
    with pytest.raises(MissionError, match="mission item 1: .*x \\(param5\\)") as exc:
        load_wpl(p)
    assert exc.value.result == R.MAV_MISSION_INVALID_PARAM5_X


def test_every_validated_item_packs_as_mission_item_int():
    """Whatever validate_mission accepts, MISSION_ITEM_INT can carry (pymavlink's packer is the check)."""
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    items = [
        MissionItem.takeoff(0, 10.0),
        MissionItem(
            1, R.MAV_FRAME_MISSION, R.MAV_CMD_DO_CHANGE_SPEED, 1.0, 5.0, -1.0, 0.0, 2.0**31 - 1, -(2.0**31)
        ),
        MissionItem(
            2, R.MAV_FRAME_MISSION, R.MAV_CMD_NAV_RETURN_TO_LAUNCH, NAN, NAN, NAN, NAN, NAN, NAN, F32_MAX
        ),
    ]
    for it in validate_mission(items):
        w = mission_item_to_wire(it)
        m = mav.mission_item_int_encode(
            1, 1, w.seq, w.frame, w.command, 0, 1, w.param1, w.param2, w.param3, w.param4, w.x, w.y, w.z
        )
        assert len(m.pack(mav)) > 0
    too_big = [
        *items[:1],
        MissionItem(1, R.MAV_FRAME_MISSION, R.MAV_CMD_DO_CHANGE_SPEED, 1.0, 5.0, -1.0, 0.0, 2.0**31),
    ]
    with pytest.raises(MissionError) as exc:
        validate_mission(too_big)
    assert exc.value.result == R.MAV_MISSION_INVALID_PARAM5_X


@settings(max_examples=400, derandomize=True, database=None, deadline=None)
@given(cmd=st.sampled_from([R.MAV_CMD_NAV_WAYPOINT, R.MAV_CMD_NAV_LAND, R.MAV_CMD_NAV_TAKEOFF,
                            R.MAV_CMD_DO_CHANGE_SPEED, R.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                            R.MAV_CMD_NAV_LOITER_TIME]),
       frame=st.sampled_from([R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, R.MAV_FRAME_MISSION, R.MAV_FRAME_GLOBAL]),
       params=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=7, max_size=7))
def test_whatever_validate_item_accepts_both_mission_items_can_carry(cmd, frame, params):
    """Property: an item validate_item accepts packs as MISSION_ITEM_INT and as MISSION_ITEM
    (pymavlink's packer is the check), for any float64 fields, float32 overflow included."""
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    p1, p2, p3, p4, x, y, z = params
    try:
        it = validate_item(MissionItem(0, frame, cmd, p1, p2, p3, p4, x, y, z))
    except MissionError:
        return
    w = mission_item_to_wire(it)
    m = mav.mission_item_int_encode(1, 1, 0, w.frame, w.command, 0, 1, w.param1, w.param2, w.param3,
                                    w.param4, w.x, w.y, w.z)
    assert len(m.pack(mav)) > 0
    f = mav.mission_item_encode(1, 1, 0, w.frame, w.command, 0, 1, w.param1, w.param2, w.param3,
                                w.param4, float(w.x), float(w.y), w.z)
    assert len(f.pack(mav)) > 0


_NEW_ITEMS = sorted((DO_COMMANDS | set(FLOWN_AS)) - {R.MAV_CMD_DO_CHANGE_SPEED, R.MAV_CMD_DO_JUMP})


@settings(max_examples=600, derandomize=True, database=None, deadline=None)
@given(cmd=st.sampled_from(_NEW_ITEMS),
       frame=st.sampled_from([R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, R.MAV_FRAME_MISSION, R.MAV_FRAME_GLOBAL]),
       params=st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                                 st.integers(-3, 3).map(float)), min_size=7, max_size=7))
def test_whatever_validate_item_accepts_of_the_px4_items_both_mission_items_can_carry(cmd, frame, params):
    """The same property for the camera, gimbal, ROI, servo, delay and yaw items and the navigation
    items flown as another (small integers drawn too, so the per-command rules are passed often)."""
    test_whatever_validate_item_accepts_both_mission_items_can_carry.hypothesis.inner_test(cmd, frame, params)
