"""The telemetry PX4 streams beyond the basics of :mod:`mavsitl.link.gcs`, by role.

=============================  =========  =========  ==============================================
message                        gcs (Hz)   api (Hz)   from
=============================  =========  =========  ==============================================
ESTIMATOR_STATUS               0.5        1          the estimator's health (flags, test ratios, 1σ)
ODOMETRY                       0          30         the estimate and its covariance diagonal
WIND_COV                       0.5        10         a wind estimate; the built-in EKF has none
HIGHRES_IMU                    0          50         the IMU, magnetometer and barometer samples
SCALED_IMU                     0          0          the same, raw, in mG / mrad/s / mgauss
VIBRATION                      0.1        0.5        the IMU's high-pass metrics, accel clipping
SERVO_OUTPUT_RAW               1          10         the motor commands as PWM (1000–2000 µs)
ACTUATOR_OUTPUT_STATUS         0          0          the same values, as floats
ATTITUDE_TARGET                2          10         the attitude controller's setpoint
POSITION_TARGET_LOCAL_NED      1.5        10         the position controller's setpoint
POSITION_TARGET_GLOBAL_INT     1          10         the same, geodetic
CAMERA_TRIGGER                 each       each       one per camera trigger (PX4: unlimited rate)
MOUNT_ORIENTATION              10         10         the gimbal a mission's DO_MOUNT_CONTROL set
=============================  =========  =========  ==============================================

The rates are PX4's ``configure_streams_to_default`` (src/modules/mavlink/mavlink_main.cpp): the
``gcs`` link is PX4 SITL's normal-mode instance, ``api`` its onboard-mode one; 0 is a stream PX4 does
not send on that mode, which SET_MESSAGE_INTERVAL or REQUEST_MESSAGE turns on.

Each builder fills the message as PX4's stream of the same name does (src/modules/mavlink/streams/)
and returns None where PX4 would send nothing, because the source does not exist here (no wind
estimator: no WIND_COV; no controller setpoint while disarmed; no sensor samples in a process
without a simulated world):

- ESTIMATOR_STATUS: flags = ESTIMATOR_STATUS_FLAGS of the estimator; vel_ratio = the GPS velocity
  test ratio, pos_horiz_ratio the GPS position's, pos_vert_ratio the barometer's, mag_ratio the
  heading's, hagl/tas 0 (no range finder, no airspeed); accuracies are the 1σ eph / epv.
- ODOMETRY: frame_id MAV_FRAME_LOCAL_NED, child_frame_id MAV_FRAME_LOCAL_NED with the velocity in
  NED, as PX4 ≥ 1.14 (EKF2 publishes vehicle_odometry with VELOCITY_FRAME_NED; PX4 ≤ 1.13 sent
  BODY_FRD with the velocity rotated into the body). Covariances: NaN except the diagonal of
  position, orientation and velocity, from the filter's P; quality 0 ("unset"), as EKF2 leaves it;
  reset_counter the estimator's horizontal + vertical + inertial resets; estimator_type AUTOPILOT.
- WIND_COV: PX4 sends it only when EKF2 estimates the wind (vehicle_wind is published with
  airspeed or drag fusion, off on a default multicopter); the built-in EKF estimates none, so
  nothing is sent: the simulated wind is the truth, which no autopilot knows. A vehicle with a
  ``wind_estimate()`` → (north, east m/s, var_north, var_east m²/s²) gets it sent.
- HIGHRES_IMU: accel and gyro of the last IMU sample minus the estimator's biases, the magnetometer
  (gauss), abs_pressure (hPa, MAVLink's unit), pressure_alt and temperature of the barometer;
  fields_updated has bits 0–5 always (PX4 sends on a new IMU sample), 6–8 when a magnetometer
  sample and 9, 11, 12 when a barometer sample arrived since this link's last HIGHRES_IMU; never
  bit 10 (no differential pressure).
- SCALED_IMU: the raw IMU sample in mG and mrad/s, the magnetometer in mgauss, truncated to int16 as
  PX4's casts do; temperature 0 ("not provided": the simulated IMU has no thermometer).
- VIBRATION: PX4's vehicle_imu_status metrics over every IMU sample: vibration_x = the filtered
  ‖ω × ω_prev‖ (coning, rad²/s²), vibration_y = the filtered ‖ω − ω_prev‖ (rad/s), vibration_z =
  the filtered ‖a − a_prev‖ (m/s²), each x ← 0.99·x + 0.01·new; clipping_0 = accel samples of the
  IMU at ≥ 0.999 of its range, summed over the axes, since start (PX4's clip limit).
- SERVO_OUTPUT_RAW / ACTUATOR_OUTPUT_STATUS: PX4 SITL's PWM outputs (PWM_MAIN_MIN 1000,
  PWM_MAIN_MAX 2000, PWM_MAIN_DIS 900): 1000 + 1000·u armed, 900 disarmed or terminated, 0 for a
  channel without a motor; ACTUATOR_OUTPUT_STATUS.active = the number of outputs.
- ATTITUDE_TARGET: q, body rates and thrust (normalized, PX4's ‖thrust_body‖) of the controller's
  last tick; type_mask 0 as PX4 sends it, or ATTITUDE_IGNORE while it flies body rates (the attitude
  loop open: PX4 publishes no attitude setpoint then).
- POSITION_TARGET_LOCAL_NED: frame LOCAL_NED, the trajectory setpoint's position, velocity and yaw
  with an IGNORE bit for each NaN (PX4's stream sets them the same way), the acceleration the
  velocity loop commanded; only while the position loop runs (PX4 publishes the setpoint only then).
- POSITION_TARGET_GLOBAL_INT: the same setpoint as latitude / longitude / AMSL altitude, frame
  MAV_FRAME_GLOBAL as PX4 ≥ 1.14; only with a horizontal position setpoint (PX4 needs a finite
  lat/lon).

- CAMERA_TRIGGER (PX4's streams/CAMERA_TRIGGER.hpp): time_usec = the trigger's time (simulated µs
  since start, PX4's hrt time in SITL), seq = the image index from 0 (camera_trigger's seq); one
  message per trigger as it happens (:func:`camera_trigger_messages`): each link remembers the
  triggers it sent and sends those it has not, in order (the last 256 are kept).
- MOUNT_ORIENTATION (streams/MOUNT_ORIENTATION.hpp): roll, pitch, yaw of the mount in degrees in the
  vehicle frame, yaw_absolute = wrap_2pi(heading + yaw) in degrees [0, 360); sent from the first
  time a mission commands the mount (PX4 sends it only with a gimbal running).
- SERVO_OUTPUT_RAW port 1 (:func:`servo_output_raw_aux`): the outputs DO_SET_SERVO set, as PX4 ≤ 1.13
  drove its AUX outputs from a mission (param1 0..5 → AUX 1..6); servo n+1 carries output n.

The camera, mount and servo state is the vehicle's ``payload`` (:class:`mavsitl.autopilot.payload.
Payload`); a vehicle without one sends none of them. :func:`payload_message` builds them for a link.

What is read of the autopilot is read here, read-only, through :func:`autopilot_view`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

_M = mavlink

# PX4's defaults (mavlink_main.cpp streams_mode_normal / streams_mode_onboard); 0: off, can be turned on.
EXTRA_RATES_HZ: dict[str, dict[int, float]] = {
    "gcs": {
        _M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 0.5,
        _M.MAVLINK_MSG_ID_ODOMETRY: 0.0,
        _M.MAVLINK_MSG_ID_WIND_COV: 0.5,
        _M.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0,
        _M.MAVLINK_MSG_ID_SCALED_IMU: 0.0,
        _M.MAVLINK_MSG_ID_VIBRATION: 0.1,
        _M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 1.0,
        _M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 0.0,
        _M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 2.0,
        _M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1.5,
        _M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: 1.0,
    },
    "api": {
        _M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
        _M.MAVLINK_MSG_ID_ODOMETRY: 30.0,
        _M.MAVLINK_MSG_ID_WIND_COV: 10.0,
        _M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
        _M.MAVLINK_MSG_ID_SCALED_IMU: 0.0,
        _M.MAVLINK_MSG_ID_VIBRATION: 0.5,
        _M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
        _M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 0.0,
        _M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
        _M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
        _M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: 10.0,
    },
}
EXTRA_IDS = frozenset(EXTRA_RATES_HZ["gcs"])
# The payload's stream: MOUNT_ORIENTATION at PX4's 10 Hz in normal and onboard modes (in phase with
# ATTITUDE's 10 Hz, so it costs no snapshot of its own). CAMERA_TRIGGER is no polled stream: PX4 sends
# it at "unlimited" rate, i.e. as each trigger happens, which :func:`camera_trigger_messages` gives a
# link on every service for the price of one attribute read (a 50 Hz stream would take a vehicle
# snapshot 50 times a second per link).
PAYLOAD_RATES_HZ: dict[str, dict[int, float]] = {
    "gcs": {_M.MAVLINK_MSG_ID_MOUNT_ORIENTATION: 10.0},
    "api": {_M.MAVLINK_MSG_ID_MOUNT_ORIENTATION: 10.0},
}
PAYLOAD_IDS = frozenset(PAYLOAD_RATES_HZ["gcs"])

G0_M_S2 = 9.80665  # PX4's CONSTANTS_ONE_G, the g of SCALED_IMU's milli-g
PWM_MIN_US, PWM_MAX_US, PWM_DISARMED_US = 1000, 2000, 900  # PX4 SITL's PWM_MAIN_MIN / MAX / DIS
CLIP_FRACTION = 0.999  # PX4Accelerometer: a sample at 0.999 of the range counts as clipped
VIBE_ALPHA = 0.01  # VehicleIMU's metric filter: x ← 0.99·x + 0.01·new
_NAN21 = (math.nan,) * 21

_HIGHRES_ACCEL_GYRO = 0b111111
_HIGHRES_MAG = 0b111 << 6
_HIGHRES_BARO = (1 << 9) | (1 << 11) | (1 << 12)

_PT = mavlink
_POS_IGNORE = (_PT.POSITION_TARGET_TYPEMASK_X_IGNORE, _PT.POSITION_TARGET_TYPEMASK_Y_IGNORE,
               _PT.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VEL_IGNORE = (_PT.POSITION_TARGET_TYPEMASK_VX_IGNORE, _PT.POSITION_TARGET_TYPEMASK_VY_IGNORE,
               _PT.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_ACC_IGNORE = (_PT.POSITION_TARGET_TYPEMASK_AX_IGNORE, _PT.POSITION_TARGET_TYPEMASK_AY_IGNORE,
               _PT.POSITION_TARGET_TYPEMASK_AZ_IGNORE)


# ---------------------------------------------------------------------------------------------------
# Sensors: what the IMU, magnetometer and barometer delivered, and PX4's vibration metrics over it.


class SensorTap:
    """The latest sensor samples and PX4's IMU metrics, fed with every block's readings.

    ``accel_range_m_s2``: the accelerometer's full scale (the clip limit is 0.999 of it); None: no
    clipping is counted. Hot path: one :meth:`feed` per 4 ms block, float arithmetic only.
    """

    __slots__ = ("imu", "mag", "baro", "mag_n", "baro_n", "accel_vibe", "gyro_vibe", "coning",
                 "clipping", "_clip", "_a", "_w", "_imu_t")

    def __init__(self, accel_range_m_s2: float | None = None) -> None:
        self.imu: Any = None
        self.mag: Any = None
        self.baro: Any = None
        self.mag_n = 0  # samples so far, so each link can tell a new one (HIGHRES_IMU fields_updated)
        self.baro_n = 0
        self.accel_vibe = 0.0
        self.gyro_vibe = 0.0
        self.coning = 0.0
        self.clipping = [0, 0, 0]  # per axis, since start
        self._clip = math.inf if accel_range_m_s2 is None else CLIP_FRACTION * float(accel_range_m_s2)
        self._a: tuple[float, float, float] | None = None
        self._w: tuple[float, float, float] | None = None
        self._imu_t = -1

    def feed(self, readings: Any) -> None:
        if readings is None:
            return
        imu = readings.imu
        # The engine repeats the last IMU sample when the IMU is slower than the block: count it once.
        if imu is not None and imu.t_us != self._imu_t:
            self._imu_t = imu.t_us
            self.imu = imu
            self._imu_metrics(imu)
        if readings.mag is not None:
            self.mag = readings.mag
            self.mag_n += 1
        if readings.baro is not None:
            self.baro = readings.baro
            self.baro_n += 1

    def _imu_metrics(self, imu: Any) -> None:
        ax, ay, az = imu.accel_frd_m_s2.tolist()
        wx, wy, wz = imu.gyro_frd_rad_s.tolist()
        a0, w0 = self._a, self._w
        if a0 is not None and w0 is not None:
            k = 1.0 - VIBE_ALPHA
            self.accel_vibe = k * self.accel_vibe + VIBE_ALPHA * math.sqrt(
                (ax - a0[0]) ** 2 + (ay - a0[1]) ** 2 + (az - a0[2]) ** 2)
            self.gyro_vibe = k * self.gyro_vibe + VIBE_ALPHA * math.sqrt(
                (wx - w0[0]) ** 2 + (wy - w0[1]) ** 2 + (wz - w0[2]) ** 2)
            cx = wy * w0[2] - wz * w0[1]
            cy = wz * w0[0] - wx * w0[2]
            cz = wx * w0[1] - wy * w0[0]
            self.coning = k * self.coning + VIBE_ALPHA * math.sqrt(cx * cx + cy * cy + cz * cz)
        self._a, self._w = (ax, ay, az), (wx, wy, wz)
        lim = self._clip
        if abs(ax) >= lim:
            self.clipping[0] += 1
        if abs(ay) >= lim:
            self.clipping[1] += 1
        if abs(az) >= lim:
            self.clipping[2] += 1


# ---------------------------------------------------------------------------------------------------
# The autopilot, read-only.


@dataclasses.dataclass(frozen=True, slots=True)
class AutopilotView:
    """What the streams read of the autopilot (None: the vehicle does not have it).

    ``control_mode``: the controller's mode (:data:`mavsitl.autopilot.control.CTRL_OFF` ...);
    ``trajectory_setpoint``: the S_* vector the controller flies (copy); ``diagnostics``: the
    controller's D_* vector (copy: attitude setpoint, rate setpoint, acceleration setpoint, thrust);
    ``max_thrust_N``: what a normalized thrust of 1 is; ``outputs``: u per output channel.
    """

    control_mode: int | None
    trajectory_setpoint: np.ndarray | None
    diagnostics: np.ndarray | None
    max_thrust_N: float | None
    outputs: np.ndarray | None
    armed: bool
    terminated: bool


def autopilot_view(vehicle: Any, *, armed: bool, terminated: bool) -> AutopilotView:
    """The autopilot's controller state, read through public accessors where they exist.

    The built-in autopilot (mavsitl.autopilot.autopilot.Autopilot) exposes ``controller`` (with its
    ``D`` diagnostics and ``max_thrust_N``), ``u``, ``control_mode`` and ``trajectory_setpoint()``;
    a vehicle without one of them (a test's fake) gets None for it, and its messages are not sent.
    """
    ctrl = getattr(vehicle, "controller", None)
    mode = getattr(vehicle, "control_mode", None)
    sp_fn = getattr(vehicle, "trajectory_setpoint", None)
    sp = sp_fn() if callable(sp_fn) else None
    diag = getattr(ctrl, "D", None)
    max_thrust = getattr(ctrl, "max_thrust_N", None)
    u = getattr(vehicle, "u", None)
    return AutopilotView(
        control_mode=None if mode is None else int(mode),
        trajectory_setpoint=None if sp is None else np.array(sp, dtype=float),
        diagnostics=None if diag is None else np.array(diag, dtype=float),
        max_thrust_N=None if max_thrust is None else float(max_thrust),
        outputs=None if u is None else np.array(u, dtype=float),
        armed=armed,
        terminated=terminated,
    )


# ---------------------------------------------------------------------------------------------------
# Builders.


def _i16(v: float) -> int:
    """A C cast of a float to int16 (toward zero), clamped where C would overflow."""
    if not math.isfinite(v):
        return 0
    return max(-32768, min(32767, int(v)))


def pwm_outputs(view: AutopilotView, n_channels: int = 16) -> list[int]:
    """PX4 SITL's PWM per output channel: 1000 + 1000·u armed, 900 disarmed or terminated, 0 unused."""
    u = view.outputs
    n = 0 if u is None else len(u)
    out = [0] * n_channels
    for i in range(min(n, n_channels)):
        if view.armed and not view.terminated:
            ui = float(u[i])
            ui = 0.0 if not math.isfinite(ui) else min(1.0, max(0.0, ui))
            out[i] = int(round(PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * ui))
        else:
            out[i] = PWM_DISARMED_US
    return out


def servo_output_raw(mav, t_us: int, view: AutopilotView):
    if view.outputs is None:
        return None
    pwm = pwm_outputs(view)
    return mav.servo_output_raw_encode(t_us & 0xFFFFFFFF, 0, *pwm)


def actuator_output_status(mav, t_us: int, view: AutopilotView):
    if view.outputs is None:
        return None
    n = min(len(view.outputs), 32)
    values = [float(v) for v in pwm_outputs(view, 32)]
    return mav.actuator_output_status_encode(t_us, n, values)


def estimator_status(mav, t_us: int, flags: int | None, ratios: dict[str, float],
                     accuracy: tuple[float, float, float, float] | None):
    if flags is None:
        return None
    eph, epv = (accuracy[0], accuracy[1]) if accuracy is not None else (math.nan, math.nan)
    return mav.estimator_status_encode(
        t_us, int(flags) & 0xFFFF,
        float(ratios.get("gps_vel", 0.0)), float(ratios.get("gps_pos", 0.0)),
        float(ratios.get("baro", 0.0)), float(ratios.get("heading", 0.0)),
        0.0, 0.0, float(eph), float(epv),
    )


def odometry(mav, t_us: int, p_ned, v_ned, q_wxyz, w_frd, ekf: Any):
    """ODOMETRY as PX4 ≥ 1.14 from the estimate (``ekf``: the filter with ``P`` and reset counters,
    None: covariances unknown)."""
    pose = list(_NAN21)
    vel = list(_NAN21)
    reset = 0
    if ekf is not None and getattr(ekf, "P", None) is not None:
        from mavsitl.autopilot.estimator import E_P, E_TH, E_V

        d = np.diag(ekf.P)
        for k, idx in enumerate((0, 6, 11)):  # the diagonal of the 6x6 upper triangle, row-major
            pose[idx] = float(d[E_P + k])
            vel[idx] = float(d[E_V + k])
        for k, idx in enumerate((15, 18, 20)):
            pose[idx] = float(d[E_TH + k])
        reset = (int(getattr(ekf, "reset_count_xy", 0)) + int(getattr(ekf, "reset_count_z", 0))
                 + int(getattr(ekf, "reset_count_inertial", 0))) & 0xFF
    return mav.odometry_encode(
        t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED,
        float(p_ned[0]), float(p_ned[1]), float(p_ned[2]),
        [float(c) for c in q_wxyz],
        float(v_ned[0]), float(v_ned[1]), float(v_ned[2]),
        float(w_frd[0]), float(w_frd[1]), float(w_frd[2]),
        pose, vel, reset, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0,
    )


def wind_cov(mav, t_us: int, vehicle: Any, alt_msl_m: float):
    """WIND_COV of the vehicle's wind estimate; None without one (as PX4 without vehicle_wind)."""
    fn = getattr(vehicle, "wind_estimate", None)
    est = fn() if callable(fn) else None
    if est is None:
        return None
    vn, ve, var_n, var_e = (float(v) for v in est)
    return mav.wind_cov_encode(t_us, vn, ve, 0.0, var_n + var_e, 0.0, float(alt_msl_m), 0.0, 0.0)


def highres_imu(mav, tap: SensorTap, seen: dict, ekf: Any):
    """HIGHRES_IMU of the latest samples; ``seen`` is the link's memory of the mag / baro samples it
    already reported (for fields_updated)."""
    imu = tap.imu
    if imu is None:
        return None
    a = np.asarray(imu.accel_frd_m_s2, dtype=float)
    w = np.asarray(imu.gyro_frd_rad_s, dtype=float)
    X = getattr(ekf, "X", None)
    if X is not None:
        from mavsitl.autopilot.estimator import X_BA, X_BG

        a = a - X[X_BA:X_BA + 3]
        w = w - X[X_BG:X_BG + 3]
    fields = _HIGHRES_ACCEL_GYRO
    if tap.mag_n != seen.get("mag", 0):
        fields |= _HIGHRES_MAG
    if tap.baro_n != seen.get("baro", 0):
        fields |= _HIGHRES_BARO
    seen["mag"], seen["baro"] = tap.mag_n, tap.baro_n
    m = tap.mag.field_frd_gauss if tap.mag is not None else (0.0, 0.0, 0.0)
    b = tap.baro
    p_hpa, alt, temp = (0.0, 0.0, 0.0) if b is None else (b.pressure_hPa, b.pressure_alt_m,
                                                          b.temperature_degC)
    return mav.highres_imu_encode(
        imu.t_us, float(a[0]), float(a[1]), float(a[2]), float(w[0]), float(w[1]), float(w[2]),
        float(m[0]), float(m[1]), float(m[2]), float(p_hpa), 0.0, float(alt), float(temp), fields, 0,
    )


def scaled_imu(mav, tap: SensorTap):
    imu, mag = tap.imu, tap.mag
    if imu is None and mag is None:
        return None
    t_ms = 0
    acc = gyr = (0, 0, 0)
    if imu is not None:
        t_ms = (imu.t_us // 1000) & 0xFFFFFFFF
        acc = tuple(_i16(v * 1000.0 / G0_M_S2) for v in imu.accel_frd_m_s2.tolist())
        gyr = tuple(_i16(v * 1000.0) for v in imu.gyro_frd_rad_s.tolist())
    mg = (0, 0, 0)
    if mag is not None:
        t_ms = t_ms or (mag.t_us // 1000) & 0xFFFFFFFF
        mg = tuple(_i16(v * 1000.0) for v in np.asarray(mag.field_frd_gauss, dtype=float).tolist())
    return mav.scaled_imu_encode(t_ms, *acc, *gyr, *mg, 0)


def vibration(mav, t_us: int, tap: SensorTap):
    if tap.imu is None:
        return None
    return mav.vibration_encode(t_us, tap.coning, tap.gyro_vibe, tap.accel_vibe,
                                sum(tap.clipping) & 0xFFFFFFFF, 0, 0)


def _flying_setpoint(view: AutopilotView) -> bool:
    from mavsitl.autopilot.control import CTRL_ATT, CTRL_POS, CTRL_RATE

    return view.control_mode in (CTRL_POS, CTRL_ATT, CTRL_RATE) and view.diagnostics is not None


def attitude_target(mav, t_ms: int, view: AutopilotView):
    from mavsitl.autopilot.control import CTRL_RATE, D_QSP, D_RATE_SP, D_THRUST_N

    if not _flying_setpoint(view) or view.max_thrust_N is None:
        return None
    D = view.diagnostics
    mask = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE if view.control_mode == CTRL_RATE else 0
    q = [float(c) for c in D[D_QSP:D_QSP + 4]]
    if not all(math.isfinite(c) for c in q) or not any(q):
        q = [1.0, 0.0, 0.0, 0.0]
        mask |= mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    r = D[D_RATE_SP:D_RATE_SP + 3]
    thrust = float(D[D_THRUST_N]) / view.max_thrust_N if view.max_thrust_N > 0 else 0.0
    return mav.attitude_target_encode(t_ms, mask, q, float(r[0]), float(r[1]), float(r[2]), thrust)


def _local_setpoint(view: AutopilotView):
    """(mask, p, v, a, yaw, yaw_rate) of the position loop's setpoint, or None when it does not run."""
    from mavsitl.autopilot.control import CTRL_POS, D_ACC_SP, S_ACC, S_POS, S_VEL, S_YAW, S_YAWRATE

    S = view.trajectory_setpoint
    if view.control_mode != CTRL_POS or S is None:
        return None
    p, v = S[S_POS:S_POS + 3], S[S_VEL:S_VEL + 3]
    D = view.diagnostics
    # The velocity loop's output (PX4's lpos_sp.acceleration) where the controller reports it.
    a = D[D_ACC_SP:D_ACC_SP + 3] if D is not None else S[S_ACC:S_ACC + 3]
    yaw, yaw_rate = float(S[S_YAW]), float(S[S_YAWRATE])
    mask = 0
    for vec, bits in ((p, _POS_IGNORE), (v, _VEL_IGNORE), (a, _ACC_IGNORE)):
        for k in range(3):
            if not math.isfinite(vec[k]):
                mask |= bits[k]
    if not math.isfinite(yaw):
        mask |= mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    if not math.isfinite(yaw_rate):
        mask |= mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    return mask, p, v, a, yaw, yaw_rate


def _f(v: float) -> float:
    return float(v)


def position_target_local_ned(mav, t_ms: int, view: AutopilotView):
    sp = _local_setpoint(view)
    if sp is None:
        return None
    mask, p, v, a, yaw, yaw_rate = sp
    return mav.position_target_local_ned_encode(
        t_ms, mavlink.MAV_FRAME_LOCAL_NED, mask, *map(_f, p), *map(_f, v), *map(_f, a), yaw, yaw_rate)


def position_target_global_int(mav, t_ms: int, view: AutopilotView, frame: Any):
    """``frame``: the :class:`mavsitl.geodesy.LocalFrame` of the local setpoint."""
    sp = _local_setpoint(view)
    if sp is None:
        return None
    mask, p, v, a, yaw, yaw_rate = sp
    if not (math.isfinite(p[0]) and math.isfinite(p[1])):
        return None
    d = float(p[2]) if math.isfinite(p[2]) else 0.0
    lat, lon, alt = frame.to_geodetic(float(p[0]), float(p[1]), d)
    if not math.isfinite(p[2]):
        alt = math.nan
    return mav.position_target_global_int_encode(
        t_ms, mavlink.MAV_FRAME_GLOBAL, mask, int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt),
        *map(_f, v), *map(_f, a), yaw, yaw_rate)


# ---------------------------------------------------------------------------------------------------
# The payload (camera, mount, servos of mavsitl.autopilot.payload).


def camera_trigger_messages(mav, vehicle: Any, seen: dict) -> list:
    """A CAMERA_TRIGGER per trigger this link (``seen``: its memory) has not sent, oldest first;
    [] at once when there is none (one attribute read: called on every service)."""
    payload = getattr(vehicle, "payload", None)
    if payload is None or payload.trigger_count == seen.get("camera_trigger", 0):
        return []
    new = payload.triggers_after(seen.get("camera_trigger", 0))
    # Count what was sent, not the index: the index can be reset (DO_TRIGGER_CONTROL) and repeat.
    seen["camera_trigger"] = payload.trigger_count
    return [mav.camera_trigger_encode(int(tr.t_us), int(tr.seq) & 0xFFFFFFFF) for tr in new]


def mount_orientation(mav, t_ms: int, payload: Any, q_nb_wxyz):
    if payload.mount_t_us is None:
        return None
    from mavsitl.autopilot.payload import vehicle_yaw_rad

    roll, pitch, yaw, yaw_abs = payload.mount_orientation_deg(vehicle_yaw_rad(q_nb_wxyz))
    return mav.mount_orientation_encode(t_ms, float(roll), float(pitch), float(yaw), float(yaw_abs))


def servo_output_raw_aux(mav, t_us: int, payload: Any):
    """SERVO_OUTPUT_RAW port 1 with the PWM DO_SET_SERVO set per output (0: never set), or None."""
    pwm_us = getattr(payload, "servo_pwm_us", None)
    if not pwm_us:
        return None
    out = [0] * 16
    for ch, v in pwm_us.items():
        if 0 <= ch < 16:
            out[ch] = max(0, min(0xFFFF, int(v)))
    return mav.servo_output_raw_encode(t_us & 0xFFFFFFFF, 1, *out)


def payload_message(msgid: int, mav, t_us: int, vehicle: Any, seen: dict, q_nb_wxyz):
    """The message of a :data:`PAYLOAD_IDS` stream for one link (``seen``: its memory), or None."""
    payload = getattr(vehicle, "payload", None)
    if payload is None:
        return None
    if msgid == _M.MAVLINK_MSG_ID_MOUNT_ORIENTATION:
        return mount_orientation(mav, (t_us // 1000) & 0xFFFFFFFF, payload, q_nb_wxyz)
    return None
