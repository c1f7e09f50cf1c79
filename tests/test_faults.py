"""Injected faults change exactly what they name: twin flights of one seed, one with the fault."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavsitl import config
from mavsitl.engine.faults import FaultSpec, build_fault
from mavsitl.engine.simulator import Simulator
from mavsitl.sensors.atmosphere import pressure_altitude_m

SENSORS = ("imu", "mag", "baro", "gps")


def _hovering(seed: int = 3, params: dict | None = None) -> Simulator:
    sim = Simulator.from_options(airframe="iris", seed=seed, log_rate_hz=0, params=params)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=60_000_000)
    ap.takeoff(10.0)
    ap.arm()
    sim.run_for(8.0)
    return sim


def _fields(sample) -> dict:
    if sample is None:
        return {}
    return {k: np.asarray(getattr(sample, k), dtype=float).copy() for k in sample.__slots__}


def _twins(spec_at, blocks: int = 50):
    """Readings of each block of a faulted flight and its healthy twin, from the fault's start on."""
    a, b = _hovering(), _hovering()
    t0 = a.t_s + 0.1
    spec = spec_at(t0)
    b.inject_fault(spec)
    got_a, got_b = [], []
    a.on_step.append(lambda s: got_a.append(s.readings))
    b.on_step.append(lambda s: got_b.append(s.readings))
    a.run_for(0.1)
    b.run_for(0.1)
    assert all(_same(x, y) for x, y in zip(got_a, got_b, strict=True)), "differs before its start"
    got_a.clear()
    got_b.clear()
    # One block only: after it the autopilot reacts and the flights part.
    a.run(until_us=a.t_us + 4000 * blocks)
    b.run(until_us=b.t_us + 4000 * blocks)
    return a, b, got_a, got_b, spec


def _same(x, y) -> bool:
    return all(_eq(getattr(x, n), getattr(y, n)) for n in SENSORS)


def _eq(p, q) -> bool:
    if p is None or q is None:
        return p is q
    fp, fq = _fields(p), _fields(q)
    return fp.keys() == fq.keys() and all(np.array_equal(fp[k], fq[k]) for k in fp)


def _only(named: str, a_readings, b_readings) -> None:
    """At the fault's first block, only the named sensor's reading differs."""
    ra, rb = a_readings[0], b_readings[0]
    for n in SENSORS:
        if n != named:
            assert _eq(getattr(ra, n), getattr(rb, n)), f"{n} changed too"


def test_a_gps_bias_moves_the_fix_by_the_vector_and_nothing_else():
    jump = (50.0, -20.0, 5.0)
    a, b, ra, rb, _ = _twins(lambda t: FaultSpec(unit="gps", kind="bias", start_s=t, vector=jump), blocks=30)
    from mavsitl.geodesy import LocalFrame

    frame = LocalFrame(a.home)
    pairs = [(x.gps, y.gps) for x, y in zip(ra, rb, strict=True) if x.gps is not None]
    assert pairs
    first = next(i for i, r in enumerate(ra) if r.gps is not None)
    _only("gps", ra[first:], rb[first:])
    for x, y in pairs[:1]:
        d = np.subtract(frame.to_ned(y.lat_deg, y.lon_deg, y.alt_msl_m), frame.to_ned(x.lat_deg, x.lon_deg,
                                                                                        x.alt_msl_m))
        assert d == pytest.approx([50.0, -20.0, 5.0], abs=1e-6)
        assert np.array_equal(x.vel_ned_m_s, y.vel_ned_m_s) and x.eph_m == y.eph_m


def test_a_baro_bias_adds_its_metres_to_the_pressure_altitude():
    a, b, ra, rb, _ = _twins(lambda t: FaultSpec(unit="baro", kind="bias", start_s=t, value=20.0), blocks=20)
    first = next(i for i, r in enumerate(ra) if r.baro is not None)
    _only("baro", ra[first:], rb[first:])
    x, y = ra[first].baro, rb[first].baro
    assert y.pressure_alt_m - x.pressure_alt_m == pytest.approx(20.0, abs=1e-6)
    assert pressure_altitude_m(y.pressure_hPa * 100.0) == pytest.approx(y.pressure_alt_m, abs=1e-9)


@pytest.mark.parametrize("unit", ["mag", "baro", "gps"])
def test_a_dropout_delivers_nothing_of_that_sensor(unit):
    a, b, ra, rb, _ = _twins(lambda t: FaultSpec(unit=unit, kind="dropout", start_s=t), blocks=40)
    assert any(getattr(r, unit) is not None for r in ra)
    assert all(getattr(r, unit) is None for r in rb)
    _only(unit, ra, rb)


def test_a_stuck_magnetometer_repeats_its_last_healthy_field():
    a, b, ra, rb, _ = _twins(lambda t: FaultSpec(unit="mag", kind="stuck", start_s=t), blocks=40)
    got = [r.mag.field_frd_gauss for r in rb if r.mag is not None]
    assert len(got) >= 5 and all(np.array_equal(g, got[0]) for g in got)
    assert not all(np.array_equal(r.mag.field_frd_gauss, got[0]) for r in ra if r.mag is not None)


def test_gyro_noise_scales_the_per_sample_sigma_by_k():
    """k = 5: the faulted twin's gyro minus the healthy one's (the same samples underneath) is
    √(k² − 1)·σ_gyro times the faults' own generator's normals, so the total σ is k·σ_gyro; the
    accelerometer is untouched."""
    k = 5.0
    a, b, ra, rb, _ = _twins(lambda t: FaultSpec(unit="gyro", kind="noise", start_s=t, value=k), blocks=1)
    sim = Simulator.from_options(airframe="iris")
    g = sim.sensor_config.imu
    sigma = g.gyro.noise_density_rad_s_per_sqrt_Hz * math.sqrt(g.rate_hz)
    d = rb[0].imu.gyro_frd_rad_s - ra[0].imu.gyro_frd_rad_s
    assert np.array_equal(rb[0].imu.accel_frd_m_s2, ra[0].imu.accel_frd_m_s2)
    assert np.all(np.abs(d) > 0)
    from mavsitl.engine.faults import FAULT_STREAM

    rng = np.random.default_rng([3, FAULT_STREAM]).spawn(1)[0]  # the first fault's own stream
    extra = math.sqrt(k * k - 1) * sigma * rng.standard_normal(3)
    assert d == pytest.approx(extra, rel=1e-9)


def test_a_motor_off_draws_no_current_and_coasts_down_on_its_drag():
    """Open circuit: I_zzm Ω̇ = −d Ω², so Ω(t) = Ω0 / (1 + d Ω0 t / I_zzm) exactly (no braking). The
    autopilot's failure action is off (COM_ACT_FAIL_ACT 0, PX4's default): on this quad it would
    terminate 0.1 s in and stop the other motors too."""
    sim = _hovering(params={"COM_ACT_FAIL_ACT": 0})
    sim.inject_fault(FaultSpec(unit="motor", kind="off", start_s=sim.t_s, instance=1))
    sim.run_for(0.004)  # the block that applies it
    rotor = int(sim.airframe.channel_map[0])
    om0, t0 = float(sim.vehicle.omega_rad_s[rotor]), sim.t_s
    sim.run_for(0.5)
    af = sim.airframe
    want = om0 / (1.0 + af.drag_coeff_N_m_s2 * om0 * (sim.t_s - t0) / af.rotor_inertia)
    assert sim.vehicle.omega_rad_s[rotor] == pytest.approx(want, rel=1e-6)
    assert sim.vehicle.current_A[rotor] == 0.0
    assert np.all(sim.vehicle.current_A[np.arange(af.n_rotors) != rotor] > 0.0)
    sim.close()


def test_motor_efficiency_scales_that_rotors_thrust_torque_and_load_only():
    sim = _hovering()
    healthy = sim.vehicle.A5.copy()
    sim.inject_fault(FaultSpec(unit="motor", kind="efficiency", start_s=sim.t_s, instance=2, value=0.6))
    sim.run_for(0.01)
    rotor = int(sim.airframe.channel_map[1])
    want = healthy.copy()
    want[0:4, rotor] *= 0.6
    want[5, rotor] = 0.6
    assert np.array_equal(sim.vehicle.A5, want)
    sim.close()


def test_a_lost_propeller_lets_its_motor_run_up_to_its_no_load_speed():
    """No propeller, no load: at a constant voltage v the motor settles at Ω = v / K_e with no current
    (eq. 31 with d = 0), and the rotor gives no thrust."""
    from mavsitl.physics.airframe import load_airframe
    from mavsitl.physics.model import Vehicle

    af = load_airframe("iris")
    v = Vehicle(af, level="full")
    v.reset(p_ned_m=(0, 0, -500.0), omega_rad_s=af.hover_rotor_speed_rad_s)
    v.A5[0:4, 0] = 0.0
    v.A5[5, 0] = 0.0
    volts = np.full(4, 0.7 * af.motor.max_voltage_V)
    v.set_voltages(volts)
    v.step(3000)
    assert v.omega_rad_s[0] == pytest.approx(volts[0] / af.motor.back_emf_constant_V_s_rad, rel=1e-4)
    assert abs(v.current_A[0]) < 1e-2 * abs(v.current_A[1])


def test_a_fault_with_a_duration_ends():
    sim = _hovering()
    healthy = sim.vehicle.A5.copy()
    sim.inject_fault(FaultSpec(unit="motor", kind="efficiency", start_s=sim.t_s, duration_s=0.2, instance=1,
                               value=0.5))
    sim.run_for(0.1)
    assert not np.array_equal(sim.vehicle.A5, healthy)
    sim.run_for(0.2)
    assert np.array_equal(sim.vehicle.A5, healthy)
    sim.close()


def test_gps_jamming_grows_eph_and_loses_the_fix():
    a, b, ra, rb, spec = _twins(lambda t: FaultSpec(unit="gps", kind="jamming", start_s=t, value=2.0),
                                blocks=4000)  # 16 s: 10 satellites lose 8
    fixes = [(r.gps.t_us, r.gps) for r in rb if r.gps is not None]
    healthy = {r.gps.t_us: r.gps for r in ra if r.gps is not None}
    for t_us, g in fixes:
        since = max(0.0, t_us * 1e-6 - spec.start_s)
        h = healthy.get(t_us)
        if h is None:
            continue
        assert g.eph_m == pytest.approx(h.eph_m + 2.0 * since, abs=1e-9)
        assert g.satellites_visible == max(0, h.satellites_visible - int(since // 2.0))
        assert (g.fix_type == 1) == (g.satellites_visible < 4)
    assert fixes[-1][1].fix_type == 1  # GPS_FIX_TYPE_NO_FIX


def test_a_failed_cell_drops_the_pack_voltage_by_its_share():
    from mavsitl.physics.battery import Battery, spec_for_airframe

    sim = Simulator.from_options(airframe="iris", seed=3, log_rate_hz=0,
                                 battery=Battery(spec_for_airframe(11.1)))
    sim.run_for(1.0)
    v_ocv = sim.battery.open_circuit_V()
    sim.inject_fault(FaultSpec(unit="battery", kind="cell", start_s=sim.t_s, value=1))
    sim.run_for(0.01)
    assert sim.battery.open_circuit_V() == pytest.approx(v_ocv * 2 / 3, rel=1e-3)
    sim.close()


def test_bad_fault_tables_are_refused_naming_the_field():
    with pytest.raises(config.ConfigError, match=r"'kind': a motor fault is one of off, efficiency"):
        build_fault({"unit": "motor", "kind": "stuck"}, file="s.toml")
    with pytest.raises(config.ConfigError, match=r"fault\.unit"):
        build_fault({"unit": "rudder", "kind": "off"}, file="s.toml")
    with pytest.raises(config.ConfigError, match="efficiency is in"):
        build_fault({"unit": "motor", "kind": "efficiency", "value": 1.5}, file="s.toml")
    with pytest.raises(config.ConfigError, match="needs a value"):
        build_fault({"unit": "gps", "kind": "delay"}, file="s.toml")
    sim = Simulator.from_options(airframe="iris")
    with pytest.raises(ValueError, match="4 motors, got motor 6"):
        sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=6))
    with pytest.raises(ValueError, match="battery model"):
        sim.inject_fault(FaultSpec(unit="battery", kind="cell", value=1))


def test_a_stuck_sensor_from_the_start_holds_its_first_sample():
    sim = Simulator.from_options(airframe="iris", seed=3, log_rate_hz=0)
    sim.inject_fault(FaultSpec(unit="gyro", kind="stuck"))
    got = []
    sim.on_step.append(lambda s: got.append(s.readings.imu.gyro_frd_rad_s.copy()))
    sim.run_for(0.5)
    assert len(got) == 125 and all(np.array_equal(g, got[0]) for g in got)


def test_a_baro_delay_delivers_every_sample_in_order_late_by_its_value_then_goes_live():
    a, b, ra, rb, spec = _twins(lambda t: FaultSpec(unit="baro", kind="delay", start_s=t, duration_s=1.0,
                                                    value=0.1), blocks=400)
    t0_us = round(spec.start_s * 1e6)
    healthy = [(i, r.baro.t_us) for i, r in enumerate(ra) if r.baro is not None]
    late = [(i, r.baro.t_us) for i, r in enumerate(rb) if r.baro is not None]
    # While delayed (the twins' flights part after the first block: compare stamps with the block).
    during = [(i, t) for i, t in late if (i + 1) * 4000 + t0_us < t0_us + 1_000_000]
    stamps = [t for _, t in during]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    for i, t in during[1:]:
        block_end_us = t0_us + (i + 1) * 4000
        assert 100_000 <= block_end_us - t < 100_000 + 4000  # 0.1 s late, to the block
    assert len(during) >= 0.9 * 50 * 0.9  # 50 Hz for ~0.9 s: none lost
    # After the end: live again (stamps within one block of the delivery).
    after = [(i, t) for i, t in late if t0_us + (i + 1) * 4000 > t0_us + 1_100_000]
    assert after and all(t0_us + (i + 1) * 4000 - t < 4000 + 1 for i, t in after)
    del healthy


def test_a_battery_fault_of_every_cell_is_refused():
    from mavsitl.physics.battery import Battery, spec_for_airframe

    sim = Simulator.from_options(airframe="iris", battery=Battery(spec_for_airframe(11.1)))
    with pytest.raises(ValueError, match="3 cells; 3 cannot fail"):
        sim.inject_fault(FaultSpec(unit="battery", kind="cell", value=3))


def _fault_stream(n: int = 1) -> np.random.Generator:
    """The n-th injected fault's own generator in a _twins flight (seed 3)."""
    from mavsitl.engine.faults import FAULT_STREAM

    return np.random.default_rng([3, FAULT_STREAM]).spawn(n)[n - 1]


def _ned(frame, g) -> np.ndarray:
    return np.array(frame.to_ned(g.lat_deg, g.lon_deg, g.alt_msl_m))


def test_gps_noise_adds_k_times_the_white_sigma_to_position_and_velocity_and_keeps_eph():
    """k = 4: at the first fix the faulted twin's position and velocity minus the healthy one's are
    √(k² − 1)·σ (the configured white σ per axis, N E D) times the fault's own normals, so the total
    white σ is k·σ; eph/epv and the other sensors are untouched."""
    from mavsitl.geodesy import LocalFrame

    k = 4.0
    a, b, ra, rb, _ = _twins(lambda t: FaultSpec(unit="gps", kind="noise", start_s=t, value=k), blocks=30)
    first = next(i for i, r in enumerate(ra) if r.gps is not None)
    _only("gps", ra[first:], rb[first:])
    x, y = ra[first].gps, rb[first].gps
    g = a.sensor_config.gps
    sigma = np.array([g.horizontal_noise_sigma_m, g.horizontal_noise_sigma_m, g.vertical_noise_sigma_m,
                      g.horizontal_velocity_noise_sigma_m_s, g.horizontal_velocity_noise_sigma_m_s,
                      g.vertical_velocity_noise_sigma_m_s])
    want = math.sqrt(k * k - 1) * sigma * _fault_stream().standard_normal(6)
    frame = LocalFrame(a.home)
    assert _ned(frame, y) - _ned(frame, x) == pytest.approx(want[:3], abs=1e-6)
    assert y.vel_ned_m_s - x.vel_ned_m_s == pytest.approx(want[3:], abs=1e-12)
    assert y.ground_speed_m_s == pytest.approx(math.hypot(*y.vel_ned_m_s[:2]), rel=1e-12)
    assert (y.eph_m, y.epv_m, y.fix_type) == (x.eph_m, x.epv_m, x.fix_type)


def test_gps_jamming_moves_the_first_fix_by_the_wander_at_its_grown_sigma():
    """At the first jammed fix the twins' truth is still one: the faulted fix minus the healthy one
    is σ·x, x the wander's stationary draw from the fault's own generator and σ = √((eph² − eph₀²)/2)
    N and E, √(epv² − epv₀²) D; the velocity moves by σ·x'."""
    from mavsitl.engine.faults import JAMMING_WANDER_TIME_S
    from mavsitl.geodesy import LocalFrame

    a, b, ra, rb, spec = _twins(lambda t: FaultSpec(unit="gps", kind="jamming", start_s=t, value=3.0),
                                blocks=30)
    first = next(i for i, r in enumerate(ra) if r.gps is not None)
    _only("gps", ra[first:], rb[first:])
    x, y = ra[first].gps, rb[first].gps
    since = x.t_us * 1e-6 - spec.start_s
    assert since > 0
    eph, epv = x.eph_m + 3.0 * since, x.epv_m + 3.0 * since
    assert (y.eph_m, y.epv_m) == pytest.approx((eph, epv), abs=1e-12)
    sig = np.array([math.sqrt((eph**2 - x.eph_m**2) / 2)] * 2 + [math.sqrt(epv**2 - x.epv_m**2)])
    z = _fault_stream().standard_normal((3, 2)) * (1.0, 1.0 / JAMMING_WANDER_TIME_S)
    frame = LocalFrame(a.home)
    assert _ned(frame, y) - _ned(frame, x) == pytest.approx(sig * z[:, 0], abs=1e-6)
    assert y.vel_ned_m_s - x.vel_ned_m_s == pytest.approx(sig * z[:, 1], abs=1e-12)


def test_a_jammed_fix_is_as_far_off_as_the_eph_and_epv_it_reports():
    """The GPS model's own error (DRMS eph₀ = 0.43 m) plus the wander, over the first 60 s of jamming
    at 0.5 m/s (eph from 0.43 to 30.4 m), 128 receivers each with their own streams, truth fixed: the
    RMS over the window of the horizontal error in units of the eph each fix reports is 1, and of the
    vertical one in units of epv, within 10 % (the estimate's own 1σ, from 4 × 128 receivers: 3 %
    horizontally, 1.6 % vertically; the wander is correlated over 2τ = 10 s). The velocity error is
    the wander's rate: its RMS in units of √(eph² − eph₀²)/τ is 1 as well."""
    from types import SimpleNamespace

    from mavsitl.engine.faults import FAULT_STREAM, JAMMING_WANDER_TIME_S, Faults
    from mavsitl.geodesy import LocalFrame
    from mavsitl.sensors.models import Gps
    from mavsitl.sensors.samples import SensorReadings

    sim = Simulator.from_options(airframe="iris", seed=3, log_rate_hz=0)
    frame = LocalFrame(sim.home)
    truth = SimpleNamespace(p_ned_m=np.array([3.0, -4.0, -10.0]), v_ned_m_s=np.array([1.0, 0.5, 0.0]))
    spec = FaultSpec(unit="gps", kind="jamming", start_s=0.0, value=0.5)
    cfg = sim.sensor_config.gps
    h2, v2, dv2 = [], [], []
    for r in range(128):
        gps = Gps(cfg, np.random.default_rng([r, 1]), frame)
        faults = Faults(sim, np.random.default_rng([r, FAULT_STREAM]))
        faults.inject(spec)
        for k in range(1, 601):
            t_us = k * 100_000
            faults.update(t_us)
            healthy = gps.measure(k, t_us, truth)
            got = faults.readings(SensorReadings(gps=healthy), t_us).gps
            e = _ned(frame, got) - truth.p_ned_m
            h2.append((e[0] ** 2 + e[1] ** 2) / got.eph_m**2)
            v2.append(e[2] ** 2 / got.epv_m**2)
            dv = got.vel_ned_m_s - healthy.vel_ned_m_s
            wander_rate_m_s = math.sqrt(got.eph_m**2 - healthy.eph_m**2) / JAMMING_WANDER_TIME_S
            dv2.append((dv[0] ** 2 + dv[1] ** 2) / wander_rate_m_s**2)
    assert math.sqrt(np.mean(h2)) == pytest.approx(1.0, abs=0.10)
    assert math.sqrt(np.mean(v2)) == pytest.approx(1.0, abs=0.10)
    assert math.sqrt(np.mean(dv2)) == pytest.approx(1.0, abs=0.10)
    sim.close()


@pytest.mark.parametrize("unit", ["accel", "gyro"])
def test_an_accel_or_gyro_delay_delays_the_whole_imu_sample(unit):
    """0.1 s = 25 blocks: block i gets the IMU sample taken 25 blocks before, both of its vectors
    (the gyro and the accelerometer are one sample); before the first one is due it gets the last
    live sample again, as the engine does for an IMU slower than the block; afterwards live again."""
    a, b, ra, rb, spec = _twins(lambda t: FaultSpec(unit=unit, kind="delay", start_s=t, duration_s=0.5,
                                                    value=0.1), blocks=200)
    _only("imu", ra, rb)
    lag = 25
    for i in range(lag):
        assert rb[i].imu.t_us == ra[0].imu.t_us - 4000  # the last sample before the fault
    # Block `lag` delivers what was sampled at the fault's first block, when the twins were one.
    assert rb[lag].imu.t_us == ra[0].imu.t_us
    assert np.array_equal(rb[lag].imu.gyro_frd_rad_s, ra[0].imu.gyro_frd_rad_s)
    assert np.array_equal(rb[lag].imu.accel_frd_m_s2, ra[0].imu.accel_frd_m_s2)
    end = round(0.5e6 / 4000)
    for i in range(lag, end):
        assert rb[i].imu.t_us == ra[i].imu.t_us - 100_000
    for i in range(end, 200):
        assert rb[i].imu.t_us == ra[i].imu.t_us


def test_a_mag_delay_delivers_every_sample_late_by_its_value_and_touches_nothing_else():
    a, b, ra, rb, spec = _twins(lambda t: FaultSpec(unit="mag", kind="delay", start_s=t, value=0.2),
                                blocks=150)
    _only("mag", ra, rb)
    healthy = [r.mag.t_us for r in ra if r.mag is not None]
    late = [(i, r.mag) for i, r in enumerate(rb) if r.mag is not None]
    assert all(r.mag is None for r in rb[:50])  # nothing due for the first 0.2 s = 50 blocks
    # The first late one is the first sample of the fault, when the twins were still one.
    first = next(r.mag for r in ra if r.mag is not None)
    assert late[0][1].t_us == first.t_us and np.array_equal(late[0][1].field_frd_gauss, first.field_frd_gauss)
    stamps = [m.t_us for _, m in late]
    assert stamps == healthy[:len(stamps)]  # every sample, in order, none lost
    for i, m in late:
        assert ra[i].mag is not None and m.t_us == ra[i].mag.t_us - 200_000
