"""The four sensor models. Each turns one truth state into one sample; the suite schedules them.

Truth (all models): a :class:`mavsitl.physics.model.Vehicle` or anything with ``p_ned_m`` (m, NED),
``v_ned_m_s`` (m/s, NED), ``a_ned_m_s2`` (dv/dt, NED, gravity included), ``q_nb_wxyz`` (FRD → NED),
``w_frd_rad_s`` and ``wdot_frd_rad_s2`` (body rates and their derivative, FRD).

Imu
  System output: specific force ``f = R_sbᵀ·(R_nbᵀ·(a − g_ned) + ω×(ω×r) + α×r)`` (m/s², sensor axes;
                 (0, 0, −g) level at rest, 0 in free fall) and ``R_sbᵀ·ω`` (rad/s), each
                 ``(1 + s)·truth + error``, quantized, saturated.
  Parameters:    :class:`~mavsitl.sensors.config.ImuConfig`; g from the airframe.
Magnetometer
  System output: ``R_sbᵀ·R_nbᵀ·B_ned`` (gauss), B_ned from the WMM at the vehicle's geodetic position
                 (re-evaluated after ``field_update_distance_m`` of motion), plus errors.
Barometer
  System output: ISA static pressure (hPa) and temperature (°C) at the vehicle's altitude AMSL, with
                 white noise and a Gauss–Markov drift on the pressure; the standard-day pressure
                 altitude of the noisy pressure (m).
Gps
  System output: WGS-84 position of the NED point plus a wandering (Gauss–Markov) and a white error,
                 NED velocity plus white noise, ground speed, course; eph/epv are the 1σ of that
                 error model (``eph = √(σ_N² + σ_E²)``).

Each model draws from its own Generator (the suite spawns them), one error row per sample index k,
so a stream depends only on the seed and the schedule.
"""

from __future__ import annotations

import math

import numpy as np

from mavsitl.frames import dcm_from_euler
from mavsitl.geodesy import LocalFrame
from mavsitl.sensors import atmosphere
from mavsitl.sensors.config import BaroConfig, GpsConfig, ImuConfig, MagConfig
from mavsitl.sensors.magfield import MagneticField, MagneticFieldModel
from mavsitl.sensors.noise import ErrorStream, gauss_markov, quantize, white_sigma
from mavsitl.sensors.samples import BaroSample, GpsSample, ImuSample, MagSample


def _mount_transpose(rpy_deg) -> tuple[float, ...] | None:
    """R_sbᵀ as 9 floats (row-major), or None for the identity mount."""
    if not any(rpy_deg):
        return None
    r = dcm_from_euler(*np.radians(rpy_deg))
    return tuple(r.T.ravel().tolist())


def _bias_stream(rng: np.random.Generator, dt_s: float, *, density: float, rw_density: float, tau_s: float,
                 turn_on_sigma: float, offset) -> ErrorStream:
    turn_on = turn_on_sigma * rng.standard_normal(3)
    phi, q = gauss_markov(dt_s, tau_s, drive_density=rw_density)
    return ErrorStream(rng, white_sigma=[white_sigma(density, dt_s)] * 3, bias_phi=phi, bias_q=q,
                       offset=np.asarray(offset, dtype=float) + turn_on)


def _rotate_body(q_nb_wxyz: np.ndarray, vn: float, ve: float, vd: float) -> tuple[float, float, float]:
    """R_nbᵀ·v for the unit quaternion (body FRD → NED), on floats."""
    w, x, y, z = q_nb_wxyz.tolist()
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    return ((1.0 - 2.0 * (yy + zz)) * vn + 2.0 * (xy + wz) * ve + 2.0 * (xz - wy) * vd,
            2.0 * (xy - wz) * vn + (1.0 - 2.0 * (xx + zz)) * ve + 2.0 * (yz + wx) * vd,
            2.0 * (xz + wy) * vn + 2.0 * (yz - wx) * ve + (1.0 - 2.0 * (xx + yy)) * vd)


class _Finish:
    """Scale factor, quantization and saturation of a 3-axis reading (skipped when off)."""

    __slots__ = ("scale", "lsb", "limit")

    def __init__(self, scale_error, lsb: float, limit: float) -> None:
        self.scale = None if not any(scale_error) else tuple(1.0 + s for s in scale_error)
        self.lsb = lsb
        self.limit = limit

    def apply(self, x: float, y: float, z: float, e: list[float]) -> list[float]:
        s = self.scale
        if s is not None:
            x, y, z = x * s[0], y * s[1], z * s[2]
        x, y, z = x + e[0], y + e[1], z + e[2]
        lsb = self.lsb
        if lsb > 0:
            x, y, z = quantize(x, lsb), quantize(y, lsb), quantize(z, lsb)
        lim = self.limit
        return [-lim if x < -lim else (lim if x > lim else x),
                -lim if y < -lim else (lim if y > lim else y),
                -lim if z < -lim else (lim if z > lim else z)]


class Imu:
    def __init__(self, cfg: ImuConfig, rng: np.random.Generator, gravity_m_s2: float) -> None:
        self.cfg = cfg
        self.dt_s = 1.0 / cfg.rate_hz
        self.gravity_m_s2 = float(gravity_m_s2)
        acc_rng, gyro_rng = rng.spawn(2)
        a, g = cfg.accel, cfg.gyro
        self._acc_err = _bias_stream(acc_rng, self.dt_s, density=a.noise_density_m_s2_per_sqrt_Hz,
                                     rw_density=a.bias_random_walk_m_s3_per_sqrt_Hz,
                                     tau_s=a.bias_correlation_time_s, turn_on_sigma=a.turn_on_bias_sigma_m_s2,
                                     offset=a.offset_m_s2)
        self._gyro_err = _bias_stream(gyro_rng, self.dt_s, density=g.noise_density_rad_s_per_sqrt_Hz,
                                      rw_density=g.bias_random_walk_rad_s2_per_sqrt_Hz,
                                      tau_s=g.bias_correlation_time_s,
                                      turn_on_sigma=g.turn_on_bias_sigma_rad_s, offset=g.offset_rad_s)
        self._acc_fin = _Finish(a.scale_factor_error, a.quantization_m_s2, a.saturation_m_s2)
        self._gyro_fin = _Finish(g.scale_factor_error, g.quantization_rad_s, g.saturation_rad_s)
        self._r = (None if not any(cfg.mount_position_frd_m)
                   else tuple(float(v) for v in cfg.mount_position_frd_m))
        self._mt = _mount_transpose(cfg.mount_rpy_deg)

    @property
    def accel_errors(self) -> ErrorStream:
        return self._acc_err

    @property
    def gyro_errors(self) -> ErrorStream:
        return self._gyro_err

    def measure(self, k: int, t_us: int, truth) -> ImuSample:
        an, ae, ad = truth.a_ned_m_s2.tolist()
        fx, fy, fz = _rotate_body(truth.q_nb_wxyz, an, ae, ad - self.gravity_m_s2)
        p, q, r = truth.w_frd_rad_s.tolist()
        if self._r is not None:
            rx, ry, rz = self._r
            ax, ay, az = truth.wdot_frd_rad_s2.tolist()
            cx, cy, cz = q * rz - r * ry, r * rx - p * rz, p * ry - q * rx     # ω × r
            fx += q * cz - r * cy + ay * rz - az * ry                          # ω × (ω × r) + α × r
            fy += r * cx - p * cz + az * rx - ax * rz
            fz += p * cy - q * cx + ax * ry - ay * rx
        m = self._mt
        if m is not None:
            fx, fy, fz = m[0] * fx + m[1] * fy + m[2] * fz, m[3] * fx + m[4] * fy + m[5] * fz, \
                m[6] * fx + m[7] * fy + m[8] * fz
            p, q, r = m[0] * p + m[1] * q + m[2] * r, m[3] * p + m[4] * q + m[5] * r, \
                m[6] * p + m[7] * q + m[8] * r
        acc = self._acc_fin.apply(fx, fy, fz, self._acc_err.row(k))
        gyro = self._gyro_fin.apply(p, q, r, self._gyro_err.row(k))
        return ImuSample(t_us, np.array(acc), np.array(gyro))


class Magnetometer:
    def __init__(self, cfg: MagConfig, rng: np.random.Generator, frame: LocalFrame) -> None:
        self.cfg = cfg
        self.dt_s = 1.0 / cfg.rate_hz
        self._frame = frame
        self._wmm = MagneticFieldModel(cfg.wmm_decimal_year)
        home = frame.home
        self.reference: MagneticField = self._wmm.field(home.lat_deg, home.lon_deg, home.alt_msl_m)
        self._b_ned = self.reference.ned_gauss
        self._p_ref = (0.0, 0.0, 0.0)
        self._d2 = cfg.field_update_distance_m ** 2
        self._err = _bias_stream(rng, self.dt_s, density=cfg.noise_density_gauss_per_sqrt_Hz,
                                 rw_density=cfg.bias_random_walk_gauss_per_s_per_sqrt_Hz,
                                 tau_s=cfg.bias_correlation_time_s,
                                 turn_on_sigma=cfg.turn_on_bias_sigma_gauss,
                                 offset=cfg.hard_iron_offset_gauss)
        self._fin = _Finish(cfg.scale_factor_error, cfg.quantization_gauss, cfg.saturation_gauss)
        self._mt = _mount_transpose(cfg.mount_rpy_deg)

    @property
    def field_ned_gauss(self) -> tuple[float, float, float]:
        """The WMM field currently used (at the last evaluation point)."""
        return self._b_ned

    @property
    def errors(self) -> ErrorStream:
        return self._err

    def measure(self, k: int, t_us: int, truth) -> MagSample:
        n, e, d = truth.p_ned_m.tolist()
        pn, pe, pd = self._p_ref
        if self._d2 == 0.0 or (n - pn) ** 2 + (e - pe) ** 2 + (d - pd) ** 2 > self._d2:
            self._b_ned = self._wmm.field(*self._frame.to_geodetic(n, e, d)).ned_gauss
            self._p_ref = (n, e, d)
        bx, by, bz = _rotate_body(truth.q_nb_wxyz, *self._b_ned)
        m = self._mt
        if m is not None:
            bx, by, bz = m[0] * bx + m[1] * by + m[2] * bz, m[3] * bx + m[4] * by + m[5] * bz, \
                m[6] * bx + m[7] * by + m[8] * bz
        return MagSample(t_us, np.array(self._fin.apply(bx, by, bz, self._err.row(k))))


class Barometer:
    def __init__(self, cfg: BaroConfig, rng: np.random.Generator, frame: LocalFrame) -> None:
        self.cfg = cfg
        self.dt_s = 1.0 / cfg.rate_hz
        self._frame = frame
        bias0 = cfg.bias_sigma_Pa * float(rng.standard_normal())
        phi, q = gauss_markov(self.dt_s, cfg.bias_correlation_time_s, sigma_ss=cfg.bias_sigma_Pa)
        # Column 0: pressure (white + drift), column 1: temperature (white only, no drift).
        self._err = ErrorStream(rng, white_sigma=[cfg.pressure_noise_sigma_Pa, cfg.temperature_noise_sigma_K],
                                bias_phi=phi, bias_q=[q, 0.0], initial_bias=[bias0, 0.0],
                                offset=[cfg.offset_Pa, 0.0])
        self._dT = cfg.temperature_offset_K
        self._lsb = cfg.quantization_Pa

    @property
    def errors(self) -> ErrorStream:
        return self._err

    def measure(self, k: int, t_us: int, truth) -> BaroSample:
        n, e, d = truth.p_ned_m.tolist()
        alt = self._frame.to_geodetic(n, e, d)[2]
        ep, et = self._err.row(k)
        p_Pa = quantize(atmosphere.isa_pressure_Pa(alt, self._dT) + ep, self._lsb)
        t_K = atmosphere.isa_temperature_K(alt, self._dT) + et
        return BaroSample(t_us, p_Pa * 0.01, t_K - 273.15, atmosphere.pressure_altitude_m(p_Pa))


class Gps:
    def __init__(self, cfg: GpsConfig, rng: np.random.Generator, frame: LocalFrame) -> None:
        self.cfg = cfg
        self.dt_s = 1.0 / cfg.rate_hz
        self._frame = frame
        pos_rng, vel_rng = rng.spawn(2)
        sig_drift = np.array([cfg.horizontal_drift_sigma_m, cfg.horizontal_drift_sigma_m,
                              cfg.vertical_drift_sigma_m])
        sig_white = [cfg.horizontal_noise_sigma_m, cfg.horizontal_noise_sigma_m, cfg.vertical_noise_sigma_m]
        phi, _ = gauss_markov(self.dt_s, cfg.drift_correlation_time_s, sigma_ss=1.0)
        # The receiver has been tracking before the run starts: the drift starts from its stationary law.
        self._pos_err = ErrorStream(pos_rng, white_sigma=sig_white, bias_phi=phi,
                                    bias_q=sig_drift * math.sqrt(1.0 - phi * phi),
                                    initial_bias=sig_drift * pos_rng.standard_normal(3))
        self._vel_err = ErrorStream(vel_rng, white_sigma=[cfg.horizontal_velocity_noise_sigma_m_s,
                                                          cfg.horizontal_velocity_noise_sigma_m_s,
                                                          cfg.vertical_velocity_noise_sigma_m_s])
        self.eph_m = math.sqrt(2.0 * (cfg.horizontal_drift_sigma_m ** 2 + cfg.horizontal_noise_sigma_m ** 2))
        self.epv_m = math.hypot(cfg.vertical_drift_sigma_m, cfg.vertical_noise_sigma_m)

    @property
    def position_errors(self) -> ErrorStream:
        return self._pos_err

    @property
    def velocity_errors(self) -> ErrorStream:
        return self._vel_err

    def measure(self, k: int, t_us: int, truth) -> GpsSample:
        n, e, d = truth.p_ned_m.tolist()
        en, ee, ed = self._pos_err.row(k)
        lat, lon, alt = self._frame.to_geodetic(n + en, e + ee, d + ed)
        vn, ve, vd = truth.v_ned_m_s.tolist()
        wn, we, wd = self._vel_err.row(k)
        vn, ve, vd = vn + wn, ve + we, vd + wd
        course = math.degrees(math.atan2(ve, vn)) % 360.0
        if course >= 360.0:  # a tiny negative angle rounds up to 360.0
            course = 0.0
        cfg = self.cfg
        return GpsSample(t_us, lat, lon, alt, np.array((vn, ve, vd)), math.hypot(vn, ve), course,
                         self.eph_m, self.epv_m, cfg.fix_type, cfg.satellites_visible)


__all__ = ["Imu", "Magnetometer", "Barometer", "Gps"]
