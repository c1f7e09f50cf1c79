"""The mission protocol, vehicle side: upload, download, clear, set-current, errors, timeouts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import FakeVehicle, GroundStation, exchange, make_link, of_type, texts

from mavsitl.link import mission_server
from mavsitl.link.gcs import Endpoint, GcsLink, GcsOptions

NAN = math.nan
LAT0, LON0 = 47.397742, 8.545594


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def items(gs, n=4, frame=m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=m2.MAV_CMD_NAV_WAYPOINT):
    return [
        gs.mav.mission_item_int_encode(
            1,
            1,
            i,
            frame,
            command,
            int(i == 0),
            1,
            0.5,
            1.0,
            0.0,
            NAN,
            round((LAT0 + 1e-4 * i) * 1e7),
            round(LON0 * 1e7),
            10.0 + i,
        )
        for i in range(n)
    ]


def upload(link, gs, its, count=None):
    """A well-behaved uploader; returns everything the vehicle sent."""
    got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, len(its) if count is None else count, 0))
    allm = list(got)
    for _ in range(len(its) + 2):
        reqs = of_type(got, "MISSION_REQUEST_INT")
        if not reqs:
            break
        got = exchange(link, gs, its[reqs[-1].seq])
        allm.extend(got)
    return allm


FIELDS = (
    "seq",
    "frame",
    "command",
    "current",
    "autocontinue",
    "param1",
    "param2",
    "param3",
    "param4",
    "x",
    "y",
    "z",
    "mission_type",
)


def same(a, b) -> bool:
    return all(
        (isinstance(getattr(a, f), float) and math.isnan(getattr(a, f)) and math.isnan(getattr(b, f)))
        or getattr(a, f) == getattr(b, f)
        for f in FIELDS
    )


def test_upload_then_download_returns_the_items_identically(rig):
    veh, link, gs = rig
    its = items(gs)
    got = upload(link, gs, its)
    assert [m.seq for m in of_type(got, "MISSION_REQUEST_INT")] == [0, 1, 2, 3]
    acks = of_type(got, "MISSION_ACK")
    assert len(acks) == 1 and acks[0].type == m2.MAV_MISSION_ACCEPTED
    assert (acks[0].target_system, acks[0].target_component) == (255, 190)
    loaded = veh.calls[-1][1]
    assert [(it.seq, it.command, it.x, it.z) for it in loaded] == [
        (i, 16, its[i].x, 10.0 + i) for i in range(4)
    ]
    # Download one at a time (MAVSDK, QGC).
    cnt = of_type(exchange(link, gs, gs.mav.mission_request_list_encode(1, 1, 0)), "MISSION_COUNT")
    assert cnt[0].count == 4
    down = []
    for i in range(4):
        down += of_type(exchange(link, gs, gs.mav.mission_request_int_encode(1, 1, i, 0)), "MISSION_ITEM_INT")
    assert len(down) == 4 and all(same(a, b) for a, b in zip(down, its, strict=True))


def test_burst_download_out_of_order_and_the_float_form(rig):
    veh, link, gs = rig
    its = items(gs)
    upload(link, gs, its)
    for i in (3, 1, 0, 2):  # MAVProxy asks for everything at once
        gs.send(gs.mav.mission_request_int_encode(1, 1, i, 0))
    down = sorted(of_type(exchange(link, gs), "MISSION_ITEM_INT"), key=lambda m: m.seq)
    assert [m.seq for m in down] == [0, 1, 2, 3] and all(same(a, b) for a, b in zip(down, its, strict=True))
    f = of_type(exchange(link, gs, gs.mav.mission_request_encode(1, 1, 2, 0)), "MISSION_ITEM")
    # MISSION_ITEM carries degrees as float32: 47.4° is resolved to 3.8e-6° (its ulp).
    assert f[0].x == pytest.approx(LAT0 + 2e-4, abs=4e-6) and f[0].z == 12.0
    bad = of_type(exchange(link, gs, gs.mav.mission_request_int_encode(1, 1, 4, 0)), "MISSION_ACK")
    assert bad[0].type == m2.MAV_MISSION_INVALID_SEQUENCE


def test_duplicates_are_ignored_and_a_resent_count_re_requests(rig):
    veh, link, gs = rig
    its = items(gs)
    got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, 4, 0))
    got += exchange(link, gs, gs.mav.mission_count_encode(1, 1, 4, 0))  # our first request "got lost"
    assert [m.seq for m in of_type(got, "MISSION_REQUEST_INT")] == [0, 0]
    got = exchange(link, gs, its[0])
    got += exchange(link, gs, its[0])  # a duplicate: no second request (MAVSDK counts those as retries)
    assert [m.seq for m in of_type(got, "MISSION_REQUEST_INT")] == [1]
    for i in (1, 2, 3):
        got = exchange(link, gs, its[i])
    assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_ACCEPTED
    # The uploader missed our ACK and re-sends the last item: the same ACK again, nothing reloaded.
    n = len(veh.calls)
    again = of_type(exchange(link, gs, its[3]), "MISSION_ACK")
    assert again[0].type == m2.MAV_MISSION_ACCEPTED and len(veh.calls) == n


def test_out_of_sequence_unsupported_frame_and_command_are_refused_with_the_right_result(rig):
    veh, link, gs = rig
    its = items(gs)
    exchange(link, gs, gs.mav.mission_count_encode(1, 1, 4, 0))
    exchange(link, gs, its[0])
    got = exchange(link, gs, its[2])
    assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_INVALID_SEQUENCE
    assert any("item 2 received, expected 1" in t for t in texts(got))
    # A frame no mission can use.
    bad = items(gs, 2, frame=m2.MAV_FRAME_BODY_FRD)
    got = upload(link, gs, bad)
    assert of_type(got, "MISSION_ACK")[-1].type == m2.MAV_MISSION_UNSUPPORTED_FRAME
    # A command the autopilot cannot fly: the item index and the problem in the STATUSTEXT.
    bad = items(gs, 3)
    bad[1] = gs.mav.mission_item_int_encode(1, 1, 1, 6, 31000, 0, 1, 0, 0, 0, 0, 0, 0, 0.0)
    got = upload(link, gs, bad)
    assert of_type(got, "MISSION_ACK")[-1].type == m2.MAV_MISSION_UNSUPPORTED
    assert any("mission item 1: unsupported command" in t for t in texts(got)), texts(got)
    # A latitude out of range.
    bad = items(gs, 2)
    bad[1] = gs.mav.mission_item_int_encode(1, 1, 1, 6, 16, 0, 1, 0, 0, 0, NAN, int(95e7), 0, 10.0)
    got = upload(link, gs, bad)
    assert of_type(got, "MISSION_ACK")[-1].type == m2.MAV_MISSION_INVALID_PARAM5_X
    assert not any(c[0] == "load_mission" for c in veh.calls)  # nothing reached the autopilot


def test_zero_items_clears_and_ten_thousand_do_not_fit(rig):
    veh, link, gs = rig
    upload(link, gs, items(gs))
    got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, 0, 0))
    assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_ACCEPTED and veh.calls[-1] == (
        "load_mission",
        [],
    )
    assert (
        of_type(exchange(link, gs, gs.mav.mission_request_list_encode(1, 1, 0)), "MISSION_COUNT")[0].count
        == 0
    )
    got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, 10_000, 0))
    assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_NO_SPACE and not of_type(
        got, "MISSION_REQUEST_INT"
    )
    assert any("10000 items, at most 2000" in t for t in texts(got))


def test_clear_all_and_set_current(rig):
    veh, link, gs = rig
    upload(link, gs, items(gs))
    got = exchange(link, gs, gs.mav.mission_clear_all_encode(1, 1, 0))
    assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_ACCEPTED and veh.calls[-1] == (
        "load_mission",
        [],
    )
    veh.snap = veh.snap.__class__(
        **{
            **{f: getattr(veh.snap, f) for f in veh.snap.__dataclass_fields__},
            "mission_current": 2,
            "mission_count": 4,
        }
    )
    got = exchange(link, gs, gs.mav.mission_set_current_encode(1, 1, 2))
    assert veh.calls[-1] == ("set_mission_current", 2)
    assert [m.seq for m in of_type(got, "MISSION_CURRENT")] == [2]  # MAVSDK waits for this
    veh.answers["set_mission_current"] = (False, "item 9 does not exist")
    got = exchange(link, gs, gs.mav.mission_set_current_encode(1, 1, 9))
    assert any("item 9 does not exist" in t for t in texts(got))
    assert [m.seq for m in of_type(got, "MISSION_CURRENT")] == [2]


def test_fence_and_rally_start_empty_and_an_upload_of_all_types_is_unsupported(rig):
    """Fence and rally transfers are tested in test_gcs_geofence.py; MISSION_TYPE_ALL names no list to
    upload into (PX4 answers it with an error too)."""
    veh, link, gs = rig
    for mtype in (m2.MAV_MISSION_TYPE_FENCE, m2.MAV_MISSION_TYPE_RALLY):
        got = exchange(link, gs, gs.mav.mission_request_list_encode(1, 1, mtype))
        assert [(m.count, m.mission_type) for m in of_type(got, "MISSION_COUNT")] == [(0, mtype)]
    got = exchange(link, gs, gs.mav.mission_count_encode(1, 1, 3, m2.MAV_MISSION_TYPE_ALL))
    assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_UNSUPPORTED
    assert not of_type(got, "MISSION_REQUEST_INT")


def test_a_second_uploader_is_refused_while_the_first_is_busy(rig):
    veh, link, gs = rig
    other = GroundStation(sysid=254, compid=1)
    other.vehicle_addr = gs.vehicle_addr
    try:
        exchange(link, gs, gs.mav.mission_count_encode(1, 1, 4, 0))
        other.send(other.mav.mission_count_encode(1, 1, 2, 0))
        exchange(link, gs)
        got = other.drain()
        assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_DENIED
    finally:
        other.close()


def test_a_stalled_upload_is_re_requested_then_cancelled():
    gs = GroundStation()
    clock = Clock()
    veh = FakeVehicle()
    opts = GcsOptions(endpoints=(Endpoint("gcs", "127.0.0.1", gs.port, "127.0.0.1", 0),))
    link = GcsLink(veh, opts, wall_clock=clock).open()
    gs.vehicle_addr = link.local_addresses["gcs"]
    try:
        its = items(gs)
        exchange(link, gs, gs.mav.mission_count_encode(1, 1, 4, 0))
        exchange(link, gs, its[0])
        reqs = []
        for _ in range(mission_server.MAX_RETRIES):
            clock.t += mission_server.RETRY_S * 0.9
            assert not of_type(exchange(link, gs), "MISSION_REQUEST_INT")  # not before RETRY_S
            clock.t += mission_server.RETRY_S * 0.2
            reqs += of_type(exchange(link, gs), "MISSION_REQUEST_INT")
        assert [m.seq for m in reqs] == [1] * mission_server.MAX_RETRIES
        clock.t += mission_server.RETRY_S * 1.1
        got = exchange(link, gs)
        assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_OPERATION_CANCELLED
        assert any("timed out waiting for item 1 of 4" in t for t in texts(got))
        # A fresh upload works afterwards.
        assert of_type(upload(link, gs, its), "MISSION_ACK")[-1].type == m2.MAV_MISSION_ACCEPTED
    finally:
        link.close()
        gs.close()


def test_a_float_mission_item_is_stored_in_the_int_form(rig):
    veh, link, gs = rig
    exchange(link, gs, gs.mav.mission_count_encode(1, 1, 1, 0))
    got = exchange(link, gs, gs.mav.mission_item_encode(1, 1, 0, 3, 16, 1, 1, 0, 1, 0, NAN, LAT0, LON0, 12.0))
    assert of_type(got, "MISSION_ACK")[0].type == m2.MAV_MISSION_ACCEPTED
    it = veh.calls[-1][1][0]
    f32 = [float(np.float32(v)) for v in (LAT0, LON0)]  # what the float32 fields carried
    assert (it.x, it.y, it.z) == (round(f32[0] * 1e7), round(f32[1] * 1e7), 12.0)


class ValidatingVehicle(FakeVehicle):
    """A vehicle with its own validate_mission: its MissionError's result is the answer."""

    def __init__(self, error) -> None:
        super().__init__()
        self.error = error

    def validate_mission(self, items):
        self.calls.append(("validate_mission", list(items)))
        raise self.error


def test_the_vehicles_validate_mission_result_is_the_ack():
    from mavsitl.mission import MissionError

    gs = GroundStation()
    # A problem text the text mapping would read as PARAM1: the result carried by the error wins.
    veh = ValidatingVehicle(MissionError(2, "param1 is fine, the yaw is not", m2.MAV_MISSION_INVALID_PARAM4))
    link = make_link(veh, gs)
    try:
        got = upload(link, gs, items(gs))
        assert of_type(got, "MISSION_ACK")[-1].type == m2.MAV_MISSION_INVALID_PARAM4
        assert [c[0] for c in veh.calls] == ["validate_mission"]  # load_mission not called
        assert any("mission item 2: param1 is fine, the yaw is not" in t for t in texts(got)), texts(got)
    finally:
        link.close()
        gs.close()


def test_a_vehicle_only_check_of_the_autopilot_answers_with_its_result():
    """The built-in autopilot: a NAV_TAKEOFF to 0 m above home passes the item rules but not the
    vehicle's check (INVALID_PARAM7, the altitude), with one STATUSTEXT; a valid mission is loaded."""
    from mavsitl.autopilot.autopilot import Autopilot
    from mavsitl.physics.airframe import load_airframe

    gs = GroundStation()
    ap = Autopilot(load_airframe("iris"))
    link = make_link(ap, gs)
    try:

        def takeoff(alt_m):
            its = items(gs, 2)
            its[0] = gs.mav.mission_item_int_encode(1, 1, 0, 6, 22, 1, 1, 0, 0, 0, NAN, 0, 0, alt_m)
            return its

        got = upload(link, gs, takeoff(0.0))
        assert of_type(got, "MISSION_ACK")[-1].type == m2.MAV_MISSION_INVALID_PARAM7
        rejected = [t for t in texts(got) if "Mission rejected" in t]
        assert rejected == ["Mission rejected: mission item 0: NAV_TAKEOFF: altitude 0.0 m is not above home"]
        assert ap.mission == []
        got = upload(link, gs, takeoff(5.0))
        assert of_type(got, "MISSION_ACK")[-1].type == m2.MAV_MISSION_ACCEPTED
        assert [it.command for it in ap.mission] == [m2.MAV_CMD_NAV_TAKEOFF, m2.MAV_CMD_NAV_WAYPOINT]
    finally:
        link.close()
        gs.close()
