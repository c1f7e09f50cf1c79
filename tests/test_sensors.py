"""Sensor models against analytic values, reference values of the WMM/ISA/WGS-84 and statistics.

Reference values (WMM-2025 via pygeomag 1.1.0, date 2026.0, PX4's default home 47.397742 N,
8.545594 E, 488 m): strength 0.48363690534513 G, declination 3.54675449939230°, inclination
63.52030998555362°, B_NED = (0.215231256, 0.013340406, 0.432899753) G.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pymap3d
import pytest
from scipy.spatial.transform import Rotation

from mavsitl.frames import quat_from_euler
from mavsitl.geodesy import Home
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.model import Vehicle
from mavsitl.sensors import atmosphere
from mavsitl.sensors.config import SensorConfig
from mavsitl.sensors.magfield import MagneticFieldModel
from mavsitl.sensors.suite import SensorSuite

G = 9.80665
WMM_STRENGTH_G = 0.48363690534513404
WMM_DECLINATION_DEG = 3.5467544993923035
WMM_INCLINATION_DEG = 63.520309985553624


@dataclasses.dataclass
class Truth:
    """A hand-set truth state with the Vehicle's attribute names."""

    t_us: int = 0
    p_ned_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    v_ned_m_s: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    a_ned_m_s2: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    q_nb_wxyz: np.ndarray = dataclasses.field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    w_frd_rad_s: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    wdot_frd_rad_s2: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))


def cfg_with(cfg: SensorConfig | None = None, **sections) -> SensorConfig:
    """SensorConfig with fields replaced per section: cfg_with(imu=dict(rate_hz=100), ...)."""
    cfg = cfg or SensorConfig()
    repl = {}
    for name, fields in sections.items():
        sec = getattr(cfg, name)
        sub = {k: dataclasses.replace(getattr(sec, k), **v) for k, v in fields.items() if isinstance(v, dict)}
        flat = {k: v for k, v in fields.items() if not isinstance(v, dict)}
        repl[name] = dataclasses.replace(sec, **sub, **flat)
    return dataclasses.replace(cfg, **repl)


def quiet() -> SensorConfig:
    """Every error source off: readings are the exact truth transforms."""
    return cfg_with(
        imu=dict(accel=dict(noise_density_m_s2_per_sqrt_Hz=0.0, bias_random_walk_m_s3_per_sqrt_Hz=0.0),
                 gyro=dict(noise_density_rad_s_per_sqrt_Hz=0.0, bias_random_walk_rad_s2_per_sqrt_Hz=0.0)),
        mag=dict(noise_density_gauss_per_sqrt_Hz=0.0, bias_random_walk_gauss_per_s_per_sqrt_Hz=0.0),
        baro=dict(pressure_noise_sigma_Pa=0.0, bias_sigma_Pa=0.0),
        gps=dict(horizontal_drift_sigma_m=0.0, vertical_drift_sigma_m=0.0, horizontal_noise_sigma_m=0.0,
                 vertical_noise_sigma_m=0.0, horizontal_velocity_noise_sigma_m_s=0.0,
                 vertical_velocity_noise_sigma_m_s=0.0),
    )


def white_only(cfg: SensorConfig | None = None) -> SensorConfig:
    return cfg_with(cfg, imu=dict(accel=dict(bias_random_walk_m_s3_per_sqrt_Hz=0.0),
                                  gyro=dict(bias_random_walk_rad_s2_per_sqrt_Hz=0.0)),
                    mag=dict(bias_random_walk_gauss_per_s_per_sqrt_Hz=0.0), baro=dict(bias_sigma_Pa=0.0))


def only(cfg: SensorConfig, *names: str) -> SensorConfig:
    return cfg_with(cfg, **{n: dict(enabled=n in names) for n in ("imu", "mag", "baro", "gps")})


def suite_for(cfg: SensorConfig, seed: int = 1, home: Home = Home()) -> SensorSuite:  # noqa: B008
    return SensorSuite(cfg, np.random.default_rng(seed), home, G)


def first(suite: SensorSuite, truth, kind: str):
    r = suite.update(truth)
    s = getattr(r, kind)
    assert s is not None, f"no {kind} sample at t = {truth.t_us}"
    return s


def collect(suite: SensorSuite, truth, kind: str, n: int):
    """n samples of one sensor, following the simulator protocol (jump to each next event)."""
    out = []
    while len(out) < n:
        truth.t_us = suite.next_event_us()
        s = getattr(suite.update(truth), kind)
        if s is not None:
            out.append(s)
    return out


def oadev(rate: np.ndarray, dt_s: float, m: int) -> float:
    """Overlapping Allan deviation of a rate signal at τ = m·dt."""
    theta = np.concatenate([[0.0], np.cumsum(rate) * dt_s])
    d = theta[2 * m:] - 2 * theta[m:-m] + theta[: -2 * m]
    return math.sqrt(np.mean(d * d) / (2 * (m * dt_s) ** 2))


# IMU -------------------------------------------------------------------------------------------

def test_accelerometer_level_at_rest_reads_minus_g_within_3_sigma():
    cfg = only(white_only(), "imu")
    suite = suite_for(cfg)
    acc = np.array([s.accel_frd_m_s2 for s in collect(suite, Truth(), "imu", 2500)])
    sigma = cfg.imu.accel.noise_density_m_s2_per_sqrt_Hz * math.sqrt(cfg.imu.rate_hz)
    assert np.all(np.abs(acc.mean(axis=0) - [0, 0, -G]) < 3 * sigma / math.sqrt(len(acc)))
    assert acc.std(axis=0) == pytest.approx([sigma] * 3, rel=0.05)


def test_accelerometer_on_a_real_vehicle_at_rest_and_in_free_fall():
    af = load_airframe("iris")
    veh = Vehicle(af)
    veh.step(4)  # on the ground, motors off: a = 0
    suite = SensorSuite(quiet(), np.random.default_rng(0), Home(), af.gravity_m_s2, start_us=veh.t_us)
    np.testing.assert_allclose(first(suite, veh, "imu").accel_frd_m_s2, [0, 0, -af.gravity_m_s2], atol=1e-12)
    veh.reset(p_ned_m=(0.0, 0.0, -100.0))
    veh.step(4)  # released at rest: falling at 4 cm/s, level, motors off
    suite = SensorSuite(quiet(), np.random.default_rng(0), Home(), af.gravity_m_s2, start_us=veh.t_us)
    # In free fall the accelerometer feels only the air: the body's quadratic drag on the fall
    # (the rotors are still, so no rotor drag), f_z = −c_z·|v_z|·v_z / m.
    vz = float(veh.v_ned_m_s[2])
    drag_z = -af.drag.quadratic_N_per_m2_s2[2] * abs(vz) * vz / af.mass_kg
    assert 0 < vz < 0.05 and drag_z < 0
    np.testing.assert_allclose(first(suite, veh, "imu").accel_frd_m_s2, [0, 0, drag_z], atol=1e-9)


def test_accelerometer_nose_up_and_free_fall_exact():
    suite = suite_for(quiet())
    up = Truth(q_nb_wxyz=quat_from_euler(0.0, math.pi / 2, 0.0))
    np.testing.assert_allclose(first(suite, up, "imu").accel_frd_m_s2, [G, 0, 0], atol=1e-9)
    fall = Truth(t_us=4000, a_ned_m_s2=np.array([0, 0, G]), q_nb_wxyz=quat_from_euler(0.3, -0.2, 1.0))
    np.testing.assert_allclose(first(suite, fall, "imu").accel_frd_m_s2, [0, 0, 0], atol=1e-12)


def test_gyro_white_noise_sigma_and_allan_deviation_at_1_s():
    cfg = only(white_only(), "imu")
    suite = suite_for(cfg, seed=11)
    truth = Truth(w_frd_rad_s=np.array([0.1, -0.2, 0.3]))
    gyro = np.array([s.gyro_frd_rad_s for s in collect(suite, truth, "imu", 100_000)]) - truth.w_frd_rad_s
    n_density = cfg.imu.gyro.noise_density_rad_s_per_sqrt_Hz
    dt = 1.0 / cfg.imu.rate_hz
    assert gyro.std(axis=0) == pytest.approx([n_density / math.sqrt(dt)] * 3, rel=0.03)
    for axis in range(3):
        # White rate noise: σ_A(τ) = N/√τ, so N itself at τ = 1 s.
        assert oadev(gyro[:, axis], dt, int(1.0 / dt)) == pytest.approx(n_density, rel=0.10)


def test_gyro_bias_random_walk_gives_allan_slope_plus_half():
    # 100× the ADIS16448 random walk so that it dominates the white part from τ ≈ 0.2 s on.
    k_rw = 100 * 3.8785e-5
    cfg = only(cfg_with(imu=dict(gyro=dict(bias_random_walk_rad_s2_per_sqrt_Hz=k_rw,
                                           bias_correlation_time_s=math.inf))), "imu")
    suite = suite_for(cfg, seed=5)
    # The samples are truth + these error rows (checked below), so analyse the rows directly.
    dt = suite.imu.dt_s
    err = suite.imu.gyro_errors.generate(1_000_000)
    taus = np.geomspace(2.0, 40.0, 8)
    adev = [oadev(err[:, 0], dt, int(round(t / dt))) for t in taus]
    slope = np.polyfit(np.log(taus), np.log(adev), 1)[0]
    assert slope == pytest.approx(0.5, abs=0.1)
    assert adev[0] == pytest.approx(k_rw * math.sqrt(taus[0] / 3), rel=0.25)
    # The sensor path adds exactly those rows to the truth.
    suite2 = suite_for(cfg, seed=5)
    rows = suite2.imu.gyro_errors.generate(5)
    suite3 = suite_for(cfg, seed=5)
    got = np.array([s.gyro_frd_rad_s for s in collect(suite3, Truth(), "imu", 5)])
    np.testing.assert_array_equal(got, rows)


def test_lever_arm_reads_the_centripetal_term():
    w = 3.0
    cfg = cfg_with(quiet(), imu=dict(mount_position_frd_m=(0.1, 0.0, 0.0)))
    suite = suite_for(cfg)
    s = first(suite, Truth(w_frd_rad_s=np.array([0.0, 0.0, w])), "imu")
    np.testing.assert_allclose(s.accel_frd_m_s2, [-w * w * 0.1, 0.0, -G], rtol=0, atol=1e-9)
    np.testing.assert_allclose(s.gyro_frd_rad_s, [0, 0, w], atol=1e-15)


def test_imu_with_attitude_lever_arm_angular_acceleration_and_mount_rotation_vs_scipy():
    r_m = np.array([0.05, -0.08, 0.02])
    mount = (10.0, -20.0, 35.0)
    cfg = cfg_with(quiet(), imu=dict(mount_position_frd_m=tuple(r_m), mount_rpy_deg=mount))
    truth = Truth(a_ned_m_s2=np.array([1.0, -2.0, 0.5]), q_nb_wxyz=quat_from_euler(0.4, -0.7, 2.5),
                  w_frd_rad_s=np.array([0.7, -1.1, 2.0]), wdot_frd_rad_s2=np.array([3.0, 1.0, -2.0]))
    s = first(suite_for(cfg), truth, "imu")
    q = truth.q_nb_wxyz
    r_nb = Rotation.from_quat([q[1], q[2], q[3], q[0]])        # scipy is scalar-last
    r_bs = Rotation.from_euler("ZYX", mount[::-1], degrees=True)
    w, al = truth.w_frd_rad_s, truth.wdot_frd_rad_s2
    f_b = r_nb.inv().apply(truth.a_ned_m_s2 - [0, 0, G]) + np.cross(w, np.cross(w, r_m)) + np.cross(al, r_m)
    np.testing.assert_allclose(s.accel_frd_m_s2, r_bs.inv().apply(f_b), atol=1e-12)
    np.testing.assert_allclose(s.gyro_frd_rad_s, r_bs.inv().apply(w), atol=1e-12)


def test_imu_saturates_at_16_g_and_2000_deg_s():
    truth = Truth(a_ned_m_s2=np.array([300.0, 0, G]), w_frd_rad_s=np.array([0.0, -50.0, 0.0]))
    s = first(suite_for(quiet()), truth, "imu")
    assert s.accel_frd_m_s2[0] == pytest.approx(16 * G, abs=1e-12)
    assert s.gyro_frd_rad_s[1] == pytest.approx(-math.radians(2000), abs=1e-12)


# Magnetometer ----------------------------------------------------------------------------------

def test_mag_at_home_matches_the_wmm_reference_values():
    suite = suite_for(quiet())
    b = first(suite, Truth(), "mag").field_frd_gauss
    strength = np.linalg.norm(b)
    assert strength == pytest.approx(WMM_STRENGTH_G, abs=1e-6)
    assert math.degrees(math.atan2(b[1], b[0])) == pytest.approx(WMM_DECLINATION_DEG, abs=1e-6)
    assert math.degrees(math.atan2(b[2], math.hypot(b[0], b[1]))) == pytest.approx(WMM_INCLINATION_DEG,
                                                                                   abs=1e-6)
    np.testing.assert_allclose(suite.mag_reference_ned_gauss, b, atol=1e-12)
    assert suite.mag_reference.strength_gauss == pytest.approx(WMM_STRENGTH_G, abs=1e-12)


def test_mag_yaw_rotation_rotates_the_horizontal_field_the_other_way():
    suite = suite_for(quiet())
    b0 = first(suite, Truth(t_us=0), "mag").field_frd_gauss
    b90 = first(suite, Truth(t_us=10_000, q_nb_wxyz=quat_from_euler(0, 0, math.pi / 2)),
                "mag").field_frd_gauss
    ang = math.degrees(math.atan2(b90[1], b90[0]) - math.atan2(b0[1], b0[0]))
    assert ang == pytest.approx(-90.0, abs=1e-9)
    assert b90[2] == pytest.approx(b0[2], abs=1e-15)


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, 135.0, -100.0])
def test_magnetic_heading_is_true_yaw_minus_declination(yaw_deg):
    cfg = only(SensorConfig(), "mag")   # default noise and bias
    suite = suite_for(cfg, seed=int(yaw_deg) + 200)
    truth = Truth(q_nb_wxyz=quat_from_euler(0, 0, math.radians(yaw_deg)))
    b = np.mean([s.field_frd_gauss for s in collect(suite, truth, "mag", 1000)], axis=0)
    heading = math.degrees(math.atan2(-b[1], b[0]))
    err = (heading - (yaw_deg - WMM_DECLINATION_DEG) + 180) % 360 - 180
    assert abs(err) < 0.1


def test_mag_field_follows_the_vehicle_position():
    suite = suite_for(quiet())
    wmm = MagneticFieldModel()
    far = Truth(p_ned_m=np.array([200_000.0, -150_000.0, -3000.0]))
    b = first(suite, far, "mag").field_frd_gauss
    lat, lon, alt = pymap3d.ned2geodetic(*far.p_ned_m, 47.397742, 8.545594, 488.0)
    np.testing.assert_allclose(b, wmm.field(lat, lon, alt).ned_gauss, atol=1e-9)
    assert np.linalg.norm(b - suite.mag_reference_ned_gauss) > 0.005   # it really changed
    # Within field_update_distance_m (1 km) of the last evaluation the field is reused.
    near = Truth(t_us=10_000, p_ned_m=far.p_ned_m + [500.0, 0, 0])
    np.testing.assert_array_equal(first(suite, near, "mag").field_frd_gauss, b)


# Barometer -------------------------------------------------------------------------------------

def test_baro_isa_reference_points():
    suite = suite_for(quiet(), home=Home(47.397742, 8.545594, 0.0))
    s0 = first(suite, Truth(), "baro")
    assert s0.pressure_hPa == pytest.approx(1013.25, abs=1e-9)
    assert s0.temperature_degC == pytest.approx(15.0, abs=1e-9)
    s1 = first(suite, Truth(t_us=20_000, p_ned_m=np.array([0.0, 0.0, -1000.0])), "baro")
    assert s1.pressure_hPa == pytest.approx(898.75, abs=0.05)
    assert s1.temperature_degC == pytest.approx(8.5, abs=1e-9)
    assert s1.pressure_alt_m == pytest.approx(1000.0, abs=1e-6)
    # Gazebo's example at 488 m: 955.98 hPa, 11.83 °C.
    assert atmosphere.isa_pressure_Pa(488.0) / 100 == pytest.approx(955.98, abs=0.01)


def test_baro_temperature_offset_day():
    cfg = cfg_with(quiet(), baro=dict(temperature_offset_K=10.0))
    s = first(suite_for(cfg, home=Home(47.0, 8.0, 0.0)), Truth(p_ned_m=np.array([0, 0, -1000.0])), "baro")
    assert s.temperature_degC == pytest.approx(18.5, abs=1e-9)
    expected = 101325 * (1 - 0.0065 * 1000 / 298.15) ** atmosphere.EXPONENT
    assert s.pressure_hPa * 100 == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("alt_m", [-300.0, 0.0, 488.0, 3000.0, 10_999.0])
def test_pressure_altitude_round_trip(alt_m):
    assert atmosphere.pressure_altitude_m(atmosphere.isa_pressure_Pa(alt_m)) == pytest.approx(alt_m, abs=1e-6)


def test_baro_noise_sigma_matches_its_setting():
    cfg = only(cfg_with(baro=dict(pressure_noise_sigma_Pa=3.0, bias_sigma_Pa=0.0)), "baro")
    suite = suite_for(cfg, seed=9)
    p = np.array([s.pressure_hPa for s in collect(suite, Truth(), "baro", 20_000)]) * 100
    assert np.std(p) == pytest.approx(3.0, rel=0.03)
    assert np.mean(p) == pytest.approx(atmosphere.isa_pressure_Pa(488.0), abs=3 * 3.0 / math.sqrt(len(p)))


# GPS -------------------------------------------------------------------------------------------

def test_gps_1000_m_north_latitude_and_velocity():
    truth = Truth(p_ned_m=np.array([1000.0, 0.0, 0.0]), v_ned_m_s=np.array([-3.0, -4.0, 0.5]))
    suite = suite_for(cfg_with(quiet(), gps=dict(delay_s=0.0)))
    s = first(suite, truth, "gps")
    ref = pymap3d.ned2geodetic(1000.0, 0.0, 0.0, 47.397742, 8.545594, 488.0)
    assert abs(s.lat_deg - ref[0]) < 1e-9 and abs(s.lon_deg - ref[1]) < 1e-9
    assert s.alt_msl_m == pytest.approx(ref[2], abs=1e-6)
    np.testing.assert_allclose(s.vel_ned_m_s, truth.v_ned_m_s, atol=0)
    assert s.ground_speed_m_s == pytest.approx(5.0, abs=1e-12)
    assert s.course_deg == pytest.approx(math.degrees(math.atan2(-4, -3)) + 360, abs=1e-9)
    assert (s.fix_type, s.satellites_visible) == (3, 10)


def _run_every_ms(suite: SensorSuite, truth, until_us: int):
    """Call update at every 1 kHz physics step; collect (available_at_us, sample) per sensor."""
    out = {"imu": [], "mag": [], "baro": [], "gps": []}
    for t in range(0, until_us, 1000):
        truth.t_us = t
        r = suite.update(truth)
        for k in out:
            s = getattr(r, k)
            if s is not None:
                out[k].append((t, s))
    return out


def test_rates_counts_and_grid_over_10_s():
    out = _run_every_ms(suite_for(SensorConfig()), Truth(), 10_000_000)
    assert [t for t, _ in out["imu"]] == list(range(0, 10_000_000, 4000))
    assert all(s.t_us == 4000 * i for i, (_, s) in enumerate(out["imu"]))
    assert len(out["mag"]) == 1000 and len(out["baro"]) == 500
    gps_t = [s.t_us for _, s in out["gps"]]
    assert len(gps_t) == 100
    for sec in range(10):
        assert sum(sec * 1_000_000 <= t < (sec + 1) * 1_000_000 for t in gps_t) == 10


def test_calling_pattern_does_not_change_the_streams():
    a = _run_every_ms(suite_for(SensorConfig(), seed=4), Truth(), 2_000_000)
    suite = suite_for(SensorConfig(), seed=4)
    truth = Truth()
    b = {"imu": [], "mag": [], "baro": [], "gps": []}
    while suite.next_event_us() < 2_000_000:
        truth.t_us = suite.next_event_us()
        r = suite.update(truth)
        for k in b:
            if getattr(r, k) is not None:
                b[k].append((truth.t_us, getattr(r, k)))
    for k in a:
        assert [t for t, _ in a[k]] == [t for t, _ in b[k]]
        assert _values(x for _, x in a[k]) == _values(x for _, x in b[k])


def _values(samples) -> list[tuple]:
    out = []
    for s in samples:
        row = []
        for f in dataclasses.fields(s):
            v = getattr(s, f.name)
            row.extend(v.tolist() if isinstance(v, np.ndarray) else [v])
        out.append(tuple(row))
    return out


def test_gps_delay_shifts_the_stream_by_exactly_200_ms():
    base = _run_every_ms(suite_for(cfg_with(gps=dict(delay_s=0.0)), seed=8), Truth(), 3_000_000)["gps"]
    late = _run_every_ms(suite_for(cfg_with(gps=dict(delay_s=0.2)), seed=8), Truth(), 3_200_000)["gps"]
    assert len(base) == len(late) == 30
    assert [t + 200_000 for t, _ in base] == [t for t, _ in late]
    assert _values(s for _, s in base) == _values(s for _, s in late)


def test_gps_time_to_first_fix():
    out = _run_every_ms(suite_for(cfg_with(gps=dict(time_to_first_fix_s=2.5, delay_s=0.0))), Truth(),
                        4_000_000)
    assert [s.t_us for _, s in out["gps"]][:3] == [2_500_000, 2_600_000, 2_700_000]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_gps_on_the_ground_passes_ekf2_checks_for_60_s(seed):
    """EKF2's gps_checks (PX4 gps_checks.cpp): at rest, 10 s low-pass of the position derivative and of
    the velocity; limits EKF2_REQ_HDRIFT 0.1 m/s, EKF2_REQ_VDRIFT 0.2 m/s, EKF2_REQ_EPH 3 m, EPV 5 m."""
    suite = suite_for(only(SensorConfig(), "gps"), seed=seed)
    fixes = collect(suite, Truth(), "gps", 600)
    h_lim, v_lim = 0.1, 0.2
    pos_filt = np.zeros(3)
    vel_filt = np.zeros(3)
    prev = fixes[0]
    worst = np.zeros(4)
    for s in fixes[1:]:
        dt = min(max((s.t_us - prev.t_us) * 1e-6, 0.001), 10.0)
        coef = dt / 10.0
        dn, de, _ = suite.frame.to_ned(s.lat_deg, s.lon_deg, prev.alt_msl_m)
        dn0, de0, _ = suite.frame.to_ned(prev.lat_deg, prev.lon_deg, prev.alt_msl_m)
        deriv = np.array([dn - dn0, de - de0, prev.alt_msl_m - s.alt_msl_m]) / dt
        deriv = np.clip(deriv, -10 * np.array([h_lim, h_lim, v_lim]), 10 * np.array([h_lim, h_lim, v_lim]))
        pos_filt = deriv * coef + pos_filt * (1 - coef)
        vel = np.clip(s.vel_ned_m_s, -10 * np.array([h_lim, h_lim, v_lim]),
                      10 * np.array([h_lim, h_lim, v_lim]))
        vel_filt = vel * coef + vel_filt * (1 - coef)
        worst = np.maximum(worst, [np.hypot(*pos_filt[:2]), abs(pos_filt[2]), np.hypot(*vel_filt[:2]),
                                   abs(vel_filt[2])])
        assert s.eph_m < 3.0 and s.epv_m < 5.0
        prev = s
    assert worst[0] < h_lim and worst[2] < h_lim
    assert worst[1] < v_lim and worst[3] < v_lim


def test_gps_reported_accuracy_is_consistent_with_its_errors():
    cfg = only(cfg_with(gps=dict(drift_correlation_time_s=1.0)), "gps")  # short τ: many independent errors
    suite = suite_for(cfg, seed=21)
    fixes = collect(suite, Truth(), "gps", 20_000)
    ned = np.array([suite.frame.to_ned(s.lat_deg, s.lon_deg, s.alt_msl_m) for s in fixes])
    assert math.sqrt(np.mean(ned[:, 0] ** 2 + ned[:, 1] ** 2)) == pytest.approx(fixes[0].eph_m, rel=0.05)
    assert math.sqrt(np.mean(ned[:, 2] ** 2)) == pytest.approx(fixes[0].epv_m, rel=0.05)


# Reproducibility -------------------------------------------------------------------------------

def test_same_seed_same_streams_different_seed_different_streams():
    runs = [_run_every_ms(suite_for(SensorConfig(), seed=s), Truth(), 1_000_000) for s in (42, 42, 43)]
    for k in runs[0]:
        assert _values(x for _, x in runs[0][k]) == _values(x for _, x in runs[1][k])
        assert _values(x for _, x in runs[0][k]) != _values(x for _, x in runs[2][k])


def test_latest_holds_the_newest_of_each():
    suite = suite_for(SensorConfig())
    assert suite.latest.empty
    out = _run_every_ms(suite, Truth(), 1_000_000)
    latest = suite.latest
    for k in out:
        assert getattr(latest, k) is out[k][-1][1]
