"""WGS-84 geodesy: our scalar conversions against pymap3d (a second implementation) and geometry."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest

from mavsitl.geodesy import (
    WGS84_A_M,
    WGS84_E2,
    Home,
    LocalFrame,
    ecef_to_geodetic,
    geodetic_to_ned,
    ned_to_geodetic,
)

HOME = Home()


def test_default_home_is_px4s():
    assert (HOME.lat_deg, HOME.lon_deg, HOME.alt_msl_m) == (47.397742, 8.545594, 488.0)


@pytest.mark.parametrize("p_ned_m", [(10_000.0, 0.0, 0.0), (0.0, -10_000.0, 0.0), (7071.0, 7071.0, -500.0),
                                     (-10_000.0, 3000.0, 100.0), (0.0, 0.0, -10_000.0)])
def test_ned_geodetic_ned_round_trip_under_1_mm_at_10_km(p_ned_m):
    lat, lon, alt = ned_to_geodetic(p_ned_m, HOME)
    back = geodetic_to_ned(lat, lon, alt, HOME)
    assert np.linalg.norm(back - np.array(p_ned_m)) < 1e-3
    # In fact it is at the nm level.
    assert np.linalg.norm(back - np.array(p_ned_m)) < 1e-6


def test_matches_pymap3d_both_ways():
    rng = np.random.default_rng(3)
    frame = LocalFrame(HOME)
    for p in rng.uniform(-10_000.0, 10_000.0, size=(50, 3)):
        ours = frame.to_geodetic(*p)
        ref = pymap3d.ned2geodetic(*p, HOME.lat_deg, HOME.lon_deg, HOME.alt_msl_m)
        assert abs(ours[0] - ref[0]) < 1e-9 and abs(ours[1] - ref[1]) < 1e-9
        assert abs(ours[2] - ref[2]) < 1e-6
        ned_ref = pymap3d.geodetic2ned(*ref, HOME.lat_deg, HOME.lon_deg, HOME.alt_msl_m)
        assert np.allclose(frame.to_ned(*ref), ned_ref, rtol=0, atol=1e-6)


@pytest.mark.parametrize("lat_deg,h_m", [(0.0, 0.0), (47.4, 488.0), (-33.9, 20.0), (89.99, 1000.0),
                                          (-89.999, 0.0), (60.0, 400_000.0)])
def test_ecef_to_geodetic_matches_pymap3d_everywhere(lat_deg, h_m):
    x, y, z = pymap3d.geodetic2ecef(lat_deg, 123.4, h_m)
    lat, lon, h = ecef_to_geodetic(x, y, z)
    assert lat == pytest.approx(lat_deg, abs=1e-11)
    assert lon == pytest.approx(123.4, abs=1e-11)
    assert h == pytest.approx(h_m, abs=1e-6)


def test_1000_m_north_moves_latitude_by_the_wgs84_meridian_arc():
    lat, lon, alt = ned_to_geodetic((1000.0, 0.0, 0.0), HOME)
    ref = pymap3d.ned2geodetic(1000.0, 0.0, 0.0, HOME.lat_deg, HOME.lon_deg, HOME.alt_msl_m)
    assert abs(lat - ref[0]) < 1e-9 and abs(lon - ref[1]) < 1e-9
    # Independent check: meridian radius of curvature M(φ) = a(1−e²)/(1−e² sin²φ)^1.5 at the mid
    # latitude; the tangent-plane point lies atan(1000/(M+h)) from home (error ~1e-12 deg).
    phi_mid = math.radians((HOME.lat_deg + lat) / 2)
    m = WGS84_A_M * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(phi_mid) ** 2) ** 1.5
    dlat_deg = math.degrees(math.atan(1000.0 / (m + HOME.alt_msl_m)))
    assert lat - HOME.lat_deg == pytest.approx(dlat_deg, abs=1e-9)
    assert lat - HOME.lat_deg == pytest.approx(0.0089932, abs=1e-6)
    assert lon == pytest.approx(HOME.lon_deg, abs=1e-12)
    # The tangent plane rises above the ellipsoid by d²/(2R).
    assert alt - HOME.alt_msl_m == pytest.approx(1000.0**2 / (2 * 6.37e6), rel=0.01)


def test_home_rejects_bad_values_naming_the_field():
    with pytest.raises(ValueError, match="lat_deg"):
        Home(95.0, 8.0, 0.0)
    with pytest.raises(ValueError, match="lon_deg"):
        Home(47.0, 190.0, 0.0)
    with pytest.raises(ValueError, match="alt_msl_m"):
        Home(47.0, 8.0, float("nan"))
