"""The MAVLink mission protocol, vehicle side: upload, download, clear, set-current.

Wire protocol (mission_type 0; the INT variants, as PX4; MAVLink 2):

Upload::

    GCS → MISSION_COUNT(N)            N = 0 clears the mission (ACK ACCEPTED); N > MAX_ITEMS → ACK NO_SPACE
    veh → MISSION_REQUEST_INT(0)      re-sent after RETRY_S wall seconds without the item, MAX_RETRIES
                                      times, then the upload is abandoned (ACK OPERATION_CANCELLED)
    GCS → MISSION_ITEM_INT(0)         an item with seq below the expected one is a duplicate: ignored
    ...                               (re-requesting on duplicates exhausts MAVSDK's retry budget); seq
                                      above it → ACK INVALID_SEQUENCE, upload abandoned. Each item is
                                      checked as it arrives, as PX4 parses each one: an unknown frame →
                                      ACK UNSUPPORTED_FRAME, another mission_type → ACK ERROR, an x / y
                                      MISSION_ITEM_INT's int32 cannot carry → INVALID_PARAM5_X / 6_Y, and
                                      the owner's item rules (``check_item``: command, frame, every field
                                      finite and in range) → their result; the upload ends there
    veh → MISSION_ACK(result)         after the last item: the autopilot's verdict on the whole mission
                                      (ACCEPTED, or the MissionError's result with a STATUSTEXT naming
                                      the item and the problem). A re-sent last item gets the same ACK.

    A MISSION_COUNT from the uploader while its upload runs restarts it (a client that gave up and
    retried); one from another client gets ACK DENIED until the first finishes or times out.
    MISSION_ITEM (float) is accepted as well and stored as the INT form.

Download::

    GCS → MISSION_REQUEST_LIST        veh → MISSION_COUNT(N)
    GCS → MISSION_REQUEST_INT(i)      veh → MISSION_ITEM_INT(i), any order, bursts too (MAVProxy asks for
                                      all at once); i ≥ N → ACK INVALID_SEQUENCE. MISSION_REQUEST (float)
                                      → MISSION_ITEM.
    GCS → MISSION_ACK                 nothing to do

    The items come back exactly as uploaded (``current`` marks the autopilot's current item).

Clear: MISSION_CLEAR_ALL → ACK ACCEPTED. Set current: MISSION_SET_CURRENT(seq) → the owner sends
MISSION_CURRENT (MAVSDK re-sends until it matches).

Fence and rally (mission_type 1, 2): the same transfers, stored apart from the mission and echoed by
a download item for item (with their mission_type); their rules are :mod:`mavsitl.link.geofence`'s
(each item as it arrives, the whole fence at the end: polygon vertex counts, PX4's "too few
vertices"). MISSION_CLEAR_ALL clears the type it names (ALL: the three). The stored fence and rally
points are read through :attr:`MissionServer.geofence` and :attr:`MissionServer.rally_points`;
``on_fence_changed`` / ``on_rally_changed`` are called after each change.

The server keeps no sockets: each call gets a ``reply`` callable for the sender and ``now_s`` wall
seconds for its timeouts.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from mavsitl.link import geofence as gf

MAX_ITEMS = 2000  # PX4's data-manager limit for a mission
_FENCE, _RALLY = mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY
MAX_ITEMS_BY_TYPE = {mavlink.MAV_MISSION_TYPE_MISSION: MAX_ITEMS, _FENCE: gf.FENCE_ITEMS_MAX,
                     _RALLY: gf.RALLY_ITEMS_MAX}
RETRY_S = 0.75
MAX_RETRIES = 6

# Frames a mission item may use: global (AMSL, relative, terrain; deprecated *_INT forms too), the
# mission frame of DO commands, local NED.
SUPPORTED_FRAMES = frozenset(
    {
        mavlink.MAV_FRAME_GLOBAL,
        mavlink.MAV_FRAME_GLOBAL_INT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
        mavlink.MAV_FRAME_MISSION,
        mavlink.MAV_FRAME_LOCAL_NED,
    }
)
_INT_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
_LOCAL_FRAMES = {
    mavlink.MAV_FRAME_LOCAL_NED,
    mavlink.MAV_FRAME_LOCAL_ENU,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED,
    mavlink.MAV_FRAME_BODY_OFFSET_NED,
    mavlink.MAV_FRAME_LOCAL_FRD,
    mavlink.MAV_FRAME_LOCAL_FLU,
}
_INT32 = (-(2**31), 2**31 - 1)


def xy_scale(frame: int) -> float:
    """MISSION_ITEM's float x / y → MISSION_ITEM_INT's int32: degrees ·1e7 in global frames, metres
    ·1e4 in local ones, and params 5 / 6 as they are otherwise (MAV_FRAME_MISSION), as PX4's
    ``format_mavlink_mission_item`` rounds ``params[4]`` unscaled."""
    if frame in _INT_FRAMES:
        return 1e7
    return 1e4 if frame in _LOCAL_FRAMES else 1.0


@dataclasses.dataclass(frozen=True, slots=True)
class WireItem:
    """One MISSION_ITEM_INT as it travels (x, y: lat/lon in degE7 for global frames, else m·1e4)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0

    @classmethod
    def from_msg(cls, msg) -> WireItem:
        if msg.get_type() == "MISSION_ITEM":
            # The float form, stored as the INT form (which every download must be able to carry).
            scale = xy_scale(msg.frame)
            x = _to_int(msg.x, scale, msg.frame, "x (param5)", mavlink.MAV_MISSION_INVALID_PARAM5_X)
            y = _to_int(msg.y, scale, msg.frame, "y (param6)", mavlink.MAV_MISSION_INVALID_PARAM6_Y)
        else:
            x, y = msg.x, msg.y
        return cls(
            msg.seq,
            msg.frame,
            msg.command,
            msg.current,
            msg.autocontinue,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            x,
            y,
            msg.z,
            getattr(msg, "mission_type", 0),
        )

    def same_as(self, other: WireItem) -> bool:
        """Field-wise equality with NaN == NaN (the 'unset' params)."""
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
                continue
            if a != b:
                return False
        return True


def _to_int(v: float, scale: float, frame: int, label: str, result: int) -> int:
    """A float x / y as the int32 of MISSION_ITEM_INT; MissionRejected naming it if it cannot be one.
    NaN (an unused param 5 / 6) is 0 outside the global frames, where it is a missing coordinate."""
    if math.isnan(v) and frame not in _INT_FRAMES:
        return 0
    r = round(v * scale) if math.isfinite(v) else None
    if r is None or not _INT32[0] <= r <= _INT32[1]:
        raise MissionRejected(f"{label} = {v:g} does not fit MISSION_ITEM_INT's int32", result)
    return int(r)


class MissionRejected(Exception):
    """The autopilot refused a mission: ``result`` is the MAV_MISSION_RESULT, the message says why."""

    def __init__(self, message: str, result: int = mavlink.MAV_MISSION_ERROR) -> None:
        super().__init__(message)
        self.result = result


# What the owner provides: store a complete mission in the autopilot (raise MissionRejected), and the
# autopilot's current item.
LoadFn = Callable[[Sequence[WireItem]], None]
SetCurrentFn = Callable[[int], tuple[bool, str]]
# One item's own rules, checked as it arrives (raise MissionRejected), as PX4 parses each item.
CheckItemFn = Callable[[WireItem], None]
_KIND = {mavlink.MAV_MISSION_TYPE_MISSION: "Mission", _FENCE: "Geofence", _RALLY: "Rally point"}


@dataclasses.dataclass(slots=True)
class _Upload:
    partner: Any
    reply: Callable
    sysid: int
    compid: int
    count: int
    mission_type: int
    items: list
    last_s: float
    retries: int = 0


class MissionServer:
    """Mission transfers of one vehicle (one upload at a time, downloads stateless)."""

    def __init__(
        self,
        *,
        mav: mavlink.MAVLink,
        load: LoadFn,
        set_current: SetCurrentFn,
        current: Callable[[], int],
        statustext: Callable[[int, str], None],
        check_item: CheckItemFn | None = None,
        sysid: int = 1,
        compid: int = 1,
    ) -> None:
        self._mav = mav
        self._load = load
        self._check_item = check_item
        self._set_current = set_current
        self._current = current
        self._statustext = statustext
        self.sysid, self.compid = sysid, compid
        self.items: list[WireItem] = []
        self.fence_items: list[WireItem] = []
        self.rally_items: list[WireItem] = []
        self._geofence = gf.Geofence()
        self._rally: tuple[gf.RallyPoint, ...] = ()
        self._up: _Upload | None = None
        # The last finished upload (partner, count, ack, mission type), to re-ACK a re-sent last item.
        self._done: tuple[Any, int, int, int] | None = None
        self.on_current_changed: Callable[[], None] = lambda: None
        self.on_fence_changed: Callable[[], None] = lambda: None
        self.on_rally_changed: Callable[[], None] = lambda: None

    @property
    def uploading(self) -> bool:
        return self._up is not None

    def set_items(self, items: Sequence[WireItem]) -> None:
        """Replace the stored mission (a mission file given at start); the owner loads the autopilot."""
        self.items = list(items)

    @property
    def geofence(self) -> gf.Geofence:
        """The stored fence (empty: none), as the autopilot reads it; changed by a transfer or set_fence."""
        return self._geofence

    @property
    def rally_points(self) -> tuple[gf.RallyPoint, ...]:
        return self._rally

    def set_fence(self, items: Sequence[WireItem]) -> gf.Geofence:
        """Replace the fence (a plan file's, for instance): the upload's rules, MissionRejected if broken."""
        items = [dataclasses.replace(it, mission_type=_FENCE) for it in items]
        if len(items) > gf.FENCE_ITEMS_MAX:
            raise MissionRejected(f"{len(items)} fence items, at most {gf.FENCE_ITEMS_MAX}",
                                  mavlink.MAV_MISSION_NO_SPACE)
        try:
            for it in items:
                gf.check_item(it, _FENCE)
            fence = gf.fence_from_items(items)
        except gf.FenceRejected as exc:
            raise MissionRejected(str(exc), exc.result) from None
        self.fence_items, self._geofence = items, fence
        self.on_fence_changed()
        return fence

    def set_rally(self, items: Sequence[WireItem]) -> tuple[gf.RallyPoint, ...]:
        """Replace the rally points; MissionRejected if one is not a rally point."""
        items = [dataclasses.replace(it, mission_type=_RALLY) for it in items]
        if len(items) > gf.RALLY_ITEMS_MAX:
            raise MissionRejected(f"{len(items)} rally points, at most {gf.RALLY_ITEMS_MAX}",
                                  mavlink.MAV_MISSION_NO_SPACE)
        try:
            for it in items:
                gf.check_item(it, _RALLY)
        except gf.FenceRejected as exc:
            raise MissionRejected(str(exc), exc.result) from None
        self.rally_items, self._rally = items, gf.rally_from_items(items)
        self.on_rally_changed()
        return self._rally

    def stored(self, mission_type: int) -> list[WireItem]:
        """The items of a mission type ([] for a type the vehicle keeps none of)."""
        if mission_type == mavlink.MAV_MISSION_TYPE_MISSION:
            return self.items
        if mission_type == _FENCE:
            return self.fence_items
        return self.rally_items if mission_type == _RALLY else []

    def _ack(self, reply, msg, result: int, mission_type: int = 0) -> None:
        reply(self._mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type))

    def handle(self, msg, reply: Callable, partner: Any, now_s: float) -> bool:
        """Process a MISSION_* message; True if it was one."""
        t = msg.get_type()
        fn = self._handlers.get(t)
        if fn is None:
            return False
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, self.compid):
            return True  # for another system: not ours to answer (PX4 ignores these too)
        fn(self, msg, reply, partner, now_s)
        return True

    # Upload -----------------------------------------------------------------------------------------
    def _on_count(self, msg, reply, partner, now_s) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if mtype not in MAX_ITEMS_BY_TYPE:
            self._ack(reply, msg, mavlink.MAV_MISSION_UNSUPPORTED, mtype)
            return
        up = self._up
        if up is not None and up.partner != partner:
            self._ack(reply, msg, mavlink.MAV_MISSION_DENIED, mtype)
            self._statustext(
                mavlink.MAV_SEVERITY_WARNING, "Mission upload refused: another upload is running"
            )
            return
        limit = MAX_ITEMS_BY_TYPE[mtype]
        if msg.count > limit:
            self._up = None
            self._ack(reply, msg, mavlink.MAV_MISSION_NO_SPACE, mtype)
            self._statustext(
                mavlink.MAV_SEVERITY_WARNING,
                f"{_KIND[mtype]} upload refused: {msg.count} items, at most {limit}",
            )
            return
        if msg.count == 0:
            self._up = None
            self._finish(reply, msg, partner, [], mtype)
            return
        if up is not None and up.count == msg.count and up.mission_type == mtype and not up.items:
            up.last_s = now_s  # a re-sent COUNT: our first request got lost
            self._request(up)
            return
        self._done = None
        self._up = _Upload(
            partner, reply, msg.get_srcSystem(), msg.get_srcComponent(), msg.count, mtype, [], now_s
        )
        self._request(self._up)

    def _request(self, up: _Upload) -> None:
        up.reply(self._mav.mission_request_int_encode(up.sysid, up.compid, len(up.items), up.mission_type))

    def _on_item(self, msg, reply, partner, now_s) -> None:
        up = self._up
        if up is None or up.partner != partner:
            done = self._done
            if done is not None and done[0] == partner and msg.seq == done[1] - 1:
                self._ack(reply, msg, done[2], done[3])  # our final ACK got lost
            return
        expected = len(up.items)
        if msg.seq < expected:
            return
        if msg.seq > expected:
            self._up = None
            self._ack(reply, msg, mavlink.MAV_MISSION_INVALID_SEQUENCE, up.mission_type)
            self._statustext(
                mavlink.MAV_SEVERITY_WARNING,
                f"Mission upload failed: item {msg.seq} received, expected {expected}",
            )
            return
        if getattr(msg, "mission_type", 0) != up.mission_type:
            # PX4 answers an item of another mission type with MAV_MISSION_ERROR and ends the upload.
            self._refuse_item(
                reply,
                msg,
                mavlink.MAV_MISSION_ERROR,
                f"mission type {msg.mission_type}, the upload is of type {up.mission_type}",
                up.mission_type,
            )
            return
        if msg.frame not in SUPPORTED_FRAMES:
            self._refuse_item(
                reply, msg, mavlink.MAV_MISSION_UNSUPPORTED_FRAME, f"unsupported frame {msg.frame}",
                up.mission_type,
            )
            return
        try:
            item = WireItem.from_msg(msg)
            if up.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
                gf.check_item(item, up.mission_type)
            elif self._check_item is not None:
                self._check_item(item)
        except (MissionRejected, gf.FenceRejected) as exc:
            self._refuse_item(reply, msg, exc.result, str(exc), up.mission_type)
            return
        up.items.append(item)
        up.last_s, up.retries = now_s, 0
        if len(up.items) < up.count:
            self._request(up)
            return
        self._up = None
        self._finish(reply, msg, partner, up.items, up.mission_type)

    def _refuse_item(self, reply, msg, result: int, reason: str, mission_type: int = 0) -> None:
        """End the upload at this item with ``result``, as PX4 answers the item it cannot parse; the
        stored items stay as they were."""
        self._up = None
        self._ack(reply, msg, result, mission_type)
        kind = _KIND.get(mission_type, "Mission")
        text = f"{kind} rejected: {kind.lower()} item {msg.seq}: {reason}"
        self._statustext(mavlink.MAV_SEVERITY_WARNING, text)

    def _finish(self, reply, msg, partner, items: list[WireItem], mission_type: int = 0) -> None:
        try:
            if mission_type == _FENCE:
                self.set_fence(items)
            elif mission_type == _RALLY:
                self.set_rally(items)
            else:
                self._load(items)
        except MissionRejected as exc:
            result = exc.result
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"{_KIND[mission_type]} rejected: {exc}")
        else:
            result = mavlink.MAV_MISSION_ACCEPTED
            if mission_type == mavlink.MAV_MISSION_TYPE_MISSION:
                self.items = list(items)
                self.on_current_changed()
        self._done = (partner, len(items), result, mission_type)
        self._ack(reply, msg, result, mission_type)

    def _on_ack(self, msg, reply, partner, now_s) -> None:
        up = self._up
        if up is not None and up.partner == partner and msg.type != mavlink.MAV_MISSION_ACCEPTED:
            self._up = None  # the uploader cancelled

    # Download -----------------------------------------------------------------------------------------
    def _on_request_list(self, msg, reply, partner, now_s) -> None:
        mtype = getattr(msg, "mission_type", 0)
        n = len(self.stored(mtype))
        reply(self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), n, mtype))

    def _on_request(self, msg, reply, partner, now_s) -> None:
        mtype = getattr(msg, "mission_type", 0)
        items = self.stored(mtype)
        if not 0 <= msg.seq < len(items):
            self._ack(reply, msg, mavlink.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = items[msg.seq]
        current = 1 if mtype == mavlink.MAV_MISSION_TYPE_MISSION and it.seq == self._current() else 0
        head = (
            msg.get_srcSystem(),
            msg.get_srcComponent(),
            it.seq,
            it.frame,
            it.command,
            current,
            it.autocontinue,
            it.param1,
            it.param2,
            it.param3,
            it.param4,
        )
        if msg.get_type() == "MISSION_REQUEST_INT":
            out = self._mav.mission_item_int_encode(*head, it.x, it.y, it.z, it.mission_type)
        else:
            # Legacy MISSION_ITEM carries x, y as float degrees (or local metres): undo the int scaling.
            scale = xy_scale(it.frame)
            out = self._mav.mission_item_encode(*head, it.x / scale, it.y / scale, it.z, it.mission_type)
        try:
            out.pack(self._mav)  # what the reply will do: an item that cannot travel is refused here
        except (struct.error, OverflowError):
            self._ack(reply, msg, mavlink.MAV_MISSION_ERROR, mtype)
            self._statustext(
                mavlink.MAV_SEVERITY_ERROR, f"Mission item {msg.seq} cannot be sent: out of range"
            )
            return
        reply(out)

    # Clear, set current ------------------------------------------------------------------------------
    def _on_clear(self, msg, reply, partner, now_s) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if mtype in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            try:
                self._load([])
            except MissionRejected as exc:
                self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Mission clear refused: {exc}")
                self._ack(reply, msg, exc.result, mtype)
                return
            self.items = []
            self.on_current_changed()
        if mtype in (_FENCE, mavlink.MAV_MISSION_TYPE_ALL) and self.fence_items:
            self.set_fence([])
        if mtype in (_RALLY, mavlink.MAV_MISSION_TYPE_ALL) and self.rally_items:
            self.set_rally([])
        self._ack(reply, msg, mavlink.MAV_MISSION_ACCEPTED, mtype)

    def _on_set_current(self, msg, reply, partner, now_s) -> None:
        ok, reason = self._set_current(msg.seq)
        if not ok:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Set mission item {msg.seq} refused: {reason}")
        self.on_current_changed()

    _handlers = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": _on_item,
        "MISSION_ITEM": _on_item,
        "MISSION_ACK": _on_ack,
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_REQUEST_INT": _on_request,
        "MISSION_REQUEST": _on_request,
        "MISSION_CLEAR_ALL": _on_clear,
        "MISSION_SET_CURRENT": _on_set_current,
    }

    # Timeouts -----------------------------------------------------------------------------------------
    def service(self, now_s: float) -> None:
        """Re-request a missing item, or give the upload up after MAX_RETRIES."""
        up = self._up
        if up is None or now_s - up.last_s < RETRY_S:
            return
        if up.retries >= MAX_RETRIES:
            self._up = None
            up.reply(
                self._mav.mission_ack_encode(
                    up.sysid, up.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED, up.mission_type
                )
            )
            self._statustext(
                mavlink.MAV_SEVERITY_WARNING,
                f"Mission upload timed out waiting for item {len(up.items)} of {up.count}",
            )
            return
        up.retries += 1
        up.last_s = now_s
        self._request(up)
