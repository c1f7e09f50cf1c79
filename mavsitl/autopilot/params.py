"""The built-in autopilot's parameters: PX4 names and meanings, typed, with units and ranges.

A parameter with a PX4 name has PX4's unit and meaning, so a ground station's PX4 metadata shows it in
range; mavsitl's own gains carry the prefix MSL_ (the rate loop's, whose unit is not PX4's). Every
parameter served is read by the autopilot (tests/test_params_served.py), so none is served for show.

The parameter set is a frozen dataclass (:class:`AutopilotParams`); a :class:`ParameterStore` holds the
current value and gives get/set by PX4 name for the ground-station parameter protocol. Every field
carries ``metadata`` with its unit, a one-line meaning and its range; ints stay ints (MAVLink
PARAM_VALUE sends them as INT32), floats as REAL32.

Navigation and limit parameters keep PX4's defaults. The control gains are in acceleration units
(as PX4 normalizes them by the hover thrust), so they do not depend on mass; the defaults of the
attitude and rate loops are derived from the airframe by :func:`default_params` (J, A, the motor's
time constant), which is how every preset flies without hand tuning.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from mavsitl.physics.airframe import Airframe


class ParamError(ValueError):
    """An unknown parameter name, a value of the wrong type, or a value out of range."""


def _p(default: Any, *, unit: str, doc: str, lo: float, hi: float) -> Any:
    return dataclasses.field(default=default, metadata={"unit": unit, "doc": doc, "min": lo, "max": hi})


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class AutopilotParams:
    """Defaults are PX4's (v1.14 multicopter) where a PX4 parameter of that name exists, except the failsafes
    that make a failure do out of the box what a user tests it for: COM_LOW_BAT_ACT 3 (PX4: 0, warning
    only), CA_FAILURE_MODE 1 (PX4: 0) and COM_ACT_FAIL_ACT from the airframe (PX4: 0), each doc says."""

    # Mission, takeoff, return ---------------------------------------------------------------------
    MIS_TAKEOFF_ALT: float = _p(2.5, unit="m", doc="takeoff altitude above home", lo=0.0, hi=1000.0)
    RTL_RETURN_ALT: float = _p(
        60.0, unit="m", doc="RTL: climb to this altitude above home before returning", lo=0.0, hi=1000.0
    )
    RTL_DESCEND_ALT: float = _p(
        30.0, unit="m", doc="RTL: descend to this altitude above home before landing", lo=0.0, hi=1000.0
    )
    RTL_LAND_DELAY: float = _p(
        0.0, unit="s", doc="RTL: hover over home this long before landing (-1: never)", lo=-1.0, hi=300.0
    )
    RTL_TYPE: int = _p(
        0,
        unit="1",
        doc="Return's destination: 0 the closest of home and the rally points, 1 the closest rally point "
        "(home without any), 2 home (PX4: a mission landing, no rally points), 3 as 0 (PX4: also a mission "
        "landing's start)",
        lo=0,
        hi=3,
    )
    # Geofence (PX4 navigator geofence_params) ------------------------------------------------------
    GF_ACTION: int = _p(
        2,
        unit="1",
        doc="geofence breach: 0 none (not checked), 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land",
        lo=0,
        hi=5,
    )
    GF_MAX_HOR_DIST: float = _p(
        0.0, unit="m", doc="geofence: horizontal distance from home not to exceed (0: off)", lo=0.0,
        hi=10000.0,
    )
    GF_MAX_VER_DIST: float = _p(
        0.0, unit="m", doc="geofence: height above home not to exceed (0: off)", lo=0.0, hi=10000.0
    )
    GF_PREDICT: int = _p(
        0, unit="1", doc="geofence: check the stopping point (v^2/2a ahead) instead of the position (0/1)",
        lo=0, hi=1,
    )
    NAV_ACC_RAD: float = _p(
        10.0, unit="m", doc="default horizontal acceptance radius of a waypoint", lo=0.05, hi=200.0
    )
    NAV_MC_ALT_RAD: float = _p(
        0.8, unit="m", doc="vertical acceptance radius of a waypoint", lo=0.05, hi=200.0
    )
    # Speeds and accelerations ----------------------------------------------------------------------
    MPC_XY_CRUISE: float = _p(
        5.0, unit="m/s", doc="horizontal cruise speed in missions and RTL", lo=0.5, hi=20.0
    )
    MPC_XY_VEL_MAX: float = _p(12.0, unit="m/s", doc="maximum horizontal speed", lo=0.5, hi=20.0)
    MPC_Z_VEL_MAX_UP: float = _p(3.0, unit="m/s", doc="maximum climb rate", lo=0.5, hi=8.0)
    MPC_Z_VEL_MAX_DN: float = _p(1.5, unit="m/s", doc="maximum descent rate", lo=0.5, hi=4.0)
    MPC_TKO_SPEED: float = _p(1.5, unit="m/s", doc="takeoff climb rate", lo=0.5, hi=5.0)
    MPC_LAND_SPEED: float = _p(
        0.7, unit="m/s", doc="landing descent rate (below MPC_LAND_ALT2)", lo=0.2, hi=2.0
    )
    MPC_LAND_ALT1: float = _p(
        10.0, unit="m", doc="land: start slowing from MPC_Z_VEL_MAX_DN below this", lo=0.0, hi=122.0
    )
    MPC_LAND_ALT2: float = _p(
        5.0, unit="m", doc="land: descend at MPC_LAND_SPEED below this", lo=0.0, hi=122.0
    )
    MPC_ACC_HOR: float = _p(
        3.0, unit="m/s^2", doc="horizontal acceleration of the trajectory", lo=1.0, hi=15.0
    )
    MPC_ACC_UP_MAX: float = _p(4.0, unit="m/s^2", doc="maximum upward acceleration", lo=1.0, hi=15.0)
    MPC_ACC_DOWN_MAX: float = _p(3.0, unit="m/s^2", doc="maximum downward acceleration", lo=1.0, hi=15.0)
    MPC_TILTMAX_AIR: float = _p(45.0, unit="deg", doc="maximum tilt in the air", lo=20.0, hi=89.0)
    MPC_THR_MIN: float = _p(
        0.12, unit="1", doc="minimum collective thrust in the air, fraction of maximum", lo=0.05, hi=1.0
    )
    # Manual flight (MANUAL_CONTROL sticks in POSCTL and ALTCTL) -----------------------------------
    MPC_VEL_MANUAL: float = _p(
        10.0, unit="m/s", doc="POSCTL: horizontal speed at full stick deflection", lo=1.0, hi=20.0
    )
    MPC_ACC_HOR_MAX: float = _p(
        5.0, unit="m/s^2", doc="POSCTL: horizontal acceleration of the stick velocity", lo=2.0, hi=15.0
    )
    MPC_MAN_TILT_MAX: float = _p(
        35.0, unit="deg", doc="ALTCTL: tilt at full stick deflection", lo=1.0, hi=89.0
    )
    MPC_MAN_Y_MAX: float = _p(
        150.0, unit="deg/s", doc="POSCTL/ALTCTL: yaw rate at full yaw stick", lo=0.0, hi=400.0
    )
    MPC_HOLD_DZ: float = _p(
        0.1, unit="1", doc="stick deadzone (fraction of full deflection) of every manual axis", lo=0.0, hi=0.9
    )
    MPC_XY_MAN_EXPO: float = _p(
        0.6, unit="1", doc="roll/pitch stick expo (0: linear, 1: cubic)", lo=0.0, hi=1.0
    )
    MPC_Z_MAN_EXPO: float = _p(0.6, unit="1", doc="throttle stick expo (0: linear, 1: cubic)", lo=0.0, hi=1.0)
    MPC_YAW_EXPO: float = _p(0.6, unit="1", doc="yaw stick expo (0: linear, 1: cubic)", lo=0.0, hi=1.0)
    COM_RC_LOSS_T: float = _p(
        0.5, unit="s", doc="manual control (stick) timeout: the RC-loss failsafe after this", lo=0.0, hi=35.0
    )
    COM_RC_OVERRIDE: int = _p(
        1,
        unit="1",
        doc="sticks take over (POSCTL) when deflected: bit 0 in auto modes, bit 1 in Offboard",
        lo=0,
        hi=3,
    )
    COM_RC_STICK_OV: float = _p(
        30.0, unit="%", doc="roll/pitch/yaw deflection that takes over from an auto mode", lo=5.0, hi=80.0
    )
    NAV_RCL_ACT: int = _p(
        2,
        unit="1",
        doc="RC-loss failsafe in POSCTL/ALTCTL flight: 0 none (centred sticks), 1 Hold, 2 Return, 3 Land",
        lo=0,
        hi=3,
    )
    # Position and velocity gains (acceleration units: independent of mass) -------------------------
    MPC_XY_P: float = _p(0.95, unit="1/s", doc="horizontal position error to velocity", lo=0.0, hi=2.0)
    MPC_Z_P: float = _p(1.0, unit="1/s", doc="vertical position error to velocity", lo=0.0, hi=1.5)
    MPC_XY_VEL_P_ACC: float = _p(1.8, unit="(m/s^2)/(m/s)", doc="horizontal velocity P", lo=1.2, hi=5.0)
    MPC_XY_VEL_I_ACC: float = _p(0.4, unit="(m/s^2)/m", doc="horizontal velocity I", lo=0.0, hi=60.0)
    MPC_XY_VEL_D_ACC: float = _p(0.2, unit="(m/s^2)/(m/s^2)", doc="horizontal velocity D", lo=0.1, hi=2.0)
    MPC_Z_VEL_P_ACC: float = _p(4.0, unit="(m/s^2)/(m/s)", doc="vertical velocity P", lo=2.0, hi=15.0)
    MPC_Z_VEL_I_ACC: float = _p(2.0, unit="(m/s^2)/m", doc="vertical velocity I", lo=0.2, hi=3.0)
    MPC_Z_VEL_D_ACC: float = _p(0.0, unit="(m/s^2)/(m/s^2)", doc="vertical velocity D", lo=0.0, hi=2.0)
    # Attitude and rate gains (defaults derived from the airframe, see default_params) --------------
    # The attitude gains have PX4's units and PX4's published ranges (MC_ROLL_P, MC_PITCH_P 0-12, MC_YAW_P
    # 0-5); the rate gains are mavsitl's own, hence MSL_ (angular acceleration per rate error, where PX4's
    # MC_ROLLRATE_P etc. are a normalized torque, 0.01-0.5). Both have airframe-derived defaults
    # (default_params, from the motor lag τ), so the ranges a store enforces are derived from the same τ
    # (derived_ranges): the ranges here are only the outer bounds.
    MC_ROLL_P: float = _p(6.5, unit="1/s", doc="roll angle error to roll rate", lo=0.0, hi=12.0)
    MC_PITCH_P: float = _p(6.5, unit="1/s", doc="pitch angle error to pitch rate", lo=0.0, hi=12.0)
    MC_YAW_P: float = _p(2.8, unit="1/s", doc="yaw angle error to yaw rate", lo=0.0, hi=5.0)
    MSL_ROLLRATE_P: float = _p(
        25.0, unit="1/s", doc="roll rate error to angular acceleration (torque = J·…)", lo=0.0, hi=500.0
    )
    MSL_PITCHRATE_P: float = _p(
        25.0, unit="1/s", doc="pitch rate error to angular acceleration", lo=0.0, hi=500.0
    )
    MSL_YAWRATE_P: float = _p(
        10.0, unit="1/s", doc="yaw rate error to angular acceleration", lo=0.0, hi=500.0
    )
    MSL_ROLLRATE_I: float = _p(10.0, unit="1/s^2", doc="roll rate integral gain", lo=0.0, hi=1000.0)
    MSL_PITCHRATE_I: float = _p(10.0, unit="1/s^2", doc="pitch rate integral gain", lo=0.0, hi=1000.0)
    MSL_YAWRATE_I: float = _p(5.0, unit="1/s^2", doc="yaw rate integral gain", lo=0.0, hi=1000.0)
    MC_ROLLRATE_MAX: float = _p(220.0, unit="deg/s", doc="maximum roll rate", lo=0.0, hi=1800.0)
    MC_PITCHRATE_MAX: float = _p(220.0, unit="deg/s", doc="maximum pitch rate", lo=0.0, hi=1800.0)
    MC_YAWRATE_MAX: float = _p(200.0, unit="deg/s", doc="maximum yaw rate", lo=0.0, hi=1800.0)
    # Commander -------------------------------------------------------------------------------------
    COM_DISARM_LAND: float = _p(
        2.0, unit="s", doc="disarm this long after landing (-1: never)", lo=-1.0, hi=20.0
    )
    COM_DISARM_PRFLT: float = _p(
        10.0, unit="s", doc="disarm if no takeoff this long after arming (-1: never)", lo=-1.0, hi=20.0
    )
    COM_OF_LOSS_T: float = _p(
        1.0, unit="s", doc="offboard setpoint timeout: leave Offboard for Hold", lo=0.0, hi=60.0
    )
    COM_POS_FS_EPH: float = _p(
        5.0, unit="m", doc="horizontal position accuracy beyond which the position is invalid (failsafe)",
        lo=0.0, hi=400.0,
    )
    COM_VEL_FS_EVH: float = _p(
        1.0, unit="m/s", doc="horizontal velocity accuracy beyond which the position is invalid (failsafe)",
        lo=0.0, hi=400.0,
    )
    COM_POS_FS_PROB: int = _p(
        30, unit="s", doc="maximum probation before a lost local position is valid again", lo=1, hi=100
    )
    COM_POS_FS_GAIN: int = _p(
        10, unit="1", doc="growth of the position probation per second of invalid position", lo=1, hi=100
    )
    COM_ARM_WO_GPS: int = _p(
        1, unit="1", doc="allow arming without GPS in modes that do not need it (0/1)", lo=0, hi=1
    )
    # Battery failsafe (PX4 lib/battery, commander) ----------------------------------------------------
    # PX4's ranges (lib/battery battery_params_common.c, v1.15 on). PX4 only documents that low > critical
    # > emergency (its ranges overlap: critical from 0.05, emergency up to 0.07); ParameterStore.set
    # enforces it, since a level that cannot be reached (emergency at or above critical) would skip an
    # action silently.
    BAT_LOW_THR: float = _p(
        0.15, unit="1", doc="remaining charge below which the battery is low (a warning)", lo=0.12, hi=0.4
    )
    BAT_CRIT_THR: float = _p(
        0.07, unit="1", doc="remaining charge below which the battery is critical (COM_LOW_BAT_ACT)",
        lo=0.05, hi=0.1,
    )
    BAT_EMERGEN_THR: float = _p(
        0.05, unit="1", doc="remaining charge below which the battery is an emergency (COM_LOW_BAT_ACT)",
        lo=0.03, hi=0.07,
    )
    COM_LOW_BAT_ACT: int = _p(
        3,
        unit="1",
        doc="battery failsafe: 0 warning, 2 Land, 3 Return at critical and Land at emergency "
        "(1: Return at both, PX4's hidden value); PX4's default 0, mavsitl's 3",
        lo=0,
        hi=3,
    )
    # Motor failure (PX4 failure detector, control allocator, commander) -------------------------------
    FD_ACT_EN: int = _p(1, unit="1", doc="detect a motor failure from the ESC telemetry (0/1)", lo=0, hi=1)
    FD_ACT_MOT_THR: float = _p(
        0.2, unit="1", doc="motor failure: judged only above this command", lo=0.0, hi=1.0
    )
    FD_ACT_MOT_C2T: float = _p(
        2.0, unit="A", doc="motor failure: a current below command × this (A at full command)", lo=0.0,
        hi=50.0,
    )
    FD_ACT_MOT_TOUT: int = _p(
        100, unit="ms", doc="motor failure: the undercurrent lasts this long", lo=10, hi=10000
    )
    CA_FAILURE_MODE: int = _p(
        1, unit="1", doc="a failed motor: 0 ignored, 1 the first removed from the allocation, if it failed "
        "alone (PX4's default 0)", lo=0, hi=1,
    )
    COM_ACT_FAIL_ACT: int = _p(
        0,
        unit="1",
        doc="motor failure failsafe: 0 warning, 1 Hold, 2 Land, 3 Return, 4 Terminate (PX4's default 0; "
        "mavsitl's: 2 where the other rotors keep rank 4 (hexa: yaw given up, octa), else 4)",
        lo=0,
        hi=4,
    )
    SYS_FAILURE_EN: int = _p(
        0, unit="1", doc="accept MAV_CMD_INJECT_FAILURE from a ground station (0/1), as PX4", lo=0, hi=1
    )
    # Estimator noise (1-sigma): EKF2_ names where PX4's meaning, MSL_EKF_ where mavsitl's own ---------------
    EKF2_GYR_NOISE: float = _p(
        1.0e-2, unit="rad/s", doc="gyro noise for covariance prediction (PX4: 0.015)", lo=1e-4, hi=1.0
    )
    EKF2_ACC_NOISE: float = _p(
        1.0e-1,
        unit="m/s^2",
        doc="accelerometer noise for covariance prediction (PX4: 0.35)",
        lo=1e-2,
        hi=10.0,
    )
    MSL_EKF_GB_NOISE: float = _p(
        1e-4,
        unit="rad/s^2/sqrt(Hz)",
        doc="mavsitl: gyro bias random walk density (PX4's EKF2_GYR_B_NOISE is a per-step σ/dt)",
        lo=0.0,
        hi=0.01,
    )
    MSL_EKF_AB_NOISE: float = _p(
        1e-2,
        unit="m/s^3/sqrt(Hz)",
        doc="mavsitl: accelerometer bias random walk density (PX4's EKF2_ACC_B_NOISE is a per-step σ/dt)",
        lo=0.0,
        hi=0.1,
    )
    EKF2_GPS_P_NOISE: float = _p(
        0.5, unit="m", doc="GPS position white noise (the fast part)", lo=0.01, hi=10.0
    )
    EKF2_GPS_V_NOISE: float = _p(0.1, unit="m/s", doc="GPS velocity noise (PX4: 0.3)", lo=0.01, hi=5.0)
    MSL_EKF_GPS_DRFT: float = _p(
        0.3, unit="m", doc="mavsitl: stationary sigma of the GPS position drift state", lo=0.0, hi=10.0
    )
    MSL_EKF_GPS_TAU: float = _p(
        60.0, unit="s", doc="mavsitl: correlation time of the GPS position drift", lo=1.0, hi=3600.0
    )
    EKF2_BARO_NOISE: float = _p(0.3, unit="m", doc="barometric height noise (PX4: 3.5)", lo=0.01, hi=15.0)
    MSL_EKF_BAR_DRFT: float = _p(
        0.5, unit="m", doc="mavsitl: stationary sigma of the baro height drift state", lo=0.0, hi=10.0
    )
    MSL_EKF_BAR_TAU: float = _p(
        300.0, unit="s", doc="mavsitl: correlation time of the baro drift", lo=1.0, hi=3600.0
    )
    EKF2_GPS_P_GATE: float = _p(
        5.0, unit="SD", doc="GPS position innovation gate (beyond it the sample is rejected)", lo=1.0,
        hi=100.0,
    )
    EKF2_GPS_V_GATE: float = _p(
        5.0, unit="SD", doc="GPS velocity innovation gate (beyond it the sample is rejected)", lo=1.0,
        hi=100.0,
    )
    EKF2_BARO_GATE: float = _p(
        5.0, unit="SD", doc="barometric height innovation gate (beyond it the sample is rejected)", lo=1.0,
        hi=100.0,
    )
    EKF2_NOAID_TOUT: int = _p(
        5_000_000, unit="us", doc="dead reckoning this long (no GPS fused) makes the position invalid",
        lo=500_000, hi=10_000_000,
    )
    EKF2_GPS_DELAY: float = _p(
        10.0, unit="ms", doc="GPS measurement delay (PX4 SITL sets 10 ms)", lo=0.0, hi=300.0
    )
    EKF2_BARO_DELAY: float = _p(0.0, unit="ms", doc="barometer measurement delay", lo=0.0, hi=300.0)
    EKF2_MAG_NOISE: float = _p(
        0.01, unit="gauss", doc="magnetometer noise per axis (PX4: 0.05)", lo=0.001, hi=1.0
    )
    EKF2_ABIAS_INIT: float = _p(
        0.2, unit="m/s^2", doc="initial accelerometer bias uncertainty", lo=0.0, hi=0.5
    )
    EKF2_GBIAS_INIT: float = _p(0.1, unit="rad/s", doc="initial gyro bias uncertainty", lo=0.0, hi=0.2)


# Names mavsitl once served: a file or a scenario that still sets one is told what became of it.
RETIRED_PARAMS: dict[str, str] = {
    **{f"MC_{axis}RATE_{k}": f"renamed MSL_{axis}RATE_{k}: mavsitl's rate gain is an angular acceleration "
       f"per rate error, not PX4's normalized torque gain, so it no longer carries PX4's name"
       for axis in ("ROLL", "PITCH", "YAW") for k in ("P", "I")},
    "MIS_YAW_TMT": "no longer served: mavsitl's navigator never waited for the heading",
    "MPC_IDLE_TAKEOFF": "no longer served: nothing in mavsitl read it",
    # PX4's EKF2_*_B_NOISE is a per-step σ/dt (its variance grows with the filter's rate); mavsitl's is a
    # density. The drift states are mavsitl's own. Neither may carry a PX4 name with another meaning.
    **{old: f"renamed {new}: mavsitl's own {what}, not PX4's" for old, new, what in (
        ("EKF2_GYR_B_NOISE", "MSL_EKF_GB_NOISE", "gyro bias random-walk density"),
        ("EKF2_ACC_B_NOISE", "MSL_EKF_AB_NOISE", "accelerometer bias random-walk density"),
        ("EKF2_GPS_DRIFT", "MSL_EKF_GPS_DRFT", "GPS drift state sigma"),
        ("EKF2_GPS_DRIFT_T", "MSL_EKF_GPS_TAU", "GPS drift correlation time"),
        ("EKF2_BARO_DRIFT", "MSL_EKF_BAR_DRFT", "baro drift state sigma"),
        ("EKF2_BARO_DRFT_T", "MSL_EKF_BAR_TAU", "baro drift correlation time"),
    )},
}


def unknown_param_message(name: str) -> str:
    """"unknown parameter 'X'", and what became of it if mavsitl once served it."""
    why = RETIRED_PARAMS.get(name)
    return f"unknown parameter {name!r}" + (f" ({why})" if why else "")


def _meta(name: str) -> dataclasses.Field:
    for f in dataclasses.fields(AutopilotParams):
        if f.name == name:
            return f
    raise ParamError(unknown_param_message(name))


@dataclasses.dataclass(frozen=True, slots=True)
class ParamInfo:
    name: str
    type: type
    default: float | int
    unit: str
    doc: str
    min: float
    max: float


def param_info() -> list[ParamInfo]:
    """Every parameter with its type, PX4-default, unit, meaning and range, in a stable order."""
    return [
        ParamInfo(
            f.name,
            int if isinstance(f.default, int) else float,
            f.default,
            f.metadata["unit"],
            f.metadata["doc"],
            f.metadata["min"],
            f.metadata["max"],
        )
        for f in dataclasses.fields(AutopilotParams)
    ]


def motor_time_constant_s(airframe: Airframe, level: str) -> float:
    """The rotor speed's small-signal time constant at hover (MavFull: eq. 31 linearized at Ω_0)."""
    om0 = airframe.hover_rotor_speed_rad_s
    if level == "full":
        m = airframe.motor
        damping = m.torque_constant_N_m_A * m.back_emf_constant_V_s_rad / m.resistance_ohm
        return airframe.rotor_inertia / (damping + 2.0 * airframe.drag_coeff_N_m_s2 * om0)
    if level == "simple":
        return airframe.motor.lag_time_constant_s
    return 0.0


def default_params(airframe: Airframe, level: str | None = None) -> AutopilotParams:
    """PX4's defaults, with the attitude and rate gains derived from the airframe.

    The rate loop is a P+I on angular acceleration, so its torque gain is J·k and the loop bandwidth
    is k whatever the inertia. The actuator (rotor speed) lag τ limits it: k = 0.35/τ keeps the phase
    margin near 60°, capped at 25 rad/s for fast motors. The attitude loop closes at a quarter of the
    rate bandwidth and yaw (drag-torque limited, d ≪ b·l) at a third of roll's.

    The I gains keep one shape, ki/kp² = 0.5/k_rate (roll's), on every axis. On a body without rate
    damping the integral of a step's rate error must come back to zero, so a PI loop overshoots by
    about ki/kp²: an I gain scaled like kp (ki ∝ k instead of k²) made the slower yaw loop overshoot
    a rate step by 9 % for 4 s on the Pelican; with the shape kept it is 3 %, settled in 1 s.
    """
    level = level or airframe.model
    tau = motor_time_constant_s(airframe, level)
    k_rate = min(25.0, 0.55 / tau) if tau > 0 else 25.0
    k_att = k_rate / 3.2
    # The yaw authority relative to inertia: Jz / (max yaw torque) against roll's.
    A = airframe.actuation_matrix
    om_max2 = float(airframe.max_rotor_speed_rad_s) ** 2
    J = np.diag(np.asarray(airframe.inertia_kg_m2, dtype=float))
    yaw_acc = np.abs(A[3]).sum() * om_max2 / 2.0 / J[2]
    roll_acc = np.abs(A[1]).sum() * om_max2 / 2.0 / J[0]
    k_yaw_rate = k_rate * min(1.0, max(0.3, math.sqrt(yaw_acc / roll_acc)))
    return AutopilotParams(
        COM_ACT_FAIL_ACT=2 if survives_one_motor(airframe) else 4,
        MSL_ROLLRATE_P=round(k_rate, 4),
        MSL_PITCHRATE_P=round(k_rate, 4),
        MSL_YAWRATE_P=round(k_yaw_rate * 0.6, 4),
        MSL_ROLLRATE_I=round(k_rate * 0.5, 4),
        MSL_PITCHRATE_I=round(k_rate * 0.5, 4),
        MSL_YAWRATE_I=round(0.5 * (k_yaw_rate * 0.6) ** 2 / k_rate, 4),
        MC_ROLL_P=round(k_att, 4),
        MC_PITCH_P=round(k_att, 4),
        MC_YAW_P=round(min(2.8, k_att / 2), 4),
    )


def survives_one_motor(airframe: Airframe) -> bool:
    """Whether, with any one motor gone, the other rotors' columns of A still have rank 4.

    A rank test only, not controllability under the thrust bounds 0 ≤ Ω² ≤ Ω_max²: rank 4 says thrust and
    the three torques are still independent directions, not that every wrench near hover can be given.
    Octas pass and do hold every axis. A PNPNPN hexa passes but does not: without one rotor it balances
    yaw only at the edge of its range (Du, Quan & Cai 2015), so the allocation gives up yaw (last_code 1)
    while thrust, roll and pitch are met; it still lands under control, slowly yawing, which is why it
    chooses Land. A quad fails the test (three rotors: rank 3), and PX4 has no controller that gives up
    yaw in mainline, so its honest answer is to terminate. Used to choose COM_ACT_FAIL_ACT's default.
    """
    A = airframe.actuation_matrix
    return all(np.linalg.matrix_rank(np.delete(A, i, axis=1)) == 4 for i in range(A.shape[1]))


# The gains whose defaults default_params derives from the airframe, and the range kept around the
# default, as fractions of it. Measured on the Pelican (τ ≈ 22 ms, k_rate = 25 1/s): the rate loop is
# stable with the other gains at their defaults from 10 to 35 1/s, i.e. 0.4-1.4 × the default. Since
# every loop's bandwidth scales with k_rate = 0.55/τ, so do its limits: above 1.4 × the motor lag leaves
# under 30° of phase margin, below 0.4 × the default I gain (the same ki/kp² shape) makes the PI loop
# oscillate (2.5 1/s on the Pelican: ±70° of roll). The attitude gains keep the same band (below 0.4 ×
# the position loop drives them into a limit cycle: ±38° on the Pelican at 1 1/s), inside PX4's
# published ranges. The I gains may be 0 (PX4 allows it: P only) up to 2.4 × the default (30 1/s² at
# 12.5 on the Pelican, measured with the commit that introduced the ranges).
DERIVED_P_BAND = (0.4, 1.4)
DERIVED_I_BAND = (0.0, 2.4)
_DERIVED_P = ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P", "MSL_ROLLRATE_P", "MSL_PITCHRATE_P", "MSL_YAWRATE_P")
_DERIVED_I = ("MSL_ROLLRATE_I", "MSL_PITCHRATE_I", "MSL_YAWRATE_I")


def derived_ranges(defaults: AutopilotParams) -> dict[str, tuple[float, float]]:
    """The ranges of the airframe-derived gains around their defaults (DERIVED_P_BAND, DERIVED_I_BAND),
    within the outer bounds of AutopilotParams' metadata (PX4's published ranges for PX4's gains).
    Rounded outwards to 4 decimals, so that the default is always inside."""
    out = {}
    for names, (a, b) in ((_DERIVED_P, DERIVED_P_BAND), (_DERIVED_I, DERIVED_I_BAND)):
        for name in names:
            f = _meta(name)
            d = float(getattr(defaults, name))
            lo = max(f.metadata["min"], math.floor(a * d * 1e4) / 1e4)
            hi = min(f.metadata["max"], math.ceil(b * d * 1e4) / 1e4)
            out[name] = (min(lo, d), max(hi, d))
    return out


class ParameterStore:
    """The current parameter values; get/set by PX4 name with type and range checks.

    The airframe-derived gains' ranges come from ``defaults`` (default_params of the airframe; the
    initial values when not given), see derived_ranges."""

    def __init__(self, params: AutopilotParams, defaults: AutopilotParams | None = None) -> None:
        self._values = params
        self._names = [f.name for f in dataclasses.fields(AutopilotParams)]
        self._ranges = derived_ranges(defaults if defaults is not None else params)
        self.version = 0  # incremented on every change, so users can cache derived values

    def range_of(self, name: str) -> tuple[float, float]:
        """The (min, max) this store accepts for the parameter."""
        r = self._ranges.get(name)
        if r is not None:
            return r
        f = _meta(name)
        return f.metadata["min"], f.metadata["max"]

    @property
    def values(self) -> AutopilotParams:
        return self._values

    def names(self) -> list[str]:
        return list(self._names)

    def __contains__(self, name: str) -> bool:
        return name in self._names

    def get(self, name: str) -> float | int:
        if name not in self._names:
            raise ParamError(unknown_param_message(name))
        return getattr(self._values, name)

    def set_many(self, values) -> None:
        """Set several parameters (a mapping name → value) as one change: the battery thresholds' order
        is checked on the result, so a table may move them in any order. Nothing is set on a ParamError."""
        trial = ParameterStore(self._values)
        trial._ranges = self._ranges
        for name, value in values.items():
            trial._set(name, value, check_order=False)
        _check_battery_order(trial._values)
        self._values = trial._values
        self.version += 1

    def set(self, name: str, value: float | int, *, check_order: bool = True) -> float | int:
        """Set one parameter; returns the stored value (ints stay ints). Raises ParamError, also when
        a battery threshold would not stay between its neighbours (BAT_LOW_THR > BAT_CRIT_THR >
        BAT_EMERGEN_THR): one at a time, as a ground station sets them, the order of the sets matters.
        A table set entry by entry passes ``check_order=False`` and calls :meth:`check_order` last."""
        return self._set(name, value, check_order=check_order)

    def check_order(self) -> None:
        """ParamError unless BAT_LOW_THR > BAT_CRIT_THR > BAT_EMERGEN_THR (after a table's sets)."""
        _check_battery_order(self._values)

    def _set(self, name: str, value: float | int, *, check_order: bool) -> float | int:
        f = _meta(name)
        is_int = isinstance(f.default, int)
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
            raise ParamError(f"parameter {name}: expected a number, got {value!r}")
        if is_int:
            if float(value) != int(value):
                raise ParamError(f"parameter {name}: expected an integer, got {value!r}")
            v: float | int = int(value)
        else:
            v = float(value)
        lo, hi = self.range_of(name)
        if not math.isfinite(v) or not (lo <= v <= hi):
            raise ParamError(f"parameter {name}: {v!r} is out of range [{lo:g}, {hi:g}] {f.metadata['unit']}")
        if check_order and name in _BATTERY_THRESHOLDS:
            _check_battery_order(dataclasses.replace(self._values, **{name: v}))
        self._values = dataclasses.replace(self._values, **{name: v})
        self.version += 1
        return v


# Highest first: each must stay above the next (PX4's "has to be higher than the critical threshold").
_BATTERY_THRESHOLDS = ("BAT_LOW_THR", "BAT_CRIT_THR", "BAT_EMERGEN_THR")


def _check_battery_order(p: AutopilotParams) -> None:
    for upper, lower in zip(_BATTERY_THRESHOLDS, _BATTERY_THRESHOLDS[1:], strict=False):
        hi, lo = getattr(p, upper), getattr(p, lower)
        if not hi > lo:
            raise ParamError(
                f"parameters {upper} ({hi:g}) and {lower} ({lo:g}): {upper} must be above {lower}"
            )
