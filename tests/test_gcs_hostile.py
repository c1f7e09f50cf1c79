"""Issue #15 item 3: message ids and intervals the wire cannot carry are refused, every command handler
survives hostile parameters, and bad input logs one line per kind, never a traceback per datagram.

What is checked is what arrives over a loopback socket at a pymavlink ground station (pymavlink decodes
and CRC-checks every reply, so a reply that packed wrongly would not arrive). The expected results
follow MAVLink's MAV_RESULT meanings (DENIED: "invalid parameters") and PX4's handlers
(src/modules/mavlink/mavlink_receiver.cpp: ``set_message_interval``, ``get_message_interval``,
``handle_request_message_command``), where PX4 itself converts NaN and out-of-range ids undefined.
"""

from __future__ import annotations

import contextlib
import logging
import math

import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import exchange, of_type

from mavsitl.link import gcs
from mavsitl.link.hil import BadInputLog

NAN, INF = math.nan, math.inf
F32_MAX = 3.4e38
ATT = m2.MAVLINK_MSG_ID_ATTITUDE  # streamed by default at 10 Hz on the "gcs" link: 100000 µs


def cmd_long(gs, command, *p):
    p = list(p) + [0.0] * (7 - len(p))
    return gs.mav.command_long_encode(1, 1, command, 0, *p)


def answer(link, gs, msg):
    """(the ACKs, the MESSAGE_INTERVALs) the vehicle answered ``msg`` with."""
    got = exchange(link, gs, msg)
    return of_type(got, "COMMAND_ACK"), of_type(got, "MESSAGE_INTERVAL")


def handler_errors(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if "error handling" in r.getMessage() or r.exc_info]


# The three reports ---------------------------------------------------------------------------


@pytest.mark.parametrize("mid", [70000, -1, 65536, NAN, INF, -INF, F32_MAX])
def test_get_message_interval_of_an_id_message_interval_cannot_carry_is_denied(rig, caplog, mid):
    veh, link, gs = rig
    acks, intervals = answer(link, gs, cmd_long(gs, m2.MAV_CMD_GET_MESSAGE_INTERVAL, mid))
    assert [(a.command, a.result) for a in acks] == [(m2.MAV_CMD_GET_MESSAGE_INTERVAL, m2.MAV_RESULT_DENIED)]
    assert intervals == []
    assert handler_errors(caplog) == []


@pytest.mark.parametrize("mid", [1e9, -1, 16777216, NAN, INF])
def test_request_message_of_a_non_id_is_denied(rig, caplog, mid):
    veh, link, gs = rig
    acks, _ = answer(link, gs, cmd_long(gs, m2.MAV_CMD_REQUEST_MESSAGE, mid))
    assert [a.result for a in acks] == [m2.MAV_RESULT_DENIED]
    assert handler_errors(caplog) == []


def test_request_message_of_message_interval_checks_its_param2_as_the_id(rig, caplog):
    veh, link, gs = rig
    mi = m2.MAVLINK_MSG_ID_MESSAGE_INTERVAL
    acks, intervals = answer(link, gs, cmd_long(gs, m2.MAV_CMD_REQUEST_MESSAGE, mi, 1e9))
    assert [a.result for a in acks] == [m2.MAV_RESULT_DENIED] and intervals == []
    acks, intervals = answer(link, gs, cmd_long(gs, m2.MAV_CMD_REQUEST_MESSAGE, mi, ATT))
    assert [a.result for a in acks] == [m2.MAV_RESULT_ACCEPTED]
    assert [(i.message_id, i.interval_us) for i in intervals] == [(ATT, 100_000)]
    assert handler_errors(caplog) == []


def test_an_interval_beyond_int32_is_denied_and_changes_nothing(rig, caplog):
    veh, link, gs = rig
    for interval in (1e12, 2**31, INF, NAN, -1.5):
        acks, _ = answer(link, gs, cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, interval))
        assert [a.result for a in acks] == [m2.MAV_RESULT_DENIED], interval
    acks, intervals = answer(link, gs, cmd_long(gs, m2.MAV_CMD_GET_MESSAGE_INTERVAL, ATT))
    assert [a.result for a in acks] == [m2.MAV_RESULT_ACCEPTED]
    assert [(i.message_id, i.interval_us) for i in intervals] == [(ATT, 100_000)]  # still the default
    # The longest interval a float32 param2 can say within int32 (2^31 - 128: 2^31 - 1 rounds up to
    # 2^31 in float32) is accepted and reported exactly.
    acks, _ = answer(link, gs, cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, 2**31 - 128))
    assert [a.result for a in acks] == [m2.MAV_RESULT_ACCEPTED]
    _, intervals = answer(link, gs, cmd_long(gs, m2.MAV_CMD_GET_MESSAGE_INTERVAL, ATT))
    assert [i.interval_us for i in intervals] == [2**31 - 128]
    assert handler_errors(caplog) == []


def test_get_message_interval_values_as_message_interval_defines_them(rig):
    """MESSAGE_INTERVAL.interval_us: -1 the stream is off, 0 not available, > 0 the interval; the id is
    rounded to the nearest integer as PX4's roundf(param1)."""
    veh, link, gs = rig
    answer(link, gs, cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, -1))
    _, off = answer(link, gs, cmd_long(gs, m2.MAV_CMD_GET_MESSAGE_INTERVAL, ATT + 0.4))
    _, none = answer(
        link, gs, cmd_long(gs, m2.MAV_CMD_GET_MESSAGE_INTERVAL, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    )
    _, top = answer(link, gs, cmd_long(gs, m2.MAV_CMD_GET_MESSAGE_INTERVAL, 65535))
    assert [(i.message_id, i.interval_us) for i in off + none + top] == [
        (ATT, -1),
        (m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0),
        (65535, 0),
    ]


# Every handler, every parameter, hostile values ------------------------------------------------------

HOSTILE_FLOATS = (NAN, INF, -INF, F32_MAX, -F32_MAX, 1e12, -1.0, 70000.0, 2.0**31, -(2.0**31))
HOSTILE_INTS = (2**31 - 1, -(2**31), 0, 0x7FFFFFFF, -1, 1)


@pytest.mark.parametrize("command", sorted(gcs.GcsLink._commands), ids=lambda c: m2.enums["MAV_CMD"][c].name)
def test_every_command_handler_answers_every_hostile_parameter_with_one_ack(rig, caplog, command):
    """Each of the link's command handlers, each of the 7 params of COMMAND_LONG and of COMMAND_INT
    (x, y as int32) set to NaN, ±inf, ±FLT_MAX, 1e12, -1, 70000 and ±2^31: exactly one COMMAND_ACK per
    command, of this command, with a MAV_RESULT, and no handler error."""
    veh, link, gs = rig
    sent = []
    for k in range(7):
        for v in HOSTILE_FLOATS:
            p = [0.0] * 7
            p[k] = v
            sent.append(gs.mav.command_long_encode(1, 1, command, 0, *p))
    for frame in (m2.MAV_FRAME_GLOBAL, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_FRAME_MISSION, 255):
        for x in HOSTILE_INTS:
            for z in (NAN, INF, F32_MAX, 0.0):
                sent.append(
                    gs.mav.command_int_encode(1, 1, frame, command, 0, 0, NAN, NAN, NAN, NAN, x, x, z)
                )
    acks = []
    for i in range(0, len(sent), 50):  # below the 200 datagrams the link reads per service
        for m in sent[i : i + 50]:
            gs.send(m)
        acks += of_type(exchange(link, gs, rounds=4), "COMMAND_ACK")
    assert len(acks) == len(sent)
    assert {a.command for a in acks} == {command}
    assert {a.result for a in acks} <= {
        m2.MAV_RESULT_ACCEPTED,
        m2.MAV_RESULT_DENIED,
        m2.MAV_RESULT_UNSUPPORTED,
        m2.MAV_RESULT_FAILED,
    }
    assert handler_errors(caplog) == []


def test_hostile_offboard_and_manual_messages_are_survived(rig, caplog):
    veh, link, gs = rig
    mav = gs.mav
    sent = 0
    for v in HOSTILE_FLOATS:
        for mask in (0, 0xFFFF, 0b110111111000):
            for frame in (1, 7, 8, 9, 12, 99):
                gs.send(
                    mav.set_position_target_local_ned_encode(
                        0, 1, 1, frame, mask, v, v, v, v, v, v, v, v, v, v, v
                    )
                )
                sent += 1
            for frame in (0, 3, 5, 6, 99):
                gs.send(
                    mav.set_position_target_global_int_encode(
                        0, 1, 1, frame, mask, 2**31 - 1, -(2**31), v, v, v, v, v, v, v, v, v
                    )
                )
                sent += 1
            gs.send(mav.set_attitude_target_encode(0, 1, 1, mask & 0xFF, [v, v, v, v], v, v, v, v))
            sent += 1
        exchange(link, gs, rounds=2)
    for x in (32767, -32768, 0):
        gs.send(mav.manual_control_encode(1, x, x, x, x, 0xFFFF))
    exchange(link, gs)
    assert link.received >= sent
    assert handler_errors(caplog) == []


# One line per kind -------------------------------------------------------------------------------------


def test_a_repeated_bad_request_logs_one_line_per_kind_and_no_traceback(rig, caplog):
    veh, link, gs = rig
    caplog.set_level(logging.WARNING, logger="mavsitl.gcs")
    for _ in range(2):  # two rounds of 25, read by the link in two services
        for _ in range(25):
            gs.send(cmd_long(gs, m2.MAV_CMD_GET_MESSAGE_INTERVAL, 70000))
            gs.send(cmd_long(gs, m2.MAV_CMD_REQUEST_MESSAGE, 1e9))
            gs.send(cmd_long(gs, m2.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, 1e12))
        acks = of_type(exchange(link, gs, rounds=4), "COMMAND_ACK")
        assert len(acks) == 75 and {a.result for a in acks} == {m2.MAV_RESULT_DENIED}
    lines = [r.getMessage() for r in caplog.records if r.name == "mavsitl.gcs"]
    assert len(lines) == 3, lines  # one per kind, within the 10 s window
    assert sorted(ln.split(" refused")[0] for ln in lines) == [
        "GCS: GET_MESSAGE_INTERVAL",
        "GCS: REQUEST_MESSAGE",
        "GCS: SET_MESSAGE_INTERVAL",
    ]
    assert not any(r.exc_info for r in caplog.records)
    assert link.bad_input.total == 150


@contextlib.contextmanager
def _kept_lines(name: str):
    """The messages logged to logger ``name`` while inside (not propagated to the root's handlers)."""
    logger = logging.getLogger(name)
    records: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    h = Keep()
    logger.addHandler(h)
    logger.propagate = False
    try:
        yield logger, records
    finally:
        logger.removeHandler(h)


def test_bad_input_log_counts_what_it_did_not_show():
    clock = [0.0]
    with _kept_lines("mavsitl.test.badinput") as (logger, records):
        bl = BadInputLog(logger, interval_s=10.0, clock=lambda: clock[0])
        for t in range(0, 25):  # one note a second for 25 s
            clock[0] = float(t)
            bl.note("a", "bad a")
        bl.note("b", "bad b")
    # Shown at t = 0, 10, 20 s; the 9 notes between two shown ones are counted in the next line.
    assert records == [
        "bad a",
        "bad a (9 more like it in the last 10 s not shown)",
        "bad a (9 more like it in the last 10 s not shown)",
        "bad b",
    ]
    assert bl.total == 26


def test_a_full_bad_input_table_takes_no_new_kinds_and_keeps_its_limits():
    """Kinds can come from a peer: past MAX_KINDS the new ones share one rate-limited kind, and the
    old kinds keep their limits (clearing the table would lift them all at once)."""
    with _kept_lines("mavsitl.test.badinput.full") as (logger, records):
        bl = BadInputLog(logger, interval_s=10.0, clock=lambda: 0.0)
        for k in range(BadInputLog.MAX_KINDS + 500):
            bl.note(f"kind {k}", f"bad {k}")
        bl.note("kind 0", "bad 0 again")
    assert len(records) == BadInputLog.MAX_KINDS + 1  # each old kind once, the 500 new ones once
    assert "bad 0 again" not in records


class _SentFrames:
    """A transport stand-in that keeps what the backend sends (decoded by pymavlink)."""

    def __init__(self):
        self.mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.acks = []

    def send(self, data: bytes) -> bool:
        for m in self.mav.parse_buffer(data) or ():
            if m.get_type() == "COMMAND_ACK":
                self.acks.append(m.result)
        return True


@pytest.mark.parametrize("p1, p2, result, interval_us", [
    (115, NAN, m2.MAV_RESULT_DENIED, None),
    (115, INF, m2.MAV_RESULT_DENIED, None),
    (115, -INF, m2.MAV_RESULT_DENIED, None),
    (NAN, 5000, m2.MAV_RESULT_DENIED, None),
    (115, F32_MAX, m2.MAV_RESULT_ACCEPTED, 3_600_000_000),  # capped at an hour
    (115, 0.5, m2.MAV_RESULT_ACCEPTED, 1),                 # as often as possible, not off
    (115.2, 5000, m2.MAV_RESULT_ACCEPTED, 5000),           # param1 rounded, as PX4 does
    (115, -1, m2.MAV_RESULT_ACCEPTED, 0),                  # off
])
def test_a_hil_set_message_interval_never_stops_the_simulator(p1, p2, result, interval_us):
    """Issue #15 item 1: SET_MESSAGE_INTERVAL over HIL with NaN or infinite params exited the
    simulator with a ValueError; it is refused (DENIED), and hostile finite values are bounded."""
    from mavsitl.geodesy import Home
    from mavsitl.link.hil_backend import HilBackend, HilOptions

    be = HilBackend(HilOptions(hil_uri="udpout:127.0.0.1:9"), n_motors=4, home=Home())
    before = be._truth_interval_us
    tr = _SentFrames()
    msg = m2.MAVLink_command_long_message(1, 51, m2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, p1, p2, 0, 0, 0, 0, 0)
    be._command(msg, tr)
    assert tr.acks == [result]
    assert be._truth_interval_us == (before if interval_us is None else interval_us)
