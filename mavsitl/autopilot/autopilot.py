"""The built-in autopilot: commander (arming, modes, landed detection), navigator, missions, offboard.

System state:  armed, flight mode, landed state, navigation task, mission pointer, estimator and
               controller states.
System input:  every 4 ms tick ``update(t_us, readings, truth=None)``: the sensor samples new at t
               (:class:`~mavsitl.sensors.samples.SensorReadings`), optionally the ground truth
               (``p_ned_m``, ``v_ned_m_s``, ``a_ned_m_s2``, ``q_nb_wxyz``, ``w_frd_rad_s``) to fly on
               instead of the estimate; between ticks, commands (:meth:`Autopilot.arm`, ...), each
               answered by a :class:`CommandResult` ``(accepted, reason)``.
System output: motor commands u ∈ [0, 1] per output channel (PX4 order); :attr:`Autopilot.status`;
               :meth:`Autopilot.pop_events` (STATUSTEXT-style messages with MAV_SEVERITY).
Parameters:    the airframe, :class:`~mavsitl.autopilot.params.AutopilotParams` (PX4 names), the home
               (origin of the local NED frame, where the vehicle is powered up), the model level.

Behaviour follows PX4 where a ground station can see it: takeoff climbs to MIS_TAKEOFF_ALT (or the
commanded altitude) and then holds (AUTO.LOITER); Return climbs to RTL_RETURN_ALT, flies home and
lands; a finished mission loiters; Offboard needs a setpoint stream to be entered and is left for
Hold when it stops for COM_OF_LOSS_T (setpoints: position / velocity / acceleration, attitude +
thrust, or body rates + thrust); the vehicle disarms COM_DISARM_LAND after touchdown and
COM_DISARM_PRFLT after arming without taking off.

Manual flight (:meth:`Autopilot.manual_control`, MANUAL_CONTROL from a QGroundControl joystick):
POSCTL flies the sticks as a horizontal velocity and holds position when they are centred, ALTCTL
as a tilt; in both the throttle is a climb rate (centre: hold altitude) and the yaw stick a yaw
rate (see :meth:`Autopilot._manual_setpoint`). Sticks moved beyond COM_RC_STICK_OV in an auto mode
take over in POSCTL (COM_RC_OVERRIDE). Sticks silent for COM_RC_LOSS_T in POSCTL/ALTCTL flight
trigger the RC-loss failsafe NAV_RCL_ACT (PX4's default: Return). Without any stick input ever,
POSCTL and ALTCTL are still accepted and hold (the sticks count as centred) — PX4 would refuse them
without RC; once a joystick was there and went silent, they are refused until it is back. MANUAL
(stabilized) is not flown.

Failures (PX4's failure detector and failsafes, see :mod:`mavsitl.autopilot.failsafe`): a battery
reading below BAT_LOW_THR warns, below BAT_CRIT_THR / BAT_EMERGEN_THR acts per COM_LOW_BAT_ACT; a motor
found failed from the ESC telemetry is reported, taken out of the allocation (CA_FAILURE_MODE 1: as in
PX4 only the first failed motor, and only if it failed alone) and acted on per COM_ACT_FAIL_ACT (Hold,
Land, Return or flight termination: every output 0). A failsafe acts once per level or failure and only
if worse than the one in force; a Return is not started over a landing or a return (a warning instead);
an accepted mode switch of the pilot ends it, as in PX4. Texts as PX4's: "<cause>: switching to
<action>" (its event; mavsitl has no events interface, so this is a STATUSTEXT too), then the
STATUSTEXT "Failsafe activated"; a cause that changes nothing gets only its warning text. The geofence
(GF_ACTION, GF_MAX_HOR_DIST, GF_MAX_VER_DIST, GF_PREDICT) and Return's destination among home and the
rally points (RTL_TYPE): :mod:`mavsitl.autopilot.geofence`, given by :meth:`Autopilot.set_geofence`.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavsitl import mission as missionlib
from mavsitl.autopilot import control as C
from mavsitl.autopilot.control import Controller
from mavsitl.autopilot.estimator import EKF_HEALTHY, Ekf, Estimate
from mavsitl.autopilot.failsafe import (
    CHARGE_CRITICAL,
    CHARGE_EMERGENCY,
    CHARGE_LOW,
    CHARGE_OK,
    BatteryMonitor,
    BatteryReading,
    EscReading,
    MotorFailureDetector,
)
from mavsitl.autopilot.geofence import FenceMonitor, return_destination
from mavsitl.autopilot.modes import FlightMode
from mavsitl.autopilot.params import AutopilotParams, ParameterStore, default_params
from mavsitl.autopilot.payload import Payload
from mavsitl.autopilot.trajectory import Segment
from mavsitl.geodesy import Home, LocalFrame
from mavsitl.mission import MissionError, MissionItem
from mavsitl.physics.airframe import Airframe

SEV_INFO = mavlink.MAV_SEVERITY_INFO
SEV_NOTICE = mavlink.MAV_SEVERITY_NOTICE
SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
SEV_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL
SEV_EMERGENCY = mavlink.MAV_SEVERITY_EMERGENCY

LAND_DETECT_PERIOD_US = 100_000
# PX4 commander's local position validity (check_posvel_validity, estimatorChecks.cpp checkPosVelValidity):
# hysteresis in level and time. Once valid, the position stays valid until its accuracy is worse than
# POSVEL_RELAX_FACTOR × COM_POS_FS_EPH (COM_VEL_FS_EVH); once invalid it is valid again only when better
# than the limit itself for a probation period. The probation starts at POSVEL_PROBATION_MIN, grows
# COM_POS_FS_GAIN times as fast as time passes while invalid and shrinks as time passes while valid,
# within [POSVEL_PROBATION_MIN, COM_POS_FS_PROB], and is the minimum again while landed (PX4's commander
# before v1.14; v1.14 keeps the 2.5 and a fixed 1 s).
POSVEL_RELAX_FACTOR = 2.5
_RELAXED = f"{POSVEL_RELAX_FACTOR:g} × "  # in the reasons, once valid
POSVEL_PROBATION_MIN_US = 1_000_000
# mavsitl: after a reset of a runaway inertial solution (a GPS reset while the GPS velocity was rejected
# too, or a bad-vertical-accel height reset), a vehicle that does not move while its thrust is not its
# weight is held by the ground: the land detector takes it as ground contact in any mode for this long
# after the reset, so that the vehicle lands and disarms (COM_DISARM_LAND) instead of fighting the
# ground on a doubtful estimate.
INERTIAL_RESET_GROUND_WINDOW_US = 10_000_000
GROUND_THRUST_MISMATCH = 0.3  # |thrust − weight| beyond this fraction of the weight, not moving
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming/disarming (PX4)

# PX4's failsafe actions by severity (FailsafeBase::Action order), under the names its user messages
# give them: a failsafe acts only if it is worse than the one in force, which an accepted mode switch
# of the pilot or a disarm ends (a termination never ends).
_ACTION_RANK = {"Hold": 1, "Return": 2, "Land": 3, "Terminate": 4}

_FAILSAFE_ACTION_OF_MODE = {
    FlightMode.AUTO_LOITER: "Hold",
    FlightMode.AUTO_RTL: "Return",
    FlightMode.AUTO_LAND: "Land",
}

_MANUAL_MODES = frozenset({FlightMode.POSCTL, FlightMode.ALTCTL})
_POSITION_MODES = frozenset(
    {
        FlightMode.POSCTL,
        FlightMode.AUTO_TAKEOFF,
        FlightMode.AUTO_LOITER,
        FlightMode.AUTO_MISSION,
        FlightMode.AUTO_RTL,
        FlightMode.AUTO_LAND,
        FlightMode.OFFBOARD,
        FlightMode.AUTO_READY,
    }
)


class CommandResult(NamedTuple):
    accepted: bool
    reason: str = ""


@dataclasses.dataclass(frozen=True, slots=True)
class Event:
    t_us: int
    severity: int  # MAV_SEVERITY_*
    text: str


@dataclasses.dataclass(frozen=True, slots=True)
class OffboardSetpoint:
    """An offboard setpoint (PX4 trajectory semantics; None/NaN components are not controlled).

    Position and velocity and acceleration are NED. An attitude setpoint (with ``thrust`` and an
    optional ``yaw_rate_rad_s`` feed-forward) takes precedence over them; body rates
    ``rates_frd_rad_s`` (FRD, rad/s; a NaN component is held at 0, as PX4's rate controller does)
    with ``thrust`` come next: SET_ATTITUDE_TARGET with the attitude ignored. Both need a finite
    thrust, or NaN (SET_ATTITUDE_TARGET's THROTTLE_IGNORE): the last such setpoint's.

    ``thrust`` is PX4's normalized thrust: the collective as a fraction in [0, 1] of the rotors'
    maximum (``Controller.max_thrust_N``, every rotor at Ω_max), the scale :attr:`Status.thrust`
    (VFR_HUD throttle) reports in. Hover is ``weight_N / max_thrust_N``. The controller then clamps
    the collective to 0.9 of the maximum (``G[G_THR_MAX]``) to keep attitude authority: a thrust
    above 0.9 flies, and is reported, as 0.9.
    """

    position_ned_m: tuple[float, float, float] | None = None
    velocity_ned_m_s: tuple[float, float, float] | None = None
    acceleration_ned_m_s2: tuple[float, float, float] | None = None
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    attitude_q_nb_wxyz: tuple[float, float, float, float] | None = None
    thrust: float = math.nan
    rates_frd_rad_s: tuple[float, float, float] | None = None


@dataclasses.dataclass(frozen=True, slots=True)
class ManualInput:
    """The last MANUAL_CONTROL sticks (PX4 semantics) and the tick at which they arrived."""

    pitch: float  # [-1, 1], forward +
    roll: float  # [-1, 1], right +
    throttle: float  # [0, 1], 0.5 = centre (hold altitude)
    yaw: float  # [-1, 1], right (clockwise seen from above) +
    t_us: int


class MissionState(enum.IntEnum):
    NO_MISSION = mavlink.MISSION_STATE_NO_MISSION
    NOT_STARTED = mavlink.MISSION_STATE_NOT_STARTED
    ACTIVE = mavlink.MISSION_STATE_ACTIVE
    PAUSED = mavlink.MISSION_STATE_PAUSED
    COMPLETE = mavlink.MISSION_STATE_COMPLETE


@dataclasses.dataclass(frozen=True, slots=True)
class SensorHealth:
    imu: bool
    mag: bool
    baro: bool
    gps: bool
    gps_fix_type: int
    gps_satellites: int
    gps_eph_m: float
    gps_epv_m: float


@dataclasses.dataclass(frozen=True, slots=True)
class Status:
    """A snapshot for telemetry (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, MISSION_CURRENT, ...)."""

    t_us: int
    armed: bool
    mode: FlightMode
    mode_name: str
    custom_mode: int
    landed_state: int  # MAV_LANDED_STATE_*
    mission_count: int
    mission_current: int
    mission_reached: int  # last reached seq, -1 if none
    mission_reached_count: int  # +1 at every reach (a DO_JUMP that reaches an item again counts again)
    mission_state: MissionState
    home: Home  # geodetic home (set at arming)
    home_ned_m: tuple[float, float, float]
    p_ned_m: tuple[float, float, float]
    v_ned_m_s: tuple[float, float, float]
    q_nb_wxyz: tuple[float, float, float, float]
    w_frd_rad_s: tuple[float, float, float]
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    alt_rel_m: float
    heading_deg: float
    estimate_valid: bool
    estimate_converged: bool
    prearm_ok: bool
    prearm_reason: str
    sensors: SensorHealth
    thrust: float  # commanded collective, fraction of the rotors' maximum (OffboardSetpoint.thrust's scale)
    cruise_speed_m_s: float
    # What the autopilot's power module last measured (NaN, NaN, -1 without a battery reading).
    battery_voltage_V: float
    battery_current_A: float
    battery_remaining_pct: int
    manual_input: bool  # MANUAL_CONTROL sticks received within COM_RC_LOSS_T
    # The estimator's health as PX4 reports it in ESTIMATOR_STATUS: MAVLink ESTIMATOR_STATUS_FLAGS, the
    # innovation test ratios (> 1: rejected) and the 1σ accuracies (eph, epv m; evh, evv m/s).
    estimator_flags: int = 0
    estimator_test_ratios: tuple[tuple[str, float], ...] = ()
    estimator_accuracy: tuple[float, float, float, float] = (math.nan, math.nan, math.nan, math.nan)
    local_position_valid: bool = True
    battery_warning: int = 1  # MAV_BATTERY_CHARGE_STATE, latched upwards while armed (1 OK, also: no battery)
    motor_failure_mask: int = 0  # bit i: output channel i + 1 failed (PX4 failure_detector_status)
    flight_terminated: bool = False  # PX4's flight termination: every output 0 until restart
    # PX4's vehicle_status.failsafe: armed with a failsafe action (Hold, Return, Land, a descent without
    # position, Terminate) in force; a warning only, or a pilot who took over, is not one. HEARTBEAT
    # then says MAV_STATE_CRITICAL.
    failsafe: bool = False
    # The geofence (mavsitl.autopilot.geofence): None while none is enforced, else whether it is breached.
    geofence_breached: bool | None = None


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def expo_deadzone(x: float, expo: float, deadzone: float) -> float:
    """PX4's stick shaping (mathlib expo_deadzone): the deadzone rescaled to [−1, 1], then the expo.

    deadzone(x) = (x − sign(x)·dz) / (1 − dz) outside ±dz, else 0; expo(x) = (1 − e)·x + e·x³.
    Full deflection stays full: expo_deadzone(±1, e, dz) = ±1.
    """
    x = _clip(x, -1.0, 1.0)
    dz = _clip(deadzone, 0.0, 0.99)
    if abs(x) <= dz:
        return 0.0
    x = (x - math.copysign(dz, x)) / (1.0 - dz)
    e = _clip(expo, 0.0, 1.0)
    return (1.0 - e) * x + e * x * x * x


class _Phase:
    """The navigator's phase; plain strings, not an Enum: compared a dozen times a tick, where an Enum
    member's lookup costs ~5x a class attribute's."""

    IDLE = "idle"  # on the ground (armed: rotors idle)
    HOLD = "hold"  # hold a point
    GOTO = "goto"  # fly a segment, then hold its end
    TAKEOFF = "takeoff"  # climb from the ground
    LAND = "land"  # descend until landed
    MANUAL = "manual"  # POSCTL / ALTCTL flight on the sticks


# Legs never flown through (their waypoint is stopped at), and legs never turned into from a waypoint
# flown through.
_STOP_COMMANDS = frozenset(
    {
        mavlink.MAV_CMD_NAV_TAKEOFF,
        mavlink.MAV_CMD_NAV_LAND,
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
        mavlink.MAV_CMD_NAV_LOITER_UNLIM,
    }
)
_NOT_FLOWN_INTO = frozenset(
    {mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH}
)


@dataclasses.dataclass(slots=True)
class _Leg:
    """A mission NAV item resolved into the local frame."""

    seq: int
    command: int
    target_ned: np.ndarray | None  # None: where the vehicle is
    alt_rel_m: float
    acceptance_m: float
    hold_s: float
    yaw_rad: float


class Autopilot:
    """The built-in PD autopilot; see the module docstring for its inputs and outputs."""

    def __init__(
        self,
        airframe: Airframe,
        params: AutopilotParams | None = None,
        home: Home | None = None,
        level: str | None = None,
        *,
        start_at_home: bool = True,
    ) -> None:
        self.airframe = airframe
        self.level = level or airframe.model
        self.origin = home or Home()
        self.frame = LocalFrame(self.origin)
        defaults = default_params(airframe, self.level)
        self.params = ParameterStore(params or defaults, defaults=defaults)
        self._pver = self.params.version
        self.controller = Controller(airframe, self.params.values, self.level)
        self.ekf = Ekf(
            self.params.values,
            home=self.origin,
            gravity_m_s2=airframe.gravity_m_s2,
            mag_field_ned_gauss=self._mag_field_ned(self.origin),
            start_at_home=start_at_home,
        )
        self.estimate: Estimate = self.ekf.est
        self.t_us = 0
        self._last_tick_us: int | None = None
        self._dt = 0.004
        self.armed = False
        self.mode = FlightMode.AUTO_LOITER
        self.landed = True
        self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        self.events: collections.deque[Event] = collections.deque(maxlen=256)
        self.home_ned = np.zeros(3)
        self.home = self.origin
        # DO_CHANGE_SPEED overrides, run state (None: the parameter, read when used, so a parameter
        # set from a ground station takes effect at once); -2 resets them, as the command's spec says.
        self._cruise_override_m_s: float | None = None
        self._climb_override_m_s: float | None = None
        self._descent_override_m_s: float | None = None
        self._S = C.empty_setpoint()
        self._ctrl = C.CTRL_OFF
        self.u = np.zeros(airframe.n_rotors)
        # The camera, mount and servos a mission's DO_ items drive (read by the link's streams).
        self.payload = Payload()
        # Navigation state.
        self._phase = _Phase.IDLE
        self._hold_p = np.zeros(3)
        self._hold_yaw = 0.0
        self._segment: Segment | None = None
        self._sp_pos = np.zeros(3)
        self.reached_log: list[tuple[int, int, float]] = []  # (seq, t_us, horizontal distance m)
        self._goto_yaw = math.nan
        self._takeoff_alt = math.nan
        self._land_xy = np.zeros(2)
        self._phase_t_us = 0
        self._pending_takeoff = False
        # Commander timers.
        self._landed_since_us: int | None = None
        self._maybe_landed_since_us: int | None = None
        self._armed_at_us = 0
        self._has_flown = False
        # Offboard.
        self._offboard: OffboardSetpoint | None = None
        self._offboard_t_us = -(10**12)
        # Manual flight (POSCTL / ALTCTL).
        self._sticks: ManualInput | None = None
        self._rc_lost = False
        self._man_v_ref = np.zeros(3)  # the sticks' velocity reference, NED
        self._man_lock = np.full(3, np.nan)  # position held while the sticks are centred, NED
        self._man_yaw = math.nan  # heading held while the yaw stick is centred
        # Missions.
        self.mission: list[MissionItem] = []
        self._legs: dict[int, _Leg] = {}
        self.mission_current = 0
        self.mission_reached = -1
        self.mission_reached_count = 0  # never reset: a GCS announces every increase
        self._reached_seqs: collections.deque[int] = collections.deque(maxlen=64)  # the latest reaches
        self.mission_state = MissionState.NO_MISSION
        self._jump_counts: dict[int, int] = {}
        self._item_state = "start"
        self._item_t_us = 0
        self._delay_s = 0.0  # a NAV_DELAY's wait
        # RTL: its destination (home or a rally point, RTL_TYPE), whose down coordinate is its ground.
        self._rtl_phase = ""
        self._rtl_dest = np.zeros(3)
        self._rtl_dest_index = -1  # -1 home, else the rally point's index
        # The geofence and the rally points (GF_ACTION, RTL_TYPE).
        self.fence = FenceMonitor()
        # Failure detection and failsafes.
        self._battery: BatteryReading | None = None
        self._bat_monitor = BatteryMonitor()
        self._fd = MotorFailureDetector(airframe.n_rotors)
        self._terminated = False
        self._failsafe_rank = 0
        # The motors CA_FAILURE_MODE took out of the allocation (PX4's _handled_motor_failure_bitmask).
        self._ca_removed_mask = 0
        # Sensor bookkeeping (health).
        self._last_imu_us = -(10**12)
        self._last_mag_us = -(10**12)
        self._last_baro_us = -(10**12)
        self._last_gps_us = -(10**12)
        self._gps_fix = 0
        self._gps_sats = 0
        self._gps_eph = math.inf
        self._gps_epv = math.inf
        self._truth_mode = False
        # Estimator resets seen (PX4's reset counters) and the local-position failsafe.
        self._xy_resets = 0
        self._z_resets = 0
        self._lpos_failsafe = False
        self._land_xy_stale = False
        self._inertial_resets = 0
        self._bad_acc_resets = 0
        self._inertial_reset_us: int | None = None
        # PX4 commander's local position validity with its hysteresis (see POSVEL_RELAX_FACTOR).
        self._lpos_valid = False
        self._lpos_why = "no estimate yet"
        self._lpos_last_fail_us = -(10**12)
        self._lpos_probation_us = POSVEL_PROBATION_MIN_US

    @staticmethod
    def _mag_field_ned(home: Home) -> tuple[float, float, float]:
        # PX4 looks the field up in its World Magnetic Model tables at the position; so does mavsitl.
        from mavsitl.sensors.magfield import MagneticFieldModel

        return MagneticFieldModel().field(home.lat_deg, home.lon_deg, home.alt_msl_m).ned_gauss

    # Events --------------------------------------------------------------------------------------------

    def _event(self, severity: int, text: str) -> None:
        self.events.append(Event(self.t_us, severity, text))

    def pop_events(self) -> list[Event]:
        out = list(self.events)
        self.events.clear()
        return out

    def _reject(self, reason: str, severity: int = SEV_WARNING) -> CommandResult:
        self._event(severity, reason)
        return CommandResult(False, reason)

    # The tick --------------------------------------------------------------------------------------------

    def update(
        self,
        t_us: int,
        readings,
        truth=None,
        *,
        battery: BatteryReading | None = None,
        esc: EscReading | None = None,
    ) -> np.ndarray:
        """One 4 ms tick: the readings new at t_us (and the truth with --truth) → u per channel.

        ``battery``: the power module's measurement (None: no battery, no battery failsafe); ``esc``:
        the ESC telemetry of the commands of the last tick (None: none, no motor failure detection).
        """
        self.t_us = int(t_us)
        dt = (self.t_us - self._last_tick_us) * 1e-6 if self._last_tick_us is not None else 0.004
        if dt <= 0.0:
            dt = 0.004
        self._last_tick_us = self.t_us
        self._dt = dt
        if self.params.version != self._pver:
            self._apply_params()
        self._bookkeep(readings)
        if truth is not None:
            self._truth_mode = True
            self.estimate.copy_from_truth(truth, self.t_us)
        else:
            self.ekf.update(self.t_us, readings)
            self._estimator_resets()
        est = self.estimate
        self._battery_failsafe(battery)
        self._motor_failure_check(esc)
        self._commander()
        ctrl = self._navigate(dt)
        if not est.valid:
            ctrl = C.CTRL_OFF if not self.armed else C.CTRL_IDLE
        self._ctrl = ctrl
        self.u = self.controller.update(
            ctrl,
            est.p_ned_m,
            est.v_ned_m_s,
            est.a_ned_m_s2,
            est.q_nb_wxyz,
            est.w_frd_rad_s,
            self._S,
            dt,
            # PX4's rate controller integrates neither landed nor maybe-landed: on the ground the
            # vehicle cannot turn, and an integrator winding against it swings the motors apart.
            integrate=not self.landed and self._maybe_landed_since_us is None,
        )
        self._detect_landing()
        pl = self.payload
        if pl.trigger_distance_m > 0 or pl.trigger_interval_us > 0:
            # Distance and interval triggering, only while on: the position's geodetic form costs.
            pl.update(**self._payload_where())
        return self.u

    def _estimator_resets(self) -> None:
        """Say what the estimator reset, and move what was derived from the old estimate, as PX4's
        flight tasks do on a reset counter change: a trajectory under way starts again from the new
        estimate towards its target (absolute targets stay), a corner's arc under way moves with the
        step (PX4 shifts its setpoints by it), a stick lock moves with the step."""
        ekf = self.ekf
        for severity, text in ekf.pop_events():
            self._event(severity, text)
        if ekf.reset_count_xy != self._xy_resets:
            self._xy_resets = ekf.reset_count_xy
            d = ekf.reset_delta_xy_m
            self._man_lock[:2] += d
            if self._phase in (_Phase.GOTO, _Phase.TAKEOFF) and self._segment is not None:
                self._restart_segment(np.array([d[0], d[1], 0.0]))
        if ekf.reset_count_inertial != self._inertial_resets:
            self._inertial_resets = ekf.reset_count_inertial
            self._inertial_reset_us = self.t_us
            # The integrators wound up against the runaway estimate (tens of degrees of attitude
            # error, a vertical velocity of metres per second): flown on the reset estimate they
            # flipped the review's Pelican off the ground within 0.3 s. They start again from zero.
            self.controller.reset()
        if ekf.reset_count_bad_acc != self._bad_acc_resets:
            self._bad_acc_resets = ekf.reset_count_bad_acc
            self._inertial_reset_us = self.t_us
        if ekf.reset_count_z != self._z_resets:
            self._z_resets = ekf.reset_count_z
            self._man_lock[2] += ekf.reset_delta_z_m
            if self._phase in (_Phase.GOTO, _Phase.TAKEOFF) and self._segment is not None:
                self._restart_segment(np.array([0.0, 0.0, ekf.reset_delta_z_m]))

    def _restart_segment(self, delta: np.ndarray) -> None:
        seg = self._segment
        if self._phase == _Phase.GOTO and seg.on_corner and not seg.done:
            # On a corner's arc or its run-out: a straight restart from the arc's point stepped the
            # velocity setpoint (0.96 m/s in a tick 20 % into a 90° arc). PX4 shifts its setpoints by
            # the reset's step: the arc moves with it, and a leg chained to it starts again where the
            # moved arc ends, towards its own (absolute) target.
            seg.shift(delta)
            nxt = seg.successor
            if nxt is not None:
                seg.successor = None
                corner_to, acc_rad_m, ahead = nxt.plan
                self._start_goto(nxt.b.copy(), self._goto_yaw, keep_yaw=True, corner_to=corner_to,
                                 acc_rad_m=acc_rad_m, ahead=ahead)
            return
        if seg.successor is not None:
            seg = seg.successor  # the mission is on the leg chained to the arc: that one's target
        target = seg.b.copy()
        if self._phase == _Phase.TAKEOFF:
            p = self.params.values
            start = self.estimate.p_ned_m.copy()
            target[:2] = start[:2]
            self._segment = Segment(
                start,
                target,
                v_xy=self.cruise_speed_m_s,
                v_up=p.MPC_TKO_SPEED,
                v_dn=p.MPC_Z_VEL_MAX_DN,
                acc_xy=p.MPC_ACC_HOR,
                acc_z=p.MPC_ACC_UP_MAX * 0.5,
            )
        else:
            # Towards the same waypoint flown through as planned (the next leg, the look-ahead): a
            # restart without them stopped there, 0.35 m/s where the corner is flown at 2.45.
            corner_to, acc_rad_m, ahead = seg.plan
            self._start_goto(target, self._goto_yaw, keep_yaw=True, corner_to=corner_to,
                             acc_rad_m=acc_rad_m, ahead=ahead)

    def local_position_ok(self) -> tuple[bool, str]:
        """PX4 commander's local position validity (with the reason when not), as last evaluated."""
        if self._truth_mode:
            return True, ""
        return self._lpos_valid, self._lpos_why

    def _update_local_position_validity(self, dt: float) -> None:
        """PX4's check_posvel_validity for the local position: the estimator's xy_valid and its
        accuracy within COM_POS_FS_EPH / COM_VEL_FS_EVH, with hysteresis in level and time."""
        if self._truth_mode:
            return
        p = self.params.values
        now = self.t_us
        was_valid = self._lpos_valid
        k = POSVEL_RELAX_FACTOR if was_valid else 1.0
        why = ""
        if not self.ekf.local_position_valid()[0]:
            why = "no horizontal aiding for EKF2_NOAID_TOUT"
        else:
            eph, _, evh, _ = self.ekf.accuracy()
            relaxed = _RELAXED if was_valid else ""
            if not eph < k * p.COM_POS_FS_EPH:
                why = f"horizontal position accuracy {eph:.1f} m > {relaxed}COM_POS_FS_EPH"
            elif not evh < k * p.COM_VEL_FS_EVH:
                why = f"horizontal velocity accuracy {evh:.1f} m/s > {relaxed}COM_VEL_FS_EVH"
        if why:
            self._lpos_valid = False
            self._lpos_last_fail_us = now
            self._lpos_why = why
        elif not was_valid:
            # On the ground no probation: the pre-arm checks guard the takeoff (mavsitl arms as soon as
            # the filter has aligned, within PX4's POSVEL_PROBATION_MIN of it).
            on_ground = self.landed or not self.armed
            if on_ground or now - self._lpos_last_fail_us > self._lpos_probation_us:
                self._lpos_valid = True
                self._lpos_why = ""
            else:
                self._lpos_why = f"in probation for {self._lpos_probation_us * 1e-6:.1f} s (COM_POS_FS_PROB)"
        # The probation for the next recovery (PX4's commander before v1.14).
        if self.landed or not self.armed:
            prob = POSVEL_PROBATION_MIN_US
        elif self._lpos_valid:
            prob = self._lpos_probation_us - dt * 1e6
        elif why:
            # Failing data lengthen it; data that pass, waiting out the probation, leave it.
            prob = self._lpos_probation_us + dt * 1e6 * p.COM_POS_FS_GAIN
        else:
            prob = self._lpos_probation_us
        self._lpos_probation_us = int(min(max(prob, POSVEL_PROBATION_MIN_US), p.COM_POS_FS_PROB * 1e6))

    def _apply_params(self) -> None:
        self._pver = self.params.version
        self.controller.set_params(self.params.values)
        self.ekf.set_params(self.params.values)

    def _bookkeep(self, r) -> None:
        # Arrival ticks, not sample stamps: over HIL the samples carry the block time anyway.
        t = self.t_us
        if r.imu is not None:
            self._last_imu_us = t
        if r.mag is not None:
            self._last_mag_us = t
        if r.baro is not None:
            self._last_baro_us = t
        if r.gps is not None:
            g = r.gps
            self._last_gps_us = t
            self._gps_fix, self._gps_sats = g.fix_type, g.satellites_visible
            self._gps_eph, self._gps_epv = g.eph_m, g.epv_m

    # Health and arming ---------------------------------------------------------------------------------

    def sensor_health(self) -> SensorHealth:
        t = self.t_us
        gps_ok = (
            t - self._last_gps_us <= 1_000_000
            and self._gps_fix >= 3
            and self._gps_sats >= 6
            and self._gps_eph <= 3.0
            and self._gps_epv <= 5.0
        )
        return SensorHealth(
            imu=t - self._last_imu_us <= 50_000,
            mag=t - self._last_mag_us <= 1_000_000,
            baro=t - self._last_baro_us <= 1_000_000,
            gps=gps_ok,
            gps_fix_type=self._gps_fix,
            gps_satellites=self._gps_sats,
            gps_eph_m=self._gps_eph,
            gps_epv_m=self._gps_epv,
        )

    def prearm_check(self) -> tuple[bool, str]:
        """PX4-style pre-arm checks: (ok, first failure as a 'Preflight Fail: ...' text)."""
        h = self.sensor_health()
        if not h.imu:
            return False, "Preflight Fail: Accel Sensor 0 missing (no IMU data)"
        if not h.mag:
            return False, "Preflight Fail: Compass Sensor 0 missing (no magnetometer data)"
        if not h.baro:
            return False, "Preflight Fail: barometer 0 missing (no barometer data)"
        # COM_ARM_WO_GPS 1 (PX4's default): a mode that needs no position arms without GPS; 0: none does.
        needs_gps = self.mode in _POSITION_MODES or not self.params.values.COM_ARM_WO_GPS
        if needs_gps and not h.gps:
            if self.t_us - self._last_gps_us > 1_000_000:
                return False, "Preflight Fail: no GPS data"
            return False, (
                f"Preflight Fail: GPS fix too low (fix {h.gps_fix_type}, {h.gps_satellites} sats, "
                f"eph {h.gps_eph_m:.1f} m)"
            )
        if not self._truth_mode:
            ok, why = self.ekf.converged()
            if not ok:
                return False, f"Preflight Fail: {why}"
        if not self.landed:
            return False, "Preflight Fail: vehicle not landed"
        if self._terminated:
            return False, "Preflight Fail: flight termination active (restart the simulator)"
        if self._battery is not None and self._bat_monitor.level >= CHARGE_CRITICAL:
            return False, "Preflight Fail: Low battery level"
        if self.fence.enforcing(self.params.values) and self.estimate.valid:
            lat, lon, _ = self.frame.to_geodetic(*self.estimate.p_ned_m)
            why = self.fence.prearm_reason(self.params.values, lat, lon)
            if why:
                return False, why
        return True, ""

    def arm(self, force: bool = False) -> CommandResult:
        if self.armed:
            return CommandResult(True, "already armed")
        if not force:
            ok, why = self.prearm_check()
            if not ok:
                return self._reject(f"Arming denied: {why}", SEV_CRITICAL)
            if self.mode == FlightMode.MANUAL:
                return self._reject(
                    "Arming denied: MANUAL (stabilized) is not flown by the built-in autopilot; "
                    "use POSCTL or ALTCTL with MANUAL_CONTROL sticks",
                    SEV_CRITICAL,
                )
        elif not self.estimate.valid:
            return self._reject("Arming denied: no attitude estimate yet", SEV_CRITICAL)
        self.armed = True
        self._armed_at_us = self.t_us
        self._has_flown = False
        self.controller.reset()
        if self.landed:
            self.home_ned = self.estimate.p_ned_m.copy()
            lat, lon, alt = self.frame.to_geodetic(*self.home_ned)
            self.home = Home(lat, lon, alt)
        self._event(SEV_INFO, "Armed by external command" + (" (forced)" if force else ""))
        self._enter_mode(self.mode, announce=False)
        return CommandResult(True, "")

    def disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return CommandResult(True, "already disarmed")
        if not self.landed and not force:
            return self._reject("Disarming denied: not landed")
        self._disarm("Disarmed by external command")
        return CommandResult(True, "")

    def _disarm(self, text: str) -> None:
        self.armed = False
        self._failsafe_rank = 0
        self._pending_takeoff = False
        self.controller.reset()
        # PX4 clears the motor failures on disarm (the failure detector re-checks from the next arming).
        if self._fd.failed_mask:
            self._fd.reset()
            self._ca_removed_mask = 0
            self.controller.set_failed_rotors(())
        self._phase = _Phase.IDLE
        self._event(SEV_INFO, text)
        if self.mode in (
            FlightMode.AUTO_LAND,
            FlightMode.AUTO_RTL,
            FlightMode.AUTO_TAKEOFF,
            FlightMode.OFFBOARD,
        ):
            self.mode = FlightMode.AUTO_LOITER

    # Commander (per tick) -------------------------------------------------------------------------------

    def _commander(self) -> None:
        t = self.t_us
        p = self.params.values
        if self.armed and self.landed:
            since = self._landed_since_us
            if (
                self._has_flown
                and since is not None
                and p.COM_DISARM_LAND >= 0
                and t - since >= p.COM_DISARM_LAND * 1e6
            ):
                self._disarm("Disarmed by landing")
            elif (
                not self._has_flown
                and p.COM_DISARM_PRFLT >= 0
                and self._phase == _Phase.IDLE
                and t - self._armed_at_us >= p.COM_DISARM_PRFLT * 1e6
            ):
                self._disarm("Disarmed by auto preflight disarming")
        if self.mode == FlightMode.OFFBOARD and t - self._offboard_t_us > p.COM_OF_LOSS_T * 1e6:
            self._event(SEV_WARNING, "Offboard signal lost: switching to Hold")
            self.mode = FlightMode.AUTO_LOITER
            self._enter_hold_here()
        if self._sticks is not None and not self._rc_lost and not self._sticks_fresh():
            self._rc_lost = True
            self._rc_loss_failsafe()
        self._update_local_position_validity(self._dt)
        self._local_position_failsafe()
        self._geofence_check()

    def set_geofence(self, fence=None, rally=None) -> None:
        """The fence and the rally points to enforce (mavsitl.autopilot.geofence); None keeps that one.
        A new fence is loaded as PX4's navigator loads one (geofence.load_fence): with a valid position
        estimate (PX4's valid home) an area home is not in is discarded, and in the air with
        GF_ACTION ≠ 0 an area the vehicle is not in; each with PX4's critical STATUSTEXT."""
        est = self.estimate
        home = here = None
        if est.valid:
            home = (self.home.lat_deg, self.home.lon_deg)
            here = tuple(self.frame.to_geodetic(*est.p_ned_m)[:2])
        for text in self.fence.set_geofence(fence, rally, home=home, position=here, landed=self.landed,
                                            gf_action=int(self.params.values.GF_ACTION)):
            self._event(SEV_CRITICAL, text)

    def _geofence_check(self) -> None:
        """PX4's geofence failsafe (see mavsitl.autopilot.geofence): at a breach's start, its texts and
        GF_ACTION through the failsafe machinery (a warning only when GF_ACTION is 1)."""
        p = self.params.values
        est = self.estimate
        if not est.valid or not self.fence.due(self.t_us, p):
            return
        lat, lon, _ = self.frame.to_geodetic(*est.p_ned_m)
        breach = self.fence.update(
            self.t_us, p, lat=lat, lon=lon, alt_rel_m=float(self.home_ned[2] - est.p_ned_m[2]),
            v_ned_m_s=est.v_ned_m_s, home_lat=self.home.lat_deg, home_lon=self.home.lon_deg,
            armed=self.armed and not self._terminated, in_air=not self.landed,
        )
        if breach is None:
            return
        for text in breach.texts:
            self._event(SEV_CRITICAL, text)
        if breach.action is None:
            return
        at_check = est.p_ned_m.copy()
        if self._failsafe_action(breach.action, "Failsafe activated") and breach.action == "Hold" and (
                not p.GF_PREDICT):
            # PX4's navigator (GF_PREDICT 0) repositions to where the vehicle was at the breach check:
            # it brakes past that point and flies back to it.
            self._segment = None
            self._start_goto(at_check, math.nan, keep_yaw=True)

    def _local_position_failsafe(self) -> None:
        """PX4's failsafe on the loss of a valid local position in a mode that needs it: descend (Land,
        level, no position control while the position is invalid), and say so. Once valid again it
        lands where it is: a land point taken from the diverged estimate means nothing."""
        if not self.armed or self.landed or self._truth_mode or not self.ekf.pos_valid:
            self._lpos_failsafe = False
            return
        ok, why = self.local_position_ok()
        if ok:
            if self._lpos_failsafe:
                self._lpos_failsafe = False
                self._event(SEV_NOTICE, "Local position regained")
            return
        if self._lpos_failsafe or self.mode not in _POSITION_MODES:
            return
        self._lpos_failsafe = True
        self._event(SEV_CRITICAL, f"Failsafe activated: no valid local position ({why}), descending")
        if self.mode != FlightMode.AUTO_LAND:
            self._enter_mode(FlightMode.AUTO_LAND)
        elif self._phase != _Phase.LAND:
            self._start_land(self.estimate.p_ned_m[:2])

    # Failsafes of the failure detector and the battery (PX4 commander/failsafe) ------------------------

    def _failsafe_action(self, action: str, cause: str) -> bool:
        """Enter a failsafe action (Hold, Return, Land, Terminate) with PX4's messages: its event's text
        ("<cause>: switching to <action>") and the STATUSTEXT "Failsafe activated". False when nothing
        is done, and the caller warns instead (PX4's Warn):

        - a failsafe as severe is in force already (PX4 selects the worst action in force and tells of
          a new cause only as a warning);
        - a Return while the vehicle lands or returns already (PX4's getSelectedAction turns a Return
          into a warning when the mode is Land or Return: a landing is not turned into a return, and a
          return is not restarted).
        """
        rank = _ACTION_RANK[action]
        if rank <= self._failsafe_rank:
            return False
        if action == "Return" and self.mode in (FlightMode.AUTO_LAND, FlightMode.AUTO_RTL):
            return False
        self._failsafe_rank = rank
        self._event(SEV_CRITICAL, f"{cause}: switching to {action}")
        self._event(SEV_CRITICAL, "Failsafe activated")
        if action == "Terminate":
            self._terminated = True
            self._segment = None
            self.landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED
            self._event(SEV_CRITICAL, "Flight termination active")
        elif action == "Hold":
            self._enter_mode(FlightMode.AUTO_LOITER)
        elif action == "Land":
            if self.mode != FlightMode.AUTO_LAND or self._phase != _Phase.LAND:
                self._enter_mode(FlightMode.AUTO_LAND)
        else:  # Return; not landing or returning already (above)
            self._enter_mode(FlightMode.AUTO_RTL)
        return True

    def _battery_failsafe(self, reading: BatteryReading | None) -> None:
        """PX4's battery warnings and COM_LOW_BAT_ACT, once per new (worse) level.

        Low warns; critical and emergency act (0 warning only, 2 Land, 3 Return at critical and Land at
        emergency, 1 Return at both), in the air only, and only if the level is worse than it was at
        arming (PX4 lets a pilot who armed on a low pack fly it). Disarmed, the warnings are still sent."""
        self._battery = reading
        if reading is None:
            return
        p = self.params.values
        mon = self._bat_monitor
        before = mon.level
        level = mon.update(reading, self.armed, p)
        if level <= before:
            return
        act = int(p.COM_LOW_BAT_ACT)
        action = "warn"
        if self.armed and not self.landed and level > mon.level_at_arming:
            if level == CHARGE_CRITICAL:
                action = {1: "Return", 2: "Land", 3: "Return"}.get(act, "warn")
            elif level == CHARGE_EMERGENCY:
                action = {1: "Return", 2: "Land", 3: "Land"}.get(act, "warn")
        cause = "Critical battery level" if level == CHARGE_CRITICAL else "Emergency battery level"
        # No action taken (see _failsafe_action): PX4 still tells of the new level, as its warning, and
        # only that (no "switching to", no "Failsafe activated").
        if action != "warn" and self._failsafe_action(action, cause):
            return
        if level == CHARGE_LOW:
            self._event(SEV_WARNING, "Low battery level, return advised")
        elif level == CHARGE_CRITICAL:
            self._event(SEV_CRITICAL, "Critical battery level, land now")
        else:
            self._event(SEV_EMERGENCY, "Emergency battery level, land immediately")

    def _motor_failure_check(self, esc: EscReading | None) -> None:
        """PX4's failure detector on the ESC telemetry (FD_ACT_*), then CA_FAILURE_MODE and COM_ACT_FAIL_ACT.

        ``self.u`` still holds the commands the telemetry answers (those of the last tick)."""
        p = self.params.values
        if esc is None or not p.FD_ACT_EN or not self.armed or self._terminated:
            return
        new = self._fd.update(self.t_us, esc, self.u, p)
        if not new:
            return
        what = "undercurrent" if esc.current_A is not None else "speed below its command"
        for c in range(self.airframe.n_rotors):
            if new >> c & 1:
                self._event(SEV_CRITICAL, f"Motor failure: Motor {c + 1} {what} detected")
        # CA_FAILURE_MODE 1 (PX4's REMOVE_FIRST_FAILING_MOTOR): the motor is taken out of the allocation
        # only if it is the first failure and the only one; a second failure later, or two found on the
        # same tick, leave the allocation as it is (PX4 has no answer for two failed motors).
        mask = self._fd.failed_mask
        if p.CA_FAILURE_MODE >= 1 and self._ca_removed_mask == 0 and mask.bit_count() == 1:
            self._ca_removed_mask = mask
            channel = mask.bit_length() - 1
            self.controller.set_failed_rotors([int(self.airframe.channel_map[channel])])
        if self.landed:
            return
        action = {1: "Hold", 2: "Land", 3: "Return", 4: "Terminate"}.get(int(p.COM_ACT_FAIL_ACT))
        if action is not None:
            # PX4's motor failure has no cause of its own (Generic): "Failsafe activated: switching to ..."
            self._failsafe_action(action, "Failsafe activated")

    def _held_by_ground_after_inertial_reset(self) -> bool:
        """Shortly after a GPS reset of the inertial solution, a thrust that is not the weight moves a
        vehicle in the air: if it does not move (the caller's test), the ground holds it."""
        t0 = self._inertial_reset_us
        if t0 is None or self.t_us - t0 > INERTIAL_RESET_GROUND_WINDOW_US:
            return False
        w = self.controller.hover_thrust_N
        return abs(self.controller.thrust_N - w) > GROUND_THRUST_MISMATCH * w

    def _detect_landing(self) -> None:
        est = self.estimate
        t = self.t_us
        if not self.armed:
            self._maybe_landed_since_us = None
            return
        if self.landed:
            # Lift-off: climbing clear of the ground.
            if (
                self._phase in (_Phase.TAKEOFF, _Phase.GOTO, _Phase.HOLD, _Phase.MANUAL)
                or self.mode == FlightMode.OFFBOARD
            ):
                if est.p_ned_m[2] < self.home_ned[2] - 0.3 or est.v_ned_m_s[2] < -0.4:
                    self.landed = False
                    self._has_flown = True
                    self._landed_since_us = None
                    self.landed_state = (
                        mavlink.MAV_LANDED_STATE_TAKEOFF
                        if self._phase == _Phase.TAKEOFF
                        else mavlink.MAV_LANDED_STATE_IN_AIR
                    )
                    self._event(SEV_INFO, "Takeoff detected")
            return
        # In the air: touchdown is a descent that has stopped with the collective well below hover.
        # Evaluated at 10 Hz on the absolute clock (PX4's land detector is a slow task too): a
        # threshold crossing then moves only if it falls across one of these instants, so MAVLink's
        # rounding on the HIL link does not move the landing by a tick.
        if t % LAND_DETECT_PERIOD_US:
            return
        # A commanded descent (≥ MPC_LAND_SPEED) that has stopped is ground contact; no thrust
        # threshold, which would move with every rounding of the link (the integrator winds down slowly).
        descending = (
            self._phase == _Phase.LAND
            or (self._phase == _Phase.MANUAL and self._man_v_ref[2] > 0.1)  # throttle below centre
            or (self.mode == FlightMode.OFFBOARD and self.controller.thrust_N < 0.8 * self.airframe.weight_N)
            or self._held_by_ground_after_inertial_reset()
            or self._terminated
        )
        still = abs(est.v_ned_m_s[2]) < 0.25 and math.hypot(est.v_ned_m_s[0], est.v_ned_m_s[1]) < 0.5
        if descending and still:
            if self._maybe_landed_since_us is None:
                self._maybe_landed_since_us = t
            elif t - self._maybe_landed_since_us >= 3 * LAND_DETECT_PERIOD_US:
                self.landed = True
                self._landed_since_us = t
                self._maybe_landed_since_us = None
                self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
                self._phase = _Phase.IDLE
                self._event(SEV_INFO, "Landing detected")
                self._on_landed()
        else:
            self._maybe_landed_since_us = None

    def _on_landed(self) -> None:
        if self.mode == FlightMode.AUTO_MISSION:
            self.mission_state = MissionState.COMPLETE
            self._event(SEV_INFO, "Mission finished, landed")

    # Modes ---------------------------------------------------------------------------------------------

    def set_mode(self, name: str | FlightMode) -> CommandResult:
        """Switch to a PX4 mode by name (``AUTO.LOITER``, ``POSCTL``, ...) or FlightMode."""
        try:
            mode = name if isinstance(name, FlightMode) else FlightMode.from_name(name)
        except ValueError as exc:
            return self._reject(str(exc))
        return self._request_mode(mode)

    def set_mode_custom(self, custom_mode: int) -> CommandResult:
        """Switch by PX4 custom_mode (SET_MODE's value)."""
        try:
            return self._request_mode(FlightMode.from_custom_mode(int(custom_mode)))
        except ValueError as exc:
            return self._reject(str(exc))

    def set_mode_main_sub(self, main_mode: int, sub_mode: int = 0) -> CommandResult:
        """Switch by PX4 main and sub mode (DO_SET_MODE params 2 and 3)."""
        try:
            return self._request_mode(FlightMode.from_main_sub(int(main_mode), int(sub_mode)))
        except ValueError as exc:
            return self._reject(str(exc))

    def _request_mode(self, mode: FlightMode) -> CommandResult:
        result = self._switch_mode(mode)
        # The pilot takes over from a failsafe by switching modes (PX4), but only by a switch that is
        # done: a refused request leaves the failsafe in force (PX4 PR #24424), and a termination never
        # ends.
        if result.accepted and not self._terminated:
            self._failsafe_rank = 0
        return result

    def _switch_mode(self, mode: FlightMode) -> CommandResult:
        if mode == FlightMode.MANUAL and self.armed and not self.landed:
            return self._reject(
                "Switching to MANUAL denied: MANUAL (stabilized) is not flown by the built-in "
                "autopilot; use POSCTL or ALTCTL"
            )
        if mode in _MANUAL_MODES and self._sticks is not None and not self._sticks_fresh():
            # A joystick that was there and went away (PX4: no manual control, no manual mode).
            return self._reject(f"Switching to {mode.px4_name} denied: manual control lost")
        if (
            mode == FlightMode.OFFBOARD
            and self.t_us - self._offboard_t_us > self.params.get("COM_OF_LOSS_T") * 1e6
        ):
            return self._reject("Switching to OFFBOARD denied: no offboard setpoint stream")
        if mode == FlightMode.AUTO_MISSION and not self.mission:
            return self._reject("Switching to AUTO.MISSION denied: no mission loaded")
        if mode in _POSITION_MODES and self.estimate.valid is False and self.armed:
            return self._reject(f"Switching to {mode.px4_name} denied: no position estimate")
        if mode == FlightMode.AUTO_TAKEOFF:
            return self.takeoff(None)
        self._enter_mode(mode)
        return CommandResult(True, "")

    def _enter_mode(self, mode: FlightMode, *, announce: bool = True) -> None:
        prev = self.mode
        self.mode = mode
        if announce and prev != mode:
            self._event(SEV_INFO, f"Mode {mode.px4_name}")
        if not self.armed:
            return
        if mode == FlightMode.AUTO_TAKEOFF:
            self._start_takeoff(self._takeoff_alt)
        elif mode == FlightMode.AUTO_LAND:
            self._start_land(self.estimate.p_ned_m[:2])
        elif mode == FlightMode.AUTO_RTL:
            self._start_rtl()
        elif mode == FlightMode.AUTO_MISSION:
            self._start_mission_item()
        elif mode == FlightMode.OFFBOARD:
            pass
        elif mode in _MANUAL_MODES:
            if self.landed:
                self._phase = _Phase.IDLE
            else:
                self._start_manual()
        elif self.landed:
            self._phase = _Phase.IDLE
        else:
            self._enter_hold_here()

    def takeoff(self, alt_rel_m: float | None = None) -> CommandResult:
        """AUTO.TAKEOFF to alt_rel_m above home (None/NaN: MIS_TAKEOFF_ALT), then Hold.

        Accepted while disarmed (QGC arms afterwards): the climb starts on arming.
        """
        alt = (
            self.params.get("MIS_TAKEOFF_ALT")
            if alt_rel_m is None or not math.isfinite(alt_rel_m)
            else alt_rel_m
        )
        if alt <= 0.0:
            return self._reject(f"Takeoff denied: altitude {alt} m is not above home")
        if self.armed and not self.estimate.valid:
            return self._reject("Takeoff denied: no position estimate")
        self._takeoff_alt = float(alt)
        prev = self.mode
        self.mode = FlightMode.AUTO_TAKEOFF
        if prev != self.mode:
            self._event(SEV_INFO, f"Mode {self.mode.px4_name}")
        if self.armed:
            self._start_takeoff(self._takeoff_alt)
        return CommandResult(True, "")

    def land(self) -> CommandResult:
        self._enter_mode(FlightMode.AUTO_LAND)
        return CommandResult(True, "")

    def return_to_launch(self) -> CommandResult:
        if not self.armed:
            self._enter_mode(FlightMode.AUTO_RTL)
            return CommandResult(True, "")
        self._enter_mode(FlightMode.AUTO_RTL)
        return CommandResult(True, "")

    def hold(self) -> CommandResult:
        self._enter_mode(FlightMode.AUTO_LOITER)
        if self.armed and not self.landed:
            self._enter_hold_here()
        return CommandResult(True, "")

    def reposition(
        self,
        lat_deg: float = math.nan,
        lon_deg: float = math.nan,
        alt_msl_m: float = math.nan,
        yaw_rad: float = math.nan,
    ) -> CommandResult:
        """Fly to a point and hold there (AUTO.LOITER); NaN components keep the current ones."""
        if not self.armed or self.landed:
            return self._reject("Reposition denied: not flying")
        p = self.estimate.p_ned_m
        lat0, lon0, alt0 = self.frame.to_geodetic(*p)
        lat = lat_deg if math.isfinite(lat_deg) else lat0
        lon = lon_deg if math.isfinite(lon_deg) else lon0
        alt = alt_msl_m if math.isfinite(alt_msl_m) else alt0
        target = np.array(self.frame.to_ned(lat, lon, alt))
        if not all(math.isfinite(v) for v in (lat_deg, lon_deg, alt_msl_m)) and not np.any(
            np.isfinite([lat_deg, lon_deg, alt_msl_m])
        ):
            target = self._stopping_point()
        self.mode = FlightMode.AUTO_LOITER
        self._start_goto(target, yaw_rad)
        return CommandResult(True, "")

    @property
    def cruise_speed_m_s(self) -> float:
        """Horizontal speed of missions, gotos and RTL: DO_CHANGE_SPEED's, else MPC_XY_CRUISE, at most
        MPC_XY_VEL_MAX."""
        p = self.params.values
        v = p.MPC_XY_CRUISE if self._cruise_override_m_s is None else self._cruise_override_m_s
        return min(v, p.MPC_XY_VEL_MAX)

    @property
    def climb_speed_m_s(self) -> float:
        p = self.params.values
        return p.MPC_Z_VEL_MAX_UP if self._climb_override_m_s is None else self._climb_override_m_s

    @property
    def descent_speed_m_s(self) -> float:
        p = self.params.values
        return p.MPC_Z_VEL_MAX_DN if self._descent_override_m_s is None else self._descent_override_m_s

    def change_speed(self, speed_m_s: float, speed_type: int = 1) -> CommandResult:
        """DO_CHANGE_SPEED: ``speed_type`` 0/1 horizontal (air or ground speed: the same for a
        multicopter), 2 climb, 3 descent; ``speed_m_s`` −1 leaves it, −2 returns it to its parameter."""
        if speed_type not in (0, 1, 2, 3):
            return self._reject(f"Change speed denied: speed type {speed_type!r} is not 0..3")
        if speed_m_s == -1.0:
            return CommandResult(True, "")
        if not (speed_m_s == -2.0 or (math.isfinite(speed_m_s) and speed_m_s > 0)):
            return self._reject(f"Change speed denied: {speed_m_s!r} m/s is not a positive speed")
        value = None if speed_m_s == -2.0 else float(speed_m_s)
        if speed_type in (0, 1):
            self._cruise_override_m_s = value
        else:
            # Within the parameter's own range: a mission asks no more, and no less, than a ground
            # station setting it could.
            name = "MPC_Z_VEL_MAX_UP" if speed_type == 2 else "MPC_Z_VEL_MAX_DN"
            field = next(f for f in dataclasses.fields(self.params.values) if f.name == name)
            lo, hi = float(field.metadata["min"]), float(field.metadata["max"])
            if value is not None and value < lo:
                return self._reject(f"Change speed denied: {value:g} m/s is below {name}'s minimum {lo:g}")
            value = None if value is None else min(value, hi)
            if speed_type == 2:
                self._climb_override_m_s = value
            else:
                self._descent_override_m_s = value
        if self._segment is not None:
            self._segment.set_speed(self.cruise_speed_m_s, self.climb_speed_m_s, self.descent_speed_m_s)
        return CommandResult(True, "")

    # Offboard --------------------------------------------------------------------------------------------

    def set_offboard_setpoint(self, sp: OffboardSetpoint) -> CommandResult:
        """Stream setpoints (≥ 2 Hz) before and while in OFFBOARD."""
        if sp.attitude_q_nb_wxyz is not None or sp.rates_frd_rad_s is not None:
            kind = "attitude" if sp.attitude_q_nb_wxyz is not None else "body-rate"
            if math.isnan(sp.thrust):
                # THROTTLE_IGNORE: PX4 keeps the thrust of the last attitude or rate setpoint.
                last = self._offboard
                if last is None or (last.attitude_q_nb_wxyz is None and last.rates_frd_rad_s is None):
                    return self._reject(f"Offboard {kind} setpoint denied: thrust ignored, and no earlier "
                                        "attitude or rate setpoint to keep it from")
                sp = dataclasses.replace(sp, thrust=last.thrust)
            if not (math.isfinite(sp.thrust) and 0.0 <= sp.thrust <= 1.0):
                return self._reject(f"Offboard {kind} setpoint denied: thrust {sp.thrust} outside [0, 1]")
            if sp.attitude_q_nb_wxyz is None and (
                len(sp.rates_frd_rad_s) != 3 or any(math.isinf(w) for w in sp.rates_frd_rad_s)
            ):
                return self._reject(
                    f"Offboard body-rate setpoint denied: rates {sp.rates_frd_rad_s} must be 3 finite "
                    "values (or NaN: 0) in rad/s"
                )
        self._offboard = sp
        self._offboard_t_us = self.t_us
        return CommandResult(True, "")

    def set_offboard_position(self, p_ned_m, yaw_rad: float = math.nan) -> CommandResult:
        return self.set_offboard_setpoint(OffboardSetpoint(position_ned_m=tuple(p_ned_m), yaw_rad=yaw_rad))

    def set_offboard_velocity(
        self, v_ned_m_s, yaw_rad: float = math.nan, yaw_rate_rad_s: float = math.nan
    ) -> CommandResult:
        return self.set_offboard_setpoint(
            OffboardSetpoint(
                velocity_ned_m_s=tuple(v_ned_m_s), yaw_rad=yaw_rad, yaw_rate_rad_s=yaw_rate_rad_s
            )
        )

    def set_offboard_acceleration(self, a_ned_m_s2, yaw_rad: float = math.nan) -> CommandResult:
        return self.set_offboard_setpoint(
            OffboardSetpoint(acceleration_ned_m_s2=tuple(a_ned_m_s2), yaw_rad=yaw_rad)
        )

    def set_offboard_rates(self, w_frd_rad_s, thrust: float) -> CommandResult:
        """Body rates (FRD, rad/s) with a collective thrust (normalized: of the maximum, [0, 1])."""
        return self.set_offboard_setpoint(
            OffboardSetpoint(rates_frd_rad_s=tuple(float(w) for w in w_frd_rad_s), thrust=float(thrust))
        )

    def set_offboard_attitude(self, q_nb_wxyz, thrust: float) -> CommandResult:
        if not 0.0 <= thrust <= 1.0:
            return self._reject(f"Offboard attitude denied: thrust {thrust} outside [0, 1]")
        return self.set_offboard_setpoint(
            OffboardSetpoint(attitude_q_nb_wxyz=tuple(q_nb_wxyz), thrust=thrust)
        )

    # Manual flight (MANUAL_CONTROL in POSCTL and ALTCTL) ---------------------------------------------

    def manual_control(self, *, pitch: float, roll: float, throttle: float, yaw: float) -> CommandResult:
        """The sticks of a MANUAL_CONTROL (PX4 semantics), flown in POSCTL and ALTCTL.

        pitch, roll, yaw ∈ [−1, 1] (forward, right, clockwise +); throttle ∈ [0, 1] with 0.5 the
        centre (hold altitude). Send them at ≥ 1/COM_RC_LOSS_T Hz (QGroundControl sends 25 Hz);
        when they stop, the RC-loss failsafe NAV_RCL_ACT follows (see :meth:`_rc_loss_failsafe`).
        """
        for name, v, lo in (
            ("pitch", pitch, -1.0),
            ("roll", roll, -1.0),
            ("throttle", throttle, 0.0),
            ("yaw", yaw, -1.0),
        ):
            if not (
                isinstance(v, int | float | np.floating | np.integer) and math.isfinite(v) and lo <= v <= 1.0
            ):
                return self._reject(f"Manual control denied: {name} = {v!r} outside [{lo:g}, 1]")
        self._sticks = ManualInput(float(pitch), float(roll), float(throttle), float(yaw), self.t_us)
        if self._rc_lost:
            self._rc_lost = False
            self._event(SEV_INFO, "Manual control regained")
        self._stick_override(max(abs(pitch), abs(roll), abs(yaw)))
        return CommandResult(True, "")

    def _stick_override(self, deflection: float) -> None:
        """PX4's COM_RC_OVERRIDE: a pilot who moves the sticks in flight takes over in POSCTL.

        Roll, pitch or yaw beyond COM_RC_STICK_OV of full deflection; not the throttle, which a
        joystick without a centring throttle holds away from the centre all the time. (PX4 looks at
        the sticks' movement; a deflection is what a MANUAL_CONTROL stream shows of it.)
        """
        p = self.params.values
        if not self.armed or self.landed or deflection <= p.COM_RC_STICK_OV / 100.0:
            return
        auto = self.mode.main_mode == FlightMode.AUTO_LOITER.main_mode
        if (auto and p.COM_RC_OVERRIDE & 1) or (self.mode == FlightMode.OFFBOARD and p.COM_RC_OVERRIDE & 2):
            self._event(SEV_WARNING, "Pilot took over position control using sticks")
            self._enter_mode(FlightMode.POSCTL)

    def _sticks_fresh(self) -> bool:
        st = self._sticks
        return st is not None and self.t_us - st.t_us <= self.params.get("COM_RC_LOSS_T") * 1e6

    def _rc_loss_failsafe(self) -> None:
        """Sticks silent for COM_RC_LOSS_T: PX4's RC-loss failsafe, NAV_RCL_ACT, in manual flight.

        Only POSCTL / ALTCTL in the air react (the autonomous modes do not need the sticks, and on the
        ground the auto-disarm follows): 1 Hold, 2 Return (PX4's default), 3 Land; 0 keeps the mode
        with the sticks taken as centred (hold position / altitude). The mode does not come back by
        itself when the sticks return; the pilot switches back, as after a PX4 failsafe.
        """
        act = int(self.params.get("NAV_RCL_ACT"))
        flying = self.armed and not self.landed and self.mode in _MANUAL_MODES
        if not flying:
            self._event(SEV_WARNING, "Manual control lost")
            return
        target = {1: FlightMode.AUTO_LOITER, 2: FlightMode.AUTO_RTL, 3: FlightMode.AUTO_LAND}.get(act)
        if target is None:
            self._event(SEV_WARNING, "Manual control lost: no failsafe (NAV_RCL_ACT 0), holding")
            return
        self._event(SEV_CRITICAL, f"Manual control lost: failsafe {target.px4_name}")
        # A failsafe in force (PX4's NAV_RCL_ACT action, cleared by a mode switch or a disarm): HEARTBEAT
        # says CRITICAL, and a later failsafe acts only if it is worse.
        self._failsafe_rank = max(self._failsafe_rank, _ACTION_RANK[_FAILSAFE_ACTION_OF_MODE[target]])
        self._enter_mode(target)

    def _start_manual(self) -> None:
        # Brake from the present velocity (no setpoint jump), then hold where the vehicle stopped.
        self._man_v_ref = self.estimate.v_ned_m_s.copy()
        self._man_lock[:] = np.nan
        self._man_yaw = self._yaw_now()
        self._segment = None
        self._phase = _Phase.MANUAL

    def _manual_setpoint(self, S: np.ndarray, dt: float) -> int:
        """POSCTL / ALTCTL: the sticks → a trajectory setpoint (PX4 FlightTaskManualPosition/Altitude).

        Throttle: climb rate, ±MPC_Z_VEL_MAX_UP/DN at full deflection, slewed at MPC_ACC_UP_MAX /
        MPC_ACC_DOWN_MAX; centred, the altitude where the reference stopped is held. Yaw: a yaw rate
        of up to MPC_MAN_Y_MAX; centred, the heading is held. Roll/pitch, in the heading frame:
        POSCTL a horizontal velocity of up to MPC_VEL_MANUAL slewed at MPC_ACC_HOR_MAX, the position
        held once the reference has stopped; ALTCTL a tilt of the stick fraction of MPC_MAN_TILT_MAX
        (a horizontal acceleration g·tan(tilt) at constant altitude; centred: level, no position hold).
        Every axis has the deadzone MPC_HOLD_DZ and its expo. Stale sticks count as centred.
        """
        p = self.params.values
        est = self.estimate
        st = self._sticks if self._sticks_fresh() else None
        if st is None:
            sp_x = sp_y = s_z = s_r = 0.0
        else:
            sp_x = expo_deadzone(st.pitch, p.MPC_XY_MAN_EXPO, p.MPC_HOLD_DZ)
            sp_y = expo_deadzone(st.roll, p.MPC_XY_MAN_EXPO, p.MPC_HOLD_DZ)
            s_z = expo_deadzone(2.0 * st.throttle - 1.0, p.MPC_Z_MAN_EXPO, p.MPC_HOLD_DZ)
            s_r = expo_deadzone(st.yaw, p.MPC_YAW_EXPO, p.MPC_HOLD_DZ)
        vz_cmd = -s_z * (p.MPC_Z_VEL_MAX_UP if s_z > 0.0 else p.MPC_Z_VEL_MAX_DN)
        if self._phase != _Phase.MANUAL:
            if not self.landed:
                self._start_manual()
            elif vz_cmd < 0.0:
                # Throttle above centre on the ground: take off on the sticks.
                self._start_manual()
                self._man_v_ref[:] = 0.0
                self._man_lock[:2] = est.p_ned_m[:2]
            else:
                self._phase = _Phase.IDLE
                return C.CTRL_IDLE
        # Vertical.
        vz = self._man_v_ref[2]
        lock = self._man_lock
        if vz_cmd != 0.0 and math.isfinite(lock[2]):
            vz = _clip(p.MPC_Z_P * (lock[2] - est.p_ned_m[2]), -p.MPC_Z_VEL_MAX_UP, p.MPC_Z_VEL_MAX_DN)
            lock[2] = math.nan
        dv = vz_cmd - vz
        lim = (p.MPC_ACC_UP_MAX if dv < 0.0 else p.MPC_ACC_DOWN_MAX) * dt
        dv = _clip(dv, -lim, lim)
        vz += dv
        self._man_v_ref[2] = vz
        if vz_cmd == 0.0 and vz == 0.0:
            if not math.isfinite(lock[2]):
                lock[2] = est.p_ned_m[2]
            S[C.S_POS + 2] = lock[2]
            S[C.S_VEL + 2] = 0.0
        else:
            S[C.S_VEL + 2] = vz
            S[C.S_ACC + 2] = dv / dt
        # Yaw.
        yaw_now = self._yaw_now()
        if s_r != 0.0:
            S[C.S_YAWRATE] = s_r * math.radians(p.MPC_MAN_Y_MAX)
            self._man_yaw = math.nan
        else:
            if not math.isfinite(self._man_yaw):
                self._man_yaw = yaw_now
            S[C.S_YAW] = self._man_yaw
        # Horizontal, sticks in the heading frame.
        n = math.hypot(sp_x, sp_y)
        if n > 1.0:
            sp_x, sp_y, n = sp_x / n, sp_y / n, 1.0
        c, sn = math.cos(yaw_now), math.sin(yaw_now)
        dir_n, dir_e = c * sp_x - sn * sp_y, sn * sp_x + c * sp_y  # |dir| = n
        if self.mode == FlightMode.ALTCTL:
            lock[:2] = np.nan
            if n > 0.0:
                a_h = self.airframe.gravity_m_s2 * math.tan(n * math.radians(p.MPC_MAN_TILT_MAX))
                S[C.S_ACC] = a_h * dir_n / n
                S[C.S_ACC + 1] = a_h * dir_e / n
            else:
                S[C.S_ACC : C.S_ACC + 2] = 0.0
            self._man_v_ref[:2] = est.v_ned_m_s[:2]  # a switch to POSCTL brakes from here
        else:
            v_cmd = np.array((dir_n, dir_e)) * p.MPC_VEL_MANUAL
            v_ref = self._man_v_ref[:2]
            if n > 0.0 and math.isfinite(lock[0]):
                # Leaving the hold: start from the velocity the position loop was asking for.
                v_ref[:] = p.MPC_XY_P * (lock[:2] - est.p_ned_m[:2])
                lock[:2] = np.nan
            dvh = v_cmd - v_ref
            nd = math.hypot(dvh[0], dvh[1])
            lim = p.MPC_ACC_HOR_MAX * dt
            if nd > lim:
                dvh *= lim / nd
                v_ref += dvh
            else:
                v_ref[:] = v_cmd  # exactly: a centred stick ends at exactly zero
            if n == 0.0 and v_ref[0] == 0.0 and v_ref[1] == 0.0:
                if not math.isfinite(lock[0]):
                    lock[:2] = est.p_ned_m[:2]
                S[C.S_POS : C.S_POS + 2] = lock[:2]
                S[C.S_VEL : C.S_VEL + 2] = 0.0
            else:
                S[C.S_VEL : C.S_VEL + 2] = v_ref
                S[C.S_ACC : C.S_ACC + 2] = dvh / dt
        return C.CTRL_POS

    # Missions --------------------------------------------------------------------------------------------

    def validate_mission(self, items: Sequence[MissionItem]) -> list[MissionItem]:
        """The items, checked as :meth:`load_mission` checks them (the item rules of
        :func:`mavsitl.mission.validate_mission` and what only this vehicle knows, e.g. a takeoff
        altitude not above home); raises :class:`MissionError`, whose ``result`` is the
        MAV_MISSION_RESULT to answer. Changes nothing."""
        items = missionlib.validate_mission(items)
        self._resolve(items)
        return items

    def load_mission(self, items: Sequence[MissionItem]) -> CommandResult:
        """Validate and store a mission; raises nothing, returns (False, reason) when it cannot be flown.

        Use :meth:`validate_mission` to get the :class:`MissionError` itself (with its ``result``).
        """
        try:
            items = missionlib.validate_mission(items)
            legs = self._resolve(items)
        except MissionError as exc:
            return self._reject(f"Mission rejected: {exc}")
        if self.mode == FlightMode.AUTO_MISSION and self.armed and not self.landed:
            self._enter_hold_here()
            self.mode = FlightMode.AUTO_LOITER
        self.mission = items
        self._legs = legs
        self.mission_current = 0
        self.mission_reached = -1
        self._jump_counts = {}
        self.mission_state = MissionState.NOT_STARTED if items else MissionState.NO_MISSION
        self._item_state = "start"
        return CommandResult(True, "")

    def clear_mission(self) -> CommandResult:
        return self.load_mission([])

    def _resolve(self, items: list[MissionItem]) -> dict[int, _Leg]:
        legs: dict[int, _Leg] = {}
        acc_default = self.params.get("NAV_ACC_RAD")
        for it in items:
            if not it.is_nav:
                continue
            target = None
            alt_rel = math.nan
            if it.command != mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                alt_rel = it.altitude_relative(self.origin.alt_msl_m) if math.isfinite(it.z) else math.nan
                if it.has_position:
                    target = np.array(
                        self.frame.to_ned(
                            it.lat_deg,
                            it.lon_deg,
                            self.origin.alt_msl_m + (alt_rel if math.isfinite(alt_rel) else 0.0),
                        )
                    )
            acc = (
                it.param2
                if it.command == mavlink.MAV_CMD_NAV_WAYPOINT and math.isfinite(it.param2) and it.param2 > 0
                else acc_default
            )
            hold = 0.0
            if it.command in (
                mavlink.MAV_CMD_NAV_WAYPOINT,
                mavlink.MAV_CMD_NAV_LOITER_TIME,
            ) and math.isfinite(it.param1):
                hold = max(0.0, it.param1)
            yaw = (
                math.radians(it.param4)
                if it.command == mavlink.MAV_CMD_NAV_WAYPOINT and math.isfinite(it.param4)
                else math.nan
            )
            # Flown as PX4's navigator flies it on a multicopter (LOITER_TO_ALT as a waypoint, the VTOL
            # takeoff and landing as the multicopter's); a navigation item the navigator has no flight
            # of its own for goes to its position as a waypoint with no hold, never stops the mission.
            flown = getattr(it, "flown_as", it.command)
            if flown not in missionlib.FLOWN_COMMANDS:
                flown = mavlink.MAV_CMD_NAV_WAYPOINT
            if flown == mavlink.MAV_CMD_NAV_TAKEOFF and alt_rel <= 0:
                raise MissionError(
                    it.seq,
                    f"NAV_TAKEOFF: altitude {alt_rel:.1f} m is not above home",
                    mavlink.MAV_MISSION_INVALID_PARAM7,
                )
            legs[it.seq] = _Leg(it.seq, flown, target, alt_rel, acc, hold, yaw)
        return legs

    def reached_since(self, count: int) -> list[int]:
        """The seqs reached after the ``count``-th reach, oldest first (for MISSION_ITEM_REACHED).

        Several can be reached in one tick (a takeoff, then the DO_ items that follow it); a GCS keeps
        the ``mission_reached_count`` it announced last and sends one message per seq returned. Only
        the latest 64 are kept.
        """
        n = self.mission_reached_count - int(count)
        if n <= 0:
            return []
        return list(self._reached_seqs)[-min(n, len(self._reached_seqs)) :]

    def start_mission(self) -> CommandResult:
        if not self.mission:
            return self._reject("Mission start denied: no mission loaded")
        if self.mission_state == MissionState.COMPLETE:
            self.mission_current = 0
            self._jump_counts = {}
        self._item_state = "start"
        self._enter_mode(FlightMode.AUTO_MISSION)
        return CommandResult(True, "")

    def set_mission_current(self, seq: int) -> CommandResult:
        if not 0 <= seq < len(self.mission):
            return self._reject(
                f"Set mission current denied: item {seq} does not exist "
                f"(mission has {len(self.mission)} items)"
            )
        self.mission_current = int(seq)
        self._item_state = "start"
        if self.mission_state == MissionState.COMPLETE:
            self.mission_state = MissionState.NOT_STARTED
        if self.mode == FlightMode.AUTO_MISSION and self.armed:
            self._start_mission_item()
        return CommandResult(True, "")

    def _start_mission_item(self) -> None:
        """Begin (or resume) the current item; DO_ items are executed on the spot."""
        self.mission_state = MissionState.ACTIVE
        p = self.params.values
        self.mission_current = self._next_nav_item(self.mission_current, self._jump_counts, self._do_item)
        if self.mission_current >= len(self.mission):
            self.mission_state = MissionState.COMPLETE
            self._event(SEV_INFO, "Mission finished, loitering")
            self.mode = FlightMode.AUTO_LOITER
            if not self.landed and self._phase != _Phase.HOLD:
                self._enter_hold_here()
            # Holding at the last waypoint already: stay there (PX4 loiters at the last setpoint).
            return
        it = self.mission[self.mission_current]
        if it.command == mavlink.MAV_CMD_NAV_DELAY:
            # PX4's NAV_DELAY: hold where the vehicle is for param1 s, then go on (its reach at the
            # end). param1 < 0 waits for a time of day (params 5-7), which mavsitl does not: no wait.
            delay = it.param1 if math.isfinite(it.param1) else -1.0
            if delay < 0:
                self._event(SEV_WARNING, f"Mission item {it.seq}: time-of-day delay not supported"[:50])
            if not self.landed and self._phase != _Phase.HOLD:
                self._enter_hold_here()
            self._item_state = "delay"
            self._item_t_us = self.t_us
            self._delay_s = max(delay, 0.0)
            return
        leg = self._legs[self.mission_current]
        self._item_state = "fly"
        self._item_t_us = self.t_us
        est = self.estimate
        if leg.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            if self.landed:
                self._start_takeoff(leg.alt_rel_m)
            else:
                target = est.p_ned_m.copy()
                target[2] = self.home_ned[2] - leg.alt_rel_m
                self._start_goto(target, math.nan)
        elif leg.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._event(SEV_INFO, f"Mission item {leg.seq}: return to launch")
            self.mode = FlightMode.AUTO_RTL
            self._start_rtl()
        elif leg.command == mavlink.MAV_CMD_NAV_LAND:
            if leg.target_ned is not None:
                target = leg.target_ned.copy()
                target[2] = est.p_ned_m[2]
                self._start_goto(target, math.nan)
                self._item_state = "to_land"
            else:
                self._start_land(est.p_ned_m[:2])
                self._item_state = "landing"
        elif self.landed:
            # A mission that starts on the ground without a takeoff item: take off first (PX4).
            alt = max(p.MIS_TAKEOFF_ALT, leg.alt_rel_m if math.isfinite(leg.alt_rel_m) else 0.0)
            self._start_takeoff(alt)
            self._item_state = "implicit_takeoff"
        else:
            target = leg.target_ned.copy() if leg.target_ned is not None else est.p_ned_m.copy()
            self._goto_leg(target, leg)

    def _next_nav_item(self, i: int, jumps: dict[int, int], visit=None) -> int:
        """The index of the first navigation item at or after ``i``, the DO_JUMPs followed as they run
        (their counters in ``jumps`` counted, the counters of the jumps inside a loop jumped back over
        restarted: nested loops), ``visit`` called on each other item passed; len(mission) at the end.
        A NAV_DELAY is stopped at as well: the mission waits there (no leg of its own, so the
        fly-through's look-ahead ends at it and the waypoint before it is stopped at).

        The one walk the mission runs (on ``self._jump_counts``, executing the DO_ items) and the
        fly-through looks ahead with (on a copy): a corner turns onto the leg that is then flown.
        """
        n = len(self.mission)
        # A jump loop with no navigation item in it would never end: bounded (each pass through a
        # repeated jump counts; 64 passes per item is past any mission a GCS uploads).
        for _ in range(64 * (n + 1)):
            if i >= n:
                return n
            it = self.mission[i]
            if it.command == mavlink.MAV_CMD_DO_JUMP:
                target, repeat = int(it.param1), int(it.param2)
                done = jumps.get(it.seq, 0)
                if repeat < 0 or done < repeat:
                    jumps[it.seq] = done + 1
                    # Restart the jump counters of the jumps inside the loop (nested loops).
                    for s in list(jumps):
                        if target <= s < it.seq:
                            del jumps[s]
                    i = target
                else:
                    i += 1
                continue
            if not it.is_nav and it.command != mavlink.MAV_CMD_NAV_DELAY:
                if visit is not None:
                    visit(it)
                i += 1
                continue
            return i
        return n

    def _do_item(self, it: MissionItem) -> None:
        """Execute a DO_ item on the spot (the mission passes it on its way to the next NAV item)."""
        if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            # The link validates uploads; a mission set in code may still hold anything, and a bad
            # item is skipped with a warning rather than stopping the flight.
            kind = it.param1 if math.isfinite(it.param1) else -1.0
            speed = it.param2 if math.isfinite(it.param2) else -1.0
            try:
                if int(kind) in (0, 1, 2, 3):
                    r = self.change_speed(speed, int(kind))
                    if not r.accepted:
                        raise ValueError(r.reason)
            except ValueError as exc:
                self._event(SEV_WARNING, f"Mission item {it.seq}: speed not changed ({exc})"[:50])
        else:
            # The camera, mount and servo items (and the skipped ones' warning): done on the spot.
            self._payload_item(it)
        self._reached(it.seq)

    def _flythrough_path(self, leg: _Leg) -> tuple[tuple[np.ndarray, float], ...]:
        """The waypoints flown through after ``leg``'s, each with its acceptance radius, the last one
        stopped at; empty if ``leg``'s waypoint is stopped at.

        PX4 (Mission::setActiveMissionItems) gives the flight task the next position item, which it flies
        through the current one towards, unless a multicopter is to brake for a hold time (or an item
        that waits); the next position item is found following the DO_JUMPs as they would run. mavsitl
        flies through towards a waypoint or a loiter; not into a takeoff, a landing (flown as PX4's
        move-to-land, level, then down) or a return, whose legs start from a stop. The path goes on
        (the corner speeds planned so that every leg can brake to the next corner's) for straight parts
        twice as long as the distance to stop from the fastest speed, or 32 waypoints: its end, taken
        as a stop, then caps neither this corner nor the next one, which this one's speed depends on.
        """
        if leg.hold_s > 0.0 or leg.target_ned is None or leg.command in _STOP_COMMANDS:
            return ()
        p = self.params.values
        v = max(self.cruise_speed_m_s, self.climb_speed_m_s, self.descent_speed_m_s)
        horizon = v * v / min(p.MPC_ACC_HOR, 0.5 * p.MPC_ACC_UP_MAX) + 1.0
        jumps = dict(self._jump_counts)
        path: list[tuple[np.ndarray, float]] = []
        prev, prev_acc, dist = leg.target_ned, leg.acceptance_m, 0.0
        i = self.mission_current + 1
        while len(path) < 32 and dist < horizon:
            i = self._next_nav_item(i, jumps)
            nxt = self._legs.get(i)
            if nxt is None or nxt.target_ned is None or nxt.command in _NOT_FLOWN_INTO:
                break
            path.append((nxt.target_ned.copy(), nxt.acceptance_m))
            # The straight part at least (an arc's d is at most the acceptance radius): braked on.
            dist += max(0.0, float(np.linalg.norm(nxt.target_ned - prev)) - prev_acc - nxt.acceptance_m)
            prev, prev_acc = nxt.target_ned, nxt.acceptance_m
            if nxt.hold_s > 0.0 or nxt.command in _STOP_COMMANDS:
                break
            i += 1
        return tuple(path)

    def _payload_where(self) -> dict:
        est = self.estimate
        lat, lon, alt = self.frame.to_geodetic(*(float(v) for v in est.p_ned_m))
        return {
            "t_us": self.t_us, "lat_deg": lat, "lon_deg": lon, "alt_msl_m": alt, "q_nb_wxyz": est.q_nb_wxyz
        }

    def _payload_item(self, it: MissionItem) -> None:
        ev = self.payload.execute(it, **self._payload_where())
        if ev:
            self._event(*ev)

    def _reached(self, seq: int) -> None:
        self.mission_reached = seq
        self.mission_reached_count += 1
        self._reached_seqs.append(seq)
        self._event(SEV_INFO, f"Mission item {seq} reached")

    def _mission_tick(self) -> None:
        if self.mission_state != MissionState.ACTIVE or self.mission_current >= len(self.mission):
            return
        if self._item_state == "delay":
            if self.t_us - self._item_t_us >= self._delay_s * 1e6:
                self._reached(self.mission[self.mission_current].seq)
                self.mission_current += 1
                self._item_state = "start"
                self._start_mission_item()
            return
        leg = self._legs.get(self.mission_current)
        if leg is None:
            return
        est = self.estimate
        p = self.params.values
        t = self.t_us
        if self._item_state == "implicit_takeoff":
            if self._phase == _Phase.HOLD:
                self._start_mission_item_after_takeoff(leg)
            return
        if self._item_state == "to_land":
            if self._segment is None or self._segment.done:
                self._start_land(leg.target_ned[:2])
                self._item_state = "landing"
            return
        if self._item_state == "landing":
            return  # completion is the landing detection
        if self._item_state == "fly":
            if leg.command == mavlink.MAV_CMD_NAV_TAKEOFF:
                alt = self.home_ned[2] - est.p_ned_m[2]
                if (
                    self._phase == _Phase.HOLD
                    or abs(alt - leg.alt_rel_m) < p.NAV_MC_ALT_RAD
                    and (self._segment is None or self._segment.done)
                ):
                    self._advance(leg)
                return
            target = leg.target_ned if leg.target_ned is not None else self._hold_p
            d = est.p_ned_m - target
            inside = math.hypot(d[0], d[1]) <= leg.acceptance_m and abs(d[2]) <= p.NAV_MC_ALT_RAD
            seg = self._segment
            if seg is not None and seg.successor is not None:
                seg = seg.successor  # this leg's, chained to the arc still flown into it
            if seg is not None and seg.corner is not None and not seg.done and self._phase == _Phase.GOTO:
                # Flown through: inside the acceptance radius, no hold, the next item at once (PX4). PX4
                # declares the reach on entering the radius; mavsitl when the setpoint is past its arc's
                # closest approach to the waypoint as well (the middle of the arc planned; far earlier on a
                # wider arc, entered too fast, whose middle is metres away): the same trajectory, the reach
                # up to half an arc later; on the radius' edge the estimate's error decides whether the
                # vehicle really was inside.
                if inside and seg.past_corner_middle:
                    self._reached(leg.seq)
                    self.reached_log.append((leg.seq, t, math.hypot(d[0], d[1])))
                    self.mission_current += 1
                    self._item_state = "start"
                    self._start_mission_item()
                elif seg.exited:
                    # The setpoint is through the arc and the vehicle lags outside the radius (a strong
                    # wind): PX4 never reports a waypoint outside its acceptance radius, its navigator
                    # keeps it the current item, and the trajectory goes to it until the vehicle is
                    # inside. So the waypoint is flown to and stopped at, reached once inside.
                    self._start_goto(target, leg.yaw_rad, keep_yaw=True)
                return
            seg_done = seg is None or seg.done
            if seg_done and inside:
                self._reached(leg.seq)
                self.reached_log.append((leg.seq, t, math.hypot(d[0], d[1])))
                self._item_state = "hold"
                self._item_t_us = t
            return
        if self._item_state == "hold":
            if leg.command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
                return
            if t - self._item_t_us >= leg.hold_s * 1e6:
                self.mission_current += 1
                self._item_state = "start"
                self._start_mission_item()

    def _start_mission_item_after_takeoff(self, leg: _Leg) -> None:
        target = leg.target_ned.copy() if leg.target_ned is not None else self.estimate.p_ned_m.copy()
        self._goto_leg(target, leg)
        self._item_state = "fly"

    def _goto_leg(self, target: np.ndarray, leg: _Leg) -> None:
        """Fly to a mission waypoint, through it when the mission goes on (see :meth:`_flythrough_path`)."""
        path = self._flythrough_path(leg)
        self._start_goto(target, leg.yaw_rad, corner_to=path[0][0] if path else None,
                         acc_rad_m=leg.acceptance_m, ahead=path)

    def _advance(self, leg: _Leg) -> None:
        self._reached(leg.seq)
        self.mission_current += 1
        self._item_state = "start"
        self._start_mission_item()

    # RTL -------------------------------------------------------------------------------------------------

    def _start_rtl(self) -> None:
        if self.landed:
            self._phase = _Phase.IDLE
            return
        p = self.params.values
        est = self.estimate
        dest, self._rtl_dest_index = return_destination(
            p, self.fence.rally, est.p_ned_m, self.home_ned, self.frame, self.home.alt_msl_m)
        self._rtl_dest = np.asarray(dest, dtype=float)
        alt = self.home_ned[2] - est.p_ned_m[2]
        ret_alt = max(alt, self.home_ned[2] - self._rtl_dest[2] + p.RTL_RETURN_ALT)
        self._rtl_alt = ret_alt
        self._event(SEV_INFO, f"RTL: climbing to {ret_alt:.1f} m above home, then returning")
        target = est.p_ned_m.copy()
        target[2] = self.home_ned[2] - ret_alt
        self._start_goto(self._stopping_point() if alt >= ret_alt - 0.1 else target, math.nan, keep_yaw=True)
        self._rtl_phase = "climb"

    def _rtl_tick(self) -> None:
        p = self.params.values
        dest = self._rtl_dest
        if self._rtl_phase == "climb" and self._segment is not None and self._segment.done:
            target = dest.copy()
            target[2] = self.home_ned[2] - self._rtl_alt
            self._start_goto(target, math.nan)
            self._rtl_phase = "return"
            where = "home" if self._rtl_dest_index < 0 else f"to rally point {self._rtl_dest_index + 1}"
            self._event(SEV_INFO, f"RTL: returning {where}")
        elif self._rtl_phase == "return" and self._segment is not None and self._segment.done:
            if self._rtl_alt > self.home_ned[2] - dest[2] + p.RTL_DESCEND_ALT + 0.1:
                # PX4's RTL: over the destination, down to RTL_DESCEND_ALT above it, where RTL_LAND_DELAY
                # is waited out.
                target = dest.copy()
                target[2] = dest[2] - p.RTL_DESCEND_ALT
                self._start_goto(target, math.nan, keep_yaw=True)
                self._rtl_phase = "descend"
                where = "home" if self._rtl_dest_index < 0 else "the rally point"
                self._event(SEV_INFO, f"RTL: descending to {p.RTL_DESCEND_ALT:.1f} m above {where}")
            else:
                self._rtl_phase = "delay"
                self._phase_t_us = self.t_us
        elif self._rtl_phase == "descend" and self._segment is not None and self._segment.done:
            self._rtl_phase = "delay"
            self._phase_t_us = self.t_us
        elif self._rtl_phase == "delay":
            if p.RTL_LAND_DELAY >= 0 and self.t_us - self._phase_t_us >= p.RTL_LAND_DELAY * 1e6:
                self._rtl_phase = "land"
                self._event(SEV_INFO, "RTL: landing")
                self._start_land(dest[:2])

    # Navigation tasks -----------------------------------------------------------------------------------

    def _yaw_now(self) -> float:
        w, x, y, z = self.estimate.q_nb_wxyz
        return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

    def _stopping_point(self) -> np.ndarray:
        est = self.estimate
        v = est.v_ned_m_s
        a = self.params.get("MPC_ACC_HOR")
        return est.p_ned_m + v * (np.linalg.norm(v) / (2.0 * a))

    def _enter_hold_here(self) -> None:
        self._segment = None
        self._start_goto(self._stopping_point(), math.nan, keep_yaw=True)

    def _start_goto(
        self,
        target: np.ndarray,
        yaw_rad: float,
        *,
        keep_yaw: bool = False,
        corner_to: np.ndarray | None = None,
        acc_rad_m: float = 0.0,
        ahead: Sequence[tuple[np.ndarray, float]] = (),
    ) -> None:
        """Fly to ``target``; with ``corner_to`` (the next leg's end) fly through it (see :class:`Segment`).

        A leg the current segment's corner turns onto is chained to it: it starts where the arc ends,
        at the arc's speed, instead of from the current setpoint."""
        p = self.params.values
        est = self.estimate
        target = np.asarray(target, dtype=float)
        chain = self._chainable(target)
        if chain is not None:
            start, v0 = chain.exit_state()
        else:
            # Continue from the last position setpoint when flying one (no jump), else from the estimate.
            start = (
                self._sp_pos.copy()
                if self._phase in (_Phase.GOTO, _Phase.HOLD, _Phase.TAKEOFF)
                else est.p_ned_m.copy()
            )
            if not np.all(np.isfinite(start)) or np.linalg.norm(start - est.p_ned_m) > 5.0:
                start = est.p_ned_m.copy()
        d = target - start
        if chain is None:
            v0 = float(np.dot(est.v_ned_m_s, d) / np.linalg.norm(d)) if np.linalg.norm(d) > 1e-6 else 0.0
        seg = Segment(
            start,
            target,
            v_xy=self.cruise_speed_m_s,
            v_up=self.climb_speed_m_s,
            v_dn=self.descent_speed_m_s,
            acc_xy=p.MPC_ACC_HOR,
            acc_z=p.MPC_ACC_UP_MAX * 0.5,
            v0=v0,
            corner_to=corner_to,
            acc_rad_m=acc_rad_m,
            ahead=ahead,
        )
        if chain is not None:
            chain.successor = seg
        else:
            self._segment = seg
        if math.isfinite(yaw_rad):
            self._goto_yaw = yaw_rad
        elif not keep_yaw and math.hypot(d[0], d[1]) > 2.0:
            self._goto_yaw = math.atan2(d[1], d[0])
        elif self._phase not in (_Phase.GOTO, _Phase.HOLD) or not math.isfinite(self._goto_yaw):
            self._goto_yaw = self._yaw_now()
        self._phase = _Phase.GOTO

    def _chainable(self, target: np.ndarray) -> Segment | None:
        """The segment under way whose corner turns onto a leg to ``target``, if there is one."""
        seg = self._segment
        if (
            seg is None
            or self._phase != _Phase.GOTO
            or seg.corner is None
            or seg.successor is not None
            or seg.done
            or float(np.max(np.abs(seg.corner.to - target))) > 1e-6
        ):
            return None
        return seg

    def _start_takeoff(self, alt_rel_m: float) -> None:
        if not math.isfinite(alt_rel_m):
            alt_rel_m = self.params.get("MIS_TAKEOFF_ALT")
        p = self.params.values
        est = self.estimate
        start = est.p_ned_m.copy()
        if self.landed:
            start[2] = max(start[2], self.home_ned[2])
        target = start.copy()
        target[2] = self.home_ned[2] - alt_rel_m
        if target[2] >= start[2] - 0.1 and not self.landed:
            self._enter_hold_here()
            return
        self._segment = Segment(
            start,
            target,
            v_xy=self.cruise_speed_m_s,
            v_up=p.MPC_TKO_SPEED,
            v_dn=p.MPC_Z_VEL_MAX_DN,
            acc_xy=p.MPC_ACC_HOR,
            acc_z=p.MPC_ACC_UP_MAX * 0.5,
        )
        self._goto_yaw = self._yaw_now()
        self._phase = _Phase.TAKEOFF
        self._event(SEV_INFO, f"Takeoff to {alt_rel_m:.1f} m above home")

    def _start_land(self, xy: np.ndarray) -> None:
        if self.landed:
            self._phase = _Phase.IDLE
            return
        self._land_xy = np.array(xy, dtype=float)
        self._land_xy_stale = False
        self._goto_yaw = self._yaw_now() if not math.isfinite(self._goto_yaw) else self._goto_yaw
        self._phase = _Phase.LAND
        self.landed_state = mavlink.MAV_LANDED_STATE_LANDING
        self._segment = None
        self._event(SEV_INFO, "Landing")

    def _navigate(self, dt: float) -> int:
        """Fill the setpoint S for this tick; returns the control mode."""
        S = self._S
        S.fill(math.nan)
        if not self.armed or self._terminated:
            if not self.armed:
                self._phase = _Phase.IDLE
            return C.CTRL_OFF
        ctrl = self._navigate_mode(S, dt)
        if self._fd.failed_mask and ctrl == C.CTRL_POS:
            # The rotors left may not balance the yaw torque (a hexa's may, only at the edge of their
            # range): hold whatever heading the vehicle turns to, so that the yaw error does not wind up
            # while the allocation gives yaw up first.
            S[C.S_YAW] = math.nan
            S[C.S_YAWRATE] = math.nan
        return ctrl

    def _navigate_mode(self, S: np.ndarray, dt: float) -> int:
        if self.mode == FlightMode.OFFBOARD:
            return self._offboard_setpoint(S)
        if self.mode is FlightMode.POSCTL or self.mode is FlightMode.ALTCTL:  # no Enum.__hash__ per tick
            return self._manual_setpoint(S, dt)
        if self.mode == FlightMode.AUTO_MISSION:
            self._mission_tick()
        elif self.mode == FlightMode.AUTO_RTL:
            self._rtl_tick()
        phase = self._phase
        if phase == _Phase.IDLE:
            return C.CTRL_IDLE
        if phase in (_Phase.GOTO, _Phase.TAKEOFF, _Phase.HOLD):
            seg = self._segment
            if seg is None:
                S[C.S_POS : C.S_POS + 3] = self._hold_p
            else:
                seg.step(dt, S)
                if seg.done and seg.successor is not None:
                    # The corner's arc is flown: the next leg goes on from its end, at its speed.
                    nxt, left = seg.successor, seg.left_over_s
                    nxt.sd = seg.exit_state()[1]  # above a lowered vmax: braked to it at amax
                    self._segment = seg = nxt
                    seg.step(left, S)
                if seg.done and phase == _Phase.TAKEOFF:
                    self._takeoff_done()
                elif seg.done and phase == _Phase.GOTO:
                    self._phase = _Phase.HOLD
                    self._hold_p = seg.b.copy()
            S[C.S_YAW] = self._goto_yaw
            self._sp_pos[:] = S[C.S_POS : C.S_POS + 3]
            return C.CTRL_POS
        # Land: hold x, y; descend with PX4's speed profile by altitude above home.
        p = self.params.values
        alt = self.home_ned[2] - self.estimate.p_ned_m[2]
        if alt > p.MPC_LAND_ALT1:
            vz = p.MPC_Z_VEL_MAX_DN
        elif alt > p.MPC_LAND_ALT2:
            f = (alt - p.MPC_LAND_ALT2) / max(p.MPC_LAND_ALT1 - p.MPC_LAND_ALT2, 1e-6)
            vz = p.MPC_LAND_SPEED + f * (p.MPC_Z_VEL_MAX_DN - p.MPC_LAND_SPEED)
        else:
            vz = p.MPC_LAND_SPEED
        if self._lpos_failsafe:
            # Descend: level, vertical control only (the horizontal estimate is not to be flown).
            self._land_xy_stale = True
            S[C.S_ACC : C.S_ACC + 2] = 0.0
            S[C.S_VEL + 2] = vz
            S[C.S_YAW] = self._goto_yaw
            return C.CTRL_POS
        if self._land_xy_stale:
            self._land_xy_stale = False
            self._land_xy = self.estimate.p_ned_m[:2].copy()
        S[C.S_POS] = self._land_xy[0]
        S[C.S_POS + 1] = self._land_xy[1]
        S[C.S_VEL : C.S_VEL + 3] = (0.0, 0.0, vz)
        S[C.S_YAW] = self._goto_yaw
        return C.CTRL_POS

    def _takeoff_done(self) -> None:
        self._phase = _Phase.HOLD
        self._hold_p = self._segment.b.copy()
        self.landed_state = mavlink.MAV_LANDED_STATE_IN_AIR
        if self.mode == FlightMode.AUTO_TAKEOFF:
            self._event(SEV_INFO, "Takeoff complete, holding")
            self.mode = FlightMode.AUTO_LOITER

    def _offboard_setpoint(self, S: np.ndarray) -> int:
        sp = self._offboard
        if sp is None:
            return C.CTRL_IDLE
        self._phase = _Phase.HOLD
        if sp.attitude_q_nb_wxyz is not None:
            S[C.S_Q : C.S_Q + 4] = sp.attitude_q_nb_wxyz
            S[C.S_THRUST] = sp.thrust
            S[C.S_YAWRATE] = sp.yaw_rate_rad_s
            return C.CTRL_ATT
        if sp.rates_frd_rad_s is not None:
            S[C.S_RATE : C.S_RATE + 3] = sp.rates_frd_rad_s
            S[C.S_THRUST] = sp.thrust
            return C.CTRL_RATE
        if sp.position_ned_m is not None:
            S[C.S_POS : C.S_POS + 3] = sp.position_ned_m
        if sp.velocity_ned_m_s is not None:
            S[C.S_VEL : C.S_VEL + 3] = sp.velocity_ned_m_s
        if sp.acceleration_ned_m_s2 is not None:
            S[C.S_ACC : C.S_ACC + 3] = sp.acceleration_ned_m_s2
        S[C.S_YAW] = (
            sp.yaw_rad
            if math.isfinite(sp.yaw_rad)
            else (math.nan if math.isfinite(sp.yaw_rate_rad_s) else self._yaw_now())
        )
        S[C.S_YAWRATE] = sp.yaw_rate_rad_s
        if self.landed and not self._offboard_wants_up(sp):
            return C.CTRL_IDLE
        return C.CTRL_POS

    def _offboard_wants_up(self, sp: OffboardSetpoint) -> bool:
        if sp.position_ned_m is not None and math.isfinite(sp.position_ned_m[2]):
            return sp.position_ned_m[2] < self.home_ned[2] - 0.3
        if sp.velocity_ned_m_s is not None and math.isfinite(sp.velocity_ned_m_s[2]):
            return sp.velocity_ned_m_s[2] < -0.1
        if sp.acceleration_ned_m_s2 is not None and math.isfinite(sp.acceleration_ned_m_s2[2]):
            return sp.acceleration_ned_m_s2[2] < -0.1
        return False

    # Status ------------------------------------------------------------------------------------------------

    @property
    def setpoint(self) -> np.ndarray:
        """The last trajectory setpoint vector (see mavsitl.autopilot.control S_*)."""
        return self._S

    @property
    def control_mode(self) -> int:
        """The controller mode of the last tick (mavsitl.autopilot.control CTRL_*)."""
        return self._ctrl

    def trajectory_setpoint(self) -> np.ndarray:
        """A copy of the last trajectory setpoint vector (S_*): the link's streams keep it past the tick."""
        return self._S.copy()

    @property
    def in_failsafe(self) -> bool:
        """PX4's vehicle_status.failsafe (see :attr:`Status.failsafe`). A termination never clears;
        everything else needs the vehicle armed, as PX4 selects no action while disarmed."""
        if self._terminated:
            return True
        return self.armed and (self._failsafe_rank > 0 or self._lpos_failsafe)

    @property
    def status(self) -> Status:
        est = self.estimate
        p = tuple(float(v) for v in est.p_ned_m)
        if est.valid:
            lat, lon, alt = self.frame.to_geodetic(*p)
        else:
            lat, lon, alt = math.nan, math.nan, math.nan
        converged, _ = (True, "") if self._truth_mode else self.ekf.converged()
        ok, why = self.prearm_check() if not self.armed else (True, "")
        yaw = math.degrees(self._yaw_now()) % 360.0
        bat = self._battery
        return Status(
            t_us=self.t_us,
            armed=self.armed,
            mode=self.mode,
            mode_name=self.mode.px4_name,
            custom_mode=self.mode.custom_mode,
            landed_state=self.landed_state,
            mission_count=len(self.mission),
            mission_current=self.mission_current,
            mission_reached=self.mission_reached,
            mission_reached_count=self.mission_reached_count,
            mission_state=self.mission_state,
            home=self.home,
            home_ned_m=tuple(float(v) for v in self.home_ned),
            p_ned_m=p,
            v_ned_m_s=tuple(float(v) for v in est.v_ned_m_s),
            q_nb_wxyz=tuple(float(v) for v in est.q_nb_wxyz),
            w_frd_rad_s=tuple(float(v) for v in est.w_frd_rad_s),
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=alt,
            alt_rel_m=float(self.home_ned[2] - p[2]),
            heading_deg=yaw,
            estimate_valid=bool(est.valid),
            estimate_converged=converged,
            prearm_ok=ok,
            prearm_reason=why,
            sensors=self.sensor_health(),
            thrust=self.controller.thrust,
            cruise_speed_m_s=self.cruise_speed_m_s,
            battery_voltage_V=math.nan if bat is None else float(bat.voltage_V),
            battery_current_A=math.nan if bat is None else float(bat.current_A),
            battery_remaining_pct=-1 if bat is None else round(100.0 * bat.remaining),
            manual_input=self._sticks_fresh(),
            estimator_flags=EKF_HEALTHY if self._truth_mode else self.ekf.status_flags(),
            estimator_test_ratios=tuple((k, float(v)) for k, v in self.ekf.innovation_ratios.items()),
            estimator_accuracy=tuple(float(v) for v in self.ekf.accuracy()),
            local_position_valid=self.local_position_ok()[0],
            battery_warning=CHARGE_OK if bat is None else self._bat_monitor.level,
            motor_failure_mask=self._fd.failed_mask,
            flight_terminated=self._terminated,
            failsafe=self.in_failsafe,
            geofence_breached=self.fence.breached(self.params.values),
        )
