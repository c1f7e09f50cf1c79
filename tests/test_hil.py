"""The HIL codec: units against pymavlink's generated field units, fields_updated groups, round trips,
robust framing, control sanitizing. Samples are built by hand; the decoder is pymavlink's own parser."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2

from mavsitl.link import hil
from mavsitl.sensors.samples import BaroSample, GpsSample, ImuSample, MagSample

# SI value of one unit of each pymavlink unit string we meet.
SI_PER_UNIT = {
    "us": 1.0,
    "m/s/s": 1.0,
    "rad/s": 1.0,
    "gauss": 1.0,
    "hPa": 1.0,
    "degC": 1.0,
    "degE7": 1e-7,
    "mm": 1e-3,
    "cm/s": 1e-2,
    "cdeg": 1e-2,
}


def _wire(msg) -> object:
    """Pack with one MAVLink object and parse with a fresh one (pymavlink's own parser)."""
    data = msg.pack(hil.new_mavlink(1, 51))
    rx = m2.MAVLink(None, 255, 0)
    out = rx.parse_buffer(data)
    assert out is not None and len(out) == 1 and out[0].get_type() == msg.get_type()
    assert data[0] == m2.PROTOCOL_MARKER_V2  # MAVLink 2
    return out[0]


IMU = ImuSample(4000, np.array([0.12, -0.34, -9.80665]), np.array([0.01, -0.02, 0.03]))
MAG = MagSample(4000, np.array([0.2158, 0.0094, 0.4301]))
BARO = BaroSample(4000, 955.98, 11.83, 488.0)
GPS = GpsSample(
    4000, 47.397742, 8.545594, 488.0, np.array([1.23, -0.45, 0.06]), 1.3097, 339.9, 0.8, 1.2, 3, 10
)


@pytest.mark.parametrize(
    "mag, baro, fields",
    [
        (None, None, 0x003F),
        (MAG, None, 0x01FF),
        (None, BARO, 0x1A3F),
        (MAG, BARO, 0x1BFF),
    ],
)
def test_hil_sensor_groups_and_units(mag, baro, fields):
    m = _wire(hil.to_mavlink_hil_sensor(4000, IMU, mag, baro))
    assert m.fields_updated == fields and m.id == 0 and m.time_usec == 4000
    units = m2.MAVLink_hil_sensor_message.fieldunits_by_name
    si = {
        "xacc": IMU.accel_frd_m_s2[0],
        "yacc": IMU.accel_frd_m_s2[1],
        "zacc": IMU.accel_frd_m_s2[2],
        "xgyro": IMU.gyro_frd_rad_s[0],
        "ygyro": IMU.gyro_frd_rad_s[1],
        "zgyro": IMU.gyro_frd_rad_s[2],
    }
    if mag is not None:
        si.update(xmag=MAG.field_frd_gauss[0], ymag=MAG.field_frd_gauss[1], zmag=MAG.field_frd_gauss[2])
    if baro is not None:
        si.update(abs_pressure=BARO.pressure_hPa, temperature=BARO.temperature_degC)
        assert m.pressure_alt == pytest.approx(488.0, abs=1e-4)  # pymavlink gives pressure_alt no unit; m
    for name, value in si.items():
        assert getattr(m, name) * SI_PER_UNIT[units[name]] == pytest.approx(value, rel=1e-6), name
    d = hil.from_mavlink_hil_sensor(m)
    np.testing.assert_allclose(d.imu.accel_frd_m_s2, IMU.accel_frd_m_s2, rtol=1e-6)
    assert (d.mag is None) == (mag is None) and (d.baro is None) == (baro is None)
    if baro is not None:
        assert d.baro.pressure_hPa == pytest.approx(955.98, rel=1e-6)


def test_partial_baro_group_is_not_a_baro_sample():
    msg = hil.to_mavlink_hil_sensor(4000, IMU, None, BARO)
    msg.fields_updated = 0x3F | 0x200  # abs_pressure only: PX4 drops such a sample
    assert hil.from_mavlink_hil_sensor(_wire(msg)).baro is None


def test_hil_gps_units():
    m = _wire(hil.to_mavlink_hil_gps(1_700_000_000_000_000, GPS))
    units = m2.MAVLink_hil_gps_message.fieldunits_by_name
    si = {
        "lat": GPS.lat_deg,
        "lon": GPS.lon_deg,
        "alt": GPS.alt_msl_m,
        "vel": GPS.ground_speed_m_s,
        "vn": GPS.vel_ned_m_s[0],
        "ve": GPS.vel_ned_m_s[1],
        "vd": GPS.vel_ned_m_s[2],
        "cog": GPS.course_deg,
    }
    tol = {"degE7": 1e-7, "mm": 1e-3, "cm/s": 1e-2, "cdeg": 1e-2}
    for name, value in si.items():
        assert abs(getattr(m, name) * SI_PER_UNIT[units[name]] - value) <= tol[units[name]] / 2 + 1e-12, name
    assert (m.eph, m.epv) == (80, 120)  # cm, as PX4 reads them (×0.01 → m)
    assert m.time_usec == 1_700_000_000_000_000 and m.fix_type == 3 and m.satellites_visible == 10
    g = hil.from_mavlink_hil_gps(m, t_us=4000)
    assert g.lat_deg == pytest.approx(GPS.lat_deg, abs=1e-7) and g.eph_m == pytest.approx(0.8)


def test_hil_gps_course_and_saturation():
    s = GpsSample(0, 0.0, 0.0, 0.0, np.array([400.0, 0.0, -400.0]), 400.0, float("nan"), 1000.0, 1.0, 3, 10)
    m = _wire(hil.to_mavlink_hil_gps(0, s))
    assert m.cog == hil.COG_UNKNOWN and m.vn == 32767 and m.vd == -32768 and m.vel == 40000 and m.eph == 65535
    s2 = GpsSample(0, 0.0, 0.0, 0.0, np.zeros(3), 0.0, 359.999, 1.0, 1.0, 3, 10)
    assert _wire(hil.to_mavlink_hil_gps(0, s2)).cog == 0  # 35999.9 rounds to 36000 ≡ 0


def test_hil_state_quaternion_units_and_px4_acc_scaling():
    q = np.array([0.9238795, 0.0, 0.0, 0.3826834])
    truth = hil.TruthSample(
        t_us=8000,
        q_nb_wxyz=q,
        w_frd_rad_s=np.array([0.1, -0.2, 0.3]),
        lat_deg=47.3977,
        lon_deg=8.5455,
        alt_msl_m=493.25,
        v_ned_m_s=np.array([1.0, -2.0, -0.5]),
        a_ned_m_s2=np.array([0.5, 0.0, -1.25]),
        airspeed_m_s=2.29,
    )
    m = _wire(hil.to_mavlink_hil_state_quaternion(truth))
    units = m2.MAVLink_hil_state_quaternion_message.fieldunits_by_name
    for name, value in {
        "lat": 47.3977,
        "lon": 8.5455,
        "alt": 493.25,
        "vx": 1.0,
        "vy": -2.0,
        "vz": -0.5,
        "rollspeed": 0.1,
        "pitchspeed": -0.2,
        "yawspeed": 0.3,
        "true_airspeed": 2.29,
    }.items():
        assert getattr(m, name) * SI_PER_UNIT[units[name]] == pytest.approx(value, abs=1e-6), name
    np.testing.assert_allclose(m.attitude_quaternion, q, rtol=1e-6)
    # pymavlink documents xacc in mG; PX4 reads xacc/1000 as m/s² (and Gazebo sends a·1000): follow PX4.
    assert units["xacc"] == "mG"
    assert (m.xacc, m.yacc, m.zacc) == (500, 0, -1250)
    back = hil.from_mavlink_hil_state_quaternion(m)
    np.testing.assert_allclose(back.a_ned_m_s2, truth.a_ned_m_s2)
    np.testing.assert_allclose(back.v_ned_m_s, truth.v_ned_m_s)


def test_hil_actuator_controls_round_trip():
    m = _wire(hil.to_mavlink_hil_actuator_controls(12000, [0.1, 0.2, 0.3, 0.4], armed=True))
    assert m.mode & 128 and m.flags == 1 and len(m.controls) == 16
    c = hil.from_mavlink_hil_actuator_controls(m)
    assert c.armed and c.lockstep and c.time_usec == 12000
    np.testing.assert_allclose(c.controls[:4], [0.1, 0.2, 0.3, 0.4], rtol=1e-6)
    assert not np.any(c.controls[4:])
    assert not hil.from_mavlink_hil_actuator_controls(
        _wire(hil.to_mavlink_hil_actuator_controls(0, [0.5] * 4, armed=False))
    ).armed


def test_sanitize_motor_controls_counts():
    cc = hil.ControlCounters()
    out = np.zeros(6)
    hil.sanitize_motor_controls([math.nan, math.inf, -0.5, 1.5, 0.25, -math.inf, 0.9], 6, out, cc)
    np.testing.assert_array_equal(out, [0.0, 0.0, 0.0, 1.0, 0.25, 0.0])
    assert (cc.non_finite, cc.clamped) == (3, 2)


def _frames(n: int) -> list[bytes]:
    mav = hil.new_mavlink(1, 1)
    return [
        hil.to_mavlink_hil_actuator_controls(4000 * (i + 1), [i / n] * 4, True).pack(mav) for i in range(n)
    ]


def _bad(rng, real: bytes, kind: int) -> bytes:
    if kind == 0:
        return b"\xfd" + bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
    if kind == 1:
        return real[: int(rng.integers(1, len(real) - 1))]
    b = bytearray(real)
    b[int(rng.integers(1, len(b)))] ^= 0xA5
    return bytes(b)


@pytest.mark.parametrize("method", ["feed", "feed_fast"])
def test_stream_recovers_every_genuine_frame_behind_garbage(method):
    rng = np.random.default_rng(7)
    good = _frames(3000)
    bad_template = _frames(1)[0]
    data = bytearray()
    for i, f in enumerate(good):
        data += _bad(rng, bad_template, i % 3)
        data += f
    s = hil.MavlinkStream(hil.new_mavlink(2, 2))
    got = []
    i = 0
    while i < len(data):  # TCP: arbitrary chunking
        k = int(rng.integers(1, 400))
        got += getattr(s, method)(bytes(data[i : i + k]))
        i += k
    assert [m.time_usec for m in got] == [4000 * (i + 1) for i in range(3000)]
    c = s.counters
    assert c.frames == 3000 and c.bad_crc + c.unknown + c.truncated >= 2000 and c.garbage_bytes > 0


@pytest.mark.parametrize("method", ["feed", "feed_fast"])
def test_stream_datagrams_are_self_contained(method):
    rng = np.random.default_rng(8)
    good = _frames(500)
    s = hil.MavlinkStream(hil.new_mavlink(2, 2))
    feed = getattr(s, method)
    got = []
    for i, f in enumerate(good):
        got += feed(_bad(rng, good[0], i % 3), datagram=True)
        got += feed(f, datagram=True)
    assert [m.time_usec for m in got] == [4000 * (i + 1) for i in range(500)]
    assert s.counters.errors >= 300


def test_heartbeat_and_set_message_interval():
    hb = _wire(hil.to_mavlink_heartbeat(hil.mav_type_for_rotors(6)))
    assert hb.type == m2.MAV_TYPE_HEXAROTOR and hb.autopilot == m2.MAV_AUTOPILOT_INVALID
    cmd = _wire(hil.to_mavlink_set_message_interval(115, 5000))
    assert cmd.command == 511 and cmd.param1 == 115 and cmd.param2 == 5000


def test_codec_pack_advances_the_sequence_number_as_mavlink_send_does():
    """Each frame carries the link's sequence number, which then advances mod 256 (pymavlink's
    MAVLink.send; msg.pack alone would leave it at 0 for every frame)."""
    codec = hil.HilCodec(1, 51)
    rx = m2.MAVLink(None, 255, 0)
    seqs = []
    for k in range(600):
        msg = hil.to_mavlink_heartbeat() if k % 2 else hil.to_mavlink_command_ack(511, 0)
        (m,) = rx.parse_buffer(codec.pack(msg))
        seqs.append(m.get_seq())
    assert seqs == [k % 256 for k in range(600)] and codec.mav.seq == 600 % 256
