"""State estimation from IMU, magnetometer, barometer and GPS: an error-state extended Kalman filter.

System state (nominal, ``X``, 20):  p_ned_m (3), v_ned_m_s (3), q_nb_wxyz (4, FRD → NED),
    gyro bias b_g (3, rad/s), accelerometer bias b_a (3, m/s², FRD), GPS position drift b_gps (3, m,
    NED), barometer drift b_baro (1, m, up).
Error state (``P``, 19×19): the same with the attitude as a small rotation δθ in the world frame
    (``q_true = exp(δθ) ⊗ q``).
System input:  IMU specific force (m/s², FRD) and rate (rad/s, FRD) at 250 Hz, the prediction.
System output: the estimate p, v, q, ω = gyro − b_g, a_ned = R·(f − b_a) + g.
Measurements:  GPS position (WGS-84 → NED at home, with its drift state) and velocity; barometric
    height (pressure altitude − the altitude at power-up, with its drift state); the three-axis
    magnetometer against the World Magnetic Model's field at home.
Parameters:    :class:`~mavsitl.autopilot.params.AutopilotParams` EKF2_* (PX4 names).

Why an error-state EKF and not a complementary filter: in flight the accelerometer measures the
specific force, not gravity, so a tilt reference from it is wrong whenever the vehicle accelerates;
the EKF observes the tilt through the GPS velocity instead (a tilt error δθ makes the predicted
velocity drift as ``−[R f]× δθ``), which stays right in every manoeuvre.

Why drift states: a receiver's position error wanders slowly (a Gauss–Markov process, τ ~ 1 min,
σ ~ 0.3 m here) while its velocity error is white and small; a filter that treats the position
error as white follows the wander. With the drift as a state, and the power-up position known
(the vehicle stands at home, the origin of the local frame), the filter keeps its position from
the velocity and the IMU and attributes the slow GPS wander to the drift. The barometer's drift is
handled the same way. Set ``start_at_home=False`` to initialise the position from the first fix.

Delayed measurements (GPS delay) are compared with the state at their sample time (a short history
of p and v); the correction is applied to the current state.

Why resets: every measurement beyond its gate (EKF2_GPS_P_GATE, EKF2_GPS_V_GATE, EKF2_BARO_GATE, in
standard deviations) is skipped, so a filter that went wrong (an impact the IMU did not see, an
oscillation, a sensor that jumped) would reject every measurement that could correct it, forever. As
PX4's EKF2 does, a bounded time of rejected innovations resets the state to the measurement and says so
(:attr:`Ekf.events`): GPS velocity and horizontal position after both were rejected for
``RESET_TIMEOUT_MAX_US`` (or the position alone for twice that); the height after the barometer was
rejected for ``HGT_FUSION_TIMEOUT_MAX_US``, or after ``BAD_ACC_RESET_DELAY_US`` when the vertical
position and velocity innovations both say the inertial solution runs away. Horizontal aiding lost for
EKF2_NOAID_TOUT makes the local position invalid (:meth:`Ekf.local_position_valid`), and while dead
reckoning the reported accuracy includes the rejected innovations (:meth:`Ekf.accuracy`), so the
commander's failsafe sees the divergence within ``NO_AID_TIMEOUT_MAX_US``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mavsitl.autopilot.params import AutopilotParams

NX = 20
NE = 19
X_P, X_V, X_Q, X_BG, X_BA, X_BGPS, X_BBARO = 0, 3, 6, 10, 13, 16, 19
E_P, E_V, E_TH, E_BG, E_BA, E_BGPS, E_BBARO = 0, 3, 6, 9, 12, 15, 18

# Noise/parameter vector Q.
Q_GYR, Q_ACC, Q_GYR_B, Q_ACC_B, Q_GPS_DRIFT, Q_GPS_TAU, Q_BARO_DRIFT, Q_BARO_TAU, Q_G = range(9)
NQ = 9

# PX4's timeouts, from PX4-ECL EKF/common.h (struct parameters) and EKF/control.cpp, in µs as there.
RESET_TIMEOUT_MAX_US = 7_000_000  # common.h reset_timeout_max: dead reckoning before a reset to GPS
NO_AID_TIMEOUT_MAX_US = 1_000_000  # common.h no_aid_timeout_max: a source not fused this long no longer aids
HGT_FUSION_TIMEOUT_MAX_US = 5_000_000  # control.cpp controlHeightSensorTimeouts: isTimedOut(hgt fuse, 5e6)
BAD_ACC_RESET_DELAY_US = 500_000  # common.h bad_acc_reset_delay_us: vertical innovations failing together
VERT_INNOV_TEST_LIM = 3.0  # common.h vert_innov_test_lim: σ of the combined vertical innovation test
BADACC_PROBATION_US = 10_000_000  # common.h BADACC_PROBATION: the bad-accel flag persists this long
RECENT_US = 1_000_000  # control.cpp checkVerticalAccelerationHealth: innovations older than 1 s are stale
TILT_RESET_SIGMA_RAD = math.radians(20.0)  # mavsitl: the tilt 1σ after a GPS velocity reset
# mavsitl: the tilt from the accelerometer at a GPS velocity reset (as PX4's alignment levels the filter
# from the accelerometer at rest). Unaccelerated is: the specific force low-passed over ACC_LP_TAU_S
# within ACC_STILL_TOL_M_S2 of g, the rates within GYRO_STILL_TOL_RAD_S, the GPS speed within
# GPS_STILL_TOL_M_S. An impact levels the airframe without a rate the gyros could see (the feet settle
# flat), so the tilt integrated through it can be tens of degrees off, and with it the horizontal
# specific force of g·sin(tilt) that drove the estimate hundreds of metres away within seconds.
ACC_LP_TAU_S = 0.5
ACC_STILL_TOL_M_S2 = 0.5
GYRO_STILL_TOL_RAD_S = 0.1
GPS_STILL_TOL_M_S = 1.0
TILT_FROM_ACCEL_SIGMA_RAD = math.radians(3.0)  # the tilt 1σ after the reset from the accelerometer
MAG_GATE_SIGMA = 5.0  # heading innovations beyond this are skipped (PX4 EKF2_MAG_GATE is 3; kept at 5 here)

# MAVLink ESTIMATOR_STATUS_FLAGS, the bits PX4 reports in ESTIMATOR_STATUS.flags.
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_PRED_POS_HORIZ_REL = 256
EKF_PRED_POS_HORIZ_ABS = 512
EKF_GPS_GLITCH = 1024
EKF_ACCEL_ERROR = 2048
EKF_HEALTHY = (
    EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_VELOCITY_VERT | EKF_POS_HORIZ_REL | EKF_POS_HORIZ_ABS
    | EKF_POS_VERT_ABS | EKF_PRED_POS_HORIZ_REL | EKF_PRED_POS_HORIZ_ABS
)


@njit(cache=True)
def _dcm(q, R):
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (q2 * q2 + q3 * q3)
    R[0, 1] = 2 * (q1 * q2 - q0 * q3)
    R[0, 2] = 2 * (q1 * q3 + q0 * q2)
    R[1, 0] = 2 * (q1 * q2 + q0 * q3)
    R[1, 1] = 1 - 2 * (q1 * q1 + q3 * q3)
    R[1, 2] = 2 * (q2 * q3 - q0 * q1)
    R[2, 0] = 2 * (q1 * q3 - q0 * q2)
    R[2, 1] = 2 * (q2 * q3 + q0 * q1)
    R[2, 2] = 1 - 2 * (q1 * q1 + q2 * q2)


@njit(cache=True)
def predict(X, P, gyro, accel, dt, Q, out_w, out_a, lp=None, a_lp=0.0, hist_pv=None, i_hist=0):
    """Propagate the nominal state and the covariance over one IMU interval dt.

    The filter's other per-sample work rides along when given (one call instead of a dozen numpy
    operations): the specific force and the rate low-passed into lp's rows 0 and 1 with gain a_lp,
    and the predicted p, v stored as row i_hist of the delayed-measurement history hist_pv."""
    if lp is not None:
        for k in range(3):
            lp[0, k] += a_lp * (accel[k] - lp[0, k])
            lp[1, k] += a_lp * (gyro[k] - lp[1, k])
    R = np.empty((3, 3))
    q = X[X_Q : X_Q + 4]
    _dcm(q, R)
    wx = gyro[0] - X[X_BG]
    wy = gyro[1] - X[X_BG + 1]
    wz = gyro[2] - X[X_BG + 2]
    fx = accel[0] - X[X_BA]
    fy = accel[1] - X[X_BA + 1]
    fz = accel[2] - X[X_BA + 2]
    # Specific force in NED, and the kinematic acceleration.
    sx = R[0, 0] * fx + R[0, 1] * fy + R[0, 2] * fz
    sy = R[1, 0] * fx + R[1, 1] * fy + R[1, 2] * fz
    sz = R[2, 0] * fx + R[2, 1] * fy + R[2, 2] * fz
    ax, ay, az = sx, sy, sz + Q[Q_G]
    for k, a in enumerate((ax, ay, az)):
        X[X_P + k] += X[X_V + k] * dt + 0.5 * a * dt * dt
        X[X_V + k] += a * dt
    # q ← q ⊗ exp(ω dt)
    ang = math.sqrt(wx * wx + wy * wy + wz * wz) * dt
    if ang > 1e-12:
        s = math.sin(0.5 * ang) / (ang / dt)
        d0, d1, d2, d3 = math.cos(0.5 * ang), wx * s, wy * s, wz * s
    else:
        d0, d1, d2, d3 = 1.0, 0.5 * wx * dt, 0.5 * wy * dt, 0.5 * wz * dt
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    n0 = q0 * d0 - q1 * d1 - q2 * d2 - q3 * d3
    n1 = q0 * d1 + q1 * d0 + q2 * d3 - q3 * d2
    n2 = q0 * d2 - q1 * d3 + q2 * d0 + q3 * d1
    n3 = q0 * d3 + q1 * d2 - q2 * d1 + q3 * d0
    nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    q[0], q[1], q[2], q[3] = n0 / nn, n1 / nn, n2 / nn, n3 / nn
    phi_gps = math.exp(-dt / Q[Q_GPS_TAU])
    phi_baro = math.exp(-dt / Q[Q_BARO_TAU])
    for k in range(3):
        X[X_BGPS + k] *= phi_gps
    X[X_BBARO] *= phi_baro
    out_w[0], out_w[1], out_w[2] = wx, wy, wz
    out_a[0], out_a[1], out_a[2] = ax, ay, az

    # F = I + Fc·dt, with the nonzero blocks of Fc:
    #   δṗ = δv;  δv̇ = −[s]× δθ − R δb_a;  δθ̇ = −R δb_g;  drifts decay with their τ.
    F = np.eye(NE)
    for k in range(3):
        F[E_P + k, E_V + k] = dt
        F[E_BGPS + k, E_BGPS + k] = phi_gps
    F[E_BBARO, E_BBARO] = phi_baro
    # −[s]×
    F[E_V + 0, E_TH + 1] = sz * dt
    F[E_V + 0, E_TH + 2] = -sy * dt
    F[E_V + 1, E_TH + 0] = -sz * dt
    F[E_V + 1, E_TH + 2] = sx * dt
    F[E_V + 2, E_TH + 0] = sy * dt
    F[E_V + 2, E_TH + 1] = -sx * dt
    for i in range(3):
        for j in range(3):
            F[E_V + i, E_BA + j] = -R[i, j] * dt
            F[E_TH + i, E_BG + j] = -R[i, j] * dt
    # P ← F P Fᵀ + Q, using the sparsity: rows of F have at most 7 nonzeros, listed once per row
    # (ascending, so each sum adds the same terms in the same order as over the full row).
    nz = np.empty((NE, NE), dtype=np.int64)
    nnz = np.zeros(NE, dtype=np.int64)
    for i in range(NE):
        for k in range(NE):
            if F[i, k] != 0.0:
                nz[i, nnz[i]] = k
                nnz[i] += 1
    FP = np.zeros((NE, NE))
    for i in range(NE):
        for a in range(nnz[i]):
            k = nz[i, a]
            f = F[i, k]
            for j in range(NE):
                FP[i, j] += f * P[k, j]
    for i in range(NE):
        for j in range(i, NE):
            acc = 0.0
            for a in range(nnz[j]):
                k = nz[j, a]
                acc += FP[i, k] * F[j, k]
            P[i, j] = acc
            P[j, i] = acc
    ga = (Q[Q_GYR] * dt) ** 2
    aa = (Q[Q_ACC] * dt) ** 2
    # Bias random walks: the parameters are densities (unit/s/√Hz), so the variance grows as σ²·dt.
    gb = Q[Q_GYR_B] ** 2 * dt
    ab = Q[Q_ACC_B] ** 2 * dt
    qg = Q[Q_GPS_DRIFT] ** 2 * (1.0 - phi_gps * phi_gps)
    qb = Q[Q_BARO_DRIFT] ** 2 * (1.0 - phi_baro * phi_baro)
    for k in range(3):
        P[E_V + k, E_V + k] += aa
        P[E_TH + k, E_TH + k] += ga
        P[E_BG + k, E_BG + k] += gb
        P[E_BA + k, E_BA + k] += ab
        P[E_BGPS + k, E_BGPS + k] += qg
    P[E_BBARO, E_BBARO] += qb
    if hist_pv is not None:
        for k in range(6):
            hist_pv[i_hist, k] = X[k]


@njit(cache=True)
def _inject(X, dx):
    for k in range(3):
        X[X_P + k] += dx[E_P + k]
        X[X_V + k] += dx[E_V + k]
        X[X_BG + k] += dx[E_BG + k]
        X[X_BA + k] += dx[E_BA + k]
        X[X_BGPS + k] += dx[E_BGPS + k]
    X[X_BBARO] += dx[E_BBARO]
    # q ← exp(δθ) ⊗ q  (world-frame error)
    t0, t1, t2 = 0.5 * dx[E_TH], 0.5 * dx[E_TH + 1], 0.5 * dx[E_TH + 2]
    q0, q1, q2, q3 = X[X_Q], X[X_Q + 1], X[X_Q + 2], X[X_Q + 3]
    n0 = q0 - t0 * q1 - t1 * q2 - t2 * q3
    n1 = q1 + t0 * q0 + t1 * q3 - t2 * q2
    n2 = q2 - t0 * q3 + t1 * q0 + t2 * q1
    n3 = q3 + t0 * q2 - t1 * q1 + t2 * q0
    nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    X[X_Q], X[X_Q + 1], X[X_Q + 2], X[X_Q + 3] = n0 / nn, n1 / nn, n2 / nn, n3 / nn


@njit(cache=True)
def fuse(X, P, idx, h, innov, var, gate_sigma):
    """One scalar measurement with sparse H (entries h at error indices idx); returns the test ratio.

    The update is skipped (ratio > 1) when the innovation exceeds gate_sigma standard deviations.
    """
    m = idx.shape[0]
    PHt = np.zeros(NE)
    for i in range(NE):
        acc = 0.0
        for a in range(m):
            acc += P[i, idx[a]] * h[a]
        PHt[i] = acc
    S = var
    for a in range(m):
        S += h[a] * PHt[idx[a]]
    ratio = innov * innov / (gate_sigma * gate_sigma * S)
    if ratio > 1.0:
        return ratio
    K = PHt / S
    dx = K * innov
    # Joseph-free form with symmetrization: P ← P − K (H P).
    for i in range(NE):
        for j in range(i, NE):
            v = P[i, j] - K[i] * PHt[j]
            P[i, j] = v
            P[j, i] = v
    _inject(X, dx)
    return ratio


@njit(cache=True)
def _mag_prediction(X, B, H, pred):
    """H = Rᵀ[B]× (the body field's sensitivity to δθ) and pred = Rᵀ·B, at the state's attitude."""
    R = np.empty((3, 3))
    _dcm(X[X_Q : X_Q + 4], R)
    for i in range(3):
        r0, r1, r2 = R[0, i], R[1, i], R[2, i]
        H[i, 0] = r1 * B[2] - r2 * B[1]
        H[i, 1] = r2 * B[0] - r0 * B[2]
        H[i, 2] = r0 * B[1] - r1 * B[0]
        pred[i] = r0 * B[0] + r1 * B[1] + r2 * B[2]


@njit(cache=True)
def fuse_mag(X, P, B, m, var, gate_sigma):
    """The three magnetometer axes, one after the other, re-linearised after each (the state moved);
    returns the worst test ratio."""
    idx = np.array([E_TH, E_TH + 1, E_TH + 2])
    H = np.empty((3, 3))
    pred = np.empty(3)
    h = np.empty(3)
    worst = 0.0
    for k in range(3):
        _mag_prediction(X, B, H, pred)
        for j in range(3):
            h[j] = H[k, j]
        r = fuse(X, P, idx, h, m[k] - pred[k], var, gate_sigma)
        if r > worst:
            worst = r
    return worst


@njit(cache=True)
def shift_history(X, pv_before, hist_pv):
    """Move the stored past p, v by what a fusion just moved the state (X − pv_before), and make
    pv_before the state again: a delayed measurement compared with an uncorrected past state would
    undo the other sensors' corrections (and drive the filter along its least observable direction)."""
    moved = False
    for k in range(6):
        if X[k] - pv_before[k] != 0.0:
            moved = True
    if moved:
        for k in range(6):
            d = X[k] - pv_before[k]
            for i in range(hist_pv.shape[0]):
                hist_pv[i, k] += d
            pv_before[k] = X[k]


_SEV_WARNING = 4  # MAV_SEVERITY_WARNING: PX4's ECL_WARN


def _uncorrelate(P: np.ndarray, i: int, var: float) -> None:
    """PX4's uncorrelateCovarianceSetVariance: state i forgets its correlations and gets var."""
    P[i, :] = 0.0
    P[:, i] = 0.0
    P[i, i] = var


class Estimate:
    """What the controllers read: NED position, velocity, acceleration, attitude and body rates."""

    __slots__ = ("pvq", "p_ned_m", "v_ned_m_s", "a_ned_m_s2", "q_nb_wxyz", "w_frd_rad_s", "valid", "t_us")

    def __init__(self) -> None:
        # p, v, q are views of one array laid out as the filter's X[0:10], so that publishing the
        # estimate is one copy per tick.
        self.pvq = np.zeros(10)
        self.pvq[6] = 1.0
        self.p_ned_m = self.pvq[0:3]
        self.v_ned_m_s = self.pvq[3:6]
        self.a_ned_m_s2 = np.zeros(3)
        self.q_nb_wxyz = self.pvq[6:10]
        self.w_frd_rad_s = np.zeros(3)
        self.valid = False
        self.t_us = 0

    def copy_from_truth(self, truth, t_us: int) -> None:
        self.p_ned_m[:] = truth.p_ned_m
        self.v_ned_m_s[:] = truth.v_ned_m_s
        self.a_ned_m_s2[:] = truth.a_ned_m_s2
        self.q_nb_wxyz[:] = truth.q_nb_wxyz
        self.w_frd_rad_s[:] = truth.w_frd_rad_s
        self.valid = True
        self.t_us = t_us


_HIST = 64  # IMU ticks of p, v history for delayed measurements (256 ms at 250 Hz)


class Ekf:
    """The filter with its alignment phase; feed it SensorReadings in time order."""

    def __init__(
        self,
        params: AutopilotParams,
        *,
        home,
        gravity_m_s2: float,
        mag_field_ned_gauss,
        start_at_home: bool = True,
        align_time_s: float = 1.0,
    ) -> None:
        from mavsitl.geodesy import LocalFrame

        self.frame = LocalFrame(home)
        self.home = home
        self.gravity_m_s2 = gravity_m_s2
        self.b_ned_gauss = (
            np.asarray(mag_field_ned_gauss, dtype=float) if mag_field_ned_gauss is not None else None
        )
        self.declination_rad = (
            math.atan2(self.b_ned_gauss[1], self.b_ned_gauss[0]) if self.b_ned_gauss is not None else 0.0
        )
        self.start_at_home = start_at_home
        self.align_us = int(align_time_s * 1e6)
        self.X = np.zeros(NX)
        self.X[X_Q] = 1.0
        self.P = np.zeros((NE, NE))
        self.Q = np.zeros(NQ)
        self.set_params(params)
        self.est = Estimate()
        self.aligned = False
        self.pos_valid = False
        self._acc_sum = np.zeros(3)
        self._mag_sum = np.zeros(3)
        self._baro_sum = 0.0
        self._n_acc = 0
        self._n_mag = 0
        self._n_baro = 0
        self._t_first_us: int | None = None
        self._t_last_imu_us: int | None = None
        self.baro_ref_m = math.nan
        self._hist_t = np.full(_HIST, -1, dtype=np.int64)
        self._hist_pv = np.zeros((_HIST, 6))
        self._hist_i = 0
        self._idx1 = [np.array([k], dtype=np.int64) for k in range(NE)]
        self._h1 = np.ones(1)
        self._idx2 = np.zeros(2, dtype=np.int64)
        self._h2 = np.ones(2)
        self.last_gps_us = -1
        self.last_baro_us = -1
        self.last_mag_us = -1
        self.innovation_ratios = {"gps_pos": 0.0, "gps_vel": 0.0, "baro": 0.0, "heading": 0.0}
        self.events: list[tuple[int, str]] = []  # (MAV_SEVERITY_*, text) of the resets, for STATUSTEXT
        # The tick (µs) of the last accepted fusion per aiding source; set at alignment.
        self._now_us = 0
        self.t_hor_pos_fuse_us = -(10**12)
        self.t_hor_vel_fuse_us = -(10**12)
        self.t_baro_fuse_us = -(10**12)
        self.t_gps_hgt_fuse_us = -(10**12)
        self.t_good_vert_acc_us = -(10**12)
        self.t_bad_vert_acc_us = -(10**12)
        # Signed vertical innovations in σ, estimate − measurement, down positive (PX4's sign), and when.
        self._vert_pos_sigma = 0.0
        self._vert_vel_sigma = 0.0
        self._t_vert_pos_us = -(10**12)
        self._t_vert_vel_us = -(10**12)
        self._last_gps_vel_ned_m_s = np.zeros(3)
        self._t_gps_vel_us = -(10**12)
        self.gps_pos_innov_ned_m = np.zeros(3)  # measurement − prediction, the last GPS sample
        self.gps_vel_innov_ned_m_s = np.zeros(3)
        # Resets, as PX4's estimator reports them (counters and the last step), so that the navigator
        # can move what it derived from the old estimate instead of flying the step.
        self.reset_count_xy = 0
        self.reset_delta_xy_m = np.zeros(2)
        self.reset_count_z = 0
        self.reset_delta_z_m = 0.0
        # GPS resets made while the GPS velocity was rejected too (the inertial solution ran away): the
        # tilt and accelerometer bias were reset with them. The commander's land detector looks at it.
        self.reset_count_inertial = 0
        self.reset_count_bad_acc = 0  # height resets on a vertical inertial runaway (bad vertical accel)
        self.tilt_reset_from_accel = False
        self._lp = np.zeros((2, 3))  # the low-passed specific force and rate, filled by predict()
        self._acc_lp = self._lp[0]
        self._gyro_lp = self._lp[1]

    def set_params(self, p: AutopilotParams) -> None:
        Q = self.Q
        Q[Q_GYR] = p.EKF2_GYR_NOISE
        Q[Q_ACC] = p.EKF2_ACC_NOISE
        Q[Q_GYR_B] = p.MSL_EKF_GB_NOISE
        Q[Q_ACC_B] = p.MSL_EKF_AB_NOISE
        Q[Q_GPS_DRIFT] = p.MSL_EKF_GPS_DRFT
        Q[Q_GPS_TAU] = p.MSL_EKF_GPS_TAU
        Q[Q_BARO_DRIFT] = p.MSL_EKF_BAR_DRFT
        Q[Q_BARO_TAU] = p.MSL_EKF_BAR_TAU
        Q[Q_G] = self.gravity_m_s2
        self.params = p

    # Alignment ---------------------------------------------------------------------------------------

    def _align(self, t_us: int) -> None:
        p = self.params
        f = self._acc_sum / self._n_acc
        # At rest the specific force is −g along body z: roll and pitch from its direction.
        roll = math.atan2(-f[1], -f[2])
        pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
        yaw = 0.0
        if self._n_mag:
            m = self._mag_sum / self._n_mag
            yaw = self._heading_from_mag(m, roll, pitch)
        from mavsitl.frames import quat_from_euler

        X = self.X
        X[:] = 0.0
        X[X_Q : X_Q + 4] = quat_from_euler(roll, pitch, yaw)
        self.P[:] = 0.0
        P = self.P
        pos_var = 0.05**2 if self.start_at_home else 10.0**2
        for k in range(3):
            P[E_P + k, E_P + k] = pos_var
            P[E_V + k, E_V + k] = 0.1**2
            P[E_BG + k, E_BG + k] = p.EKF2_GBIAS_INIT**2
            P[E_BA + k, E_BA + k] = p.EKF2_ABIAS_INIT**2
            P[E_BGPS + k, E_BGPS + k] = p.MSL_EKF_GPS_DRFT**2 if self.start_at_home else 0.01**2
        P[E_TH, E_TH] = P[E_TH + 1, E_TH + 1] = math.radians(2.0) ** 2
        P[E_TH + 2, E_TH + 2] = math.radians(10.0) ** 2
        P[E_BBARO, E_BBARO] = p.MSL_EKF_BAR_DRFT**2
        if self._n_baro:
            # The height reference: the pressure altitude at power-up is home's height (the vehicle
            # stands at home) — as PX4 references baro height to its first samples.
            self.baro_ref_m = self._baro_sum / self._n_baro
            if self.start_at_home:
                P[E_BBARO, E_BBARO] = 0.05**2
        self.aligned = True
        # Aiding starts now: the timeouts count from the end of the alignment.
        self.t_hor_pos_fuse_us = self.t_hor_vel_fuse_us = t_us
        self.t_baro_fuse_us = self.t_gps_hgt_fuse_us = self.t_good_vert_acc_us = t_us

    def _heading_from_mag(self, m_frd: np.ndarray, roll: float, pitch: float) -> float:
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        # Level the body field: m_l = Ry(θ)·Rx(φ)·m_b.
        my = cr * m_frd[1] - sr * m_frd[2]
        mx = cp * m_frd[0] + sp * (sr * m_frd[1] + cr * m_frd[2])
        return self.declination_rad - math.atan2(my, mx)

    # Main entry ----------------------------------------------------------------------------------------

    def update(self, t_us: int, readings) -> Estimate:
        imu, mag, baro, gps = readings.imu, readings.mag, readings.baro, readings.gps
        if not self.aligned:
            if imu is not None:
                if self._t_first_us is None:
                    self._t_first_us = t_us
                self._acc_sum += imu.accel_frd_m_s2
                self._n_acc += 1
                self._t_last_imu_us = t_us
            if mag is not None:
                self._mag_sum += mag.field_frd_gauss
                self._n_mag += 1
            if baro is not None:
                self._baro_sum += baro.pressure_alt_m
                self._n_baro += 1
            if self._t_first_us is not None and t_us - self._t_first_us >= self.align_us and self._n_mag:
                self._align(t_us)
            return self.est
        est = self.est
        self._now_us = t_us
        if imu is not None:
            last = self._t_last_imu_us if self._t_last_imu_us is not None else t_us - 4000
            dt = max(t_us - last, 1) * 1e-6
            self._t_last_imu_us = t_us
            i = self._hist_i = (self._hist_i + 1) % _HIST
            self._hist_t[i] = t_us
            predict(self.X, self.P, imu.gyro_frd_rad_s, imu.accel_frd_m_s2, dt, self.Q, est.w_frd_rad_s,
                    est.a_ned_m_s2, self._lp, min(1.0, dt / ACC_LP_TAU_S), self._hist_pv, i)
        # Samples are stamped with their arrival tick and the configured delays (as PX4's EKF2_*_DELAY),
        # so the filter behaves the same in-process and over HIL, where samples carry no own time.
        X = self.X
        if baro is not None or mag is not None or gps is not None:
            prm = self.params
            pv_before = X[0:6].copy()
            if baro is not None:
                self._fuse_baro(baro, t_us - int(prm.EKF2_BARO_DELAY * 1000))
                shift_history(X, pv_before, self._hist_pv)
            if mag is not None:
                self._fuse_heading(mag, t_us)
                shift_history(X, pv_before, self._hist_pv)
            if gps is not None:
                self._fuse_gps(gps, t_us - int(prm.EKF2_GPS_DELAY * 1000))
                shift_history(X, pv_before, self._hist_pv)
        est.pvq[:] = X[0:10]
        est.valid = True
        est.t_us = t_us
        return est

    def _past_pv(self, t_us: int) -> np.ndarray:
        """p, v at the IMU tick nearest before t_us (the current state if not in the history)."""
        i = self._hist_i
        for _ in range(_HIST):
            if self._hist_t[i] <= t_us and self._hist_t[i] >= 0:
                return self._hist_pv[i]
            i = (i - 1) % _HIST
        return self.X[0:6]

    def _fuse_baro(self, baro, t_sample_us: int) -> None:
        if not math.isfinite(self.baro_ref_m):
            self.baro_ref_m = baro.pressure_alt_m + self.X[X_P + 2]
        h_meas = baro.pressure_alt_m - self.baro_ref_m
        pv = self._past_pv(t_sample_us).copy()
        innov = h_meas - (-pv[2] + self.X[X_BBARO])
        self._idx2[0], self._idx2[1] = E_P + 2, E_BBARO
        self._h2[0], self._h2[1] = -1.0, 1.0
        gate = self.params.EKF2_BARO_GATE
        ratio = fuse(self.X, self.P, self._idx2, self._h2, innov, self.params.EKF2_BARO_NOISE**2, gate)
        self.innovation_ratios["baro"] = ratio
        now = self._now_us
        if ratio <= 1.0:
            self.t_baro_fuse_us = now
        # innov = h_meas − h_est = z_est − z_meas: already PX4's (estimate − measurement, down) sign.
        self._vert_pos_sigma = math.copysign(gate * math.sqrt(ratio), innov)
        self._t_vert_pos_us = now
        self._check_vertical_accel()
        self._height_timeouts(innov, h_meas, pv)
        self.last_baro_us = t_sample_us

    def _check_vertical_accel(self) -> None:
        """PX4's checkVerticalAccelerationHealth: the inertial solution runs away vertically when the
        barometric height and the GPS vertical velocity (independent sensors) both disagree with it.

        PX4 asks one innovation beyond VERT_INNOV_TEST_LIM and the other of the same sign, falling only
        (clipping makes the IMU read low). Here both must be beyond it, with the same sign, in either
        direction: one beyond and the other merely of the same sign blames the IMU for a barometer step
        half of the time (the GPS velocity noise picks the sign), and an impact that the IMU did not
        see leaves the estimate climbing as often as falling."""
        now = self._now_us
        recent = now - self._t_vert_pos_us <= RECENT_US and now - self._t_vert_vel_us <= RECENT_US
        a, b = self._vert_pos_sigma, self._vert_vel_sigma
        lim = VERT_INNOV_TEST_LIM
        bad = recent and abs(a) > lim and abs(b) > lim and (a > 0.0) == (b > 0.0)
        if bad:
            self.t_bad_vert_acc_us = now
        else:
            self.t_good_vert_acc_us = now

    @property
    def bad_acc_vertical(self) -> bool:
        """PX4's fault flag: bad vertical accelerometer data within the last BADACC_PROBATION."""
        return self._now_us - self.t_bad_vert_acc_us <= BADACC_PROBATION_US

    def _height_timeouts(self, innov: float, h_meas: float, pv: np.ndarray) -> None:
        """PX4's controlHeightSensorTimeouts for a barometer-height filter that fuses GPS height too."""
        now = self._now_us
        hgt_timeout = now - self.t_baro_fuse_us > HGT_FUSION_TIMEOUT_MAX_US
        bad_accel = now - self.t_good_vert_acc_us > BAD_ACC_RESET_DELAY_US
        if not (hgt_timeout or bad_accel):
            return
        prm = self.params
        P = self.P
        gps_hgt_fusing = now - self.t_gps_hgt_fuse_us <= NO_AID_TIMEOUT_MAX_US
        if hgt_timeout and not bad_accel and gps_hgt_fusing:
            # The GPS height still agrees with the estimate: the barometer is what jumped. PX4 declares
            # it faulty and keeps its offset to the estimate as a backup; here the reference moves by the
            # innovation and the barometer is fused again from there.
            self.baro_ref_m += innov
            _uncorrelate(P, E_BBARO, prm.MSL_EKF_BAR_DRFT**2)
            text = f"baro hgt timeout - reset baro offset to gps hgt ({innov:+.1f} m)"
            self.events.append((_SEV_WARNING, text))
        else:
            # PX4's resetHeight: the height to the barometer, the vertical velocity to the GPS when fresh.
            dz = -(h_meas - self.X[X_BBARO]) - pv[2]
            self.X[X_P + 2] += dz
            self._hist_pv[:, 2] += dz
            _uncorrelate(P, E_P + 2, prm.EKF2_BARO_NOISE**2)
            if now - self._t_gps_vel_us <= RECENT_US:
                dvz = self._last_gps_vel_ned_m_s[2] - pv[5]
                self.X[X_V + 2] += dvz
                self._hist_pv[:, 5] += dvz
                _uncorrelate(P, E_V + 2, (1.5 * prm.EKF2_GPS_V_NOISE) ** 2)
            self.reset_count_z += 1
            self.reset_delta_z_m = float(dz)
            why = "baro hgt timeout" if hgt_timeout else "bad vertical accel"
            if bad_accel:
                self.reset_count_bad_acc += 1
            self.events.append((_SEV_WARNING, f"{why} - reset to baro ({-dz:+.1f} m)"))
            # A reset is the end of the inertial runaway: the health test starts again.
            self._vert_pos_sigma = self._vert_vel_sigma = 0.0
        self.t_baro_fuse_us = now
        self.t_good_vert_acc_us = now

    def _fuse_heading(self, mag, t_sample_us: int) -> None:
        """Three-axis magnetometer against the WMM field at home: m = R_nbᵀ·B_ned.

        With q_true = exp(δθ)⊗q, m = Rᵀ(I − [δθ]×)B = RᵀB + Rᵀ[B]×δθ, so H = Rᵀ[B]× on δθ. Fusing the
        vector (not a heading computed with the estimated tilt) keeps the measurement's dependence on
        the tilt in H: a heading derived with the estimated roll and pitch carries the tilt error,
        amplified by the field's inclination (tan 63° ≈ 2 at Zurich), as an unmodelled correlated
        error that makes the tilt, yaw and accelerometer-bias estimates drift together.
        """
        B = self.b_ned_gauss
        if B is None:
            return
        r = fuse_mag(self.X, self.P, B, mag.field_frd_gauss, self.params.EKF2_MAG_NOISE**2, MAG_GATE_SIGMA)
        self.innovation_ratios["heading"] = r
        self.last_mag_us = t_sample_us

    def _fuse_gps(self, gps, t_sample_us: int) -> None:
        if gps.fix_type < 3:
            return
        p_meas = self.frame.to_ned(gps.lat_deg, gps.lon_deg, gps.alt_msl_m)
        if not self.pos_valid and not self.start_at_home:
            # First fix: take the position, leave the drift at zero.
            self.X[X_P : X_P + 3] = p_meas
        self.pos_valid = True
        pv = self._past_pv(t_sample_us).copy()
        prm = self.params
        now = self._now_us
        var_p = (prm.EKF2_GPS_P_NOISE**2, prm.EKF2_GPS_P_NOISE**2, (1.5 * prm.EKF2_GPS_P_NOISE) ** 2)
        gate_p = prm.EKF2_GPS_P_GATE
        worst = worst_h = 0.0
        for k in range(3):
            innov = p_meas[k] - (pv[k] + self.X[X_BGPS + k])
            self.gps_pos_innov_ned_m[k] = innov
            self._idx2[0], self._idx2[1] = E_P + k, E_BGPS + k
            self._h2[0], self._h2[1] = 1.0, 1.0
            r = fuse(self.X, self.P, self._idx2, self._h2, innov, var_p[k], gate_p)
            worst = max(worst, r)
            if k < 2:
                worst_h = max(worst_h, r)
            elif r <= 1.0:
                self.t_gps_hgt_fuse_us = now
        if worst_h <= 1.0:
            self.t_hor_pos_fuse_us = now
        self.innovation_ratios["gps_pos"] = worst
        worst = worst_h = 0.0
        var_v = (prm.EKF2_GPS_V_NOISE**2, prm.EKF2_GPS_V_NOISE**2, (1.5 * prm.EKF2_GPS_V_NOISE) ** 2)
        gate_v = prm.EKF2_GPS_V_GATE
        for k in range(3):
            innov = gps.vel_ned_m_s[k] - pv[3 + k]
            self.gps_vel_innov_ned_m_s[k] = innov
            r = fuse(self.X, self.P, self._idx1[E_V + k], self._h1, innov, var_v[k], gate_v)
            worst = max(worst, r)
            if k < 2:
                worst_h = max(worst_h, r)
            else:
                # innov = measurement − estimate: PX4's sign (estimate − measurement) is the opposite.
                self._vert_vel_sigma = -math.copysign(gate_v * math.sqrt(r), innov)
                self._t_vert_vel_us = now
        if worst_h <= 1.0:
            self.t_hor_vel_fuse_us = now
        self.innovation_ratios["gps_vel"] = worst
        self._last_gps_vel_ned_m_s[:] = gps.vel_ned_m_s
        self._t_gps_vel_us = now
        self._check_vertical_accel()
        self._gps_timeouts(p_meas, gps.vel_ned_m_s, pv)
        self.last_gps_us = t_sample_us

    def _gps_timeouts(self, p_meas: np.ndarray, v_meas: np.ndarray, pv: np.ndarray) -> None:
        """PX4's GPS fusion timeout (control.cpp controlGpsFusion): horizontal position and velocity
        both rejected for RESET_TIMEOUT_MAX_US, or the position alone for twice that, reset the
        velocity and the horizontal position to the GPS."""
        now = self._now_us
        pos_out = now - self.t_hor_pos_fuse_us
        vel_out = now - self.t_hor_vel_fuse_us
        if not (
            (pos_out > RESET_TIMEOUT_MAX_US and vel_out > RESET_TIMEOUT_MAX_US)
            or pos_out > 2 * RESET_TIMEOUT_MAX_US
        ):
            return
        prm = self.params
        X, P = self.X, self.P
        # The sample is of the past state: move the present one (and the history) by the same step.
        dp = p_meas[:2] - pv[:2]
        dv = np.asarray(v_meas, dtype=float) - pv[3:6]
        X[X_P : X_P + 2] += dp
        X[X_V : X_V + 3] += dv
        X[X_BGPS : X_BGPS + 2] = 0.0
        self._hist_pv[:, 0:2] += dp
        self._hist_pv[:, 3:6] += dv
        for k in range(2):
            _uncorrelate(P, E_P + k, prm.EKF2_GPS_P_NOISE**2)
            _uncorrelate(P, E_BGPS + k, prm.MSL_EKF_GPS_DRFT**2)
            _uncorrelate(P, E_V + k, prm.EKF2_GPS_V_NOISE**2)
        _uncorrelate(P, E_V + 2, (1.5 * prm.EKF2_GPS_V_NOISE) ** 2)
        # The inertial solution ran away: the tilt and accelerometer bias that integrated it are as
        # doubtful as after power-up (an impact can leave the tilt tens of degrees off, which the
        # GPS velocity can only correct if the filter admits it). With the GPS velocity rejected too,
        # a reset of position and velocity alone runs away again within seconds (the review's tumble:
        # five resets of 141-367 m in 40 s): the tilt is reset from the accelerometer when the
        # vehicle is unaccelerated, and the accelerometer bias to zero, as at the alignment.
        inertial = vel_out > RESET_TIMEOUT_MAX_US
        self.tilt_reset_from_accel = False
        if inertial:
            self.reset_count_inertial += 1
            X[X_BA : X_BA + 3] = 0.0
            if self._unaccelerated(v_meas):
                from mavsitl.frames import euler_from_quat, quat_from_euler

                f = self._acc_lp
                roll = math.atan2(-f[1], -f[2])
                pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
                yaw = float(euler_from_quat(X[X_Q : X_Q + 4])[2])
                X[X_Q : X_Q + 4] = quat_from_euler(roll, pitch, yaw)
                self.tilt_reset_from_accel = True
        tilt_var = TILT_FROM_ACCEL_SIGMA_RAD**2 if self.tilt_reset_from_accel else TILT_RESET_SIGMA_RAD**2
        for k in range(2):
            _uncorrelate(P, E_TH + k, tilt_var)
        for k in range(3):
            _uncorrelate(P, E_BA + k, prm.EKF2_ABIAS_INIT**2)
        self.reset_count_xy += 1
        self.reset_delta_xy_m[:] = dp
        self.t_hor_pos_fuse_us = self.t_hor_vel_fuse_us = now
        self.gps_pos_innov_ned_m[:] = 0.0
        self.gps_vel_innov_ned_m_s[:] = 0.0
        self.events.append(
            (_SEV_WARNING, f"GPS fusion timeout - reset to GPS ({math.hypot(dp[0], dp[1]):.1f} m)")
        )

    def _unaccelerated(self, v_gps: np.ndarray) -> bool:
        """The vehicle is neither accelerating nor turning (at rest or in a steady hover), so the
        low-passed specific force is gravity alone and gives the tilt."""
        g = self.gravity_m_s2
        return bool(
            abs(float(np.linalg.norm(self._acc_lp)) - g) <= ACC_STILL_TOL_M_S2
            and float(np.linalg.norm(self._gyro_lp)) <= GYRO_STILL_TOL_RAD_S
            and float(np.linalg.norm(v_gps)) <= GPS_STILL_TOL_M_S
        )

    # Health ------------------------------------------------------------------------------------------

    def pop_events(self) -> list[tuple[int, str]]:
        out, self.events = self.events, []
        return out

    def dead_reckoning_us(self) -> int:
        """How long no horizontal aiding (GPS position or velocity) has been fused, beyond PX4's
        no_aid_timeout_max (0 while aided)."""
        last = max(self.t_hor_pos_fuse_us, self.t_hor_vel_fuse_us)
        return max(0, self._now_us - last - NO_AID_TIMEOUT_MAX_US)

    def local_position_valid(self) -> tuple[bool, bool]:
        """(horizontal, vertical) as PX4's local position xy_valid / z_valid: horizontal aiding lost
        for EKF2_NOAID_TOUT (ekf_helper.cpp _deadreckon_time_exceeded) makes the position invalid."""
        if not self.aligned:
            return False, False
        xy = self.pos_valid and self._now_us - max(self.t_hor_pos_fuse_us, self.t_hor_vel_fuse_us) <= (
            self.params.EKF2_NOAID_TOUT
        )
        z = self._now_us - max(self.t_baro_fuse_us, self.t_gps_hgt_fuse_us) <= HGT_FUSION_TIMEOUT_MAX_US
        return bool(xy), bool(z)

    def accuracy(self) -> tuple[float, float, float, float]:
        """(eph m, epv m, evh m/s, evv m/s), PX4's get_ekf_lpos_accuracy / get_ekf_vel_accuracy: the
        1σ of the state, and past EKF2_NOAID_TOUT of dead reckoning at least the GPS position
        innovation — a filter that rejects every measurement is not as good as its covariance says."""
        d = self.P.diagonal().tolist()
        eph = math.sqrt(d[E_P] + d[E_P + 1])
        evh = math.sqrt(d[E_V] + d[E_V + 1])
        if not self.local_position_valid()[0] and self.pos_valid:
            innov = math.hypot(self.gps_pos_innov_ned_m[0], self.gps_pos_innov_ned_m[1])
            eph, evh = max(eph, innov), max(evh, innov)
        return eph, math.sqrt(d[E_P + 2]), evh, math.sqrt(d[E_V + 2])

    def rejecting(self) -> str:
        """What has been rejected for longer than PX4's no_aid_timeout_max ('' if nothing): an
        estimate that its sensors contradict."""
        if not self.aligned:
            return ""
        now = self._now_us
        out = []
        if self.pos_valid and now - self.last_gps_us <= NO_AID_TIMEOUT_MAX_US:
            sources = (("GPS position", self.t_hor_pos_fuse_us), ("GPS velocity", self.t_hor_vel_fuse_us))
            for name, t in sources:
                if now - t > NO_AID_TIMEOUT_MAX_US:
                    out.append(f"{name} innovations rejected for {(now - t) * 1e-6:.1f} s")
        baro_fresh = now - self.last_baro_us <= NO_AID_TIMEOUT_MAX_US
        if baro_fresh and now - self.t_baro_fuse_us > NO_AID_TIMEOUT_MAX_US:
            out.append(f"baro innovations rejected for {(now - self.t_baro_fuse_us) * 1e-6:.1f} s")
        return ", ".join(out)

    def status_flags(self) -> int:
        """MAVLink ESTIMATOR_STATUS_FLAGS, as PX4 fills ESTIMATOR_STATUS.flags."""
        if not self.aligned:
            return 0
        xy, z = self.local_position_valid()
        flags = EKF_ATTITUDE
        if xy:
            flags |= EKF_VELOCITY_HORIZ | EKF_POS_HORIZ_REL | EKF_POS_HORIZ_ABS
            flags |= EKF_PRED_POS_HORIZ_REL | EKF_PRED_POS_HORIZ_ABS
        elif not self.pos_valid:
            flags |= EKF_CONST_POS_MODE
        if z:
            flags |= EKF_VELOCITY_VERT | EKF_POS_VERT_ABS
        if self.pos_valid and self._now_us - self.t_hor_pos_fuse_us > NO_AID_TIMEOUT_MAX_US:
            flags |= EKF_GPS_GLITCH
        if self.bad_acc_vertical:
            flags |= EKF_ACCEL_ERROR
        return flags

    def attitude_sigma_rad(self) -> np.ndarray:
        return np.sqrt(np.diag(self.P)[E_TH : E_TH + 3])

    def position_sigma_m(self) -> np.ndarray:
        return np.sqrt(np.diag(self.P)[E_P : E_P + 3])

    def converged(self) -> tuple[bool, str]:
        """Whether the estimate is good enough to arm on, with the reason when it is not."""
        if not self.aligned:
            return False, "estimator still aligning"
        s = np.degrees(self.attitude_sigma_rad())
        # At rest a tilt error and an accelerometer bias look alike (both tilt the measured specific
        # force), so the tilt variance settles near EKF2_ABIAS_INIT/g: the bound allows for that.
        if s[0] > 2.0 or s[1] > 2.0:
            return False, f"attitude not converged (tilt sigma {max(s[0], s[1]):.2f} deg > 2 deg)"
        if s[2] > 5.0:
            return False, f"heading not converged (sigma {s[2]:.1f} deg > 5 deg)"
        if not self.pos_valid:
            return False, "no GPS position fused yet"
        ps = self.position_sigma_m()
        if max(ps) > 1.0:
            return False, f"position not converged (sigma {max(ps):.2f} m > 1 m)"
        why = self.rejecting()
        if why:
            return False, f"estimate diverged: {why}"
        return True, ""
