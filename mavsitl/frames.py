"""Rotations and frame conversions, in one place.

Conventions (the whole code base):

- world frame NED (x north, y east, z down); body frame FRD (x forward, y right, z down);
- a quaternion is Hamilton, scalar first ``[w, x, y, z]``, and rotates body FRD into world NED:
  ``v_ned = q ⊗ v_frd ⊗ q*`` (PX4's ``vehicle_attitude.q``, MAVLink's HIL_STATE_QUATERNION);
- Euler angles are ZYX (yaw ψ, then pitch θ, then roll φ), only for input and display:
  ``R_nb = Rz(ψ)·Ry(θ)·Rx(φ)`` — the paper's eq. (2).

ENU/FLU (ROS, Gazebo) conversions also live here so no other module does frame math.
"""

from __future__ import annotations

import numpy as np


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """ZYX Euler angles → quaternion [w, x, y, z] (body FRD → world NED)."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def euler_from_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """Quaternion [w, x, y, z] → ZYX Euler angles (roll, pitch, yaw) in rad; pitch clamped at ±90°."""
    w, x, y, z = q_wxyz
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def dcm_from_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix R_nb (v_ned = R_nb @ v_frd) of a unit quaternion [w, x, y, z]."""
    w, x, y, z = q_wxyz
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def dcm_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """The paper's eq. (2): R = R(Z, ψ)·R(Y, θ)·R(X, φ)."""
    cf, sf = np.cos(roll_rad), np.sin(roll_rad)
    ct, st = np.cos(pitch_rad), np.sin(pitch_rad)
    cp, sp = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array(
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    )


def quat_multiply(a_wxyz: np.ndarray, b_wxyz: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b."""
    aw, ax, ay, az = a_wxyz
    bw, bx, by, bz = b_wxyz
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conjugate(q_wxyz: np.ndarray) -> np.ndarray:
    return np.array([q_wxyz[0], -q_wxyz[1], -q_wxyz[2], -q_wxyz[3]])


def rotate_frd_to_ned(q_nb_wxyz: np.ndarray, v_frd: np.ndarray) -> np.ndarray:
    return dcm_from_quat(q_nb_wxyz) @ np.asarray(v_frd, dtype=float)


def rotate_ned_to_frd(q_nb_wxyz: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    return dcm_from_quat(q_nb_wxyz).T @ np.asarray(v_ned, dtype=float)


def euler_rates_matrix(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """The paper's eq. (7): R_A⁻¹ with Ψ̇ = R_A⁻¹·P (singular at θ = ±90°; a cross-check only)."""
    sf, cf = np.sin(roll_rad), np.cos(roll_rad)
    ct, tt = np.cos(pitch_rad), np.tan(pitch_rad)
    return np.array([[1, sf * tt, cf * tt], [0, cf, -sf], [0, sf / ct, cf / ct]])


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    v = np.asarray(v_ned, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def frd_to_flu(v_frd: np.ndarray) -> np.ndarray:
    v = np.asarray(v_frd, dtype=float)
    return np.array([v[0], -v[1], -v[2]])


def wrap_pi(angle_rad: float) -> float:
    """An angle wrapped to (−π, π]."""
    a = (angle_rad + np.pi) % (2 * np.pi) - np.pi
    return float(np.pi if a == -np.pi else a)
