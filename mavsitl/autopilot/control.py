"""The control cascade: position → velocity → thrust vector and attitude → body rates → wrench.

System state:  integrators of the velocity loop (NED, m/s²) and of the rate loop (FRD, rad/s²).
System input:  the estimate (p_ned_m, v_ned_m_s, a_ned_m_s2, q_nb_wxyz, w_frd_rad_s) and a setpoint:
               PX4 trajectory-setpoint semantics per axis (a finite position is tracked with the
               velocity as feed-forward; a NaN position leaves that axis to the velocity; a NaN
               velocity leaves it to the acceleration), yaw (rad) and yaw rate (rad/s); or an
               attitude quaternion with a collective thrust; or body rates (FRD, rad/s) with a
               collective thrust (the attitude loop open). A thrust is a fraction of the rotors'
               maximum collective (PX4's normalized thrust), then clamped to the controller's own
               ceiling G_THR_MAX (0.9 of it, attitude headroom at full collective).
               The allocator's unallocated torque of the previous tick (its saturation flags).
System output: the body wrench (T_N, τ_frd_N_m), then u ∈ [0, 1] per channel through
               :class:`~mavsitl.autopilot.allocation.Allocator`.
Parameters:    mass, J, gravity of the airframe; the PX4-named gains of
               :class:`~mavsitl.autopilot.params.AutopilotParams` (acceleration units, mass-free).

The position and velocity loops are PX4's (mc_pos_control: P on position, PID on velocity giving an
acceleration, tilt limit, vertical thrust priority). The attitude loop is PX4's quaternion controller
with yaw de-prioritized (the tilt is corrected along the shortest arc; the yaw error only by the
ratio MC_YAW_P/MC_ROLL_P of it). The rate loop outputs an angular acceleration, turned into torque
through J with the gyroscopic term ω × Jω, so its gains are the same for every airframe. Its
integrator is PX4's anti-windup: an axis whose torque the allocator could not give in one sign on the
previous tick integrates only errors of the other sign (yaw is given up first when the rotors run
out), and it is clamped to RATE_INT_LIM_FRACTION of the axis's full-scale angular acceleration.

:class:`Fig10Controller` is the paper's Section 4 controller: a PD on the altitude and PD loops on
the Euler angles directly, through the same allocation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mavsitl.autopilot.allocation import Allocator
from mavsitl.autopilot.params import AutopilotParams, motor_time_constant_s
from mavsitl.physics.airframe import Airframe

# Indices into the flat gain vector G.
G_MASS = 0
G_GRAV = 1
G_J = 2  # 9 entries
G_XY_P = 11
G_Z_P = 12
G_XY_VP = 13
G_XY_VI = 14
G_XY_VD = 15
G_Z_VP = 16
G_Z_VI = 17
G_Z_VD = 18
G_VXY_MAX = 19
G_VUP_MAX = 20
G_VDN_MAX = 21
G_TILT_MAX = 22
G_THR_MIN = 23  # N
G_THR_MAX = 24  # N, the most collective the controller commands (headroom for attitude kept)
G_ATT_P = 25  # 3
G_RATE_P = 28  # 3
G_RATE_I = 31  # 3
G_RATE_MAX = 34  # 3
G_YAW_W = 37
G_RATE_ILIM = 38  # 3, rad/s^2
G_THR_FULL = 41  # N, the rotors' maximum collective: what a thrust fraction 1 means
NG = 42

# The rate integrators' limit as a fraction of each axis's full-scale angular acceleration (PX4's
# MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM default 0.3 of its normalized torque).
RATE_INT_LIM_FRACTION = 0.3

# Setpoint vector S (NaN = not set).
S_POS = 0  # 3, NED m
S_VEL = 3  # 3, NED m/s
S_ACC = 6  # 3, NED m/s^2
S_YAW = 9  # rad
S_YAWRATE = 10  # rad/s
S_Q = 11  # 4, attitude setpoint (attitude mode)
S_THRUST = 15  # collective thrust, fraction of G_THR_FULL (attitude and rate modes)
S_RATE = 16  # 3, body rate setpoint FRD rad/s (rate mode; NaN = 0)
NS = 19

CTRL_OFF = 0  # motors stopped (disarmed)
CTRL_IDLE = 1  # armed on the ground: rotors at idle, integrators reset
CTRL_POS = 2  # position / velocity / acceleration (PX4 trajectory setpoint)
CTRL_ATT = 3  # attitude + thrust
CTRL_RATE = 4  # body rates + thrust (PX4 vehicle_rates_setpoint)

# Integrators (I) and diagnostics (D) vectors.
I_VEL = 0  # 3
I_RATE = 3  # 3
NI = 6
D_THRUST_N = 0
D_QSP = 1  # 4
D_RATE_SP = 5  # 3
D_ACC_SP = 8  # 3
D_TAU = 11  # 3
ND = 14


@njit(cache=True, inline="always")
def _qmul(a0, a1, a2, a3, b0, b1, b2, b3):
    return (
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    )


@njit(cache=True)
def _qd_from_zb(zx, zy, zz, yaw):
    """Attitude whose body z axis is (zx, zy, zz) (unit, NED) and whose heading is yaw."""
    # y_c = (−sin ψ, cos ψ, 0); x_b = y_c × z_b; y_b = z_b × x_b.
    ycx, ycy = -math.sin(yaw), math.cos(yaw)
    xbx = ycy * zz
    xby = -ycx * zz
    xbz = ycx * zy - ycy * zx
    nx = math.sqrt(xbx * xbx + xby * xby + xbz * xbz)
    if nx < 1e-9:
        # Thrust horizontal along the heading: any orthogonal x works.
        xbx, xby, xbz = 0.0, 0.0, 1.0
        nx = 1.0
    xbx /= nx
    xby /= nx
    xbz /= nx
    ybx = zy * xbz - zz * xby
    yby = zz * xbx - zx * xbz
    ybz = zx * xby - zy * xbx
    # Rotation matrix [x_b y_b z_b] → quaternion (Shepperd).
    r00, r01, r02 = xbx, ybx, zx
    r10, r11, r12 = xby, yby, zy
    r20, r21, r22 = xbz, ybz, zz
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    if r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        return (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    if r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        return (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
    return (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s


@njit(cache=True)
def attitude_rates(q, qd0, qd1, qd2, qd3, G, yawrate_ff, rate_sp):
    """PX4's quaternion attitude law with yaw de-prioritized: rate setpoint (FRD) into rate_sp."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    # Current and desired body z axes in NED (third columns of the rotation matrices).
    ezx = 2 * (q1 * q3 + q0 * q2)
    ezy = 2 * (q2 * q3 - q0 * q1)
    ezz = 1 - 2 * (q1 * q1 + q2 * q2)
    dzx = 2 * (qd1 * qd3 + qd0 * qd2)
    dzy = 2 * (qd2 * qd3 - qd0 * qd1)
    dzz = 1 - 2 * (qd1 * qd1 + qd2 * qd2)
    # Shortest arc from e_z to e_z_d (world frame), applied to q: the tilt-only setpoint.
    cx = ezy * dzz - ezz * dzy
    cy = ezz * dzx - ezx * dzz
    cz = ezx * dzy - ezy * dzx
    dot = ezx * dzx + ezy * dzy + ezz * dzz
    w = 1.0 + dot
    if w < 1e-6:
        # Antiparallel: fall back to the full setpoint.
        r0, r1, r2, r3 = qd0, qd1, qd2, qd3
    else:
        nrm = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
        a0, a1, a2, a3 = w / nrm, cx / nrm, cy / nrm, cz / nrm
        r0, r1, r2, r3 = _qmul(a0, a1, a2, a3, q0, q1, q2, q3)
    # Remaining yaw rotation q_mix = q_red⁻¹ ⊗ q_d, scaled by the yaw weight.
    m0, m1, m2, m3 = _qmul(r0, -r1, -r2, -r3, qd0, qd1, qd2, qd3)
    if m0 < 0.0:
        m0, m3 = -m0, -m3
    m0 = min(max(m0, -1.0), 1.0)
    m3 = min(max(m3, -1.0), 1.0)
    yw = G[G_YAW_W]
    ang_c = yw * math.acos(m0)
    ang_s = yw * math.asin(m3)
    s0, s1, s2, s3 = _qmul(r0, r1, r2, r3, math.cos(ang_c), 0.0, 0.0, math.sin(ang_s))
    # Error quaternion in the body frame.
    e0, e1, e2, e3 = _qmul(q0, -q1, -q2, -q3, s0, s1, s2, s3)
    sg = 1.0 if e0 >= 0.0 else -1.0
    rate_sp[0] = 2.0 * sg * e1 * G[G_ATT_P]
    rate_sp[1] = 2.0 * sg * e2 * G[G_ATT_P + 1]
    # Yaw uses the roll/pitch gain on the weighted error (PX4 AttitudeControl).
    rate_sp[2] = 2.0 * sg * e3 * G[G_ATT_P]
    if math.isfinite(yawrate_ff):
        # World yaw rate → body: R_nbᵀ·(0, 0, ψ̇).
        rate_sp[0] += 2 * (q1 * q3 - q0 * q2) * yawrate_ff
        rate_sp[1] += 2 * (q2 * q3 + q0 * q1) * yawrate_ff
        rate_sp[2] += (1 - 2 * (q1 * q1 + q2 * q2)) * yawrate_ff
    for k in range(3):
        lim = G[G_RATE_MAX + k]
        rate_sp[k] = min(max(rate_sp[k], -lim), lim)


@njit(cache=True)
def rate_torque(w, rate_sp, G, integ, dt, integrate, unalloc, tau):
    """Rate loop: angular acceleration P+I on the rate error, through J with ω × Jω.

    unalloc: the allocator's demand − delivered (T, τx, τy, τz) of the previous tick; a torque axis
    short upwards (> 0) stops integrating positive errors, short downwards negative ones (PX4
    RateControl's saturation_positive / saturation_negative).
    """
    J = G[G_J : G_J + 9]
    acc = np.empty(3)
    for k in range(3):
        e = rate_sp[k] - w[k]
        acc[k] = G[G_RATE_P + k] * e + integ[I_RATE + k]
        if integrate:
            ei = e
            if unalloc[1 + k] > 0.0 and ei > 0.0:
                ei = 0.0
            elif unalloc[1 + k] < 0.0 and ei < 0.0:
                ei = 0.0
            lim = G[G_RATE_ILIM + k]
            integ[I_RATE + k] = min(max(integ[I_RATE + k] + G[G_RATE_I + k] * ei * dt, -lim), lim)
    Lx = J[0] * w[0] + J[1] * w[1] + J[2] * w[2]
    Ly = J[3] * w[0] + J[4] * w[1] + J[5] * w[2]
    Lz = J[6] * w[0] + J[7] * w[1] + J[8] * w[2]
    tau[0] = J[0] * acc[0] + J[1] * acc[1] + J[2] * acc[2] + (w[1] * Lz - w[2] * Ly)
    tau[1] = J[3] * acc[0] + J[4] * acc[1] + J[5] * acc[2] + (w[2] * Lx - w[0] * Lz)
    tau[2] = J[6] * acc[0] + J[7] * acc[1] + J[8] * acc[2] + (w[0] * Ly - w[1] * Lx)


@njit(cache=True)
def position_thrust(p, v, a_est, q, S, G, integ, dt, integrate, D):
    """Position/velocity loops → desired specific force → (thrust N, attitude setpoint in D)."""
    g = G[G_GRAV]
    vsp = np.empty(3)
    for k in range(3):
        if math.isfinite(S[S_POS + k]):
            kp = G[G_XY_P] if k < 2 else G[G_Z_P]
            vsp[k] = kp * (S[S_POS + k] - p[k])
            if math.isfinite(S[S_VEL + k]):
                vsp[k] += S[S_VEL + k]
        else:
            vsp[k] = S[S_VEL + k]
    if math.isfinite(vsp[0]) and math.isfinite(vsp[1]):
        nh = math.sqrt(vsp[0] * vsp[0] + vsp[1] * vsp[1])
        if nh > G[G_VXY_MAX]:
            vsp[0] *= G[G_VXY_MAX] / nh
            vsp[1] *= G[G_VXY_MAX] / nh
    if math.isfinite(vsp[2]):
        vsp[2] = min(max(vsp[2], -G[G_VUP_MAX]), G[G_VDN_MAX])
    acc = np.empty(3)
    for k in range(3):
        aff = S[S_ACC + k] if math.isfinite(S[S_ACC + k]) else 0.0
        if math.isfinite(vsp[k]):
            if k < 2:
                kp, ki, kd = G[G_XY_VP], G[G_XY_VI], G[G_XY_VD]
            else:
                kp, ki, kd = G[G_Z_VP], G[G_Z_VI], G[G_Z_VD]
            e = vsp[k] - v[k]
            acc[k] = kp * e + integ[I_VEL + k] - kd * a_est[k] + aff
            if integrate:
                lim = 0.5 * g if k < 2 else 0.8 * g
                integ[I_VEL + k] = min(max(integ[I_VEL + k] + ki * e * dt, -lim), lim)
        else:
            acc[k] = aff
    # Specific force wanted (NED): f = a − g; thrust must point up.
    fx, fy, fz = acc[0], acc[1], acc[2] - g
    m = G[G_MASS]
    fz_max = -G[G_THR_MIN] / m  # the least upward thrust in the air
    if fz > fz_max:
        fz = fz_max
    fz_min = -G[G_THR_MAX] / m
    if fz < fz_min:
        fz = fz_min
    # Tilt limit, then the maximum thrust (vertical priority: horizontal is given up first).
    fh = math.sqrt(fx * fx + fy * fy)
    fh_max = -fz * math.tan(G[G_TILT_MAX])
    fmax = G[G_THR_MAX] / m
    fh_max = min(fh_max, math.sqrt(max(fmax * fmax - fz * fz, 0.0)))
    if fh > fh_max and fh > 0.0:
        fx *= fh_max / fh
        fy *= fh_max / fh
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)
    zx, zy, zz = -fx / fn, -fy / fn, -fz / fn
    yaw = S[S_YAW]
    if not math.isfinite(yaw):
        q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
        yaw = math.atan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2 * q2 + q3 * q3))
    qd = _qd_from_zb(zx, zy, zz, yaw)
    # Collective: the wanted force projected on the current body z axis (PX4), floored.
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    ezx = 2 * (q1 * q3 + q0 * q2)
    ezy = 2 * (q2 * q3 - q0 * q1)
    ezz = 1 - 2 * (q1 * q1 + q2 * q2)
    T = -m * (fx * ezx + fy * ezy + fz * ezz)
    T = min(max(T, G[G_THR_MIN]), G[G_THR_MAX])
    D[D_THRUST_N] = T
    for k in range(4):
        D[D_QSP + k] = qd[k]
    D[D_ACC_SP] = acc[0]
    D[D_ACC_SP + 1] = acc[1]
    D[D_ACC_SP + 2] = acc[2]


@njit(cache=True)
def control_step(ctrl, p, v, a_est, q, w, S, G, integ, dt, integrate, unalloc, D, wrench):
    """One control update: fills wrench (T_N, τx, τy, τz) and diagnostics D.

    unalloc: the allocator's unallocated wrench of the previous tick (rate-loop anti-windup).
    """
    rate_sp = np.empty(3)
    if ctrl == CTRL_RATE:
        # Rate mode: the attitude loop is open; the attitude "setpoint" reported is the present one.
        D[D_THRUST_N] = min(min(max(S[S_THRUST], 0.0), 1.0) * G[G_THR_FULL], G[G_THR_MAX])
        for k in range(4):
            D[D_QSP + k] = q[k]
        for k in range(3):
            r = S[S_RATE + k]
            lim = G[G_RATE_MAX + k]
            rate_sp[k] = min(max(r, -lim), lim) if math.isfinite(r) else 0.0
    else:
        if ctrl == CTRL_POS:
            position_thrust(p, v, a_est, q, S, G, integ, dt, integrate, D)
        else:
            # Attitude mode: the setpoint's quaternion and thrust fraction.
            D[D_THRUST_N] = min(min(max(S[S_THRUST], 0.0), 1.0) * G[G_THR_FULL], G[G_THR_MAX])
            for k in range(4):
                D[D_QSP + k] = S[S_Q + k]
        attitude_rates(q, D[D_QSP], D[D_QSP + 1], D[D_QSP + 2], D[D_QSP + 3], G, S[S_YAWRATE], rate_sp)
    tau = np.empty(3)
    rate_torque(w, rate_sp, G, integ, dt, integrate, unalloc, tau)
    wrench[0] = D[D_THRUST_N]
    wrench[1] = tau[0]
    wrench[2] = tau[1]
    wrench[3] = tau[2]
    for k in range(3):
        D[D_RATE_SP + k] = rate_sp[k]
        D[D_TAU + k] = tau[k]


def empty_setpoint() -> np.ndarray:
    return np.full(NS, np.nan)


class Controller:
    """The cascade for one airframe: ``update(...)`` → u per output channel."""

    def __init__(self, airframe: Airframe, params: AutopilotParams, level: str | None = None) -> None:
        self.airframe = airframe
        self.level = level or airframe.model
        self.allocator = Allocator(airframe, self.level)
        self.G = np.zeros(NG)
        self.I = np.zeros(NI)
        self.D = np.zeros(ND)
        self.wrench = np.zeros(4)
        self.u = np.zeros(airframe.n_rotors)
        # Idle: rotors at a fifth of hover speed, a few percent of the weight.
        self.u_idle = self.allocator.commands_for_omega(
            np.full(airframe.n_rotors, 0.2 * airframe.hover_rotor_speed_rad_s)
        )
        self.motor_tau_s = motor_time_constant_s(airframe, self.level)
        self.set_params(params)

    def set_params(self, params: AutopilotParams) -> None:
        af, G = self.airframe, self.G
        G[G_MASS] = af.mass_kg
        G[G_GRAV] = af.gravity_m_s2
        G[G_J : G_J + 9] = np.asarray(af.inertia_kg_m2, dtype=float).ravel()
        G[G_XY_P] = params.MPC_XY_P
        G[G_Z_P] = params.MPC_Z_P
        G[G_XY_VP] = params.MPC_XY_VEL_P_ACC
        G[G_XY_VI] = params.MPC_XY_VEL_I_ACC
        G[G_XY_VD] = params.MPC_XY_VEL_D_ACC
        G[G_Z_VP] = params.MPC_Z_VEL_P_ACC
        G[G_Z_VI] = params.MPC_Z_VEL_I_ACC
        G[G_Z_VD] = params.MPC_Z_VEL_D_ACC
        G[G_VXY_MAX] = params.MPC_XY_VEL_MAX
        G[G_VUP_MAX] = params.MPC_Z_VEL_MAX_UP
        G[G_VDN_MAX] = params.MPC_Z_VEL_MAX_DN
        G[G_TILT_MAX] = math.radians(params.MPC_TILTMAX_AIR)
        # Keep a tenth of the thrust range for attitude authority at full collective.
        G[G_THR_FULL] = self.allocator.max_thrust_N
        G[G_THR_MAX] = 0.9 * self.allocator.max_thrust_N
        G[G_THR_MIN] = params.MPC_THR_MIN * self.allocator.max_thrust_N
        G[G_ATT_P : G_ATT_P + 3] = (params.MC_ROLL_P, params.MC_PITCH_P, params.MC_YAW_P)
        G[G_RATE_P : G_RATE_P + 3] = (params.MSL_ROLLRATE_P, params.MSL_PITCHRATE_P, params.MSL_YAWRATE_P)
        G[G_RATE_I : G_RATE_I + 3] = (params.MSL_ROLLRATE_I, params.MSL_PITCHRATE_I, params.MSL_YAWRATE_I)
        G[G_RATE_MAX : G_RATE_MAX + 3] = np.radians(
            (params.MC_ROLLRATE_MAX, params.MC_PITCHRATE_MAX, params.MC_YAWRATE_MAX)
        )
        J_diag = np.diag(np.asarray(af.inertia_kg_m2, dtype=float))
        G[G_RATE_ILIM : G_RATE_ILIM + 3] = RATE_INT_LIM_FRACTION * self.allocator.full_scale[1:] / J_diag
        rp = max(params.MC_ROLL_P, 1e-6)
        G[G_YAW_W] = min(max(params.MC_YAW_P / rp, 0.0), 1.0)

    def reset(self) -> None:
        self.I[:] = 0.0
        self.allocator.unallocated[:] = 0.0

    def set_failed_rotors(self, rotors) -> None:
        """Fly without these rotors (rotor order): the allocation is solved again without them."""
        self.allocator.set_failed_rotors(rotors)

    def update(
        self,
        ctrl: int,
        p_ned_m,
        v_ned_m_s,
        a_ned_m_s2,
        q_nb_wxyz,
        w_frd_rad_s,
        setpoint: np.ndarray,
        dt_s: float,
        integrate: bool = True,
    ) -> np.ndarray:
        """u per output channel for the control mode (CTRL_*) and setpoint (S_* vector)."""
        if ctrl == CTRL_OFF or ctrl == CTRL_IDLE:
            self.u[:] = 0.0 if ctrl == CTRL_OFF else self.u_idle
            self.reset()
            return self.u
        control_step(
            ctrl,
            p_ned_m,
            v_ned_m_s,
            a_ned_m_s2,
            q_nb_wxyz,
            w_frd_rad_s,
            setpoint,
            self.G,
            self.I,
            dt_s,
            integrate,
            self.allocator.unallocated,  # of the previous tick, before this allocation
            self.D,
            self.wrench,
        )
        self.allocator.wrench_to_commands(self.wrench, self.u)
        return self.u

    @property
    def thrust_N(self) -> float:
        return float(self.D[D_THRUST_N])

    @property
    def hover_thrust_N(self) -> float:
        return self.airframe.weight_N

    @property
    def max_thrust_N(self) -> float:
        """The rotors' maximum collective: a thrust fraction (setpoint, Status.thrust) is of this."""
        return self.allocator.max_thrust_N

    @property
    def thrust(self) -> float:
        """The commanded collective as a fraction of :attr:`max_thrust_N`."""
        return float(self.D[D_THRUST_N]) / self.allocator.max_thrust_N


# The paper's Section 4 controller ------------------------------------------------------------------


@njit(cache=True)
def fig10_wrench(z, vz, euler, w, ref, gains, m, g, J, wrench):
    """PD on z (NED, down) and on (φ, θ, ψ): wrench = (T, τx, τy, τz).

    gains = (kp_z, kd_z, kp_att[3], kd_att[3]); the angle PD acts on the Euler error and the body
    rate (derivative on the measurement: no derivative kick at the reference step).
    """
    az = gains[0] * (ref[0] - z) - gains[1] * vz  # wanted down acceleration
    c = math.cos(euler[0]) * math.cos(euler[1])
    c = max(c, 0.3)
    wrench[0] = m * (g - az) / c
    for k in range(3):
        e = ref[1 + k] - euler[k]
        if k == 2:
            e = (e + math.pi) % (2 * math.pi) - math.pi
        wrench[1 + k] = J[k] * (gains[2 + k] * e - gains[5 + k] * w[k])


class Fig10Controller:
    """The paper's altitude + attitude PD (Section 4), gains from m, J and the motor lag.

    Each channel is a double integrator behind the rotor lag τ; the PD places the dominant pair at
    ω_n with damping ζ (kp = ω_n², kd = 2ζω_n, in acceleration units; the torque is J·(…)), with
    ω_n = 0.22/τ capped at 9 rad/s so the third pole at 1/τ stays ≥ 4.5× faster.
    """

    def __init__(
        self,
        airframe: Airframe,
        level: str | None = None,
        *,
        zeta: float = 0.9,
        wn_att_rad_s: float | None = None,
        wn_z_rad_s: float | None = None,
    ) -> None:
        self.airframe = airframe
        self.level = level or airframe.model
        self.allocator = Allocator(airframe, self.level)
        tau = motor_time_constant_s(airframe, self.level)
        wn = min(9.0, 0.30 / tau) if tau > 0 else 9.0
        wa = wn_att_rad_s or wn
        wz = wn_z_rad_s or wn
        self.gains = np.array(
            [wz * wz, 2 * zeta * wz, wa * wa, wa * wa, wa * wa, 2 * zeta * wa, 2 * zeta * wa, 2 * zeta * wa]
        )
        self._J = np.diag(np.asarray(airframe.inertia_kg_m2, dtype=float)).copy()
        self.wrench = np.zeros(4)
        self.u = np.zeros(airframe.n_rotors)

    def update(
        self, z_m: float, vz_m_s: float, euler_rad: np.ndarray, w_frd_rad_s: np.ndarray, ref: np.ndarray
    ) -> np.ndarray:
        """ref = (z_ref NED m, φ_ref, θ_ref, ψ_ref rad) → u per output channel."""
        af = self.airframe
        fig10_wrench(
            z_m,
            vz_m_s,
            euler_rad,
            w_frd_rad_s,
            ref,
            self.gains,
            af.mass_kg,
            af.gravity_m_s2,
            self._J,
            self.wrench,
        )
        return self.allocator.wrench_to_commands(self.wrench, self.u)
