"""The kernels that replaced library calls and numpy sequences on the hot path give the same numbers
as what they replaced (issue #17, speed): bit for bit where the operations are the same, else within
a few ulps."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.parametrize("phi", [1.0, 0.9999, 0.5, 0.0])
def test_first_order_bias_is_scipy_lfilter_bit_for_bit(phi):
    from scipy.signal import lfilter

    from mavsitl.sensors.noise import _first_order

    rng = np.random.default_rng(7)
    for n in (1, 2, 3):
        drive = rng.standard_normal((1024, n)) * rng.uniform(0.1, 3.0, n)
        bias = rng.standard_normal(n)
        ref, _ = lfilter([1.0], [1.0, -phi], drive, axis=0, zi=(phi * bias)[None, :])
        out = np.empty_like(drive)
        _first_order(drive, phi, bias, out)
        assert np.array_equal(out, ref)
        assert np.array_equal(bias, ref[-1])
