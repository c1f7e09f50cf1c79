"""Mission items: validation with reasons, QGC .plan and WPL 110 files."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavsitl.geodesy import Home
from mavsitl.mission import (
    MissionError,
    MissionItem,
    load_mission_file,
    load_plan,
    load_wpl,
    save_wpl,
    validate_mission,
)

HOME = Home()


def _same(a: MissionItem, b: MissionItem) -> bool:
    """Field-wise equality with NaN == NaN (unset params are NaN in MAVLink)."""
    for x, y in zip(dataclasses.astuple(a), dataclasses.astuple(b), strict=True):
        if not (
            x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))
        ):
            return False
    return True


def _square():
    return [
        MissionItem.takeoff(0, 10.0),
        MissionItem.waypoint(1, 47.3980, 8.5456, 10.0, acceptance_radius_m=2.0),
        MissionItem.waypoint(2, 47.3981, 8.5460, 12.0, hold_s=1.0),
        MissionItem.change_speed(3, 3.0),
        MissionItem.jump(4, 1, 2),
        MissionItem.return_to_launch(5),
    ]


def test_valid_mission_passes():
    items = _square()
    assert validate_mission(items) == items


def test_unknown_command_is_rejected_with_its_index_and_name():
    """NAV_LOITER_TURNS: a command PX4's parse_mavlink_mission_item answers MAV_MISSION_UNSUPPORTED."""
    items = _square()
    items[2] = MissionItem(2, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_LOITER_TURNS,
                           x=473978000, y=85458000, z=10.0)
    with pytest.raises(MissionError) as exc:
        validate_mission(items)
    assert exc.value.index == 2
    assert "unsupported command MAV_CMD_NAV_LOITER_TURNS" in str(exc.value)
    assert exc.value.result == mavlink.MAV_MISSION_UNSUPPORTED


def test_waypoint_at_nan_is_rejected():
    items = _square()
    items[1] = MissionItem(
        1,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink.MAV_CMD_NAV_WAYPOINT,
        x=math.nan,
        y=85456000,
        z=10.0,
    )
    with pytest.raises(
        MissionError, match=r"mission item 1: MAV_CMD_NAV_WAYPOINT: x \(latitude degE7\) is nan"
    ) as exc:
        validate_mission(items)
    assert exc.value.result == mavlink.MAV_MISSION_INVALID_PARAM5_X
    items[1] = MissionItem(
        1,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink.MAV_CMD_NAV_WAYPOINT,
        x=473980000,
        y=85456000,
        z=math.nan,
    )
    with pytest.raises(MissionError, match="mission item 1: .*altitude z is nan") as exc:
        validate_mission(items)
    assert exc.value.result == mavlink.MAV_MISSION_INVALID_PARAM7


def test_do_jump_to_a_missing_item_is_rejected():
    items = _square()
    items[4] = MissionItem.jump(4, 17, 1)
    with pytest.raises(
        MissionError,
        match=r"mission item 4: DO_JUMP: target item 17 does not exist \(mission has "
        r"items 0..5\)",
    ) as exc:
        validate_mission(items)
    assert exc.value.result == mavlink.MAV_MISSION_INVALID


R = mavlink


@pytest.mark.parametrize(
    "item,problem,result",
    [
        (
            MissionItem(0, R.MAV_FRAME_LOCAL_NED, R.MAV_CMD_NAV_WAYPOINT, z=5.0),
            "unsupported frame",
            R.MAV_MISSION_UNSUPPORTED_FRAME,
        ),
        (
            MissionItem(0, R.MAV_FRAME_BODY_FRD, R.MAV_CMD_DO_JUMP, param1=0.0, param2=1.0),
            "unsupported frame",
            R.MAV_MISSION_UNSUPPORTED_FRAME,
        ),
        (
            MissionItem(0, R.MAV_FRAME_GLOBAL_INT, R.MAV_CMD_NAV_WAYPOINT, x=95e7, y=0, z=5.0),
            "out of range",
            R.MAV_MISSION_INVALID_PARAM5_X,
        ),
        (
            MissionItem(0, R.MAV_FRAME_GLOBAL_INT, R.MAV_CMD_NAV_WAYPOINT, x=0, y=-181e7, z=5.0),
            r"y \(longitude degE7\) = -1810000000.0 is out of range",
            R.MAV_MISSION_INVALID_PARAM6_Y,
        ),
        (
            MissionItem(0, R.MAV_FRAME_GLOBAL_INT, R.MAV_CMD_NAV_WAYPOINT, param1=-2.0, z=5.0),
            "hold time",
            R.MAV_MISSION_INVALID_PARAM1,
        ),
        (
            MissionItem(0, R.MAV_FRAME_GLOBAL_INT, R.MAV_CMD_NAV_WAYPOINT, param2=-1.0, z=5.0),
            "acceptance radius",
            R.MAV_MISSION_INVALID_PARAM2,
        ),
        (
            MissionItem(0, R.MAV_FRAME_GLOBAL_INT, R.MAV_CMD_NAV_LOITER_TIME, param1=math.nan, z=5.0),
            "NAV_LOITER_TIME",
            R.MAV_MISSION_INVALID_PARAM1,
        ),
        (MissionItem.change_speed(0, -3.0), "must be > 0", R.MAV_MISSION_INVALID_PARAM2),
        (MissionItem.change_speed(0, 3.0, speed_type=7), "speed type", R.MAV_MISSION_INVALID_PARAM1),
        (MissionItem.jump(0, 0, 1), "jumps to itself", R.MAV_MISSION_INVALID),
        (
            MissionItem(0, R.MAV_FRAME_MISSION, R.MAV_CMD_DO_JUMP, 0.5, 1.0),
            "not an item",
            R.MAV_MISSION_INVALID_PARAM1,
        ),
        (
            MissionItem(3, R.MAV_FRAME_MISSION, R.MAV_CMD_NAV_RETURN_TO_LAUNCH),
            "seq is 3, expected 0",
            R.MAV_MISSION_INVALID_SEQUENCE,
        ),
        ("not an item", "expected a MissionItem, got str", R.MAV_MISSION_ERROR),
    ],
)
def test_other_invalid_items(item, problem, result):
    with pytest.raises(MissionError, match=problem) as exc:
        validate_mission([item])
    assert exc.value.result == result
    assert exc.value.index == 0


def test_do_jump_repeat_count_is_param2():
    items = [MissionItem.takeoff(0, 5.0), MissionItem.jump(1, 0, 1)]
    items[1] = dataclasses.replace(items[1], param2=-3.0)
    with pytest.raises(MissionError, match="repeat count param2 = -3.0") as exc:
        validate_mission(items)
    assert exc.value.result == mavlink.MAV_MISSION_INVALID_PARAM2


def test_frames_and_altitudes():
    rel = MissionItem(0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_CMD_NAV_WAYPOINT, z=20.0)
    amsl = MissionItem(0, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, z=HOME.alt_msl_m + 20.0)
    assert rel.altitude_relative(HOME.alt_msl_m) == amsl.altitude_relative(HOME.alt_msl_m) == 20.0
    wp = MissionItem.waypoint(0, 47.1234567, 8.7654321, 5.0)
    assert (wp.x, wp.y) == (471234567, 87654321)
    assert wp.lat_deg == pytest.approx(47.1234567, abs=1e-12)


def _plan_doc():
    def simple(cmd, frame, params, jump_id):
        return {
            "type": "SimpleItem",
            "autoContinue": True,
            "command": cmd,
            "doJumpId": jump_id,
            "frame": frame,
            "params": params,
        }

    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "QGroundControl",
        "mission": {
            "version": 2,
            "firmwareType": 12,
            "vehicleType": 2,
            "plannedHomePosition": [47.3977, 8.5456, 488],
            "items": [
                simple(22, 3, [0, 0, 0, None, 47.3977, 8.5456, 10], 1),
                simple(16, 3, [0, 2.0, 0, None, 47.3980, 8.5457, 10], 2),
                simple(177, 2, [2, 3, 0, 0, 0, 0, 0], 3),
                simple(20, 2, [0, 0, 0, 0, 0, 0, 0], 4),
            ],
        },
        "geoFence": {},
        "rallyPoints": {},
    }


def test_load_plan_maps_do_jump_ids_to_sequence_numbers(tmp_path):
    p = tmp_path / "m.plan"
    p.write_text(json.dumps(_plan_doc()))
    items = load_plan(p)
    assert [it.command for it in items] == [22, 16, 177, 20]
    assert items[1].x == 473980000 and items[1].y == 85457000 and items[1].param2 == 2.0
    assert math.isnan(items[1].param4)
    assert items[2].param1 == 1.0  # doJumpId 2 is item 1
    assert all(_same(a, b) for a, b in zip(load_mission_file(p), items, strict=False))


def test_plan_with_complex_item_or_bad_jump_is_rejected(tmp_path):
    doc = _plan_doc()
    doc["mission"]["items"].append({"type": "ComplexItem", "complexItemType": "survey"})
    p = tmp_path / "a.plan"
    p.write_text(json.dumps(doc))
    # A survey without the items QGroundControl stores in it: nothing to fly, named.
    with pytest.raises(MissionError, match="mission item 4: .*ComplexItem 'survey': field "
                       "'TransectStyleComplexItem' is missing"):
        load_plan(p)
    doc = _plan_doc()
    doc["mission"]["items"][2]["params"][0] = 9
    p.write_text(json.dumps(doc))
    with pytest.raises(MissionError, match="doJumpId 9 does not exist"):
        load_plan(p)


def test_wpl_roundtrip(tmp_path):
    items = validate_mission(_square())
    p = tmp_path / "m.waypoints"
    from mavsitl.geodesy import Home

    save_wpl(items, p, home=Home())
    assert p.read_text().startswith("QGC WPL 110\n0\t1\t0\t16\t")  # row 0: home, as QGroundControl writes
    back = load_wpl(p, first_is_home=True)
    assert len(back) == len(items)
    for a, b in zip(items, back, strict=False):
        assert (a.seq, a.frame, a.command, a.x, a.y) == (b.seq, b.frame, b.command, b.x, b.y)
        assert a.z == b.z
    assert all(_same(a, b) for a, b in zip(load_mission_file(p), back, strict=False))
    assert all(_same(a, b) for a, b in zip(items, back, strict=False))


def test_wpl_with_home_item_and_errors(tmp_path):
    p = tmp_path / "ap.txt"
    p.write_text(
        "QGC WPL 110\n"
        "0\t1\t0\t16\t0\t0\t0\t0\t47.3977\t8.5456\t488\t1\n"
        "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t10\t1\n"
        "2\t0\t3\t16\t0\t0\t0\t0\t47.398\t8.546\t10\t1\n"
        "3\t0\t2\t177\t2\t1\t0\t0\t0\t0\t0\t1\n"
    )
    items = load_wpl(p, first_is_home=True)
    assert [it.command for it in items] == [22, 16, 177]
    assert items[2].param1 == 1.0  # renumbered jump target
    p.write_text("QGC WPL 120\n")
    with pytest.raises(MissionError, match="expected the header 'QGC WPL 110'") as exc:
        load_wpl(p)
    assert exc.value.index is None and exc.value.result == mavlink.MAV_MISSION_ERROR  # not an item's fault
    p.write_text("QGC WPL 110\n0\t0\t3\t16\t0\n")
    with pytest.raises(MissionError, match="line 2: expected 12 fields, got 5"):
        load_wpl(p)


_REL_INT, _MIS = R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, R.MAV_FRAME_MISSION
_NO_FRAME = R.MAV_MISSION_UNSUPPORTED_FRAME
_LAT, _LON = 473977420, 85455940


@pytest.mark.parametrize(
    "frame,command,params,result",
    [
        # PX4's parse_mavlink_mission_item (mavlink_mission.cpp, main 002f10c and v1.13 46ef517): the
        # global-frame switch has only the items with a location; DO_ items, DO_JUMP and RTL are in the
        # MAV_FRAME_MISSION switch only, so in a global frame they fall to its default: UNSUPPORTED.
        (_REL_INT, R.MAV_CMD_DO_CHANGE_SPEED, (1, 5, -1, 0), R.MAV_MISSION_UNSUPPORTED),
        (R.MAV_FRAME_GLOBAL, R.MAV_CMD_DO_CHANGE_SPEED, (1, 5, -1, 0), R.MAV_MISSION_UNSUPPORTED),
        (_REL_INT, R.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0, 0, 0, 0), R.MAV_MISSION_UNSUPPORTED),
        (R.MAV_FRAME_GLOBAL_INT, R.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0, 0, 0, 0), R.MAV_MISSION_UNSUPPORTED),
        (_REL_INT, R.MAV_CMD_DO_DIGICAM_CONTROL, (0, 0, 0, 0), R.MAV_MISSION_UNSUPPORTED),
        (_REL_INT, R.MAV_CMD_DO_JUMP, (0, 1, 0, 0), R.MAV_MISSION_UNSUPPORTED),
        (_REL_INT, R.MAV_CMD_DO_SET_ROI_NONE, (0, 0, 0, 0), R.MAV_MISSION_UNSUPPORTED),
        # CONDITION_YAW, taken against PX4 (which has it in neither switch), only in MAV_FRAME_MISSION.
        (_REL_INT, R.MAV_CMD_CONDITION_YAW, (90, 0, 0, 0), R.MAV_MISSION_UNSUPPORTED),
        # The navigation items are in the global switch only: the MISSION one's default.
        (_MIS, R.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0), R.MAV_MISSION_UNSUPPORTED),
        (_MIS, R.MAV_CMD_DO_SET_ROI_LOCATION, (0, 0, 0, 0), R.MAV_MISSION_UNSUPPORTED),
        # ROI mode: LOCATION / NONE in a global frame, NONE / WPNEXT / WPINDEX in MISSION, else PARAM1.
        (_MIS, R.MAV_CMD_DO_SET_ROI, (3, 0, 0, 0), R.MAV_MISSION_INVALID_PARAM1),
        (_MIS, R.MAV_CMD_NAV_ROI, (4, 0, 0, 0), R.MAV_MISSION_INVALID_PARAM1),
        (_REL_INT, R.MAV_CMD_DO_SET_ROI, (1, 0, 0, 0), R.MAV_MISSION_INVALID_PARAM1),
        (_REL_INT, R.MAV_CMD_DO_SET_ROI, (2, 0, 0, 0), R.MAV_MISSION_INVALID_PARAM1),
        # Neither branch's frame (TERRAIN and LOCAL ones included): UNSUPPORTED_FRAME, whatever the item.
        (R.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, R.MAV_CMD_NAV_WAYPOINT, (0, 0, 0, 0), _NO_FRAME),
        (R.MAV_FRAME_GLOBAL_TERRAIN_ALT, R.MAV_CMD_DO_CHANGE_SPEED, (1, 5, -1, 0), _NO_FRAME),
        (R.MAV_FRAME_LOCAL_NED, R.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0, 0, 0, 0), _NO_FRAME),
        (R.MAV_FRAME_LOCAL_ENU, R.MAV_CMD_DO_SET_ROI, (3, 0, 0, 0), _NO_FRAME),
    ],
)
def test_each_command_is_taken_in_px4s_frames_only(frame, command, params, result):
    glob = frame in (R.MAV_FRAME_GLOBAL, R.MAV_FRAME_GLOBAL_INT, _REL_INT)
    it = MissionItem(0, frame, command, *params, _LAT if glob else 0, _LON if glob else 0, 10.0)
    with pytest.raises(MissionError) as exc:
        validate_mission([it])
    assert exc.value.result == result and exc.value.index == 0


@pytest.mark.parametrize(
    "frame,command,params",
    [
        (_MIS, R.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0, 0, 0, 0)),
        (_MIS, R.MAV_CMD_DO_SET_ROI, (0, 0, 0, 0)),
        (_MIS, R.MAV_CMD_DO_SET_ROI, (1, 0, 0, 0)),
        (_MIS, R.MAV_CMD_DO_SET_ROI, (2, 0, 0, 0)),
        (_REL_INT, R.MAV_CMD_DO_SET_ROI, (3, 0, 0, 0)),
        (_REL_INT, R.MAV_CMD_NAV_ROI, (0, 0, 0, 0)),
        (_REL_INT, R.MAV_CMD_DO_SET_ROI_LOCATION, (0, 0, 0, 0)),
        (R.MAV_FRAME_GLOBAL, R.MAV_CMD_CONDITION_GATE, (0, 0, 0, 0)),
        (_MIS, R.MAV_CMD_CONDITION_YAW, (90, 0, 0, 0)),
    ],
)
def test_the_items_px4_takes_in_a_frame_are_taken(frame, command, params):
    """The other side of the table above: each in the branch of PX4's switch that has it."""
    glob = frame != _MIS
    it = MissionItem(0, frame, command, *params, _LAT if glob else 0, _LON if glob else 0, 10.0)
    assert validate_mission([it]) == [it]


def test_wpl_do_and_rtl_rows_in_a_global_frame_load_in_the_mission_frame(tmp_path):
    """Mission Planner / MAVProxy files for ArduPilot write DO_ and RTL rows in frame 3 or 0; PX4 takes
    them only in MAV_FRAME_MISSION, so they are read in it, the lat / lon columns as params 5 / 6
    unscaled (DO_DIGICAM_CONTROL's shoot = 1 stays 1, not 1e7); the waypoint keeps its frame."""
    p = tmp_path / "ap.waypoints"
    p.write_text(
        "QGC WPL 110\n"
        "0\t1\t0\t16\t0\t0\t0\t0\t47.3977\t8.5456\t488\t1\n"
        "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t10\t1\n"
        "2\t0\t3\t178\t1\t5\t-1\t0\t0\t0\t0\t1\n"
        "3\t0\t0\t203\t0\t0\t0\t0\t1\t0\t0\t1\n"
        "4\t0\t3\t16\t0\t0\t0\t0\t47.398\t8.546\t10\t1\n"
        "5\t0\t3\t177\t4\t1\t0\t0\t0\t0\t0\t1\n"
        "6\t0\t3\t20\t0\t0\t0\t0\t0\t0\t0\t1\n"
    )
    items = load_wpl(p, first_is_home=True)
    assert [(it.frame, it.command) for it in items] == [
        (R.MAV_FRAME_GLOBAL_RELATIVE_ALT, 22), (_MIS, 178), (_MIS, 203),
        (R.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16), (_MIS, 177), (_MIS, 20),
    ]
    assert (items[2].x, items[2].y) == (1.0, 0.0) and items[4].param1 == 3.0  # row 4 → seq 3
    assert items[3].x == 473980000


def test_plan_do_item_in_a_global_frame_is_refused_as_px4_refuses_it(tmp_path):
    """QGroundControl writes frame 2 for the items without a location and uploads the frame its plan
    states; a DO_CHANGE_SPEED stored with frame 3 is what PX4 answers MAV_MISSION_UNSUPPORTED."""
    doc = {"fileType": "Plan", "version": 1, "mission": {"items": [
        {"type": "SimpleItem", "command": 22, "frame": 3, "doJumpId": 1,
         "params": [0, 0, 0, None, 0, 0, 10], "autoContinue": True},
        {"type": "SimpleItem", "command": 178, "frame": 3, "doJumpId": 2,
         "params": [1, 5, -1, 0, 0, 0, 0], "autoContinue": True},
    ]}}
    p = tmp_path / "m.plan"
    p.write_text(json.dumps(doc))
    with pytest.raises(MissionError, match="DO_CHANGE_SPEED is not taken in frame") as exc:
        load_plan(p)
    assert exc.value.result == R.MAV_MISSION_UNSUPPORTED and exc.value.index == 1
