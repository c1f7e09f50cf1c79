"""A QGroundControl .plan's geoFence and rallyPoints (GeoFenceController / RallyPointController keys):
read as QGroundControl uploads them, for scenarios (fence_file, or a .plan mission_file) and for
``mavsitl run --mission``; bad input named in one line."""

from __future__ import annotations

import json
import math

import pytest
from pymavlink.dialects.v20 import common as m2

from mavsitl.config import ConfigError
from mavsitl.link import geofence as gf
from mavsitl.scenario.spec import load_scenario

LAT0, LON0 = 47.397742, 8.545594
D = 1e-3


def plan_doc(**over):
    doc = {
        "fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
        "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": 5, "hoverSpeed": 5,
                    "plannedHomePosition": [LAT0, LON0, 488],
                    "items": [{"type": "SimpleItem", "autoContinue": True, "command": 22, "doJumpId": 1,
                               "frame": 3, "params": [0, 0, 0, None, LAT0, LON0, 10]}]},
        "geoFence": {
            "version": 2,
            "polygons": [{"inclusion": True, "version": 1,
                          "polygon": [[LAT0 - D, LON0 - D], [LAT0 - D, LON0 + D], [LAT0 + D, LON0 + D],
                                      [LAT0 + D, LON0 - D]]}],
            "circles": [{"circle": {"center": [LAT0 + 0.5 * D, LON0], "radius": 20}, "inclusion": False,
                         "version": 1}],
        },
        "rallyPoints": {"version": 2, "points": [[LAT0 + 0.2 * D, LON0, 15], [LAT0, LON0 + 0.3 * D, 0]]},
    }
    doc.update(over)
    return doc


def test_plan_items_are_what_qgroundcontrol_uploads():
    fence, rally = gf.plan_items(plan_doc())
    assert [it.command for it in fence] == [gf.VERTEX_INCLUSION] * 4 + [gf.CIRCLE_EXCLUSION]
    assert [it.param1 for it in fence] == [4.0] * 4 + [20.0]
    assert {(it.frame, it.mission_type) for it in fence} == {(m2.MAV_FRAME_GLOBAL, m2.MAV_MISSION_TYPE_FENCE)}
    assert [it.seq for it in fence] == list(range(5))
    assert (fence[2].x, fence[2].y) == (round((LAT0 + D) * 1e7), round((LON0 + D) * 1e7))
    rel = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert [(r.command, r.frame, r.z) for r in rally] == [(gf.RALLY_POINT, rel, z) for z in (15.0, 0.0)]
    g, pts = gf.plan_geofence(plan_doc())
    assert g.inside(LAT0, LON0) and not g.inside(LAT0 + 0.5 * D, LON0) and not g.inside(LAT0 + 1.1 * D, LON0)
    assert (pts[0].lat_deg, pts[0].lon_deg) == pytest.approx((LAT0 + 0.2 * D, LON0), abs=1e-7)
    assert (pts[0].alt_m, pts[0].relative) == (15.0, True)
    ret = plan_doc()
    ret["geoFence"]["breachReturn"] = [LAT0, LON0, 30.0]
    assert gf.plan_geofence(ret)[0].return_point == pytest.approx((LAT0, LON0, 30.0), abs=1e-7)
    assert gf.plan_geofence(plan_doc(geoFence={}, rallyPoints={})) == (gf.Geofence(), ())


@pytest.mark.parametrize("over, message", [
    ({"geoFence": {"polygons": [{"inclusion": True, "polygon": [[LAT0, LON0], [LAT0 + D, LON0]]}]}},
     "Fence: too few vertices"),
    ({"geoFence": {"polygons": [{"inclusion": "yes", "polygon": []}]}},
     r"geoFence.polygons\[0\].inclusion: expected true or false"),
    ({"geoFence": {"polygons": [{"inclusion": True, "polygon": [[LAT0, LON0, 3]] * 3}]}},
     r"geoFence.polygons\[0\].polygon\[0\]: expected \[lat, lon\] numbers"),
    ({"geoFence": {"circles": [{"circle": {"center": [95.0, LON0], "radius": 5}, "inclusion": True}]}},
     r"geoFence.circles\[0\].circle.center: latitude 95"),
    ({"geoFence": {"circles": [{"circle": {"center": [LAT0, LON0], "radius": -5}, "inclusion": True}]}},
     "circle radius -5 m is not > 0"),
    ({"geoFence": {"circles": [{"center": [LAT0, LON0], "radius": 5}]}}, r"geoFence.circles\[0\]: expected"),
    ({"rallyPoints": {"points": [[LAT0, LON0]]}}, r"rallyPoints.points\[0\]: expected \[lat, lon, alt\]"),
    ({"rallyPoints": {"points": [[LAT0, LON0, 0]] * 9}}, "rallyPoints: 9 points, at most 8"),
    # Wrong JSON types: a ValueError naming the key path, never a TypeError (review #19).
    ({"geoFence": {"polygons": 5}}, r"^geoFence.polygons: expected a list, got 5$"),
    ({"geoFence": {"polygons": True}}, r"^geoFence.polygons: expected a list, got True$"),
    ({"geoFence": {"polygons": {"polygon": []}}}, r"^geoFence.polygons: expected a list"),
    ({"geoFence": {"circles": 7}}, r"^geoFence.circles: expected a list, got 7$"),
    ({"geoFence": True}, r"^geoFence: expected an object, got True$"),
    ({"geoFence": []}, r"^geoFence: expected an object, got \[\]$"),
    ({"rallyPoints": {"points": 3}}, r"^rallyPoints.points: expected a list, got 3$"),
    ({"rallyPoints": 0}, r"^rallyPoints: expected an object, got 0$"),
    ({"geoFence": {"polygons": [{"inclusion": True, "polygon": [[LAT0, LON0], 5, [LAT0 + D, LON0]]}]}},
     r"^geoFence.polygons\[0\].polygon\[1\]: expected \[lat, lon\] numbers, got 5$"),
    ({"geoFence": {"polygons": [{"inclusion": True, "polygon": [[LAT0, "8.5"]] * 3}]}},
     r"^geoFence.polygons\[0\].polygon\[0\]: expected \[lat, lon\] numbers"),
    ({"geoFence": {"polygons": [{"inclusion": True, "polygon": [[LAT0, True]] * 3}]}},
     r"^geoFence.polygons\[0\].polygon\[0\]: expected \[lat, lon\] numbers"),
    ({"geoFence": {"circles": [{"circle": {"center": 5, "radius": 5}, "inclusion": True}]}},
     r"^geoFence.circles\[0\].circle.center: expected \[lat, lon\] numbers, got 5$"),
    ({"geoFence": {"circles": [{"circle": {"center": [LAT0, LON0], "radius": "5"}, "inclusion": True}]}},
     r"^geoFence.circles\[0\].circle.radius: expected a finite number of metres, got '5'$"),
    ({"geoFence": {"circles": [{"circle": {"center": [LAT0, LON0], "radius": math.inf}, "inclusion": True}]}},
     r"^geoFence.circles\[0\].circle.radius: expected a finite number of metres, got inf$"),
    ({"geoFence": {"breachReturn": 4}}, r"^geoFence.breachReturn: expected \[lat, lon, alt\] numbers"),
    ({"rallyPoints": {"points": [3]}}, r"^rallyPoints.points\[0\]: expected \[lat, lon, alt\] numbers"),
])
def test_a_bad_fence_in_a_plan_is_named(over, message):
    with pytest.raises(ValueError, match=message):
        gf.plan_geofence(plan_doc(**over))


def scenario(tmp_path, **keys):
    table = {"duration_s": 10.0, **keys}
    return load_scenario(table, base_dir=tmp_path)


def test_a_scenario_takes_the_fence_of_its_plan_or_of_fence_file(tmp_path):
    (tmp_path / "m.plan").write_text(json.dumps(plan_doc()))
    scn = scenario(tmp_path, mission_file="m.plan")
    assert len(scn.geofence.polygons) == 1 and len(scn.geofence.circles) == 1 and len(scn.rally) == 2
    assert scn.rally[1].alt_m == 0.0 and scn.rally[1].relative
    # fence_file instead of the mission's; a .plan without a fence gives none.
    (tmp_path / "f.plan").write_text(json.dumps(plan_doc(geoFence={"circles": [
        {"circle": {"center": [LAT0, LON0], "radius": 50}, "inclusion": True}]}, rallyPoints={})))
    (tmp_path / "bare.plan").write_text(json.dumps(plan_doc(geoFence={}, rallyPoints={})))
    scn = scenario(tmp_path, mission_file="bare.plan", fence_file="f.plan")
    assert scn.geofence.circles[0].radius_m == 50.0 and scn.rally == () and not scn.geofence.polygons
    assert scenario(tmp_path, mission_file="bare.plan").geofence is None
    assert scenario(tmp_path).geofence is None and scenario(tmp_path).rally == ()


def test_a_bad_fence_file_is_one_line_naming_the_field(tmp_path):
    (tmp_path / "bad.plan").write_text(json.dumps(plan_doc(rallyPoints={"points": [[LAT0, "x", 3]]})))
    with pytest.raises(ConfigError, match=r"^inline scenario: field 'fence_file': .*bad.plan: "
                       r"rallyPoints.points\[0\]: expected \[lat, lon, alt\] numbers, got \[.*\]$"):
        scenario(tmp_path, fence_file="bad.plan")
    (tmp_path / "notjson.plan").write_text("QGC WPL 110\n")
    with pytest.raises(ConfigError, match="field 'fence_file': .*not a QGroundControl .plan"):
        scenario(tmp_path, fence_file="notjson.plan")
    with pytest.raises(ConfigError, match="field 'fence_file': "):
        scenario(tmp_path, fence_file="missing.plan")
    (tmp_path / "types.plan").write_text(json.dumps(plan_doc(rallyPoints={"points": 3})))
    with pytest.raises(ConfigError, match=r"^inline scenario: field 'fence_file': .*types.plan: "
                       r"rallyPoints.points: expected a list, got 3$"):
        scenario(tmp_path, fence_file="types.plan")
    doc = plan_doc()
    doc["geoFence"]["polygons"][0]["polygon"] = doc["geoFence"]["polygons"][0]["polygon"][:2]
    (tmp_path / "two.plan").write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match="field 'mission_file': .*two.plan: Fence: too few vertices"):
        scenario(tmp_path, mission_file="two.plan")


def test_run_mission_plan_loads_its_fence_and_rally_points_into_the_link(tmp_path, rig):
    from mavsitl.link.gcs import load_mission_file_into

    veh, link, gs = rig
    (tmp_path / "m.plan").write_text(json.dumps(plan_doc()))
    fed = []
    link.missions.on_fence_changed = lambda: fed.append("fence")
    link.missions.on_rally_changed = lambda: fed.append("rally")
    load_mission_file_into(link, str(tmp_path / "m.plan"))
    assert fed == ["fence", "rally"]
    assert len(link.geofence.polygons) == 1 and len(link.rally_points) == 2
    assert len(link.missions.stored(m2.MAV_MISSION_TYPE_FENCE)) == 5
    assert math.isclose(link.rally_points[0].alt_m, 15.0)


def test_run_mission_plan_with_a_bad_fence_is_one_line(tmp_path, rig):
    from mavsitl.link.gcs import load_mission_file_into

    veh, link, gs = rig
    doc = plan_doc()
    doc["geoFence"]["polygons"][0]["polygon"] = doc["geoFence"]["polygons"][0]["polygon"][:2]
    (tmp_path / "m.plan").write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match=r"^--mission .*m.plan: Fence: too few vertices \(item 0: a polygon "
                       r"of 2\)$"):
        load_mission_file_into(link, str(tmp_path / "m.plan"))
    assert link.geofence.empty
    # A key of the wrong JSON type is a one-line ConfigError too, not a TypeError's traceback.
    (tmp_path / "t.plan").write_text(json.dumps(plan_doc(geoFence={"polygons": 5})))
    with pytest.raises(ConfigError, match=r"^--mission .*t.plan: geoFence.polygons: expected a list, got 5$"):
        load_mission_file_into(link, str(tmp_path / "t.plan"))
    assert link.geofence.empty


def test_an_external_autopilot_is_told_it_gets_no_fence(tmp_path):
    from mavsitl.scenario.runner import check_external

    (tmp_path / "m.plan").write_text(json.dumps(plan_doc()))
    with pytest.raises(ConfigError, match=r"mission_file's geoFence / rallyPoints: the fence and rally "
                       "points are given to the built-in autopilot only"):
        check_external(scenario(tmp_path, mission_file="m.plan", autopilot="px4"))
    (tmp_path / "bare.plan").write_text(json.dumps(plan_doc(geoFence={}, rallyPoints={})))
    check_external(scenario(tmp_path, mission_file="bare.plan", autopilot="px4"))  # nothing to refuse
