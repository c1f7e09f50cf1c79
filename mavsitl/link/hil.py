"""The PX4 simulator MAVLink API (HIL): the codec both sides of the link share.

Wire protocol (MAVLink 2, dialect ``common``, an explicit ``pymavlink.dialects.v20.common.MAVLink``
object per link; no environment variables, no pymavlink globals):

    simulator → autopilot
      HIL_SENSOR (#107)            250 Hz simulated (every 4000 µs); id 0. fields_updated carries whole
                                   groups: accel 0x7 | gyro 0x38 on every message, mag 0x1C0 when a
                                   magnetometer sample is new, baro 0x1A00 (abs_pressure, pressure_alt,
                                   temperature: PX4 drops a baro sample unless all three are set) when a
                                   barometer sample is new.
      HIL_GPS (#113)               at the GPS rate (10 Hz by default).
      HIL_STATE_QUATERNION (#115)  ground truth at the interval asked for by
                                   COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (PX4 asks for 5000 µs),
                                   else a configurable default.
      HEARTBEAT (#0)               1 Hz simulated time.
    autopilot → simulator
      HIL_ACTUATOR_CONTROLS (#93)  one per HIL_SENSOR once lockstep runs; armed = mode & 128;
                                   controls[i] ∈ [0, 1] for motor output i (PX4 Motor(i+1)).
      HEARTBEAT, COMMAND_LONG (SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION; answered with COMMAND_ACK).

Frames and units of every field (SI inside mavsitl, MAVLink units only in the functions below):

    HIL_SENSOR   time_usec µs (the autopilot's clock: strictly increasing, +4000 per message)
                 x/y/zacc m/s² specific force FRD (level at rest: (0, 0, −9.80665))
                 x/y/zgyro rad/s FRD · x/y/zmag gauss FRD · abs_pressure hPa · pressure_alt m
                 temperature °C · diff_pressure hPa (0: no airspeed sensor)
    HIL_GPS      time_usec UNIX-epoch µs · lat/lon degE7 WGS-84 · alt mm MSL · eph/epv cm ·
                 vel cm/s ground speed · vn/ve/vd cm/s NED · cog cdeg 0..35999 (65535 unknown) ·
                 fix_type (3 = 3D) · satellites_visible
    HIL_STATE_QUATERNION  attitude_quaternion [w, x, y, z] FRD→NED · roll/pitch/yawspeed rad/s FRD ·
                 lat/lon degE7 · alt mm MSL · vx/vy/vz cm/s NED · ind/true_airspeed cm/s ·
                 x/y/zacc: kinematic acceleration NED ×1000, i.e. mm/s². The MAVLink XML says mG, but
                 PX4 divides by 1000 and stores m/s², and Gazebo sends a·1000; we follow PX4.
    HIL_ACTUATOR_CONTROLS time_usec µs (the step answered) · controls[16] (motors 0..1) · mode
                 (MAV_MODE_FLAG bits; 128 = armed) · flags (1 = lockstep)

Lockstep rule (jMAVSim's and Gazebo's): stream HIL_SENSOR from the moment the link opens (PX4's boot
waits for it) and free-run until the first HIL_ACTUATOR_CONTROLS; from then on, one actuator message
buys one 4 ms block of physics and the next HIL_SENSOR. See :mod:`mavsitl.link.hil_server`.

Default ports (PX4's): TCP 4560 + instance (PX4 connects to the simulator), UDP 14560 + instance
(PX4 ``simulator_mavlink -u`` binds it). See :mod:`mavsitl.link.transport` for the URI forms.

Robust framing: :class:`MavlinkStream` finds frames itself and hands each candidate to
``MAVLink.decode``. A candidate that fails (bad CRC, unknown id, truncated) is counted and the scan
resumes one byte after its start marker, so garbage never swallows the genuine frame behind it.

Fast paths (the lockstep loop's per-message cost): :class:`HilCodec` packs HIL_SENSOR, HIL_GPS,
HIL_STATE_QUATERNION and HEARTBEAT straight from the samples into bytes identical to
``codec.pack(to_mavlink_*(...))`` (``pack_hil_sensor`` ...), and ``feed_fast`` decodes
HIL_ACTUATOR_CONTROLS into an :class:`ActuatorControlsFrame` without a pymavlink message object.
Field order, formats, ids and CRC_EXTRA come from pymavlink's generated classes (:class:`WireLayout`);
whatever a fast path does not handle exactly is handed to the pymavlink path.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import struct
import time
from collections.abc import Callable, Sequence
from operator import itemgetter
from typing import Any, NamedTuple

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavsitl.sensors.samples import BaroSample, GpsSample, ImuSample, MagSample

# fields_updated groups as PX4 tests them ((fields & GROUP) == GROUP, SimulatorMavlink.hpp).
FIELDS_ACCEL = 0x0007
FIELDS_GYRO = 0x0038
FIELDS_MAG = 0x01C0
FIELDS_BARO = 0x1A00
FIELDS_IMU = FIELDS_ACCEL | FIELDS_GYRO

HIL_SENSOR_PERIOD_US = 4000
COG_UNKNOWN = 65535
ARMED_FLAG = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
LOCKSTEP_FLAG = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
N_CONTROLS = 16

MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MSG_COMMAND_LONG = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG
MSG_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
MSG_HIL_SENSOR = mavlink2.MAVLINK_MSG_ID_HIL_SENSOR
MSG_HIL_GPS = mavlink2.MAVLINK_MSG_ID_HIL_GPS
MSG_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION

_MAGIC_V2 = mavlink2.PROTOCOL_MARKER_V2
_MAGIC_V1 = mavlink2.PROTOCOL_MARKER_V1
_MAX_FRAME = 10 + 255 + 2 + 13


def new_mavlink(system_id: int, component_id: int) -> mavlink2.MAVLink:
    """A MAVLink 2 protocol object of the ``common`` dialect that packs for (system_id, component_id)."""
    mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


# ---------------------------------------------------------------------------------------------------
# Clamping helpers: MAVLink integer fields saturate instead of wrapping (struct would raise).


def _i32(x: float) -> int:
    return int(min(max(round(x), -2147483648), 2147483647))


def _i16(x: float) -> int:
    if not math.isfinite(x):
        return 0
    return int(min(max(round(x), -32768), 32767))


def _u16(x: float) -> int:
    if not math.isfinite(x):
        return 65535
    return int(min(max(round(x), 0), 65535))


# ---------------------------------------------------------------------------------------------------
# HIL_SENSOR


@dataclasses.dataclass(frozen=True, slots=True)
class HilSensorData:
    """A decoded HIL_SENSOR: the IMU sample always, mag and baro only when their whole group is flagged."""

    time_usec: int
    imu: ImuSample
    mag: MagSample | None
    baro: BaroSample | None
    sensor_id: int
    fields_updated: int


def to_mavlink_hil_sensor(
    time_usec: int,
    imu: ImuSample,
    mag: MagSample | None = None,
    baro: BaroSample | None = None,
    sensor_id: int = 0,
) -> mavlink2.MAVLink_hil_sensor_message:
    """HIL_SENSOR from an ImuSample and, when new this step, a MagSample and a BaroSample."""
    a = imu.accel_frd_m_s2
    w = imu.gyro_frd_rad_s
    fields = FIELDS_IMU
    if mag is not None:
        b_gauss = mag.field_frd_gauss
        xmag, ymag, zmag = float(b_gauss[0]), float(b_gauss[1]), float(b_gauss[2])
        fields |= FIELDS_MAG
    else:
        xmag = ymag = zmag = 0.0
    if baro is not None:
        abs_pressure_hPa = float(baro.pressure_hPa)
        pressure_alt_m = float(baro.pressure_alt_m)
        temperature_degC = float(baro.temperature_degC)
        fields |= FIELDS_BARO
    else:
        abs_pressure_hPa = pressure_alt_m = temperature_degC = 0.0
    return mavlink2.MAVLink_hil_sensor_message(
        int(time_usec),
        float(a[0]),
        float(a[1]),
        float(a[2]),
        float(w[0]),
        float(w[1]),
        float(w[2]),
        xmag,
        ymag,
        zmag,
        abs_pressure_hPa,
        0.0,
        pressure_alt_m,
        temperature_degC,
        fields,
        sensor_id,
    )


def from_mavlink_hil_sensor(msg: mavlink2.MAVLink_hil_sensor_message) -> HilSensorData:
    """The SI samples carried by a HIL_SENSOR, each stamped with its ``time_usec``."""
    t = int(msg.time_usec)
    f = int(msg.fields_updated)
    imu = ImuSample(
        t_us=t,
        accel_frd_m_s2=np.array([msg.xacc, msg.yacc, msg.zacc]),
        gyro_frd_rad_s=np.array([msg.xgyro, msg.ygyro, msg.zgyro]),
    )
    mag = None
    if f & FIELDS_MAG == FIELDS_MAG:
        mag = MagSample(t_us=t, field_frd_gauss=np.array([msg.xmag, msg.ymag, msg.zmag]))
    baro = None
    if f & FIELDS_BARO == FIELDS_BARO:
        baro = BaroSample(
            t_us=t,
            pressure_hPa=float(msg.abs_pressure),
            temperature_degC=float(msg.temperature),
            pressure_alt_m=float(msg.pressure_alt),
        )
    return HilSensorData(t, imu, mag, baro, int(getattr(msg, "id", 0)), f)


# ---------------------------------------------------------------------------------------------------
# HIL_GPS


def to_mavlink_hil_gps(
    time_unix_usec: int, gps: GpsSample, gps_id: int = 0
) -> mavlink2.MAVLink_hil_gps_message:
    """HIL_GPS from a GpsSample; ``time_unix_usec`` is the sample's UTC time in UNIX-epoch µs."""
    v = gps.vel_ned_m_s
    course = gps.course_deg
    cog = (
        COG_UNKNOWN
        if course is None or not math.isfinite(course)
        else int(round(course % 360.0 * 100.0)) % 36000
    )
    return mavlink2.MAVLink_hil_gps_message(
        int(time_unix_usec),
        int(gps.fix_type),
        _i32(gps.lat_deg * 1e7),
        _i32(gps.lon_deg * 1e7),
        _i32(gps.alt_msl_m * 1e3),
        _u16(gps.eph_m * 100.0),
        _u16(gps.epv_m * 100.0),
        _u16(gps.ground_speed_m_s * 100.0),
        _i16(v[0] * 100.0),
        _i16(v[1] * 100.0),
        _i16(v[2] * 100.0),
        cog,
        int(gps.satellites_visible),
        gps_id,
        0,
    )


def from_mavlink_hil_gps(msg: mavlink2.MAVLink_hil_gps_message, t_us: int | None = None) -> GpsSample:
    """A GpsSample in SI units. ``t_us`` stamps it on the receiver's clock (HIL_GPS carries UTC);
    default: the message's UNIX time."""
    course_deg = float("nan") if msg.cog == COG_UNKNOWN else msg.cog / 100.0
    return GpsSample(
        t_us=int(msg.time_usec if t_us is None else t_us),
        lat_deg=msg.lat * 1e-7,
        lon_deg=msg.lon * 1e-7,
        alt_msl_m=msg.alt * 1e-3,
        vel_ned_m_s=np.array([msg.vn, msg.ve, msg.vd]) * 0.01,
        ground_speed_m_s=msg.vel * 0.01,
        course_deg=course_deg,
        eph_m=msg.eph * 0.01,
        epv_m=msg.epv * 0.01,
        fix_type=int(msg.fix_type),
        satellites_visible=int(msg.satellites_visible),
    )


# ---------------------------------------------------------------------------------------------------
# HIL_STATE_QUATERNION (ground truth)


@dataclasses.dataclass(frozen=True, slots=True)
class TruthSample:
    """Ground truth as HIL_STATE_QUATERNION carries it, in SI units."""

    t_us: int
    q_nb_wxyz: np.ndarray
    w_frd_rad_s: np.ndarray
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    v_ned_m_s: np.ndarray
    a_ned_m_s2: np.ndarray
    airspeed_m_s: float


def to_mavlink_hil_state_quaternion(truth: TruthSample) -> mavlink2.MAVLink_hil_state_quaternion_message:
    q = truth.q_nb_wxyz
    w = truth.w_frd_rad_s
    v = truth.v_ned_m_s
    a = truth.a_ned_m_s2
    airspeed_cm_s = _u16(truth.airspeed_m_s * 100.0)
    return mavlink2.MAVLink_hil_state_quaternion_message(
        int(truth.t_us),
        [float(q[0]), float(q[1]), float(q[2]), float(q[3])],
        float(w[0]),
        float(w[1]),
        float(w[2]),
        _i32(truth.lat_deg * 1e7),
        _i32(truth.lon_deg * 1e7),
        _i32(truth.alt_msl_m * 1e3),
        _i16(v[0] * 100.0),
        _i16(v[1] * 100.0),
        _i16(v[2] * 100.0),
        airspeed_cm_s,
        airspeed_cm_s,
        _i16(a[0] * 1e3),
        _i16(a[1] * 1e3),
        _i16(a[2] * 1e3),
    )


def from_mavlink_hil_state_quaternion(msg: mavlink2.MAVLink_hil_state_quaternion_message) -> TruthSample:
    return TruthSample(
        t_us=int(msg.time_usec),
        q_nb_wxyz=np.array(msg.attitude_quaternion, dtype=float),
        w_frd_rad_s=np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed]),
        lat_deg=msg.lat * 1e-7,
        lon_deg=msg.lon * 1e-7,
        alt_msl_m=msg.alt * 1e-3,
        v_ned_m_s=np.array([msg.vx, msg.vy, msg.vz]) * 0.01,
        a_ned_m_s2=np.array([msg.xacc, msg.yacc, msg.zacc]) * 1e-3,
        airspeed_m_s=msg.true_airspeed * 0.01,
    )


def truth_from_vehicle(vehicle: Any, home: Any, ned_to_geodetic) -> TruthSample:
    """Ground truth of a :class:`~mavsitl.physics.model.Vehicle` at ``home`` (a geodesy.Home)."""
    lat_deg, lon_deg, alt_m = ned_to_geodetic(vehicle.p_ned_m, home)
    v = vehicle.v_ned_m_s.copy()
    return TruthSample(
        t_us=int(vehicle.t_us),
        q_nb_wxyz=vehicle.q_nb_wxyz.copy(),
        w_frd_rad_s=vehicle.w_frd_rad_s.copy(),
        lat_deg=float(lat_deg),
        lon_deg=float(lon_deg),
        alt_msl_m=float(alt_m),
        v_ned_m_s=v,
        a_ned_m_s2=vehicle.a_ned_m_s2.copy(),
        airspeed_m_s=float(np.linalg.norm(v)),
    )


# ---------------------------------------------------------------------------------------------------
# HIL_ACTUATOR_CONTROLS


@dataclasses.dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """A decoded HIL_ACTUATOR_CONTROLS: ``controls`` as sent (16 values, unclamped)."""

    time_usec: int
    controls: np.ndarray
    armed: bool
    lockstep: bool
    mode: int


def to_mavlink_hil_actuator_controls(
    time_usec: int,
    controls: Sequence[float],
    armed: bool,
    lockstep: bool = True,
    mode: int | None = None,
) -> mavlink2.MAVLink_hil_actuator_controls_message:
    """HIL_ACTUATOR_CONTROLS as PX4 sends it: motors 0..1 in PX4 output order, padded to 16."""
    c = [float(x) for x in controls[:N_CONTROLS]]
    c += [0.0] * (N_CONTROLS - len(c))
    if mode is None:
        mode = ARMED_FLAG if armed else 0
    elif armed:
        mode |= ARMED_FLAG
    return mavlink2.MAVLink_hil_actuator_controls_message(
        int(time_usec), c, int(mode), LOCKSTEP_FLAG if lockstep else 0
    )


def from_mavlink_hil_actuator_controls(
    msg: mavlink2.MAVLink_hil_actuator_controls_message,
) -> ActuatorCommand:
    return ActuatorCommand(
        int(msg.time_usec),
        np.array(msg.controls, dtype=float),
        bool(msg.mode & ARMED_FLAG),
        bool(msg.flags & LOCKSTEP_FLAG),
        int(msg.mode),
    )


@dataclasses.dataclass(slots=True)
class ControlCounters:
    non_finite: int = 0
    clamped: int = 0


def sanitize_motor_controls(
    controls: Sequence[float], n_motors: int, out: np.ndarray, counters: ControlCounters
) -> np.ndarray:
    """Copy the first ``n_motors`` controls into ``out``: NaN/±inf → 0 (that motor stops), outside
    [0, 1] → clamped, each case counted once per value."""
    for i in range(n_motors):
        u = controls[i]
        if u != u or u in (math.inf, -math.inf):
            counters.non_finite += 1
            u = 0.0
        elif u < 0.0:
            counters.clamped += 1
            u = 0.0
        elif u > 1.0:
            counters.clamped += 1
            u = 1.0
        out[i] = u
    return out


# ---------------------------------------------------------------------------------------------------
# Hostile input: one log line per kind, not one per datagram


class BadInputLog:
    """Reports refused or unhandleable input from a peer: the first of each kind at once, then at most
    one line per kind every ``interval_s`` wall seconds, with the count of those not shown.

    A peer that repeats a bad request (or a fuzzer) must not be able to fill stderr, nor hide the
    simulator's own messages; one line per kind still says what was wrong. ``kind`` is a short key
    (e.g. ``"GET_MESSAGE_INTERVAL: message id"``), ``text`` the line. With ``exc_info`` the traceback
    goes to the DEBUG level only.
    """

    MAX_KINDS = 1024  # kinds come from a peer too: the table is bounded

    def __init__(
        self, logger: logging.Logger, interval_s: float = 10.0, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.total = 0  # every note, shown or not

    def note(self, kind: str, text: str, *, exc_info: Any = None) -> bool:
        """Log ``text`` unless a line of this kind was logged within ``interval_s``; True if logged."""
        self.total += 1
        now = self._clock()
        last = self._last.get(kind)
        if last is None and len(self._last) >= self.MAX_KINDS:
            # A full table takes no new kinds (clearing it would lift every limit at once): they share
            # one, rate-limited like any other.
            kind = "(other kinds)"
            last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return False
        n = self._suppressed.pop(kind, 0)
        self._last[kind] = now
        more = f" ({n} more like it in the last {self.interval_s:g} s not shown)" if n else ""
        self.logger.warning("%s%s", text, more)
        if exc_info is not None:
            self.logger.debug("traceback of: %s", text, exc_info=exc_info)
        return True


# ---------------------------------------------------------------------------------------------------
# Other messages


def to_mavlink_heartbeat(mav_type: int = mavlink2.MAV_TYPE_QUADROTOR) -> mavlink2.MAVLink_heartbeat_message:
    """The simulator's heartbeat: no autopilot of its own (MAV_AUTOPILOT_INVALID), active."""
    return mavlink2.MAVLink_heartbeat_message(
        mav_type, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3
    )


def mav_type_for_rotors(n_rotors: int) -> int:
    return {
        4: mavlink2.MAV_TYPE_QUADROTOR,
        6: mavlink2.MAV_TYPE_HEXAROTOR,
        8: mavlink2.MAV_TYPE_OCTOROTOR,
    }.get(n_rotors, mavlink2.MAV_TYPE_GENERIC)


def to_mavlink_set_message_interval(
    msg_id: int, interval_us: float, target_system: int = 0, target_component: int = 0
) -> mavlink2.MAVLink_command_long_message:
    """What PX4 sends to ask for HIL_STATE_QUATERNION: COMMAND_LONG SET_MESSAGE_INTERVAL(id, µs)."""
    return mavlink2.MAVLink_command_long_message(
        target_system,
        target_component,
        mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
        0,
        float(msg_id),
        float(interval_us),
        0,
        0,
        0,
        0,
        0,
    )


def to_mavlink_command_ack(command: int, result: int) -> mavlink2.MAVLink_command_ack_message:
    return mavlink2.MAVLink_command_ack_message(command, result)


# ---------------------------------------------------------------------------------------------------
# Wire layouts and the CRC, for the fast paths


@functools.cache
def _mcrf4xx_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


def crc16_mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX (MAVLink's "X.25" checksum) with a 256-entry table, continuing from ``crc``.
    Only used when pymavlink's own fast CRC (the ``fastcrc`` package, a pymavlink dependency) is
    missing: ~18 µs for a 75-byte frame against ~0.3 µs for fastcrc and ~50 µs for pymavlink's loop."""
    table = _mcrf4xx_table()
    for b in data:
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


def mcrf4xx_function() -> Callable[..., int]:
    """``f(data, crc=0xFFFF) -> int``: pymavlink's CRC when it has the fast one, else the table."""
    fast = getattr(mavlink2, "mcrf4xx", None)
    return fast if fast is not None else crc16_mcrf4xx


@dataclasses.dataclass(frozen=True, slots=True)
class WireLayout:
    """One message's payload as pymavlink lays it out (fields largest type first, extensions last),
    read from its generated class: nothing here is typed by hand.

    ``struct`` packs the payload's values in wire order; ``index[name]`` is where a field's value
    sits among them (an int, or a slice for an array); ``to_wire`` reorders values given in the XML
    order of ``fieldnames`` (arrays flattened) into wire order, or is None when the orders agree."""

    msgid: int
    crc_extra: int
    struct: struct.Struct
    index: dict[str, int | slice]
    to_wire: Callable[[Sequence[Any]], tuple[Any, ...]] | None

    @classmethod
    def of(cls, msg_cls: type) -> WireLayout:
        st = struct.Struct(msg_cls.unpacker.format)
        index: dict[str, int | slice] = {}
        k = 0
        for name, n in zip(msg_cls.ordered_fieldnames, msg_cls.lengths, strict=True):
            index[name] = slice(k, k + n) if n > 1 else k
            k += n
        if k != len(st.unpack(bytes(st.size))):
            raise ValueError(f"{msg_cls.msgname}: pymavlink's lengths do not match {st.format!r}")
        xml_to_wire: list[int] = []
        for name in msg_cls.fieldnames:
            ix = index[name]
            xml_to_wire.extend(range(ix.start, ix.stop) if isinstance(ix, slice) else (ix,))
        wire_from_xml = [0] * k
        for xml_pos, wire_pos in enumerate(xml_to_wire):
            wire_from_xml[wire_pos] = xml_pos
        to_wire = None if wire_from_xml == list(range(k)) else itemgetter(*wire_from_xml)
        return cls(int(msg_cls.id), int(msg_cls.crc_extra), st, index, to_wire)

    def frame_headers(self, system_id: int, component_id: int) -> tuple[bytes, ...]:
        """For each sequence number 0..255, the MAVLink 2 header bytes after STX and length:
        incompat_flags 0, compat_flags 0, seq, sysid, compid, 24-bit msgid (little-endian)."""
        m = self.msgid
        tail = bytes((system_id, component_id, m & 0xFF, (m >> 8) & 0xFF, m >> 16))
        return tuple(bytes((0, 0, seq)) + tail for seq in range(256))


class ActuatorControlsFrame(NamedTuple):
    """A HIL_ACTUATOR_CONTROLS as :meth:`MavlinkStream.feed_fast` returns it: the values pymavlink's
    parser gives (``controls`` a tuple of 16 floats, each a float32 widened exactly) and the header's
    source and sequence. Duck-types the parts of a pymavlink message the HIL code reads
    (``get_msgId()``, ``get_type()``, ``get_srcSystem()``, ...);
    :func:`from_mavlink_hil_actuator_controls` accepts it."""

    time_usec: int
    controls: tuple[float, ...]
    mode: int
    flags: int
    srcSystem: int
    srcComponent: int
    seq: int

    msgid = MSG_HIL_ACTUATOR_CONTROLS

    def get_type(self) -> str:
        return "HIL_ACTUATOR_CONTROLS"

    def get_msgId(self) -> int:
        return MSG_HIL_ACTUATOR_CONTROLS

    def get_srcSystem(self) -> int:
        return self.srcSystem

    def get_srcComponent(self) -> int:
        return self.srcComponent

    def get_seq(self) -> int:
        return self.seq


_new_tuple = tuple.__new__
_LEN_BYTE = tuple(bytes((n,)) for n in range(256))
_CRC_BYTES = struct.Struct("<H").pack
_F64 = np.dtype(np.float64)
# Unbound, to skip a bound method per call. float.__round__ is round() for a float (numpy's float64
# is one); anything else (numpy's float32, say) raises TypeError, and the message takes the slow path.
_tolist = np.ndarray.tolist
_fround = float.__round__


# ---------------------------------------------------------------------------------------------------
# Framing


@dataclasses.dataclass(slots=True)
class StreamCounters:
    frames: int = 0
    bad_crc: int = 0
    unknown: int = 0
    truncated: int = 0
    garbage_bytes: int = 0

    @property
    def errors(self) -> int:
        return self.bad_crc + self.unknown + self.truncated


class MavlinkStream:
    """Byte stream (TCP) or datagrams (UDP) → decoded messages, skipping and counting what is not."""

    def __init__(self, mav: mavlink2.MAVLink) -> None:
        self.mav = mav
        self.counters = StreamCounters()
        self._buf = b""
        # feed_fast's HIL_ACTUATOR_CONTROLS: pymavlink's layout; a truncated payload is zero-padded.
        lay = WireLayout.of(mavlink2.MAVLink_hil_actuator_controls_message)
        self._act_layout = lay
        self._act_extra = bytes((lay.crc_extra,))
        self._act_size = lay.struct.size
        self._act_unpack = lay.struct.unpack
        self._act_unpack_from = lay.struct.unpack_from
        self._act_pad = tuple(bytes(lay.struct.size - n) for n in range(lay.struct.size))
        ix = lay.index
        ctl = ix["controls"]
        self._act_fields = (ix["time_usec"], ctl.start, ctl.stop, ix["mode"], ix["flags"])
        # A whole MAVLink 2 frame of it in one struct: pymavlink's header format, the payload, the CRC.
        # Its fields: magic, len, incompat, compat, seq, sysid, compid, msgid low 16 bits, high 8 bits.
        hdr, csum = mav.mav20_unpacker, mav.mav_csum_unpacker
        if len(hdr.unpack(bytes(hdr.size))) != 9:
            raise ValueError(f"unexpected MAVLink 2 header format {hdr.format!r}")
        frame = struct.Struct(hdr.format + lay.struct.format.lstrip("<") + csum.format.lstrip("<"))
        self._act_frame_unpack = frame.unpack
        self._act_frame_size = frame.size
        self._act_frame_fields = tuple(k + 9 for k in self._act_fields)
        self._act_id_lo, self._act_id_hi = lay.msgid & 0xFFFF, lay.msgid >> 16
        self._crc = mcrf4xx_function()

    def reset(self) -> None:
        self._buf = b""

    def feed(self, data: bytes, *, datagram: bool = False) -> list[Any]:
        """Decode every complete frame in the buffered bytes plus ``data``. With ``datagram=True``
        the datagram is self-contained: an incomplete frame at its end is counted as truncated."""
        return self._feed(data, datagram, False)

    def feed_fast(self, data: bytes, *, datagram: bool = False) -> list[Any]:
        """:meth:`feed`, with each HIL_ACTUATOR_CONTROLS (MAVLink 1 or unsigned MAVLink 2, its payload
        zero-truncated or not) CRC-checked and unpacked here into an :class:`ActuatorControlsFrame`
        instead of a pymavlink message. Every other frame goes to ``MAVLink.decode`` as in ``feed``;
        the counters and the framing (garbage, split frames, datagrams) are the same. Signed frames,
        a link with a signing key, or pymavlink's MAVLINK_IGNORE_CRC take the pymavlink path."""
        # Lockstep's case first: one read is exactly one unsigned MAVLink 2 HIL_ACTUATOR_CONTROLS,
        # its payload whole (PX4's always is: mode has MAV_MODE_FLAG_CUSTOM_MODE_ENABLED): one unpack
        # of the whole frame, header and CRC included.
        if len(data) == self._act_frame_size and not self._buf:
            f = self._act_frame_unpack(data)
            if (
                f[0] == b"\xfd"
                and f[2] == 0
                and f[7] == self._act_id_lo
                and f[8] == self._act_id_hi
                and f[1] == self._act_size
                and self.mav.signing.secret_key is None
                and not mavlink2.MAVLINK_IGNORE_CRC
                and self._crc(data[1:-2] + self._act_extra) == f[-1]
            ):
                self.counters.frames += 1
                i_time, i_c0, i_c1, i_mode, i_flags = self._act_frame_fields
                fields = (f[i_time], f[i_c0:i_c1], f[i_mode], f[i_flags], f[5], f[6], f[4])
                return [_new_tuple(ActuatorControlsFrame, fields)]
        return self._feed(data, datagram, True)

    def _feed(self, data: bytes, datagram: bool, fast: bool) -> list[Any]:
        buf = self._buf + data if self._buf else data
        if fast and (self.mav.signing.secret_key is not None or mavlink2.MAVLINK_IGNORE_CRC):
            fast = False
        if fast:
            crc = self._crc
            act_id = self._act_layout.msgid
            act_lo, act_mid, act_hi = act_id & 0xFF, (act_id >> 8) & 0xFF, act_id >> 16
            act_extra = self._act_extra
            act_pad = self._act_pad
            act_unpack = self._act_unpack
            act_unpack_from = self._act_unpack_from
            act_size = self._act_size
            i_time, i_c0, i_c1, i_mode, i_flags = self._act_fields
        out: list[Any] = []
        n = len(buf)
        i = 0
        decode = self.mav.decode
        c = self.counters
        while i < n:
            b0 = buf[i]
            if b0 != _MAGIC_V2 and b0 != _MAGIC_V1:
                j2 = buf.find(b"\xfd", i)
                j1 = buf.find(b"\xfe", i)
                j = j2 if j1 < 0 else (j1 if j2 < 0 else min(j1, j2))
                if j < 0:
                    c.garbage_bytes += n - i
                    i = n
                    break
                c.garbage_bytes += j - i
                i = j
                b0 = buf[i]
            if n - i < 3:
                if datagram:
                    c.truncated += 1
                    c.garbage_bytes += n - i
                    i = n
                break
            if b0 == _MAGIC_V2:
                incompat = buf[i + 2]
                if incompat & ~mavlink2.MAVLINK_IFLAG_SIGNED:
                    c.bad_crc += 1
                    i += 1
                    continue
                total = 12 + buf[i + 1] + (13 if incompat & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
            else:
                total = 8 + buf[i + 1]
            if n - i < total:
                if datagram:
                    c.truncated += 1
                    i += 1
                    continue
                k = self._complete_frame_after(buf, i + 1, n)
                if k < 0:
                    break
                # A valid frame starts inside the incomplete one: the incomplete one was cut off.
                c.truncated += 1
                c.garbage_bytes += k - i
                i = k
                continue
            if fast:
                # hl: the header length of a HIL_ACTUATOR_CONTROLS this path decodes, else 0.
                if b0 == _MAGIC_V2:
                    is_act = incompat == 0 and buf[i + 7] == act_lo and buf[i + 8] == act_mid
                    hl = 10 if is_act and buf[i + 9] == act_hi else 0
                else:
                    hl = 6 if buf[i + 5] == act_lo and act_mid == 0 and act_hi == 0 else 0
                if hl:
                    end = i + total
                    if crc(buf[i + 1 : end - 2] + act_extra) != buf[end - 2] | buf[end - 1] << 8:
                        c.bad_crc += 1
                        i += 1
                        continue
                    plen = buf[i + 1]
                    p0 = i + hl
                    if plen >= act_size:
                        t = act_unpack_from(buf, p0)
                    else:
                        t = act_unpack(buf[p0 : p0 + plen] + act_pad[plen])
                    h = i + 4 if hl == 10 else i + 2  # seq, then sysid and compid
                    c.frames += 1
                    out.append(
                        _new_tuple(
                            ActuatorControlsFrame,
                            (t[i_time], t[i_c0:i_c1], t[i_mode], t[i_flags], buf[h + 1], buf[h + 2], buf[h]),
                        )
                    )
                    i = end
                    continue
            try:
                m = decode(bytearray(buf[i : i + total]))
            except mavlink2.MAVError:
                c.bad_crc += 1
                i += 1
                continue
            if isinstance(m, mavlink2.MAVLink_unknown):
                # An unknown id cannot be CRC-checked; rescan inside it rather than trust its length.
                c.unknown += 1
                i += 1
                continue
            c.frames += 1
            out.append(m)
            i += total
        if datagram or i >= n:
            self._buf = b""
        else:
            rest = buf[i:]
            if len(rest) > 4 * _MAX_FRAME:
                # Cannot be a frame prefix waiting for its tail: drop the oldest bytes.
                c.garbage_bytes += len(rest) - _MAX_FRAME
                rest = rest[-_MAX_FRAME:]
            self._buf = bytes(rest)
        return out

    def _complete_frame_after(self, buf: bytes, start: int, n: int) -> int:
        """Offset of the first complete, decodable frame at or after ``start``, or −1."""
        i = start
        while True:
            j2 = buf.find(b"\xfd", i)
            j1 = buf.find(b"\xfe", i)
            j = j2 if j1 < 0 else (j1 if j2 < 0 else min(j1, j2))
            if j < 0 or n - j < 3:
                return -1
            if buf[j] == _MAGIC_V2:
                total = 12 + buf[j + 1] + (13 if buf[j + 2] & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
            else:
                total = 8 + buf[j + 1]
            if n - j >= total:
                try:
                    m = self.mav.decode(bytearray(buf[j : j + total]))
                except mavlink2.MAVError:
                    m = None
                if m is not None and not isinstance(m, mavlink2.MAVLink_unknown):
                    return j
            i = j + 1


class HilCodec:
    """One link's MAVLink object (explicit dialect, our system/component id) and its input framer.

    Output: ``pack(msg)`` for any message, and for the four the simulator streams, ``pack_hil_sensor``,
    ``pack_hil_gps``, ``pack_hil_state_quaternion`` and ``pack_heartbeat``, which take what the
    matching ``to_mavlink_*`` takes and return the very bytes ``pack(to_mavlink_*(...))`` returns
    (same conversions, saturation and rounding, zero-truncated MAVLink 2 payload, CRC), several times
    faster. All of them use and advance the one sequence number ``mav.seq``, as pymavlink's
    ``MAVLink.send`` does. Inputs the fast code does not take as they are (an array that is not
    float64 where the slow path computes in the array's type, a value out of a field's range, NaN in
    an integer field, outgoing signing) are handed to ``pack(to_mavlink_*(...))`` itself, so the bytes
    (or the exception) are pymavlink's; ``fast_fallbacks`` counts those. The system and component ids
    are the ones given here (``mav.srcSystem``/``srcComponent`` are read once).

    Input: ``feed`` (pymavlink messages) and ``feed_fast`` (HIL_ACTUATOR_CONTROLS as
    :class:`ActuatorControlsFrame`, everything else as ``feed``), one framer and one set of counters.
    """

    def __init__(self, system_id: int = 1, component_id: int = mavlink2.MAV_COMP_ID_AUTOPILOT1) -> None:
        self.mav = new_mavlink(system_id, component_id)
        self.stream = MavlinkStream(self.mav)
        self.fast_fallbacks = 0
        self._crc = mcrf4xx_function()
        sysid, compid = self.mav.srcSystem, self.mav.srcComponent
        self._sensor = WireLayout.of(mavlink2.MAVLink_hil_sensor_message)
        self._gps = WireLayout.of(mavlink2.MAVLink_hil_gps_message)
        self._truth = WireLayout.of(mavlink2.MAVLink_hil_state_quaternion_message)
        self._hb = WireLayout.of(mavlink2.MAVLink_heartbeat_message)
        self._hdr_sensor = self._sensor.frame_headers(sysid, compid)
        self._hdr_gps = self._gps.frame_headers(sysid, compid)
        self._hdr_truth = self._truth.frame_headers(sysid, compid)
        self._hdr_hb = self._hb.frame_headers(sysid, compid)
        self._extra_sensor = bytes((self._sensor.crc_extra,))
        self._extra_gps = bytes((self._gps.crc_extra,))
        self._extra_truth = bytes((self._truth.crc_extra,))
        self._extra_hb = bytes((self._hb.crc_extra,))
        self._hb_payloads: dict[int, bytes] = {}
        # pymavlink's own XML order (its constructors' order) → wire order, as the layouts found it.
        self._sensor_payload = self._payload_packer(self._sensor)
        self._gps_payload = self._payload_packer(self._gps)
        self._truth_payload = self._payload_packer(self._truth)
        self._hb_payload = self._payload_packer(self._hb)

    @staticmethod
    def _payload_packer(layout: WireLayout) -> Callable[..., bytes]:
        pack = layout.struct.pack
        to_wire = layout.to_wire
        if to_wire is None:
            return pack
        return lambda *xml_values: pack(*to_wire(xml_values))

    def _frame(self, headers: tuple[bytes, ...], extra: bytes, payload: bytes) -> bytes:
        """A MAVLink 2 frame of ``payload`` (full length, wire order) as pymavlink's ``_pack`` makes
        it: trailing zeros cut (one byte kept), the current sequence number, CRC with CRC_EXTRA."""
        body = payload.rstrip(b"\0") or payload[:1]
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) % 256
        body = _LEN_BYTE[len(body)] + headers[seq] + body
        return b"\xfd" + body + _CRC_BYTES(self._crc(body + extra))

    def _fallback(self, msg: Any) -> bytes:
        self.fast_fallbacks += 1
        return self.pack(msg)

    def pack_hil_sensor(
        self,
        time_usec: int,
        imu: ImuSample,
        mag: MagSample | None = None,
        baro: BaroSample | None = None,
        sensor_id: int = 0,
    ) -> bytes:
        """``pack(to_mavlink_hil_sensor(time_usec, imu, mag, baro, sensor_id))``, fast."""
        if self.mav.signing.sign_outgoing:
            return self._fallback(to_mavlink_hil_sensor(time_usec, imu, mag, baro, sensor_id))
        try:
            # tolist() gives the values float(a[i]) gives, for any numeric dtype.
            ax, ay, az = _tolist(imu.accel_frd_m_s2)
            gx, gy, gz = _tolist(imu.gyro_frd_rad_s)
            fields = FIELDS_IMU
            if mag is not None:
                mx, my, mz = _tolist(mag.field_frd_gauss)
                fields |= FIELDS_MAG
            else:
                mx = my = mz = 0.0
            if baro is not None:
                p_hPa = float(baro.pressure_hPa)
                alt_m = float(baro.pressure_alt_m)
                t_degC = float(baro.temperature_degC)
                fields |= FIELDS_BARO
            else:
                p_hPa = alt_m = t_degC = 0.0
            payload = self._sensor_payload(
                int(time_usec), ax, ay, az, gx, gy, gz, mx, my, mz, p_hPa, 0.0, alt_m, t_degC, fields,
                sensor_id,
            )  # fmt: skip
        except Exception:
            return self._fallback(to_mavlink_hil_sensor(time_usec, imu, mag, baro, sensor_id))
        return self._frame(self._hdr_sensor, self._extra_sensor, payload)

    def pack_hil_gps(self, time_unix_usec: int, gps: GpsSample, gps_id: int = 0) -> bytes:
        """``pack(to_mavlink_hil_gps(time_unix_usec, gps, gps_id))``, fast.

        The integer fields are ``round(x)`` here and the struct's range check stands for the
        saturation of ``_i32``/``_i16``/``_u16``: a value they would clamp (or NaN/inf) raises, and the
        message takes the pymavlink path, which clamps."""
        if self.mav.signing.sign_outgoing:
            return self._fallback(to_mavlink_hil_gps(time_unix_usec, gps, gps_id))
        try:
            v = gps.vel_ned_m_s
            if v.dtype is not _F64:
                raise TypeError("not float64")  # the slow path multiplies in the array's own type
            vn, ve, vd = _tolist(v)
            course = gps.course_deg
            cog = (
                COG_UNKNOWN
                if course is None or not math.isfinite(course)
                else int(round(course % 360.0 * 100.0)) % 36000
            )
            payload = self._gps_payload(
                int(time_unix_usec),
                int(gps.fix_type),
                _fround(gps.lat_deg * 1e7),
                _fround(gps.lon_deg * 1e7),
                _fround(gps.alt_msl_m * 1e3),
                _fround(gps.eph_m * 100.0),
                _fround(gps.epv_m * 100.0),
                _fround(gps.ground_speed_m_s * 100.0),
                _fround(vn * 100.0),
                _fround(ve * 100.0),
                _fround(vd * 100.0),
                cog,
                int(gps.satellites_visible),
                gps_id,
                0,
            )
        except Exception:
            return self._fallback(to_mavlink_hil_gps(time_unix_usec, gps, gps_id))
        return self._frame(self._hdr_gps, self._extra_gps, payload)

    def pack_hil_state_quaternion(self, truth: TruthSample) -> bytes:
        """``pack(to_mavlink_hil_state_quaternion(truth))``, fast (integer fields as in
        :meth:`pack_hil_gps`: in range, or the pymavlink path)."""
        if self.mav.signing.sign_outgoing:
            return self._fallback(to_mavlink_hil_state_quaternion(truth))
        try:
            v = truth.v_ned_m_s
            a = truth.a_ned_m_s2
            if v.dtype is not _F64 or a.dtype is not _F64:
                raise TypeError("not float64")
            q0, q1, q2, q3 = _tolist(truth.q_nb_wxyz)
            wx, wy, wz = _tolist(truth.w_frd_rad_s)
            vx, vy, vz = _tolist(v)
            ax, ay, az = _tolist(a)
            airspeed_cm_s = _fround(truth.airspeed_m_s * 100.0)
            payload = self._truth_payload(
                int(truth.t_us),
                q0,
                q1,
                q2,
                q3,
                wx,
                wy,
                wz,
                _fround(truth.lat_deg * 1e7),
                _fround(truth.lon_deg * 1e7),
                _fround(truth.alt_msl_m * 1e3),
                _fround(vx * 100.0),
                _fround(vy * 100.0),
                _fround(vz * 100.0),
                airspeed_cm_s,
                airspeed_cm_s,
                _fround(ax * 1e3),
                _fround(ay * 1e3),
                _fround(az * 1e3),
            )
        except Exception:
            return self._fallback(to_mavlink_hil_state_quaternion(truth))
        return self._frame(self._hdr_truth, self._extra_truth, payload)

    def pack_heartbeat(
        self, heartbeat: int | mavlink2.MAVLink_heartbeat_message = mavlink2.MAV_TYPE_QUADROTOR
    ) -> bytes:
        """A HEARTBEAT: given a MAV_TYPE, ``pack(to_mavlink_heartbeat(heartbeat))`` (its payload is
        kept per type); given a heartbeat message, ``pack(heartbeat)``."""
        if self.mav.signing.sign_outgoing:
            if isinstance(heartbeat, mavlink2.MAVLink_heartbeat_message):
                return self._fallback(heartbeat)
            return self._fallback(to_mavlink_heartbeat(heartbeat))
        if isinstance(heartbeat, mavlink2.MAVLink_heartbeat_message):
            try:
                payload = self._hb_payload(*(getattr(heartbeat, name) for name in heartbeat.fieldnames))
            except Exception:
                return self._fallback(heartbeat)
        else:
            payload = self._hb_payloads.get(heartbeat)
            if payload is None:
                msg = to_mavlink_heartbeat(heartbeat)
                try:
                    payload = self._hb_payload(*(getattr(msg, name) for name in msg.fieldnames))
                except Exception:
                    return self._fallback(msg)
                self._hb_payloads[heartbeat] = payload
        return self._frame(self._hdr_hb, self._extra_hb, payload)

    def pack(self, msg: Any) -> bytes:
        """``msg`` framed as pymavlink's ``MAVLink.send`` frames it: with the link's sequence number,
        which then advances (mod 256). The fast ``pack_*`` methods share that number."""
        mav = self.mav
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return data

    def feed(self, data: bytes, *, datagram: bool = False) -> list[Any]:
        return self.stream.feed(data, datagram=datagram)

    def feed_fast(self, data: bytes, *, datagram: bool = False) -> list[Any]:
        """As :meth:`feed`, but each HIL_ACTUATOR_CONTROLS is an :class:`ActuatorControlsFrame` (no
        pymavlink object); see :meth:`MavlinkStream.feed_fast`."""
        return self.stream.feed_fast(data, datagram=datagram)

    def reset(self) -> None:
        self.stream.reset()
