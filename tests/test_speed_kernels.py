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


def test_flight_modes_are_pymavlinks_px4_custom_modes():
    from pymavlink import mavutil

    from mavsitl.autopilot.modes import FlightMode

    main = {m: getattr(mavutil, f"PX4_CUSTOM_MAIN_MODE_{m}") for m in
            ("MANUAL", "ALTCTL", "POSCTL", "AUTO", "OFFBOARD")}
    for mode in FlightMode:
        head, _, sub = mode.name.partition("_")
        assert mode.main_mode == main[head], mode
        want_sub = getattr(mavutil, f"PX4_CUSTOM_SUB_MODE_AUTO_{sub}") if head == "AUTO" else 0
        assert mode.sub_mode == want_sub, mode


def _mag_fusion_with_numpy(E, X, P, B, m, var, gate):
    """The former sequence: H = Rᵀ[B]× and pred = Rᵀ·B with numpy, three scalar fusions."""
    from mavsitl.frames import dcm_from_quat

    Bx = np.array([[0.0, -B[2], B[1]], [B[2], 0.0, -B[0]], [-B[1], B[0], 0.0]])
    idx = np.array([E.E_TH, E.E_TH + 1, E.E_TH + 2])
    worst = 0.0
    for k in range(3):
        R = dcm_from_quat(X[E.X_Q : E.X_Q + 4])
        H, pred = R.T @ Bx, R.T @ B
        worst = max(worst, E.fuse(X, P, idx, H[k].copy(), float(m[k] - pred[k]), var, gate))
    return worst


def test_magnetometer_fusion_kernel_is_the_numpy_sequence():
    import mavsitl.autopilot.estimator as E
    from mavsitl.frames import quat_from_euler

    rng = np.random.default_rng(3)
    B = np.array([0.216, 0.0095, 0.424])
    for _ in range(50):
        X = np.zeros(E.NX)
        X[E.X_Q : E.X_Q + 4] = quat_from_euler(*rng.uniform(-0.5, 0.5, 3))
        A = rng.standard_normal((E.NE, E.NE))
        P = A @ A.T * 1e-3 + np.eye(E.NE) * 1e-4
        m = B + rng.normal(0.0, 0.01, 3)
        X2, P2 = X.copy(), P.copy()
        got = E.fuse_mag(X, P, B, m, 0.01**2, 5.0)
        want = _mag_fusion_with_numpy(E, X2, P2, B, m, 0.01**2, 5.0)
        assert got == pytest.approx(want, rel=1e-12)
        np.testing.assert_allclose(X, X2, rtol=0, atol=1e-14)
        np.testing.assert_allclose(P, P2, rtol=1e-11, atol=1e-18)


def test_history_shift_kernel_is_the_numpy_update():
    import mavsitl.autopilot.estimator as E

    rng = np.random.default_rng(4)
    X = rng.standard_normal(E.NX)
    before = X[0:6].copy()
    hist = rng.standard_normal((64, 6))
    want = hist + (X[0:6] + 0.25 - before)
    X[0:6] += 0.25
    E.shift_history(X, before, hist)
    assert np.array_equal(hist, want) and np.array_equal(before, X[0:6])
    E.shift_history(X, before, hist)  # nothing moved: nothing changes
    assert np.array_equal(hist, want)
