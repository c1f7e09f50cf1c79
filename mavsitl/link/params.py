"""The MAVLink parameter protocol, vehicle side, and the parameter file.

Wire protocol (component 1 answers; every PARAM_VALUE carries a consistent ``param_count`` and the
``param_index`` 0..N−1 of a stable order):

- PARAM_REQUEST_LIST → every parameter as PARAM_VALUE, paced over a few service calls (QGC insists on
  the full list, and re-requests missing indices by PARAM_REQUEST_READ).
- PARAM_REQUEST_READ by name (``param_index`` = −1) or by index → PARAM_VALUE. An unknown name or an
  index out of range → PARAM_ERROR(DOES_NOT_EXIST).
- PARAM_SET → on success the new value as PARAM_VALUE on every link (the echo MAVSDK and QGC wait
  for). An unknown name → PARAM_ERROR(DOES_NOT_EXIST) and a STATUSTEXT. A wrong type, a NaN or a
  value out of range → PARAM_VALUE with the *unchanged* value (so a client that compares the echo
  sees the failure), PARAM_ERROR(VALUE_OUT_OF_RANGE) and a STATUSTEXT with the reason.

Encoding: PX4's bytewise encoding (AUTOPILOT_VERSION capability PARAM_ENCODE_BYTEWISE): an INT32
parameter travels as the bit pattern of the int32 in the float field; REAL32 as the float.

Parameter file (``--params-file``): QGroundControl's ``.params`` text format, so a file saved by QGC
loads here and the other way round::

    # Vehicle-Id Component-Id Name Value Type
    1	1	MIS_TAKEOFF_ALT	10.0	9

Type 9 = REAL32, 6 = INT32. Loading applies every line (a wrong line is a ConfigError naming the file,
the line and the problem); a missing file is created by the first successful PARAM_SET. Only the
parameters that differ from their start-up defaults are written, so defaults derived from the
airframe keep following it.
"""

from __future__ import annotations

import logging
import math
import re
import struct
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink

from mavsitl.config import ConfigError
from mavsitl.files import write_atomically

log = logging.getLogger("mavsitl.gcs")

TYPE_REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
TYPE_INT32 = mavlink.MAV_PARAM_TYPE_INT32


# Controller gains, PX4's (MC_ROLL_P, MPC_XY_VEL_P_ACC, ...) and mavsitl's rate loop (MSL_ROLLRATE_P, ...):
# tuning a file may carry from elsewhere.
_GAIN = re.compile(r"^(MC|MPC|MSL)_\w*_(P|I|D|FF)(_ACC)?$")

class ParamRegistry(Protocol):
    """What the autopilot's (and the battery's) parameter store offers: typed get/set by PX4 name."""

    def names(self) -> list[str]: ...

    def get(self, name: str) -> float | int: ...

    def set(self, name: str, value: float | int) -> float | int:
        """Store a value; raise ValueError (the message says why) for a wrong type or range."""
        ...


def encode_value(value: float | int) -> tuple[float, int]:
    """(param_value float field, MAV_PARAM_TYPE) with PX4's bytewise encoding of ints."""
    if isinstance(value, int):
        return struct.unpack("<f", struct.pack("<i", value))[0], TYPE_INT32
    return float(value), TYPE_REAL32


def decode_value(param_value: float, param_type: int) -> float | int:
    if param_type == TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", param_value))[0]
    return float(param_value)


class _Entry:
    __slots__ = ("name", "registry")

    def __init__(self, name: str, registry: ParamRegistry) -> None:
        self.name = name
        self.registry = registry


Reply = Callable[[object], None]


class ParamServer:
    """Serves one or more registries as one parameter list of component 1."""

    LIST_BATCH = 25  # PARAM_VALUEs per service call while a list is streaming

    def __init__(
        self,
        registries: Sequence[ParamRegistry],
        *,
        mav: mavlink.MAVLink,
        file: str | Path | None = None,
        sysid: int = 1,
        compid: int = 1,
    ) -> None:
        self._mav = mav
        self._entries: list[_Entry] = []
        self.skipped: list[str] = []
        seen: set[str] = set()
        for reg in registries:
            for name in reg.names():
                if name in seen:
                    raise ValueError(f"parameter {name} is defined twice")
                if len(name) > 16:
                    # MAVLink's param_id is char[16]: such a name cannot travel; leave it out, loudly.
                    log.warning("parameter %s is not served: longer than MAVLink's 16 characters", name)
                    self.skipped.append(name)
                    continue
                seen.add(name)
                self._entries.append(_Entry(name, reg))
        self._index = {e.name: i for i, e in enumerate(self._entries)}
        self._defaults = {e.name: e.registry.get(e.name) for e in self._entries}
        self.file = Path(file) if file is not None else None
        self.sysid, self.compid = sysid, compid
        # Streaming lists: (reply, next index) per requester.
        self._lists: dict[object, list] = {}
        self.changes: list[tuple[str, float | int]] = []  # applied sets, for the owner to drain

    # Queries --------------------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return len(self._entries)

    def names(self) -> list[str]:
        return [e.name for e in self._entries]

    def get(self, name: str) -> float | int:
        return self._entries[self._index[name]].registry.get(name)

    def set(self, name: str, value: float | int) -> float | int:
        """Set by name (KeyError for an unknown name, ValueError from the registry); saves the file."""
        e = self._entries[self._index[name]]
        v = e.registry.set(name, value)
        self.changes.append((name, v))
        if self.file is not None:
            self.save()
        return v

    def param_value(self, index: int) -> mavlink.MAVLink_param_value_message:
        e = self._entries[index]
        value, ptype = encode_value(e.registry.get(e.name))
        return self._mav.param_value_encode(e.name.encode(), value, ptype, self.count, index)

    # The protocol ---------------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        return msg.target_system in (0, self.sysid) and msg.target_component in (0, self.compid)

    def handle(
        self, msg, reply: Reply, broadcast: Reply, statustext: Callable[[int, str], None], requester: object
    ) -> bool:
        """Process a PARAM_* message; True if it was one. ``reply`` answers the sender only."""
        t = msg.get_type()
        if t == "PARAM_REQUEST_LIST":
            if self._for_us(msg):
                self._lists[requester] = [reply, 0]
            return True
        if t == "PARAM_REQUEST_READ":
            if self._for_us(msg):
                self._read(msg, reply)
            return True
        if t == "PARAM_SET":
            if self._for_us(msg):
                self._set(msg, reply, broadcast, statustext)
            return True
        return t in ("PARAM_VALUE", "PARAM_EXT_REQUEST_LIST", "PARAM_EXT_REQUEST_READ", "PARAM_EXT_SET")

    def _error(self, msg, reply: Reply, name: str, index: int, code: int) -> None:
        reply(
            self._mav.param_error_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), name.encode()[:16], index, code
            )
        )

    def _read(self, msg, reply: Reply) -> None:
        name = msg.param_id
        if msg.param_index >= 0:
            if msg.param_index >= self.count:
                self._error(msg, reply, "", msg.param_index, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
            reply(self.param_value(msg.param_index))
            return
        i = self._index.get(name)
        if i is None:
            self._error(msg, reply, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            return
        reply(self.param_value(i))

    def _set(self, msg, reply: Reply, broadcast: Reply, statustext: Callable[[int, str], None]) -> None:
        name = msg.param_id
        i = self._index.get(name)
        if i is None:
            self._error(msg, reply, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            statustext(mavlink.MAV_SEVERITY_WARNING, f"Parameter {name} does not exist")
            return
        current = self.get(name)
        want = TYPE_INT32 if isinstance(current, int) else TYPE_REAL32
        reason = None
        if msg.param_type != want:
            reason = f"Parameter {name}: wrong type {_type_name(msg.param_type)}, expected {_type_name(want)}"
        else:
            value = decode_value(msg.param_value, msg.param_type)
            if isinstance(value, float) and not math.isfinite(value):
                reason = f"Parameter {name}: {value} is not a number"
            else:
                try:
                    self.set(name, value)
                except (ValueError, TypeError) as exc:
                    reason = str(exc)
        if reason is not None:
            self._error(msg, reply, name, i, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            statustext(mavlink.MAV_SEVERITY_WARNING, reason)
            reply(self.param_value(i))  # the unchanged value: the set did not happen
            return
        broadcast(self.param_value(i))

    def service(self) -> None:
        """Send the next batch of every list being streamed."""
        done = []
        for key, state in self._lists.items():
            reply, nxt = state
            end = min(self.count, nxt + self.LIST_BATCH)
            for i in range(nxt, end):
                reply(self.param_value(i))
            state[1] = end
            if end >= self.count:
                done.append(key)
        for key in done:
            del self._lists[key]

    @property
    def streaming(self) -> bool:
        return bool(self._lists)

    # The file -------------------------------------------------------------------------------------
    def load(self) -> int:
        """Apply the parameter file (if it exists); returns the number of values applied."""
        if self.file is None or not self.file.exists():
            return 0
        try:
            text = self.file.read_text()
        except OSError as exc:
            raise ConfigError(f"{self.file}: cannot read the parameter file: {exc.strerror}") from None
        n = 0
        for lineno, line in enumerate(text.splitlines(), 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            where = f"{self.file}:{lineno}"
            fields = s.split()
            if len(fields) != 5:
                raise ConfigError(
                    f"{where}: expected 5 fields 'vehicle-id component-id name value type', got {len(fields)}"
                )
            _, comp, name, value_txt, type_txt = fields
            if comp != str(self.compid) and comp != "1":
                continue  # another component's parameter (QGC saves every component's)
            if name not in self._index:
                from mavsitl.autopilot.params import unknown_param_message

                raise ConfigError(f"{where}: {unknown_param_message(name)}")
            current = self.get(name)
            want = TYPE_INT32 if isinstance(current, int) else TYPE_REAL32
            try:
                ptype = int(type_txt)
            except ValueError:
                raise ConfigError(
                    f"{where}: type: expected an integer MAV_PARAM_TYPE, got {type_txt!r}"
                ) from None
            if ptype != want:
                raise ConfigError(
                    f"{where}: {name}: type {ptype} ({_type_name(ptype)}), expected {want} "
                    f"({_type_name(want)})"
                )
            try:
                value: float | int = int(value_txt) if want == TYPE_INT32 else float(value_txt)
            except ValueError:
                raise ConfigError(
                    f"{where}: {name}: expected {_type_name(want)} value, got {value_txt!r}"
                ) from None
            registry = self._entries[self._index[name]].registry
            range_of = getattr(registry, "range_of", None)
            if range_of is not None and math.isfinite(value) and _GAIN.match(name):
                # A controller gain out of range (a file from an older version, another airframe's
                # tuning; the ranges follow the airframe): clamped into the range with one warning
                # rather than refusing to start. Any other value out of range is a wrong file, refused.
                lo, hi = range_of(name)
                if not lo <= value <= hi:
                    clamped = min(max(value, lo), hi)
                    clamped = int(clamped) if want == TYPE_INT32 else float(clamped)
                    log.warning(
                        "%s: %s = %s is out of range [%g, %g]: clamped to %s",
                        *(where, name, value_txt, lo, hi, clamped),
                    )
                    value = clamped
            try:
                if hasattr(registry, "check_order"):
                    # A file is one change (QGroundControl writes it sorted by name, so the ordered
                    # battery thresholds come CRIT, EMERGEN, LOW): checked as a whole below.
                    registry.set(name, value, check_order=False)
                else:
                    registry.set(name, value)
            except (ValueError, TypeError) as exc:
                raise ConfigError(f"{where}: {exc}") from None
            n += 1
        for registry in {id(e.registry): e.registry for e in self._entries}.values():
            if hasattr(registry, "check_order"):
                try:
                    registry.check_order()
                except ValueError as exc:
                    raise ConfigError(f"{self.file}: {exc}") from None
        return n

    def save(self) -> None:
        """Write the non-default parameters to the file (atomically)."""
        assert self.file is not None
        lines = ["# Onboard parameters for mavsitl vehicle", "#", "# Vehicle-Id Component-Id Name Value Type"]
        for e in self._entries:
            v = e.registry.get(e.name)
            if v == self._defaults[e.name]:
                continue
            _, ptype = encode_value(v)
            txt = str(v) if isinstance(v, int) else repr(float(v))
            lines.append(f"{self.sysid}\t{self.compid}\t{e.name}\t{txt}\t{ptype}")
        text = ("\n".join(lines) + "\n").encode()
        write_atomically(self.file, lambda fh: fh.write(text))


def _type_name(ptype: int) -> str:
    return {TYPE_REAL32: "REAL32", TYPE_INT32: "INT32"}.get(
        ptype,
        mavlink.enums["MAV_PARAM_TYPE"][ptype].name.removeprefix("MAV_PARAM_TYPE_")
        if ptype in mavlink.enums["MAV_PARAM_TYPE"]
        else str(ptype),
    )
