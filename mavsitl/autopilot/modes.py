"""PX4 flight modes: names, and the custom_mode encoding of HEARTBEAT / DO_SET_MODE / SET_MODE.

``custom_mode = (sub_mode << 24) | (main_mode << 16)`` with PX4's main and sub modes
(PX4's px4_custom_mode.h, as pymavlink's ``PX4_CUSTOM_MAIN_MODE_*`` / ``PX4_CUSTOM_SUB_MODE_*``); the
names are PX4's (``commander`` / MAVSDK / QGC), e.g. ``AUTO.LOITER`` shown by QGC as "Hold".
"""

from __future__ import annotations

import enum

# px4_custom_mode.h, written out: pymavlink's mavutil, which has them too, costs a run 0.1 s to import
# (it loads the MAVLink 1 dialect as well); tests/test_speed_kernels.py checks them against it.
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_OFFBOARD = 1, 2, 3, 4, 6
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = range(1, 7)


class FlightMode(enum.Enum):
    """value = (main_mode, sub_mode); ``.px4_name`` is PX4's dotted name."""

    MANUAL = (MAIN_MANUAL, 0)
    ALTCTL = (MAIN_ALTCTL, 0)
    POSCTL = (MAIN_POSCTL, 0)
    AUTO_READY = (MAIN_AUTO, SUB_AUTO_READY)
    AUTO_TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    AUTO_LOITER = (MAIN_AUTO, SUB_AUTO_LOITER)
    AUTO_MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)
    AUTO_RTL = (MAIN_AUTO, SUB_AUTO_RTL)
    AUTO_LAND = (MAIN_AUTO, SUB_AUTO_LAND)
    OFFBOARD = (MAIN_OFFBOARD, 0)

    @property
    def main_mode(self) -> int:
        return self.value[0]

    @property
    def sub_mode(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return (self.sub_mode << 24) | (self.main_mode << 16)

    @property
    def px4_name(self) -> str:
        return self.name.replace("AUTO_", "AUTO.")

    @classmethod
    def from_name(cls, name: str) -> FlightMode:
        """A mode by PX4 name (``AUTO.LOITER``), enum name (``AUTO_LOITER``) or alias (``HOLD``)."""
        key = name.strip().upper().replace(".", "_").replace(" ", "_")
        key = _ALIASES.get(key, key)
        try:
            return cls[key]
        except KeyError:
            names = ", ".join(m.px4_name for m in cls)
            raise ValueError(f"unknown flight mode {name!r} (expected one of {names})") from None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        return cls.from_main_sub(main, sub)

    @classmethod
    def from_main_sub(cls, main_mode: int, sub_mode: int = 0) -> FlightMode:
        for m in cls:
            if m.main_mode == main_mode and (
                m.sub_mode == sub_mode or (m.main_mode != MAIN_AUTO and sub_mode == 0)
            ):
                return m
        raise ValueError(f"unsupported PX4 mode main={main_mode} sub={sub_mode}")


_ALIASES = {
    "HOLD": "AUTO_LOITER",
    "LOITER": "AUTO_LOITER",
    "MISSION": "AUTO_MISSION",
    "RTL": "AUTO_RTL",
    "RETURN": "AUTO_RTL",
    "LAND": "AUTO_LAND",
    "TAKEOFF": "AUTO_TAKEOFF",
    "POSITION": "POSCTL",
    "ALTITUDE": "ALTCTL",
    "READY": "AUTO_READY",
}


# PX4 flight modes: name → (main mode, sub mode) of the custom-mode union.
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "AUTO.READY": (4, 1),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.MISSION": (4, 4),
    "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6),
    "AUTO.FOLLOW_TARGET": (4, 8),
    "AUTO.PRECLAND": (4, 9),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
_MODE_BY_MAIN_SUB = {v: k for k, v in PX4_MODES.items()}


def px4_custom_mode(name: str) -> int:
    main, sub = PX4_MODES[name]
    return (sub << 24) | (main << 16)


def px4_mode_name(custom_mode: int) -> str | None:
    """The PX4 mode of a custom_mode (None if it is not one); main modes 1-3, 5-7 ignore the sub mode."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main != 4:
        sub = 0
    return _MODE_BY_MAIN_SUB.get((main, sub))
