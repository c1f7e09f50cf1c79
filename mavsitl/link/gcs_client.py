"""A ground station for an external autopilot: what `mavsitl mission --autopilot px4` flies PX4 with.

System state:  the UDP socket and the autopilot's address (learnt from its first datagram, as a ground
               station on PX4's 14540 + N link does), the vehicle's state as its telemetry says it
               (HEARTBEAT armed and custom mode, EXTENDED_SYS_STATE landed state, SYS_STATUS pre-arm
               bit, MISSION_CURRENT, MISSION_ITEM_REACHED, STATUSTEXT), the commands awaiting their
               COMMAND_ACK, a mission upload, the parameters being set.
System input:  the autopilot's datagrams; the caller's commands; ``service(t_us)`` once per block with
               the simulated time.
System output: COMMAND_LONG, the mission protocol (MISSION_COUNT, MISSION_ITEM_INT), PARAM_SET, a GCS
               HEARTBEAT at 1 Hz simulated; :class:`Pending` results; the events with their times.
Parameters:    the local address to bind, the autopilot's system id.

Everything runs on simulated time: a lockstepped autopilot does nothing while the simulation waits,
so a command never blocks; it is sent, re-sent every ``RETRY_US`` and answered (or given up after
``MAX_TRIES``) while the simulation goes on, as MAVSDK's command queue does on wall time.
"""

from __future__ import annotations

import dataclasses
import math
import socket
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mav

from mavsitl.link.params import decode_value, encode_value

RETRY_US = 1_000_000
MAX_TRIES = 5
GCS_SYSID, GCS_COMPID = 255, 190  # a ground station's ids, as QGroundControl's
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: arm/disarm whatever the checks say


@dataclasses.dataclass(slots=True)
class Pending:
    """A request in flight; ``accepted`` is None until the autopilot answers or the tries run out."""

    what: str
    accepted: bool | None = None
    reason: str = ""
    sent_us: int = -1
    tries: int = 0
    answered_us: int | None = None

    def resolve(self, ok: bool, reason: str, t_us: int) -> None:
        if self.accepted is None:
            self.accepted, self.reason, self.answered_us = ok, reason, t_us


@dataclasses.dataclass(frozen=True, slots=True)
class Event:
    """A STATUSTEXT, stamped with the simulated time it arrived."""

    t_us: int
    severity: int
    text: str


class _Command:
    def __init__(self, pending: Pending, command: int, params: Sequence[float]) -> None:
        self.pending, self.command, self.params = pending, command, tuple(float(p) for p in params)


class GcsClient:
    """The ground-station side of an autopilot's MAVLink link, serviced once per simulated block."""

    def __init__(self, bind: tuple[str, int], *, target_system: int = 1, target_component: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise OSError(f"cannot bind the autopilot's ground-station link on UDP {bind[0]}:{bind[1]}: "
                          f"{exc.strerror or exc}") from None
        self.sock.setblocking(False)
        self.local_address = self.sock.getsockname()
        self.target_system, self.target_component = target_system, target_component
        self.mav = mav.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.mav.robust_parsing = True
        self.peer: tuple[str, int] | None = None
        self.t_us = 0
        self.heartbeats = 0
        self.armed = False
        self.custom_mode = 0
        self.landed_state = mav.MAV_LANDED_STATE_UNDEFINED
        self.prearm_ok = False
        self.mission_current = 0
        self.mission_state = 0  # MISSION_CURRENT.mission_state (0: the autopilot does not say)
        self.reached: list[tuple[int, int]] = []  # (seq, t_us) of every MISSION_ITEM_REACHED
        self.events: list[Event] = []
        self.bad_datagrams = 0
        self._commands: list[_Command] = []
        self._params: dict[str, tuple[Pending, float]] = {}
        self._upload: tuple[Pending, list] | None = None
        self._upload_sent_us = -1
        self._next_heartbeat_us = 0

    def close(self) -> None:
        self.sock.close()

    @property
    def connected(self) -> bool:
        return self.heartbeats > 0

    # Requests ---------------------------------------------------------------------------------------

    def command(self, what: str, command: int, *params: float) -> Pending:
        """COMMAND_LONG (params 1-7, missing ones 0), re-sent until its COMMAND_ACK."""
        p = Pending(what)
        self._commands.append(_Command(p, command, (list(params) + [0.0] * 7)[:7]))
        return p

    def set_param(self, name: str, value: float | int) -> Pending:
        """PARAM_SET, an int as INT32 in PX4's bytewise encoding (the float field carries the int's
        bits), else REAL32; done when the autopilot echoes the value in a PARAM_VALUE that comes after
        the first PARAM_SET went out."""
        p = Pending(f"set_param {name}")
        self._params[name] = (p, value)
        return p

    def upload_mission(self, items: Sequence[Any]) -> Pending:
        """The mission protocol: MISSION_COUNT, then each MISSION_ITEM_INT the autopilot requests, done
        at its MISSION_ACK. ``items`` are :class:`mavsitl.link.mission_server.WireItem`."""
        p = Pending("mission upload")
        self._upload = (p, list(items))
        self._upload_sent_us = -1
        return p

    # The link -----------------------------------------------------------------------------------------

    def service(self, t_us: int) -> None:
        self.t_us = t_us
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # an ICMP error from a peer that went away: nothing to read
                break
            self.peer = addr
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 — a malformed datagram is counted, never fatal
                self.bad_datagrams += 1
                continue
            for msg in msgs:
                self._on_message(msg, t_us)
        if self.peer is None:
            return
        if t_us >= self._next_heartbeat_us:
            self._send(self.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            self._next_heartbeat_us = t_us + 1_000_000
        self._retry(t_us)

    def _send(self, msg: Any) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(msg.pack(self.mav), self.peer)
                self.mav.seq = (self.mav.seq + 1) % 256  # pack() does not advance it; send() would
            except OSError:
                pass  # the autopilot is gone; its silence ends the run, not this send

    def _retry(self, t_us: int) -> None:
        ts, tc = self.target_system, self.target_component
        for c in self._commands:
            p = c.pending
            if p.accepted is not None or (p.sent_us >= 0 and t_us - p.sent_us < RETRY_US):
                continue
            if p.tries >= MAX_TRIES:
                p.resolve(False, f"no COMMAND_ACK after {MAX_TRIES} tries", t_us)
                continue
            self._send(self.mav.command_long_encode(ts, tc, c.command, p.tries, *c.params))
            p.sent_us, p.tries = t_us, p.tries + 1
        self._commands = [c for c in self._commands if c.pending.accepted is None]
        for name, (p, value) in list(self._params.items()):
            if p.accepted is not None:
                del self._params[name]
            elif p.sent_us < 0 or t_us - p.sent_us >= RETRY_US:
                if p.tries >= MAX_TRIES:
                    p.resolve(False, f"no PARAM_VALUE for {name} after {MAX_TRIES} tries", t_us)
                    continue
                wire, ptype = encode_value(value)
                self._send(self.mav.param_set_encode(ts, tc, name.encode(), wire, ptype))
                p.sent_us, p.tries = t_us, p.tries + 1
        if self._upload is not None:
            p, items = self._upload
            if p.accepted is not None:
                self._upload = None
            elif self._upload_sent_us < 0 or t_us - self._upload_sent_us >= RETRY_US:
                if p.tries >= MAX_TRIES:
                    p.resolve(False, f"mission upload: no answer after {MAX_TRIES} tries", t_us)
                else:
                    self._send(self.mav.mission_count_encode(ts, tc, len(items),
                                                             mav.MAV_MISSION_TYPE_MISSION))
                    self._upload_sent_us, p.tries = t_us, p.tries + 1

    def _on_message(self, msg: Any, t_us: int) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_datagrams += 1
            return
        if msg.get_srcSystem() != self.target_system:
            return
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != self.target_component or msg.type == mav.MAV_TYPE_GCS:
                return
            self.heartbeats += 1
            self.armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = int(msg.custom_mode)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif kind == "SYS_STATUS":
            bit = mav.MAV_SYS_STATUS_PREARM_CHECK
            self.prearm_ok = bool(msg.onboard_control_sensors_present & bit
                                  and msg.onboard_control_sensors_health & bit)
        elif kind == "MISSION_CURRENT":
            self.mission_current = int(msg.seq)
            self.mission_state = int(getattr(msg, "mission_state", 0) or 0)
        elif kind == "MISSION_ITEM_REACHED":
            if not self.reached or self.reached[-1][0] != msg.seq:
                self.reached.append((int(msg.seq), t_us))
        elif kind == "STATUSTEXT":
            self.events.append(Event(t_us, int(msg.severity), msg.text.rstrip("\x00")))
        elif kind == "COMMAND_ACK":
            for c in self._commands:
                if c.command == msg.command and c.pending.accepted is None:
                    if msg.result == mav.MAV_RESULT_IN_PROGRESS:
                        c.pending.sent_us = t_us  # still working on it: do not re-send yet
                        break
                    ok = msg.result == mav.MAV_RESULT_ACCEPTED
                    name = mav.enums["MAV_RESULT"][msg.result].name if msg.result in mav.enums["MAV_RESULT"] \
                        else str(msg.result)
                    c.pending.resolve(ok, "" if ok else name, t_us)
                    break
        elif kind == "PARAM_VALUE":
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
            entry = self._params.get(name)
            if entry is not None and entry[0].sent_us >= 0:
                p, value = entry
                got = decode_value(msg.param_value, msg.param_type)
                same = math.isclose(float(got), float(value), rel_tol=1e-6, abs_tol=1e-6)
                p.resolve(same, "" if same else f"the autopilot kept {name} = {got:g}", t_us)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and self._upload is not None:
            p, items = self._upload
            if msg.seq < len(items):
                it = items[msg.seq]
                self._send(self.mav.mission_item_int_encode(
                    self.target_system, self.target_component, it.seq, it.frame, it.command,
                    1 if it.seq == 0 else 0, it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                    it.x, it.y, it.z, mav.MAV_MISSION_TYPE_MISSION))
                self._upload_sent_us = t_us
        elif kind == "MISSION_ACK" and self._upload is not None:
            p, _ = self._upload
            ok = msg.type == mav.MAV_MISSION_ACCEPTED
            name = mav.enums["MAV_MISSION_RESULT"].get(msg.type)
            p.resolve(ok, "" if ok else (name.name if name else str(msg.type)), t_us)
