"""The HIL codec's fast paths against pymavlink, byte for byte and value for value.

Encoders: the reference is pymavlink's own sender, ``MAVLink(file).send(to_mavlink_*(...))``, which
packs with ``mav.seq`` and then advances it: every fast ``pack_*`` must write the same bytes (or raise
the same exception) for thousands of seeded random inputs, edge values included (NaN, ±inf, values
beyond float32, beyond each integer field's range, ±0, rounding ties, all-zero payloads that
MAVLink 2 truncates to one byte), with fast and pymavlink packs mixed on one sequence number.

Decoder: the reference is pymavlink's parser (``parse_buffer`` on clean streams) and, on streams with
garbage, corruption and arbitrary splits, the existing ``MavlinkStream.feed``: ``feed_fast`` must
return the same values (exact: float32 widened to float, compared bit for bit) and the same counters.
Tolerance everywhere: none (bytes equal, floats bit-equal).
"""

from __future__ import annotations

import dataclasses
import io
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2

from mavsitl.link import hil
from mavsitl.sensors.samples import BaroSample, GpsSample, ImuSample, MagSample

SYS, COMP = 1, 51

# Values an encoder meets at its edges: zeros of both signs, non-finite, beyond float32 (struct raises
# OverflowError), ties of the ×100 / ×1000 / ×1e7 roundings, each integer field's saturation points.
SPECIAL = [
    0.0, -0.0, float("nan"), float("inf"), float("-inf"), 1e39, -1e39, 3.4028234e38, 1e-45, -1e-45,
    0.005, 0.015, -0.025, 2.5, -2.5, 327.67, 327.675, -327.68, -327.685, 655.35, 655.355, 32.767,
    32.7675, -32.7685, 214.7483647, -214.7483648, 214.74836475, 2147483.647, 1e300, -1e300, 1e6,
]


def _values(rng: np.random.Generator, n: int) -> list[float]:
    """n floats: mostly ordinary magnitudes, some huge, some from SPECIAL."""
    out = []
    for _ in range(n):
        k = rng.integers(0, 10)
        if k < 5:
            out.append(float(rng.normal(0.0, 10.0)))
        elif k < 7:
            out.append(float(rng.normal(0.0, 1.0) * 10.0 ** rng.integers(-6, 12)))
        elif k < 9:
            out.append(SPECIAL[int(rng.integers(len(SPECIAL)))])
        else:
            out.append(0.0)
    return out


def _u64(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**64, dtype=np.uint64))


def _ordinary(rng: np.random.Generator, n: int, scale: float = 10.0) -> list[float]:
    return [float(x) for x in rng.normal(0.0, scale, n)]


class _Reference:
    """pymavlink's sender: MAVLink.send packs with mav.seq, writes, then advances seq mod 256."""

    def __init__(self) -> None:
        self.out = io.BytesIO()
        self.mav = m2.MAVLink(self.out, srcSystem=SYS, srcComponent=COMP)

    def send(self, msg) -> bytes:
        start = self.out.tell()
        self.mav.send(msg)
        return self.out.getvalue()[start:]


def _same(ref_call, fast_call):
    """Both raise the same exception type, or both return; returns (ref, fast)."""
    try:
        want = ref_call()
    except Exception as exc:  # noqa: BLE001 - any exception pymavlink raises must be raised again
        with pytest.raises(type(exc)):
            fast_call()
        return None, None
    return want, fast_call()


def _imu(rng, vals=None) -> ImuSample:
    v = _values(rng, 6) if vals is None else vals
    return ImuSample(4000, np.array(v[:3]), np.array(v[3:6]))


def _random_sensor_args(rng, special: bool):
    vals = _values if special else _ordinary
    imu = ImuSample(int(rng.integers(0, 2**63)), np.array(vals(rng, 3)), np.array(vals(rng, 3)))
    mag = MagSample(0, np.array(vals(rng, 3))) if rng.random() < 0.5 else None
    baro = BaroSample(0, *vals(rng, 3)) if rng.random() < 0.5 else None
    if not special and baro is not None:
        baro = BaroSample(0, 900.0 + baro.pressure_hPa, baro.temperature_degC, baro.pressure_alt_m)
    return (_u64(rng), imu, mag, baro)


def _random_gps(rng, special: bool) -> GpsSample:
    if special:
        v = _values(rng, 10)
        course = None if rng.random() < 0.1 else v[6]
        return GpsSample(
            0, v[0] * 1.0, v[1], v[2], np.array(v[3:6]), abs(v[6]) if rng.random() < 0.5 else v[6],
            course, v[7], v[8], int(rng.integers(0, 7)), int(rng.integers(0, 30)),
        )  # fmt: skip
    return GpsSample(
        0,
        float(rng.uniform(-90, 90)),
        float(rng.uniform(-180, 180)),
        float(rng.uniform(-400, 9000)),
        rng.normal(0.0, 20.0, 3),
        float(rng.uniform(0, 60)),
        float(rng.uniform(-720, 720)),
        float(rng.uniform(0, 50)),
        float(rng.uniform(0, 50)),
        int(rng.integers(0, 7)),
        int(rng.integers(0, 30)),
    )


def _random_truth(rng, special: bool) -> hil.TruthSample:
    if special:
        v = _values(rng, 17)
        return hil.TruthSample(
            _u64(rng), np.array(v[0:4]), np.array(v[4:7]), v[7], v[8], v[9],
            np.array(v[10:13]), np.array(v[13:16]), v[16],
        )  # fmt: skip
    q = rng.normal(size=4)
    return hil.TruthSample(
        int(rng.integers(0, 2**63)),
        q / np.linalg.norm(q),
        rng.normal(0.0, 2.0, 3),
        float(rng.uniform(-90, 90)),
        float(rng.uniform(-180, 180)),
        float(rng.uniform(-400, 9000)),
        rng.normal(0.0, 20.0, 3),
        rng.normal(0.0, 5.0, 3),  # |a| < 32.767 m/s²: no int16 mm/s² saturation
        float(rng.uniform(0, 60)),
    )


def _one_edge(rng, sample):
    """The sample with one float (a scalar field or an array element) replaced by a SPECIAL value:
    the fast path meets the edge in one field while the others are ordinary."""
    names = [
        f.name
        for f in dataclasses.fields(sample)
        if isinstance(getattr(sample, f.name), (float, np.ndarray)) and f.name != "t_us"
    ]
    name = names[int(rng.integers(len(names)))]
    value = SPECIAL[int(rng.integers(len(SPECIAL)))] * (-1.0 if rng.random() < 0.5 else 1.0)
    old = getattr(sample, name)
    if isinstance(old, np.ndarray):
        new = old.copy()
        new[int(rng.integers(len(new)))] = value
    else:
        new = value
    return dataclasses.replace(sample, **{name: new})


EDGE_MODES = ["ordinary", "one-edge", "all-edge"]


# ---------------------------------------------------------------------------------------------------
# Encoders


@pytest.mark.parametrize("mode", EDGE_MODES)
def test_pack_hil_sensor_is_pymavlinks_bytes(mode):
    rng = np.random.default_rng(1070 + EDGE_MODES.index(mode))
    ref, codec = _Reference(), hil.HilCodec(SYS, COMP)
    raised = 0
    for _ in range(3000):
        args = _random_sensor_args(rng, mode == "all-edge")
        if mode == "one-edge":
            k = int(rng.integers(1, 4))
            if args[k] is not None:
                args = (*args[:k], _one_edge(rng, args[k]), *args[k + 1 :])
        want, got = _same(
            lambda a=args: ref.send(hil.to_mavlink_hil_sensor(*a)), lambda a=args: codec.pack_hil_sensor(*a)
        )
        raised += want is None
        assert got == want, args
    assert codec.mav.seq == ref.mav.seq
    if mode == "ordinary":
        assert raised == 0 and codec.fast_fallbacks == 0
    else:
        assert 0 < raised < 2500  # the beyond-float32 values reach pymavlink's OverflowError
        assert codec.fast_fallbacks == raised  # and only those leave the fast path


def test_pack_hil_sensor_zero_payload_truncates_to_one_byte():
    ref, codec = _Reference(), hil.HilCodec(SYS, COMP)
    zero = ImuSample(0, np.zeros(3), np.zeros(3))
    # fields_updated is never 0, so the payload keeps its flags; IMU-only at t=0 still trims the id.
    want = ref.send(hil.to_mavlink_hil_sensor(0, zero))
    assert codec.pack_hil_sensor(0, zero) == want and want[1] < m2.MAVLink_hil_sensor_message.unpacker.size
    # An all-zero payload (possible for HIL_GPS) is cut to a single byte, as pymavlink does.
    gps = GpsSample(0, 0.0, 0.0, 0.0, np.zeros(3), 0.0, 0.0, 0.0, 0.0, 0, 0)
    want = ref.send(hil.to_mavlink_hil_gps(0, gps))
    assert want[1] == 1 and codec.pack_hil_gps(0, gps) == want


@pytest.mark.parametrize("mode", EDGE_MODES)
def test_pack_hil_gps_is_pymavlinks_bytes(mode):
    rng = np.random.default_rng(1130 + EDGE_MODES.index(mode))
    ref, codec = _Reference(), hil.HilCodec(SYS, COMP)
    raised = 0
    for _ in range(3000):
        t = _u64(rng)
        gps = _random_gps(rng, mode == "all-edge")
        if mode == "one-edge":
            gps = _one_edge(rng, gps)
        want, got = _same(
            lambda g=gps, t=t: ref.send(hil.to_mavlink_hil_gps(t, g)),
            lambda g=gps, t=t: codec.pack_hil_gps(t, g),
        )
        raised += want is None
        assert got == want, gps
    assert codec.mav.seq == ref.mav.seq
    if mode == "ordinary":
        assert raised == 0 and codec.fast_fallbacks == 0
    else:
        assert 0 < raised < 2500  # NaN/inf in an int32 field: pymavlink's round() raises
        assert codec.fast_fallbacks > 0  # saturated fields go through the pymavlink path
        assert codec.fast_fallbacks < 2000 or mode == "all-edge"  # the fast path met edges itself


@pytest.mark.parametrize("mode", EDGE_MODES)
def test_pack_hil_state_quaternion_is_pymavlinks_bytes(mode):
    rng = np.random.default_rng(1150 + EDGE_MODES.index(mode))
    ref, codec = _Reference(), hil.HilCodec(SYS, COMP)
    raised = 0
    for _ in range(3000):
        truth = _random_truth(rng, mode == "all-edge")
        if mode == "one-edge":
            truth = _one_edge(rng, truth)
        want, got = _same(
            lambda s=truth: ref.send(hil.to_mavlink_hil_state_quaternion(s)),
            lambda s=truth: codec.pack_hil_state_quaternion(s),
        )
        raised += want is None
        assert got == want, truth
    assert codec.mav.seq == ref.mav.seq
    if mode == "ordinary":
        assert raised == 0 and codec.fast_fallbacks == 0
    else:
        assert 0 < raised < 2800
        assert codec.fast_fallbacks < 2000 or mode == "all-edge"


def test_pack_heartbeat_is_pymavlinks_bytes():
    ref, codec = _Reference(), hil.HilCodec(SYS, COMP)
    for mav_type in [m2.MAV_TYPE_QUADROTOR, m2.MAV_TYPE_HEXAROTOR, m2.MAV_TYPE_OCTOROTOR, 0, 255] * 60:
        assert codec.pack_heartbeat(mav_type) == ref.send(hil.to_mavlink_heartbeat(mav_type))
        msg = m2.MAVLink_heartbeat_message(mav_type, m2.MAV_AUTOPILOT_PX4, 81, 2**32 - 1, 4, 3)
        assert codec.pack_heartbeat(msg) == ref.send(msg)
    zero = m2.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0)
    want = ref.send(zero)
    assert want[1] == 1 and codec.pack_heartbeat(zero) == want
    assert codec.fast_fallbacks == 0


def test_sequence_numbers_interleave_fast_and_pymavlink_packs():
    """One sequence number for every pack, fast or not, advancing by one and wrapping at 256."""
    rng = np.random.default_rng(256)
    ref, codec = _Reference(), hil.HilCodec(SYS, COMP)
    stream = bytearray()
    for k in range(1500):
        kind = int(rng.integers(0, 5))
        slow = bool(rng.integers(0, 2))
        if kind == 0:
            args = _random_sensor_args(rng, False)
            msg = hil.to_mavlink_hil_sensor(*args)
            got = codec.pack(msg) if slow else codec.pack_hil_sensor(*args)
        elif kind == 1:
            gps = _random_gps(rng, False)
            msg = hil.to_mavlink_hil_gps(k, gps)
            got = codec.pack(msg) if slow else codec.pack_hil_gps(k, gps)
        elif kind == 2:
            truth = _random_truth(rng, False)
            msg = hil.to_mavlink_hil_state_quaternion(truth)
            got = codec.pack(msg) if slow else codec.pack_hil_state_quaternion(truth)
        elif kind == 3:
            msg = hil.to_mavlink_heartbeat()
            got = codec.pack(msg) if slow else codec.pack_heartbeat()
        else:
            msg = hil.to_mavlink_command_ack(511, 0)  # no fast path: always pymavlink's
            got = codec.pack(msg)
        assert got == ref.send(msg)
        stream += got
    parsed = m2.MAVLink(None, 255, 0).parse_buffer(bytes(stream))
    assert [m.get_seq() for m in parsed] == [k % 256 for k in range(1500)]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in parsed} == {(SYS, COMP)}


def test_inputs_the_fast_path_does_not_take_as_they_are_get_pymavlinks_bytes():
    """float32 arrays (pymavlink's path multiplies in float32), lists, numpy scalars, long arrays,
    outgoing signing: the same bytes, through the pymavlink path where needed."""
    rng = np.random.default_rng(5)
    ref, codec = _Reference(), hil.HilCodec(SYS, COMP)
    for _ in range(300):
        t = _random_truth(rng, False)
        t32 = hil.TruthSample(
            t.t_us, t.q_nb_wxyz.astype(np.float32), t.w_frd_rad_s.astype(np.float32), np.float32(t.lat_deg),
            t.lon_deg, t.alt_msl_m, t.v_ned_m_s.astype(np.float32), t.a_ned_m_s2.astype(np.float32),
            np.float32(t.airspeed_m_s),
        )  # fmt: skip
        assert codec.pack_hil_state_quaternion(t32) == ref.send(hil.to_mavlink_hil_state_quaternion(t32))
        g = _random_gps(rng, False)
        g32 = GpsSample(
            0, np.float32(g.lat_deg), np.float64(g.lon_deg), g.alt_msl_m, g.vel_ned_m_s.astype(np.float32),
            np.float32(g.ground_speed_m_s), np.float32(g.course_deg), g.eph_m, g.epv_m, g.fix_type,
            g.satellites_visible,
        )  # fmt: skip
        assert codec.pack_hil_gps(7, g32) == ref.send(hil.to_mavlink_hil_gps(7, g32))
        glist = GpsSample(0, g.lat_deg, g.lon_deg, g.alt_msl_m, list(g.vel_ned_m_s), 1.0, 2.0, 1.0, 1.0, 3, 9)
        assert codec.pack_hil_gps(7, glist) == ref.send(hil.to_mavlink_hil_gps(7, glist))
        long_imu = ImuSample(1, np.array(_ordinary(rng, 5)), np.array(_ordinary(rng, 3)).astype(np.float32))
        assert codec.pack_hil_sensor(9, long_imu) == ref.send(hil.to_mavlink_hil_sensor(9, long_imu))
        int_imu = ImuSample(1, np.array([1, -2, 3]), [0.5, 0.25, -0.125])
        mag = MagSample(1, np.array([0.2, 0.0, 0.4], dtype=np.float32))
        baro = BaroSample(1, np.float32(950.5), np.float64(12.0), 400)
        want = ref.send(hil.to_mavlink_hil_sensor(9, int_imu, mag, baro))
        assert codec.pack_hil_sensor(9, int_imu, mag, baro) == want
    assert codec.fast_fallbacks > 0
    # Signing: the fast paths step aside and pymavlink signs, with its own timestamp and link id.
    key = bytes(range(32))
    codec.mav.signing.secret_key = ref.mav.signing.secret_key = key
    codec.mav.signing.sign_outgoing = ref.mav.signing.sign_outgoing = True
    codec.mav.signing.timestamp = ref.mav.signing.timestamp = 1234
    truth = _random_truth(rng, False)
    assert codec.pack_hil_state_quaternion(truth) == ref.send(hil.to_mavlink_hil_state_quaternion(truth))
    assert codec.pack_heartbeat() == ref.send(hil.to_mavlink_heartbeat())
    assert codec.pack_hil_sensor(4, IMU := _imu(rng, _ordinary(rng, 6))) == ref.send(
        hil.to_mavlink_hil_sensor(4, IMU)
    )


def test_table_crc_is_pymavlinks_crc(monkeypatch):
    """The 256-entry table (used without fastcrc) against pymavlink's pure-Python X.25 and fastcrc."""
    rng = np.random.default_rng(25)
    for n in list(range(0, 40)) + [255, 280]:
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        want = m2._x25crc_slow(data).crc
        assert hil.crc16_mcrf4xx(data) == want
        if m2.mcrf4xx is not None:
            assert m2.mcrf4xx(data) == want
        assert hil.crc16_mcrf4xx(data[n // 2 :], hil.crc16_mcrf4xx(data[: n // 2])) == want
    # pymavlink without fastcrc: its x25crc is the pure-Python class, and mcrf4xx is None.
    monkeypatch.setattr(m2, "mcrf4xx", None)
    monkeypatch.setattr(m2, "x25crc", m2._x25crc_slow)
    assert hil.mcrf4xx_function() is hil.crc16_mcrf4xx
    ref, codec = _Reference(), hil.HilCodec(SYS, COMP)
    for _ in range(100):
        args = _random_sensor_args(rng, False)
        assert codec.pack_hil_sensor(*args) == ref.send(hil.to_mavlink_hil_sensor(*args))
    frame = hil.to_mavlink_hil_actuator_controls(8000, [0.25] * 4, True).pack(m2.MAVLink(None, 1, 1))
    (got,) = hil.HilCodec(2, 2).feed_fast(frame)
    assert isinstance(got, hil.ActuatorControlsFrame) and got.time_usec == 8000


def test_wire_layout_is_pymavlinks():
    """The layouts are read from pymavlink, not typed: the reordered HIL_GPS and HEARTBEAT too."""
    for cls in (
        m2.MAVLink_hil_sensor_message,
        m2.MAVLink_hil_gps_message,
        m2.MAVLink_hil_state_quaternion_message,
        m2.MAVLink_heartbeat_message,
        m2.MAVLink_hil_actuator_controls_message,
    ):
        lay = hil.WireLayout.of(cls)
        assert (lay.msgid, lay.crc_extra, lay.struct.format) == (cls.id, cls.crc_extra, cls.unpacker.format)
        assert list(lay.index) == cls.ordered_fieldnames
    gps = hil.WireLayout.of(m2.MAVLink_hil_gps_message)
    assert gps.to_wire is not None and gps.index["fix_type"] == 11  # uint8 after the wider fields
    assert hil.WireLayout.of(m2.MAVLink_hil_sensor_message).to_wire is None


# ---------------------------------------------------------------------------------------------------
# Decoder

CONTROL_SPECIAL = [0.0, -0.0, float("nan"), float("inf"), float("-inf"), 1e-45, 3.4028234e38, 1.0, -1.0]


def _random_actuator(rng) -> m2.MAVLink_hil_actuator_controls_message:
    k = int(rng.integers(0, 4))
    c = np.zeros(16, dtype=np.float32)
    n_nonzero = int(rng.integers(0, 17))
    c[:n_nonzero] = rng.normal(0.5, 0.5, n_nonzero).astype(np.float32)
    for j in rng.integers(0, 16, int(rng.integers(0, 3))):
        c[j] = CONTROL_SPECIAL[int(rng.integers(len(CONTROL_SPECIAL)))]
    if k == 0:
        c[:] = 0.0  # an all-zero tail: truncation reaches into the controls (and mode/flags)
    mode = 0 if k < 2 else int(rng.integers(0, 256))
    flags = 0 if k == 0 else _u64(rng) if k == 3 else 1
    t = 0 if k == 0 and rng.random() < 0.3 else _u64(rng)
    return m2.MAVLink_hil_actuator_controls_message(t, [float(x) for x in c], mode, flags)


def _other(rng):
    if rng.random() < 0.5:
        return m2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    return hil.to_mavlink_set_message_interval(115, float(rng.integers(0, 10000)))


def _random_stream(rng, n: int) -> tuple[bytes, list]:
    """n frames from several senders, MAVLink 1 and 2, actuators and others; with what was sent."""
    senders = [m2.MAVLink(None, srcSystem=s, srcComponent=c) for s, c in ((1, 1), (7, 200), (255, 0))]
    for s in senders:
        s.seq = int(rng.integers(0, 256))
    data, sent = bytearray(), []
    for _ in range(n):
        mav = senders[int(rng.integers(len(senders)))]
        msg = _random_actuator(rng) if rng.random() < 0.7 else _other(rng)
        data += msg.pack(mav, force_mavlink1=bool(rng.random() < 0.2))
        mav.seq = (mav.seq + 1) % 256
        sent.append(msg)
    return bytes(data), sent


def _bits(values) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def _assert_same(fast: list, ref: list) -> None:
    """feed_fast's output against pymavlink messages: actuators as records, the rest as messages."""
    assert len(fast) == len(ref)
    for f, r in zip(fast, ref, strict=True):
        if r.get_msgId() == hil.MSG_HIL_ACTUATOR_CONTROLS:
            assert isinstance(f, hil.ActuatorControlsFrame)
            assert (f.time_usec, f.mode, f.flags) == (r.time_usec, r.mode, r.flags)
            assert type(f.controls) is tuple and len(f.controls) == 16
            assert _bits(f.controls) == _bits(r.controls)  # bit-equal, NaN payloads included
            assert (f.get_srcSystem(), f.get_srcComponent(), f.get_seq()) == (
                r.get_srcSystem(),
                r.get_srcComponent(),
                r.get_seq(),
            )
        else:
            assert not isinstance(f, hil.ActuatorControlsFrame)
            assert f.get_type() == r.get_type() and f.to_dict() == r.to_dict()
            assert f.get_seq() == r.get_seq() and f.get_srcSystem() == r.get_srcSystem()


def test_feed_fast_returns_what_pymavlinks_parser_returns():
    rng = np.random.default_rng(93)
    data, sent = _random_stream(rng, 3000)
    ref = m2.MAVLink(None, 255, 0).parse_buffer(data)
    assert len(ref) == 3000
    codec = hil.HilCodec(2, 2)
    got = codec.feed_fast(data)
    _assert_same(got, ref)
    c = codec.stream.counters
    assert (c.frames, c.errors, c.garbage_bytes) == (3000, 0, 0)
    n_act = sum(m.get_msgId() == hil.MSG_HIL_ACTUATOR_CONTROLS for m in sent)
    assert sum(isinstance(m, hil.ActuatorControlsFrame) for m in got) == n_act > 1500
    truncated = [m for m in ref if m.get_msgId() == hil.MSG_HIL_ACTUATOR_CONTROLS and m._header.mlen < 81]
    assert len(truncated) > 300  # zero-truncated MAVLink 2 payloads were among them
    v1 = [m for m in ref if m.get_msgId() == hil.MSG_HIL_ACTUATOR_CONTROLS and m._msgbuf[0] == 0xFE]
    assert len(v1) > 200  # and MAVLink 1 frames
    # The record feeds the existing decoder.
    first = next(m for m in got if isinstance(m, hil.ActuatorControlsFrame))
    a = hil.from_mavlink_hil_actuator_controls(first)
    assert isinstance(a, hil.ActuatorCommand) and a.time_usec == first.time_usec and a.controls.shape == (16,)


def test_feed_fast_split_at_every_byte_offset():
    rng = np.random.default_rng(94)
    data, _ = _random_stream(rng, 6)
    data += hil.to_mavlink_hil_actuator_controls(0, [0.0] * 16, False, lockstep=False).pack(
        m2.MAVLink(None, 1, 1)
    )  # all-zero payload: one byte on the wire
    ref = m2.MAVLink(None, 255, 0).parse_buffer(data)
    for k in range(len(data) + 1):
        codec = hil.HilCodec(2, 2)
        got = codec.feed_fast(data[:k]) + codec.feed_fast(data[k:])
        _assert_same(got, ref)
        assert codec.stream.counters.errors == 0, k
    # and arbitrary chunking, down to one byte at a time
    codec = hil.HilCodec(2, 2)
    got = []
    for b in range(len(data)):
        got += codec.feed_fast(data[b : b + 1])
    _assert_same(got, ref)


def _corrupt_stream(rng, n: int) -> tuple[bytes, int]:
    """Genuine frames with garbage (some holding start markers), corrupted and truncated frames."""
    data, _ = _random_stream(rng, n)
    frames = []
    i = 0
    mav = m2.MAVLink(None, 255, 0)
    for m in mav.parse_buffer(data):
        frames.append(bytes(m._msgbuf))
        i += len(m._msgbuf)
    assert i == len(data)
    out = bytearray()
    bad_crc_frames = 0
    for f in frames:
        k = int(rng.integers(0, 6))
        if k == 0:
            out += rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes()
        elif k == 1:
            out += bytes([0xFD]) + rng.integers(0, 256, int(rng.integers(0, 30)), dtype=np.uint8).tobytes()
        elif k == 2:
            b = bytearray(f)  # a corrupted copy: any byte after the marker, CRC included
            b[int(rng.integers(1, len(b)))] ^= 1 << int(rng.integers(0, 8))
            out += b
            bad_crc_frames += 1
        elif k == 3:
            out += f[: int(rng.integers(1, len(f)))]  # a cut-off copy
        out += f
    return bytes(out), bad_crc_frames


@pytest.mark.parametrize("datagram", [False, True], ids=["stream", "datagrams"])
def test_feed_fast_matches_feed_on_garbage_and_corruption(datagram):
    """Same messages and same counters (bad_crc, unknown, truncated, garbage_bytes) as feed."""
    rng = np.random.default_rng(95 + datagram)
    data, bad = _corrupt_stream(rng, 1500)
    assert bad > 150
    slow, fast = hil.HilCodec(2, 2), hil.HilCodec(2, 2)
    got_slow, got_fast = [], []
    i = 0
    while i < len(data):
        k = int(rng.integers(1, 600))
        got_slow += slow.feed(data[i : i + k], datagram=datagram)
        got_fast += fast.feed_fast(data[i : i + k], datagram=datagram)
        i += k
    _assert_same(got_fast, got_slow)
    assert fast.stream.counters == slow.stream.counters
    c = fast.stream.counters
    assert c.bad_crc > 100 and c.garbage_bytes > 0 and (c.truncated > 0 or datagram)
    if not datagram:
        assert c.frames >= 1500  # every genuine frame (a corrupted one may still pass a CRC by chance)


def test_feed_fast_rejects_and_counts_a_bad_crc():
    mav = m2.MAVLink(None, 1, 1)
    good = [hil.to_mavlink_hil_actuator_controls(4000 * (k + 1), [0.5] * 4, True).pack(mav) for k in range(3)]
    for pos in (-1, -2, 10, 20, 4):  # CRC bytes, payload bytes, the sequence number
        bad = bytearray(good[1])
        bad[pos] ^= 0x10
        codec = hil.HilCodec(2, 2)
        got = codec.feed_fast(good[0] + bytes(bad) + good[2])
        assert [m.time_usec for m in got] == [4000, 12000], pos
        c = codec.stream.counters
        assert c.bad_crc >= 1 and c.frames == 2, pos
        v1 = hil.to_mavlink_hil_actuator_controls(5, [0.5] * 4, True).pack(mav, force_mavlink1=True)
        v1 = bytearray(v1)
        v1[-1] ^= 0xFF
        assert codec.feed_fast(bytes(v1)) == [] and codec.stream.counters.bad_crc == c.bad_crc


def test_feed_fast_leaves_signed_frames_to_pymavlink():
    key = bytes(range(32))
    tx = m2.MAVLink(None, 1, 1)
    tx.signing.secret_key, tx.signing.sign_outgoing, tx.signing.timestamp = key, True, 10
    data = hil.to_mavlink_hil_actuator_controls(4000, [0.5] * 4, True).pack(tx)
    codec = hil.HilCodec(2, 2)
    (m,) = codec.feed_fast(data)
    assert isinstance(m, m2.MAVLink_hil_actuator_controls_message) and m.time_usec == 4000
    codec.mav.signing.secret_key = key  # a link with signing: its own checks, pymavlink's path
    (m,) = codec.feed_fast(hil.to_mavlink_hil_actuator_controls(8000, [0.5] * 4, True).pack(tx))
    assert isinstance(m, m2.MAVLink_hil_actuator_controls_message) and m.time_usec == 8000


@pytest.mark.parametrize("datagram", [False, True], ids=["stream", "datagrams"])
def test_feed_fast_one_frame_per_read(datagram):
    """Lockstep's pattern, one frame per read (feed_fast's shortcut), some corrupted: the same
    messages and counters as feed, and the shortcut taken for the clean MAVLink 2 actuators."""
    rng = np.random.default_rng(97 + datagram)
    data, _ = _random_stream(rng, 2000)
    frames = [bytes(m._msgbuf) for m in m2.MAVLink(None, 255, 0).parse_buffer(data)]
    slow, fast = hil.HilCodec(2, 2), hil.HilCodec(2, 2)
    got_slow, got_fast = [], []
    corrupted = 0
    for f in frames:
        if rng.random() < 0.1:
            b = bytearray(f)
            b[int(rng.integers(1, len(b)))] ^= 1 << int(rng.integers(0, 8))
            f = bytes(b)
            corrupted += 1
        got_slow += slow.feed(f, datagram=datagram)
        got_fast += fast.feed_fast(f, datagram=datagram)
    _assert_same(got_fast, got_slow)
    assert fast.stream.counters == slow.stream.counters
    assert fast.stream.counters.bad_crc >= corrupted * 0.9 > 100
    assert sum(isinstance(m, hil.ActuatorControlsFrame) for m in got_fast) > 1000
