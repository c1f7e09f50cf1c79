"""The wind model against its definitions: the Dryden PSDs of MIL-F-8785C, the 1 − cos gust, the profiles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from mavsitl import config
from mavsitl.physics import wind as W


def _series(cfg: W.WindConfig, height_m: float, airspeed_m_s: float, dt_s: float, n: int, seed: int = 1):
    w = W.Wind(cfg, np.random.default_rng(seed), dt_s)
    return np.array([w.turbulence_step(height_m, airspeed_m_s) for _ in range(n)])


@pytest.mark.parametrize("level", ["moderate"])  # the levels differ only in σ, tested below
def test_dryden_psd_matches_the_spec_transfer_functions(level):
    """Welch estimates of u, v, w against MIL-F-8785C's Φ(ω), within 10 % in every log-spaced band
    from 0.025 Hz to 1/4 of the Nyquist frequency (above: aliasing of the ω⁻² tail). At 5 m and
    10 m/s the corners V/(2πL) (0.044 Hz for u and v, 0.32 Hz for w) lie inside the band, so the
    shape is tested, not only the tail's σ²/L."""
    h, v, dt = 5.0, 10.0, 0.02
    n = 2**20  # 5.8 h: 255 Welch segments, so the lowest band's estimate is within ~4 % (1σ)
    cfg = W.WindConfig(turbulence=level)
    y = _series(cfg, h, v, dt, n)
    l_uv, l_w, s_uv, s_w = W.dryden_scales(h, W.W20_BY_LEVEL_M_S[level])
    fs = 1.0 / dt
    for k, (comp, sigma, scale) in enumerate((("u", s_uv, l_uv), ("v", s_uv, l_uv), ("w", s_w, l_w))):
        f, p_f = signal.welch(y[:, k], fs=fs, nperseg=8192)
        # Welch's one-sided PSD per Hz → per rad/s: Φ(ω) = P(f) / 2π.
        omega, p_omega = 2 * math.pi * f, p_f / (2 * math.pi)
        edges = np.geomspace(0.025, fs / 2 / 4, 11)
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = (f >= lo) & (f < hi)
            want = float(np.mean(W.dryden_psd(omega[sel], sigma, scale, v, comp)))
            got = float(np.mean(p_omega[sel]))
            assert abs(got / want - 1.0) < 0.10, f"{comp}: {lo:.3f}-{hi:.3f} Hz {got:.4g} vs {want:.4g}"


def test_dryden_variances_are_the_spec_intensities():
    """The exact discretization keeps each component's variance at σ² (here within 5 %: ~200
    correlation times of u)."""
    h, v, dt = 30.0, 10.0, 0.05
    y = _series(W.WindConfig(turbulence="moderate"), h, v, dt, 2**17, seed=3)
    _l_uv, _l_w, s_uv, s_w = W.dryden_scales(h, W.W20_BY_LEVEL_M_S["moderate"])
    assert np.std(y, axis=0) == pytest.approx([s_uv, s_uv, s_w], rel=0.05)


def test_dryden_scales_at_20_ft_are_the_spec_values():
    # At h = 20 ft: L_w = 20 ft, L_u = 20 / (0.177 + 0.01646)^1.2 ft, σ_u/σ_w = 1/(0.19346)^0.4.
    l_uv, l_w, s_uv, s_w = W.dryden_scales(W.W20_HEIGHT_M, 30 * W.KT_M_S)
    assert l_w == pytest.approx(20 * 0.3048, rel=1e-12)
    assert l_uv == pytest.approx(20 / 0.19346**1.2 * 0.3048, rel=1e-12)
    assert s_w == pytest.approx(0.1 * 30 * 1852 / 3600, rel=1e-12)
    assert s_uv / s_w == pytest.approx(1 / 0.19346**0.4, rel=1e-12)


def test_the_one_minus_cosine_gust_is_exact():
    g = W.GustSpec(start_s=2.0, duration_s=3.0, peak_m_s=6.0, from_deg=90.0, peak_down_m_s=-1.0)
    w = W.Wind(W.WindConfig(gusts=(g,)), np.random.default_rng(0), 0.004)
    for t in np.linspace(0.0, 6.0, 601):
        n, e, d = w.gust_ned_m_s(round(t * 1e6))
        tau = t - 2.0
        f = 0.5 * (1 - math.cos(2 * math.pi * tau / 3.0)) if 0 <= tau <= 3.0 else 0.0
        # From the east: the air moves west (−E).
        assert (n, e, d) == pytest.approx((0.0, -6.0 * f, -1.0 * f), abs=1e-12)
    assert w.gust_ned_m_s(3_500_000)[1] == pytest.approx(-6.0, abs=1e-12)


@pytest.mark.parametrize("from_deg, want",
                         [(0.0, (-1, 0)), (90.0, (0, -1)), (180.0, (1, 0)), (270.0, (0, 1))])
def test_the_mean_wind_blows_from_from_deg(from_deg, want):
    w = W.Wind(W.WindConfig(speed_m_s=5.0, from_deg=from_deg, down_m_s=0.5), np.random.default_rng(0), 0.004)
    assert w.mean_ned_m_s(10.0) == pytest.approx((5 * want[0], 5 * want[1], 0.5), abs=1e-12)


def test_profiles_follow_their_laws():
    power = W.WindConfig(speed_m_s=8.0, profile="power", power_exponent=0.2, reference_height_m=10.0)
    log = W.WindConfig(speed_m_s=8.0, profile="log", roughness_length_m=0.1, reference_height_m=10.0)
    for h in (0.5, 2.0, 10.0, 40.0):
        assert W.profile_factor(power, h) == pytest.approx((h / 10.0) ** 0.2, rel=1e-12)
        assert W.profile_factor(log, h) == pytest.approx(math.log(h / 0.1) / math.log(100.0), rel=1e-12)
    assert W.profile_factor(power, 0.0) == 0.0
    assert W.profile_factor(log, 0.05) == 0.0
    assert W.profile_factor(W.WindConfig(speed_m_s=8.0), 123.0) == 1.0


def test_turbulence_from_the_wind_uses_the_mean_wind_at_20_ft():
    cfg = W.WindConfig(speed_m_s=10.0, profile="power", turbulence="wind")
    w = W.Wind(cfg, np.random.default_rng(0), 0.004)
    assert w._w20 == pytest.approx(10.0 * (W.W20_HEIGHT_M / 10.0) ** (1 / 7), rel=1e-12)


def test_a_seed_gives_the_same_wind_and_another_seed_another():
    cfg = W.WindConfig(speed_m_s=3.0, turbulence="light")
    p, v = np.array([0.0, 0.0, -20.0]), np.zeros(3)

    def run(seed):
        w = W.Wind(cfg, np.random.default_rng(seed), 0.004)
        return np.array([w.step(k * 4000, p, v).copy() for k in range(500)])

    assert np.array_equal(run(7), run(7))
    assert not np.allclose(run(7), run(8))


def test_bad_wind_tables_are_refused_naming_the_field():
    with pytest.raises(config.ConfigError, match=r"wind\.turbulence.*one of"):
        W.build_wind({"turbulence": "hurricane"}, file="s.toml")
    with pytest.raises(config.ConfigError, match=r"wind\.gusts\[0\]\.duration_s"):
        W.build_wind({"gusts": [{"start_s": 1.0, "duration_s": 0.0, "peak_m_s": 3.0}]}, file="s.toml")
    with pytest.raises(config.ConfigError, match=r"wind\.speed_m_s"):
        W.build_wind({"speed_m_s": float("nan")}, file="s.toml")
    with pytest.raises(config.ConfigError, match="reference_height_m"):
        W.build_wind({"profile": "log", "reference_height_m": 0.01}, file="s.toml")


def _hover_in(wind: dict, drag_lin: float, seconds: float, airframe: str = "iris"):
    import dataclasses

    from mavsitl.engine.simulator import Simulator
    from mavsitl.physics.airframe import BodyDrag, load_airframe

    af = load_airframe(airframe)
    af = dataclasses.replace(af, drag=BodyDrag(linear_N_per_m_s=(drag_lin,) * 3))
    sim = Simulator.from_options(airframe=af, seed=0, wind=wind, log_rate_hz=50.0)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=60_000_000)
    ap.takeoff(10.0)
    ap.arm()
    sim.run_for(seconds)
    return sim, af


def test_the_hover_tilt_in_a_steady_wind_is_atan_drag_over_weight():
    """Isotropic linear drag c: holding position in a wind w, thrust balances weight and c·w, so the
    body's z axis leans atan(c·w / (m g)) into the wind (the truth, averaged over the last 10 s)."""
    c, w = 0.35, 6.0
    sim, af = _hover_in({"speed_m_s": w, "from_deg": 270.0}, c, 40.0)
    log = sim.log
    last = log.t_s > log.t_s[-1] - 10.0
    q = log.q_nb_wxyz[last]
    # R_nb[2, 2] = 1 − 2(x² + y²): the cosine of the angle between the body z axis and the vertical.
    tilt = np.arccos(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2))
    want = math.atan(c * w / (af.mass_kg * af.gravity_m_s2))
    assert float(np.mean(tilt)) == pytest.approx(want, rel=0.01)
    # Leaning into a wind from the west: the thrust's horizontal part points west (roll left, −).
    roll = np.arctan2(2 * (q[:, 0] * q[:, 1] + q[:, 2] * q[:, 3]), 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2))
    assert float(np.mean(roll)) < 0.0
    assert np.all(np.abs(log.wind_ned_m_s[last] - [0.0, w, 0.0]) < 1e-12)
    # It held its position while doing so.
    assert np.max(np.abs(log.p_ned_m[last, :2])) < 0.5
    sim.close()


def test_calm_air_changes_nothing():
    """No wind table and a calm one fly bit for bit the same flight (the wind's generator is spawned
    only when there is wind, after the sensors' children)."""
    a, _ = _hover_in({}, 0.35, 5.0)
    b, _ = _hover_in({"speed_m_s": 0.0}, 0.35, 5.0)
    assert np.array_equal(a.log.p_ned_m, b.log.p_ned_m)
    assert np.all(a.log.wind_ned_m_s == 0.0)
    a.close()
    b.close()


@pytest.mark.parametrize("a_u, a_v, a_w, dt", [(0.1, 0.1, 0.8, 0.02), (5.0, 5.0, 30.0, 0.004),
                                              (3e-3, 3e-3, 1e-2, 0.02)])
def test_the_closed_form_discretization_equals_van_loans(a_u, a_v, a_w, dt):
    """The wind's closed-form transition and noise factor against the matrix-exponential form (a
    second implementation), including slow filters where the elementary integrals would cancel."""
    v = 4.0
    A, B, _C = W._shaping_filters(1.0, 1.0, v / a_u, v / a_w, v)
    A[1:3, 1:3] = [[0.0, 1.0], [-a_v**2, -2 * a_v]]
    phi, chol = W.discretize(A, B, math.pi, dt)
    phi_c, chol_c = W.discretize_closed_form(a_u, a_v, a_w, math.pi, dt)
    np.testing.assert_allclose(phi_c, phi, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(chol_c @ chol_c.T, chol @ chol.T, rtol=1e-8, atol=1e-300)


def test_dryden_scales_at_10_100_1000_ft_are_the_spec_values():
    # MIL-F-8785C low altitude, by hand: L_u = h / (0.177 + 0.000823 h)^1.2 ft, σ_u/σ_w = (…)^-0.4.
    for h_ft, l_u_ft, ratio in ((10.0, 10.0 / 0.18523**1.2, 0.18523**-0.4),
                                (100.0, 100.0 / 0.2593**1.2, 0.2593**-0.4),
                                (1000.0, 1000.0 / 1.0**1.2, 1.0)):
        l_uv, l_w, s_uv, s_w = W.dryden_scales(h_ft * 0.3048, 10.0)
        assert l_uv / 0.3048 == pytest.approx(l_u_ft, rel=1e-12)
        assert l_w / 0.3048 == pytest.approx(h_ft, rel=1e-12)
        assert s_uv / s_w == pytest.approx(ratio, rel=1e-12) and s_w == pytest.approx(1.0, rel=1e-12)
    # Clamped outside 10–1000 ft.
    assert W.dryden_scales(1.0, 10.0) == W.dryden_scales(10 * 0.3048, 10.0)
    assert W.dryden_scales(900.0, 10.0) == W.dryden_scales(1000 * 0.3048, 10.0)


def test_the_turbulence_stays_at_its_sigma_when_airspeed_and_height_change():
    """An ensemble over seeds: 10 s at 1 m/s and 3 m, then a step to 10 m/s and 30 m. Right after
    the step (the filters' time constants L/V are seconds to minutes) each component's spread is the
    new σ, within 10 % (400 members: the estimator's own 1σ is 3.5 %)."""
    cfg = W.WindConfig(turbulence="moderate")
    ends = []
    for seed in range(400):
        w = W.Wind(cfg, np.random.default_rng(seed), 0.02)
        for _ in range(500):
            w.turbulence_step(3.0, 1.0)
        ends.append(w.turbulence_step(30.0, 10.0))
    _l_uv, _l_w, s_uv, s_w = W.dryden_scales(30.0, W.W20_BY_LEVEL_M_S["moderate"])
    # The filters were discretized at the 5 % bucket's centre: compare with its σ (within 2.5 %).
    assert np.std(np.array(ends), axis=0) == pytest.approx([s_uv, s_uv, s_w], rel=0.10)


def test_the_first_turbulence_sample_is_already_at_its_sigma():
    cfg = W.WindConfig(turbulence="severe")
    first = np.array([W.Wind(cfg, np.random.default_rng(s), 0.02).turbulence_step(30.0, 5.0)
                      for s in range(400)])
    _l_uv, _l_w, s_uv, s_w = W.dryden_scales(30.0, W.W20_BY_LEVEL_M_S["severe"])
    assert np.std(first, axis=0) == pytest.approx([s_uv, s_uv, s_w], rel=0.10)


def test_turbulence_without_a_mean_wind_drifts_at_the_levels_wind():
    w = W.Wind(W.WindConfig(turbulence="light"), np.random.default_rng(0), 0.02)
    assert w._min_airspeed_m_s == pytest.approx(15 * W.KT_M_S)
    w = W.Wind(W.WindConfig(turbulence="light", speed_m_s=3.0), np.random.default_rng(0), 0.02)
    assert w._min_airspeed_m_s == W.MIN_AIRSPEED_M_S


def _axes_twins(v_ned_m_s, speed_m_s=5.0, from_deg=270.0, seed=4):
    """A Wind stepped with the vehicle at v_ned_m_s, and its twin's filter outputs (u, v, w) fed the
    same airspeed directly: the same generator, so the same draws."""
    cfg = W.WindConfig(speed_m_s=speed_m_s, from_deg=from_deg, turbulence="moderate")
    p = np.array([0.0, 0.0, -20.0])
    w, twin = W.Wind(cfg, np.random.default_rng(seed)), W.Wind(cfg, np.random.default_rng(seed))
    mean = np.array(w.mean_ned_m_s(20.0))
    airspeed = float(np.linalg.norm(np.asarray(v_ned_m_s) - mean))
    got, uvw = [], []
    for k in range(200):
        w.step(k * 20_000, p, np.asarray(v_ned_m_s, dtype=float))
        got.append(w.turbulence_ned_m_s.copy())
        uvw.append(twin.turbulence_step(20.0, max(airspeed, W.MIN_AIRSPEED_M_S)))
    return mean, np.array(got), np.array(uvw)


def test_a_vehicle_flying_crosswind_gets_the_longitudinal_turbulence_along_its_own_airspeed():
    """10 m/s north in a 5 m/s wind from the west (the air goes east): the relative wind, the mean air
    relative to the vehicle, is (−10, 5) m/s, so u lies along (−10, 5)/√125 — not along the mean wind
    (east) — and v 90° to its right, w down; each NED component is exactly that rotation of the
    filters' (u, v, w)."""
    v_vehicle = (10.0, 0.0, 0.0)
    mean, got, uvw = _axes_twins(v_vehicle)
    rel = (mean - np.array(v_vehicle))[:2]
    ax = rel / np.linalg.norm(rel)
    right = np.array([-ax[1], ax[0]])  # 90° clockwise from the axis, seen from above (NED)
    assert got[:, 0] == pytest.approx(uvw[:, 0] * ax[0] + uvw[:, 1] * right[0], abs=1e-12)
    assert got[:, 1] == pytest.approx(uvw[:, 0] * ax[1] + uvw[:, 1] * right[1], abs=1e-12)
    assert got[:, 2] == pytest.approx(uvw[:, 2], abs=1e-12)
    assert got @ np.r_[ax, 0.0] == pytest.approx(uvw[:, 0], abs=1e-12)  # along its airspeed: u
    # Along the mean wind (east) it would have been u: it is not.
    assert not np.allclose(got[:, 1], uvw[:, 0], atol=1e-3)


def test_below_the_axis_floor_the_turbulence_axes_are_the_mean_winds():
    """Drifting with the air (0.5 m/s of horizontal airspeed, under AXIS_MIN_AIRSPEED_M_S), the
    direction of the relative wind means nothing: u lies along the mean wind (east, from 270°)."""
    mean, got, uvw = _axes_twins((0.5, 5.0, 0.0))
    assert got[:, 1] == pytest.approx(uvw[:, 0], abs=1e-12)   # u east
    assert got[:, 0] == pytest.approx(-uvw[:, 1], abs=1e-12)  # v to its right: south
    assert got[:, 2] == pytest.approx(uvw[:, 2], abs=1e-12)


def test_in_a_hover_the_turbulence_axes_are_the_mean_winds():
    mean, got, uvw = _axes_twins((0.0, 0.0, 0.0), from_deg=0.0)  # from the north: the air goes south
    assert got[:, 0] == pytest.approx(-uvw[:, 0], abs=1e-12)
    assert got[:, 1] == pytest.approx(-uvw[:, 1], abs=1e-12)
