"""What the sensors deliver: one immutable sample type per sensor, SI units, frames in the names.

``t_us`` is the simulation time at which the truth was sampled (integer µs); a delayed sample becomes
available later, at ``t_us + delay``.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class ImuSample:
    t_us: int
    accel_frd_m_s2: np.ndarray   # (3,) specific force, sensor axes (= FRD unless mounted rotated)
    gyro_frd_rad_s: np.ndarray   # (3,) angular rate, sensor axes


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class MagSample:
    t_us: int
    field_frd_gauss: np.ndarray  # (3,) magnetic flux density, sensor axes


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class BaroSample:
    t_us: int
    pressure_hPa: float          # absolute static pressure
    temperature_degC: float
    pressure_alt_m: float        # ISA standard-day altitude of pressure_hPa


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class GpsSample:
    t_us: int
    lat_deg: float               # WGS-84
    lon_deg: float
    alt_msl_m: float
    vel_ned_m_s: np.ndarray      # (3,)
    ground_speed_m_s: float
    course_deg: float            # over ground, [0, 360) from true north
    eph_m: float                 # 1σ horizontal (DRMS) accuracy consistent with the error model
    epv_m: float                 # 1σ vertical accuracy
    fix_type: int                # GPS_FIX_TYPE (3 = 3D)
    satellites_visible: int


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class SensorReadings:
    """What became available at one update; a field is None when that sensor has nothing new."""

    imu: ImuSample | None = None
    mag: MagSample | None = None
    baro: BaroSample | None = None
    gps: GpsSample | None = None

    @property
    def empty(self) -> bool:
        return self.imu is None and self.mag is None and self.baro is None and self.gps is None


NOTHING = SensorReadings()
