"""MAV_CMD_INJECT_FAILURE from a ground station: pymavlink over loopback UDP against the engine with
the built-in autopilot and its GCS link (in process, stepped block by block), and once against a real
`mavsitl run` process."""

from __future__ import annotations

import math
import socket
import struct
import sys
import time

import numpy as np
import pytest
from procs import process, read_line
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import GroundStation, of_type, texts

from mavsitl.engine import faults
from mavsitl.engine.faults import FaultSpec, from_inject_failure, ground_station_injector
from mavsitl.engine.simulator import Simulator
from mavsitl.link import gcs
from mavsitl.link.gcs import Endpoint, GcsOptions
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.battery import Battery, spec_for_airframe

U = {"gyro": 0, "accel": 1, "mag": 2, "baro": 3, "gps": 4, "battery": 100, "motor": 101}
T = {name: i for i, name in enumerate(faults.FAILURE_TYPES)}
BLOCK_S = 0.004


class Rig:
    """A quad_x engine with a battery, its GCS link sending to a private ground station, and a record
    of what the autopilot was given each block."""

    def __init__(self, *, injector=None, enabled: bool = True) -> None:
        af = load_airframe("quad_x")
        self.sim = Simulator.from_options(airframe=af, seed=3, log_rate_hz=0,
                                          battery=Battery(spec_for_airframe(af.motor.max_voltage_V)))
        self.gs = GroundStation()
        self.link = None
        try:
            self.sim.tick()
            opts = GcsOptions(endpoints=(Endpoint("gcs", "127.0.0.1", self.gs.port, "127.0.0.1", 0),))
            self.link = gcs.attach(self.sim, opts,
                                   inject_failure=injector or ground_station_injector(self.sim))
            self.gs.vehicle_addr = self.link.local_addresses["gcs"]
            if enabled:
                self.sim.autopilot.params.set("SYS_FAILURE_EN", 1)
        except BaseException:
            self.close()
            raise
        self.rows: list[tuple[int, object]] = []
        self.sim.on_step.append(lambda s: self.rows.append((s.t_us, s.readings)))

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        self.sim.close()
        self.gs.close()

    def run(self, seconds: float) -> list:
        """Step the engine ``seconds`` at full speed; what the ground station got meanwhile."""
        end_us = self.sim.t_us + round(seconds * 1e6)
        while self.sim.t_us < end_us:
            self.sim.tick()
        return self.gs.drain()

    def send(self, msg, blocks: int = 3) -> list:
        self.gs.send(msg)
        out = []
        for _ in range(blocks):
            time.sleep(0.003)  # loopback delivery
            self.sim.tick()
            out.extend(self.gs.drain())
        time.sleep(0.003)
        return out + self.gs.drain()

    def inject(self, unit, ftype, instance=0.0) -> tuple[object, list]:
        """Send INJECT_FAILURE; (its COMMAND_ACK, every message that came back)."""
        msg = self.gs.mav.command_long_encode(1, 1, m2.MAV_CMD_INJECT_FAILURE, 0, unit, ftype, instance,
                                              0, 0, 0, 0)
        got = self.send(msg)
        acks = [m for m in of_type(got, "COMMAND_ACK") if m.command == m2.MAV_CMD_INJECT_FAILURE]
        assert len(acks) == 1, got
        assert (acks[0].target_system, acks[0].target_component) == (255, 190)  # back to the sender
        return acks[0], got

    def since(self, t_us: int) -> list:
        return [r for t, r in self.rows if t > t_us]


@pytest.fixture
def rig():
    r = Rig()
    try:
        yield r
    finally:
        r.close()


def enable(gs):
    """PARAM_SET SYS_FAILURE_EN = 1, its INT32 sent bytewise (PX4's PARAM_ENCODE_BYTEWISE)."""
    (bits,) = struct.unpack("<f", struct.pack("<i", 1))
    return gs.mav.param_set_encode(1, 1, b"SYS_FAILURE_EN", bits, m2.MAV_PARAM_TYPE_INT32)


def as_int32(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def samples(rows, name: str) -> list:
    return [getattr(r, name) for r in rows if getattr(r, name) is not None]


# The gate and the refusals -------------------------------------------------------------------------


def test_disabled_by_default_is_denied_as_px4_then_param_set_enables_it():
    r = Rig(enabled=False)
    try:
        ack, got = r.inject(U["gps"], T["off"])
        assert ack.result == m2.MAV_RESULT_DENIED  # PX4's mavlink_receiver while SYS_FAILURE_EN = 0
        assert any("SYS_FAILURE_EN" in t for t in texts(got))
        assert r.sim.faults is None
        echo = r.send(enable(r.gs))
        assert [as_int32(m.param_value) for m in of_type(echo, "PARAM_VALUE")] == [1]
        ack, got = r.inject(U["gps"], T["off"])
        assert ack.result == m2.MAV_RESULT_ACCEPTED
        assert "CMD_INJECT_FAILURE, gps off (dropout)" in texts(got)
    finally:
        r.close()


@pytest.mark.parametrize("params, result, text", [
    ((999, 1, 0), m2.MAV_RESULT_UNSUPPORTED, "unknown failure unit 999"),
    ((4, 42, 0), m2.MAV_RESULT_UNSUPPORTED, "unknown failure type 42"),
    ((8, 1, 0), m2.MAV_RESULT_UNSUPPORTED, "no airspeed sensor"),
    ((math.nan, 1, 0), m2.MAV_RESULT_DENIED, "param1 (failure unit) must be a finite number, got nan"),
    ((4, math.nan, 0), m2.MAV_RESULT_DENIED, "param2 (failure type) must be a finite number"),
    ((101, 1, math.inf), m2.MAV_RESULT_DENIED, "param3 (instance) must be a finite number"),
    ((-3, 1, 0), m2.MAV_RESULT_UNSUPPORTED, "unknown failure unit -3"),
    ((101, 1, 300), m2.MAV_RESULT_DENIED, "motors are numbered 1 to 16"),
    ((101, 1, 5), m2.MAV_RESULT_DENIED, "the airframe has 4 motors"),
    ((0, 2, 2), m2.MAV_RESULT_DENIED, "this vehicle has one gyro"),
])
def test_malformed_commands_are_refused_clearly_and_the_link_keeps_running(rig, caplog, params, result,
                                                                          text):
    ack, got = rig.inject(*params)
    assert ack.result == result
    assert any(text in t for t in texts(got)), texts(got)
    assert rig.sim.faults is None or not rig.sim.faults.specs
    assert "Traceback" not in caplog.text
    hb = of_type(rig.run(1.1), "HEARTBEAT")
    assert hb  # still streaming
    assert rig.inject(U["gps"], T["stuck"])[0].result == m2.MAV_RESULT_ACCEPTED


def test_a_failing_world_answers_failed_and_the_link_survives():
    def broken(unit, ftype, instance):
        raise RuntimeError("boom")

    r = Rig(injector=broken)
    try:
        ack, got = r.inject(U["gps"], T["off"])
        assert ack.result == m2.MAV_RESULT_FAILED
        assert any("boom" in t for t in texts(got))
        assert of_type(r.run(1.1), "HEARTBEAT")
    finally:
        r.close()


def test_without_a_world_the_command_is_unsupported():
    gs = GroundStation()
    from test_gcs_helpers import FakeVehicle

    veh = FakeVehicle()
    veh.params.set("SYS_FAILURE_EN", 1)
    link = gcs.GcsLink(veh, GcsOptions(endpoints=(Endpoint("gcs", "127.0.0.1", gs.port, "127.0.0.1", 0),)))
    try:
        link.open()
        gs.vehicle_addr = link.local_addresses["gcs"]
        gs.send(gs.mav.command_long_encode(1, 1, m2.MAV_CMD_INJECT_FAILURE, 0, 4, 1, 0, 0, 0, 0, 0))
        got = []
        for i in range(3):
            time.sleep(0.003)
            link.service(i * 4000)
            got += gs.drain()
        ack = [m for m in of_type(got, "COMMAND_ACK") if m.command == m2.MAV_CMD_INJECT_FAILURE]
        assert [a.result for a in ack] == [m2.MAV_RESULT_UNSUPPORTED]
    finally:
        link.close()
        gs.close()


# Every pair: accepted with its effect, or unsupported ---------------------------------------------


def test_every_unit_and_type_is_either_mapped_or_unsupported():
    for unit_name, unit in U.items():
        for type_name, ftype in T.items():
            try:
                req = from_inject_failure(unit, ftype, 0, 1.0)
            except faults.UnsupportedFailure:
                assert type_name != "ok" and (unit_name, type_name) not in faults._FROM_TYPE
                continue
            if type_name == "ok":
                assert req.specs == ()
            else:
                (spec,) = req.specs
                assert spec.unit == unit_name and spec.start_s == 1.0 and spec.duration_s == 0.0
    # The table of the docstring, in numbers.
    assert from_inject_failure(0, T["garbage"], 0, 0).specs[0].value == 10.0
    assert from_inject_failure(3, T["delayed"], 0, 0).specs[0].value == 0.5
    assert from_inject_failure(4, T["slow"], 0, 0).specs[0].value == 0.25
    assert from_inject_failure(4, T["wrong"], 0, 0).specs[0].vector == (50.0, 0.0, 0.0)


def _mean(values) -> np.ndarray:
    return np.mean(np.array(values, dtype=float), axis=0)


def _gyro(rows):
    return [s.gyro_frd_rad_s for s in samples(rows, "imu")]


def _accel(rows):
    return [s.accel_frd_m_s2 for s in samples(rows, "imu")]


def _mag(rows):
    return [s.field_frd_gauss for s in samples(rows, "mag")]


def _baro_alt(rows):
    return [s.pressure_alt_m for s in samples(rows, "baro")]


def _gps_lat(rows):
    return [s.lat_deg for s in samples(rows, "gps")]


def _gps_vel(rows):
    return [s.vel_ned_m_s for s in samples(rows, "gps")]


def _check_gps_garbage(before, after, get):
    # The three axes pooled, each in its configured σ: 10 fixes a second give one axis's σ to ±24 %
    # only, too loose for the factor's bounds.
    from mavsitl.sensors.config import GpsConfig

    g = GpsConfig()
    sigma = np.array([g.horizontal_velocity_noise_sigma_m_s, g.horizontal_velocity_noise_sigma_m_s,
                      g.vertical_velocity_noise_sigma_m_s])

    def rms(rows):
        return math.sqrt(np.mean((np.array(get(rows)) / sigma) ** 2))

    assert 6.0 < rms(after) / rms(before) < 14.0  # × 10, resting: the velocity is all noise


def _check_stuck(before, after, get):
    vals = np.array(get(after), dtype=float)
    assert len(vals) > 5 and np.all(vals == vals[0])
    assert np.ptp(np.array(get(before), dtype=float), axis=0).max() > 0  # it was moving before


def _check_garbage(before, after, get):
    ratio = np.std(np.array(get(after)), axis=0) / np.std(np.array(get(before)), axis=0)
    assert np.all((ratio > 6.0) & (ratio < 14.0)), ratio  # × 10 within a 1 s estimate's spread


def _check_shift(expected):
    def check(before, after, get):
        shift = _mean(get(after)) - _mean(get(before))
        np.testing.assert_allclose(shift, expected, atol=0.1 * max(abs(np.asarray(expected)).max(), 1e-3))
    return check


def _check_none(before, after, get):
    assert get(before) and not get(after)


def _check_delay(delay_s):
    def check(before, after, get=None):
        # What arrives at a block is a sample taken delay_s earlier (on top of the sensor's own lag).
        lag = [t - s.t_us for t, s in after]
        lag0 = [t - s.t_us for t, s in before]
        assert abs((np.median(lag) - np.median(lag0)) * 1e-6 - delay_s) < 0.03
    return check


def _check_intermittent(before, after, get):
    # on: the first half of every 2 s from the injection; off: the second.
    assert get(after[: round(0.9 / BLOCK_S)])
    assert not get(after[round(1.05 / BLOCK_S): round(1.95 / BLOCK_S)])
    assert get(after[round(2.05 / BLOCK_S): round(2.9 / BLOCK_S)])


def _stamped(rig, t_us, name):
    return [(t, getattr(r, name)) for t, r in rig.rows if t > t_us and getattr(r, name) is not None]


EFFECTS = {
    ("gyro", "stuck"): (_check_stuck, _gyro),
    ("gyro", "garbage"): (_check_garbage, _gyro),
    ("gyro", "wrong"): (_check_shift((0.1, 0.0, 0.0)), _gyro),
    ("gyro", "slow"): (_check_delay(0.25), "imu"),
    ("gyro", "delayed"): (_check_delay(0.5), "imu"),
    ("accel", "stuck"): (_check_stuck, _accel),
    ("accel", "garbage"): (_check_garbage, _accel),
    ("accel", "wrong"): (_check_shift((1.0, 0.0, 0.0)), _accel),
    ("accel", "slow"): (_check_delay(0.25), "imu"),
    ("accel", "delayed"): (_check_delay(0.5), "imu"),
    ("mag", "off"): (_check_none, _mag),
    ("mag", "stuck"): (_check_stuck, _mag),
    ("mag", "garbage"): (_check_garbage, _mag),
    ("mag", "wrong"): (_check_shift((0.2, 0.0, 0.0)), _mag),
    ("mag", "slow"): (_check_delay(0.25), "mag"),
    ("mag", "delayed"): (_check_delay(0.5), "mag"),
    ("mag", "intermittent"): (_check_intermittent, _mag),
    ("baro", "off"): (_check_none, _baro_alt),
    ("baro", "stuck"): (_check_stuck, _baro_alt),
    ("baro", "garbage"): (_check_garbage, _baro_alt),
    ("baro", "wrong"): (_check_shift(20.0), _baro_alt),
    ("baro", "slow"): (_check_delay(0.25), "baro"),
    ("baro", "delayed"): (_check_delay(0.5), "baro"),
    ("baro", "intermittent"): (_check_intermittent, _baro_alt),
    ("gps", "off"): (_check_none, _gps_lat),
    ("gps", "stuck"): (_check_stuck, _gps_lat),
    ("gps", "garbage"): (_check_gps_garbage, _gps_vel),
    ("gps", "wrong"): (_check_shift(50.0 / 111_195.0), _gps_lat),  # 50 m north in degrees
    ("gps", "slow"): (_check_delay(0.25), "gps"),
    ("gps", "delayed"): (_check_delay(0.5), "gps"),
    ("gps", "intermittent"): (_check_intermittent, _gps_lat),
}


@pytest.mark.parametrize("unit_name, type_name", [
    (u, t) for u in ("gyro", "accel", "mag", "baro", "gps") for t in faults.FAILURE_TYPES if t != "ok"])
def test_each_sensor_failure_is_accepted_with_its_effect_or_unsupported(rig, unit_name, type_name):
    rig.run(1.0)
    t0 = rig.sim.t_us
    ack, got = rig.inject(U[unit_name], T[type_name])
    if (unit_name, type_name) not in EFFECTS:
        assert ack.result == m2.MAV_RESULT_UNSUPPORTED
        assert any(f"{unit_name} {type_name.upper()}" in t for t in texts(got)), texts(got)
        assert rig.sim.faults is None
        return
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    assert any(t.startswith(f"CMD_INJECT_FAILURE, {unit_name} {type_name}") for t in texts(got))
    t1 = rig.sim.t_us
    rig.run(3.0)
    check, get = EFFECTS[(unit_name, type_name)]
    before = [r for t, r in rig.rows if t0 - 1_000_000 < t <= t0]
    if isinstance(get, str):
        check([(t, r) for t, r in _stamped(rig, t0 - 1_000_000, get) if t <= t0],
              [(t, r) for t, r in _stamped(rig, t1 + 1_000_000, get)])
    elif check is _check_intermittent:
        # The phase counts from the fault's start (the block after the command was read).
        start_us = round(rig.sim.faults.specs[0].start_s * 1e6)
        check(before, [r for t, r in rig.rows if t > start_us], get)
    else:
        check(before, [r for t, r in rig.rows if t > t1 + 600_000], get)  # past any sensor lag


def test_battery_wrong_fails_one_cell_and_the_voltage_drops_by_its_share(rig):
    rig.run(0.5)
    cells, v0 = rig.sim.battery.spec.cells, rig.sim.battery.voltage_V
    ack, _ = rig.inject(U["battery"], T["wrong"])
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    rig.run(0.5)
    assert rig.sim.battery.spec.cells == cells - 1
    assert rig.sim.battery.voltage_V == pytest.approx(v0 * (cells - 1) / cells, rel=0.01)
    assert rig.inject(U["battery"], T["off"])[0].result == m2.MAV_RESULT_UNSUPPORTED
    assert rig.inject(U["battery"], T["ok"])[0].result == m2.MAV_RESULT_ACCEPTED
    rig.run(0.2)
    assert rig.sim.battery.spec.cells == cells


# OK clears; a new type replaces the old ------------------------------------------------------------


def test_gps_off_drops_the_fix_on_gps_raw_int_and_ok_brings_it_back(rig):
    rig.run(2.0)
    fixes = [m.fix_type for m in of_type(rig.run(1.0), "GPS_RAW_INT")]
    assert fixes and set(fixes) == {3}
    t_off = rig.sim.t_us
    assert rig.inject(U["gps"], T["off"])[0].result == m2.MAV_RESULT_ACCEPTED
    rig.run(1.5)
    fixes = [m.fix_type for m in of_type(rig.run(2.0), "GPS_RAW_INT")]
    assert fixes and set(fixes) == {m2.GPS_FIX_TYPE_NO_FIX}
    assert not samples(rig.since(t_off + 100_000), "gps")  # the autopilot got none either
    t_ok = rig.sim.t_us
    ack, got = rig.inject(U["gps"], T["ok"])
    assert ack.result == m2.MAV_RESULT_ACCEPTED and "CMD_INJECT_FAILURE, gps ok" in texts(got)
    rig.run(0.5)
    fixes = [m.fix_type for m in of_type(rig.run(1.0), "GPS_RAW_INT")]
    assert set(fixes) == {3}
    assert len(samples(rig.since(t_ok), "gps")) >= 14  # 10 Hz again
    # The ended fault stays on record with the time it lasted.
    (spec,) = rig.sim.faults.specs
    assert spec.kind == "dropout" and spec.duration_s == pytest.approx((t_ok - t_off) * 1e-6, abs=0.02)


def test_a_new_type_replaces_the_units_earlier_one(rig):
    rig.run(0.5)
    rig.inject(U["mag"], T["off"])
    rig.inject(U["mag"], T["wrong"])
    t = rig.sim.t_us
    rig.run(0.5)
    assert len(samples(rig.since(t), "mag")) >= 45  # no longer off, 100 Hz
    assert [s.kind for s in rig.sim.faults.specs if s.active(rig.sim.t_us)] == ["bias"]


def test_end_splits_a_fault_on_every_motor():
    r = Rig()
    try:
        r.sim.inject_fault(FaultSpec(unit="motor", kind="efficiency", value=0.5))
        r.run(0.1)
        assert r.inject(U["motor"], T["ok"], 2)[0].result == m2.MAV_RESULT_ACCEPTED
        r.run(0.1)
        active = sorted(s.instance for s in r.sim.faults.specs if s.active(r.sim.t_us))
        assert active == [1, 3, 4]
        a5 = r.sim.vehicle.A5
        healthy = r.sim.faults._a5
        chan = r.sim.airframe.channel_map
        assert a5[0, int(chan[1])] == healthy[0, int(chan[1])]
        assert a5[0, int(chan[0])] == pytest.approx(0.5 * healthy[0, int(chan[0])])
    finally:
        r.close()


def test_intermittent_kind_alternates_halves_of_its_period():
    r = Rig(enabled=False)
    try:
        r.sim.inject_fault(FaultSpec(unit="baro", kind="intermittent", start_s=1.0, value=0.4))
        r.run(3.0)
        per_slot = {}
        for t, row in r.rows:
            if t > 1_000_000 and row.baro is not None:
                slot = ((t - 1_000_000) // 200_000) % 2
                per_slot[slot] = per_slot.get(slot, 0) + 1
        assert per_slot.get(1, 0) == 0 and per_slot[0] >= 45  # 2 s on of 50 Hz, with edge blocks
        with pytest.raises(ValueError, match="needs a value"):
            FaultSpec(unit="gps", kind="intermittent")
        with pytest.raises(ValueError, match="> 0"):
            FaultSpec(unit="gps", kind="intermittent", value=-1.0)
    finally:
        r.close()


# Motors, in flight --------------------------------------------------------------------------------


def test_motor_off_in_flight_spins_that_rotor_down_and_wrong_halves_its_thrust(rig):
    rig.run(2.0)
    rig.sim.autopilot.arm()
    rig.sim.autopilot.takeoff(3.0)
    rig.run(5.0)
    rotor = int(rig.sim.airframe.channel_map[0])
    omega0 = rig.sim.vehicle.omega_rad_s.copy()
    assert np.all(omega0 > 400.0)  # hovering
    healthy_thrust = rig.sim.vehicle.A5[0:4, :].copy()
    ack, got = rig.inject(U["motor"], T["wrong"], 2)
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    assert "CMD_INJECT_FAILURE, motor 2 wrong (efficiency 0.5)" in texts(got)
    r2 = int(rig.sim.airframe.channel_map[1])
    np.testing.assert_allclose(rig.sim.vehicle.A5[0:4, r2], 0.5 * healthy_thrust[:, r2])
    rig.inject(U["motor"], T["ok"], 2)
    ack, got = rig.inject(U["motor"], T["off"], 1)
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    rig.run(0.5)
    omega = rig.sim.vehicle.omega_rad_s
    assert omega[rotor] < 0.5 * omega0[rotor]
    np.testing.assert_allclose(rig.sim.vehicle.A5[0:4, r2], healthy_thrust[:, r2])
    assert rig.inject(U["motor"], T["stuck"], 1)[0].result == m2.MAV_RESULT_UNSUPPORTED


# A real `mavsitl run` -----------------------------------------------------------------------------


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mavsitl_run_answers_inject_failure_from_a_ground_station(tmp_path):
    gs = GroundStation()
    port = _free_udp_port()
    args = [sys.executable, "-m", "mavsitl.cli", "run", "--airframe", "quad_x", "--speed", "4", "--no-zenoh",
            "--gcs-udp", f"127.0.0.1:{gs.port}:{port}"]
    try:
        with process(args) as p:
            read_line(p, 60.0)
            gs.vehicle_addr = ("127.0.0.1", port)
            deadline = time.monotonic() + 60.0
            while not of_type(gs.drain(), "HEARTBEAT"):
                assert time.monotonic() < deadline and p.poll() is None, "no heartbeat"
                time.sleep(0.05)

            def command(unit, ftype):
                gs.send(gs.mav.command_long_encode(1, 1, m2.MAV_CMD_INJECT_FAILURE, 0, unit, ftype, 0,
                                                   0, 0, 0, 0))
                end = time.monotonic() + 5.0
                got = []
                while time.monotonic() < end:
                    got += gs.drain()
                    acks = [m for m in of_type(got, "COMMAND_ACK") if m.command == m2.MAV_CMD_INJECT_FAILURE]
                    if acks:
                        return acks[0].result, got
                    time.sleep(0.01)
                raise AssertionError("no COMMAND_ACK")

            assert command(4, 1)[0] == m2.MAV_RESULT_DENIED
            gs.send(enable(gs))
            time.sleep(0.3)
            result, got = command(4, 1)
            assert result == m2.MAV_RESULT_ACCEPTED
            time.sleep(3.0)  # 12 simulated s at --speed 4
            gs.drain()
            time.sleep(2.0)
            fixes = {m.fix_type for m in of_type(gs.drain(), "GPS_RAW_INT")}
            assert fixes == {m2.GPS_FIX_TYPE_NO_FIX}
            assert command(999, 1)[0] == m2.MAV_RESULT_UNSUPPORTED
            assert command(math.nan, 1)[0] == m2.MAV_RESULT_DENIED
            assert command(4, 0)[0] == m2.MAV_RESULT_ACCEPTED
            assert p.poll() is None
    finally:
        gs.close()
