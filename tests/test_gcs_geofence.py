"""Geofence and rally points over the mission protocol: stored, echoed item for item, validated as PX4.

pymavlink uploads as QGroundControl does (MISSION_COUNT with mission_type, MISSION_ITEM_INT on each
MISSION_REQUEST_INT); MAVSDK's Geofence plugin uploads and downloads a fence through libmavsdk.
The geometry of :meth:`Geofence.inside` is checked against hand-computed cases.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import SimThread, exchange, free_udp_port, of_type, texts

from mavsitl.link import geofence as gf
from mavsitl.link.mission_server import WireItem

NAN = math.nan
LAT0, LON0 = 47.397742, 8.545594
FENCE, RALLY, MISSION = m2.MAV_MISSION_TYPE_FENCE, m2.MAV_MISSION_TYPE_RALLY, m2.MAV_MISSION_TYPE_MISSION
D = 1e-3  # degrees: the square's half side (111 m north-south, 75 m east-west here)


def item(gs, seq, command, lat, lon, *, p1=NAN, p2=NAN, z=0.0, mtype=FENCE, frame=m2.MAV_FRAME_GLOBAL):
    return gs.mav.mission_item_int_encode(1, 1, seq, frame, command, 0, 1, p1, p2, NAN, NAN,
                                          round(lat * 1e7), round(lon * 1e7), z, mtype)


def qgc_fence(gs):
    """A square inclusion polygon around LAT0/LON0, an exclusion circle of 20 m inside it, a return point,
    in QGroundControl's order and frames."""
    sq = [(LAT0 - D, LON0 - D), (LAT0 - D, LON0 + D), (LAT0 + D, LON0 + D), (LAT0 + D, LON0 - D)]
    out = [item(gs, i, gf.VERTEX_INCLUSION, la, lo, p1=4, p2=0) for i, (la, lo) in enumerate(sq)]
    out.append(item(gs, 4, gf.CIRCLE_EXCLUSION, LAT0 + 0.5 * D, LON0, p1=20.0, p2=0))
    out.append(item(gs, 5, gf.RETURN_POINT, LAT0, LON0 - 0.5 * D, z=15.0))
    return out


def upload(link, gs, its, mtype=FENCE, count=None):
    got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, len(its) if count is None else count, mtype))
    allm = list(got)
    for _ in range(len(its) + 2):
        reqs = of_type(got, "MISSION_REQUEST_INT")
        if not reqs:
            break
        assert all(r.mission_type == mtype for r in reqs)
        got = exchange(link, gs, its[reqs[-1].seq])
        allm.extend(got)
    return allm


def final_ack(msgs):
    a = of_type(msgs, "MISSION_ACK")
    assert len(a) == 1, a
    return a[0]


def download(link, gs, mtype):
    n = of_type(exchange(link, gs, gs.mav.mission_request_list_encode(1, 1, mtype)), "MISSION_COUNT")[0]
    assert n.mission_type == mtype
    out = []
    for i in range(n.count):
        got = exchange(link, gs, gs.mav.mission_request_int_encode(1, 1, i, mtype))
        out += of_type(got, "MISSION_ITEM_INT")
    return out


FIELDS = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3", "param4",
          "x", "y", "z", "mission_type")


def same(a, b) -> bool:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        if not (x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))):
            return False
    return True


# Transfers -----------------------------------------------------------------------------------------------


def test_a_fence_upload_is_stored_and_echoed_item_for_item(rig):
    veh, link, gs = rig
    changed = []
    link.missions.on_fence_changed = lambda: changed.append(link.geofence)
    sent = qgc_fence(gs)
    ack = final_ack(upload(link, gs, sent))
    assert (ack.type, ack.mission_type) == (m2.MAV_MISSION_ACCEPTED, FENCE)
    back = download(link, gs, FENCE)
    assert len(back) == len(sent) and all(same(a, b) for a, b in zip(sent, back, strict=True))
    fence = link.geofence
    assert changed == [fence]
    (poly,) = fence.polygons
    square = ((LAT0 - D, LON0 - D), (LAT0 - D, LON0 + D), (LAT0 + D, LON0 + D), (LAT0 + D, LON0 - D))
    assert poly.inclusion
    assert poly.vertices == tuple((round(la * 1e7) * 1e-7, round(lo * 1e7) * 1e-7) for la, lo in square)
    (circle,) = fence.circles
    assert not circle.inclusion and circle.radius_m == 20.0
    assert fence.return_point == pytest.approx((LAT0, LON0 - 0.5 * D, 15.0), abs=1e-7)
    # The mission is a list of its own: untouched, and still empty.
    assert download(link, gs, MISSION) == [] and veh.calls == []


def test_every_upload_feeds_the_vehicles_set_geofence():
    """The link hands what is uploaded to the autopilot's set_geofence (None: that kind unchanged)."""
    from test_gcs_helpers import FakeVehicle, GroundStation, make_link

    class Fenced(FakeVehicle):
        def set_geofence(self, fence=None, rally=None):
            self.fed.append((fence, rally))

    gs, veh = GroundStation(), Fenced()
    veh.fed = []
    link = make_link(veh, gs)
    try:
        upload(link, gs, qgc_fence(gs))
        fence = link.geofence
        upload(link, gs, [item(gs, 0, gf.RALLY_POINT, LAT0, LON0, z=5.0, mtype=RALLY)], RALLY)
        exchange(link, gs, gs.mav.mission_clear_all_encode(1, 1, FENCE))
        assert veh.fed == [(fence, None), (None, link.rally_points), (gf.Geofence(), None)]
        assert len(fence.polygons) == 1 and link.rally_points[0].alt_m == 5.0
    finally:
        link.close()
        gs.close()


def test_rally_points_are_stored_and_echoed(rig):
    veh, link, gs = rig
    sent = [item(gs, i, gf.RALLY_POINT, LAT0 + 1e-4 * i, LON0, z=30.0 + i, mtype=RALLY,
                 frame=m2.MAV_FRAME_GLOBAL_RELATIVE_ALT) for i in range(3)]
    assert final_ack(upload(link, gs, sent, RALLY)).type == m2.MAV_MISSION_ACCEPTED
    back = download(link, gs, RALLY)
    assert all(same(a, b) for a, b in zip(sent, back, strict=True)) and len(back) == 3
    pts = link.rally_points
    assert [(p.lat_deg, p.lon_deg, p.alt_m, p.relative) for p in pts] == [
        pytest.approx((LAT0 + 1e-4 * i, LON0, 30.0 + i, True), abs=1e-7) for i in range(3)]
    assert download(link, gs, FENCE) == []


def test_clear_all_clears_the_type_it_names(rig):
    veh, link, gs = rig
    upload(link, gs, qgc_fence(gs))
    upload(link, gs, [item(gs, 0, gf.RALLY_POINT, LAT0, LON0, mtype=RALLY)], RALLY)
    got = exchange(link, gs, gs.mav.mission_clear_all_encode(1, 1, RALLY))
    assert (final_ack(got).type, final_ack(got).mission_type) == (m2.MAV_MISSION_ACCEPTED, RALLY)
    assert link.rally_points == () and len(link.geofence.polygons) == 1
    exchange(link, gs, gs.mav.mission_clear_all_encode(1, 1, m2.MAV_MISSION_TYPE_ALL))
    assert link.geofence.empty and download(link, gs, FENCE) == []
    # An upload of 0 items clears too, as for a mission.
    upload(link, gs, qgc_fence(gs))
    got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, 0, FENCE))
    assert final_ack(got).type == m2.MAV_MISSION_ACCEPTED
    assert link.geofence.empty


@pytest.mark.parametrize(
    "case, result, text",
    [
        ("two vertices", m2.MAV_MISSION_ERROR, "too few vertices"),
        ("polygon cut short", m2.MAV_MISSION_ERROR, "has 3 of its 4 vertices"),
        ("another count inside", m2.MAV_MISSION_ERROR, "breaks the polygon of 4 vertices"),
        ("circle radius 0", m2.MAV_MISSION_INVALID_PARAM1, "radius 0 m is not > 0"),
        ("two return points", m2.MAV_MISSION_ERROR, "second return point"),
    ],
)
def test_a_fence_px4_would_refuse_is_refused_whole_and_the_old_one_kept(rig, case, result, text):
    veh, link, gs = rig
    assert final_ack(upload(link, gs, qgc_fence(gs))).type == m2.MAV_MISSION_ACCEPTED
    kept = link.geofence
    v = [(LAT0, LON0), (LAT0 + D, LON0), (LAT0, LON0 + D), (LAT0 + D, LON0 + D)]
    bad = {
        "two vertices": [item(gs, i, gf.VERTEX_EXCLUSION, *v[i], p1=2) for i in range(2)],
        "polygon cut short": [item(gs, i, gf.VERTEX_INCLUSION, *v[i], p1=4) for i in range(3)],
        "another count inside": [item(gs, i, gf.VERTEX_INCLUSION, *v[i], p1=3 if i == 2 else 4)
                                 for i in range(4)],
        "circle radius 0": [item(gs, 0, gf.CIRCLE_INCLUSION, LAT0, LON0, p1=0.0)],
        "two return points": [item(gs, i, gf.RETURN_POINT, LAT0, LON0) for i in range(2)],
    }[case]
    got = upload(link, gs, bad)
    ack = final_ack(got)
    assert (ack.type, ack.mission_type) == (result, FENCE)
    assert any(text in t and t.startswith("Geofence rejected") for t in texts(got)), texts(got)
    assert link.geofence == kept and len(download(link, gs, FENCE)) == 6


def test_items_of_another_kind_frame_or_place_end_the_upload_at_that_item(rig):
    veh, link, gs = rig
    for bad, result in (
        (item(gs, 1, m2.MAV_CMD_NAV_WAYPOINT, LAT0, LON0), m2.MAV_MISSION_UNSUPPORTED),
        (item(gs, 1, gf.CIRCLE_INCLUSION, LAT0, LON0, p1=5.0, frame=m2.MAV_FRAME_LOCAL_NED),
         m2.MAV_MISSION_UNSUPPORTED_FRAME),
        (item(gs, 1, gf.CIRCLE_INCLUSION, 91.0, LON0, p1=5.0), m2.MAV_MISSION_INVALID_PARAM5_X),
    ):
        its = [item(gs, 0, gf.CIRCLE_INCLUSION, LAT0, LON0, p1=50.0), bad]
        got = upload(link, gs, its)
        assert [(a.type, a.mission_type) for a in of_type(got, "MISSION_ACK")] == [(result, FENCE)]
        assert [r.seq for r in of_type(got, "MISSION_REQUEST_INT")] == [0, 1]  # ended at item 1
    rally = [item(gs, 0, m2.MAV_CMD_NAV_WAYPOINT, LAT0, LON0, mtype=RALLY)]
    assert final_ack(upload(link, gs, rally, RALLY)).type == m2.MAV_MISSION_UNSUPPORTED
    assert link.geofence.empty and link.rally_points == ()


def test_more_items_than_px4_keeps_get_no_space(rig):
    veh, link, gs = rig
    for mtype, n in ((FENCE, gf.FENCE_ITEMS_MAX + 1), (RALLY, gf.RALLY_ITEMS_MAX + 1)):
        got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, n, mtype))
        assert (final_ack(got).type, final_ack(got).mission_type) == (m2.MAV_MISSION_NO_SPACE, mtype)


def test_autopilot_version_advertises_fence_and_rally(rig):
    veh, link, gs = rig
    msg = gs.mav.command_long_encode(1, 1, m2.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    cap = of_type(exchange(link, gs, msg), "AUTOPILOT_VERSION")[0].capabilities
    assert cap & m2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE and cap & m2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY


# Geometry (PX4's Geofence::checkPolygons) ----------------------------------------------------------------


def wire(seq, command, lat, lon, p1=NAN):
    x, y = round(lat * 1e7), round(lon * 1e7)
    return WireItem(seq, m2.MAV_FRAME_GLOBAL, command, 0, 1, p1, NAN, NAN, NAN, x, y, 0.0, FENCE)


def test_inside_is_inclusion_and_not_exclusion_as_px4():
    sq = [(LAT0 - D, LON0 - D), (LAT0 - D, LON0 + D), (LAT0 + D, LON0 + D), (LAT0 + D, LON0 - D)]
    items = [wire(i, gf.VERTEX_INCLUSION, la, lo, 4) for i, (la, lo) in enumerate(sq)]
    items.append(wire(4, gf.CIRCLE_EXCLUSION, LAT0 + 0.5 * D, LON0, 20.0))
    fence = gf.fence_from_items(items)
    assert fence.inside(LAT0, LON0)
    assert not fence.inside(LAT0 + 1.5 * D, LON0) and not fence.inside(LAT0, LON0 - 1.01 * D)
    # The exclusion circle: 20 m radius; 1e-4° of latitude is 2πR/360·1e-4 = 11.12 m (R = 6371 km).
    per_1e4 = 2 * math.pi * gf.EARTH_RADIUS_M / 360 * 1e-4
    assert gf.distance_m(LAT0, LON0, LAT0 + 1e-4, LON0) == pytest.approx(per_1e4, rel=1e-9)
    assert not fence.inside(LAT0 + 0.5 * D + 1.7e-4, LON0)  # 18.9 m from the centre
    assert fence.inside(LAT0 + 0.5 * D + 1.9e-4, LON0)  # 21.1 m
    # Without inclusion areas only the exclusions count; an empty fence contains everything.
    assert gf.fence_from_items(items[4:]).inside(LAT0 + 1.5 * D, LON0)
    assert gf.Geofence().inside(0.0, 0.0)
    # Two inclusion areas: inside means inside both (PX4 v1.15's isInsidePolygonOrCircle ANDs every
    # area), so two disjoint circles contain no point, and two overlapping ones only their overlap.
    two = gf.fence_from_items([wire(0, gf.CIRCLE_INCLUSION, LAT0, LON0, 10.0),
                               wire(1, gf.CIRCLE_INCLUSION, LAT0 + D, LON0, 10.0)])
    assert not any(two.inside(LAT0 + k * D, LON0) for k in (0.0, 0.5, 1.0))
    lap = gf.fence_from_items([wire(0, gf.CIRCLE_INCLUSION, LAT0, LON0, 80.0),
                               wire(1, gf.CIRCLE_INCLUSION, LAT0 + D, LON0, 80.0)])  # 111.2 m apart
    assert lap.inside(LAT0 + 0.5 * D, LON0) and not lap.inside(LAT0, LON0) and not lap.inside(LAT0 + D, LON0)


def test_a_concave_polygon_by_ray_casting():
    # An L-shape: the notch (upper right) is outside.
    pts = [(0, 0), (0, 2), (1, 2), (1, 1), (2, 1), (2, 0)]
    fence = gf.fence_from_items([wire(i, gf.VERTEX_INCLUSION, LAT0 + la * D, LON0 + lo * D, 6)
                                 for i, (la, lo) in enumerate(pts)])
    grid = {(la, lo): fence.inside(LAT0 + la * D, LON0 + lo * D) for la in (0.5, 1.5) for lo in (0.5, 1.5)}
    assert grid == {(0.5, 0.5): True, (0.5, 1.5): True, (1.5, 0.5): True, (1.5, 1.5): False}
    assert np.isclose(fence.polygons[0].vertices[3][0], LAT0 + D, atol=1e-7)


# MAVSDK ------------------------------------------------------------------------------------------------


def _past_start_up(loop):
    """Wait until the simulator is past its start-up before a MAVSDK transfer. MAVSDK connects on the
    first HEARTBEAT, so its upload reached the link at simulated 1.012 s, the tick of the estimator's
    first update, where numba loads its kernels from the cache (0.1 s) or compiles them when their
    source changed since (16 s cold); the simulator thread, which answers the link, is silent
    meanwhile, and MAVSDK gives an upload up after 5 MISSION_COUNTs 0.5 s apart (its TIMEOUT, seen
    once under load). prearm_ok comes at that tick's end."""
    loop.wait(lambda: loop.sim.autopilot.status.prearm_ok, 10.0, "the estimator's first update")


def test_mavsdk_uploads_downloads_and_clears_a_geofence():
    mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python 4.x (pip install mavsdk) not installed")
    from mavsdk.plugins.geofence import Circle, FenceType, Geofence, GeofenceData, Point, Polygon

    from mavsitl.engine.simulator import Simulator
    from mavsitl.link import gcs

    port = free_udp_port()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("api", "127.0.0.1", port),)))
    loop = SimThread(sim, 1.0).start()
    client = None
    try:
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        client = mavsdk.Mavsdk(cfg)
        client.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = client.first_autopilot(15.0)
        assert system is not None, "no autopilot discovered within 15 s"
        _past_start_up(loop)
        fence = Geofence(system)
        home = sim.home
        square = [Point(latitude_deg=home.lat_deg + a * D, longitude_deg=home.lon_deg + b * D)
                  for a, b in ((-1, -1), (-1, 1), (1, 1), (1, -1))]
        centre = Point(latitude_deg=home.lat_deg, longitude_deg=home.lon_deg)
        data = GeofenceData(polygons=[Polygon(points=square, fence_type=FenceType.INCLUSION)],
                            circles=[Circle(point=centre, radius=5.0, fence_type=FenceType.EXCLUSION)])
        fence.upload_geofence(data)  # raises unless MISSION_ACK ACCEPTED
        g = link.geofence
        assert len(g.polygons) == 1 and g.polygons[0].inclusion
        corners = [(p.latitude_deg, p.longitude_deg) for p in square]
        assert np.allclose(g.polygons[0].vertices, corners, atol=1e-7, rtol=0)
        assert len(g.circles) == 1 and not g.circles[0].inclusion
        assert g.circles[0].radius_m == pytest.approx(5.0)
        assert g.inside(home.lat_deg + 0.5 * D, home.lon_deg) and not g.inside(home.lat_deg, home.lon_deg)
        back = fence.download_geofence()
        assert np.allclose([(p.latitude_deg, p.longitude_deg) for p in back.polygons[0].points], corners,
                           atol=1e-7, rtol=0)
        assert back.circles[0].radius == pytest.approx(5.0)
        fence.clear_geofence()
        assert link.geofence.empty
    finally:
        try:
            loop.close()
        finally:
            if client is not None:
                client.destroy()
            link.close()
            sim.close()


def test_mavsdk_grpc_uploads_and_downloads_a_geofence(tmp_path):
    """The same through mavsdk_server (mavsdk-grpc)."""
    from test_mavsdk import GrpcClient

    from mavsitl.engine.simulator import Simulator
    from mavsitl.link import gcs

    port = free_udp_port()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("api", "127.0.0.1", port),)))
    loop = SimThread(sim, 1.0).start()
    client = None
    try:
        client = GrpcClient(port, tmp_path / "mavsdk_server.log")
        _past_start_up(loop)
        from mavsdk_grpc.geofence import Circle, FenceType, GeofenceData, Point, Polygon

        home = sim.home
        corners_ne = ((-1, -1), (-1, 1), (1, 1), (1, -1))
        square = [Point(home.lat_deg + a * D, home.lon_deg + b * D) for a, b in corners_ne]
        data = GeofenceData([Polygon(square, FenceType.INCLUSION)],
                            [Circle(Point(home.lat_deg, home.lon_deg), 5.0, FenceType.EXCLUSION)])
        client.run(client.drone.geofence.upload_geofence(data))  # raises unless ACCEPTED
        g = link.geofence
        corners = [(p.latitude_deg, p.longitude_deg) for p in square]
        assert np.allclose(g.polygons[0].vertices, corners, atol=1e-7, rtol=0) and g.polygons[0].inclusion
        assert g.circles[0].radius_m == pytest.approx(5.0) and not g.circles[0].inclusion
        back = client.run(client.drone.geofence.download_geofence())
        assert np.allclose([(p.latitude_deg, p.longitude_deg) for p in back.polygons[0].points], corners,
                           atol=1e-7, rtol=0)
        client.run(client.drone.geofence.clear_geofence())
        assert link.geofence.empty
    finally:
        try:
            if client is not None:
                client.close()
        finally:
            try:
                loop.close()
            finally:
                link.close()
                sim.close()


# SYS_STATUS's MAV_SYS_STATUS_GEOFENCE (a mavsitl extension) as MAVProxy's fence module reads it ---------


def test_mavproxy_fence_module_reads_the_geofence_bit_extension():
    """PX4 never sets MAV_SYS_STATUS_GEOFENCE; MAVProxy's fence module then says "fence breach" at the
    first SYS_STATUS (its state starts healthy). mavsitl sets the bit (an extension) so MAVProxy is
    quiet without a fence and says "fence breach" / "fence OK" as an enforced fence's breach begins
    and ends. Driven through MAVProxy's own handle_sys_status."""
    import dataclasses
    import types

    from MAVProxy.modules.mavproxy_fence import FenceModule
    from test_gcs_helpers import FakeVehicle

    from mavsitl.link.gcs import to_mavlink_sys_status

    mav = m2.MAVLink(None, 1, 1)
    said: list[str] = []
    mod = types.SimpleNamespace(present=False, enabled=False, healthy=True, say=said.append,
                                console=types.SimpleNamespace(set_status=lambda *a, **k: None))
    snap = FakeVehicle().snap

    def feed(breached):
        FenceModule.handle_sys_status(mod, to_mavlink_sys_status(
            mav, dataclasses.replace(snap, geofence_breached=breached), None))

    feed(None)  # nothing enforced
    assert said == []
    # What PX4 sends (no geofence bit at all): MAVProxy's alarm.
    px4_said: list[str] = []
    px4 = types.SimpleNamespace(present=False, enabled=False, healthy=True, say=px4_said.append,
                                console=mod.console)
    bare = to_mavlink_sys_status(mav, snap, None)
    for field in ("present", "enabled", "health"):
        name = f"onboard_control_sensors_{field}"
        setattr(bare, name, getattr(bare, name) & ~m2.MAV_SYS_STATUS_GEOFENCE)
    FenceModule.handle_sys_status(px4, bare)
    assert px4_said == ["fence breach"]
    for breached in (False, True, True, False):
        feed(breached)
    assert said == ["fence present", "fence enabled", "fence breach", "fence OK"]
