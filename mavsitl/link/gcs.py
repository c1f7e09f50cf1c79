"""The vehicle side of MAVLink for ground stations: QGroundControl, MAVSDK, MAVProxy, pymavlink.

Links (as PX4 SITL, so clients connect with no settings; ``--instance N`` shifts them like PX4 -i N)::

    name  sends to (default remote)    from local port      for
    gcs   127.0.0.1:14550              18570 + N            QGroundControl, MAVProxy
    api   127.0.0.1:14540 + N          14580 + N            MAVSDK, offboard programs

Each link is one UDP socket that sends and receives: requests are answered to their source address
on the socket they came in on, telemetry goes to the default remote and to every address heard from
in the last 10 s. ``--gcs-udp HOST:PORT[:LOCAL_PORT]`` (repeatable) replaces the two defaults.

Identity: system 1 + N, component 1 (MAV_COMP_ID_AUTOPILOT1), MAVLink 2, MAV_AUTOPILOT_PX4,
MAV_TYPE by rotor count (QUADROTOR / HEXAROTOR / OCTOROTOR), PX4's custom-mode encoding
``(sub << 24) | (main << 16)``, base_mode CUSTOM_MODE_ENABLED (+ SAFETY_ARMED), system_status STANDBY
(disarmed) / ACTIVE (armed) / CRITICAL (armed, a failsafe in force) / FLIGHT_TERMINATION, as PX4.
AUTOPILOT_VERSION (v1.15.0 official, capabilities MISSION_FLOAT,
PARAM_FLOAT, MISSION_INT, COMMAND_INT, PARAM_ENCODE_BYTEWISE, SET_ATTITUDE_TARGET,
SET_POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_GLOBAL_INT, MAVLINK2, MISSION_FENCE, MISSION_RALLY;
not FTP, which is answered with PX4's NAKs but serves no file) on REQUEST_MESSAGE(148)
and the legacy REQUEST_AUTOPILOT_CAPABILITIES (520).

Telemetry, scheduled in simulated time, per link, changeable by SET_MESSAGE_INTERVAL (µs; 0 = the
default, −1 = off) — the default rates in Hz are :data:`DEFAULT_RATES_HZ`:
HEARTBEAT, SYS_STATUS (present/enabled/health bits of gyro, accel, mag, baro, GPS, control loops,
battery; PREARM_CHECK always present and enabled, healthy when armable; the RC receiver present and
healthy while MANUAL_CONTROL sticks are fresh, as PX4; MAV_SYS_STATUS_GEOFENCE is a mavsitl
extension, see to_mavlink_sys_status),
ATTITUDE, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT (alt AMSL, relative_alt above home),
LOCAL_POSITION_NED, GPS_RAW_INT (the GPS receiver's last fix), VFR_HUD, EXTENDED_SYS_STATE (landed
state), HOME_POSITION, BATTERY_STATUS (the battery model; without one, none, and SYS_STATUS claims no
battery), MISSION_CURRENT (with total and mission_state; also on every change), and the PX4 streams
of :mod:`mavsitl.link.gcs_streams` (ODOMETRY, HIGHRES_IMU, ESTIMATOR_STATUS, ATTITUDE_TARGET, ...;
some off until asked for, as on PX4). Events:
MISSION_ITEM_REACHED once per reach in the order of the reaches (an item reached again after a
DO_JUMP is announced again), STATUSTEXT for every autopilot event and every rejected command (with
its reason).

Commands (COMMAND_LONG and COMMAND_INT; every one is answered by a COMMAND_ACK to its sender within
the same service call, target fields = the sender; NaN = "unchanged / default"; a repetition
of an accepted state-changing command (same sender, command and params) within :data:`RETRY_WINDOW_S`
wall seconds, while the armed state and mode are still what it left, is a client's retry: re-ACKed
ACCEPTED, not executed twice; a repetition of a refused one, or one after the state moved on, is
executed as a new command (with the wall-clock window alone, a fast simulation swallowed legitimate
repeats such as a second OFFBOARD request once the setpoint stream ran); a command addressed to
another system or component gets FAILED, as PX4 does; an unknown command gets UNSUPPORTED): see
:meth:`GcsLink._commands`. The frames of COMMAND_INT: 0 / 5 (GLOBAL, AMSL) and 3 / 6
(GLOBAL_RELATIVE_ALT, above home). SET_MODE (#11, QGroundControl) changes the mode with no ACK (QGC
watches the HEARTBEAT). MAV_CMD_INJECT_FAILURE (param1 FAILURE_UNIT, param2 FAILURE_TYPE, param3
instance, 0 = all) as PX4: DENIED while the parameter SYS_FAILURE_EN is 0; otherwise handed to the
simulated world's ``inject_failure`` (ACCEPTED, announced by a STATUSTEXT "CMD_INJECT_FAILURE, ...";
UNSUPPORTED for what it cannot fail, with the reason; UNSUPPORTED without a world in the process).

Hostile input: a parameter no client means (NaN or ±inf where a number is needed, a message id beyond
MAVLink's 24 bits or, for MESSAGE_INTERVAL, its uint16, an interval beyond its int32 µs, an altitude
beyond ±:data:`ALT_LIMIT_M` from home, a mission seq beyond uint16) is refused DENIED before anything
is sent; each datagram is parsed on its own; a refusal's STATUSTEXT is sent once per
:data:`REFUSAL_TEXT_S`; what is refused, or makes a handler fail, is logged one line per kind every
10 s (:class:`mavsitl.link.hil.BadInputLog`), never a traceback per datagram.

Security (issue #15 item 8), as PX4 and ArduPilot offer it:

- MAVLink 2 signing (``GcsOptions.signing_key``; ``--signing-key FILE`` or ``--signing-passphrase``,
  the key SHA-256(passphrase) as MAVProxy's ``signing setup``/``signing key`` derive it): every
  outgoing message is signed (link id = the link's index); an incoming one is accepted only with a
  good signature and a timestamp newer than the last of its (link id, system, component), shared by
  all links as ArduPilot shares its streams, so a frame replayed on another link is refused too.
  Unsigned ones are refused except RADIO_STATUS (the spec's "accepting unsigned packets": radios
  insert it and cannot sign; ArduPilot's list is the same), and those do not make their sender a
  telemetry peer. A signed SETUP_SIGNING (to us) installs its key on every link, as ArduPilot; all
  zeros with timestamp 0 turns signing off, as the spec says. An unsigned SETUP_SIGNING is refused
  even on a link without a key: PX4 takes one only over USB, which SITL does not have, and ArduPilot
  taking one on any link lets whoever reaches the port first lock everyone else out.
  The vehicle's timestamp follows the wall clock (10 µs since 2015-01-01) so a client's new-stream
  check (at most 60 s behind) passes after any run time.
- Source addresses (``GcsOptions.allow``; ``--gcs-allow ADDR[/PREFIX]``, repeatable): datagrams from
  anywhere else are dropped before parsing. Default: loopback (127.0.0.0/8, ::1) and the remote hosts
  the endpoints name (a ``--gcs-udp 10.1.2.3:14550`` station is one the user chose).

Each refusal is counted per link (:meth:`GcsLink.counters`) and logged one line per kind every 10 s.

Missions, geofence and rally points: :mod:`mavsitl.link.mission_server` (:attr:`GcsLink.geofence`,
:attr:`GcsLink.rally_points`). Parameters: :mod:`mavsitl.link.params`. MAVLink FTP:
:mod:`mavsitl.link.mavlink_ftp`.

Offboard: SET_POSITION_TARGET_LOCAL_NED (frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED,
BODY_OFFSET_NED, BODY_FRD), SET_POSITION_TARGET_GLOBAL_INT (GLOBAL / GLOBAL_RELATIVE_ALT, *_INT) and
SET_ATTITUDE_TARGET (attitude + thrust with the body yaw rate as feed-forward, or, attitude ignored,
body rates + thrust) with their type masks. Manual: MANUAL_CONTROL (x pitch, y roll, z throttle with
500 = centre, r yaw; ±1000).

Timing: :meth:`GcsLink.service` (alias ``poll``) never blocks. It drains the sockets, answers, and
sends what is due at ``now_us`` of simulated time; the simulator loop calls it every step, so an ACK
leaves within one step of wall time. Transfer timeouts (missions) run on the wall clock, because the
clients' retries do.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import hashlib
import ipaddress
import logging
import math
import os
import socket
import struct
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavsitl.autopilot.modes import PX4_MODES, px4_custom_mode, px4_mode_name  # noqa: F401 (re-exported)
from mavsitl.autopilot.payload import ACTED_ON as PAYLOAD_COMMANDS
from mavsitl.frames import euler_from_quat, wrap_pi
from mavsitl.geodesy import Home, LocalFrame
from mavsitl.link import gcs_streams as xs
from mavsitl.link.hil import BadInputLog, MavlinkStream, mav_type_for_rotors  # noqa: F401 (re-exported)
from mavsitl.link.mavlink_ftp import FtpServer
from mavsitl.link.mission_server import MissionServer, WireItem
from mavsitl.link.params import ParamRegistry, ParamServer

log = logging.getLogger("mavsitl.gcs")

COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
# PX4 v1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL (255): QGC warns about anything below 1.4.1 or 0.
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
RETRY_WINDOW_S = 3.0
REFUSAL_TEXT_S = 2.0  # wall s: one STATUSTEXT per distinct refusal within this
GPS_LOST_S = 1.0  # simulated s without a fix (several receiver periods) before GPS_RAW_INT says NO_FIX
PEER_TIMEOUT_S = 10.0
MAX_DATAGRAMS_PER_SERVICE = 200
MIN_INTERVAL_US = 2000
# What the wire can carry back (PX4 converts without these checks: 2^31 µs became a negative interval).
MSG_ID_MAX = 0xFFFFFF  # MAVLink 2's 24-bit message ids, SET_MESSAGE_INTERVAL's param1 range
MESSAGE_INTERVAL_ID_MAX = 0xFFFF  # MESSAGE_INTERVAL.message_id is a uint16
INTERVAL_US_MAX = 2**31 - 1  # MESSAGE_INTERVAL.interval_us is an int32
# Command altitudes beyond this (m from home) are refused: no multicopter gets there, and a float32
# altitude of 1e38 would turn the controllers' squared errors into inf.
ALT_LIMIT_M = 100_000.0

# MAVLink 2 signing timestamps count 10 µs units from 2015-01-01 00:00 UTC (the spec; pymavlink, MAVProxy).
SIGNING_EPOCH_S = 1420070400
# pymavlink's check_signature: a new stream may start at most this far (10 µs units: 60 s) behind us.
SIGNING_NEW_STREAM_SLACK = 6000 * 1000
# The only message a signing link takes unsigned: the spec's "accepting unsigned packets" example,
# RADIO_STATUS, which SiK radios insert and cannot sign (ArduPilot's unsigned_messages list is the same).
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
# Loopback only: a SITL with no options must not take commands from the network it happens to be on.
LOOPBACK_NETWORKS = ("127.0.0.0/8", "::1/128")

# Default telemetry rates per link (Hz; 0: off until asked for). MISSION_CURRENT is also sent on every
# change. The streams of :mod:`mavsitl.link.gcs_streams` at PX4's rates for the mode of the link.
DEFAULT_RATES_HZ: dict[str, dict[int, float]] = {
    "gcs": {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
        **xs.EXTRA_RATES_HZ["gcs"],
        **xs.PAYLOAD_RATES_HZ["gcs"],
    },
    "api": {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
        **xs.EXTRA_RATES_HZ["api"],
        **xs.PAYLOAD_RATES_HZ["api"],
    },
}


def interval_us(hz: float) -> int:
    """A rate as a stream interval (µs); 0 Hz: 0, the stream is off."""
    return int(round(1e6 / hz)) if hz > 0 else 0

# Commands whose effect is a state change: a retry must not execute them twice.
_STATEFUL_COMMANDS = frozenset(
    {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
        mavlink.MAV_CMD_NAV_TAKEOFF,
        mavlink.MAV_CMD_NAV_LAND,
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
        mavlink.MAV_CMD_DO_SET_MODE,
        mavlink.MAV_CMD_DO_REPOSITION,
        mavlink.MAV_CMD_MISSION_START,
        mavlink.MAV_CMD_DO_CHANGE_SPEED,
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT,
    }
)
_FORCE_MAGIC = 21196  # ARM_DISARM param2: skip the checks
_INT32_UNSET = (0x7FFFFFFF, 0x7FF80000)  # COMMAND_INT x/y "not set" (INT32_MAX, a NaN bit pattern)
FRAMES_AMSL = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
FRAMES_RELATIVE = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)

# SYS_STATUS sensor bits.
_S = mavlink
SENSORS_PRESENT = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_SENSOR_BATTERY
)


# ---------------------------------------------------------------------------------------------------
# What the autopilot offers (the agreed command surface).

Result = tuple[bool, str]


class VehicleApi(Protocol):
    """The built-in autopilot as the link sees it (:class:`mavsitl.autopilot.autopilot.Autopilot`).

    Every command returns ``(accepted, reason)``. Used where the vehicle has them (the built-in
    autopilot does): ``validate_mission(items)`` (raises MissionError with the MISSION_ACK result),
    ``reached_since(count) -> list[int]`` (MISSION_ITEM_REACHED per reach),
    ``manual_control(pitch=, roll=, throttle=, yaw=)`` (MANUAL_CONTROL) and ``set_geofence(fence,
    rally)`` (each upload of a fence or rally points; None: that one unchanged).
    """

    def arm(self, force: bool = False) -> Result: ...
    def disarm(self, force: bool = False) -> Result: ...
    def takeoff(self, alt_rel_m: float | None = None) -> Result:
        """Take off to ``alt_rel_m`` above home (None: MIS_TAKEOFF_ALT); accepted while disarmed."""
        ...

    def land(self) -> Result: ...
    def return_to_launch(self) -> Result: ...
    def hold(self) -> Result: ...
    def set_mode(self, name: str) -> Result:
        """A PX4 mode name of :data:`PX4_MODES`."""
        ...

    def reposition(
        self,
        lat_deg: float = math.nan,
        lon_deg: float = math.nan,
        alt_msl_m: float = math.nan,
        yaw_rad: float = math.nan,
    ) -> Result:
        """Fly there and hold (AUTO.LOITER); NaN components keep the present ones, all NaN = stop here."""
        ...

    def load_mission(self, items: Sequence[Any]) -> Result:
        """Replace the mission with :class:`mavsitl.mission.MissionItem` s; (False, reason) if unflyable."""
        ...

    def start_mission(self) -> Result: ...
    def set_mission_current(self, seq: int) -> Result: ...
    def change_speed(self, speed_m_s: float) -> Result: ...
    def set_offboard_setpoint(self, sp: Any) -> Result:
        """An :class:`mavsitl.autopilot.autopilot.OffboardSetpoint` (NaN/None: not controlled)."""
        ...

    @property
    def status(self) -> Any:
        """A snapshot; :func:`snapshot_of` reads it."""
        ...

    def pop_events(self) -> list[Any]:
        """Events with ``severity`` (MAV_SEVERITY) and ``text``, or (severity, text) pairs; oldest first."""
        ...

    @property
    def params(self) -> ParamRegistry: ...


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Snapshot:
    """What the link needs of the vehicle each time it sends telemetry (SI, NED/FRD)."""

    armed: bool
    mode: str  # PX4 name, e.g. "AUTO.LOITER"
    custom_mode: int  # PX4 encoding
    landed_state: int  # MAV_LANDED_STATE
    armable: bool  # pre-arm checks pass
    p_ned_m: np.ndarray
    v_ned_m_s: np.ndarray
    q_nb_wxyz: np.ndarray
    w_frd_rad_s: np.ndarray
    home_ned_m: np.ndarray  # home position in the local frame
    mission_current: int  # seq of the current item
    mission_count: int
    mission_state: int  # MISSION_STATE
    mission_reached: int  # last reached seq (-1 none)
    throttle: float = 0.0  # collective, 0..1
    imu_ok: bool = True
    mag_ok: bool = True
    baro_ok: bool = True
    gps_ok: bool = True
    # +1 at every reach, never reset (None: the vehicle does not count; the link compares seqs).
    mission_reached_count: int | None = None
    # MANUAL_CONTROL sticks fresh (within COM_RC_LOSS_T); None: the vehicle takes no manual input.
    manual_input: bool | None = None
    # The autopilot's battery warning level (MAV_BATTERY_CHARGE_STATE, PX4's BAT_*_THR); None: the
    # vehicle has none, BATTERY_STATUS then says the pack's own state.
    battery_warning: int | None = None
    flight_terminated: bool = False  # PX4's flight termination: HEARTBEAT says FLIGHT_TERMINATION
    failsafe: bool = False  # PX4's vehicle_status.failsafe: armed, HEARTBEAT says CRITICAL
    # The estimator's health for ESTIMATOR_STATUS (None: the vehicle reports none, none is sent):
    # ESTIMATOR_STATUS_FLAGS, the innovation test ratios by source, the 1σ (eph, epv m, evh, evv m/s).
    estimator_flags: int | None = None
    estimator_test_ratios: tuple[tuple[str, float], ...] = ()
    estimator_accuracy: tuple[float, float, float, float] | None = None
    # The autopilot's geofence state (None: it enforces none; False: inside; True: breached).
    geofence_breached: bool | None = None


def snapshot_of(status: Any) -> Snapshot:
    """The adapter from the autopilot's :class:`~mavsitl.autopilot.autopilot.Status` to :class:`Snapshot`."""
    if isinstance(status, Snapshot):
        return status
    sensors = status.sensors
    return Snapshot(
        armed=bool(status.armed),
        mode=status.mode_name,
        custom_mode=int(status.custom_mode),
        landed_state=int(status.landed_state),
        armable=bool(status.prearm_ok),
        p_ned_m=np.asarray(status.p_ned_m, dtype=float),
        v_ned_m_s=np.asarray(status.v_ned_m_s, dtype=float),
        q_nb_wxyz=np.asarray(status.q_nb_wxyz, dtype=float),
        w_frd_rad_s=np.asarray(status.w_frd_rad_s, dtype=float),
        home_ned_m=np.asarray(status.home_ned_m, dtype=float),
        mission_current=int(status.mission_current),
        mission_count=int(status.mission_count),
        mission_state=int(status.mission_state),
        mission_reached=int(status.mission_reached),
        throttle=float(status.thrust),
        imu_ok=bool(sensors.imu),
        mag_ok=bool(sensors.mag),
        baro_ok=bool(sensors.baro),
        gps_ok=bool(sensors.gps),
        mission_reached_count=_optional(status, "mission_reached_count", int),
        manual_input=_optional(status, "manual_input", bool),
        battery_warning=_optional(status, "battery_warning", int),
        flight_terminated=bool(getattr(status, "flight_terminated", False)),
        failsafe=bool(getattr(status, "failsafe", False)),
        estimator_flags=_optional(status, "estimator_flags", int),
        estimator_test_ratios=tuple(getattr(status, "estimator_test_ratios", ())),
        estimator_accuracy=_optional(status, "estimator_accuracy", tuple),
        geofence_breached=_optional(status, "geofence_breached", bool),
    )


def _optional(status: Any, name: str, kind: type) -> Any:
    v = getattr(status, name, None)
    return None if v is None else kind(v)


def _command_name(cmd: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(cmd)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"command {cmd}"


def _event_pair(ev: Any) -> tuple[int, str]:
    if isinstance(ev, tuple):
        return int(ev[0]), str(ev[1])
    return int(ev.severity), str(ev.text)


# The MAV_MISSION_RESULT for a MissionError, by the part of the item it names.
_MISSION_RESULT_BY_PROBLEM = (
    ("unsupported command", mavlink.MAV_MISSION_UNSUPPORTED),
    ("unsupported frame", mavlink.MAV_MISSION_UNSUPPORTED_FRAME),
    ("seq is", mavlink.MAV_MISSION_INVALID_SEQUENCE),
    ("param1", mavlink.MAV_MISSION_INVALID_PARAM1),
    ("param2", mavlink.MAV_MISSION_INVALID_PARAM2),
    ("param3", mavlink.MAV_MISSION_INVALID_PARAM3),
    ("param4", mavlink.MAV_MISSION_INVALID_PARAM4),
    ("x (latitude", mavlink.MAV_MISSION_INVALID_PARAM5_X),
    ("y (longitude", mavlink.MAV_MISSION_INVALID_PARAM6_Y),
    ("altitude", mavlink.MAV_MISSION_INVALID_PARAM7),
)


def mission_result_for(problem: str) -> int:
    for key, result in _MISSION_RESULT_BY_PROBLEM:
        if key in problem:
            return result
    return mavlink.MAV_MISSION_INVALID


def wire_to_mission_item(w: WireItem):
    from mavsitl.mission import MissionItem

    return MissionItem(
        w.seq,
        w.frame,
        w.command,
        w.param1,
        w.param2,
        w.param3,
        w.param4,
        w.x,
        w.y,
        w.z,
        current=w.current,
        autocontinue=w.autocontinue,
    )


def mission_item_to_wire(it) -> WireItem:
    x, y = it.x, it.y
    # Non-global frames carry x/y as numbers; MISSION_ITEM_INT wants ints (PX4 scales local by 1e4).
    if not isinstance(x, int):
        x = int(round(x)) if math.isfinite(x) else 0
    if not isinstance(y, int):
        y = int(round(y)) if math.isfinite(y) else 0
    return WireItem(
        it.seq,
        it.frame,
        it.command,
        it.current,
        it.autocontinue,
        float(it.param1),
        float(it.param2),
        float(it.param3),
        float(it.param4),
        x,
        y,
        float(it.z),
    )


def check_wire_item(w: WireItem) -> None:
    """An uploaded item's own rules (:func:`mavsitl.mission.validate_item`), checked as it arrives;
    MissionRejected with the MAV_MISSION_RESULT naming the field at fault."""
    from mavsitl.link.mission_server import MissionRejected
    from mavsitl.mission import MissionError, validate_item

    try:
        validate_item(wire_to_mission_item(w))
    except MissionError as exc:
        raise MissionRejected(exc.problem, exc.result) from None


def load_mission_into(vehicle: VehicleApi, items: Sequence[WireItem]) -> None:
    """Hand uploaded items to the autopilot; MissionRejected (result + reason) if it cannot fly them.

    The autopilot's ``validate_mission`` (item rules and what only the vehicle knows, e.g. a
    takeoff altitude not above home) raises a MissionError whose ``result`` is the MISSION_ACK's
    answer. A vehicle without it gets the item rules of :func:`mavsitl.mission.validate_mission`
    (the same results); a refusal by its ``load_mission``, which carries only a text, is mapped
    from that text by :func:`mission_result_for`.
    """
    from mavsitl.link.mission_server import MissionRejected
    from mavsitl.mission import MissionError, validate_mission

    mitems = [wire_to_mission_item(w) for w in items]
    validate = getattr(vehicle, "validate_mission", None) or validate_mission
    try:
        validate(mitems)
    except MissionError as exc:
        raise MissionRejected(str(exc), exc.result) from None
    ok, reason = vehicle.load_mission(mitems)
    if not ok:
        raise MissionRejected(reason.removeprefix("Mission rejected: "), mission_result_for(reason))


# ---------------------------------------------------------------------------------------------------
# Options.


@dataclasses.dataclass(frozen=True, slots=True)
class Endpoint:
    name: str
    remote_host: str
    remote_port: int
    local_host: str = "127.0.0.1"
    local_port: int = 0  # 0: an ephemeral port

    def __str__(self) -> str:
        return f"{self.remote_host}:{self.remote_port} from {self.local_host}:{self.local_port}"


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class GcsOptions:
    enabled: bool = True
    endpoints: tuple[Endpoint, ...] = ()
    sysid: int = 1
    params_file: str | None = None
    mission_file: str | None = None
    # MAVLink 2 signing's 32-byte secret (None: no signing); repr=False keeps it out of logs and reports.
    signing_key: bytes | None = dataclasses.field(default=None, repr=False)
    # Source addresses or networks ("127.0.0.1", "10.0.0.0/8") datagrams are taken from; None: the
    # default of the module docstring.
    allow: tuple[str, ...] | None = None

    @staticmethod
    def px4_defaults(instance: int = 0) -> tuple[Endpoint, ...]:
        """PX4 SITL's two links: GCS (remote 14550, not shifted) and API/offboard (14540 + N)."""
        return (
            Endpoint("gcs", "127.0.0.1", 14550, "127.0.0.1", 18570 + instance),
            Endpoint("api", "127.0.0.1", 14540 + instance, "127.0.0.1", 14580 + instance),
        )


def parse_endpoint(text: str, index: int = 0) -> Endpoint:
    """``HOST:PORT`` or ``HOST:PORT:LOCAL_PORT`` (``udp:``/``udpout:`` prefixes accepted)."""
    s = text.strip()
    for prefix in ("udpout:", "udp:"):
        if s.startswith(prefix):
            s = s[len(prefix) :]
    parts = s.split(":")
    form = "HOST:PORT or HOST:PORT:LOCAL_PORT, e.g. 127.0.0.1:14550"
    if len(parts) not in (2, 3) or not parts[0]:
        raise ValueError(f"--gcs-udp {text!r}: expected {form}")
    ports = []
    for p in parts[1:]:
        try:
            v = int(p)
        except ValueError:
            raise ValueError(f"--gcs-udp {text!r}: port {p!r} is not a number (expected {form})") from None
        if not 0 <= v <= 65535:
            raise ValueError(f"--gcs-udp {text!r}: port {v} is out of range 0..65535")
        ports.append(v)
    if ports[0] == 0:
        raise ValueError(f"--gcs-udp {text!r}: the remote port must not be 0")
    local = ports[1] if len(ports) == 2 else 0
    name = "gcs" if index == 0 else f"gcs{index}"
    if ports[0] in (14540, 14541, 14542, 14543) and index > 0:
        name = "api" if index == 1 else name
    return Endpoint(
        name, parts[0], ports[0], "127.0.0.1" if parts[0] in ("127.0.0.1", "localhost") else "0.0.0.0", local
    )


def signing_key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key of a passphrase, as MAVProxy derives it (MAVProxy/modules/mavproxy_signing.py,
    ``SigningModule.passphrase_to_key``: SHA-256 of the ASCII passphrase), so ``signing setup PASS``
    or ``signing key PASS`` there and ``--signing-passphrase PASS`` here agree."""
    if not passphrase:
        raise ValueError("--signing-passphrase: the passphrase is empty")
    try:
        raw = passphrase.encode("ascii")
    except UnicodeEncodeError:
        # MAVProxy encodes it as ASCII and fails on anything else: no key it could ever match.
        raise ValueError("--signing-passphrase: use ASCII characters only (as MAVProxy requires)") from None
    return hashlib.sha256(raw).digest()


def read_signing_key(path: str) -> bytes:
    """A key file: the 32 key bytes themselves, or them as 64 hex digits (one line); ValueError naming
    the file and the expected form otherwise. MAVProxy keeps passphrases, not keys
    (~/.mavproxy/signing.keys): give those with ``--signing-passphrase``."""
    form = ("expected the 32 key bytes or 64 hex digits, e.g. from "
            "python3 -c 'import secrets; print(secrets.token_hex(32))'")
    try:
        with open(path, "rb") as f:
            data = f.read(4097)
            mode = os.fstat(f.fileno()).st_mode
    except OSError as exc:
        raise ValueError(f"--signing-key {path}: cannot read it ({exc.strerror or exc})") from None
    if len(data) == 32:
        key = data
    else:
        try:
            key = bytes.fromhex(data.decode("ascii").strip())
        except (UnicodeDecodeError, ValueError):
            raise ValueError(f"--signing-key {path}: {form}") from None
        if len(key) != 32:
            raise ValueError(f"--signing-key {path}: {len(key)} bytes of hex; {form}")
    if not any(key):
        raise ValueError(f"--signing-key {path}: an all-zero key means 'no signing' in MAVLink")
    if mode & 0o077:
        log.warning("--signing-key %s is readable by other users (chmod 600 it)", path)
    return key


def parse_allow(specs: Iterable[str]) -> tuple[ipaddress.IPv4Network | ipaddress.IPv6Network, ...]:
    """``"127.0.0.1"``, ``"10.0.0.0/8"``, ``"::1"`` → networks; ValueError naming the bad entry."""
    out = []
    for spec in specs:
        try:
            out.append(ipaddress.ip_network(spec.strip(), strict=False))
        except ValueError:
            raise ValueError(
                f"--gcs-allow {spec!r}: expected an IP address or network, e.g. 127.0.0.1 or 10.0.0.0/8"
            ) from None
    return tuple(out)


def default_allow(endpoints: Iterable[Endpoint]) -> tuple[str, ...]:
    """Loopback, and the addresses of the endpoints' remote hosts (a name resolved as the link will
    send to it: a station named by ``--gcs-udp`` is allowed to answer)."""
    out = list(LOOPBACK_NETWORKS)
    for ep in endpoints:
        try:
            addrs = [str(ipaddress.ip_address(ep.remote_host))]
        except ValueError:
            try:
                addrs = sorted({info[4][0] for info in socket.getaddrinfo(ep.remote_host, None)})
            except (OSError, UnicodeError):
                continue  # the CLI refuses an unresolvable name before this
        for a in addrs:
            if a not in out:
                out.append(a)
    return tuple(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("ground stations (MAVLink vehicle links)")
    g.add_argument(
        "--gcs-udp",
        action="append",
        default=None,
        metavar="HOST:PORT[:LOCAL_PORT]",
        help="send telemetry to HOST:PORT from LOCAL_PORT (0/omitted: any) and answer there; "
        "repeatable; replaces the PX4 defaults 127.0.0.1:14550 from 18570+N (QGC, MAVProxy) "
        "and 127.0.0.1:14540+N from 14580+N (MAVSDK)",
    )
    g.add_argument("--no-gcs", action="store_true", help="open no ground-station link")
    g.add_argument(
        "--params-file",
        default=None,
        metavar="FILE",
        help="parameter file (QGC .params format): loaded at start, written on every change",
    )
    g.add_argument(
        "--mission",
        default=None,
        metavar="FILE",
        help="a QGroundControl .plan or QGC WPL file, loaded as the mission at start",
    )
    key = g.add_mutually_exclusive_group()
    key.add_argument(
        "--signing-key",
        default=None,
        metavar="FILE",
        help="require MAVLink 2 signing on the ground-station links with the key in FILE (32 bytes, "
        "or 64 hex digits); unsigned messages other than RADIO_STATUS are refused",
    )
    key.add_argument(
        "--signing-passphrase",
        default=None,
        metavar="TEXT",
        help="as --signing-key with the key SHA-256(TEXT), as MAVProxy's 'signing setup TEXT' "
        "(visible in the process list: prefer --signing-key on shared machines)",
    )
    g.add_argument(
        "--gcs-allow",
        action="append",
        default=None,
        metavar="ADDR[/PREFIX]",
        help="take datagrams from this address or network only (repeatable); default: loopback and "
        "the hosts of --gcs-udp",
    )


def options_from_args(args: argparse.Namespace) -> GcsOptions:
    instance = int(getattr(args, "instance", 0) or 0)
    specs = getattr(args, "gcs_udp", None)
    if specs:
        endpoints = tuple(parse_endpoint(s, i) for i, s in enumerate(specs))
    else:
        endpoints = GcsOptions.px4_defaults(instance)
    key_file = getattr(args, "signing_key", None)
    passphrase = getattr(args, "signing_passphrase", None)
    if key_file is not None and passphrase is not None:
        raise ValueError("--signing-key and --signing-passphrase: give one of them")
    key = (read_signing_key(key_file) if key_file is not None
           else signing_key_from_passphrase(passphrase) if passphrase is not None else None)
    allow = getattr(args, "gcs_allow", None)
    if allow:
        parse_allow(allow)  # refused here, with the option's name, rather than once the link opens
    return GcsOptions(
        enabled=not getattr(args, "no_gcs", False),
        endpoints=endpoints,
        sysid=1 + instance,
        params_file=getattr(args, "params_file", None),
        mission_file=getattr(args, "mission", None),
        signing_key=key,
        allow=tuple(allow) if allow else None,
    )


# ---------------------------------------------------------------------------------------------------
# SI → MAVLink encoders (each conversion once, here).


def _clamp_int(v: float, lo: int, hi: int) -> int:
    if not math.isfinite(v):
        return lo
    return int(min(hi, max(lo, round(v))))


def int_param(v: float, lo: int, hi: int) -> int | None:
    """A command parameter that stands for an integer in [lo, hi], rounded to the nearest as PX4 does
    (``roundf``); None for NaN, ±inf or a value outside the range (PX4 would convert those undefined)."""
    if not math.isfinite(v):
        return None
    r = round(v)
    return r if lo <= r <= hi else None


def heading_cdeg(q_nb_wxyz: np.ndarray) -> int:
    yaw_deg = math.degrees(float(euler_from_quat(q_nb_wxyz)[2])) % 360.0
    return int(round(yaw_deg * 100.0)) % 36000


def to_mavlink_heartbeat(mav, s: Snapshot, mav_type: int):
    """PX4's HEARTBEAT stream: system_status STANDBY disarmed; armed, CRITICAL while a failsafe is in
    force (vehicle_status.failsafe) and ACTIVE otherwise; FLIGHT_TERMINATION overrides both (PX4 checks
    the termination after the arming state)."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if s.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if s.mode.startswith("AUTO"):
        base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if s.mode in ("POSCTL", "ALTCTL", "AUTO.LOITER", "OFFBOARD") or s.mode.startswith("AUTO"):
        base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if s.mode in ("MANUAL", "ALTCTL", "POSCTL", "STABILIZED", "ACRO"):
        base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    if s.armed:
        state = mavlink.MAV_STATE_CRITICAL if s.failsafe else mavlink.MAV_STATE_ACTIVE
    else:
        state = mavlink.MAV_STATE_STANDBY
    if s.flight_terminated:
        state = mavlink.MAV_STATE_FLIGHT_TERMINATION
    return mav.heartbeat_encode(mav_type, mavlink.MAV_AUTOPILOT_PX4, base, s.custom_mode, state)


def to_mavlink_attitude(mav, t_boot_ms: int, s: Snapshot):
    roll, pitch, yaw = (float(a) for a in euler_from_quat(s.q_nb_wxyz))
    w = s.w_frd_rad_s
    return mav.attitude_encode(t_boot_ms, roll, pitch, yaw, float(w[0]), float(w[1]), float(w[2]))


def to_mavlink_attitude_quaternion(mav, t_boot_ms: int, s: Snapshot):
    q, w = s.q_nb_wxyz, s.w_frd_rad_s
    return mav.attitude_quaternion_encode(
        t_boot_ms,
        float(q[0]),
        float(q[1]),
        float(q[2]),
        float(q[3]),
        float(w[0]),
        float(w[1]),
        float(w[2]),
        (0.0, 0.0, 0.0, 0.0),
    )


def to_mavlink_global_position_int(mav, t_boot_ms: int, s: Snapshot, frame: LocalFrame):
    p, v = s.p_ned_m, s.v_ned_m_s
    lat, lon, alt = frame.to_geodetic(float(p[0]), float(p[1]), float(p[2]))
    rel_alt_m = float(s.home_ned_m[2] - p[2])
    return mav.global_position_int_encode(
        t_boot_ms,
        _clamp_int(lat * 1e7, -900000000, 900000000),
        _clamp_int(lon * 1e7, -1800000000, 1800000000),
        _clamp_int(alt * 1e3, -(2**31), 2**31 - 1),
        _clamp_int(rel_alt_m * 1e3, -(2**31), 2**31 - 1),
        _clamp_int(v[0] * 100, -32768, 32767),
        _clamp_int(v[1] * 100, -32768, 32767),
        _clamp_int(v[2] * 100, -32768, 32767),
        heading_cdeg(s.q_nb_wxyz),
    )


def to_mavlink_local_position_ned(mav, t_boot_ms: int, s: Snapshot):
    p, v = s.p_ned_m, s.v_ned_m_s
    return mav.local_position_ned_encode(
        t_boot_ms, float(p[0]), float(p[1]), float(p[2]), float(v[0]), float(v[1]), float(v[2])
    )


def to_mavlink_vfr_hud(mav, s: Snapshot, frame: LocalFrame):
    v = s.v_ned_m_s
    gs = math.hypot(float(v[0]), float(v[1]))
    alt_msl_m = frame.home.alt_msl_m - float(s.p_ned_m[2])
    return mav.vfr_hud_encode(
        gs,
        gs,
        heading_cdeg(s.q_nb_wxyz) // 100,
        _clamp_int(s.throttle * 100, 0, 100),
        alt_msl_m,
        -float(v[2]),
    )


def to_mavlink_gps_raw_int(mav, t_us: int, gps: Any):
    """GPS_RAW_INT of a :class:`~mavsitl.sensors.samples.GpsSample` (None: no fix yet)."""
    if gps is None:
        return mav.gps_raw_int_encode(
            t_us, mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 65535, 65535, 0
        )
    return mav.gps_raw_int_encode(
        gps.t_us,
        int(gps.fix_type),
        _clamp_int(gps.lat_deg * 1e7, -900000000, 900000000),
        _clamp_int(gps.lon_deg * 1e7, -1800000000, 1800000000),
        _clamp_int(gps.alt_msl_m * 1e3, -(2**31), 2**31 - 1),
        _clamp_int(gps.eph_m * 100, 0, 65534),
        _clamp_int(gps.epv_m * 100, 0, 65534),
        _clamp_int(gps.ground_speed_m_s * 100, 0, 65534),
        # A course the receiver does not know (HIL_GPS cog = UINT16_MAX arrives as NaN) stays unknown.
        _clamp_int(gps.course_deg * 100, 0, 35999) if math.isfinite(gps.course_deg) else 65535,
        int(gps.satellites_visible),
        0,
        _clamp_int(gps.eph_m * 1000, 0, 2**32 - 1),
        _clamp_int(gps.epv_m * 1000, 0, 2**32 - 1),
    )


def to_mavlink_sys_status(mav, s: Snapshot, battery: Any):
    present = enabled = SENSORS_PRESENT
    if battery is None:
        # No battery model (an autopilot process without physics): no battery sensor is claimed, and
        # the voltage, current and remaining fields below say "unknown".
        present = enabled = SENSORS_PRESENT & ~mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    health = present
    for ok, bits in (
        (s.imu_ok, mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL),
        (s.mag_ok, mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG),
        (s.baro_ok, mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE),
        (s.gps_ok, mavlink.MAV_SYS_STATUS_SENSOR_GPS),
    ):
        if not ok:
            health &= ~bits
    # MAV_SYS_STATUS_GEOFENCE is a mavsitl extension: PX4's SYS_STATUS stream never sets it (it fills
    # battery, motors, parachute, sensors, RC, attitude, position, AHRS, logging, pressure only). Kept
    # because MAVProxy's fence module (loaded by default) says "fence breach" at the first SYS_STATUS
    # whose health bit is clear, which PX4's always is: healthy when no fence is enforced; a vehicle
    # that enforces one (geofence_breached not None): present and enabled, unhealthy while breached.
    if s.geofence_breached is None:
        health |= mavlink.MAV_SYS_STATUS_GEOFENCE
    else:
        present |= mavlink.MAV_SYS_STATUS_GEOFENCE
        enabled |= mavlink.MAV_SYS_STATUS_GEOFENCE
        if not s.geofence_breached:
            health |= mavlink.MAV_SYS_STATUS_GEOFENCE
    if s.manual_input is not None:
        # As PX4 1.14+ (SYS_STATUS from the health report): the receiver is present and healthy
        # while sticks are fresh; without them the "No manual control input" check leaves it
        # unhealthy, and unhealthy counts as enabled ("required, but missing").
        rc = mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        enabled |= rc
        if s.manual_input:
            present |= rc
            health |= rc
    # Always present and enabled, as PX4: QGroundControl reads "Ready to Fly" from the health bit only
    # while the enabled bit is set, so a bit dropped with the checks left it showing ready.
    present |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
    enabled |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
    if s.armable:
        health |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
    else:
        health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
    if battery is not None:
        mv = _clamp_int(battery.voltage_V * 1000, 0, 65534)
        ca = _clamp_int(battery.current_A * 100, -1, 32767)
        rem = _clamp_int(battery.remaining * 100, 0, 100)
    else:
        mv, ca, rem = 65535, -1, -1
    return mav.sys_status_encode(present, enabled, health, 0, mv, ca, rem, 0, 0, 0, 0, 0, 0)


def to_mavlink_battery_status(mav, battery: Any, charge_state: int | None = None):
    """``charge_state``: the autopilot's warning level (PX4 reports its own thresholds' level, latched
    in flight); None: the pack's."""
    cells = battery.spec.cells
    cell_mv = _clamp_int(battery.cell_voltage_V * 1000, 0, 65534)
    voltages = [cell_mv] * min(cells, 10) + [65535] * (10 - min(cells, 10))
    ext = [cell_mv] * max(0, cells - 10) + [0] * (4 - max(0, cells - 10))
    t_rem = battery.time_remaining_s()
    return mav.battery_status_encode(
        0,
        mavlink.MAV_BATTERY_FUNCTION_ALL,
        mavlink.MAV_BATTERY_TYPE_LIPO,
        32767,
        voltages,
        _clamp_int(battery.current_A * 100, -1, 32767),
        _clamp_int(battery.consumed_mAh, 0, 2**31 - 1),
        _clamp_int(battery.consumed_J / 100.0, 0, 2**31 - 1),
        _clamp_int(battery.remaining * 100, 0, 100),
        _clamp_int(t_rem, 0, 2**31 - 1) if math.isfinite(t_rem) else 0,
        battery.charge_state if charge_state is None else charge_state,
        ext,
    )


def to_mavlink_home_position(mav, t_us: int, s: Snapshot, frame: LocalFrame):
    h = s.home_ned_m
    lat, lon, alt = frame.to_geodetic(float(h[0]), float(h[1]), float(h[2]))
    return mav.home_position_encode(
        _clamp_int(lat * 1e7, -900000000, 900000000),
        _clamp_int(lon * 1e7, -1800000000, 1800000000),
        _clamp_int(alt * 1e3, -(2**31), 2**31 - 1),
        float(h[0]),
        float(h[1]),
        float(h[2]),
        (1.0, 0.0, 0.0, 0.0),
        0.0,
        0.0,
        0.0,
        t_us,
    )


def to_mavlink_mission_current(mav, s: Snapshot):
    seq = max(0, s.mission_current)
    # MISSION_CURRENT.mission_mode: 1 in mission mode, 2 suspended (not in it), as PX4; 0 is "unknown".
    mode = 1 if s.mode == "AUTO.MISSION" else 2
    return mav.mission_current_encode(seq, s.mission_count, s.mission_state, mode)


def to_mavlink_autopilot_version(mav, sysid: int):
    # A stable per-system uid, so a client that caches by uid tells instances apart.
    uid = 0x6D617673_00000000 | sysid
    return mav.autopilot_version_encode(
        CAPABILITIES,
        FLIGHT_SW_VERSION,
        FLIGHT_SW_VERSION,
        0,
        1,
        [0] * 8,
        [0] * 8,
        [0] * 8,
        0,
        0,
        uid,
    )


# ---------------------------------------------------------------------------------------------------
# The link.


def signing_timestamp(now_s: float | None = None) -> int:
    """The wall clock as a MAVLink 2 signing timestamp (10 µs since 2015-01-01 UTC)."""
    now = time.time() if now_s is None else now_s
    return int((max(now, SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * 1e5)


@dataclasses.dataclass(frozen=True, slots=True)
class _Refused:
    """A frame the signing checks refused: ``why`` is "unsigned", "signature" or "replay"."""

    why: str
    msgid: int
    src_system: int
    src_component: int

    @property
    def name(self) -> str:
        cls = mavlink.mavlink_map.get(self.msgid)
        return cls.msgname if cls is not None else f"message {self.msgid}"


def _allow_unsigned(mav: mavlink.MAVLink, msgid: int) -> bool:
    return msgid in UNSIGNED_ALLOWED


class _SigningMAVLink(mavlink.MAVLink):
    """pymavlink's decoder and its signing checks, with two changes.

    A refused frame comes back as a :class:`_Refused` instead of a MAVError, so the stream skips it
    whole and counts it as a refusal, not as garbage to rescan byte by byte. And a frame that fails
    its check leaves its stream's timestamp as it was: pymavlink records the timestamp before it
    compares the signature, so one forged frame with a timestamp near 2^48 would have made every
    later genuine frame of that stream look like a replay (the C library checks the signature first).
    """

    _why = "unsigned"

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        streams = self.signing.stream_timestamps
        key = (msgbuf[-13], srcSystem, srcComponent)
        prev = streams.get(key)
        if super().check_signature(msgbuf, srcSystem, srcComponent):
            return True
        ts = int.from_bytes(msgbuf[-12:-6], "little")
        if prev is None:
            streams.pop(key, None)
            stale = ts + SIGNING_NEW_STREAM_SLACK < self.signing.timestamp
        else:
            streams[key] = prev
            stale = ts <= prev
        self._why = "replay" if stale else "signature"
        return False

    def decode(self, msgbuf: bytearray):
        rejected = self.signing.reject_count
        self._why = "unsigned"
        try:
            return super().decode(msgbuf)
        except mavlink.MAVError:
            if self.signing.reject_count == rejected:
                raise  # not a signing refusal: a bad frame, for the stream to count
            if msgbuf[0] == mavlink.PROTOCOL_MARKER_V2:
                msgid, sysid, compid = msgbuf[7] | msgbuf[8] << 8 | msgbuf[9] << 16, msgbuf[5], msgbuf[6]
            else:
                msgid, sysid, compid = msgbuf[5], msgbuf[3], msgbuf[4]
            return _Refused(self._why, msgid, sysid, compid)


class _Link:
    """One UDP socket: its default remote, the peers heard from, its own streams and sequence numbers."""

    def __init__(self, ep: Endpoint, sysid: int, link_id: int = 0, streams: dict | None = None) -> None:
        self.ep = ep
        self.sock: socket.socket | None = None
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=COMPID)
        self.mav.robust_parsing = True
        self.rx = _SigningMAVLink(None, srcSystem=sysid, srcComponent=COMPID)
        self.rx.robust_parsing = True
        # One signing state for both directions: pymavlink's receive check raises the timestamp the
        # sender goes on from, as the spec wants.
        self.signing = self.rx.signing
        self.mav.signing = self.signing
        self.signing.link_id = link_id & 0xFF
        self.signing.allow_unsigned_callback = _allow_unsigned
        if streams is not None:
            self.signing.stream_timestamps = streams
        self.stream = MavlinkStream(self.rx)  # the HIL link's framer: garbage-tolerant, per datagram
        self.remote = (ep.remote_host, ep.remote_port)
        self.peers: dict[tuple[str, int], float] = {}
        self.intervals_us: dict[int, int] = dict(self.default_intervals_us)
        self.seen: dict[str, int] = {}  # the sensor samples this link's HIGHRES_IMU reported
        self.next_us: dict[int, int] = {}
        # The earliest next_us: a block before it sends nothing on this link, and skips the streams' loop
        # (with PX4's two dozen streams, most blocks of 4 ms have nothing due). 0: look again.
        self.due_us = 0
        self.sent = 0
        self.send_errors = 0
        self.received = 0  # MAVLink messages from a peer (not our own looped back)
        self.bad = 0  # frames that did not decode, or datagrams of garbage
        self.refused = {"source": 0, "unsigned": 0, "signature": 0, "replay": 0}

    def set_key(self, key: bytes | None, initial_timestamp: int = 0) -> None:
        """Sign with ``key`` and require it (None: neither); the timestamp never goes back."""
        sg = self.signing
        sg.secret_key = key
        sg.sign_outgoing = key is not None
        sg.timestamp = max(sg.timestamp, initial_timestamp, signing_timestamp())

    @property
    def default_intervals_us(self) -> dict[int, int]:
        rates = DEFAULT_RATES_HZ.get(self.ep.name, DEFAULT_RATES_HZ["gcs"])
        return {mid: interval_us(hz) for mid, hz in rates.items()}

    def open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setblocking(False)
            s.bind((self.ep.local_host, self.ep.local_port))
        except OSError as exc:
            s.close()
            why = (
                "is in use (another simulator or PX4 instance?)"
                if exc.errno == errno.EADDRINUSE
                else exc.strerror
            )
            raise OSError(
                exc.errno,
                f"GCS link '{self.ep.name}': local UDP port {self.ep.local_host}:{self.ep.local_port} {why}",
            ) from None
        self.sock = s

    @property
    def local_address(self) -> tuple[str, int]:
        assert self.sock is not None
        return self.sock.getsockname()

    def destinations(self, now_s: float) -> list[tuple[str, int]]:
        out = [self.remote]
        for addr, seen in list(self.peers.items()):
            if now_s - seen > PEER_TIMEOUT_S:
                del self.peers[addr]
            elif addr != self.remote:
                out.append(addr)
        return out

    def pack(self, msg) -> bytes:
        """The frame of ``msg`` with this link's next sequence number: pymavlink's pack() leaves the
        counter alone (only MAVLink.send() advances it), and a ground station counts the gaps as loss."""
        mav = self.mav
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return data

    def sendto(self, msg, addr) -> None:
        self.send_bytes(self.pack(msg), [addr])

    def send_bytes(self, buf: bytes, addrs: Iterable[tuple[str, int]]) -> None:
        if self.sock is None:
            return
        for a in addrs:
            try:
                self.sock.sendto(buf, a)
                self.sent += 1
            except OSError:
                # Nobody listening, or the socket buffer is full: telemetry is best-effort.
                self.send_errors += 1

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class GcsLink:
    """The MAVLink vehicle for ground stations, driven by the simulator loop through :meth:`service`."""

    def __init__(
        self,
        vehicle: VehicleApi,
        options: GcsOptions,
        *,
        n_rotors: int = 4,
        origin: Home | None = None,
        battery: Any = None,
        gps: Callable[[], Any] | None = None,
        extra_params: Sequence[ParamRegistry] = (),
        load_mission: Callable[[Sequence[WireItem]], None] | None = None,
        wall_clock: Callable[[], float] = time.monotonic,
        inject_failure: Callable[[int, int, int], tuple[int, str]] | None = None,
        sensors: xs.SensorTap | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.options = options
        # The simulated world's sensor samples (HIGHRES_IMU, SCALED_IMU, VIBRATION); None: none sent.
        self.sensors = sensors
        self.sysid = options.sysid
        self.mav_type = mav_type_for_rotors(n_rotors)
        self.frame = LocalFrame(origin if origin is not None else Home())
        self.battery = battery
        self._gps = gps
        self._wall = wall_clock
        # The simulated world's failure injector (unit, type, instance) → (MAV_RESULT, text); None
        # where this process has no world (an autopilot over HIL): INJECT_FAILURE is UNSUPPORTED.
        self._inject_failure = inject_failure
        # Streams shared by all links (as ArduPilot's signing_streams): a frame heard on one link is
        # a replay on another.
        streams: dict = {}
        self._links = (
            [_Link(ep, self.sysid, i, streams) for i, ep in enumerate(options.endpoints)]
            if options.enabled else []
        )
        if options.signing_key is not None:
            if len(options.signing_key) != 32 or not any(options.signing_key):
                raise ValueError("GcsOptions.signing_key: expected 32 bytes, not all zero")
            for ln in self._links:
                ln.set_key(bytes(options.signing_key))
        self._allow = parse_allow(
            options.allow if options.allow is not None else default_allow(options.endpoints)
        )
        self._mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=COMPID)  # encoder only
        self.params = ParamServer(
            [vehicle.params, *extra_params],
            mav=self._mav,
            file=options.params_file,
            sysid=self.sysid,
            compid=COMPID,
        )
        self.missions = MissionServer(
            mav=self._mav,
            load=load_mission or (lambda items: load_mission_into(vehicle, items)),
            set_current=vehicle.set_mission_current,
            current=lambda: self._snap.mission_current if self._snap else -1,
            statustext=self.statustext,
            check_item=check_wire_item,
            sysid=self.sysid,
            compid=COMPID,
        )
        self.missions.on_current_changed = self._mission_changed
        # The autopilot enforces what is uploaded (a vehicle without set_geofence only stores it).
        feed = getattr(vehicle, "set_geofence", None)
        if feed is not None:
            self.missions.on_fence_changed = lambda: feed(self.missions.geofence, None)
            self.missions.on_rally_changed = lambda: feed(None, self.missions.rally_points)
        self.ftp = FtpServer(mav=self._mav, sysid=self.sysid, compid=COMPID)
        self._snap: Snapshot | None = None
        self._fresh = False  # self._snap taken in this service
        self._progress: tuple | None = None
        self._t_us = 0
        self._last_mission: tuple[int, int, int] | None = None
        self._reached = -1
        self._reached_count: int | None = None
        self._cmd_cache: dict[tuple, tuple[int, float]] = {}
        self._mission_dirty = False
        self.received = 0
        self._statustext_id = 0
        self._cur_link: _Link | None = None
        self._warned: set[str] = set()
        self.bad_input = BadInputLog(log)
        self._refusal_texts: dict[str, float] = {}
        self.hook: Callable | None = None  # the on_step hook of attach()
        self._after_ack: list = []

    # Lifecycle -------------------------------------------------------------------------------------
    def open(self) -> GcsLink:
        """Bind the sockets (OSError naming the link and port if one is busy) and load the params file."""
        try:
            for ln in self._links:
                ln.open()
        except OSError:
            self.close()
            raise
        self.params.load()
        return self

    def close(self) -> None:
        for ln in self._links:
            ln.close()

    def __enter__(self) -> GcsLink:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def local_addresses(self) -> dict[str, tuple[str, int]]:
        return {ln.ep.name: ln.local_address for ln in self._links if ln.sock is not None}

    def counters(self) -> dict[str, dict[str, int]]:
        """Per link: datagrams sent, failed sends, messages received, unparsable input, peers heard
        from (the Zenoh clock key's ``links``), and what was refused: datagrams from a source not
        allowed, messages unsigned, with a bad signature, replayed."""
        return {ln.ep.name: {"sent": ln.sent, "send_errors": ln.send_errors, "received": ln.received,
                             "bad": ln.bad, "peers": len(ln.peers),
                             **{f"refused_{k}": v for k, v in ln.refused.items()}} for ln in self._links}

    @property
    def geofence(self) -> Any:
        """The fence ground stations uploaded (:class:`mavsitl.link.geofence.Geofence`, empty if none):
        the autopilot's to enforce (GF_ACTION), read-only here; ``missions.on_fence_changed`` is
        called after every change."""
        return self.missions.geofence

    @property
    def rally_points(self) -> tuple:
        """The rally points uploaded (:class:`mavsitl.link.geofence.RallyPoint` s)."""
        return self.missions.rally_points

    @property
    def signing(self) -> bool:
        """True while the links sign and require signatures."""
        return any(ln.signing.secret_key is not None for ln in self._links)

    def startup_lines(self) -> list[str]:
        """The start-up block: where each client connects."""
        lines = [f"MAVLink vehicle: system {self.sysid}, component 1, PX4 identity, MAVLink 2"]
        if self.signing:
            lines.append("  MAVLink 2 signing required (MAVProxy: signing key PASSPHRASE)")
        lines.append("  accepting datagrams from " + ", ".join(str(n) for n in self._allow))
        for ln in self._links:
            host, port = ln.local_address if ln.sock is not None else (ln.ep.local_host, ln.ep.local_port)
            rh, rp = ln.remote
            lines.append(f"  link '{ln.ep.name}': sends to {rh}:{rp} from {host}:{port}")
            if rp == 14550:
                lines.append("    QGroundControl: connects by itself (UDP 14550)")
                lines.append(f"    MAVProxy:       mavproxy.py --master=udpin:{rh}:{rp}")
                lines.append(f"    pymavlink:      mavutil.mavlink_connection('udpin:{rh}:{rp}')")
            elif 14540 <= rp < 14550:
                lines.append(f"    MAVSDK 4.x:     Mavsdk(...).add_any_connection('udpin://0.0.0.0:{rp}')")
                lines.append(
                    f"    mavsdk-grpc:    await System().connect(system_address='udpin://0.0.0.0:{rp}')"
                )
            else:
                lines.append(f"    any client:     listen on udpin:{rh}:{rp}")
        return lines

    # The loop's entry point ------------------------------------------------------------------------
    def service(self, now_us: int) -> None:
        """Drain the sockets, answer, and send the telemetry due at simulated time ``now_us``."""
        if not self._links:
            return
        if now_us < self._t_us:
            for ln in self._links:  # the simulation restarted
                ln.next_us.clear()
                ln.due_us = 0
        self._t_us = now_us
        wall = self._wall()
        # The snapshot is taken when something needs it (a request, a stream due, a change of the
        # mission's progress): the autopilot's status costs more than the rest of a quiet service.
        self._fresh = False
        if self._snap is None:
            self._refresh()
        if self.signing:
            # One increment per message sent would fall behind the clients' clocks within minutes
            # and their new-stream check (≤ 60 s behind) would refuse us after a client restart.
            ts = signing_timestamp()
            for ln in self._links:
                if ln.signing.timestamp < ts:
                    ln.signing.timestamp = ts
        for ln in self._links:
            self._drain(ln, wall)
        self.missions.service(wall)
        self.params.service()
        self._events(wall)
        self._camera_triggers(wall)
        self._streams(now_us, wall)
        self._expire_cache(wall)

    poll = service

    def _refresh(self) -> Snapshot:
        """The vehicle's snapshot, taken at most once per service."""
        if not self._fresh:
            self._snap = snapshot_of(self.vehicle.status)
            self._fresh = True
        return self._snap

    def _progress_key(self) -> tuple | None:
        """What MISSION_CURRENT and MISSION_ITEM_REACHED follow, read from the autopilot's attributes
        without a snapshot; None for a vehicle without them (then every service takes one)."""
        v = self.vehicle
        try:
            return (v.mission_current, len(v.mission), v.mission_state, v.mission_reached,
                    v.mission_reached_count)
        except (AttributeError, TypeError):
            return None

    # Receiving -------------------------------------------------------------------------------------
    def _drain(self, ln: _Link, wall: float) -> None:
        if ln.sock is None:
            return
        for _ in range(MAX_DATAGRAMS_PER_SERVICE):
            try:
                data, addr = ln.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # ICMP errors of earlier sends (ECONNREFUSED) surface here on some systems
            if not self._allowed(addr[0]):
                ln.refused["source"] += 1
                self.bad_input.note(
                    "source",  # one kind: rotating source addresses must not each get a line
                    f"GCS link '{ln.ep.name}': datagram from {addr[0]}:{addr[1]} dropped: not an allowed "
                    "source (--gcs-allow)",
                )
                continue
            c = ln.stream.counters
            errors, garbage = c.errors, c.garbage_bytes
            try:
                # Each datagram on its own: a stray start byte at the end of one (or a peer's partial
                # frame) must not swallow the next datagram, another peer's perhaps, as its tail.
                msgs = ln.stream.feed(data, datagram=True)
            except Exception as exc:  # pymavlink's decoder on input it did not expect: drop the datagram
                ln.bad += 1
                self.bad_input.note(
                    f"parse: {type(exc).__name__}",
                    f"GCS link '{ln.ep.name}': undecodable datagram from {addr[0]}:{addr[1]} dropped: "
                    f"{type(exc).__name__}: {exc}",
                    exc_info=exc,
                )
                continue
            ln.bad += max(c.errors - errors, int(c.garbage_bytes > garbage))
            for msg in msgs:
                if isinstance(msg, _Refused):
                    self._refused(ln, addr, msg)
                    continue
                if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == COMPID:
                    continue  # our own traffic looped back, or a second vehicle with our id
                # An unsigned RADIO_STATUS passes the signing check but proves nothing of its sender.
                if ln.signing.secret_key is None or msg.get_signed():
                    ln.peers[addr] = wall
                ln.received += 1
                self.received += 1
                try:
                    self._dispatch(msg, ln, addr, wall)
                except Exception as exc:  # a malformed request must never stop the vehicle
                    self.bad_input.note(
                        f"{msg.get_type()}: {type(exc).__name__}",
                        f"GCS link '{ln.ep.name}': error handling {msg.get_type()} from {addr[0]}:{addr[1]}: "
                        f"{type(exc).__name__}: {exc}",
                        exc_info=exc,
                    )

    def _allowed(self, host: str) -> bool:
        try:
            ip = ipaddress.ip_address(host.split("%", 1)[0])
        except ValueError:
            return False
        return any(ip in net for net in self._allow if net.version == ip.version)

    _REFUSAL_TEXT = {
        "unsigned": "unsigned {name} refused (this link requires MAVLink 2 signing)",
        "signature": "{name} with a bad signature refused (wrong key?)",
        "replay": "{name} refused: its signing timestamp is not newer than the last (a replay?)",
    }

    def _refused(self, ln: _Link, addr, r: _Refused) -> None:
        ln.refused[r.why] += 1
        self.bad_input.note(
            f"signing: {r.why}",
            f"GCS link '{ln.ep.name}': " + self._REFUSAL_TEXT[r.why].format(name=r.name)
            + f" from system {r.src_system} component {r.src_component} at {addr[0]}:{addr[1]}",
        )

    def _setup_signing(self, msg, ln: _Link, addr) -> None:
        """SETUP_SIGNING from an authenticated peer: its key on every link (ArduPilot's
        ``handle_setup_signing``); all zeros with timestamp 0 turns signing off (the message's
        definition). Anything else is refused, with a log line."""
        if not self._for_us(msg):
            return
        who = f"system {msg.get_srcSystem()} at {addr[0]}:{addr[1]}"
        if ln.signing.secret_key is None or not msg.get_signed():
            self.bad_input.note(
                "SETUP_SIGNING: unsigned",
                f"GCS link '{ln.ep.name}': unsigned SETUP_SIGNING from {who} refused: a key is set with "
                "--signing-key or --signing-passphrase, then changed by a signed SETUP_SIGNING",
            )
            return
        if not ipaddress.ip_address(addr[0]).is_loopback:
            # The message carries the new key in clear: the spec and PX4 take it only over a secure
            # channel (USB); over a network anyone listening would learn it.
            self.bad_input.note(
                "SETUP_SIGNING: remote",
                f"GCS link '{ln.ep.name}': SETUP_SIGNING from {who} refused: a new key is taken only "
                "from this machine (it travels unencrypted)",
            )
            return
        key = bytes(msg.secret_key)
        ts = int(msg.initial_timestamp)
        if len(key) != 32 or (not any(key) and ts != 0):
            self.bad_input.note(
                "SETUP_SIGNING: key",
                f"GCS link '{ln.ep.name}': SETUP_SIGNING from {who} refused: an all-zero key "
                "(only all zeros with timestamp 0 means 'signing off')",
            )
            return
        for other in self._links:
            other.set_key(key if any(key) else None, ts)
        log.warning(
            "MAVLink 2 signing %s by SETUP_SIGNING from %s on link '%s'",
            "key changed" if any(key) else "turned off", who, ln.ep.name,
        )

    def _dispatch(self, msg, ln: _Link, addr, wall: float) -> None:
        t = msg.get_type()
        self._cur_link = ln
        self._refresh()

        def reply(m) -> None:
            ln.sendto(m, addr)

        if t == "COMMAND_LONG" or t == "COMMAND_INT":
            self._command(msg, reply, wall)
        elif t == "SET_MODE":
            self._set_mode_message(msg)
        elif t == "SETUP_SIGNING":
            self._setup_signing(msg, ln, addr)
        elif t == "FILE_TRANSFER_PROTOCOL":
            self.ftp.handle(msg, reply, (id(ln), addr, msg.get_srcSystem(), msg.get_srcComponent()))
        elif self.params.handle(msg, reply, self.broadcast, self.statustext, (id(ln), addr)):
            pass
        elif self.missions.handle(
            msg, reply, (id(ln), addr, msg.get_srcSystem(), msg.get_srcComponent()), wall
        ):
            self._mission_dirty = True
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target_local(msg)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT":
            self._position_target_global(msg)
        elif t == "SET_ATTITUDE_TARGET":
            self._attitude_target(msg)
        elif t == "MANUAL_CONTROL":
            self._manual_control(msg)
        elif t == "PING":
            if msg.target_system == 0:
                reply(
                    self._mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())
                )
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                # In simulated time, as PX4 (its clock is the simulator's in SITL), so a companion's
                # offset estimate (MAVROS) holds at any --speed; the wall clock drifted from it.
                reply(self._mav.timesync_encode(self._t_us * 1000, msg.ts1))
        # HEARTBEAT of a GCS, REQUEST_DATA_STREAM (PX4 ignores it too), ...: nothing to answer.

    def _for_us(self, msg) -> bool:
        return msg.target_system in (0, self.sysid) and msg.target_component in (0, COMPID)

    # Sending -----------------------------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        wall = self._wall()
        for ln in self._links:
            ln.send_bytes(ln.pack(msg), ln.destinations(wall))

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT on every link; texts over 50 characters are split into chunks with an id."""
        raw = text.encode("utf-8", "replace")
        if len(raw) <= 50:
            self.broadcast(self._mav.statustext_encode(severity, raw.ljust(50, b"\0")[:50]))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        for k, c in enumerate(chunks):
            # A chunk shorter than 50 bytes ends the text (its NUL terminator).
            self.broadcast(self._mav.statustext_encode(severity, c.ljust(50, b"\0"), self._statustext_id, k))
        if len(chunks[-1]) == 50:
            self.broadcast(
                self._mav.statustext_encode(severity, b"\0" * 50, self._statustext_id, len(chunks))
            )

    def _message(self, msgid: int, ln: _Link | None = None):
        """The message of a stream id, built from the present state (None: not available); ``ln``:
        the link it goes to (streams with a memory per link, as PX4's per-instance streams)."""
        s = self._snap
        assert s is not None
        t_ms = (self._t_us // 1000) & 0xFFFFFFFF
        m = self._mav
        if msgid in xs.EXTRA_IDS:
            return self._extra_message(msgid, ln or self._cur_link, t_ms)
        if msgid in xs.PAYLOAD_IDS:
            lk = ln or self._cur_link
            return xs.payload_message(msgid, m, self._t_us, self.vehicle, lk.seen if lk is not None else {},
                                      s.q_nb_wxyz)
        if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return to_mavlink_heartbeat(m, s, self.mav_type)
        if msgid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            return to_mavlink_sys_status(m, s, self.battery)
        if msgid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return m.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, s.landed_state)
        if msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return to_mavlink_attitude(m, t_ms, s)
        if msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return to_mavlink_attitude_quaternion(m, t_ms, s)
        if msgid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return to_mavlink_global_position_int(m, t_ms, s, self.frame)
        if msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return to_mavlink_local_position_ned(m, t_ms, s)
        if msgid == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            if self._gps is None:
                return None
            return to_mavlink_gps_raw_int(m, self._t_us, self._gps())
        if msgid == mavlink.MAVLINK_MSG_ID_VFR_HUD:
            return to_mavlink_vfr_hud(m, s, self.frame)
        if msgid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return to_mavlink_home_position(m, self._t_us, s, self.frame)
        if msgid == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            return None if self.battery is None else to_mavlink_battery_status(m, self.battery,
                                                                                s.battery_warning)
        if msgid == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            return to_mavlink_mission_current(m, s)
        if msgid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return to_mavlink_autopilot_version(m, self.sysid)
        return None

    def _extra_message(self, msgid: int, ln: _Link | None, t_ms: int):
        s = self._snap
        assert s is not None
        m, t_us, veh = self._mav, self._t_us, self.vehicle
        if msgid == mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
            return xs.estimator_status(m, t_us, s.estimator_flags, dict(s.estimator_test_ratios),
                                       s.estimator_accuracy)
        if msgid == mavlink.MAVLINK_MSG_ID_ODOMETRY:
            return xs.odometry(m, t_us, s.p_ned_m, s.v_ned_m_s, s.q_nb_wxyz, s.w_frd_rad_s,
                               getattr(veh, "ekf", None))
        if msgid == mavlink.MAVLINK_MSG_ID_WIND_COV:
            return xs.wind_cov(m, t_us, veh, self.frame.home.alt_msl_m - float(s.p_ned_m[2]))
        tap = self.sensors
        if msgid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            seen = ln.seen if ln is not None else {}
            return None if tap is None else xs.highres_imu(m, tap, seen, getattr(veh, "ekf", None))
        if msgid == mavlink.MAVLINK_MSG_ID_SCALED_IMU:
            return None if tap is None else xs.scaled_imu(m, tap)
        if msgid == mavlink.MAVLINK_MSG_ID_VIBRATION:
            return None if tap is None else xs.vibration(m, t_us, tap)
        view = xs.autopilot_view(veh, armed=s.armed, terminated=s.flight_terminated)
        if msgid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            return xs.servo_output_raw(m, t_us, view)
        if msgid == mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS:
            return xs.actuator_output_status(m, t_us, view)
        if msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            return xs.attitude_target(m, t_ms, view)
        if msgid == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            return xs.position_target_local_ned(m, t_ms, view)
        if msgid == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT:
            return xs.position_target_global_int(m, t_ms, view, self.frame)
        return None

    STREAMABLE = frozenset(DEFAULT_RATES_HZ["gcs"]) | frozenset(DEFAULT_RATES_HZ["api"])
    REQUESTABLE = STREAMABLE | {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION}

    def _streams(self, now_us: int, wall: float) -> None:
        for ln in self._links:
            if now_us < ln.due_us:
                continue
            self._refresh()
            dests = None
            earliest = 2**62
            for mid, interval in ln.intervals_us.items():
                if interval <= 0:
                    continue
                due = ln.next_us.get(mid)
                if due is None:
                    due = now_us
                if now_us < due:
                    earliest = min(earliest, due)
                    continue
                msg = self._message(mid, ln)
                # Keep the phase unless we fell a whole interval behind (a stalled loop): no bursts.
                nxt = due + interval if now_us - due < interval else now_us + interval
                ln.next_us[mid] = nxt
                earliest = min(earliest, nxt)
                if msg is None:
                    continue
                if dests is None:
                    dests = ln.destinations(wall)
                ln.send_bytes(ln.pack(msg), dests)
                if mid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
                    # PX4 sends the AUX outputs (DO_SET_SERVO's) as a second SERVO_OUTPUT_RAW, port 1.
                    payload = getattr(self.vehicle, "payload", None)
                    aux = xs.servo_output_raw_aux(self._mav, self._t_us, payload)
                    if aux is not None:
                        ln.send_bytes(ln.pack(aux), dests)
            ln.due_us = earliest

    def _camera_triggers(self, wall: float) -> None:
        """CAMERA_TRIGGER as each photo is taken (PX4 streams it at unlimited rate); no snapshot."""
        for ln in self._links:
            msgs = xs.camera_trigger_messages(self._mav, self.vehicle, ln.seen)
            if msgs:
                dests = ln.destinations(wall)
                for msg in msgs:
                    ln.send_bytes(ln.pack(msg), dests)

    def _events(self, wall: float) -> None:
        events = self.vehicle.pop_events()
        for ev in events:
            self.statustext(*_event_pair(ev))
        key = self._progress_key()
        if key is not None and key == self._progress and not self._mission_dirty and not events:
            return  # nothing the mission messages follow has moved
        self._progress = key
        s = self._refresh()
        self._announce_reached(s)
        key = (s.mission_current, s.mission_count, s.mission_state)
        if key != self._last_mission or self._mission_dirty:
            if self._last_mission is not None or self._mission_dirty:
                self.broadcast(to_mavlink_mission_current(self._mav, s))
            self._last_mission = key
            self._mission_dirty = False

    def _announce_reached(self, s: Snapshot) -> None:
        """One MISSION_ITEM_REACHED per reach, in the order the autopilot reached the items.

        By the reach count where the vehicle keeps one: several reaches within one service (a
        takeoff and the DO_ items after it) and a DO_JUMP back to an item reached before are all
        announced. Otherwise by the last reached seq, which sees only the latest of them.
        """
        since = getattr(self.vehicle, "reached_since", None)
        count = s.mission_reached_count
        if count is not None and since is not None:
            if self._reached_count is None:
                # A link opened after reaches announces the latest only, as the seq comparison does.
                self._reached_count = count - 1 if count > 0 and s.mission_reached >= 0 else count
            if count != self._reached_count:
                for seq in since(self._reached_count):
                    self.broadcast(self._mav.mission_item_reached_encode(int(seq)))
                self._reached_count = count
            self._reached = s.mission_reached
            return
        if s.mission_reached != self._reached:
            if s.mission_reached >= 0:
                self.broadcast(self._mav.mission_item_reached_encode(s.mission_reached))
            self._reached = s.mission_reached

    def _mission_changed(self) -> None:
        self._mission_dirty = True
        self._snap = snapshot_of(self.vehicle.status)
        self._fresh = True

    # Commands --------------------------------------------------------------------------------------
    def _command(self, msg, reply, wall: float) -> None:
        cmd = msg.command
        src = (msg.get_srcSystem(), msg.get_srcComponent())

        def ack(result: int, progress: int = 0) -> None:
            reply(self._mav.command_ack_encode(cmd, result, progress, 0, src[0], src[1]))

        if not self._for_us(msg):
            ack(mavlink.MAV_RESULT_FAILED)
            return
        is_int = msg.get_type() == "COMMAND_INT"
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.x if is_int else msg.param5,
            msg.y if is_int else msg.param6,
            msg.z if is_int else msg.param7,
        )
        key = None
        if cmd in _STATEFUL_COMMANDS:
            key = (src, cmd, is_int, getattr(msg, "frame", -1), struct.pack("<7d", *map(float, params)))
            hit = self._cmd_cache.get(key)
            if hit is not None and wall - hit[1] < RETRY_WINDOW_S and hit[2] == self._state_key():
                ack(hit[0])
                return
        handler = self._commands.get(cmd)
        if handler is None:
            ack(mavlink.MAV_RESULT_UNSUPPORTED)
            return
        self._after_ack = []
        result, reason = handler(self, msg, is_int, params, reply)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self._snap = snapshot_of(self.vehicle.status)
            if key is not None:
                self._cmd_cache[key] = (result, wall, self._state_key())
        elif key is not None:
            # A refused command changed nothing: its repetition is asked again (it may pass now).
            self._cmd_cache.pop(key, None)
        ack(result)
        for out in self._after_ack:
            reply(out)
        self._after_ack = []
        # The autopilot announces most rejections itself; add ours only where it did not.
        events = [_event_pair(e) for e in self.vehicle.pop_events()]
        for severity, text in events:
            self.statustext(severity, text)
        if result != mavlink.MAV_RESULT_ACCEPTED and reason and not any(reason in t for _, t in events):
            text = f"{_command_name(cmd)} rejected: {reason}"
            # The same refusal again within REFUSAL_TEXT_S gets its ACK only: a flood of one bad command
            # would otherwise send several STATUSTEXT chunks per datagram to every client.
            last = self._refusal_texts.get(text)
            if last is None or wall - last >= REFUSAL_TEXT_S:
                if len(self._refusal_texts) > 256:
                    self._refusal_texts.clear()
                self._refusal_texts[text] = wall
                self.statustext(mavlink.MAV_SEVERITY_WARNING, text)

    def _state_key(self) -> tuple[bool, int]:
        """What a state-changing command changes; a 'retry' after it moved on is a new command."""
        s = self._snap
        assert s is not None
        return (s.armed, s.custom_mode)

    def _expire_cache(self, wall: float) -> None:
        if len(self._cmd_cache) > 64:
            self._cmd_cache = {k: v for k, v in self._cmd_cache.items() if wall - v[1] < RETRY_WINDOW_S}

    def _invalid(self, what: str, reason: str) -> tuple[int, str]:
        """DENIED (MAVLink: "invalid parameters") for a parameter no client means, with one
        rate-limited log line per command and kind: a peer repeating it cannot fill stderr."""
        self.bad_input.note(f"{what}: {reason.split(' ', 1)[0]}", f"GCS: {what} refused: {reason}")
        return mavlink.MAV_RESULT_DENIED, reason

    @staticmethod
    def _res(r: Result) -> tuple[int, str]:
        ok, reason = r
        return (mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED), reason

    def _cmd_arm(self, msg, is_int, p, reply):
        force = p[1] == _FORCE_MAGIC
        if p[0] == 1.0:
            return self._res(self.vehicle.arm(force=force))
        if p[0] == 0.0:
            return self._res(self.vehicle.disarm(force=force) if force else self.vehicle.disarm())
        return mavlink.MAV_RESULT_DENIED, f"param1 must be 1 (arm) or 0 (disarm), got {p[0]}"

    def _home_alt_msl_m(self) -> float:
        s = self._snap
        assert s is not None
        return self.frame.home.alt_msl_m - float(s.home_ned_m[2])

    def _alt_above_home(self, z: float, frame: int | None) -> tuple[float | None, str]:
        """A command altitude → metres above home (None = NaN / unchanged); error text if the frame is bad."""
        if not math.isfinite(z):
            return None, ""
        if frame is None or frame in FRAMES_AMSL:
            rel = z - self._home_alt_msl_m()
        elif frame in FRAMES_RELATIVE:
            rel = z
        else:
            return None, f"frame {frame} is not supported (use 0/5 AMSL or 3/6 relative)"
        if abs(rel) > ALT_LIMIT_M:
            return None, f"altitude {z:g} m is {rel:g} m from home, beyond ±{ALT_LIMIT_M:g} m"
        return rel, ""

    def _cmd_takeoff(self, msg, is_int, p, reply):
        alt, err = self._alt_above_home(p[6], msg.frame if is_int else None)
        if err:
            return self._invalid("NAV_TAKEOFF", err)
        if alt is not None and not alt > 0.0:
            return mavlink.MAV_RESULT_DENIED, (
                f"takeoff altitude {p[6]:.1f} m is not above home ({self._home_alt_msl_m():.1f} m AMSL)"
            )
        return self._res(self.vehicle.takeoff(alt))

    def _cmd_land(self, msg, is_int, p, reply):
        return self._res(self.vehicle.land())

    def _cmd_rtl(self, msg, is_int, p, reply):
        return self._res(self.vehicle.return_to_launch())

    def _cmd_set_mode(self, msg, is_int, p, reply):
        base, main, sub = p[0], p[1], p[2]
        if not all(math.isfinite(v) for v in (base, main)):
            return mavlink.MAV_RESULT_DENIED, "DO_SET_MODE needs param1 (base mode) and param2 (main mode)"
        if not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED, "DO_SET_MODE: base mode without CUSTOM_MODE_ENABLED"
        if not (0 <= main < 256 and (not math.isfinite(sub) or 0 <= sub < 256)):
            return self._invalid("DO_SET_MODE", f"main={main} sub={sub} is not a PX4 mode")
        # Truncated as PX4's Commander casts them to uint8_t (within range, so nothing wraps).
        main_i, sub_i = int(main), int(sub) if math.isfinite(sub) else 0
        name = px4_mode_name((sub_i << 24) | (main_i << 16))
        if name is None:
            return mavlink.MAV_RESULT_DENIED, f"unknown PX4 mode main={main_i} sub={sub_i}"
        return self._res(self.vehicle.set_mode(name))

    def _set_mode_message(self, msg) -> None:
        if msg.target_system != self.sysid:
            return
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "SET_MODE without CUSTOM_MODE_ENABLED ignored")
            return
        name = px4_mode_name(msg.custom_mode)
        if name is None:
            self.statustext(
                mavlink.MAV_SEVERITY_WARNING, f"SET_MODE: unknown PX4 custom mode {msg.custom_mode}"
            )
            return
        ok, reason = self.vehicle.set_mode(name)
        if not ok:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Mode {name} rejected: {reason}")

    def _latlon(self, msg, is_int, p) -> tuple[float, float]:
        if is_int:
            x, y = int(p[4]), int(p[5])
            if x in _INT32_UNSET or y in _INT32_UNSET or (x == 0 and y == 0):
                return math.nan, math.nan
            return x * 1e-7, y * 1e-7
        lat, lon = p[4], p[5]
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0.0 and lon == 0.0):
            return math.nan, math.nan
        return lat, lon

    def _cmd_reposition(self, msg, is_int, p, reply):
        lat, lon = self._latlon(msg, is_int, p)
        if math.isfinite(lat) and not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return self._invalid("DO_REPOSITION", f"position {lat}, {lon} is not a latitude/longitude")
        alt_rel, err = self._alt_above_home(p[6], msg.frame if is_int else None)
        if err:
            return self._invalid("DO_REPOSITION", err)
        alt_msl = math.nan if alt_rel is None else alt_rel + self._home_alt_msl_m()
        if math.isfinite(p[0]) and p[0] > 0:
            ok, reason = self.vehicle.change_speed(p[0])
            if not ok:
                return mavlink.MAV_RESULT_DENIED, reason
        # param4: yaw in rad as PX4 reads it (MAVSDK sends rad); NaN keeps the heading.
        yaw = wrap_pi(float(p[3])) if math.isfinite(p[3]) else math.nan
        return self._res(self.vehicle.reposition(lat, lon, alt_msl, yaw))

    def _cmd_mission_start(self, msg, is_int, p, reply):
        first = p[0]
        if math.isfinite(first) and first > 0:
            seq = int_param(first, 0, 0xFFFF)  # a mission seq is a uint16 on the wire
            if seq is None:
                return self._invalid("MISSION_START", f"param1 {first!r} is not a mission item index")
            ok, reason = self.vehicle.set_mission_current(seq)
            if not ok:
                return mavlink.MAV_RESULT_DENIED, reason
            self._mission_dirty = True
        return self._res(self.vehicle.start_mission())

    def _cmd_set_mission_current(self, msg, is_int, p, reply):
        seq = int_param(p[0], 0, 0xFFFF)  # a mission seq is a uint16 on the wire
        if seq is None:
            return self._invalid("DO_SET_MISSION_CURRENT", f"param1 {p[0]!r} is not a mission item index")
        self._mission_dirty = True
        return self._res(self.vehicle.set_mission_current(seq))

    def _cmd_change_speed(self, msg, is_int, p, reply):
        kind, speed = p[0], p[1]
        # param1 speed type (0 air, 1 ground: both horizontal here; 2 climb, 3 descent), param2 the
        # speed (-1 unchanged, -2 back to the default, as the command's definition says).
        if math.isnan(speed):
            return mavlink.MAV_RESULT_ACCEPTED, ""  # no speed given: no change (as -1)
        if not (math.isfinite(kind) and kind == int(kind) and int(kind) in (0, 1, 2, 3)):
            return mavlink.MAV_RESULT_DENIED, f"speed type {kind!r} is not 0..3"
        if not (speed in (-1.0, -2.0) or (math.isfinite(speed) and speed > 0)):
            return mavlink.MAV_RESULT_DENIED, f"speed {speed!r} m/s must be > 0 (or -1, -2)"
        return self._res(self.vehicle.change_speed(speed, int(kind)))

    def _cmd_message_interval(self, msg, is_int, p, reply):
        # PX4 (MavlinkReceiver::set_message_interval) rounds param1 and answers FAILED for an id it
        # does not stream; NaN, inf and ids beyond 24 bits it converts undefined. Here each of those is
        # an invalid parameter (DENIED), as is an interval MESSAGE_INTERVAL could not report back.
        mid = int_param(p[0], 0, MSG_ID_MAX)
        if mid is None:
            return self._invalid(
                "SET_MESSAGE_INTERVAL", f"param1 {p[0]!r} is not a message id (an integer 0..{MSG_ID_MAX})"
            )
        interval = p[1]
        if not (math.isfinite(interval) and -1 <= interval <= INTERVAL_US_MAX):
            return self._invalid(
                "SET_MESSAGE_INTERVAL",
                f"param2 {interval!r} is not an interval (-1 = off, 0 = default, up to {INTERVAL_US_MAX} µs)",
            )
        if mid not in self.STREAMABLE:
            return mavlink.MAV_RESULT_DENIED, f"message {mid} cannot be streamed"
        for ln in self._requesting_links(reply):
            if interval == 0:
                ln.intervals_us[mid] = ln.default_intervals_us.get(mid, 0)
            elif interval < 0:
                ln.intervals_us[mid] = 0
            else:
                ln.intervals_us[mid] = max(MIN_INTERVAL_US, int(interval))
            ln.next_us.pop(mid, None)
            ln.due_us = 0
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def _requesting_links(self, reply) -> list[_Link]:
        # The rate applies to the link the request came in on (as PX4's per-instance streams).
        return [self._cur_link] if self._cur_link is not None else list(self._links)

    def _cmd_get_message_interval(self, msg, is_int, p, reply, what: str = "GET_MESSAGE_INTERVAL param1"):
        # PX4 (MavlinkReceiver::get_message_interval) answers any id, 0 for one it does not stream; an id
        # MESSAGE_INTERVAL's uint16 cannot carry (or NaN) gets no answer but DENIED here.
        mid = int_param(p[0], 0, MESSAGE_INTERVAL_ID_MAX)
        if mid is None:
            return self._invalid(
                what.split()[0],
                f"{what.split()[1]} {p[0]!r} is not a message id MESSAGE_INTERVAL can carry "
                f"(an integer 0..{MESSAGE_INTERVAL_ID_MAX})",
            )
        for ln in self._requesting_links(reply)[:1]:
            if mid in self.STREAMABLE:
                iv = ln.intervals_us.get(mid, 0)
                iv = min(iv, INTERVAL_US_MAX) if iv > 0 else -1  # -1: the stream is off
            else:
                iv = 0  # MESSAGE_INTERVAL: 0 = not available
            self._after_ack.append(self._mav.message_interval_encode(mid, iv))
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def _cmd_request_message(self, msg, is_int, p, reply):
        # PX4 (MavlinkReceiver::handle_request_message_command) answers DENIED for a message it has no
        # stream for; QGC's optional requests (AVAILABLE_MODES, COMPONENT_METADATA) end sooner on
        # UNSUPPORTED, kept here for a valid id; a param1 that is no message id at all is DENIED.
        mid = int_param(p[0], 0, MSG_ID_MAX)
        if mid is None:
            return self._invalid(
                "REQUEST_MESSAGE", f"param1 {p[0]!r} is not a message id (an integer 0..{MSG_ID_MAX})"
            )
        if mid == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return self._cmd_get_message_interval(
                msg, is_int, p[1:], reply, what="REQUEST_MESSAGE(MESSAGE_INTERVAL) param2"
            )
        if mid not in self.REQUESTABLE:
            return mavlink.MAV_RESULT_UNSUPPORTED, ""
        out = self._message(mid)
        if out is None:
            return mavlink.MAV_RESULT_DENIED, f"message {mid} is not available yet"
        self._after_ack.append(out)  # QGC's RequestMessageCoordinator needs both the ACK and the message
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def _cmd_inject_failure(self, msg, is_int, p, reply):
        """MAV_CMD_INJECT_FAILURE as PX4: DENIED while SYS_FAILURE_EN is 0 (mavlink_receiver), else
        the world's answer (ACCEPTED, or UNSUPPORTED for a unit or type it cannot fail), announced
        as PX4's failure injector logs it ("CMD_INJECT_FAILURE, ...", a warning that reaches the
        ground station as STATUSTEXT)."""
        if not self.params.get("SYS_FAILURE_EN"):
            return mavlink.MAV_RESULT_DENIED, "failure injection is disabled (set SYS_FAILURE_EN to 1)"
        # PX4 converts with (int)(p + 0.5f), undefined for NaN or out of range: refused here instead.
        # A finite number out of the enums' range is the world's to name ("unknown failure unit 999").
        unit, kind, instance = (int_param(v, -(2**31), 2**31 - 1) for v in p[:3])
        for name, value, got in (("param1 (failure unit)", unit, p[0]), ("param2 (failure type)", kind, p[1]),
                                 ("param3 (instance)", instance, p[2])):
            if value is None:
                return self._invalid("INJECT_FAILURE", f"{name} must be a finite number, got {got}")
        if self._inject_failure is None:
            return mavlink.MAV_RESULT_UNSUPPORTED, "no simulated world in this process to fail"
        try:
            result, text = self._inject_failure(unit, kind, instance)
        except Exception as exc:  # a bug in the world must not end the link: the client gets FAILED
            self.bad_input.note("INJECT_FAILURE: error", f"GCS: INJECT_FAILURE failed: {exc!r}")
            return mavlink.MAV_RESULT_FAILED, f"the failure injection failed: {exc}"
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"CMD_INJECT_FAILURE, {text}")
        return result, text

    def _cmd_autopilot_capabilities(self, msg, is_int, p, reply):
        self._after_ack.append(self._message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def _cmd_home_position(self, msg, is_int, p, reply):
        self._after_ack.append(self._message(mavlink.MAVLINK_MSG_ID_HOME_POSITION))
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def _cmd_payload(self, msg, is_int, p, reply):
        # PX4's camera_trigger and gimbal modules act on these outside a mission as well.
        payload = getattr(self.vehicle, "payload", None)
        if payload is None:
            return mavlink.MAV_RESULT_UNSUPPORTED, ""
        s = self._refresh()
        lat, lon, alt = self.frame.to_geodetic(*(float(v) for v in s.p_ned_m))
        ok = payload.command(msg.command, p, t_us=self._t_us, lat_deg=lat, lon_deg=lon, alt_msl_m=alt,
                             q_nb_wxyz=s.q_nb_wxyz)
        return (mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_UNSUPPORTED), ""

    _commands: dict[int, Callable] = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        mavlink.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink.MAV_CMD_NAV_LAND: _cmd_land,
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        mavlink.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink.MAV_CMD_DO_REPOSITION: _cmd_reposition,
        mavlink.MAV_CMD_MISSION_START: _cmd_mission_start,
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
        mavlink.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_message_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_autopilot_capabilities,
        mavlink.MAV_CMD_GET_HOME_POSITION: _cmd_home_position,
        mavlink.MAV_CMD_INJECT_FAILURE: _cmd_inject_failure,
        **dict.fromkeys(PAYLOAD_COMMANDS, _cmd_payload),
    }

    # Offboard and manual ---------------------------------------------------------------------------
    def _yaw(self) -> float:
        s = self._snap
        assert s is not None
        return float(euler_from_quat(s.q_nb_wxyz)[2])

    def _position_target_local(self, msg) -> None:
        if not self._for_us(msg):
            return
        m = msg.type_mask
        p = np.array([msg.x, msg.y, msg.z], dtype=float)
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        a = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
        p[[bool(m & (1 << i)) for i in range(3)]] = np.nan
        v[[bool(m & (1 << i)) for i in range(3, 6)]] = np.nan
        a[[bool(m & (1 << i)) for i in range(6, 9)]] = np.nan
        yaw = math.nan if m & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE else float(msg.yaw)
        yaw_rate = math.nan if m & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else float(msg.yaw_rate)
        if self._infinite_setpoint("SET_POSITION_TARGET_LOCAL_NED", p, v, a, yaw, yaw_rate):
            return
        s = self._snap
        assert s is not None
        f = msg.coordinate_frame
        if f in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD):
            # Body frames rotate by the heading only (MAVLink: x forward, y right, z down, level).
            c, sn = math.cos(self._yaw()), math.sin(self._yaw())
            rot = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            p, v, a = rot @ p, rot @ v, rot @ a
            if f != mavlink.MAV_FRAME_BODY_NED:
                p = p + s.p_ned_m
            if math.isfinite(yaw) and f != mavlink.MAV_FRAME_BODY_NED:
                yaw = wrap_pi(yaw + self._yaw())
        elif f == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
            p = p + s.p_ned_m
        elif f != mavlink.MAV_FRAME_LOCAL_NED:
            self.statustext(
                mavlink.MAV_SEVERITY_WARNING, f"SET_POSITION_TARGET_LOCAL_NED: frame {f} not supported"
            )
            return
        self._offboard(p, v, a, yaw, yaw_rate)

    def _position_target_global(self, msg) -> None:
        if not self._for_us(msg):
            return
        m = msg.type_mask
        f = msg.coordinate_frame
        if f in FRAMES_AMSL:
            alt_msl = msg.alt
        elif f in FRAMES_RELATIVE:
            alt_msl = msg.alt + self._home_alt_msl_m()
        else:
            self._warn_once(f"SET_POSITION_TARGET_GLOBAL_INT: frame {f} not supported")
            return
        if m & 0b111 != 0b111 and not (
            abs(msg.lat_int) <= 900_000_000 and abs(msg.lon_int) <= 1_800_000_000 and math.isfinite(alt_msl)
        ):
            # Projected, a latitude beyond the pole or an infinite altitude is no place (NaN, or inf).
            self._warn_once("SET_POSITION_TARGET_GLOBAL_INT: the position is no latitude/longitude/altitude")
            self.bad_input.note("SET_POSITION_TARGET_GLOBAL_INT: position", "GCS: an offboard position that "
                                f"is no place ignored: {msg.lat_int}, {msg.lon_int}, {alt_msl} m")
            return
        n, e, d = self.frame.to_ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt_msl)
        p = np.array([n, e, d])
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        a = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
        p[[bool(m & (1 << i)) for i in range(3)]] = np.nan
        v[[bool(m & (1 << i)) for i in range(3, 6)]] = np.nan
        a[[bool(m & (1 << i)) for i in range(6, 9)]] = np.nan
        yaw = math.nan if m & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE else float(msg.yaw)
        yaw_rate = math.nan if m & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else float(msg.yaw_rate)
        if self._infinite_setpoint("SET_POSITION_TARGET_GLOBAL_INT", p, v, a, yaw, yaw_rate):
            return
        self._offboard(p, v, a, yaw, yaw_rate)

    def _attitude_target(self, msg) -> None:
        """SET_ATTITUDE_TARGET: attitude + thrust (the body yaw rate as feed-forward), or, with the
        attitude ignored (type_mask bit 7), body rates + thrust; an ignored rate is NaN, which the
        rate controller holds at 0 (PX4)."""
        if not self._for_us(msg):
            return
        m = msg.type_mask
        rates = [float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate)]
        given = [not m & (1 << i) for i in range(3)]
        rates = [r if g else math.nan for r, g in zip(rates, given, strict=True)]
        q = None if m & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE else np.array(msg.q, dtype=float)
        if q is not None:
            nq = float(np.linalg.norm(q))
            if not (math.isfinite(nq) and nq > 0.5):
                self.statustext(mavlink.MAV_SEVERITY_WARNING, "SET_ATTITUDE_TARGET: invalid quaternion")
                return
            q = q / nq
        elif not any(given):
            self._warn_once("SET_ATTITUDE_TARGET: attitude and all body rates ignored, nothing to fly")
            return
        elif any(math.isinf(r) for r in rates):
            self._warn_once(f"SET_ATTITUDE_TARGET: body rates {rates} rad/s are not finite")
            return
        ignore_thrust = bool(m & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE)
        # Ignored: NaN, which the vehicle reads as "keep the last thrust" (PX4's THROTTLE_IGNORE).
        thrust = math.nan if ignore_thrust else float(msg.thrust)
        if not ignore_thrust and not 0.0 <= thrust <= 1.0:
            self._warn_once(f"SET_ATTITUDE_TARGET: thrust {thrust} outside [0, 1]")
            return
        from mavsitl.autopilot.autopilot import OffboardSetpoint

        if q is None:
            sp = OffboardSetpoint(rates_frd_rad_s=tuple(rates), thrust=thrust)
        else:
            sp = OffboardSetpoint(
                attitude_q_nb_wxyz=tuple(float(c) for c in q), thrust=thrust, yaw_rate_rad_s=rates[2]
            )
        self.vehicle.set_offboard_setpoint(sp)

    def _offboard(self, p, v, a, yaw: float, yaw_rate: float) -> None:
        from mavsitl.autopilot.autopilot import OffboardSetpoint

        def vec(x):
            return None if not np.any(np.isfinite(x)) else tuple(float(c) for c in x)

        self.vehicle.set_offboard_setpoint(
            OffboardSetpoint(
                position_ned_m=vec(p),
                velocity_ned_m_s=vec(v),
                acceleration_ned_m_s2=vec(a),
                yaw_rad=yaw,
                yaw_rate_rad_s=yaw_rate,
            )
        )

    def _infinite_setpoint(self, what: str, *values) -> bool:
        """True (and said once) if a used setpoint field is ±inf: NaN means "not controlled", but an
        infinite target has no meaning, and rotated into NED it would become NaN."""
        if not any(np.isinf(np.asarray(v, dtype=float)).any() for v in values):
            return False
        self._warn_once(f"{what}: a setpoint is infinite, ignored")
        self.bad_input.note(f"{what}: inf", f"GCS: {what} with an infinite setpoint ignored")
        return True

    def _warn_once(self, text: str) -> None:
        if text not in self._warned:
            self._warned.add(text)
            self.statustext(mavlink.MAV_SEVERITY_WARNING, text)

    def _manual_control(self, msg) -> None:
        if msg.target != self.sysid:
            return

        def axis(v: int) -> float:
            return 0.0 if v == 0x7FFF else max(-1.0, min(1.0, v / 1000.0))

        # z: 0..1000 with 500 = centre (PX4, QGC's centred-throttle joystick) → throttle 0..1.
        throttle = 0.5 if msg.z == 0x7FFF else max(0.0, min(1.0, msg.z / 1000.0))
        fn = getattr(self.vehicle, "manual_control", None)
        if fn is None:
            self._warn_once("MANUAL_CONTROL ignored: the autopilot has no manual input yet")
            return
        fn(pitch=axis(msg.x), roll=axis(msg.y), throttle=throttle, yaw=axis(msg.r))


# ---------------------------------------------------------------------------------------------------
# Wiring into the simulator.


def attach(
    sim: Any,
    options: GcsOptions,
    *,
    battery_spec: Any = None,
    inject_failure: Callable[[int, int, int], tuple[int, str]] | None = None,
) -> GcsLink:
    """Open the GCS link of a :class:`mavsitl.engine.simulator.Simulator` and service it from an
    ``on_step`` hook.

    Adds the battery model (fed by the motors' electrical power every tick; its BAT1_* parameters
    are served with the autopilot's), the GPS receiver's last fix for GPS_RAW_INT (as the autopilot
    got it, faults applied; none for :data:`GPS_LOST_S`: NO_FIX), the mission file of
    ``options.mission_file`` and ``inject_failure`` (see :class:`GcsLink`; the engine's is
    :func:`mavsitl.engine.faults.ground_station_injector`). The caller closes the returned link.
    """
    from mavsitl.physics.battery import Battery, BatteryParams, motor_power_W, spec_for_airframe

    af = sim.airframe
    # The engine's battery, stepped by the engine for every backend; a simulator without one gets its
    # own here, stepped by this link.
    battery = getattr(sim, "battery", None)
    own_battery = battery is None
    if own_battery:
        battery = Battery(battery_spec or spec_for_airframe(af.motor.max_voltage_V))
    elif battery_spec is not None:
        battery.set_spec(battery_spec)
    # The newest fix the autopilot was given (faults applied: a GPS switched off is seen as off).
    fix: list = [sim.sensors.latest.gps, sim.t_us]

    def last_fix() -> Any:
        return fix[0] if fix[0] is not None and sim.t_us - fix[1] < GPS_LOST_S * 1e6 else None

    imu_cfg = getattr(getattr(getattr(sim.sensors, "cfg", None), "imu", None), "accel", None)
    tap = xs.SensorTap(getattr(imu_cfg, "saturation_m_s2", None))
    link = open_link(
        sim.autopilot,
        options,
        n_rotors=af.n_rotors,
        origin=sim.home,
        battery=battery,
        gps=last_fix,
        extra_params=(BatteryParams(battery),),
        inject_failure=inject_failure,
        sensors=tap,
    )
    last = [sim.t_us]

    def hook(s: Any) -> None:
        t = s.t_us
        got = getattr(s, "readings", None)
        tap.feed(got)
        if got is not None and got.gps is not None:
            fix[0], fix[1] = got.gps, t
        if own_battery:
            battery.step((t - last[0]) * 1e-6, motor_power_W(af, s.vehicle))
            last[0] = t
        link.service(t)

    sim.on_step.append(hook)
    link.hook = hook
    return link


def open_link(
    vehicle: VehicleApi,
    options: GcsOptions,
    *,
    n_rotors: int,
    origin: Home,
    battery: Any = None,
    gps: Callable[[], Any] | None = None,
    extra_params: Sequence[ParamRegistry] = (),
    inject_failure: Callable[[int, int, int], tuple[int, str]] | None = None,
    sensors: xs.SensorTap | None = None,
) -> GcsLink:
    """Open the GCS link of an autopilot: bind the sockets, apply ``options.params_file`` and load
    ``options.mission_file`` (a ConfigError names the file). What :func:`attach` does for the
    in-process simulator, and what ``mavsitl autopilot --hil`` does with no simulator in its process
    (``battery=None``: SYS_STATUS claims no battery, no BATTERY_STATUS). The caller services the link
    once per tick with the simulated time and closes it.
    """
    link = GcsLink(
        vehicle, options, n_rotors=n_rotors, origin=origin, battery=battery, gps=gps,
        extra_params=extra_params, inject_failure=inject_failure, sensors=sensors,
    )
    try:
        link.open()  # a bad parameter file raises after the sockets are bound: close them too
        if options.mission_file:
            load_mission_file_into(link, options.mission_file)
    except BaseException:
        link.close()
        raise
    return link


def load_mission_file_into(link: GcsLink, path: str) -> list:
    """Load a .plan / WPL file as the vehicle's mission (and the one a download returns); returns
    its :class:`mavsitl.mission.MissionItem` s."""
    from mavsitl.config import ConfigError
    from mavsitl.mission import MissionError, load_mission_file

    try:
        items = load_mission_file(path)  # a WPL file's row 0 is home, as QGroundControl reads it
    except MissionError as exc:
        raise ConfigError(f"--mission {path}: {exc}") from None
    wire = [mission_item_to_wire(it) for it in items]
    ok, reason = link.vehicle.load_mission(items)
    if not ok:
        raise ConfigError(f"--mission {path}: {reason}")
    link.missions.set_items(wire)
    if path.lower().endswith(".plan"):
        _load_plan_fence_into(link, path)
    return items


def _load_plan_fence_into(link: GcsLink, path: str) -> None:
    """A .plan's geoFence and rallyPoints, as QGroundControl would upload them with its mission."""
    import json

    from mavsitl.config import ConfigError, read_text
    from mavsitl.link.geofence import plan_items
    from mavsitl.link.mission_server import MissionRejected

    try:
        fence, rally = plan_items(json.loads(read_text(path)))
        if fence:
            link.missions.set_fence(fence)
        if rally:
            link.missions.set_rally(rally)
    except (ValueError, MissionRejected) as exc:
        raise ConfigError(f"--mission {path}: {exc}") from None
