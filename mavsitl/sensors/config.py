"""Sensor parameters: frozen dataclasses with a unit on every field, loadable from TOML.

A TOML file may hold the sensor tables at top level or under ``[sensors]``::

    [sensors.imu]
    rate_hz = 250.0
    [sensors.imu.gyro]
    noise_density_rad_s_per_sqrt_Hz = 3.394e-4
    [sensors.gps]
    delay_s = 0.2

Defaults and their sources:

- IMU: Analog Devices ADIS16448 as used by PX4-SITL_gazebo-classic's models before 2025 (gyro
  3.394e-4 rad/s/√Hz, bias random walk 3.8785e-5 rad/s²/√Hz, τ 1000 s; accel 4e-3 m/s²/√Hz,
  6e-3 m/s³/√Hz, τ 300 s); ranges ±16 g, ±2000 °/s (ICM-20602 class parts); 250 Hz = PX4's
  IMU_INTEG_RATE. Gazebo's turn-on biases (0.0087 rad/s, 0.196 m/s²) are off by default here, since
  PX4 SITL's calibration assumes zero offsets; set ``turn_on_bias_sigma_*`` to get them.
- Magnetometer: gazebo_magnetometer_plugin / iris defaults (4e-4 G/√Hz, random walk 6.4e-6 G/s/√Hz,
  τ 600 s), 100 Hz.
- Barometer: 50 Hz as Gazebo's; white noise 1.0 Pa (Gazebo: 1 Pa RMS) plus a Gauss–Markov drift of
  σ 5 Pa (≈ 0.4 m) with τ 300 s.
- GPS: 10 Hz, delay 10 ms — PX4's SITL airframe scripts set EKF2_GPS_DELAY to 10 ms, so PX4
  compensates exactly this; Gazebo uses 120 ms at 5 Hz, jMAVSim 200 ms at 20 Hz. Error: a slowly
  wandering (Gauss–Markov, τ 60 s) position error of σ 0.3 m horizontal / 0.5 m vertical plus white
  noise, white velocity noise; 10 satellites, 3D fix. These pass EKF2's ground checks (eph < 3 m,
  epv < 5 m, drift < 0.1 m/s horizontal, < 0.2 m/s vertical).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mavsitl import config
from mavsitl.config import Check, ConfigError, param
from mavsitl.physics.airframe import G_M_S2
from mavsitl.sensors.magfield import DEFAULT_WMM_DECIMAL_YEAR

Vec3 = tuple[float, float, float]


def _positive_or_inf() -> Check:
    return Check(lambda v: v > 0 and not math.isnan(v), "a number > 0 (inf = pure random walk)")


def _rate() -> Check:
    return Check(lambda v: v > 0 and math.isfinite(v) and v <= 1e6, "a rate in Hz > 0 and <= 1e6")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class AccelConfig:
    noise_density_m_s2_per_sqrt_Hz: float = param(4e-3, unit="m/s^2/sqrt(Hz)", doc="white noise density",
                                                   check=config.non_negative())
    bias_random_walk_m_s3_per_sqrt_Hz: float = param(6e-3, unit="m/s^3/sqrt(Hz)",
                                                      doc="density driving the bias process",
                                                      check=config.non_negative())
    bias_correlation_time_s: float = param(300.0, unit="s",
                                           doc="bias Gauss-Markov time constant (inf = random walk)",
                                           check=_positive_or_inf())
    turn_on_bias_sigma_m_s2: float = param(0.0, unit="m/s^2", doc="σ of the bias drawn once at start",
                                           check=config.non_negative())
    offset_m_s2: Vec3 = param((0.0, 0.0, 0.0), unit="m/s^2", doc="fixed offset per axis",
                              check=config.all_finite())
    scale_factor_error: Vec3 = param((0.0, 0.0, 0.0), unit="1", doc="reading = (1 + s)·truth per axis",
                                     check=config.all_finite())
    quantization_m_s2: float = param(0.0, unit="m/s^2", doc="LSB (0 = none)", check=config.non_negative())
    saturation_m_s2: float = param(16.0 * G_M_S2, unit="m/s^2", doc="full-scale range ±",
                                   check=config.positive())


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class GyroConfig:
    noise_density_rad_s_per_sqrt_Hz: float = param(3.394e-4, unit="rad/s/sqrt(Hz)", doc="white noise density",
                                                   check=config.non_negative())
    bias_random_walk_rad_s2_per_sqrt_Hz: float = param(3.8785e-5, unit="rad/s^2/sqrt(Hz)",
                                                        doc="density driving the bias process",
                                                        check=config.non_negative())
    bias_correlation_time_s: float = param(1000.0, unit="s",
                                           doc="bias Gauss-Markov time constant (inf = random walk)",
                                           check=_positive_or_inf())
    turn_on_bias_sigma_rad_s: float = param(0.0, unit="rad/s", doc="σ of the bias drawn once at start",
                                            check=config.non_negative())
    offset_rad_s: Vec3 = param((0.0, 0.0, 0.0), unit="rad/s", doc="fixed offset per axis",
                               check=config.all_finite())
    scale_factor_error: Vec3 = param((0.0, 0.0, 0.0), unit="1", doc="reading = (1 + s)·truth per axis",
                                     check=config.all_finite())
    quantization_rad_s: float = param(0.0, unit="rad/s", doc="LSB (0 = none)", check=config.non_negative())
    saturation_rad_s: float = param(math.radians(2000.0), unit="rad/s", doc="full-scale range ±",
                                    check=config.positive())


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ImuConfig:
    enabled: bool = param(True, unit="1", doc="produce IMU samples")
    rate_hz: float = param(250.0, unit="Hz", doc="sample rate (PX4 IMU_INTEG_RATE)", check=_rate())
    delay_s: float = param(0.0, unit="s", doc="latency from sampling to availability",
                           check=config.non_negative())
    mount_position_frd_m: Vec3 = param((0.0, 0.0, 0.0), unit="m",
                                       doc="IMU position from the centre of mass, FRD",
                                       check=config.all_finite())
    mount_rpy_deg: Vec3 = param((0.0, 0.0, 0.0), unit="deg",
                                doc="ZYX Euler angles (roll, pitch, yaw) of the sensor axes in the body FRD",
                                check=config.all_finite())
    accel: AccelConfig = param(AccelConfig(), unit="1", doc="accelerometer errors")
    gyro: GyroConfig = param(GyroConfig(), unit="1", doc="gyroscope errors")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class MagConfig:
    enabled: bool = param(True, unit="1", doc="produce magnetometer samples")
    rate_hz: float = param(100.0, unit="Hz", doc="sample rate", check=_rate())
    delay_s: float = param(0.0, unit="s", doc="latency from sampling to availability",
                           check=config.non_negative())
    noise_density_gauss_per_sqrt_Hz: float = param(4e-4, unit="G/sqrt(Hz)", doc="white noise density",
                                                   check=config.non_negative())
    bias_random_walk_gauss_per_s_per_sqrt_Hz: float = param(6.4e-6, unit="G/s/sqrt(Hz)",
                                                             doc="density driving the bias process",
                                                             check=config.non_negative())
    bias_correlation_time_s: float = param(600.0, unit="s",
                                           doc="bias Gauss-Markov time constant (inf = random walk)",
                                           check=_positive_or_inf())
    turn_on_bias_sigma_gauss: float = param(0.0, unit="G", doc="σ of the bias drawn once at start",
                                            check=config.non_negative())
    hard_iron_offset_gauss: Vec3 = param((0.0, 0.0, 0.0), unit="G",
                                         doc="fixed offset per axis (sensor frame)",
                                         check=config.all_finite())
    scale_factor_error: Vec3 = param((0.0, 0.0, 0.0), unit="1", doc="reading = (1 + s)·truth per axis",
                                     check=config.all_finite())
    quantization_gauss: float = param(0.0, unit="G", doc="LSB (0 = none)", check=config.non_negative())
    saturation_gauss: float = param(8.0, unit="G", doc="full-scale range ±", check=config.positive())
    mount_rpy_deg: Vec3 = param((0.0, 0.0, 0.0), unit="deg",
                                doc="ZYX Euler angles of the sensor axes in the body FRD",
                                check=config.all_finite())
    wmm_decimal_year: float = param(DEFAULT_WMM_DECIMAL_YEAR, unit="year",
                                    doc="date of the World Magnetic Model evaluation "
                                        "(fixed for reproducibility)",
                                    check=config.in_range(2010.0, 2030.0))
    field_update_distance_m: float = param(1000.0, unit="m",
                                           doc="re-evaluate the WMM when the vehicle moved this far "
                                               "(0 = every sample)",
                                           check=config.non_negative())


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class BaroConfig:
    enabled: bool = param(True, unit="1", doc="produce barometer samples")
    rate_hz: float = param(50.0, unit="Hz", doc="sample rate", check=_rate())
    delay_s: float = param(0.0, unit="s", doc="latency from sampling to availability",
                           check=config.non_negative())
    pressure_noise_sigma_Pa: float = param(1.0, unit="Pa", doc="per-sample white noise σ",
                                           check=config.non_negative())
    bias_sigma_Pa: float = param(5.0, unit="Pa", doc="stationary σ of the drifting (Gauss-Markov) bias",
                                 check=config.non_negative())
    bias_correlation_time_s: float = param(300.0, unit="s", doc="time constant of the drifting bias",
                                           check=config.positive())
    offset_Pa: float = param(0.0, unit="Pa", doc="fixed pressure offset", check=config.finite())
    temperature_offset_K: float = param(0.0, unit="K", doc="ISA+ΔT: sea-level temperature offset of the day",
                                        check=config.in_range(-80.0, 80.0))
    temperature_noise_sigma_K: float = param(0.0, unit="K", doc="per-sample white noise σ of the temperature",
                                             check=config.non_negative())
    quantization_Pa: float = param(0.0, unit="Pa", doc="LSB (0 = none)", check=config.non_negative())


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class GpsConfig:
    enabled: bool = param(True, unit="1", doc="produce GPS samples")
    rate_hz: float = param(10.0, unit="Hz", doc="fix rate", check=_rate())
    delay_s: float = param(0.01, unit="s",
                           doc="latency from the fix to availability (PX4 SITL: EKF2_GPS_DELAY 10 ms)",
                           check=config.non_negative())
    time_to_first_fix_s: float = param(0.0, unit="s", doc="no fixes before this simulation time",
                                       check=config.non_negative())
    horizontal_drift_sigma_m: float = param(0.3, unit="m", doc="stationary σ of the wandering N and E error",
                                            check=config.non_negative())
    vertical_drift_sigma_m: float = param(0.5, unit="m", doc="stationary σ of the wandering D error",
                                          check=config.non_negative())
    drift_correlation_time_s: float = param(60.0, unit="s", doc="time constant of the wandering error",
                                            check=config.positive())
    horizontal_noise_sigma_m: float = param(0.05, unit="m", doc="per-fix white position noise σ, N and E",
                                            check=config.non_negative())
    vertical_noise_sigma_m: float = param(0.1, unit="m", doc="per-fix white position noise σ, D",
                                          check=config.non_negative())
    horizontal_velocity_noise_sigma_m_s: float = param(0.03, unit="m/s",
                                                       doc="per-fix white velocity noise σ, N and E",
                                                       check=config.non_negative())
    vertical_velocity_noise_sigma_m_s: float = param(0.05, unit="m/s",
                                                     doc="per-fix white velocity noise σ, D",
                                                     check=config.non_negative())
    satellites_visible: int = param(10, unit="1", doc="reported satellite count",
                                    check=config.in_range(0, 255))
    fix_type: int = param(3, unit="1", doc="reported GPS_FIX_TYPE (3 = 3D)", check=config.in_range(0, 8))


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class SensorConfig:
    imu: ImuConfig = param(ImuConfig(), unit="1", doc="accelerometer and gyroscope")
    mag: MagConfig = param(MagConfig(), unit="1", doc="magnetometer")
    baro: BaroConfig = param(BaroConfig(), unit="1", doc="barometer")
    gps: GpsConfig = param(GpsConfig(), unit="1", doc="GPS receiver")


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def load_sensor_config(path: str | Path | None = None,
                       overrides: Mapping[str, Any] | None = None) -> SensorConfig:
    """Defaults, then the file's tables (top level or ``[sensors]``), then ``overrides`` (nested dict)."""
    table: dict[str, Any] = {}
    file = "<overrides>"
    prefix = ""
    if path is not None:
        file = str(path)
        table = config.load_toml(path)
        if "sensors" in table:
            if not isinstance(table["sensors"], Mapping):
                raise ConfigError(f"{file}: field 'sensors': expected a table, got {table['sensors']!r}")
            table = dict(table["sensors"])
            prefix = "sensors"
    if overrides:
        table = _merge(table, overrides)
    return config.build(SensorConfig, table, file=file, prefix=prefix)


def sensor_config_for_run(airframe_file: str | Path | None, sensors_file: str | Path | None) -> SensorConfig:
    """A run's sensors: the defaults, then the airframe file's ``[sensors]`` table, then ``--sensors FILE``.

    Errors name the file that holds the bad field.
    """
    base: dict[str, Any] = {}
    if airframe_file is not None:
        table = config.load_toml(airframe_file)
        if "sensors" in table:
            # Validate the airframe's own table first, so a bad field there names the airframe file.
            load_sensor_config(airframe_file)
            base = dict(table["sensors"])
    if sensors_file is None:
        return load_sensor_config(None, base) if base else SensorConfig()
    table = config.load_toml(sensors_file)
    own = dict(table["sensors"]) if isinstance(table.get("sensors"), Mapping) else table
    load_sensor_config(sensors_file)  # errors in the file name the file
    return load_sensor_config(None, _merge(base, own))
