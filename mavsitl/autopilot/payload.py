"""The payload a mission's DO_ items drive: a camera trigger, a gimbal (mount) and servo outputs.

PX4's navigator hands every DO_ item it does not execute itself to the module that owns it (as a
vehicle command: camera_trigger, gimbal/vmount, the actuator outputs) and flies on; items nobody acts
on are stored, downloaded and skipped. :class:`Payload` is those modules in one small state machine,
read by the ground-station link (CAMERA_TRIGGER, MOUNT_ORIENTATION, SERVO_OUTPUT_RAW on the AUX port).
It is pure: no I/O, no clock of its own; the autopilot passes the time and the vehicle's position and
attitude with each call.

What it acts on (params as MAVLink's MAV_CMD, PX4's camera_trigger and vmount modules read them):

==============================  ===================================================================
DO_DIGICAM_CONTROL              param5 (x) > 0: one trigger now
DO_SET_CAM_TRIGG_DIST           param1 distance m (0: off), param3 = 1: one trigger now; while on, a
                                trigger each time the vehicle is param1 from where it was set or
                                from the last distance trigger (update())
DO_SET_CAM_TRIGG_INTERVAL       param1 interval ms (> 0: a trigger every interval, update(); 0: off)
IMAGE_START_CAPTURE             param2 interval s, param3 count (1: one now; 0: until stopped)
IMAGE_STOP_CAPTURE              stops interval capture
DO_TRIGGER_CONTROL              param1 1/0: enable / disable triggering (−1: unchanged),
                                param2 1: reset the image index
DO_MOUNT_CONTROL                param1 pitch, param2 roll, param3 yaw (deg, vehicle frame), param7 (z)
                                MAV_MOUNT_MODE: RETRACT (0) / NEUTRAL (1) level the mount, anything
                                else takes the angles
DO_GIMBAL_MANAGER_PITCHYAW      param1 pitch, param2 yaw (deg; NaN: unchanged); param5 (x) flags:
                                GIMBAL_MANAGER_FLAGS_YAW_LOCK (16) makes the yaw earth-fixed
DO_GIMBAL_MANAGER_CONFIGURE     param1 sysid, param2 compid of the primary control (kept; negative:
                                unchanged)
DO_SET_SERVO                    param1 servo number, param2 PWM µs
==============================  ===================================================================

Every other item given to :meth:`Payload.execute` is skipped with a WARNING naming it, as PX4 skips
items its navigator does not act on (CONDITION_YAW, DO_SET_ROI*, ...).
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavsitl.mission import MissionItem, command_name

SEV_INFO = mavlink.MAV_SEVERITY_INFO
SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
STATUSTEXT_LEN = 50  # STATUSTEXT.text: one message, no chunking
TRIGGER_HISTORY = 256  # triggers kept for the links to catch up on (CAMERA_TRIGGER is one per trigger)
EARTH_RADIUS_M = 6371008.8  # mean radius: the trigger distance is a flat-earth few metres, not geodesy

_C = mavlink
ACTED_ON = frozenset(
    {
        _C.MAV_CMD_DO_DIGICAM_CONTROL,
        _C.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
        _C.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL,
        _C.MAV_CMD_IMAGE_START_CAPTURE,
        _C.MAV_CMD_IMAGE_STOP_CAPTURE,
        _C.MAV_CMD_DO_TRIGGER_CONTROL,
        _C.MAV_CMD_DO_MOUNT_CONTROL,
        _C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
        _C.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
        _C.MAV_CMD_DO_SET_SERVO,
    }
)


def short_name(command: int) -> str:
    """CONDITION_YAW, not MAV_CMD_CONDITION_YAW: the STATUSTEXT has 50 characters."""
    name = command_name(command)
    return name[len("MAV_CMD_") :] if name.startswith("MAV_CMD_") else name


def fit_text(*candidates: str) -> str:
    """The first candidate that fits one STATUSTEXT, else the last one cut to fit."""
    for c in candidates:
        if len(c.encode()) <= STATUSTEXT_LEN:
            return c
    return candidates[-1].encode()[:STATUSTEXT_LEN].decode("utf-8", "ignore")


def skipped_text(seq: int, command: int) -> str:
    name = short_name(command)
    return fit_text(
        f"Mission item {seq}: {name} skipped (not supported)",
        f"Mission item {seq}: {name} skipped",
        f"Item {seq}: {name} skipped",
    )


def _num(v) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


@dataclasses.dataclass(frozen=True, slots=True)
class Trigger:
    """One camera trigger: CAMERA_TRIGGER's seq (the image index, from 0 as PX4's camera_trigger) and
    time, and where the vehicle was (geotagging)."""

    seq: int
    t_us: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    q_nb_wxyz: tuple[float, float, float, float]


class Payload:
    """Camera, mount and servos as a mission's DO_ items leave them (see the module's table)."""

    def __init__(self) -> None:
        self.trigger_enabled = True
        self.image_index = 0  # the seq the next trigger gets
        self.trigger_count = 0  # triggers since start (not reset with the index)
        self.triggers: collections.deque[Trigger] = collections.deque(maxlen=TRIGGER_HISTORY)
        self.trigger_distance_m = 0.0  # 0: distance triggering off
        self._dist_ref: tuple[float, float] | None = None  # where the distance counts from (lat, lon)
        self.trigger_interval_us = 0  # 0: interval triggering off
        self._interval_left = -1  # images left in interval mode (-1: until stopped)
        self._next_interval_us = 0
        # Mount, degrees: roll and pitch in the vehicle frame, yaw in the vehicle frame unless locked
        # to the earth (yaw_earth_fixed). PX4's gimbal starts level, pointing forward.
        self.mount_mode = _C.MAV_MOUNT_MODE_MAVLINK_TARGETING
        self.mount_roll_deg = 0.0
        self.mount_pitch_deg = 0.0
        self.mount_yaw_deg = 0.0
        self.mount_yaw_earth_fixed = False
        self.mount_t_us: int | None = None  # when the mount was last commanded (None: never)
        self.gimbal_primary_control: tuple[int, int] | None = None  # (sysid, compid), None: nobody
        self.servo_pwm_us: dict[int, int] = {}

    # Camera -----------------------------------------------------------------------------------------
    @property
    def last_trigger(self) -> Trigger | None:
        return self.triggers[-1] if self.triggers else None

    def trigger(
        self, t_us: int, lat_deg: float, lon_deg: float, alt_msl_m: float, q_nb_wxyz
    ) -> Trigger | None:
        """One image now (None while triggering is disabled)."""
        if not self.trigger_enabled:
            return None
        q = tuple(float(v) for v in np.asarray(q_nb_wxyz, dtype=float).reshape(4))
        tr = Trigger(self.image_index, int(t_us), float(lat_deg), float(lon_deg), float(alt_msl_m), q)
        self.triggers.append(tr)
        self.image_index += 1
        self.trigger_count += 1
        return tr

    def triggers_after(self, seen_count: int) -> list[Trigger]:
        """The triggers after the ``seen_count``-th (a link's memory of what it sent), oldest first;
        only the last TRIGGER_HISTORY are kept."""
        n = self.trigger_count - int(seen_count)
        if n <= 0:
            return []
        return list(self.triggers)[-min(n, len(self.triggers)) :]

    def update(self, *, t_us: int, lat_deg: float, lon_deg: float, alt_msl_m: float, q_nb_wxyz) -> int:
        """Distance and interval triggering, called as the vehicle moves; returns the triggers made."""
        made = 0
        ref = self._dist_ref
        if self.trigger_distance_m > 0 and ref is not None:
            if _ground_distance_m(ref[0], ref[1], lat_deg, lon_deg) >= self.trigger_distance_m:
                # The next distance counts from here, shot or not (triggering may be disabled).
                self._dist_ref = (lat_deg, lon_deg)
                made += self.trigger(t_us, lat_deg, lon_deg, alt_msl_m, q_nb_wxyz) is not None
        if self.trigger_interval_us > 0 and self._interval_left != 0 and t_us >= self._next_interval_us:
            # One image per call at most: a late call does not burst a backlog of images.
            if self.trigger(t_us, lat_deg, lon_deg, alt_msl_m, q_nb_wxyz) is not None:
                made += 1
                if self._interval_left > 0:
                    self._interval_left -= 1
            self._next_interval_us = t_us + self.trigger_interval_us
            if self._interval_left == 0:
                self.trigger_interval_us = 0
        return made

    # Mount ------------------------------------------------------------------------------------------
    def mount_orientation_deg(self, vehicle_yaw_rad: float) -> tuple[float, float, float, float]:
        """(roll, pitch, yaw relative to the vehicle, yaw_absolute in [0, 360)) in degrees, as PX4's
        MOUNT_ORIENTATION: yaw_absolute = wrap_2pi(heading + yaw)."""
        head = math.degrees(vehicle_yaw_rad)
        if self.mount_yaw_earth_fixed:
            yaw_abs = self.mount_yaw_deg % 360.0
            yaw_rel = (yaw_abs - head + 180.0) % 360.0 - 180.0
        else:
            yaw_rel = self.mount_yaw_deg
            yaw_abs = (head + yaw_rel) % 360.0
        return self.mount_roll_deg, self.mount_pitch_deg, yaw_rel, yaw_abs

    # Items ------------------------------------------------------------------------------------------
    def execute(
        self,
        item: MissionItem,
        *,
        t_us: int,
        lat_deg: float,
        lon_deg: float,
        alt_msl_m: float,
        q_nb_wxyz,
    ) -> tuple[int, str] | None:
        """Act on one non-navigation mission item; returns the STATUSTEXT (severity, text ≤ 50
        characters) to send, or None. Items it does not act on: a WARNING that they were skipped."""
        cmd = item.command
        where = (t_us, lat_deg, lon_deg, alt_msl_m, q_nb_wxyz)
        p1, p2, p3 = _num(item.param1), _num(item.param2), _num(item.param3)
        x, z = _num(item.x), _num(item.z)
        if cmd == _C.MAV_CMD_DO_DIGICAM_CONTROL:
            if x > 0:
                tr = self.trigger(*where)
                if tr is None:
                    return SEV_WARNING, fit_text(f"Mission item {item.seq}: camera trigger disabled")
            return None
        if cmd == _C.MAV_CMD_DO_SET_CAM_TRIGG_DIST:
            self.trigger_distance_m = p1 if math.isfinite(p1) and p1 > 0 else 0.0
            # The distance counts from where the vehicle is when it is set (PX4's camera_trigger
            # starts from the position it is switched on at), with a photo there if param3 > 0
            # (camera_trigger.cpp: "Trigger once immediately if param is set", cmd.param3 > 0.0f;
            # NaN is not > 0).
            self._dist_ref = (float(lat_deg), float(lon_deg))
            if p3 > 0:
                self.trigger(*where)
            return None
        if cmd == _C.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL:
            self._start_interval(t_us, p1 * 1e-3 if math.isfinite(p1) else 0.0, 0)
            return None
        if cmd == _C.MAV_CMD_IMAGE_START_CAPTURE:
            count = int(p3) if math.isfinite(p3) and p3 >= 0 else 1
            interval_s = p2 if math.isfinite(p2) and p2 > 0 else 0.0
            if count == 1 or interval_s <= 0:
                self.trigger(*where)
                return None
            self.trigger(*where)  # the first image now, the rest at the interval
            self._start_interval(t_us, interval_s, -1 if count == 0 else count - 1)
            return None
        if cmd == _C.MAV_CMD_IMAGE_STOP_CAPTURE:
            self.trigger_interval_us = 0
            return None
        if cmd == _C.MAV_CMD_DO_TRIGGER_CONTROL:
            if p1 in (0.0, 1.0):
                self.trigger_enabled = p1 == 1.0
            if p2 == 1.0:
                self.image_index = 0
            return None
        if cmd == _C.MAV_CMD_DO_MOUNT_CONTROL:
            mode = int(z) if math.isfinite(z) else _C.MAV_MOUNT_MODE_MAVLINK_TARGETING
            self.mount_mode = mode
            self.mount_yaw_earth_fixed = False
            if mode in (_C.MAV_MOUNT_MODE_RETRACT, _C.MAV_MOUNT_MODE_NEUTRAL):
                self.mount_roll_deg = self.mount_pitch_deg = self.mount_yaw_deg = 0.0
            else:
                for attr, v in (("mount_pitch_deg", p1), ("mount_roll_deg", p2), ("mount_yaw_deg", p3)):
                    if math.isfinite(v):
                        setattr(self, attr, v)
            self.mount_t_us = int(t_us)
            return None
        if cmd == _C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            flags = int(x) if math.isfinite(x) else 0
            if math.isfinite(p1):
                self.mount_pitch_deg = p1
            if math.isfinite(p2):
                self.mount_yaw_deg = p2
                self.mount_yaw_earth_fixed = bool(flags & _C.GIMBAL_MANAGER_FLAGS_YAW_LOCK)
            self.mount_mode = _C.MAV_MOUNT_MODE_MAVLINK_TARGETING
            self.mount_t_us = int(t_us)
            return None
        if cmd == _C.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            # MAVSDK puts one before every gimbal item of a mission (taking primary control); PX4's
            # gimbal module records who controls it. Only the primary control (p1 sysid, p2 compid;
            # negative: leave, take or release, which changes nothing here) is kept.
            if math.isfinite(p1) and math.isfinite(p2) and p1 >= 0 and p2 >= 0:
                self.gimbal_primary_control = (int(p1), int(p2))
            return None
        if cmd == _C.MAV_CMD_DO_SET_SERVO:
            if math.isfinite(p1) and math.isfinite(p2):
                self.servo_pwm_us[int(p1)] = int(round(p2))
            return None
        return SEV_WARNING, skipped_text(item.seq, cmd)

    def command(
        self,
        command: int,
        params,
        *,
        t_us: int,
        lat_deg: float,
        lon_deg: float,
        alt_msl_m: float,
        q_nb_wxyz,
    ) -> bool:
        """A COMMAND_LONG / COMMAND_INT for the payload outside a mission (``params``: param1..7, a
        missing one NaN), acted on as the mission item of the same command; True: acted on (answer
        MAV_RESULT_ACCEPTED, as PX4's camera_trigger and gimbal modules), False: not a payload
        command (UNSUPPORTED)."""
        if command not in ACTED_ON:
            return False
        p = [_num(v) for v in params][:7]
        p += [math.nan] * (7 - len(p))
        item = MissionItem(0, _C.MAV_FRAME_MISSION, int(command), p[0], p[1], p[2], p[3], p[4], p[5], p[6])
        self.execute(
            item, t_us=t_us, lat_deg=lat_deg, lon_deg=lon_deg, alt_msl_m=alt_msl_m, q_nb_wxyz=q_nb_wxyz
        )
        return True

    def _start_interval(self, t_us: int, interval_s: float, count: int) -> None:
        self.trigger_interval_us = int(round(interval_s * 1e6)) if interval_s > 0 else 0
        self._interval_left = count if count != 0 else -1
        self._next_interval_us = int(t_us) + self.trigger_interval_us


def _ground_distance_m(lat1_deg: float, lon1_deg: float, lat2_deg: float, lon2_deg: float) -> float:
    """Horizontal distance (haversine on the mean sphere: 0.3 % of a few metres is well inside a
    camera's trigger spacing)."""
    la1, la2 = math.radians(lat1_deg), math.radians(lat2_deg)
    dla, dlo = la2 - la1, math.radians(lon2_deg - lon1_deg)
    h = math.sin(dla / 2) ** 2 + math.cos(la1) * math.cos(la2) * math.sin(dlo / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(h)))


def vehicle_yaw_rad(q_nb_wxyz) -> float:
    """The ZYX yaw of a quaternion [w, x, y, z] (frames.euler_from_quat's, without numpy: a stream
    builder calls it at 10 Hz per link)."""
    w, x, y, z = (float(v) for v in q_nb_wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
