"""QGroundControl's Survey, CorridorScan and StructureScan complex items in a ``.plan``: expanded into
the simple items QGroundControl uploads for them, in order, renumbered, DO_JUMP targets kept.

The fixtures are written as QGroundControl writes them (src/MissionManager: PlanMasterController's
plan, MissionItem::save's SimpleItem with "doJumpId" = the item's sequence number, NaN as null;
TransectStyleComplexItem::_save's "TransectStyleComplexItem" {"version": 2, "Items": [...]};
StructureScanComplexItem::save version 3, which stores only the geometry and the camera)."""

from __future__ import annotations

import copy
import json
import math

import pytest
from pymavlink.dialects.v20 import common as m2

from mavsitl import mission as ml
from mavsitl.geodesy import Home, LocalFrame
from mavsitl.mission import MissionError, load_mission_file, load_plan

HOME = Home(47.397742, 8.545594, 488.0)
FRAME = LocalFrame(HOME)
REL, MIS = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT, m2.MAV_FRAME_MISSION
WP, CAM = m2.MAV_CMD_NAV_WAYPOINT, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST


def ll(n_m: float, e_m: float) -> list[float]:
    lat, lon, _ = FRAME.to_geodetic(n_m, e_m, 0.0)
    return [lat, lon]


def simple(seq, command, frame, params, auto=True):
    return {
        "autoContinue": auto,
        "command": command,
        "doJumpId": seq,
        "frame": frame,
        "params": params,
        "type": "SimpleItem",
    }


def wp(seq, n, e, alt):
    return simple(seq, WP, REL, [0, 0, 0, None, *ll(n, e), alt])


def camera_calc(side=3.0, frontal=4.0, distance=5.0):
    return {
        "AdjustedFootprintFrontal": frontal,
        "AdjustedFootprintSide": side,
        "CameraName": "Manual (no camera specs)",
        "DistanceMode": 1,
        "DistanceToSurface": distance,
        "version": 2,
    }


def survey(first_seq):
    """A 2-transect survey: entry, camera on, transect ends, camera off (QGroundControl's layout with
    CameraTriggerInTurnAround)."""
    s = first_seq
    inner = [
        wp(s, 0, 0, 30),
        simple(s + 1, CAM, MIS, [25, 0, 1, 0, 0, 0, 0]),
        wp(s + 2, 60, 0, 30),
        wp(s + 3, 60, 25, 30),
        wp(s + 4, 0, 25, 30),
        simple(s + 5, CAM, MIS, [0, 0, 1, 0, 0, 0, 0]),
    ]
    return {
        "TransectStyleComplexItem": {
            "CameraCalc": camera_calc(),
            "CameraShots": 6,
            "CameraTriggerInTurnAround": True,
            "HoverAndCapture": False,
            "Items": inner,
            "Refly90Degrees": False,
            "TurnAroundDistance": 10,
            "VisualTransectPoints": [ll(0, 0), ll(60, 0), ll(60, 25), ll(0, 25)],
            "version": 2,
        },
        "angle": 0,
        "complexItemType": "survey",
        "entryLocation": 0,
        "flyAlternateTransects": False,
        "polygon": [ll(0, 0), ll(60, 0), ll(60, 25), ll(0, 25)],
        "polygonOffsets": {},
        "splitConcavePolygons": False,
        "type": "ComplexItem",
        "version": 5,
    }


def corridor(first_seq):
    s = first_seq
    inner = [
        wp(s, 80, 0, 25),
        simple(s + 1, CAM, MIS, [10, 0, 1, 0, 0, 0, 0]),
        wp(s + 2, 120, 0, 25),
        simple(s + 3, CAM, MIS, [0, 0, 1, 0, 0, 0, 0]),
    ]
    return {
        "CorridorWidth": 20,
        "EntryPoint": 0,
        "TransectStyleComplexItem": {
            "CameraCalc": camera_calc(),
            "CameraShots": 4,
            "CameraTriggerInTurnAround": True,
            "HoverAndCapture": False,
            "Items": inner,
            "Refly90Degrees": False,
            "TurnAroundDistance": 10,
            "VisualTransectPoints": [ll(80, 0), ll(120, 0)],
            "version": 2,
        },
        "complexItemType": "CorridorScan",
        "polyline": [ll(80, 0), ll(120, 0)],
        "type": "ComplexItem",
        "version": 3,
    }


def structure(*, from_top=False, layers=2, bottom=10.0, height=18.0):
    """A 20 m square structure centred 40 m north of home, vertices clockwise seen from above
    (QGroundControl's winding), manual camera: layer height 4 m, trigger distance 3 m, 5 m out."""
    c = 40.0
    return {
        "CameraCalc": camera_calc(side=3.0, frontal=4.0, distance=5.0),
        "EntranceAltitude": 25,
        "GimbalPitch": -10,
        "Layers": layers,
        "ScanBottomAlt": bottom,
        "StartFromTop": from_top,
        "StructureHeight": height,
        "complexItemType": "StructureScan",
        "polygon": [ll(c + 10, -10), ll(c + 10, 10), ll(c - 10, 10), ll(c - 10, -10)],
        "polygonOffsets": {},
        "type": "ComplexItem",
        "version": 3,
    }


def plan(items):
    return {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": 15,
            "firmwareType": 12,
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": 5,
            "items": items,
            "plannedHomePosition": [HOME.lat_deg, HOME.lon_deg, HOME.alt_msl_m],
            "vehicleType": 2,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def write(tmp_path, doc, name="m.plan"):
    p = tmp_path / name
    p.write_text(json.dumps(doc, indent=4))
    return p


def test_survey_and_corridor_expand_in_order_with_jumps_into_them(tmp_path):
    """QGroundControl numbers: 1 takeoff, 2..7 the survey, 8..11 the corridor, 12 a DO_JUMP to the
    survey's first item (doJumpId 2) and 13 one to the corridor's second (10), 14 RTL."""
    items = [
        simple(1, m2.MAV_CMD_NAV_TAKEOFF, REL, [0, 0, 0, None, 0, 0, 30]),
        survey(2),
        corridor(8),
        simple(12, m2.MAV_CMD_DO_JUMP, MIS, [2, 1, 0, 0, 0, 0, 0]),
        simple(13, m2.MAV_CMD_DO_JUMP, MIS, [10, 1, 0, 0, 0, 0, 0]),
        simple(14, m2.MAV_CMD_NAV_RETURN_TO_LAUNCH, MIS, [0, 0, 0, 0, 0, 0, 0]),
    ]
    got = load_plan(write(tmp_path, plan(items)))
    assert [it.seq for it in got] == list(range(14))
    assert [it.command for it in got] == [
        m2.MAV_CMD_NAV_TAKEOFF,
        WP,
        CAM,
        WP,
        WP,
        WP,
        CAM,
        WP,
        CAM,
        WP,
        CAM,
        m2.MAV_CMD_DO_JUMP,
        m2.MAV_CMD_DO_JUMP,
        m2.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    ]
    assert (got[11].param1, got[11].param2) == (1.0, 1.0)  # doJumpId 2 → seq 1, the survey's entry
    assert got[12].param1 == 9.0  # doJumpId 10 → seq 9, the corridor's second waypoint
    # Positions as QGroundControl stored them, degE7.
    inner = items[1]["TransectStyleComplexItem"]["Items"]
    assert (got[3].x, got[3].y, got[3].z) == (
        round(inner[2]["params"][4] * 1e7),
        round(inner[2]["params"][5] * 1e7),
        30.0,
    )
    assert math.isnan(got[3].param4)  # null: yaw unchanged
    assert (got[2].frame, got[2].param1, got[2].param3) == (MIS, 25.0, 1.0)
    n, e, _ = FRAME.to_ned(got[9].lat_deg, got[9].lon_deg, HOME.alt_msl_m)
    assert (n, e) == pytest.approx((120.0, 0.0), abs=0.02)  # degE7 rounding: ≤ 1.1 cm
    # The same file by content.
    assert [it.command for it in load_mission_file(write(tmp_path, plan(items)))] == [
        it.command for it in got
    ]


def _ne(lat, lon):
    n, e, _ = FRAME.to_ned(lat, lon, HOME.alt_msl_m)
    return n, e


@pytest.mark.parametrize("from_top", [False, True])
def test_structure_scan_is_rebuilt_as_qgroundcontrol_builds_it(tmp_path, from_top):
    """Square 20 m structure, 5 m out: the flight square is 30 m (vertices 15 m from the centre on
    both axes; WGS-84 vs QGroundControl's sphere of 6371 km differ by 0.3 % in east, ≤ 5 cm here),
    2 layers of 4 m from 10 m up (12, 16 m) or from 18 m down (16, 12 m); item count as
    StructureScanComplexItem::lastSequenceNumber: (vertices + 1 + 2) · layers + 4 = 18."""
    items = [
        simple(1, m2.MAV_CMD_NAV_TAKEOFF, REL, [0, 0, 0, None, 0, 0, 30]),
        structure(from_top=from_top),
        simple(20, m2.MAV_CMD_NAV_RETURN_TO_LAUNCH, MIS, [0, 0, 0, 0, 0, 0, 0]),
    ]
    got = load_plan(write(tmp_path, plan(items)))
    scan = got[1:-1]
    assert len(scan) == (4 + 1 + 2) * 2 + 4
    layer = [WP, CAM, WP, WP, WP, WP, CAM]
    assert [it.command for it in scan] == [
        WP,
        m2.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET,
        *layer,
        *layer,
        m2.MAV_CMD_DO_SET_ROI_NONE,
        WP,
    ]
    corners = [(55.0, -15.0), (55.0, 15.0), (25.0, 15.0), (25.0, -15.0)]
    alts = (16.0, 12.0) if from_top else (12.0, 16.0)
    for k, alt in enumerate(alts):
        lay = scan[2 + 7 * k : 9 + 7 * k]
        wps = [lay[0], *lay[2:6]]
        for it, corner in zip(wps, [*corners, corners[0]], strict=True):
            assert _ne(it.lat_deg, it.lon_deg) == pytest.approx(corner, abs=0.05)
            assert (it.frame, it.z, it.param1, it.param2) == (REL, alt, 0.0, 0.0) and math.isnan(it.param4)
        assert (lay[1].param1, lay[1].param3) == (3.0, 1.0)  # trigger every 3 m, one image at once
        assert (lay[6].param1, lay[6].param3) == (0.0, 0.0)  # off after the layer
    entry, roi, exit_ = scan[0], scan[1], scan[-1]
    assert (entry.x, entry.y, entry.z) == (exit_.x, exit_.y, 25.0) == (scan[2].x, scan[2].y, 25.0)
    assert (roi.frame, roi.x, roi.y, roi.z) == (MIS, -10.0, 0.0, 90.0)  # gimbal pitch, yaw 90° to the wall


def test_structure_scan_offset_is_the_distance_in_qgroundcontrols_plane(tmp_path):
    """In QGroundControl's own tangent plane (the azimuthal equidistant projection at vertex 0,
    which keeps the great-circle distance from vertex 0: checked against the haversine), every
    flight-polygon vertex is DistanceToSurface from both structure edges that meet there."""
    poly = [ll(50, -10), ll(50, 10), ll(30, 25), ll(30, -10)]  # not a rectangle: edges at 90° and not
    lat0, lon0 = poly[0]
    for lat, lon in poly[1:]:
        n, e = ml._geo_to_ne(lat, lon, lat0, lon0)
        la1, la2, dlo = math.radians(lat0), math.radians(lat), math.radians(lon - lon0)
        h = math.sin((la2 - la1) / 2) ** 2 + math.cos(la1) * math.cos(la2) * math.sin(dlo / 2) ** 2
        assert math.hypot(n, e) == pytest.approx(
            2 * ml.QGC_EARTH_RADIUS_M * math.asin(math.sqrt(h)), abs=1e-6
        )
        assert ml._ne_to_geo(n, e, lat0, lon0) == pytest.approx((lat, lon), abs=1e-12)
    doc = structure()
    doc["polygon"] = poly
    got = load_plan(write(tmp_path, plan([doc])))
    flight = [(it.lat_deg, it.lon_deg) for it in (got[2], got[4], got[5], got[6])]  # got[3]: camera on
    ne_poly = [ml._geo_to_ne(la, lo, lat0, lon0) for la, lo in poly]
    for k, (lat, lon) in enumerate(flight):
        pn, pe = ml._geo_to_ne(lat, lon, lat0, lon0)
        for a, b in ((ne_poly[k - 1], ne_poly[k]), (ne_poly[k], ne_poly[(k + 1) % 4])):
            # distance of the point from the line through a and b; degE7 rounding: ≤ 1.1 cm
            cross = (b[0] - a[0]) * (pe - a[1]) - (b[1] - a[1]) * (pn - a[0])
            assert abs(cross) / math.hypot(b[0] - a[0], b[1] - a[1]) == pytest.approx(5.0, abs=0.012)


def test_the_layers_are_counted_from_the_heights_as_qgroundcontrol_does_on_load(tmp_path):
    """ceil((StructureHeight - ScanBottomAlt) / layer height), at least 1, whatever "Layers" says."""
    for height, layers_in_file, expected in ((18.0, 7, 2), (18.1, 2, 3), (10.0, 4, 1), (5.0, 1, 1)):
        got = load_plan(write(tmp_path, plan([structure(height=height, layers=layers_in_file)])))
        assert len(got) == 7 * expected + 4, (height, expected)


def test_a_jump_to_a_structure_scan_is_refused_naming_it(tmp_path):
    """A StructureScan stores no items, so none has a doJumpId; QGroundControl's
    MissionController::_loadJsonMissionFileV2 looks the target up among the simple items only and
    fails the load with "Could not find doJumpId", so the jump is refused, not guessed at."""
    items = [
        simple(1, m2.MAV_CMD_NAV_TAKEOFF, REL, [0, 0, 0, None, 0, 0, 30]),
        structure(layers=1, height=14.0),
        simple(13, m2.MAV_CMD_DO_JUMP, MIS, [2, 2, 0, 0, 0, 0, 0]),
    ]
    with pytest.raises(MissionError, match=r"mission item 2: .*DO_JUMP: target doJumpId 2 does not exist "
                       r"\(a StructureScan, plan item 1, has no doJumpId"):
        load_plan(write(tmp_path, plan(items)))
    # A jump to the simple item before it loads: doJumpId 1 → seq 0.
    items[2] = simple(13, m2.MAV_CMD_DO_JUMP, MIS, [1, 2, 0, 0, 0, 0, 0])
    got = load_plan(write(tmp_path, plan(items)))
    assert len(got) == 1 + (4 + 3) + 4 + 1 and (got[-1].param1, got[-1].param2) == (0.0, 2.0)


def test_legacy_simple_items_with_a_coordinate_load_too(tmp_path):
    """QGroundControl's first SimpleItem format: 4 params and "coordinate" [lat, lon, alt]."""
    doc = survey(1)
    old = doc["TransectStyleComplexItem"]["Items"][0]
    old["params"], old["coordinate"] = old["params"][:4], old["params"][4:]
    got = load_plan(write(tmp_path, plan([doc])))
    assert (got[0].x, got[0].z) == (round(old["coordinate"][0] * 1e7), 30.0)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda d: d["TransectStyleComplexItem"].pop("Items"),
            r"mission item 0: .*ComplexItem 'survey': field 'TransectStyleComplexItem.Items' is missing",
        ),
        (
            lambda d: d["TransectStyleComplexItem"].update(Items=[]),
            r"ComplexItem 'survey': field 'TransectStyleComplexItem.Items' is empty",
        ),
        (
            lambda d: d.pop("TransectStyleComplexItem"),
            r"ComplexItem 'survey': field 'TransectStyleComplexItem' is missing",
        ),
        (
            lambda d: d.update(complexItemType="fwLandingPattern"),
            r"complexItemType .fwLandingPattern. is not supported; only SimpleItem and the complex items",
        ),
        (
            lambda d: d["TransectStyleComplexItem"]["Items"][2].update(command=31000),
            r"mission item 2: .*unsupported command .*\(plan item 0, survey item 2\)",
        ),
        (
            lambda d: d["TransectStyleComplexItem"]["Items"][1].update(params=[1, 2]),
            r"survey item 1: field 'params': expected a list of 7 values",
        ),
    ],
)
def test_a_bad_survey_is_named_with_what_is_wrong(tmp_path, edit, message):
    doc = survey(1)
    edit(doc)
    with pytest.raises(MissionError, match=message):
        load_plan(write(tmp_path, plan([doc])))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("polygon"), "field 'polygon' is not a list of 3 or more"),
        (lambda d: d.update(polygon=[ll(0, 0), ll(1, 1)]), "field 'polygon' is not a list of 3 or more"),
        (
            lambda d: d["CameraCalc"].pop("AdjustedFootprintSide"),
            "field 'CameraCalc.AdjustedFootprintSide' is missing",
        ),
        (lambda d: d.pop("CameraCalc"), "field 'CameraCalc' is missing"),
        (lambda d: d.pop("Layers"), "field 'Layers' is missing"),
        (lambda d: d["CameraCalc"].update(AdjustedFootprintFrontal=0),
         "field 'CameraCalc.AdjustedFootprintFrontal' is 0"),
        (lambda d: d.update(StartFromTop="yes"), "field 'StartFromTop' is 'yes', not true/false"),
        (lambda d: d.update(EntranceAltitude=None), "field 'EntranceAltitude' is missing"),
        (lambda d: d.update(polygon=[ll(0, 0), ll(0, 0), ll(5, 5)]), "polygon vertices 0 and 1 coincide"),
    ],
)
def test_a_bad_structure_scan_is_named_with_what_is_wrong(tmp_path, edit, message):
    doc = copy.deepcopy(structure())
    edit(doc)
    with pytest.raises(MissionError, match=r"mission item 0: .*ComplexItem 'StructureScan': " + message):
        load_plan(write(tmp_path, plan([doc])))


def test_a_simple_items_doJumpId_wins_over_an_inner_items_equal_one(tmp_path):
    """QGroundControl resolves DO_JUMP targets against simple items only: where an inner item's
    doJumpId (a stale sequence number of an edited plan) equals a simple item's, the simple one is
    the target."""
    items = [survey(1), simple(3, WP, REL, [0, 0, 0, None, *ll(5, 5), 20]),
             simple(9, m2.MAV_CMD_DO_JUMP, MIS, [3, 1, 0, 0, 0, 0, 0])]  # the survey's items hold 1..6
    got = load_plan(write(tmp_path, plan(items)))
    assert got[-1].param1 == 6.0 and got[6].command == WP and got[6].z == 20.0
