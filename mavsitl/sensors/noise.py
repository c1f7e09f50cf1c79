"""Noise toolbox: the error processes of inertial and other sensors, drawn in blocks from a seeded RNG.

Error model of one axis, per sample k at a fixed sample period dt (Maybeck's discrete forms, as in
Gazebo's IMU plugin):

- white noise from a noise density N (unit/√Hz): ``σ_d = N / √dt``;
- a bias process ``b_k = φ·b_(k−1) + q·w_k``. Given a driving random-walk density K (unit/s/√Hz) and a
  correlation time τ: ``φ = e^(−dt/τ)``, ``q = K·√(τ/2·(1 − e^(−2dt/τ)))``, a first-order Gauss–Markov
  process ("bias instability") with stationary σ = K·√(τ/2); with τ = ∞ it is the pure bias random walk
  ``q = K·√dt``. :func:`gauss_markov` also takes the stationary σ directly;
- a turn-on bias drawn once, a fixed offset, a scale factor, quantization and saturation (applied by
  the sensor to the full reading, see :func:`quantize` and :func:`saturate`).

System state:  the bias b (unit), per axis.
System input:  none (the truth is added by the sensor).
System output: the additive error e_k = offset + turn-on + b_k + σ_d·n_k (unit), per axis.
Parameters:    σ_d, φ, q per axis; the RNG.

The stream of sample k depends only on the seed and k — not on how the caller groups its requests —
so a run is bit-identical however often the simulator calls the sensors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

DEFAULT_BLOCK = 1024


@njit(cache=True)
def _first_order(drive, phi, bias, out):
    """out[k] = φ·out[k−1] + drive[k] per column from out[−1] = bias, which ends as out[−1].

    The same operations, in the same order, as scipy.signal.lfilter([1], [1, −φ], drive, zi=φ·bias)
    (a transposed direct form II: y = x + z, z = φ·y), so the streams are bit-identical to it; scipy
    is not imported for it (its signal package takes 0.7 s of a run's start-up).
    """
    for j in range(drive.shape[1]):
        z = phi * bias[j]
        y = 0.0
        for k in range(drive.shape[0]):
            y = drive[k, j] + z
            out[k, j] = y
            z = phi * y
        bias[j] = y


def white_sigma(noise_density: float, dt_s: float) -> float:
    """Per-sample σ of white noise with density ``noise_density`` (unit/√Hz) sampled every ``dt_s``."""
    if dt_s <= 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    return noise_density / math.sqrt(dt_s)


def gauss_markov(dt_s: float, tau_s: float, *, drive_density: float | None = None,
                 sigma_ss: float | None = None) -> tuple[float, float]:
    """(φ, q) of ``b_k = φ·b_(k−1) + q·w_k``, from a driving density or a stationary σ (exactly one).

    ``tau_s = inf`` gives the pure random walk (φ = 1), which needs ``drive_density``.
    """
    if (drive_density is None) == (sigma_ss is None):
        raise ValueError("give exactly one of drive_density and sigma_ss")
    if dt_s <= 0 or not tau_s > 0:
        raise ValueError(f"dt_s and tau_s must be > 0, got {dt_s}, {tau_s}")
    if math.isinf(tau_s):
        if drive_density is None:
            raise ValueError("a random walk (tau_s = inf) has no stationary sigma; give drive_density")
        return 1.0, drive_density * math.sqrt(dt_s)
    phi = math.exp(-dt_s / tau_s)
    one_minus_phi2 = -math.expm1(-2.0 * dt_s / tau_s)
    if drive_density is not None:
        return phi, drive_density * math.sqrt(tau_s / 2.0 * one_minus_phi2)
    return phi, sigma_ss * math.sqrt(one_minus_phi2)


def quantize(x: float, lsb: float) -> float:
    return round(x / lsb) * lsb if lsb > 0 else x


def saturate(x: float, limit: float) -> float:
    return -limit if x < -limit else (limit if x > limit else x)


class ErrorStream:
    """The additive error of an n-axis sensor, sample after sample, generated ``block`` samples at once.

    Per block it draws one (block, 2n) array of standard normals (white | bias drive), so switching
    the bias off leaves the white noise sequence unchanged.
    """

    __slots__ = ("n_axes", "block", "_rng", "_white", "_phi", "_q", "_bias", "_offset", "_rows", "_start",
                 "_bias_on")

    def __init__(self, rng: np.random.Generator, *, white_sigma: Sequence[float], bias_phi: float = 1.0,
                 bias_q: Sequence[float] | float = 0.0, initial_bias: Sequence[float] | float = 0.0,
                 offset: Sequence[float] | float = 0.0, block: int = DEFAULT_BLOCK) -> None:
        self._white = np.asarray(white_sigma, dtype=float)
        self.n_axes = n = self._white.size
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self.block = int(block)
        self._rng = rng
        self._phi = float(bias_phi)
        self._q = np.broadcast_to(np.asarray(bias_q, dtype=float), (n,)).copy()
        self._bias = np.broadcast_to(np.asarray(initial_bias, dtype=float), (n,)).copy()
        self._offset = np.broadcast_to(np.asarray(offset, dtype=float), (n,)).copy()
        self._bias_on = bool(np.any(self._q != 0.0)) or self._phi != 1.0
        self._rows: list[list[float]] = []
        self._start = 0  # sample index of self._rows[0]

    def generate(self, count: int) -> np.ndarray:
        """The next ``count`` errors as a (count, n) array (a whole number of blocks is drawn)."""
        out = []
        need = count
        while need > 0:
            out.append(self._next_block())
            need -= self.block
        return np.concatenate(out)[:count] if out else np.zeros((0, self.n_axes))

    def _next_block(self) -> np.ndarray:
        n = self.n_axes
        z = self._rng.standard_normal((self.block, 2 * n))
        err = z[:, :n] * self._white
        if self._bias_on:
            b = np.empty((self.block, n))
            _first_order(z[:, n:] * self._q, self._phi, self._bias, b)
            err += b
        else:
            err += self._bias
        err += self._offset
        return err

    def row(self, k: int) -> list[float]:
        """The error of sample index k (k never decreases between calls; skipped rows are dropped)."""
        idx = k - self._start
        if idx < 0:
            raise ValueError(f"sample {k} was already consumed (stream at {self._start})")
        rows = self._rows
        while idx >= len(rows):
            idx -= len(rows)
            self._start += len(rows)
            rows = self._rows = self._next_block().tolist()
        return rows[idx]

    @property
    def bias(self) -> np.ndarray:
        """The bias state at the end of the last generated block (for tests and logs)."""
        return self._bias.copy()
