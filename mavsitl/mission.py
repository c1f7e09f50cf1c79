"""Mission items with MAVLink MISSION_ITEM_INT semantics, their validation, and mission files.

An item is ``(seq, frame, command, param1..4, x, y, z)`` exactly as MISSION_ITEM_INT carries it:

- global frames (MAV_FRAME_GLOBAL 0 / GLOBAL_INT 5: z is AMSL; GLOBAL_RELATIVE_ALT 3 /
  GLOBAL_RELATIVE_ALT_INT 6: z is above home): x = latitude·1e7, y = longitude·1e7 (int), z in m;
- MAV_FRAME_MISSION (2), for the items without a location (DO_ commands, DO_JUMP, RTL, ...): x, y, z
  are params 5–7 (DO_DIGICAM_CONTROL's shoot, DO_MOUNT_CONTROL's mount mode, ...).

Each command is taken in the frames PX4 takes it in and no other (``GLOBAL_FRAME_COMMANDS``,
``MISSION_FRAME_COMMANDS``): a DO_ item or RTL in a global frame is refused with
MAV_MISSION_UNSUPPORTED, as PX4 refuses it; :func:`load_wpl` alone moves such rows of ArduPilot-style
files to MAV_FRAME_MISSION.

Seq 0 is the first real item (PX4 convention; no home item). The navigator flies:

====================  =========================================================================
NAV_TAKEOFF           z: altitude; x = y = 0 takes off where the vehicle stands
NAV_WAYPOINT          p1 hold time s (NaN = 0), p2 acceptance radius m (0/NaN = NAV_ACC_RAD),
                      p4 yaw deg (NaN = face the direction of travel)
NAV_LOITER_TIME       p1 time s; x, y, z the loiter point
NAV_LOITER_UNLIM      x, y, z: hold there until the mission is changed
NAV_LAND              x = y = 0 lands where the vehicle is, else at x, y
NAV_RETURN_TO_LAUNCH  return home and land (RTL)
NAV_LOITER_TO_ALT,    flown as a waypoint to x, y, z (``FLOWN_AS``), as PX4 flies them on a
CONDITION_GATE        multicopter
NAV_VTOL_TAKEOFF,     flown as NAV_TAKEOFF / NAV_LAND
NAV_VTOL_LAND
DO_CHANGE_SPEED       p1 speed type (0/1 horizontal, 2 climb, 3 descent), p2 speed m/s (−1: unchanged,
                      −2: back to the parameter)
DO_JUMP               p1 target seq, p2 repeat count (−1: forever)
NAV_DELAY             p1 seconds to wait where the vehicle stopped (the waypoint before it is not
                      flown through); −1 (a time of day) is not supported: a warning, no wait
====================  =========================================================================

Every other item PX4's ``parse_mavlink_mission_item`` takes (``DO_COMMANDS``: camera, gimbal, ROI,
servo, delays, ...) are taken too, their params checked where they are read:
:mod:`mavsitl.autopilot.payload` acts on the camera, mount and servo items and the others are skipped
in flight with a warning, as PX4's navigator skips what no module acts on. A command PX4 refuses
(NAV_LOITER_TURNS, NAV_SPLINE_WAYPOINT, ...) is refused here too, but for CONDITION_YAW: PX4 answers
it MAV_MISSION_UNSUPPORTED, mavsitl takes it (in MAV_FRAME_MISSION) so that the QGroundControl and
ArduPilot plans that carry it load, and skips it in flight with a STATUSTEXT warning
("Mission item N: CONDITION_YAW skipped"); the vehicle does not turn.

:func:`validate_mission` rejects what cannot be stored or flown with a :class:`MissionError` naming the
item and the problem (and its MAV_MISSION_RESULT). Files: QGroundControl ``.plan`` JSON
(:func:`load_plan`, Survey, CorridorScan and StructureScan complex items expanded) and QGC WPL 110
text (:func:`load_wpl`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

_C = mavlink
# Navigation items the navigator flies as their own kind.
FLOWN_COMMANDS = frozenset(
    {
        _C.MAV_CMD_NAV_TAKEOFF,
        _C.MAV_CMD_NAV_WAYPOINT,
        _C.MAV_CMD_NAV_LOITER_TIME,
        _C.MAV_CMD_NAV_LOITER_UNLIM,
        _C.MAV_CMD_NAV_LAND,
        _C.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    }
)
# Navigation items PX4 takes (in a global frame, with a position) that a multicopter flies as another:
# LOITER_TO_ALT and CONDITION_GATE as a waypoint to their position, the VTOL takeoff and landing as
# the multicopter's (PX4's navigator does the same on a rotary wing). ``MissionItem.flown_as`` says which.
FLOWN_AS = {
    _C.MAV_CMD_NAV_LOITER_TO_ALT: _C.MAV_CMD_NAV_WAYPOINT,
    _C.MAV_CMD_CONDITION_GATE: _C.MAV_CMD_NAV_WAYPOINT,
    _C.MAV_CMD_NAV_VTOL_TAKEOFF: _C.MAV_CMD_NAV_TAKEOFF,
    _C.MAV_CMD_NAV_VTOL_LAND: _C.MAV_CMD_NAV_LAND,
}
NAV_COMMANDS = FLOWN_COMMANDS | frozenset(FLOWN_AS)
# The non-navigation items PX4's MavlinkMissionManager::parse_mavlink_mission_item takes (PX4 v1.12 to
# main: DO_SET_SERVO and SET_CAMERA_ZOOM until DO_SET_ACTUATOR and SET_CAMERA_SOURCE replaced them, so
# both). The autopilot changes speed and jumps itself, mavsitl.autopilot.payload acts on the camera,
# mount and servo items, every other one is skipped in flight with a warning, as PX4's navigator
# skips them.
# CONDITION_YAW deviates from PX4 on purpose: PX4's parse_mavlink_mission_item has no case for it
# (MAV_MISSION_UNSUPPORTED in either frame), but plans from QGroundControl and ArduPilot carry it and
# the issue this implements asks that they load; it is taken in MAV_FRAME_MISSION only and skipped in
# flight with a STATUSTEXT warning saying so (payload.skipped_text), never flown.
DO_COMMANDS = frozenset(
    {
        _C.MAV_CMD_DO_CHANGE_SPEED,
        _C.MAV_CMD_DO_JUMP,
        _C.MAV_CMD_NAV_ROI,
        _C.MAV_CMD_DO_SET_ROI,
        _C.MAV_CMD_DO_SET_ROI_LOCATION,
        _C.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET,
        _C.MAV_CMD_DO_SET_ROI_NONE,
        _C.MAV_CMD_DO_WINCH,
        _C.MAV_CMD_DO_GRIPPER,
        _C.MAV_CMD_DO_SET_HOME,
        _C.MAV_CMD_DO_SET_SERVO,
        _C.MAV_CMD_DO_SET_ACTUATOR,
        _C.MAV_CMD_DO_LAND_START,
        _C.MAV_CMD_DO_TRIGGER_CONTROL,
        _C.MAV_CMD_DO_DIGICAM_CONTROL,
        _C.MAV_CMD_DO_MOUNT_CONFIGURE,
        _C.MAV_CMD_DO_MOUNT_CONTROL,
        _C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
        _C.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
        _C.MAV_CMD_SET_CAMERA_FOCUS,
        _C.MAV_CMD_SET_CAMERA_ZOOM,
        _C.MAV_CMD_SET_CAMERA_MODE,
        _C.MAV_CMD_SET_CAMERA_SOURCE,
        _C.MAV_CMD_IMAGE_START_CAPTURE,
        _C.MAV_CMD_IMAGE_STOP_CAPTURE,
        _C.MAV_CMD_VIDEO_START_CAPTURE,
        _C.MAV_CMD_VIDEO_STOP_CAPTURE,
        _C.MAV_CMD_DO_CONTROL_VIDEO,
        _C.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
        _C.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL,
        _C.MAV_CMD_OBLIQUE_SURVEY,
        _C.MAV_CMD_DO_VTOL_TRANSITION,
        _C.MAV_CMD_NAV_DELAY,
        _C.MAV_CMD_CONDITION_DELAY,
        _C.MAV_CMD_CONDITION_DISTANCE,
        _C.MAV_CMD_CONDITION_YAW,
    }
)
SUPPORTED_COMMANDS = NAV_COMMANDS | DO_COMMANDS
# Non-navigation items that carry a location (x, y, z), so PX4 takes them in a global frame only.
_LOCATION_DO = frozenset({_C.MAV_CMD_DO_SET_ROI_LOCATION})
_ROI_MODE = frozenset({_C.MAV_CMD_NAV_ROI, _C.MAV_CMD_DO_SET_ROI})
_NO_POSITION_CMDS = frozenset({_C.MAV_CMD_NAV_RETURN_TO_LAUNCH})
GLOBAL_FRAMES = frozenset(
    {
        mavlink.MAV_FRAME_GLOBAL,
        mavlink.MAV_FRAME_GLOBAL_INT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    }
)
RELATIVE_FRAMES = frozenset(
    {mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
)
# Which commands each frame takes, as PX4's MavlinkMissionManager::parse_mavlink_mission_item
# (src/modules/mavlink/mavlink_mission.cpp; main at 002f10c, and v1.13 at 46ef517) sorts them: its
# first branch, for MAV_FRAME_GLOBAL / GLOBAL_RELATIVE_ALT (and GLOBAL_INT / GLOBAL_RELATIVE_ALT_INT
# of a MISSION_ITEM_INT; no TERRAIN frame), switches over the items with a location (the navigation
# items but RTL, NAV_ROI / DO_SET_ROI, DO_SET_ROI_LOCATION, CONDITION_GATE, and the fence and rally
# items, which belong to the other mission types here); its second, for MAV_FRAME_MISSION, over the
# others (DO_JUMP, the DO_ and camera items, and NAV_RETURN_TO_LAUNCH, which is in that switch only).
# A command outside its frame's switch is MAV_MISSION_UNSUPPORTED, any other frame (LOCAL_*, BODY_*,
# TERRAIN_*) MAV_MISSION_UNSUPPORTED_FRAME. MAVSDK (mission_impl.cpp) and QGroundControl send the
# non-location items, RTL included, in MAV_FRAME_MISSION.
GLOBAL_FRAME_COMMANDS = (NAV_COMMANDS - _NO_POSITION_CMDS) | _LOCATION_DO | _ROI_MODE
MISSION_FRAME_COMMANDS = (DO_COMMANDS - _LOCATION_DO) | _NO_POSITION_CMDS
# The ROI modes each frame's branch takes (any other: MAV_MISSION_INVALID_PARAM1).
_ROI_MODES_BY_FRAME = {
    True: (frozenset({_C.MAV_ROI_LOCATION, _C.MAV_ROI_NONE}), "NONE (0) or LOCATION (3)"),
    False: (frozenset({_C.MAV_ROI_NONE, _C.MAV_ROI_WPNEXT, _C.MAV_ROI_WPINDEX}),
            "NONE (0), WPNEXT (1) or WPINDEX (2)"),
}
# Commands whose x = y = 0 means "where the vehicle is".
_HERE_OK = frozenset(
    {_C.MAV_CMD_NAV_TAKEOFF, _C.MAV_CMD_NAV_LAND, _C.MAV_CMD_NAV_VTOL_TAKEOFF, _C.MAV_CMD_NAV_VTOL_LAND}
)
_NO_POSITION = _NO_POSITION_CMDS


class MissionError(ValueError):
    """A mission item the autopilot cannot fly; ``index`` is its position (seq), or None for the file.

    ``result`` is the MAV_MISSION_RESULT a ground station is answered with in the MISSION_ACK of an
    upload: UNSUPPORTED (command), UNSUPPORTED_FRAME, INVALID_SEQUENCE, INVALID_PARAM1..7 (the
    param, x, y or z at fault), INVALID (the mission as a whole, e.g. a DO_JUMP to a missing item),
    ERROR (anything else: files, wrong types).
    """

    def __init__(self, index: int | None, problem: str, result: int = mavlink.MAV_MISSION_ERROR) -> None:
        self.index = index
        self.problem = problem
        self.result = int(result)
        where = f"mission item {index}" if index is not None else "mission"
        super().__init__(f"{where}: {problem}")


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"command {command}"


def frame_name(frame: int) -> str:
    entry = mavlink.enums["MAV_FRAME"].get(frame)
    return entry.name if entry is not None else f"frame {frame}"


@dataclasses.dataclass(frozen=True, slots=True)
class MissionItem:
    """One MISSION_ITEM_INT (mission_type MISSION). x, y: degE7 for global frames."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int | float = 0
    y: int | float = 0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    @property
    def is_nav(self) -> bool:
        """An item the navigator flies (it waits for it to be reached); the others are done at once."""
        return self.command in NAV_COMMANDS

    @property
    def flown_as(self) -> int:
        """The command the navigator flies this item as (its own, but for those of ``FLOWN_AS``)."""
        return FLOWN_AS.get(self.command, self.command)

    @property
    def has_position(self) -> bool:
        """False when the item means "here" (x = y = 0 for TAKEOFF and LAND) or carries no position
        to fly to (RTL, and every non-navigation item, even a DO_SET_ROI_LOCATION's)."""
        if self.command in _NO_POSITION or not self.is_nav:
            return False
        return not (self.command in _HERE_OK and self.x == 0 and self.y == 0)

    def altitude_relative(self, home_alt_msl_m: float) -> float:
        """z as altitude above home (m)."""
        return self.z if self.frame in RELATIVE_FRAMES else self.z - home_alt_msl_m

    @classmethod
    def waypoint(
        cls,
        seq: int,
        lat_deg: float,
        lon_deg: float,
        alt_rel_m: float,
        *,
        hold_s: float = 0.0,
        acceptance_radius_m: float = 0.0,
        yaw_deg: float = math.nan,
    ) -> MissionItem:
        return cls(
            seq,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink.MAV_CMD_NAV_WAYPOINT,
            hold_s,
            acceptance_radius_m,
            0.0,
            yaw_deg,
            _deg_e7(lat_deg),
            _deg_e7(lon_deg),
            alt_rel_m,
        )

    @classmethod
    def takeoff(cls, seq: int, alt_rel_m: float, lat_deg: float = 0.0, lon_deg: float = 0.0) -> MissionItem:
        return cls(
            seq,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink.MAV_CMD_NAV_TAKEOFF,
            0.0,
            0.0,
            0.0,
            math.nan,
            _deg_e7(lat_deg),
            _deg_e7(lon_deg),
            alt_rel_m,
        )

    @classmethod
    def return_to_launch(cls, seq: int) -> MissionItem:
        return cls(seq, mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    @classmethod
    def land(cls, seq: int, lat_deg: float = 0.0, lon_deg: float = 0.0) -> MissionItem:
        return cls(
            seq,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink.MAV_CMD_NAV_LAND,
            0.0,
            0.0,
            0.0,
            math.nan,
            _deg_e7(lat_deg),
            _deg_e7(lon_deg),
            0.0,
        )

    @classmethod
    def change_speed(cls, seq: int, speed_m_s: float, speed_type: int = 1) -> MissionItem:
        return cls(
            seq,
            mavlink.MAV_FRAME_MISSION,
            mavlink.MAV_CMD_DO_CHANGE_SPEED,
            float(speed_type),
            speed_m_s,
            -1.0,
            0.0,
        )

    @classmethod
    def jump(cls, seq: int, target_seq: int, repeat: int) -> MissionItem:
        return cls(seq, mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_DO_JUMP, float(target_seq), float(repeat))


def _deg_e7(deg: float) -> int:
    if not math.isfinite(deg):
        raise MissionError(None, f"coordinate {deg!r} is not a finite number", mavlink.MAV_MISSION_INVALID)
    return int(round(deg * 1e7))


def _finite(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _nan_or_finite(v) -> bool:
    """NaN ("not set", as MAVSDK sends unused params) or a finite number; ±inf is neither."""
    return isinstance(v, int | float) and not isinstance(v, bool) and not math.isinf(v)


# Bounds of what an item may carry, beyond which it is refused on upload with the field named.
INT32_MAX = 2**31 - 1  # MISSION_ITEM_INT x / y: what a stored item must fit to be downloaded again
ALT_LIMIT_M = 100_000.0  # |z| of a positioned item: above any multicopter's ceiling, far inside float32
# DO_CHANGE_SPEED climb (2) / descent (3): the autopilot flies them within MPC_Z_VEL_MAX_UP / _DN's
# range, whose lower bound (PX4's) is 0.5 m/s; a slower speed is refused on upload.
MIN_VERTICAL_SPEED_M_S = 0.5

_R = mavlink  # MAV_MISSION_RESULT names, shorter
_PARAM_RESULT = (
    _R.MAV_MISSION_INVALID_PARAM1,
    _R.MAV_MISSION_INVALID_PARAM2,
    _R.MAV_MISSION_INVALID_PARAM3,
    _R.MAV_MISSION_INVALID_PARAM4,
)


FLOAT32_MAX = 3.4028234663852886e38


def _check_frame(it: MissionItem, i: int, name: str) -> None:
    """The frame, then the command in it, then an ROI's mode, in PX4's order and with its results
    (see ``GLOBAL_FRAME_COMMANDS``)."""
    glob = it.frame in GLOBAL_FRAMES
    if not glob and it.frame != mavlink.MAV_FRAME_MISSION:
        raise MissionError(
            i,
            f"{name} in unsupported frame {frame_name(it.frame)} ({it.frame}); expected GLOBAL (0), "
            "GLOBAL_RELATIVE_ALT (3), GLOBAL_INT (5), GLOBAL_RELATIVE_ALT_INT (6) or MISSION (2)",
            _R.MAV_MISSION_UNSUPPORTED_FRAME,
        )
    if it.command not in (GLOBAL_FRAME_COMMANDS if glob else MISSION_FRAME_COMMANDS):
        expected = "MISSION (2)" if glob else "a GLOBAL frame (0, 3, 5, 6)"
        raise MissionError(
            i,
            f"{name} is not taken in frame {frame_name(it.frame)} ({it.frame}); expected {expected}",
            _R.MAV_MISSION_UNSUPPORTED,
        )
    if it.command in _ROI_MODE:
        modes, expected = _ROI_MODES_BY_FRAME[glob]
        # PX4 reads the mode as (int)param1.
        if not (_finite(it.param1) and abs(it.param1) < 2**31 and int(it.param1) in modes):
            raise MissionError(
                i,
                f"{name}: ROI mode param1 = {it.param1!r} in frame {frame_name(it.frame)} "
                f"({it.frame}) is not {expected}",
                _R.MAV_MISSION_INVALID_PARAM1,
            )


def validate_item(it: MissionItem, index: int | None = None) -> MissionItem:
    """One item's own rules (everything but its seq and the targets of DO_JUMP, which need the whole
    mission): a known command, a frame it may use, and every field it uses finite and in range.
    Raises MissionError with the MAV_MISSION_RESULT that names the field, as PX4's
    ``MavlinkMissionManager::parse_mavlink_mission_item`` answers each item as it arrives
    (UNSUPPORTED_FRAME, UNSUPPORTED, INVALID_PARAM1..4, INVALID_PARAM5_X, _PARAM6_Y, _PARAM7).
    Fields a command does not use may hold anything the wire can carry back (NaN included)."""
    i = it.seq if index is None else index
    if not isinstance(it, MissionItem):
        raise MissionError(i, f"expected a MissionItem, got {type(it).__name__}")
    cmd = it.command
    name = command_name(cmd)
    if cmd not in SUPPORTED_COMMANDS:
        raise MissionError(
            i,
            f"unsupported command {name} ({cmd}); a mission takes the items PX4 takes, "
            "and CONDITION_YAW",
            _R.MAV_MISSION_UNSUPPORTED,
        )
    positioned = cmd in NAV_COMMANDS and cmd not in _NO_POSITION
    _check_frame(it, i, name)
    located = cmd in _LOCATION_DO or (cmd in _ROI_MODE and it.frame in GLOBAL_FRAMES
                                      and int(it.param1) == _C.MAV_ROI_LOCATION)
    for k, v in enumerate((it.param1, it.param2, it.param3, it.param4)):
        if not isinstance(v, int | float) or isinstance(v, bool):
            raise MissionError(i, f"{name}: param{k + 1} is {v!r}, not a number", _PARAM_RESULT[k])
        if math.isfinite(v) and abs(v) > FLOAT32_MAX:
            # The wire's params are float32: such an item could be stored but never sent back.
            raise MissionError(i, f"{name}: param{k + 1} = {v!r} does not fit a float32", _PARAM_RESULT[k])
    if it.frame in GLOBAL_FRAMES:
        coords = (
            ("x (latitude degE7)", it.x, 90e7, _R.MAV_MISSION_INVALID_PARAM5_X),
            ("y (longitude degE7)", it.y, 180e7, _R.MAV_MISSION_INVALID_PARAM6_Y),
        )
        for label, v, lim, res in coords:
            if not _finite(v):
                raise MissionError(i, f"{name}: {label} is {v!r}, not a finite number", res)
            if abs(v) > lim:
                raise MissionError(i, f"{name}: {label} = {v} is out of range ±{lim:.0f}", res)
    else:
        # params 5 and 6 of a DO_ or RTL item: unused, but stored as MISSION_ITEM_INT's int32 x / y.
        for label, v, res in (
            ("x (param5)", it.x, _R.MAV_MISSION_INVALID_PARAM5_X),
            ("y (param6)", it.y, _R.MAV_MISSION_INVALID_PARAM6_Y),
        ):
            if not _nan_or_finite(v) or (math.isfinite(v) and not -INT32_MAX - 1 <= round(v) <= INT32_MAX):
                raise MissionError(i, f"{name}: {label} = {v!r} does not fit MISSION_ITEM_INT's int32", res)
    if not isinstance(it.z, int | float) or isinstance(it.z, bool):
        raise MissionError(i, f"{name}: z is {it.z!r}, not a number", _R.MAV_MISSION_INVALID_PARAM7)
    if math.isfinite(it.z) and abs(it.z) > FLOAT32_MAX:
        raise MissionError(i, f"{name}: z = {it.z!r} does not fit a float32", _R.MAV_MISSION_INVALID_PARAM7)
    if (positioned and cmd not in (_C.MAV_CMD_NAV_LAND, _C.MAV_CMD_NAV_VTOL_LAND)) or located:
        if not _finite(it.z):
            raise MissionError(
                i, f"{name}: altitude z is {it.z!r}, not a finite number", _R.MAV_MISSION_INVALID_PARAM7
            )
        if abs(it.z) > ALT_LIMIT_M:
            raise MissionError(
                i,
                f"{name}: altitude z = {it.z:g} m is beyond ±{ALT_LIMIT_M:g} m",
                _R.MAV_MISSION_INVALID_PARAM7,
            )
    if cmd == mavlink.MAV_CMD_NAV_WAYPOINT:
        if not (_nan_or_finite(it.param1) and not it.param1 < 0):
            raise MissionError(
                i,
                f"NAV_WAYPOINT: hold time param1 = {it.param1} s must be >= 0 (NaN: none)",
                _R.MAV_MISSION_INVALID_PARAM1,
            )
        if not (_nan_or_finite(it.param2) and not it.param2 < 0):
            raise MissionError(
                i,
                f"NAV_WAYPOINT: acceptance radius param2 = {it.param2} m must be >= 0 (0/NaN: NAV_ACC_RAD)",
                _R.MAV_MISSION_INVALID_PARAM2,
            )
        if not _nan_or_finite(it.param4):
            raise MissionError(
                i,
                f"NAV_WAYPOINT: yaw param4 = {it.param4} deg is not a heading (NaN: along the track)",
                _R.MAV_MISSION_INVALID_PARAM4,
            )
    elif cmd == mavlink.MAV_CMD_NAV_LOITER_TIME and not (_finite(it.param1) and it.param1 >= 0):
        raise MissionError(
            i,
            f"NAV_LOITER_TIME: time param1 = {it.param1!r} s must be a finite number >= 0",
            _R.MAV_MISSION_INVALID_PARAM1,
        )
    elif cmd == mavlink.MAV_CMD_DO_JUMP:
        # Bounded to 16 bits: PX4 stores both in 16-bit fields (a larger target wraps to another item there).
        what = (
            ("target param1", 0, "is not an item number"),
            ("repeat count param2", -1, "must be an integer"),
        )
        for k, (label, lo, problem) in enumerate(what):
            v = (it.param1, it.param2)[k]
            if not _finite(v) or v != int(v) or v < lo or v > 0xFFFF:
                raise MissionError(i, f"DO_JUMP: {label} = {v!r} {problem} ({lo}..65535)", _PARAM_RESULT[k])
    elif cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
        kind, speed = it.param1, it.param2
        # The autopilot reads the type as int(param1): NaN must not reach it.
        if not (_finite(kind) and int(kind) in (0, 1, 2, 3)):
            raise MissionError(
                i, f"DO_CHANGE_SPEED: speed type param1 = {kind!r} is not 0..3", _R.MAV_MISSION_INVALID_PARAM1
            )
        if not _finite(speed):
            raise MissionError(
                i,
                f"DO_CHANGE_SPEED: speed param2 = {speed!r} is not a finite number",
                _R.MAV_MISSION_INVALID_PARAM2,
            )
        if speed not in (-1, -2) and not speed > 0:
            raise MissionError(
                i,
                f"DO_CHANGE_SPEED: speed param2 = {speed} must be > 0 (or -1: unchanged, -2: the default)",
                _R.MAV_MISSION_INVALID_PARAM2,
            )
        if speed > 0 and int(kind) in (2, 3) and speed < MIN_VERTICAL_SPEED_M_S:
            raise MissionError(
                i,
                f"DO_CHANGE_SPEED: {'climb' if int(kind) == 2 else 'descent'} speed param2 = {speed} m/s is "
                f"below {MIN_VERTICAL_SPEED_M_S} m/s",
                _R.MAV_MISSION_INVALID_PARAM2,
            )
    else:
        _validate_do_params(it, i, name)
    return it


def _param_error(i: int, name: str, k: int, label: str, v, expected: str) -> MissionError:
    """k: the param's number 1..7 (5, 6, 7: x, y, z)."""
    field = f"param{k}" if k <= 4 else ("x (param5)", "y (param6)", "z (param7)")[k - 5]
    results = (*_PARAM_RESULT, _R.MAV_MISSION_INVALID_PARAM5_X, _R.MAV_MISSION_INVALID_PARAM6_Y,
               _R.MAV_MISSION_INVALID_PARAM7)
    return MissionError(i, f"{name}: {label} {field} = {v!r} {expected}", results[k - 1])


def _validate_do_params(it: MissionItem, i: int, name: str) -> None:
    """The params a non-navigation item is acted on with: finite where the payload reads them (NaN
    where MAVLink lets it mean "unchanged"), integers where they count or name something."""
    cmd = it.command
    p = (it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)

    def need(k: int, label: str, ok: bool, expected: str) -> None:
        if not ok:
            raise _param_error(i, name, k, label, p[k - 1], expected)

    def integer(v, lo: float, hi: float) -> bool:
        return _finite(v) and v == int(v) and lo <= v <= hi

    if cmd == _C.MAV_CMD_DO_SET_SERVO:
        # PX4's mission feasibility check: AUX output 0..5, |PWM| up to PWM_DEFAULT_MAX (2500 µs);
        # mavsitl shows 16 AUX outputs, and a negative pulse width is no PWM.
        need(1, "servo", integer(it.param1, 0, 15), "is not an output number (0..15)")
        need(2, "PWM", _finite(it.param2) and 0 <= it.param2 <= 2500, "is not a pulse width (0..2500 µs)")
    elif cmd == _C.MAV_CMD_DO_MOUNT_CONTROL:
        for k, label in ((1, "pitch"), (2, "roll"), (3, "yaw")):
            need(k, label, _nan_or_finite(p[k - 1]), "is not an angle in degrees (NaN: unchanged)")
        need(7, "mount mode", math.isnan(it.z) or integer(it.z, 0, 6), "is not a MAV_MOUNT_MODE (0..6)")
    elif cmd == _C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
        for k, label in ((1, "pitch"), (2, "yaw"), (3, "pitch rate"), (4, "yaw rate")):
            need(k, label, _nan_or_finite(p[k - 1]), "is not a number (NaN: unchanged)")
        need(5, "flags", math.isnan(it.x) or integer(it.x, 0, 2**32 - 1), "are not GIMBAL_MANAGER_FLAGS")
    elif cmd == _C.MAV_CMD_DO_SET_CAM_TRIGG_DIST:
        need(1, "distance", _finite(it.param1) and it.param1 >= 0, "is not a distance >= 0 m (0: off)")
    elif cmd == _C.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL:
        need(1, "interval", _finite(it.param1) and it.param1 >= 0, "is not an interval >= 0 ms (0: off)")
    elif cmd == _C.MAV_CMD_IMAGE_START_CAPTURE:
        need(2, "interval", math.isnan(it.param2) or (_finite(it.param2) and it.param2 >= 0),
             "is not an interval >= 0 s")
        need(3, "image count", math.isnan(it.param3) or integer(it.param3, 0, 2**31 - 1),
             "is not a count >= 0 (0: until stopped)")
    elif cmd == _C.MAV_CMD_DO_TRIGGER_CONTROL:
        need(1, "enable", math.isnan(it.param1) or it.param1 in (-1, 0, 1), "is not -1, 0 or 1")
    elif cmd == _C.MAV_CMD_CONDITION_YAW:
        need(1, "heading", _finite(it.param1), "is not an angle in degrees")
    elif cmd in (_C.MAV_CMD_NAV_DELAY, _C.MAV_CMD_CONDITION_DELAY):
        need(1, "delay", math.isnan(it.param1) or (_finite(it.param1) and it.param1 >= -1),
             "is not a time in s (-1: none)")


def validate_mission(items: Sequence[MissionItem]) -> list[MissionItem]:
    """The items, checked; raises MissionError naming the first item that cannot be flown."""
    items = list(items)
    n = len(items)
    for i, it in enumerate(items):
        if not isinstance(it, MissionItem):
            raise MissionError(i, f"expected a MissionItem, got {type(it).__name__}")
        if it.seq != i:
            raise MissionError(
                i,
                f"seq is {it.seq}, expected {i} (items must be numbered 0..{n - 1})",
                mavlink.MAV_MISSION_INVALID_SEQUENCE,
            )
        validate_item(it, i)
        if it.command == mavlink.MAV_CMD_DO_JUMP:
            target = int(it.param1)
            # A target outside the mission, or the jump itself: the mission as a whole is wrong (PX4).
            if not 0 <= target < n:
                raise MissionError(
                    i,
                    f"DO_JUMP: target item {target} does not exist (mission has items 0..{n - 1})",
                    mavlink.MAV_MISSION_INVALID,
                )
            if target == i:
                raise MissionError(i, "DO_JUMP: jumps to itself", mavlink.MAV_MISSION_INVALID)
    return items


# Files ---------------------------------------------------------------------------------------------


def _num(v) -> float:
    return math.nan if v is None else float(v)


# QGroundControl's complex items (src/MissionManager): Survey and CorridorScan (TransectStyleComplexItem)
# store the simple items they fly under "TransectStyleComplexItem" → "Items", written as SimpleItems;
# StructureScan stores only its geometry, and QGroundControl builds its items when it uploads them.
TRANSECT_COMPLEX_TYPES = ("survey", "CorridorScan")
STRUCTURE_SCAN = "StructureScan"
QGC_EARTH_RADIUS_M = 6371000.0  # QGCGeo's convertGeoToNed / convertNedToGeo (PX4's map projection)


def load_plan(path: str | Path) -> list[MissionItem]:
    """The mission of a QGroundControl ``.plan`` file, in order: its simple items, and the simple
    items QGroundControl would upload for its Survey, CorridorScan and StructureScan complex items
    (the stored "Items" of the first two; the third rebuilt from its polygon, layers and camera as
    QGroundControl's StructureScanComplexItem does). Numbered from 0; a DO_JUMP's target (a doJumpId,
    which QGroundControl writes as the item's sequence number) becomes the target's seq."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise MissionError(None, f"{p}: file not found") from None
    except json.JSONDecodeError as exc:
        raise MissionError(None, f"{p}: invalid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise MissionError(None, f'{p}: not a QGroundControl plan (fileType must be "Plan")')
    mission = doc.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise MissionError(None, f"{p}: field 'mission.items': expected a list")
    # (the plan's item number, where inside it, the SimpleItem object or a built item) in flight order
    flat: list[tuple[int, str, dict | tuple]] = []
    for i, it in enumerate(mission["items"]):
        if not isinstance(it, dict):
            raise MissionError(i, f"{p}: expected an object, got {it!r}")
        kind = it.get("type")
        if kind == "SimpleItem":
            flat.append((i, "", it))
        elif kind == "ComplexItem":
            ctype = it.get("complexItemType")
            if ctype in TRANSECT_COMPLEX_TYPES:
                sub = _transect_items(p, i, it)
                flat.extend((i, f"{ctype} item {k}: ", s) for k, s in enumerate(sub))
            elif ctype == STRUCTURE_SCAN:
                built = _structure_scan_items(p, i, it)
                flat.extend((i, f"StructureScan item {k}: ", b) for k, b in enumerate(built))
            else:
                raise MissionError(
                    i,
                    f"{p}: ComplexItem of complexItemType {ctype!r} is not supported; only SimpleItem "
                    f"and the complex items {', '.join(TRANSECT_COMPLEX_TYPES)}, {STRUCTURE_SCAN}",
                )
        else:
            raise MissionError(
                i, f"{p}: item type {kind!r} is not supported; only SimpleItem and ComplexItem"
            )
    # QGroundControl resolves a DO_JUMP against the simple items' doJumpIds only; the items inside a
    # Survey or CorridorScan (their doJumpId is their sequence number too) are targets here as well
    # where no simple item has the number. A StructureScan stores no items, so nothing in it has a
    # doJumpId: a jump meant for it names no item, and is refused (as QGroundControl refuses it,
    # "Could not find doJumpId") rather than guessed at.
    jump_ids: dict[int, int] = {}
    inner_ids: dict[int, int] = {}
    scans: list[int] = []
    for seq, (i, where, it) in enumerate(flat):
        if isinstance(it, dict) and "doJumpId" in it:
            if not _finite(it["doJumpId"]):
                raise MissionError(i, f"{p}: {where}field 'doJumpId' is {it['doJumpId']!r}, not a number")
            if where:
                inner_ids.setdefault(int(it["doJumpId"]), seq)
            else:
                jump_ids[int(it["doJumpId"])] = seq
        elif where.startswith(STRUCTURE_SCAN + " item 0:"):
            scans.append(i)
    for k, seq in inner_ids.items():
        jump_ids.setdefault(k, seq)
    items = []
    for seq, (i, where, it) in enumerate(flat):
        if isinstance(it, tuple):
            frame, cmd, pv, autocontinue = it
        else:
            frame, cmd, pv, autocontinue = _simple_fields(p, i, where, it)
        if cmd == mavlink.MAV_CMD_DO_JUMP and _finite(pv[0]):
            if int(pv[0]) not in jump_ids:
                hint = (
                    f" (a StructureScan, plan item {', '.join(map(str, scans))}, has no doJumpId to jump "
                    "to; jump to a simple item before it)" if scans else ""
                )
                target = int(pv[0])
                raise MissionError(i, f"{p}: {where}DO_JUMP: target doJumpId {target} does not exist{hint}")
            pv[0] = float(jump_ids[int(pv[0])])
        if frame in GLOBAL_FRAMES:
            x = _deg_e7_or_nan(pv[4])
            y = _deg_e7_or_nan(pv[5])
        else:
            x, y = pv[4], pv[5]
        items.append(MissionItem(seq, frame, cmd, pv[0], pv[1], pv[2], pv[3], x, y, pv[6],
                                 autocontinue=autocontinue))
    try:
        return validate_mission(items)
    except MissionError as exc:
        # Name the plan's item (and the complex item's part) the mission item came from.
        i, where, _ = flat[exc.index] if exc.index is not None and exc.index < len(flat) else (None, "", None)
        origin = f" (plan item {i}{', ' + where.rstrip(': ') if where else ''})" if i is not None else ""
        raise MissionError(exc.index, f"{p}: {exc.problem}{origin}", exc.result) from None


def _simple_fields(p: Path, i: int, where: str, it: dict) -> tuple[int, int, list[float], int]:
    """(frame, command, params 1..7, autocontinue) of a SimpleItem object: "params" with 7 values, or
    QGroundControl's first format, 4 params and a "coordinate" [lat, lon, alt] (MissionItem::load)."""
    params = it.get("params")
    coord = it.get("coordinate")
    if isinstance(params, list) and len(params) == 4 and isinstance(coord, list) and len(coord) == 3:
        params = [*params, *coord]
    if not isinstance(params, list) or len(params) != 7:
        raise MissionError(i, f"{p}: {where}field 'params': expected a list of 7 values")
    try:
        pv = [_num(v) for v in params]
        cmd = int(it.get("command", -1))
        frame = int(it.get("frame", -1))
    except (TypeError, ValueError):
        raise MissionError(i, f"{p}: {where}fields 'params', 'command', 'frame': expected numbers") from None
    return frame, cmd, pv, int(bool(it.get("autoContinue", True)))


def _transect_items(p: Path, i: int, it: dict) -> list[dict]:
    ctype = it.get("complexItemType")
    inner = it.get("TransectStyleComplexItem")
    if not isinstance(inner, dict):
        raise MissionError(
            i, f"{p}: ComplexItem {ctype!r}: field 'TransectStyleComplexItem' is missing, so the plan "
            "holds none of the items it flies (save it again with QGroundControl)"
        )
    sub = inner.get("Items")
    if not isinstance(sub, list) or not sub:
        raise MissionError(
            i, f"{p}: ComplexItem {ctype!r}: field 'TransectStyleComplexItem.Items' is "
            f"{'missing' if sub is None else 'empty' if sub == [] else 'not a list'}, so the plan holds "
            "none of the items it flies (save it again with QGroundControl)"
        )
    for k, s in enumerate(sub):
        if not isinstance(s, dict) or s.get("type", "SimpleItem") != "SimpleItem":
            raise MissionError(i, f"{p}: ComplexItem {ctype!r}: Items[{k}]: expected a SimpleItem, got {s!r}")
    return sub


def _structure_field(p: Path, i: int, obj: dict, key: str, label: str, kind: type = float):
    v = obj.get(key)
    ok = isinstance(v, bool) if kind is bool else _finite(v)
    if not ok:
        what = "missing" if v is None else f"{v!r}, not {'true/false' if kind is bool else 'a number'}"
        raise MissionError(i, f"{p}: ComplexItem 'StructureScan': field '{label}' is {what}")
    return v if kind is bool else float(v)


def _structure_scan_items(p: Path, i: int, it: dict) -> list[tuple]:
    """The items QGroundControl's StructureScanComplexItem::appendMissionItems uploads (version 3):
    an entrance waypoint at the flight polygon's first vertex and EntranceAltitude, ROI_WPNEXT_OFFSET
    (pitch GimbalPitch, yaw +90° toward the structure), per layer a waypoint at each vertex and back
    at the first with camera triggering at AdjustedFootprintSide from the first on and off after the
    last, ROI_NONE, and the exit waypoint at the entrance. The flight polygon is the structure's,
    offset by DistanceToSurface (QGCMapPolygon::offset: each edge moved to its left, outward for
    QGroundControl's clockwise polygons, in the tangent plane at vertex 0); layers start half a layer
    height (AdjustedFootprintFrontal) above ScanBottomAlt, or below StructureHeight with StartFromTop."""
    f = _structure_field
    calc = it.get("CameraCalc")
    if not isinstance(calc, dict):
        raise MissionError(i, f"{p}: ComplexItem 'StructureScan': field 'CameraCalc' is missing")
    entrance = f(p, i, it, "EntranceAltitude", "EntranceAltitude")
    bottom = f(p, i, it, "ScanBottomAlt", "ScanBottomAlt")
    height = f(p, i, it, "StructureHeight", "StructureHeight")
    layers = f(p, i, it, "Layers", "Layers")
    pitch = f(p, i, it, "GimbalPitch", "GimbalPitch")
    from_top = f(p, i, it, "StartFromTop", "StartFromTop", bool)
    dist = f(p, i, calc, "DistanceToSurface", "CameraCalc.DistanceToSurface")
    frontal = f(p, i, calc, "AdjustedFootprintFrontal", "CameraCalc.AdjustedFootprintFrontal")
    side = f(p, i, calc, "AdjustedFootprintSide", "CameraCalc.AdjustedFootprintSide")
    if not frontal > 0:
        raise _scan_error(
            p, i, f"field 'CameraCalc.AdjustedFootprintFrontal' is {frontal:g}, not a layer height > 0"
        )
    # QGroundControl recounts the layers on load from the heights (StructureScanComplexItem::
    # _recalcLayerInfo runs as StructureHeight is set, after Layers): the count it flies.
    layers = max(math.ceil(max(height - bottom, 0.0) / frontal), 1)
    poly = it.get("polygon")
    if not isinstance(poly, list) or len(poly) < 3 or not all(
        isinstance(v, list) and len(v) >= 2 and _finite(v[0]) and _finite(v[1]) for v in poly
    ):
        raise _scan_error(p, i, "field 'polygon' is not a list of 3 or more [lat, lon] vertices")
    flight = _offset_polygon([(float(v[0]), float(v[1])) for v in poly], dist, p, i)
    rel, mission_frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_MISSION
    wp, cam = mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST

    def waypoint(lat: float, lon: float, alt: float) -> tuple:
        return rel, wp, [0.0, 0.0, 0.0, math.nan, lat, lon, alt], 1

    roi = mavlink.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET
    out = [waypoint(*flight[0], entrance), (mission_frame, roi, [0.0, 0.0, 0.0, 0.0, pitch, 0.0, 90.0], 1)]
    half = frontal / 2.0
    alt = height - half if from_top else bottom + half
    n = len(flight)
    for _layer in range(layers):
        for k in range(n + 1):
            out.append(waypoint(*flight[k % n], alt))
            if k == 0:
                out.append((mission_frame, cam, [side, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0], 1))
        out.append((mission_frame, cam, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 1))
        alt += -frontal if from_top else frontal
    out.append((mission_frame, mavlink.MAV_CMD_DO_SET_ROI_NONE, [0.0] * 7, 1))
    out.append(waypoint(*flight[0], entrance))
    return out


def _geo_to_ne(lat: float, lon: float, lat0: float, lon0: float) -> tuple[float, float]:
    """QGCGeo's convertGeoToNed (the azimuthal equidistant projection at the origin)."""
    la, lo, la0, lo0 = map(math.radians, (lat, lon, lat0, lon0))
    cos_dlon = math.cos(lo - lo0)
    arg = max(-1.0, min(1.0, math.sin(la0) * math.sin(la) + math.cos(la0) * math.cos(la) * cos_dlon))
    c = math.acos(arg)
    k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
    north = k * (math.cos(la0) * math.sin(la) - math.sin(la0) * math.cos(la) * cos_dlon) * QGC_EARTH_RADIUS_M
    east = k * math.cos(la) * math.sin(lo - lo0) * QGC_EARTH_RADIUS_M
    return north, east


def _ne_to_geo(north: float, east: float, lat0: float, lon0: float) -> tuple[float, float]:
    """QGCGeo's convertNedToGeo, the inverse of :func:`_geo_to_ne`."""
    x, y = north / QGC_EARTH_RADIUS_M, east / QGC_EARTH_RADIUS_M
    c = math.hypot(x, y)
    la0, lo0 = math.radians(lat0), math.radians(lon0)
    if c == 0.0:
        return lat0, lon0
    sc, cc = math.sin(c), math.cos(c)
    lat = math.asin(cc * math.sin(la0) + x * sc * math.cos(la0) / c)
    lon = lo0 + math.atan2(y * sc, c * math.cos(la0) * cc - x * math.sin(la0) * sc)
    return math.degrees(lat), math.degrees(lon)


def _scan_error(p: Path, i: int, problem: str) -> MissionError:
    return MissionError(i, f"{p}: ComplexItem 'StructureScan': {problem}")


def _offset_polygon(
    poly: list[tuple[float, float]], dist: float, p: Path, i: int
) -> list[tuple[float, float]]:
    """QGCMapPolygon::offset: every edge moved ``dist`` to its left (in north-east coordinates at
    vertex 0), vertex k the crossing of the moved edges k-1 and k."""
    lat0, lon0 = poly[0]
    ne = [(0.0, 0.0)] + [_geo_to_ne(la, lo, lat0, lon0) for la, lo in poly[1:]]
    n = len(ne)
    edges = []
    for k in range(n):
        (n1, e1), (n2, e2) = ne[k], ne[(k + 1) % n]
        length = math.hypot(n2 - n1, e2 - e1)
        if length == 0.0:
            raise _scan_error(p, i, f"polygon vertices {k} and {(k + 1) % n} coincide")
        # Left of the direction of travel, seen from above with north up: (dn, de) → (de, -dn)·dist/length.
        on, oe = (e2 - e1) / length * dist, -(n2 - n1) / length * dist
        edges.append(((n1 + on, e1 + oe), (n2 + on, e2 + oe)))
    out = []
    for k in range(n):
        (a1, a2), (b1, b2) = edges[k - 1], edges[k]
        dan, dae = a2[0] - a1[0], a2[1] - a1[1]
        dbn, dbe = b2[0] - b1[0], b2[1] - b1[1]
        den = dan * dbe - dae * dbn
        if abs(den) < 1e-12:
            raise _scan_error(p, i, f"polygon edges at vertex {k} are parallel")
        t = ((b1[0] - a1[0]) * dbe - (b1[1] - a1[1]) * dbn) / den
        out.append(_ne_to_geo(a1[0] + t * dan, a1[1] + t * dae, lat0, lon0))
    return out


def _deg_e7_or_nan(v: float) -> int | float:
    return int(round(v * 1e7)) if math.isfinite(v) else v


def load_wpl(path: str | Path, *, first_is_home: bool = False) -> list[MissionItem]:
    """A QGC WPL 110 text file (tab-separated: seq current frame command p1..p4 lat lon alt autocontinue).

    Items are taken as PX4 numbers them (seq 0 is the first item); files written for ArduPilot carry
    the home position as item 0, which ``first_is_home=True`` drops (and renumbers the rest). A row of
    an item PX4 takes only in MAV_FRAME_MISSION (a DO_ item, DO_JUMP, RTL) in a global frame, as
    ArduPilot's ground stations write them, is read in MAV_FRAME_MISSION, its lat / lon as params 5 / 6;
    a ``.plan`` keeps the frame it states (QGroundControl writes 2 for these items, and uploads what
    the file says), so such an item there is refused as PX4 refuses it.
    """
    p = Path(path)
    try:
        lines = [ln.strip() for ln in p.read_text().splitlines()]
    except FileNotFoundError:
        raise MissionError(None, f"{p}: file not found") from None
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0].startswith("QGC WPL 110"):
        raise MissionError(None, f"{p}: line 1: expected the header 'QGC WPL 110'")
    rows = []
    for ln_no, ln in enumerate(lines[1:], start=2):
        f = ln.split()
        if len(f) != 12:
            raise MissionError(None, f"{p}: line {ln_no}: expected 12 fields, got {len(f)}")
        try:
            rows.append(
                (int(f[0]), int(f[1]), int(f[2]), int(f[3]), *(float(v) for v in f[4:11]), int(f[11]))
            )
        except ValueError as exc:
            raise MissionError(None, f"{p}: line {ln_no}: {exc}") from None
    if first_is_home:
        rows = rows[1:]
    items = []
    for i, (_seq, cur, frame, cmd, p1, p2, p3, p4, lat, lon, alt, ac) in enumerate(rows):
        if cmd == mavlink.MAV_CMD_DO_JUMP and first_is_home:
            p1 -= 1
        if frame in GLOBAL_FRAMES and cmd in MISSION_FRAME_COMMANDS and cmd not in GLOBAL_FRAME_COMMANDS:
            # Mission Planner and MAVProxy files written for ArduPilot (which ignores a DO_ item's
            # frame) carry DO_ / RTL rows in frame 0 or 3; PX4 takes these only in MAV_FRAME_MISSION,
            # and what the row holds in its lat / lon columns are params 5 and 6, so it is read as one.
            frame = mavlink.MAV_FRAME_MISSION
        if frame in GLOBAL_FRAMES:
            x, y = _deg_e7_or_nan(lat), _deg_e7_or_nan(lon)
        else:
            x, y = lat, lon
        items.append(MissionItem(i, frame, cmd, p1, p2, p3, p4, x, y, alt, current=cur, autocontinue=ac))
    return validate_mission(items)


def load_mission_file(path: str | Path, *, first_is_home: bool = True) -> list[MissionItem]:
    """A ``.plan`` (JSON) or WPL 110 (``.waypoints``/``.txt``/``.mission``) file, by content;
    ``first_is_home``: a WPL file's row 0 is the home position, as QGroundControl and MAVProxy read
    and write it (see :func:`load_wpl`)."""
    p = Path(path)
    try:
        head = p.read_text()[:64].lstrip()
    except FileNotFoundError:
        raise MissionError(None, f"{p}: file not found") from None
    if head.startswith("{"):
        return load_plan(p)
    return load_wpl(p, first_is_home=first_is_home)


def save_wpl(items: Sequence[MissionItem], path: str | Path, *, home: object) -> None:
    """Write items as QGC WPL 110 (lat/lon in degrees), row 0 the home position as QGroundControl
    writes it (``home``: anything with ``lat_deg``, ``lon_deg``, ``alt_msl_m``, e.g. a
    :class:`mavsitl.geodesy.Home`), so the items are rows 1..n and a DO_JUMP's target counts that row
    (what :func:`load_wpl` with ``first_is_home`` reads)."""
    row0 = (0, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0, 0.0,
            f"{home.lat_deg:.8f}", f"{home.lon_deg:.8f}", home.alt_msl_m, 1)  # type: ignore[attr-defined]
    out = ["QGC WPL 110", "\t".join(str(v) for v in row0)]
    for it in items:
        glob = it.frame in GLOBAL_FRAMES
        lat = it.x * 1e-7 if glob else it.x
        lon = it.y * 1e-7 if glob else it.y
        p1 = it.param1 + 1 if it.command == mavlink.MAV_CMD_DO_JUMP else it.param1
        out.append(
            "\t".join(
                str(v)
                for v in (
                    it.seq + 1,
                    it.current,
                    it.frame,
                    it.command,
                    p1,
                    it.param2,
                    it.param3,
                    it.param4,
                    f"{lat:.8f}",
                    f"{lon:.8f}",
                    it.z,
                    it.autocontinue,
                )
            )
        )
    Path(path).write_text("\n".join(out) + "\n")
