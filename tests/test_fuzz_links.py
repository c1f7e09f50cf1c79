"""Issue #15 item 9: fuzzing in the suite.

Two parts:

- Property-based tests (hypothesis) of the MAVLink parsing of the GCS link and the HIL link, and of the
  command, mission and parameter handlers, each against a second implementation or a protocol rule:
  the HIL link's fast decoder against pymavlink's decoder, a split TCP stream against the whole one,
  every command answered by exactly one COMMAND_ACK of it, an accepted mission item downloaded back
  field for field, a PARAM_SET answered with the value the registry then holds.
- A bounded, seeded fuzz run of each link (10,000 frames per link over loopback UDP: random bytes,
  corrupted valid frames, and valid frames of every common-dialect message with hostile fields), after
  which the simulator must still run and answer, with no traceback and no NaN in its telemetry. The
  figures are printed (``pytest -s``) and recorded as JUnit properties (``record_property``).
"""

from __future__ import annotations

import collections
import math
import random
import socket
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import FakeVehicle, GroundStation, SimThread

from mavsitl.engine.hil_server import HilOptions, build_server
from mavsitl.engine.simulator import Simulator
from mavsitl.geodesy import Home
from mavsitl.link import gcs, hil
from mavsitl.link.hil_backend import HilBackend
from mavsitl.link.params import decode_value
from mavsitl.mission import MissionError, validate_mission

NAN, INF = math.nan, math.inf
PEER = ("127.0.0.1", 40000)
FRAMES_PER_LINK = 10_000
SEED = 20261218

f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
HANDLED = sorted(gcs.GcsLink._commands)
# Derandomized (the same examples every run, as CI needs) and no example database in the checkout.
PROPS = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def same(a, b) -> bool:
    """Equality with NaN == NaN, element-wise for sequences."""
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def handler_errors(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.exc_info or "error handling" in r.getMessage()]


# ---------------------------------------------------------------------------------------------------
# The GCS link without a socket: datagrams in, decoded replies out.


class FakeSocket:
    def __init__(self) -> None:
        self.inbox: collections.deque = collections.deque()
        self.sent: list[tuple[bytes, tuple]] = []

    def recvfrom(self, _n: int):
        if not self.inbox:
            raise BlockingIOError
        return self.inbox.popleft(), PEER

    def sendto(self, buf: bytes, addr) -> int:
        self.sent.append((buf, addr))
        return len(buf)

    def getsockname(self):
        return ("127.0.0.1", 1)

    def close(self) -> None:
        pass


class Wire:
    """A GcsLink on a FakeSocket and a pymavlink ground station (255/190) that decodes the replies."""

    def __init__(self) -> None:
        self.veh = FakeVehicle()
        opts = gcs.GcsOptions(endpoints=(gcs.Endpoint("gcs", "127.0.0.1", 9, "127.0.0.1", 0),))
        self.link = gcs.GcsLink(self.veh, opts)
        self.sock = FakeSocket()
        self.link._links[0].sock = self.sock
        self.mav = m2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = m2.MAVLink(None)
        self.rx.robust_parsing = True
        self.t_us = 0

    def send(self, *msgs_or_bytes) -> list:
        """Deliver, service once, and return the replies addressed to the ground station."""
        for m in msgs_or_bytes:
            self.sock.inbox.append(m if isinstance(m, bytes | bytearray) else m.pack(self.mav))
        self.sock.sent.clear()
        self.t_us += 1000
        self.link.service(self.t_us)
        out = []
        for buf, addr in self.sock.sent:
            if addr == PEER:
                out += [m for m in self.rx.parse_buffer(buf) or [] if m.get_type() != "BAD_DATA"]
        return out


def of(msgs, name):
    return [m for m in msgs if m.get_type() == name]


@PROPS
@given(st.lists(st.binary(min_size=0, max_size=300), min_size=1, max_size=8))
def test_gcs_link_parses_any_datagrams_without_an_error(datagrams):
    w = Wire()
    w.send(*datagrams)
    w.send(w.mav.heartbeat_encode(6, 8, 0, 0, 0))  # and still reads a frame after them
    ln = w.link._links[0]
    assert ln.received >= 1  # the HEARTBEAT at least (garbage can hold frames too)
    assert w.link.bad_input.total == 0


@PROPS
@given(
    command=st.one_of(st.sampled_from(HANDLED), st.integers(0, 65535)),
    params=st.lists(f32, min_size=7, max_size=7),
    as_int=st.booleans(),
    frame=st.integers(0, 255),
    xy=st.tuples(st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1)),
)
def test_every_command_gets_exactly_one_ack_of_it(command, params, as_int, frame, xy):
    w = Wire()
    if as_int:
        msg = w.mav.command_int_encode(1, 1, frame, command, 0, 0, *params[:4], xy[0], xy[1], params[6])
    else:
        msg = w.mav.command_long_encode(1, 1, command, 0, *params)
    got = w.send(msg)
    acks = of(got, "COMMAND_ACK")
    assert [(a.command, a.target_system, a.target_component) for a in acks] == [(command, 255, 190)]
    result = acks[0].result
    assert result in (m2.MAV_RESULT_ACCEPTED, m2.MAV_RESULT_DENIED, m2.MAV_RESULT_UNSUPPORTED)
    if command not in HANDLED:
        assert result == m2.MAV_RESULT_UNSUPPORTED
    intervals = of(got, "MESSAGE_INTERVAL")
    if command == m2.MAV_CMD_GET_MESSAGE_INTERVAL:
        # A MESSAGE_INTERVAL exactly when ACCEPTED, for the id PX4 would round param1 to.
        assert len(intervals) == (result == m2.MAV_RESULT_ACCEPTED)
        if intervals:
            assert intervals[0].message_id == round(params[0])
    # A handler that raised is noted under its message type; refusals under the command's name.
    assert not [k for k in w.link.bad_input._last if k.startswith(("COMMAND_LONG:", "COMMAND_INT:"))]


MISSION_FRAMES = st.sampled_from([0, 2, 3, 5, 6, 1, 10, 11, 255])
MISSION_COMMANDS = st.sampled_from([16, 17, 19, 20, 21, 22, 177, 178, 31000, 0, 65535])


@PROPS
@given(
    as_int=st.booleans(),
    frame=MISSION_FRAMES,
    command=MISSION_COMMANDS,
    params=st.lists(f32, min_size=4, max_size=4),
    xy_int=st.tuples(st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1)),
    xy_float=st.tuples(f32, f32),
    z=f32,
    current=st.integers(0, 255),
    autocontinue=st.integers(0, 255),
)
def test_a_mission_item_is_refused_by_its_field_or_accepted_and_downloaded_unchanged(
    as_int, frame, command, params, xy_int, xy_float, z, current, autocontinue
):
    w = Wire()
    w.send(w.mav.mission_count_encode(1, 1, 1, 0))
    if as_int:
        item = w.mav.mission_item_int_encode(
            1, 1, 0, frame, command, current, autocontinue, *params, *xy_int, z
        )
    else:
        item = w.mav.mission_item_encode(
            1, 1, 0, frame, command, current, autocontinue, *params, *xy_float, z
        )
    item_wire = m2.MAVLink(None).decode(bytearray(item.pack(w.mav)))  # the float32 values as sent
    acks = of(w.send(item), "MISSION_ACK")
    assert len(acks) == 1
    result = acks[0].type
    assert result in m2.enums["MAV_MISSION_RESULT"]
    n = of(w.send(w.mav.mission_request_list_encode(1, 1, 0)), "MISSION_COUNT")[0].count
    if result != m2.MAV_MISSION_ACCEPTED:
        assert n == 0  # nothing stored
        return
    assert n == 1
    back = of(w.send(w.mav.mission_request_int_encode(1, 1, 0, 0)), "MISSION_ITEM_INT")
    legacy = of(w.send(w.mav.mission_request_encode(1, 1, 0, 0)), "MISSION_ITEM")
    assert len(back) == 1 and len(legacy) == 1  # both download forms carry it
    b = back[0]
    sent = item_wire
    assert (b.frame, b.command, b.autocontinue) == (sent.frame, sent.command, sent.autocontinue)
    assert same(
        [b.param1, b.param2, b.param3, b.param4, b.z],
        [sent.param1, sent.param2, sent.param3, sent.param4, sent.z],
    )
    if as_int:
        assert (b.x, b.y) == (sent.x, sent.y)
    # The same item, judged by the mission rules directly: the link and the rules agree.
    try:
        validate_mission([gcs.wire_to_mission_item(gcs.WireItem.from_msg(sent))])
    except MissionError as exc:  # pragma: no cover - a disagreement is the failure
        pytest.fail(f"the link accepted an item the rules refuse: {exc}")


@PROPS
@given(
    name=st.one_of(st.sampled_from(FakeVehicle().params.names()), st.text(max_size=16)),
    value=f32,
    ptype=st.integers(0, 12),
)
def test_param_set_answers_with_the_value_the_registry_then_holds(name, value, ptype):
    w = Wire()
    names = w.link.params.names()
    before = {n: w.link.params.get(n) for n in names}
    got = w.send(w.mav.param_set_encode(1, 1, name.encode("utf-8")[:16], value, ptype))
    key = name.encode("utf-8")[:16].decode("utf-8", "ignore").rstrip("\0")
    values, errors = of(got, "PARAM_VALUE"), of(got, "PARAM_ERROR")
    if key not in names:
        assert values == [] and len(errors) == 1 and errors[0].error == m2.MAV_PARAM_ERROR_DOES_NOT_EXIST
        return
    assert len(values) == 1 and len(errors) <= 1
    v = values[0]
    held = w.link.params.get(key)
    assert (v.param_id, v.param_count) == (key, len(names))
    echo = decode_value(v.param_value, v.param_type)
    # REAL32 travels as float32: the echo is the held value rounded to it; INT32 bit for bit.
    assert same(echo, float(np.float32(held)) if isinstance(held, float) else held)
    if isinstance(held, float):
        assert math.isfinite(held)
    if errors:  # refused: nothing changed
        assert errors[0].error == m2.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
        assert same(held, before[key])
    for other in names:
        if other != key:
            assert same(w.link.params.get(other), before[other])


@PROPS
@given(index=st.integers(-32768, 32767), name=st.binary(max_size=16))
def test_param_request_read_answers_once(index, name):
    w = Wire()
    got = w.send(w.mav.param_request_read_encode(1, 1, name, index))
    assert len(of(got, "PARAM_VALUE")) + len(of(got, "PARAM_ERROR")) == 1


# ---------------------------------------------------------------------------------------------------
# The HIL link's decoder and the backend's input.

ACT = m2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS


def normal(m) -> tuple:
    """What a decoded message says, comparable between the fast frame and a pymavlink message."""
    names = m2.mavlink_map[m.get_msgId()].fieldnames
    vals = tuple(tuple(v) if isinstance(v, list | tuple) else v for v in (getattr(m, n) for n in names))
    return (m.get_msgId(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq(), vals)


def segment_strategy():
    mav1 = st.booleans()

    @st.composite
    def act(draw):
        v1 = draw(mav1)
        mav = m2.MAVLink(None, srcSystem=draw(st.integers(1, 255)), srcComponent=draw(st.integers(0, 255)))
        mav.seq = draw(st.integers(0, 255))
        if v1:
            mav.WIRE_PROTOCOL_VERSION = "1.0"
        msg = m2.MAVLink_hil_actuator_controls_message(
            draw(st.integers(0, 2**64 - 1)),
            draw(st.lists(f32, min_size=16, max_size=16)),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 2**64 - 1)),
        )
        return bytes(msg.pack(mav, force_mavlink1=v1))

    @st.composite
    def other(draw):
        mav = m2.MAVLink(None, srcSystem=draw(st.integers(1, 255)), srcComponent=1)
        p = draw(st.lists(f32, min_size=7, max_size=7))
        return bytes(m2.MAVLink_command_long_message(1, 51, draw(st.integers(0, 65535)), 0, *p).pack(mav))

    @st.composite
    def corrupt(draw):
        b = bytearray(draw(st.one_of(act(), other())))
        i = draw(st.integers(0, len(b) - 1))
        b[i] ^= draw(st.integers(1, 255))
        return bytes(b[: draw(st.integers(1, len(b)))])

    return st.one_of(act(), other(), corrupt(), st.binary(max_size=40))


@PROPS
@given(st.lists(segment_strategy(), min_size=1, max_size=10), st.booleans())
def test_hil_fast_decoder_agrees_with_pymavlink_on_any_input(segments, datagram):
    data = b"".join(segments)
    slow = hil.MavlinkStream(hil.new_mavlink(1, 51))
    fast = hil.MavlinkStream(hil.new_mavlink(1, 51))
    a = [normal(m) for m in slow.feed(data, datagram=datagram)]
    b = [normal(m) for m in fast.feed_fast(data, datagram=datagram)]
    assert same(a, b)
    assert slow.counters == fast.counters


@PROPS
@given(st.lists(segment_strategy(), min_size=1, max_size=10), st.lists(st.integers(0, 4000), max_size=6))
def test_hil_tcp_stream_split_anywhere_decodes_as_the_whole(segments, cuts):
    data = b"".join(segments)
    whole = [normal(m) for m in hil.MavlinkStream(hil.new_mavlink(1, 51)).feed_fast(data)]
    s = hil.MavlinkStream(hil.new_mavlink(1, 51))
    pieces, prev = [], 0
    for c in sorted({min(c, len(data)) for c in cuts}) + [len(data)]:
        pieces.append(data[prev:c])
        prev = c
    split = [normal(m) for p in pieces for m in s.feed_fast(p)]
    # A frame that a garbage prefix made look incomplete may be decided differently once more bytes
    # arrive; every genuine frame of the whole is found in the split stream, in order.
    it = iter(split)
    assert all(any(same(w, x) for x in it) for w in whole)


class FakeTransport:
    is_datagram = True
    connected = True
    generation = 0

    def __init__(self) -> None:
        self.out: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.out.append(bytes(data))


@PROPS
@given(st.lists(segment_strategy(), min_size=1, max_size=10))
def test_hil_backend_turns_any_input_into_motor_commands_in_0_1(segments):
    tr = FakeTransport()
    be = HilBackend(HilOptions(hil_uri="udpin:127.0.0.1:0"), n_motors=4, home=Home(), transport=tr)
    for seg in segments:
        be._process(seg, tr)
    for msg in list(be._pending):
        be._apply(msg)
    assert np.all(np.isfinite(be.u)) and np.all((be.u >= 0.0) & (be.u <= 1.0))
    assert be.counters.bad_input == 0
    rx = m2.MAVLink(None)
    acks = [m for b in tr.out for m in rx.parse_buffer(b) or [] if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == be.counters.commands_received
    assert be._truth_interval_us >= 0 and isinstance(be._truth_interval_us, int)


# ---------------------------------------------------------------------------------------------------
# The bounded fuzz runs.

_FLOATS = (NAN, INF, -INF, 3.4e38, -3.4e38, 0.0, -1.0, 1.0, 1e12, 70000.0, 2.0**31)
_INT_RANGE = {
    "int8_t": (-128, 127),
    "uint8_t": (0, 255),
    "int16_t": (-32768, 32767),
    "uint16_t": (0, 65535),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
    "uint8_t_mavlink_version": (0, 255),
}


def _hostile_value(rng: random.Random, ftype: str, name: str, hot_commands):
    if name in ("target_system", "target"):
        return 1 if rng.random() < 0.8 else rng.randrange(256)
    if name == "target_component":
        return rng.choice((0, 1, 1, rng.randrange(256)))
    if name == "command" and hot_commands and rng.random() < 0.7:
        return rng.choice(hot_commands)
    if ftype == "float":
        return rng.choice(_FLOATS) if rng.random() < 0.8 else rng.uniform(-1e4, 1e4)
    if ftype == "double":
        return rng.choice((*_FLOATS, 1e300, -1e300))
    if ftype == "char":
        return bytes(rng.randrange(256) for _ in range(rng.randrange(60)))
    lo, hi = _INT_RANGE[ftype]
    return rng.choice((lo, hi, 0, 1, max(lo, -1), rng.randint(lo, hi)))


def hostile_message(rng: random.Random, cls, hot_commands=()):
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths.get(name, 0)
        if n and ftype != "char":
            args.append([_hostile_value(rng, ftype, name, hot_commands) for _ in range(n)])
        else:
            v = _hostile_value(rng, ftype, name, hot_commands)
            args.append(v[:n] if ftype == "char" else v)
    return cls(*args)


def fuzz_frames(rng: random.Random, n: int, hot: list, hot_commands=()) -> list[bytes]:
    """n datagrams, a third each: random bytes; a valid frame corrupted (bits flipped, cut, a wrong
    length, a false signed flag, two frames spliced); a valid frame of hostile fields (every
    common-dialect message in turn, and every other one from ``hot``, the messages the link handles)."""
    mav = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    classes = sorted(m2.mavlink_map.values(), key=lambda c: c.id)
    out: list[bytes] = []
    k = 0

    def valid() -> bytes:
        nonlocal k
        cls = rng.choice(hot) if rng.random() < 0.5 else classes[k % len(classes)]
        k += 1
        mav.seq = rng.randrange(256)
        v1 = cls.id < 256 and rng.random() < 0.1  # MAVLink 1 carries 8-bit ids only
        return bytes(hostile_message(rng, cls, hot_commands).pack(mav, force_mavlink1=v1))

    for i in range(n):
        kind = i % 3
        if kind == 0:
            b = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            if rng.random() < 0.5:
                b = bytes((rng.choice((0xFD, 0xFE)),)) + b
            out.append(b)
        elif kind == 1:
            b = bytearray(valid())
            how = rng.randrange(6)
            if how == 0:
                for _ in range(rng.randint(1, 3)):
                    b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            elif how == 1:
                b = b[: rng.randrange(1, len(b))]
            elif how == 2 and len(b) > 2:
                b[1] = rng.randrange(256)
            elif how == 3 and b[0] == 0xFD:
                b[2] |= 0x01  # "signed", with no signature
            elif how == 4:
                c = valid()
                b = b[:-1] + c
            else:
                b += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20)))
            out.append(bytes(b))
        else:
            out.append(valid())
    return out


def finite_fields(m) -> bool:
    for name, ftype in zip(m.fieldnames, m.fieldtypes, strict=True):
        if ftype not in ("float", "double"):
            continue
        v = getattr(m, name)
        vals = v if isinstance(v, list | tuple) else [v]
        if not all(math.isfinite(x) for x in vals):
            return False
    return True


def report(record_property, link: str, figures: dict) -> None:
    print(f"\nfuzz {link}: " + ", ".join(f"{k} {v}" for k, v in figures.items()))
    for k, v in figures.items():
        record_property(f"fuzz_{link}_{k}", v)


GCS_HOT = [
    m2.MAVLink_command_long_message,
    m2.MAVLink_command_int_message,
    m2.MAVLink_set_mode_message,
    m2.MAVLink_mission_count_message,
    m2.MAVLink_mission_item_int_message,
    m2.MAVLink_mission_item_message,
    m2.MAVLink_mission_request_int_message,
    m2.MAVLink_mission_request_list_message,
    m2.MAVLink_mission_clear_all_message,
    m2.MAVLink_mission_set_current_message,
    m2.MAVLink_mission_ack_message,
    m2.MAVLink_param_set_message,
    m2.MAVLink_param_request_read_message,
    m2.MAVLink_param_request_list_message,
    m2.MAVLink_set_position_target_local_ned_message,
    m2.MAVLink_set_position_target_global_int_message,
    m2.MAVLink_set_attitude_target_message,
    m2.MAVLink_manual_control_message,
    m2.MAVLink_ping_message,
    m2.MAVLink_timesync_message,
]
TELEMETRY = {
    "HEARTBEAT",
    "SYS_STATUS",
    "EXTENDED_SYS_STATE",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "GLOBAL_POSITION_INT",
    "LOCAL_POSITION_NED",
    "GPS_RAW_INT",
    "VFR_HUD",
    "HOME_POSITION",
    "BATTERY_STATUS",
    "MISSION_CURRENT",
}


def _tracebacks(caplog, err: str) -> int:
    return err.count("Traceback") + sum(1 for r in caplog.records if r.exc_info)


def test_fuzz_the_gcs_link_of_the_running_simulator(capfd, caplog, record_property):
    rng = random.Random(SEED)
    frames = fuzz_frames(rng, FRAMES_PER_LINK, GCS_HOT, HANDLED)
    listener = GroundStation()  # the link's default remote: the telemetry arrives here
    probe = GroundStation()  # a well-behaved client, after the fuzz
    fuzzer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim = link = thread = None
    t0 = time.monotonic()
    try:
        fuzzer.bind(("127.0.0.1", 0))
        fuzzer.setblocking(False)
        sim = Simulator.from_options(airframe="pelican", seed=SEED % 1000, log_rate_hz=0)
        opts = gcs.GcsOptions(endpoints=(gcs.Endpoint("gcs", "127.0.0.1", listener.port, "127.0.0.1", 0),))
        link = gcs.attach(sim, opts)
        addr = link.local_addresses["gcs"]
        probe.vehicle_addr = addr
        thread = SimThread(sim, speed=1.0).start()
        telemetry = non_finite = 0
        # The first ticks import the sensor models' dependencies (seconds on a busy machine): the fuzz
        # starts once the vehicle streams, and its own time is what the figures say.
        thread.wait(lambda: listener.drain(), 30.0, "the first telemetry")
        t0 = time.monotonic()

        def drain_telemetry() -> None:
            nonlocal telemetry, non_finite
            for m in listener.drain():
                if m.get_type() in TELEMETRY:
                    telemetry += 1
                    non_finite += not finite_fields(m)
            listener.received.clear()
            while True:
                try:
                    fuzzer.recv(65536)  # replies to the fuzzer: read and dropped
                except BlockingIOError:
                    break

        for i in range(0, len(frames), 100):
            for f in frames[i : i + 100]:
                fuzzer.sendto(f, addr)
            time.sleep(0.02)  # the link reads 200 datagrams per tick; loopback keeps what it has not read
            drain_telemetry()
            thread.check()
        time.sleep(0.5)
        drain_telemetry()
        # Still answering: a clean client's request is answered, and the telemetry still flows.
        probe.send(probe.mav.command_long_encode(1, 1, m2.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
        deadline, acks, versions = time.monotonic() + 5.0, [], []
        while time.monotonic() < deadline and not (acks and versions):
            time.sleep(0.02)
            got = probe.drain()
            acks += [
                m for m in got if m.get_type() == "COMMAND_ACK" and m.command == m2.MAV_CMD_REQUEST_MESSAGE
            ]
            versions += [m for m in got if m.get_type() == "AUTOPILOT_VERSION"]
        t_hb = time.monotonic()
        heartbeats = 0
        while time.monotonic() < t_hb + 3.0 and not heartbeats:
            time.sleep(0.05)
            heartbeats += sum(1 for m in listener.drain() if m.get_type() == "HEARTBEAT")
        thread.check()
        crashes = 0
    except RuntimeError:
        crashes = 1
        raise
    finally:
        if thread is not None:
            try:
                thread.close()
            except RuntimeError:
                pass
        if link is not None:
            link.close()
        if sim is not None:
            sim.close()
        for s in (listener, probe):
            s.close()
        fuzzer.close()
    err = capfd.readouterr().err
    c = link.counters()["gcs"]
    figures = {
        "frames_sent": len(frames),
        "messages_decoded": c["received"],
        "undecodable_candidates": c["bad"],
        "crashes": crashes,
        "tracebacks": _tracebacks(caplog, err),
        "handler_errors": len(handler_errors(caplog)),
        "bad_input_lines": sum(1 for r in caplog.records if r.name == "mavsitl.gcs"),
        "telemetry_checked": telemetry,
        "telemetry_non_finite": non_finite,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    report(record_property, "gcs", figures)
    assert figures["crashes"] == 0 and figures["tracebacks"] == 0 and figures["handler_errors"] == 0
    assert [a.result for a in acks] == [m2.MAV_RESULT_ACCEPTED] and len(versions) == 1
    assert heartbeats >= 1
    assert telemetry > 20 and non_finite == 0
    assert c["received"] > FRAMES_PER_LINK / 3  # at least the valid third was read and handled


HIL_HOT = [
    m2.MAVLink_hil_actuator_controls_message,
    m2.MAVLink_command_long_message,
    m2.MAVLink_heartbeat_message,
]
HIL_TELEMETRY = {"HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION", "HEARTBEAT"}


def test_fuzz_the_hil_link_of_the_running_simulator(capfd, caplog, record_property):
    rng = random.Random(SEED + 1)
    frames = fuzz_frames(rng, FRAMES_PER_LINK, HIL_HOT, [m2.MAV_CMD_SET_MESSAGE_INTERVAL])
    fuzzer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx = m2.MAVLink(None)
    rx.robust_parsing = True
    srv = None
    counts = collections.Counter()
    non_finite = 0
    t0 = time.monotonic()

    def drain() -> list:
        nonlocal non_finite
        got = []
        while True:
            try:
                data = fuzzer.recv(65536)
            except BlockingIOError:
                return got
            for m in rx.parse_buffer(data) or []:
                t = m.get_type()
                counts[t] += 1
                if t in HIL_TELEMETRY and not finite_fields(m):
                    non_finite += 1
                got.append(m)

    try:
        fuzzer.bind(("127.0.0.1", 0))
        fuzzer.setblocking(False)
        o = HilOptions(
            hil_uri="udpin:127.0.0.1:0",
            speed=1.0,
            airframe="iris",
            utc_epoch_us=1_700_000_000_000_000,
            status_interval_s=0,
            lockstep_timeout_s=0.2,
        )
        srv = build_server(o)
        srv.start()
        addr = ("127.0.0.1", srv.transport.local_address[1])
        for i in range(0, len(frames), 100):
            for f in frames[i : i + 100]:
                fuzzer.sendto(f, addr)
            time.sleep(0.02)
            drain()
            assert srv.error is None, srv.error
        # Still answering: SET_MESSAGE_INTERVAL gets its ACK, and an autopilot that now answers each
        # HIL_SENSOR in lockstep (its own time_usec, flags = lockstep) gets the next 4 ms block each time.
        mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        fuzzer.sendto(
            mav.command_long_encode(1, 51, m2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 5000, 0, 0, 0, 0, 0).pack(
                mav
            ),
            addr,
        )
        deadline, acks, times, next_hb = time.monotonic() + 10.0, [], [], 0.0
        while time.monotonic() < deadline and not (acks and len(times) >= 250):
            if time.monotonic() >= next_hb:
                # PX4 sends HEARTBEAT at 1 Hz: over UDP that is what tells a simulator which gave the
                # peer up (a lockstep timeout during the fuzz) that it is back.
                fuzzer.sendto(mav.heartbeat_encode(2, 12, 0, 0, 0).pack(mav), addr)
                next_hb = time.monotonic() + 0.5
            for m in drain():
                if m.get_type() == "COMMAND_ACK" and m.command == m2.MAV_CMD_SET_MESSAGE_INTERVAL:
                    acks.append(m)
                elif m.get_type() == "HIL_SENSOR":
                    times.append(m.time_usec)
                    answer = mav.hil_actuator_controls_encode(m.time_usec, [0.0] * 16, 0, 1)
                    fuzzer.sendto(answer.pack(mav), addr)
            time.sleep(0.001)
        steps = np.diff(times[-200:])
        crashes = int(srv.error is not None)
    finally:
        if srv is not None:
            srv.stop()
        fuzzer.close()
    crashes = int(srv is not None and srv.error is not None)
    err = capfd.readouterr().err
    hc = srv.counters
    figures = {
        "frames_sent": len(frames),
        "messages_decoded": srv.snapshot()["link_frames"],
        "undecodable_candidates": srv.snapshot()["link_bad_crc"]
        + srv.snapshot()["link_truncated"]
        + srv.snapshot()["link_unknown"],
        "actuator_messages": hc.actuators_received,
        "commands": hc.commands_received,
        "crashes": crashes,
        "tracebacks": _tracebacks(caplog, err),
        "handler_errors": hc.bad_input,
        "non_finite_controls": srv.control_counters.non_finite,
        "telemetry_checked": sum(counts[t] for t in HIL_TELEMETRY),
        "telemetry_non_finite": non_finite,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    report(record_property, "hil", figures)
    assert figures["crashes"] == 0 and figures["tracebacks"] == 0 and figures["handler_errors"] == 0
    assert [a.result for a in acks][-1:] == [m2.MAV_RESULT_ACCEPTED]
    assert len(times) >= 250 and np.all(steps == 4000), np.unique(steps)  # lockstep, block after block
    assert figures["telemetry_checked"] > 500 and non_finite == 0
    assert hc.actuators_received > 100
