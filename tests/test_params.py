"""The parameter protocol (list, read, set, errors) and the parameter file."""

from __future__ import annotations

import math
import re
import struct

import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import FakeVehicle, GroundStation, exchange, make_link, of_type, texts

from mavsitl.autopilot.params import AutopilotParams, ParameterStore
from mavsitl.config import ConfigError
from mavsitl.link.params import ParamServer, decode_value, encode_value

REAL32, INT32 = m2.MAV_PARAM_TYPE_REAL32, m2.MAV_PARAM_TYPE_INT32


@pytest.fixture
def rig(tmp_path):
    gs = GroundStation()
    veh = FakeVehicle()
    link = make_link(veh, gs, params_file=str(tmp_path / "vehicle.params"))
    try:
        yield veh, link, gs, tmp_path / "vehicle.params"
    finally:
        link.close()
        gs.close()


def values(msgs, name=None):
    return [m for m in of_type(msgs, "PARAM_VALUE") if name is None or m.param_id == name]


def test_bytewise_encoding_of_int32_and_real32():
    f, t = encode_value(7)
    assert t == INT32 and struct.pack("<f", f) == struct.pack("<i", 7)  # the int's bits in the float
    assert decode_value(f, INT32) == 7
    assert encode_value(2.5) == (2.5, REAL32) and decode_value(2.5, REAL32) == 2.5
    assert decode_value(encode_value(-123456)[0], INT32) == -123456


def test_list_is_complete_with_consistent_count_and_indices(rig):
    veh, link, gs, _ = rig
    msgs = exchange(link, gs, gs.mav.param_request_list_encode(1, 1), rounds=8)
    pv = values(msgs)
    names = veh.params.names()
    served = [n for n in names if len(n) <= 16]
    assert len(pv) == len(served) == link.params.count
    assert [m.param_index for m in pv] == list(range(len(served)))
    assert {m.param_count for m in pv} == {len(served)}
    assert [m.param_id for m in pv] == served
    for m in pv:
        want = veh.params.get(m.param_id)
        assert m.param_type == (INT32 if isinstance(want, int) else REAL32)
        assert decode_value(m.param_value, m.param_type) == pytest.approx(want, rel=1e-7)
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)


def test_read_by_name_and_by_index_and_unknown_ones(rig):
    veh, link, gs, _ = rig
    m = values(exchange(link, gs, gs.mav.param_request_read_encode(1, 1, b"MPC_XY_CRUISE", -1)))
    assert len(m) == 1 and m[0].param_value == pytest.approx(5.0) and m[0].param_count == link.params.count
    idx = m[0].param_index
    m = values(exchange(link, gs, gs.mav.param_request_read_encode(1, 1, b"", idx)))
    assert m[0].param_id == "MPC_XY_CRUISE"
    for req in (
        gs.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1),
        gs.mav.param_request_read_encode(1, 1, b"", 10_000),
    ):
        msgs = exchange(link, gs, req)
        assert not values(msgs)
        err = of_type(msgs, "PARAM_ERROR")
        assert len(err) == 1 and err[0].error == m2.MAV_PARAM_ERROR_DOES_NOT_EXIST


def test_set_float_and_int_echo_and_persist(rig):
    veh, link, gs, path = rig
    echo = values(exchange(link, gs, gs.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 12.5, REAL32)))
    assert len(echo) == 1 and echo[0].param_value == 12.5 and echo[0].param_type == REAL32
    assert veh.params.get("MIS_TAKEOFF_ALT") == 12.5
    f, _ = encode_value(0)
    echo = values(exchange(link, gs, gs.mav.param_set_encode(1, 1, b"COM_ARM_WO_GPS", f, INT32)))
    assert echo[0].param_type == INT32 and decode_value(echo[0].param_value, INT32) == 0
    assert veh.params.get("COM_ARM_WO_GPS") == 0
    # The file holds exactly the two changed values, in QGC's .params format.
    lines = [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    assert lines == ["1\t1\tMIS_TAKEOFF_ALT\t12.5\t9", "1\t1\tCOM_ARM_WO_GPS\t0\t6"]
    # A new vehicle loads them.
    store = ParameterStore(AutopilotParams())
    server = ParamServer([store], mav=m2.MAVLink(None), file=path)
    assert server.load() == 2
    assert store.get("MIS_TAKEOFF_ALT") == 12.5 and store.get("COM_ARM_WO_GPS") == 0


@pytest.mark.parametrize(
    "name, value, ptype, why",
    [
        (b"MIS_TAKEOFF_ALT", 5.0, INT32, "wrong type INT32, expected REAL32"),
        (b"COM_ARM_WO_GPS", 1.0, REAL32, "wrong type REAL32, expected INT32"),
        (b"MIS_TAKEOFF_ALT", math.nan, REAL32, "not a number"),
        (b"MIS_TAKEOFF_ALT", 5000.0, REAL32, "out of range"),
        (b"MPC_XY_CRUISE", -1.0, REAL32, "out of range"),
    ],
)
def test_bad_sets_echo_the_unchanged_value_with_an_error(rig, name, value, ptype, why):
    veh, link, gs, path = rig
    before = veh.params.get(name.decode())
    msgs = exchange(link, gs, gs.mav.param_set_encode(1, 1, name, value, ptype))
    echo = values(msgs)
    assert len(echo) == 1
    assert (
        decode_value(echo[0].param_value, echo[0].param_type) == before
        and veh.params.get(name.decode()) == before
    )
    assert of_type(msgs, "PARAM_ERROR")[0].error == m2.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
    assert any(why in t for t in texts(msgs)), texts(msgs)
    assert not path.exists()


def test_unknown_name_and_wrong_target(rig):
    veh, link, gs, path = rig
    msgs = exchange(link, gs, gs.mav.param_set_encode(1, 1, b"NOT_A_PARAM", 1.0, REAL32))
    assert not values(msgs) and of_type(msgs, "PARAM_ERROR")[0].error == m2.MAV_PARAM_ERROR_DOES_NOT_EXIST
    assert texts(msgs) == ["Parameter NOT_A_PARAM does not exist"]
    msgs = exchange(link, gs, gs.mav.param_set_encode(9, 1, b"MIS_TAKEOFF_ALT", 7.0, REAL32))
    assert not values(msgs) and veh.params.get("MIS_TAKEOFF_ALT") == 2.5  # for system 9: not ours
    # The vehicle keeps streaming after all of this.
    assert of_type(exchange(link, gs, t_us=5_000_000), "HEARTBEAT")


@pytest.mark.parametrize(
    "line, why",
    [
        ("1\t1\tMIS_TAKEOFF_ALT\t2.0", "expected 5 fields"),
        ("1\t1\tNO_SUCH\t2.0\t9", "unknown parameter 'NO_SUCH'"),
        ("1\t1\tMIS_TAKEOFF_ALT\t2.0\t6", "type 6 (INT32), expected 9 (REAL32)"),
        ("1\t1\tMIS_TAKEOFF_ALT\tabc\t9", "expected REAL32 value, got 'abc'"),
        ("1\t1\tMIS_TAKEOFF_ALT\t-3\t9", "out of range"),
    ],
)
def test_a_bad_parameter_file_names_the_line(tmp_path, line, why):
    path = tmp_path / "bad.params"
    path.write_text("# header\n\n" + line + "\n")
    server = ParamServer([ParameterStore(AutopilotParams())], mav=m2.MAVLink(None), file=path)
    with pytest.raises(ConfigError, match=f"bad.params:3: .*{re.escape(why)}"):
        server.load()


def test_a_missing_parameter_file_is_created_on_the_first_set(tmp_path):
    store = ParameterStore(AutopilotParams())
    server = ParamServer([store], mav=m2.MAVLink(None), file=tmp_path / "new.params")
    assert server.load() == 0
    server.set("RTL_RETURN_ALT", 30.0)
    assert "RTL_RETURN_ALT\t30.0\t9" in (tmp_path / "new.params").read_text()


def test_a_parameter_file_moves_the_battery_thresholds_as_one_change(tmp_path):
    """QGroundControl saves by name, so BAT_CRIT_THR comes before BAT_EMERGEN_THR and BAT_LOW_THR; a
    valid set whose lines one at a time would cross (critical 0.10 before emergency moves to 0.07 and
    low to 0.12) loads whole; one whose result is out of order is refused naming the file."""
    path = tmp_path / "bat.params"
    path.write_text("1\t1\tBAT_CRIT_THR\t0.1\t9\n1\t1\tBAT_EMERGEN_THR\t0.07\t9\n1\t1\tBAT_LOW_THR\t0.12\t9\n")
    store = ParameterStore(AutopilotParams())
    assert ParamServer([store], mav=m2.MAVLink(None), file=path).load() == 3
    got = (store.get("BAT_LOW_THR"), store.get("BAT_CRIT_THR"), store.get("BAT_EMERGEN_THR"))
    assert got == pytest.approx((0.12, 0.10, 0.07))
    path.write_text("1\t1\tBAT_CRIT_THR\t0.05\t9\n1\t1\tBAT_EMERGEN_THR\t0.07\t9\n")
    with pytest.raises(ConfigError, match=r"bat\.params: .*BAT_CRIT_THR must be above BAT_EMERGEN_THR"):
        ParamServer([ParameterStore(AutopilotParams())], mav=m2.MAVLink(None), file=path).load()
