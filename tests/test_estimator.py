"""The error-state EKF: Jacobians against finite differences, alignment, accuracy at rest."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavsitl.autopilot import estimator as E
from mavsitl.autopilot.params import default_params
from mavsitl.engine.simulator import Simulator
from mavsitl.frames import dcm_from_quat, quat_from_euler
from mavsitl.geodesy import Home
from mavsitl.physics.airframe import load_airframe


def _inject(q, dtheta):
    X = np.zeros(E.NX)
    X[E.X_Q : E.X_Q + 4] = q
    dx = np.zeros(E.NE)
    dx[E.E_TH : E.E_TH + 3] = dtheta
    E._inject(X, dx)
    return X[E.X_Q : E.X_Q + 4]


def test_attitude_error_is_a_world_frame_rotation():
    # q_true = exp(δθ) ⊗ q: R_true = Rot(δθ)·R, checked with scipy as the second implementation.
    from scipy.spatial.transform import Rotation

    q = quat_from_euler(0.3, -0.2, 1.1)
    d = np.array([1e-3, -2e-3, 1.5e-3])
    R_true = dcm_from_quat(_inject(q, d))
    R_ref = Rotation.from_rotvec(d).as_matrix() @ dcm_from_quat(q)
    np.testing.assert_allclose(R_true, R_ref, atol=1e-8)


def test_magnetometer_jacobian_matches_finite_differences():
    B = np.array([0.215, 0.013, 0.433])
    q = quat_from_euler(0.2, 0.1, -0.7)
    R = dcm_from_quat(q)
    Bx = np.array([[0.0, -B[2], B[1]], [B[2], 0.0, -B[0]], [-B[1], B[0], 0.0]])
    H = R.T @ Bx
    h = 1e-6
    num = np.zeros((3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        num[:, j] = (dcm_from_quat(_inject(q, d)).T @ B - dcm_from_quat(_inject(q, -d)).T @ B) / (2 * h)
    np.testing.assert_allclose(H, num, atol=1e-8)


def test_velocity_jacobian_matches_finite_differences():
    # δv̇ = −[s]× δθ: the F block of the prediction, against a perturbed nominal propagation.
    q = quat_from_euler(0.1, 0.2, 0.3)
    accel = np.array([0.5, -0.3, -9.6])
    gyro = np.zeros(3)
    Q = np.zeros(E.NQ)
    Q[E.Q_G] = 9.80665
    Q[E.Q_GPS_TAU] = Q[E.Q_BARO_TAU] = 60.0
    dt = 0.004

    def vel_after(dtheta):
        X = np.zeros(E.NX)
        X[E.X_Q : E.X_Q + 4] = _inject(q, dtheta)
        E.predict(X, np.zeros((E.NE, E.NE)), gyro, accel, dt, Q, np.zeros(3), np.zeros(3))
        return X[E.X_V : E.X_V + 3].copy()

    X = np.zeros(E.NX)
    X[E.X_Q : E.X_Q + 4] = q
    P = np.eye(E.NE) * 0.0
    P[E.E_TH, E.E_TH] = 1.0
    P[E.E_TH + 1, E.E_TH + 1] = 1.0
    P[E.E_TH + 2, E.E_TH + 2] = 1.0
    E.predict(X, P, gyro, accel, dt, Q, np.zeros(3), np.zeros(3))
    # After one step, cov(δv, δθ) = F_vθ·1: compare with the numeric derivative.
    h = 1e-6
    num = np.zeros((3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        num[:, j] = (vel_after(d) - vel_after(-d)) / (2 * h)
    np.testing.assert_allclose(P[E.E_V : E.E_V + 3, E.E_TH : E.E_TH + 3], num, rtol=1e-5, atol=1e-9)


def test_scalar_update_is_the_kalman_update():
    # One scalar fuse against the textbook K = P Hᵀ / (H P Hᵀ + R), P⁺ = (I − K H) P.
    rng = np.random.default_rng(1)
    A = rng.standard_normal((E.NE, E.NE))
    P = A @ A.T * 1e-3 + np.eye(E.NE) * 1e-4
    X = np.zeros(E.NX)
    X[E.X_Q] = 1.0
    Hfull = np.zeros(E.NE)
    Hfull[E.E_P + 2], Hfull[E.E_BBARO] = -1.0, 1.0
    K = P @ Hfull / (Hfull @ P @ Hfull + 0.04)
    P_ref = (np.eye(E.NE) - np.outer(K, Hfull)) @ P
    P2 = P.copy()
    E.fuse(X, P2, np.array([E.E_P + 2, E.E_BBARO]), np.array([-1.0, 1.0]), 0.1, 0.04, 100.0)
    np.testing.assert_allclose(P2, P_ref, atol=1e-15)
    np.testing.assert_allclose(X[E.X_P + 2], K[E.E_P + 2] * 0.1, rtol=1e-12)


def test_gate_rejects_an_outlier():
    P = np.eye(E.NE) * 0.01
    X = np.zeros(E.NX)
    X[E.X_Q] = 1.0
    ratio = E.fuse(X, P, np.array([E.E_P]), np.array([1.0]), 50.0, 0.01, 5.0)
    assert ratio > 1.0 and X[E.X_P] == 0.0


@pytest.mark.parametrize("yaw_deg", [0.0, 135.0, -60.0])
def test_alignment_and_rest_accuracy(yaw_deg):
    sim = Simulator.from_options(airframe="iris", seed=11, log_rate_hz=0)
    sim.vehicle.reset(q_nb_wxyz=quat_from_euler(0.0, 0.0, math.radians(yaw_deg)))
    sim.run(until_us=20_000_000)
    ekf = sim.autopilot.ekf
    assert ekf.converged() == (True, "")
    e = sim.autopilot.estimate
    q_err = dcm_from_quat(e.q_nb_wxyz).T @ dcm_from_quat(sim.vehicle.q_nb_wxyz)
    angle = math.degrees(math.acos(min(1.0, (np.trace(q_err) - 1) / 2)))
    # At rest an accelerometer bias is indistinguishable from a tilt (σ_b = 0.073 m/s² for the default
    # sensor: 0.43°), and the magnetometer turns a tilt error about north into ~2× as much yaw error
    # (the field's 63° inclination): 1° bounds the unobservable part.
    assert angle < 1.0
    np.testing.assert_allclose(e.p_ned_m, 0.0, atol=0.15)
    np.testing.assert_allclose(e.v_ned_m_s, 0.0, atol=0.05)


def test_parameters_reach_the_filter():
    af = load_airframe("iris")
    p = default_params(af)
    ekf = E.Ekf(p, home=Home(), gravity_m_s2=af.gravity_m_s2, mag_field_ned_gauss=(0.2, 0.0, 0.4))
    assert ekf.Q[E.Q_ACC_B] == p.MSL_EKF_AB_NOISE and ekf.Q[E.Q_GPS_TAU] == p.MSL_EKF_GPS_TAU
    assert ekf.Q[E.Q_BARO_TAU] == p.MSL_EKF_BAR_TAU
    assert ekf.declination_rad == 0.0
