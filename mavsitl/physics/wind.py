"""The air the vehicle flies in: a mean wind with a height profile, Dryden turbulence and 1 − cos gusts.

The wind is a velocity of the air mass in NED (m/s, where the air goes *to*); it acts on the vehicle
only through the airspeed (the kernel's drag uses v − wind), never as a force of its own.

- **Mean wind** ``speed_m_s`` from ``from_deg`` (the direction it blows *from*, clockwise from true
  north, as METAR and PX4 name it) at ``reference_height_m``, plus a vertical ``down_m_s``. Its
  profile with the height above home: ``constant``; ``power``, u(h) = u_ref (h / h_ref)^α (the
  Hellmann law, α = 1/7 for open country); ``log``, u(h) = u_ref ln(h / z0) / ln(h_ref / z0) (the
  neutral surface layer, z0 = 0.03 m for open flat terrain, Wieringa 1992).
- **Dryden turbulence**, the low-altitude forms of MIL-F-8785C §3.7.2 (MIL-HDBK-1797 Appendix B): scales
  L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 and intensities σ_w = 0.1 W20, σ_u = σ_v = σ_w /
  (0.177 + 0.000823 h)^0.4 (h in ft, 10 ≤ h ≤ 1000, clamped), W20 the wind at 20 ft: 15, 30, 45 kt for
  light, moderate, severe, or the mean wind's own at 6.1 m. Each component is white noise through the
  spec's transfer function at the airspeed V (the speed of the vehicle through the mean air mass, at
  least ``MIN_AIRSPEED_M_S``):
  H_u(s) = σ_u √(2 L_u / (π V)) / (1 + (L_u / V) s),
  H_v,w(s) = σ √(L / (π V)) (1 + √3 (L / V) s) / (1 + (L / V) s)²,
  so that |H(jω)|² is the spec's one-sided PSD Φ(ω). u lies along the relative wind (the air's velocity
  relative to the vehicle, mean wind − v, horizontal part: the spec's axes follow the flight path through
  the air), v 90° to its right, w down; below ``AXIS_MIN_AIRSPEED_M_S`` of horizontal airspeed that
  direction is the vehicle's own wobble, and u lies along the mean wind instead (the same axes in a hover
  in a steady wind). The filters are discretized exactly for the update interval (the state transition
  and the process noise by Van Loan's method), so the sampled process has exactly the continuous one's
  covariance; they are recomputed when V or h moves to another 5 % bucket. The turbulence is updated
  every ``TURBULENCE_DT_S`` (50 Hz, more than 10× the highest corner frequency V/L of the forms at the
  10 ft floor and 15 m/s) and held in between: it costs the loop a fifth of a per-block update.
- **Discrete gusts** of the 1 − cos shape (CS-25.341): u(t) = (U/2)(1 − cos(2π (t − t0) / T)) for
  t0 ≤ t ≤ t0 + T, zero outside, horizontal from ``from_deg`` plus an optional vertical part.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mavsitl import config
from mavsitl.config import param

FT_M = 0.3048
KT_M_S = 1852.0 / 3600.0
W20_HEIGHT_M = 20.0 * FT_M
# MIL-F-8785C Figure 10 (low altitude): the wind at 20 ft of each turbulence level.
W20_BY_LEVEL_M_S = {"light": 15.0 * KT_M_S, "moderate": 30.0 * KT_M_S, "severe": 45.0 * KT_M_S}
MIN_HEIGHT_M = 10.0 * FT_M     # the low-altitude forms hold from 10 ft ...
MAX_HEIGHT_M = 1000.0 * FT_M   # ... to 1000 ft
# Dryden's shaping filters have time constants L/V: a hovering vehicle in calm air (V → 0) would
# freeze the field. 1 m/s keeps L/V at most ~L seconds, the eddies a still vehicle sees drift past.
MIN_AIRSPEED_M_S = 1.0
# Below this horizontal airspeed the relative wind's direction is set by the vehicle's own small
# motions and would spin the turbulence axes about; the mean wind's direction is used instead.
AXIS_MIN_AIRSPEED_M_S = 1.0
TURBULENCE_DT_S = 0.02
_BUCKET = math.log(1.05)
_MAX_CACHED = 512


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class GustSpec:
    start_s: float = param(unit="s", doc="simulated time the gust begins", check=config.non_negative())
    duration_s: float = param(unit="s", doc="the whole gust, rise and fall (2H of CS-25)",
                              check=config.positive())
    peak_m_s: float = param(unit="m/s", doc="horizontal peak speed U", check=config.finite())
    from_deg: float = param(0.0, unit="deg", doc="direction the gust blows from, clockwise from north",
                            check=config.in_range(0.0, 360.0))
    peak_down_m_s: float = param(0.0, unit="m/s", doc="vertical peak, positive down",
                                 check=config.finite())


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class WindConfig:
    speed_m_s: float = param(0.0, unit="m/s", doc="mean horizontal wind at reference_height_m",
                             check=config.non_negative())
    from_deg: float = param(0.0, unit="deg", doc="direction the wind blows from, clockwise from true north",
                            check=config.in_range(0.0, 360.0))
    down_m_s: float = param(0.0, unit="m/s", doc="vertical wind, positive down (NED)", check=config.finite())
    reference_height_m: float = param(10.0, unit="m", doc="height of speed_m_s (METAR: 10 m)",
                                      check=config.positive())
    profile: str = param("constant", unit="1", doc="mean wind with height: constant, power or log",
                         check=config.one_of("constant", "power", "log"))
    power_exponent: float = param(1.0 / 7.0, unit="1", doc="Hellmann exponent α of the power profile",
                                  check=config.in_range(0.0, 1.0))
    roughness_length_m: float = param(0.03, unit="m", doc="z0 of the log profile (open flat terrain)",
                                      check=config.positive())
    turbulence: str = param(
        "none", unit="1", doc="Dryden level: none, light, moderate, severe, or wind (W20 from the mean wind)",
        check=config.one_of("none", "light", "moderate", "severe", "wind"))
    gusts: tuple[GustSpec, ...] = param((), unit="1", doc="discrete 1 − cos gusts")

    def __post_init__(self) -> None:
        if self.profile == "log" and self.reference_height_m <= self.roughness_length_m:
            raise ValueError(f"field 'reference_height_m': must exceed roughness_length_m "
                             f"({self.roughness_length_m} m) for the log profile")

    @property
    def calm(self) -> bool:
        return self.speed_m_s == 0.0 and self.down_m_s == 0.0 and self.turbulence == "none" and not self.gusts


def build_wind(table: dict, *, file: str = "<config>", prefix: str = "wind") -> WindConfig:
    return config.build(WindConfig, table, file=file, prefix=prefix)


def _gust_entry(g: GustSpec) -> tuple:
    return (round(g.start_s * 1e6), g.duration_s, g.peak_m_s, -math.cos(math.radians(g.from_deg)),
            -math.sin(math.radians(g.from_deg)), g.peak_down_m_s)


def make_wind(cfg: WindConfig | None, rng: np.random.Generator, dt_s: float) -> Wind | None:
    """The run's Wind (None in calm air), its generator a child spawned from the run's ``rng`` (so the
    streams drawn from ``rng`` before it stay the same with or without wind); ``dt_s`` is the caller's
    step, and the turbulence runs at TURBULENCE_DT_S unless that step is longer."""
    if cfg is None or cfg.calm:
        return None
    return Wind(cfg, rng.spawn(1)[0], max(dt_s, TURBULENCE_DT_S))


def profile_factor(cfg: WindConfig, height_m: float) -> float:
    """u(h) / u(h_ref) of the mean wind (0 at and below the ground, for the power and log laws)."""
    if cfg.profile == "constant":
        return 1.0
    if cfg.profile == "power":
        return (height_m / cfg.reference_height_m) ** cfg.power_exponent if height_m > 0.0 else 0.0
    z0 = cfg.roughness_length_m
    return math.log(height_m / z0) / math.log(cfg.reference_height_m / z0) if height_m > z0 else 0.0


def dryden_scales(height_m: float, w20_m_s: float) -> tuple[float, float, float, float]:
    """(L_u = L_v, L_w in m; σ_u = σ_v, σ_w in m/s) of MIL-F-8785C's low-altitude model."""
    h_ft = min(max(height_m, MIN_HEIGHT_M), MAX_HEIGHT_M) / FT_M
    k = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * w20_m_s
    return h_ft / k**1.2 * FT_M, h_ft * FT_M, sigma_w / k**0.4, sigma_w


def dryden_psd(omega_rad_s: np.ndarray, sigma_m_s: float, scale_m: float, airspeed_m_s: float,
               component: str) -> np.ndarray:
    """The spec's one-sided temporal PSD Φ(ω) in (m/s)²/(rad/s) of component 'u', 'v' or 'w'."""
    x = scale_m * np.asarray(omega_rad_s) / airspeed_m_s
    if component == "u":
        return sigma_m_s**2 * 2.0 * scale_m / (math.pi * airspeed_m_s) / (1.0 + x * x)
    return sigma_m_s**2 * scale_m / (math.pi * airspeed_m_s) * (1.0 + 3.0 * x * x) / (1.0 + x * x) ** 2


def _shaping_filters(sigma_uv: float, sigma_w: float, l_uv: float, l_w: float,
                     v: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block-diagonal (A, B, C) of the u (1 state), v and w (2 states each) filters; input intensity π."""
    A, B, C = np.zeros((5, 5)), np.zeros((5, 3)), np.zeros((3, 5))
    t = l_uv / v
    A[0, 0], B[0, 0] = -1.0 / t, 1.0
    C[0, 0] = sigma_uv * math.sqrt(2.0 * l_uv / (math.pi * v)) / t
    for row, (sigma, scale, at) in enumerate(((sigma_uv, l_uv, 1), (sigma_w, l_w, 3)), start=1):
        t = scale / v
        k = sigma * math.sqrt(scale / (math.pi * v))
        # Controllable canonical form of k (1 + √3 t s) / (1 + t s)².
        A[at, at + 1] = 1.0
        A[at + 1, at], A[at + 1, at + 1] = -1.0 / t**2, -2.0 / t
        B[at + 1, row] = 1.0
        C[row, at], C[row, at + 1] = k / t**2, k * math.sqrt(3.0) / t
    return A, B, C


def discretize(A: np.ndarray, B: np.ndarray, intensity: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretization of dx = A x dt + B dW (white noise of the given intensity): the transition
    e^{A dt} and a Cholesky factor of the process noise covariance ∫₀^dt e^{Aτ} B q Bᵀ e^{Aᵀτ} dτ
    (Van Loan, 1978)."""
    from scipy.linalg import expm

    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = intensity * B @ B.T
    M[n:, n:] = A.T
    E = expm(M * dt_s)
    phi = E[n:, n:].T
    q = phi @ E[:n, n:]
    q = 0.5 * (q + q.T)
    return phi, np.linalg.cholesky(q + 1e-300 * np.eye(n))


def _moments(b: float, d: float) -> tuple[float, float, float]:
    """∫₀^d τⁿ e^{−bτ} dτ for n = 0, 1, 2, through the regularized incomplete gamma function (stable
    also when b·d is tiny, where the elementary forms cancel)."""
    from scipy.special import gammainc

    x = b * d
    return (gammainc(1, x) / b, gammainc(2, x) / b**2, 2.0 * gammainc(3, x) / b**3)


def discretize_closed_form(a_u: float, a_v: float, a_w: float, intensity: float,
                           dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`discretize` of the block-diagonal Dryden filters (poles −a_u; −a_v, −a_w double) in
    closed form: e^{At} = e^{−at} [[1 + at, t], [−a²t, 1 − at]] for a double pole, and the process
    noise q ∫ g gᵀ with g(τ) = e^{−aτ} (τ, 1 − aτ) — ~100× cheaper than the matrix exponential."""
    phi, chol = np.zeros((5, 5)), np.zeros((5, 5))
    q, d = intensity, dt_s
    e = math.exp(-a_u * d)
    phi[0, 0] = e
    chol[0, 0] = math.sqrt(q * -math.expm1(-2.0 * a_u * d) / (2.0 * a_u))
    for at, a in ((1, a_v), (3, a_w)):
        e = math.exp(-a * d)
        phi[at, at], phi[at, at + 1] = e * (1.0 + a * d), e * d
        phi[at + 1, at], phi[at + 1, at + 1] = -e * a * a * d, e * (1.0 - a * d)
        i0, i1, i2 = _moments(2.0 * a, d)
        q11, q12, q22 = q * i2, q * (i1 - a * i2), q * (i0 - 2.0 * a * i1 + a * a * i2)
        l11 = math.sqrt(q11)
        l21 = q12 / l11
        chol[at, at], chol[at + 1, at], chol[at + 1, at + 1] = l11, l21, math.sqrt(max(q22 - l21 * l21, 0.0))
    return phi, chol


class Wind:
    """The wind at the vehicle, advanced once per ``dt_s`` by :meth:`step` (the engine's block)."""

    def __init__(self, cfg: WindConfig, rng: np.random.Generator, dt_s: float = TURBULENCE_DT_S) -> None:
        self.cfg = cfg
        # The turbulence's update interval: step() may be called more often (the engine's block) and
        # holds it in between.
        self.dt_s = float(dt_s)
        self._dt_us = round(self.dt_s * 1e6)
        self._next_turbulence_us = -1
        self._rng = rng
        th = math.radians(cfg.from_deg)
        # Where the air goes: opposite to where it comes from.
        self._to_n, self._to_e = -math.cos(th), -math.sin(th)
        self._gusts = [_gust_entry(g) for g in cfg.gusts]
        level = cfg.turbulence
        if level == "none":
            self._w20 = 0.0
        elif level == "wind":
            self._w20 = cfg.speed_m_s * profile_factor(cfg, W20_HEIGHT_M)
        else:
            self._w20 = W20_BY_LEVEL_M_S[level]
        self._x = np.zeros(5)
        self._phi_x = np.empty(5)  # work buffers: the per-update path allocates no arrays
        self._uvw = np.zeros(3)
        # Without a mean wind the eddies of a turbulence level still drift past a hovering vehicle
        # with the wind that level stands for (W20); at 1 m/s they would be a quasi-static offset.
        self._min_airspeed_m_s = max(MIN_AIRSPEED_M_S, self._w20 if cfg.speed_m_s == 0.0 else 0.0)
        self._current: tuple | None = None  # the filter the state is in (see turbulence_step)
        self._cache: dict[tuple[int, int], tuple] = {}
        self._bucket = (math.inf, -math.inf, math.inf, -math.inf, None)  # h and V bounds of the last
        self._noise = np.empty((0, 5))
        self._k = 0
        self.turbulence_ned_m_s = np.zeros(3)
        self.wind_ned_m_s = np.zeros(3)

    def add_gust(self, gust: GustSpec) -> None:
        """One more 1 − cos gust (a scenario event's), from its own start_s on."""
        self._gusts.append(_gust_entry(gust))

    @property
    def turbulent(self) -> bool:
        return self._w20 > 0.0

    def mean_ned_m_s(self, height_m: float) -> tuple[float, float, float]:
        s = self.cfg.speed_m_s * profile_factor(self.cfg, height_m)
        return s * self._to_n, s * self._to_e, self.cfg.down_m_s

    def gust_ned_m_s(self, t_us: int) -> tuple[float, float, float]:
        n = e = d = 0.0
        for t0_us, dur_s, peak, to_n, to_e, peak_d in self._gusts:
            tau = (t_us - t0_us) * 1e-6
            if 0.0 <= tau <= dur_s:
                f = 0.5 * (1.0 - math.cos(2.0 * math.pi * tau / dur_s))
                n += f * peak * to_n
                e += f * peak * to_e
                d += f * peak_d
        return n, e, d

    def _filters(self, height_m: float, airspeed_m_s: float) -> tuple:
        h = min(max(height_m, MIN_HEIGHT_M), MAX_HEIGHT_M)
        v = max(airspeed_m_s, MIN_AIRSPEED_M_S)
        h_lo, h_hi, v_lo, v_hi, last = self._bucket
        if h_lo <= h < h_hi and v_lo <= v < v_hi:
            return last
        key = (round(math.log(h) / _BUCKET), round(math.log(v) / _BUCKET))
        got = self._cache.get(key)
        if got is None:
            h_b, v_b = math.exp(key[0] * _BUCKET), math.exp(key[1] * _BUCKET)
            l_uv, l_w, s_uv, s_w = dryden_scales(h_b, self._w20)
            _A, _B, C = _shaping_filters(s_uv, s_w, l_uv, l_w, v_b)
            phi, chol = discretize_closed_form(v_b / l_uv, v_b / l_uv, v_b / l_w, math.pi, self.dt_s)

            if len(self._cache) >= _MAX_CACHED:
                self._cache.clear()
            a_uv, a_w = v_b / l_uv, v_b / l_w
            # The stationary standard deviations of the filter states (Lyapunov, intensity π):
            # π/(2a) for u; diag(π/(4a³), π/(4a)) for the double-pole v and w (no cross term).
            sd = np.sqrt(math.pi * np.array([0.5 / a_uv, 0.25 / a_uv**3, 0.25 / a_uv,
                                             0.25 / a_w**3, 0.25 / a_w]))
            got = self._cache[key] = (phi, chol, C, sd)
        self._bucket = (math.exp((key[0] - 0.5) * _BUCKET), math.exp((key[0] + 0.5) * _BUCKET),
                        math.exp((key[1] - 0.5) * _BUCKET), math.exp((key[1] + 0.5) * _BUCKET), got)
        return got

    def turbulence_step(self, height_m: float, airspeed_m_s: float) -> np.ndarray:
        """Advance the Dryden filters by dt_s; the (u, v, w) turbulence in the spec's axes (a new array)."""
        return self._advance(height_m, airspeed_m_s).copy()

    def _advance(self, height_m: float, airspeed_m_s: float) -> np.ndarray:
        """turbulence_step into a buffer that the next call overwrites."""
        got = self._filters(height_m, airspeed_m_s)
        phi, chol, C, sd = got
        if got is not self._current:
            # The states' stationary spread depends on V/L: carried over unscaled, a slow filter's
            # state would give a fast one several σ (and the reverse). Rescaled, the process stays
            # stationary, its σ the spec's, whatever the vehicle does; the first one starts there too.
            if self._current is None:
                self._x = sd * self._rng.standard_normal(5)
            else:
                self._x *= sd / self._current[3]
            self._current = got
        if self._k >= len(self._noise):
            # In blocks: one generator call per 1024 steps instead of one per step.
            self._noise = self._rng.standard_normal((1024, 5))
            self._k = 0
        np.dot(phi, self._x, out=self._phi_x)
        np.dot(chol, self._noise[self._k], out=self._x)
        self._x += self._phi_x
        self._k += 1
        return np.dot(C, self._x, out=self._uvw)

    def step(self, t_us: int, p_ned_m: np.ndarray, v_ned_m_s: np.ndarray) -> np.ndarray:
        """The wind at the vehicle (NED, m/s) for the next dt_s; also kept in ``wind_ned_m_s``."""
        height_m = -float(p_ned_m[2])
        mn, me, md = self.mean_ned_m_s(height_m)
        gn, ge, gd = self.gust_ned_m_s(t_us) if self._gusts else (0.0, 0.0, 0.0)
        out = self.wind_ned_m_s
        out[0], out[1], out[2] = mn + gn, me + ge, md + gd
        if self._w20 > 0.0:
            t = self.turbulence_ned_m_s
            if t_us >= self._next_turbulence_us:
                self._next_turbulence_us = t_us + self._dt_us
                # The relative wind (the mean air's velocity relative to the vehicle): its sign makes
                # the axes those of the mean wind in a hover, so a vehicle that starts moving turns
                # them instead of flipping them.
                rn, re, rd = mn - v_ned_m_s[0], me - v_ned_m_s[1], md - v_ned_m_s[2]
                horizontal2 = rn * rn + re * re
                airspeed = math.sqrt(horizontal2 + rd * rd)
                u, v, w = self._advance(height_m, max(airspeed, self._min_airspeed_m_s))
                if horizontal2 > AXIS_MIN_AIRSPEED_M_S * AXIS_MIN_AIRSPEED_M_S:
                    k = 1.0 / math.sqrt(horizontal2)
                    ax_n, ax_e = rn * k, re * k
                else:
                    ax_n, ax_e = self._to_n, self._to_e
                # u along the axis, v 90° to its right (east of a northward one), w down.
                t[0], t[1], t[2] = u * ax_n - v * ax_e, u * ax_e + v * ax_n, w
            out += t
        return out
