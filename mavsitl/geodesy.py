"""WGS-84 geodesy: the simulator's local NED tangent plane ↔ geodetic latitude, longitude, altitude.

The physics world is the NED tangent plane at the home position (flat ground at z = 0). A point of
that plane maps to the geodetic coordinates of the same point in space, exactly on the WGS-84
ellipsoid (geodetic → ECEF → rotation into the local frame), as ``pymap3d.ned2geodetic`` does; the
tests cross-check both directions against pymap3d to 1e-9 deg and 1e-6 m.

The conversion is written with :mod:`math` on scalars because pymap3d costs ~80 µs per call and the
GPS, barometer and magnetometer need it at their sample rates.

Heights: ``alt_msl_m`` of the home is used as the height of the tangent plane's origin. The geoid
undulation (≈ 48 m at Zurich) is constant to centimetres across a flight area, so heights come back
as MSL again; the mapping is exact relative to home.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)


@dataclasses.dataclass(frozen=True, slots=True)
class Home:
    """The origin of the local NED frame. Default: PX4's SITL home (Zurich Irchel)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_msl_m: float = 488.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError(f"field 'lat_deg': expected a latitude in (-90, 90) deg, got {self.lat_deg!r}")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(
                f"field 'lon_deg': expected a longitude in [-180, 180] deg, got {self.lon_deg!r}")
        if not math.isfinite(self.alt_msl_m):
            raise ValueError(f"field 'alt_msl_m': expected a finite altitude in m, got {self.alt_msl_m!r}")


def geodetic_to_ecef(lat_deg: float, lon_deg: float, h_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    return ((n + h_m) * cl * math.cos(lon), (n + h_m) * cl * math.sin(lon), (n * (1.0 - WGS84_E2) + h_m) * sl)


def ecef_to_geodetic(x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
    """ECEF → (lat_deg, lon_deg, h_m) by Bowring's iteration, converged to machine precision."""
    a, b, e2, ep2 = WGS84_A_M, WGS84_B_M, WGS84_E2, WGS84_EP2
    p = math.hypot(x_m, y_m)
    lon = math.atan2(y_m, x_m)
    beta = math.atan2(z_m, (1.0 - WGS84_F) * p)
    lat = beta
    # One iteration is good to ~µm near the surface; the loop ends after two or three.
    for _ in range(6):
        sb, cb = math.sin(beta), math.cos(beta)
        lat = math.atan2(z_m + ep2 * b * sb * sb * sb, p - e2 * a * cb * cb * cb)
        beta_new = math.atan2((1.0 - WGS84_F) * math.sin(lat), math.cos(lat))
        if abs(beta_new - beta) < 1e-15:
            break
        beta = beta_new
    sl, cl = math.sin(lat), math.cos(lat)
    n = a / math.sqrt(1.0 - e2 * sl * sl)
    # This height formula has no 1/cos(lat) and stays exact near the poles.
    h = p * cl + (z_m + e2 * n * sl) * sl - n
    return math.degrees(lat), math.degrees(lon), h


class LocalFrame:
    """A precomputed NED tangent frame at ``home``; scalar in, scalar out, for per-sample use."""

    __slots__ = ("home", "_x0", "_y0", "_z0", "_r")

    def __init__(self, home: Home) -> None:
        self.home = home
        self._x0, self._y0, self._z0 = geodetic_to_ecef(home.lat_deg, home.lon_deg, home.alt_msl_m)
        lat, lon = math.radians(home.lat_deg), math.radians(home.lon_deg)
        sp, cp, sl, cl = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        # Rows: the N, E, D unit vectors in ECEF.
        self._r = ((-sp * cl, -sp * sl, cp), (-sl, cl, 0.0), (-cp * cl, -cp * sl, -sp))

    def to_geodetic(self, n_m: float, e_m: float, d_m: float) -> tuple[float, float, float]:
        (r00, r01, r02), (r10, r11, _), (r20, r21, r22) = self._r
        x = self._x0 + r00 * n_m + r10 * e_m + r20 * d_m
        y = self._y0 + r01 * n_m + r11 * e_m + r21 * d_m
        z = self._z0 + r02 * n_m + r22 * d_m
        return ecef_to_geodetic(x, y, z)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_msl_m: float) -> tuple[float, float, float]:
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_msl_m)
        dx, dy, dz = x - self._x0, y - self._y0, z - self._z0
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._r
        return (r00 * dx + r01 * dy + r02 * dz, r10 * dx + r11 * dy + r12 * dz,
                r20 * dx + r21 * dy + r22 * dz)


def ned_to_geodetic(p_ned_m, home: Home = Home()) -> tuple[float, float, float]:  # noqa: B008 (frozen)
    """A NED position (m) relative to ``home`` → (lat_deg, lon_deg, alt_msl_m) on WGS-84."""
    n, e, d = (float(v) for v in p_ned_m)
    return LocalFrame(home).to_geodetic(n, e, d)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_msl_m: float,
                    home: Home = Home()) -> np.ndarray:  # noqa: B008 (frozen)
    """(lat_deg, lon_deg, alt_msl_m) → NED position (m) relative to ``home``."""
    return np.array(LocalFrame(home).to_ned(lat_deg, lon_deg, alt_msl_m))
