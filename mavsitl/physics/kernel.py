"""The compiled dynamics kernel: one code path for one vehicle and for a batch of N vehicles.

System state ``x`` (float64, length ``NX_BASE + n``), world NED / body FRD:
    x[0:3]    p_ned_m         position of the centre of mass
    x[3:6]    v_ned_m_s       velocity of the centre of mass
    x[6:10]   q_nb_wxyz       attitude, body FRD → world NED, unit quaternion
    x[10:13]  w_frd_rad_s     body rates (P, Q, R)
    x[13:13+n] omega_rad_s    rotor speeds (magnitudes, ≥ 0)
    x[13+n]   on_ground       1.0 while resting on the ground plane z = 0, else 0.0
    x[14+n]   crashed         1.0 after an impact faster than the crash speed
System input ``inp`` (float64, length ``max(n, 5)``), by model level:
    LEVEL_BASE    [T_N, tau_x_N_m, tau_y_N_m, tau_z_N_m, h_rotor_z_N_m_s]   (wrench, FRD; rotor momentum)
    LEVEL_SIMPLE  omega_cmd_rad_s[0:n]   (rotor speed commands; first-order lag if tau > 0)
    LEVEL_FULL    voltage_V[0:n]         (armature voltages, clamped to [0, v_max], eq. 33)
System output ``aux`` (float64, length ``NAUX_BASE + n``):
    aux[0:3] a_ned_m_s2 (dv/dt at the end of the step), aux[3:6] wdot_frd_rad_s2,
    aux[6] impact_speed_m_s (downward speed of a new touchdown, else 0),
    aux[7:7+n] motor current_A, aux[7+n] electrical power_W
System parameters ``P`` (flat float64, indices ``P_*`` below) and ``A5`` (7×n): rows 0–3 the
actuation matrix A in FRD (eq. 24, T positive up, torques about F, R, D), row 4 the spin sign of
each rotor, +1 for CCW seen from above (its reaction torque yaws the nose right, +z FRD), row 5 the
scale of its propeller's aerodynamic load d·Ω² (1; less for a damaged propeller, 0 without one),
row 6 whether its motor is powered (1; 0: open circuit, no current, the rotor coasts).

Aerodynamics, each skipped when its parameter is 0 (a drag-free airframe pays one comparison):
body drag per body axis, linear and quadratic in the air-relative velocity v − wind; rotor drag
(the H-force) −k·Σ|Ω_i|·v_air⊥ in the rotor plane, which at MavBase (no rotor speeds) takes
Σ|Ω_i| = n·sqrt(T/Σb) from the commanded thrust; ground effect on the thrust (Cheeseman & Bennett,
see GE_* below), with the rotor discs ``P_GE_HEIGHT`` above the ground when the centre of mass is
at z = 0 (the ground plane holds it there at rest). The wind acts only through these forces.

The paper (z-up body frame) writes the rotor momentum as h = (0, 0, I_zzm·W_g) with W_g = sign(A_z)·Ω
(eqs. 27, 30). With its own yaw row, a rotor with A_z = −d spins CCW seen from above and so has
angular momentum +z up, but sign(A_z) = −1 gives it −z: the paper's h is minus the rotors' physical
momentum. mavsitl uses the physical momentum, h_frd = (0, 0, −I_zzm·Σ spin_i·Ω_i), so that the
coupling torque −ω × h is the real gyroscopic torque; with balanced rotors both vanish alike.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

NX_BASE = 15
# How fast a vehicle that touches down tilted settles flat on its feet (rad/s): 10° in 87 ms.
GROUND_LEVELING_RATE_RAD_S = 2.0
NAUX_BASE = 8

LEVEL_BASE = 0
LEVEL_SIMPLE = 1
LEVEL_FULL = 2

STATUS_OK = 0
STATUS_TOUCHDOWN = 1
STATUS_CRASH = 2
STATUS_DIVERGED = 3

# Indices into the flat parameter vector P.
P_MASS = 0
P_G = 1
P_J = 2  # 9 entries, row-major
P_JINV = 11  # 9 entries
P_IZZM = 20
P_LEVEL = 21
P_R = 22
P_KM = 23
P_KE = 24
P_VMAX = 25
P_D = 26
P_OMEGA_MAX = 27
P_LAG_TAU = 28
P_DRAG_LIN = 29  # 3 entries, N/(m/s), body axes
P_DRAG_QUAD = 32  # 3 entries, N/(m/s)^2, body axes
P_CRASH_SPEED = 35
P_MAX_SPEED = 36  # divergence limits
P_MAX_RATE = 37
P_WIND = 38  # 3 entries, wind velocity NED m/s (for drag)
P_ROTOR_DRAG = 41  # N/((rad/s)·(m/s)) per rotor, the H-force coefficient (0 = off)
P_GE_HEIGHT = 42  # m, rotor discs above the ground when resting (0 = no ground effect)
P_GE_RADIUS = 43  # m, rotor radius R for the ground effect
NP = 44

# Ground effect (Cheeseman & Bennett 1955): T_IGE / T_OGE = 1 / (1 − (R / 4z)²). The formula has its
# pole at z/R = 1/4 and is used only from z/R = 0.5 up (ratio 4/3); from z/R = 8 the ratio is within
# 0.1 % of 1 (1.00098) and the effect is dropped, so a vehicle at altitude skips it.
GE_MIN_Z_OVER_R = 0.5
GE_MAX_Z_OVER_R = 8.0


@njit(cache=True)
def derivatives(x, inp, P, A5, xdot, aux):
    """xdot = f(x, inp); also fills aux (currents, power). Pure: no state beyond its arguments."""
    n = A5.shape[1]
    level = int(P[P_LEVEL])
    m = P[P_MASS]
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]

    # Wrench (thrust up, torques FRD) and the rotors' net angular momentum along body z.
    krd = P[P_ROTOR_DRAG]
    om_sum = 0.0  # Σ|Ω_i| of the rotors with a propeller, for the rotor drag
    if level == LEVEL_BASE:
        T = inp[0]
        tx, ty, tz = inp[1], inp[2], inp[3]
        hz = inp[4]
        if krd != 0.0 and T > 0.0:
            # No rotor speeds at this level: each rotor's from the commanded thrust, shared equally
            # (Σ b_i Ω² = T), weighted by its propeller as below.
            b_sum = 0.0
            prop_sum = 0.0
            for i in range(n):
                b_sum += A5[0, i]
                prop_sum += A5[5, i]
            if b_sum > 0.0:
                om_sum = np.sqrt(T / b_sum) * prop_sum
    else:
        T = 0.0
        tx = 0.0
        ty = 0.0
        tz = 0.0
        spin_sum = 0.0
        for i in range(n):
            om = x[13 + i]
            om2 = om * om
            T += A5[0, i] * om2
            tx += A5[1, i] * om2
            ty += A5[2, i] * om2
            tz += A5[3, i] * om2
            spin_sum += A5[4, i] * om
            om_sum += abs(om) * A5[5, i]  # a damaged propeller drags less, a lost one not at all
        hz = -P[P_IZZM] * spin_sum

    if P[P_GE_HEIGHT] > 0.0:
        # Ground effect on the rotors' thrust and so on its moments (roll, pitch); the yaw row is
        # the rotors' drag torque, left as it is. One height for all discs: the hubs' offsets from
        # the centre of mass are small against the range of heights where the effect matters.
        R = P[P_GE_RADIUS]
        zr = (P[P_GE_HEIGHT] - x[2]) / R
        if zr < GE_MAX_Z_OVER_R:
            if zr < GE_MIN_Z_OVER_R:
                zr = GE_MIN_Z_OVER_R
            ge = 1.0 / (1.0 - 1.0 / (16.0 * zr * zr))
            T *= ge
            tx *= ge
            ty *= ge

    # Translational dynamics in NED: m·a = R·(F_thrust + F_drag) + m·g. R_nb from q, entry by entry
    # (scalars, not an array: this runs four times per step and must not allocate).
    r00 = 1 - 2 * (q2 * q2 + q3 * q3)
    r01 = 2 * (q1 * q2 - q0 * q3)
    r02 = 2 * (q1 * q3 + q0 * q2)
    r10 = 2 * (q1 * q2 + q0 * q3)
    r11 = 1 - 2 * (q1 * q1 + q3 * q3)
    r12 = 2 * (q2 * q3 - q0 * q1)
    r20 = 2 * (q1 * q3 - q0 * q2)
    r21 = 2 * (q2 * q3 + q0 * q1)
    r22 = 1 - 2 * (q1 * q1 + q2 * q2)
    fx = 0.0
    fy = 0.0
    fz = -T
    body_drag = P[P_DRAG_LIN] != 0.0 or P[P_DRAG_LIN + 1] != 0.0 or P[P_DRAG_LIN + 2] != 0.0 or \
        P[P_DRAG_QUAD] != 0.0 or P[P_DRAG_QUAD + 1] != 0.0 or P[P_DRAG_QUAD + 2] != 0.0
    if body_drag or krd != 0.0:
        # Air-relative velocity in body axes: v_b = R^T (v - wind).
        rvx = x[3] - P[P_WIND]
        rvy = x[4] - P[P_WIND + 1]
        rvz = x[5] - P[P_WIND + 2]
        vbx = r00 * rvx + r10 * rvy + r20 * rvz
        vby = r01 * rvx + r11 * rvy + r21 * rvz
        if body_drag:
            vbz = r02 * rvx + r12 * rvy + r22 * rvz
            fx -= P[P_DRAG_LIN] * vbx + P[P_DRAG_QUAD] * abs(vbx) * vbx
            fy -= P[P_DRAG_LIN + 1] * vby + P[P_DRAG_QUAD + 1] * abs(vby) * vby
            fz -= P[P_DRAG_LIN + 2] * vbz + P[P_DRAG_QUAD + 2] * abs(vbz) * vbz
        # Rotor drag (the H-force, Gazebo's gazebo_motor_model.cpp after Martin & Salaün 2010): per
        # rotor −k·|Ω_i|·v_air⊥, in the rotor plane (body x-y; the rotor axes are body z). Applied at
        # the centre of mass: its moment about it (hub offsets × force) and Gazebo's rolling moment
        # are left out.
        fx -= krd * om_sum * vbx
        fy -= krd * om_sum * vby
    xdot[0] = x[3]
    xdot[1] = x[4]
    xdot[2] = x[5]
    xdot[3] = (r00 * fx + r01 * fy + r02 * fz) / m
    xdot[4] = (r10 * fx + r11 * fy + r12 * fz) / m
    xdot[5] = (r20 * fx + r21 * fy + r22 * fz) / m + P[P_G]

    # Attitude kinematics: q̇ = ½ q ⊗ (0, ω).
    xdot[6] = 0.5 * (-q1 * wx - q2 * wy - q3 * wz)
    xdot[7] = 0.5 * (q0 * wx + q2 * wz - q3 * wy)
    xdot[8] = 0.5 * (q0 * wy - q1 * wz + q3 * wx)
    xdot[9] = 0.5 * (q0 * wz + q1 * wy - q2 * wx)

    # Rotor speeds.
    power = 0.0
    if level == LEVEL_FULL:
        # Eq. (31): I_zzm Ω̇ + (K_m K_e / R) Ω = (K_m / R) v − d Ω²   (load torque eq. 32).
        Rm = P[P_R]
        Km = P[P_KM]
        Ke = P[P_KE]
        d = P[P_D]
        izzm = P[P_IZZM]
        vmax = P[P_VMAX]
        for i in range(n):
            v = inp[i]
            if v < 0.0:
                v = 0.0
            elif v > vmax:
                v = vmax
            om = x[13 + i]
            cur = (v - Ke * om) / Rm if A5[6, i] > 0.5 else 0.0
            xdot[13 + i] = (Km * cur - d * A5[5, i] * om * om) / izzm
            aux[7 + i] = cur
            power += v * cur
    elif level == LEVEL_SIMPLE and P[P_LAG_TAU] > 0.0:
        tau = P[P_LAG_TAU]
        om_max = P[P_OMEGA_MAX]
        for i in range(n):
            # The lag runs towards the command clamped to the rotor's range (eq. 34), as without lag.
            cmd = inp[i] if A5[6, i] > 0.5 else 0.0
            cmd = 0.0 if cmd < 0.0 else (om_max if cmd > om_max else cmd)
            xdot[13 + i] = (cmd - x[13 + i]) / tau
            aux[7 + i] = 0.0
    else:
        for i in range(n):
            xdot[13 + i] = 0.0
            aux[7 + i] = 0.0
    # Rotational dynamics, eq. (27) with the rotors' momentum change: J ω̇ = τ − ω × (J ω) − ω × h − ḣ.
    # ḣ_z = −I_zzm Σ spin_i Ω̇_i: the motor torque that spins a rotor up turns the body the other way
    # (the paper's eq. 27 drops it; the steady part d Ω² is in the actuation matrix's yaw row).
    j = P_J
    ji = P_JINV
    Lx = P[j] * wx + P[j + 1] * wy + P[j + 2] * wz
    Ly = P[j + 3] * wx + P[j + 4] * wy + P[j + 5] * wz
    Lz = P[j + 6] * wx + P[j + 7] * wy + P[j + 8] * wz + hz
    mx = tx - (wy * Lz - wz * Ly)
    my = ty - (wz * Lx - wx * Lz)
    mz = tz - (wx * Ly - wy * Lx)
    if level != LEVEL_BASE:
        spin_accel = 0.0
        for i in range(n):
            spin_accel += A5[4, i] * xdot[13 + i]
        mz += P[P_IZZM] * spin_accel
    xdot[10] = P[ji] * mx + P[ji + 1] * my + P[ji + 2] * mz
    xdot[11] = P[ji + 3] * mx + P[ji + 4] * my + P[ji + 5] * mz
    xdot[12] = P[ji + 6] * mx + P[ji + 7] * my + P[ji + 8] * mz

    aux[7 + n] = power
    xdot[13 + n] = 0.0
    xdot[14 + n] = 0.0


@njit(cache=True)
def _ground_contact(x, x_prev, P, aux, dt):
    """Resolve contact with the ground plane z = 0 after a step; returns a STATUS_* code."""
    n = x.shape[0] - NX_BASE
    status = STATUS_OK
    aux[6] = 0.0
    was_on_ground = x_prev[13 + n] > 0.5
    if x[2] < 0.0:
        if was_on_ground:
            # Lift-off: the settling rotation of the feet (below) was the ground's kinematics, not the
            # body's motion; the flight starts from the rates the step's torques gave.
            x[10] -= x_prev[10]
            x[11] -= x_prev[11]
            x[12] -= x_prev[12]
        x[13 + n] = 0.0
        return status
    if was_on_ground:
        # Static friction: a vehicle resting on the ground does not slide or turn.
        x[0] = x_prev[0]
        x[1] = x_prev[1]
        q0, q1, q2, q3 = x_prev[6], x_prev[7], x_prev[8], x_prev[9]
    else:
        speed = x[5]
        aux[6] = speed
        status = STATUS_TOUCHDOWN
        if speed > P[P_CRASH_SPEED]:
            x[14 + n] = 1.0
            status = STATUS_CRASH
        q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    # The feet settle flat: the vehicle rotates about the horizontal axis that brings body z to the
    # vertical, at GROUND_LEVELING_RATE_RAD_S, and the body rates say so. Snapped flat in one step (as
    # before), the rotation was invisible to the gyro, and an estimator kept the last tilt in flight:
    # 9° into a 6 m/s wind leaked 1.6 m/s² of gravity into its horizontal velocity on the ground.
    zx = 2.0 * (q1 * q3 + q0 * q2)  # body z in NED: the third column of R_nb
    zy = 2.0 * (q2 * q3 - q0 * q1)
    zz = 1.0 - 2.0 * (q1 * q1 + q2 * q2)
    s = np.sqrt(zx * zx + zy * zy)
    tilt = np.arctan2(s, zz)
    wx = 0.0
    wy = 0.0
    wz = 0.0
    if s > 1e-12:
        step = GROUND_LEVELING_RATE_RAD_S * dt
        angle = tilt if tilt < step else step
        # Axis z_b × e3 (horizontal, NED), unit; the rotation acts in the world frame: q ← dq ⊗ q.
        ax = zy / s
        ay = -zx / s
        c = np.cos(0.5 * angle)
        sn = np.sin(0.5 * angle)
        dx = ax * sn
        dy = ay * sn
        n0 = c * q0 - dx * q1 - dy * q2
        n1 = c * q1 + dx * q0 + dy * q3
        n2 = c * q2 + dy * q0 - dx * q3
        n3 = c * q3 + dx * q2 - dy * q1
        # The body rates of that rotation: R^T (axis · angle / dt), R of the attitude before it.
        r00 = 1.0 - 2.0 * (q2 * q2 + q3 * q3)
        r10 = 2.0 * (q1 * q2 + q0 * q3)
        r01 = 2.0 * (q1 * q2 - q0 * q3)
        r11 = 1.0 - 2.0 * (q1 * q1 + q3 * q3)
        r02 = 2.0 * (q1 * q3 + q0 * q2)
        r12 = 2.0 * (q2 * q3 - q0 * q1)
        rate = angle / dt
        wx = (r00 * ax + r10 * ay) * rate
        wy = (r01 * ax + r11 * ay) * rate
        wz = (r02 * ax + r12 * ay) * rate
        if angle >= tilt:
            # Flat: only the heading is left (exactly, not to rounding).
            n1 = 0.0
            n2 = 0.0
        qn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
        q0, q1, q2, q3 = n0 / qn, n1 / qn, n2 / qn, n3 / qn
    x[2] = 0.0
    x[3] = 0.0
    x[4] = 0.0
    x[5] = 0.0
    x[6] = q0
    x[7] = q1
    x[8] = q2
    x[9] = q3
    x[10] = wx
    x[11] = wy
    x[12] = wz
    x[13 + n] = 1.0
    return status


@njit(cache=True)
def rk4_step(x, inp, dt, P, A5, aux, W):
    """Advance x in place by one fixed RK4 step of dt seconds with inp held; returns a STATUS_* code.

    After the step the quaternion is renormalized, ground contact is resolved and the state is checked
    for divergence. aux holds the outputs at the end of the step. W is a (6, len(x)) scratch array,
    passed in so that the step allocates nothing.
    """
    nx = x.shape[0]
    n = nx - NX_BASE
    level = int(P[P_LEVEL])
    if level == LEVEL_SIMPLE and P[P_LAG_TAU] <= 0.0:
        # No lag: the rotor speed is the command (clamped to the rotor's range, eq. 34).
        om_max = P[P_OMEGA_MAX]
        for i in range(n):
            om = inp[i] if A5[6, i] > 0.5 else 0.0
            x[13 + i] = 0.0 if om < 0.0 else (om_max if om > om_max else om)
    x0 = W[0]
    k1 = W[1]
    k2 = W[2]
    k3 = W[3]
    k4 = W[4]
    xt = W[5]
    for i in range(nx):
        x0[i] = x[i]
    derivatives(x0, inp, P, A5, k1, aux)
    for i in range(nx):
        xt[i] = x0[i] + 0.5 * dt * k1[i]
    derivatives(xt, inp, P, A5, k2, aux)
    for i in range(nx):
        xt[i] = x0[i] + 0.5 * dt * k2[i]
    derivatives(xt, inp, P, A5, k3, aux)
    for i in range(nx):
        xt[i] = x0[i] + dt * k3[i]
    derivatives(xt, inp, P, A5, k4, aux)
    for i in range(nx):
        x[i] = x0[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    # Rotor speeds are magnitudes; a motor cannot drive its propeller backwards (v ≥ 0).
    for i in range(n):
        if x[13 + i] < 0.0:
            x[13 + i] = 0.0
    qn = np.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
    if not (qn > 0.0) or not np.isfinite(qn):
        return STATUS_DIVERGED
    for i in range(6, 10):
        x[i] /= qn
    status = _ground_contact(x, x0, P, aux, dt)
    # Outputs at the end of the step (what an IMU sampled now would feel).
    derivatives(x, inp, P, A5, k1, aux)
    if x[13 + n] > 0.5:
        # The ground's normal force cancels the motion: a resting vehicle does not accelerate.
        for i in range(3):
            aux[i] = 0.0
            aux[3 + i] = 0.0
    else:
        for i in range(3):
            aux[i] = k1[3 + i]
            aux[3 + i] = k1[10 + i]
    for i in range(nx):
        if not np.isfinite(x[i]):
            return STATUS_DIVERGED
    vmax = P[P_MAX_SPEED]
    wmax = P[P_MAX_RATE]
    if abs(x[3]) > vmax or abs(x[4]) > vmax or abs(x[5]) > vmax:
        return STATUS_DIVERGED
    if abs(x[10]) > wmax or abs(x[11]) > wmax or abs(x[12]) > wmax:
        return STATUS_DIVERGED
    return status


@njit(cache=True)
def rk4_steps(x, inp, dt, nsteps, P, A5, aux, W, status_out):
    """nsteps RK4 steps with inp held; stops at the first non-OK status.

    Returns the number of steps taken; status_out[0] is the status of the last step.
    """
    for k in range(nsteps):
        s = rk4_step(x, inp, dt, P, A5, aux, W)
        status_out[0] = s
        if s != STATUS_OK:
            return k + 1
    return nsteps


@njit(cache=True)
def set_rotor_inputs(u, chan, rotor_u, scale, inp_rotors):
    """rotor_u[chan[i]] = u[i] clamped to [0, 1] (NaN stays NaN), 0 for a rotor without a channel in
    u; inp_rotors = rotor_u·scale. The commands of MavFull (scale: volts) and MavSimple (rad/s)."""
    n = rotor_u.shape[0]
    m = min(u.shape[0], n)
    if m < n:
        rotor_u[:] = 0.0
    for i in range(m):
        x = u[i]
        if x < 0.0:
            x = 0.0
        elif x > 1.0:
            x = 1.0
        rotor_u[chan[i]] = x
    for j in range(n):
        inp_rotors[j] = rotor_u[j] * scale


@njit(cache=True, parallel=True)
def rk4_step_batch(X, INP, dt, P, A5, AUX, WB, STATUS):
    """One RK4 step for each row of X (N vehicles of one airframe), same code as rk4_step.

    Vehicles are independent, so the rows are spread over the cores; WB holds one (6, nx) scratch
    block per vehicle.
    """
    for j in prange(X.shape[0]):
        STATUS[j] = rk4_step(X[j], INP[j], dt, P, A5, AUX[j], WB[j])
