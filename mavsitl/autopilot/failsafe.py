"""The battery warning levels and the motor failure detector of the built-in autopilot (PX4's).

System state:  the latched battery warning level; per motor, when its telemetry started to look
               failed and the mask of motors found failed.
System input:  per tick a :class:`BatteryReading` (or None: no battery model, no battery failsafe) and
               an :class:`EscReading` (or None: no ESC telemetry, no motor failure detection), with the
               motor commands that produced it (the previous tick's u, per output channel).
System output: the warning level (MAV_BATTERY_CHARGE_STATE numbers) and the failed-motor mask
               (bit i = output channel i + 1, PX4's motor_failure_mask).
Parameters:    BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR; FD_ACT_EN, FD_ACT_MOT_THR, FD_ACT_MOT_C2T,
               FD_ACT_MOT_TOUT (:class:`~mavsitl.autopilot.params.AutopilotParams`).

Battery (PX4 lib/battery and commander batteryCheck): the level is the worst threshold the remaining
charge is below; while armed it only rises (a sagging pack that recovers under less load does not
clear a warning), while disarmed it follows the charge.

Motor failure (PX4 FailureDetector, the FD_ACT_* undercurrent check): a motor whose command is above
FD_ACT_MOT_THR and whose ESC current is below command × FD_ACT_MOT_C2T (A per unit command) for longer
than FD_ACT_MOT_TOUT is failed; the flag is latched until disarm. As in PX4, an ESC is judged only once
it has reported some current (ESCs without current telemetry are never flagged). At the MavSimple
level the vehicle has no motor electrics, so mavsitl's ESC telemetry has rotor speeds only; there the
check is the speed instead of the current: a rotor below SPEED_FAIL_FRACTION of the speed its command
asks for (u·Ω_max). That catches a motor that is off, but not a lost propeller (its motor turns at the
commanded speed); the current check at MavFull catches both. MavBase has no rotors to watch.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# MAV_BATTERY_CHARGE_STATE numbers (PX4's battery_status warnings + 1).
CHARGE_OK = 1
CHARGE_LOW = 2
CHARGE_CRITICAL = 3
CHARGE_EMERGENCY = 4

# mavsitl, MavSimple only: a rotor below this fraction of its commanded speed counts as failed. A first-
# order lag τ reaches half of a step in 0.7 τ, far inside FD_ACT_MOT_TOUT for any motor that flies.
SPEED_FAIL_FRACTION = 0.5


@dataclasses.dataclass(frozen=True, slots=True)
class BatteryReading:
    """What the autopilot's power module measures of the pack (PX4 battery_status)."""

    voltage_V: float
    current_A: float
    remaining: float  # 0..1


@dataclasses.dataclass(frozen=True, slots=True)
class EscReading:
    """ESC telemetry per output channel (PX4 order): current (None without motor electrics), rotor speed."""

    current_A: np.ndarray | None
    omega_rad_s: np.ndarray
    omega_max_rad_s: float


def warning_level(remaining: float, low: float, critical: float, emergency: float) -> int:
    if remaining < emergency:
        return CHARGE_EMERGENCY
    if remaining < critical:
        return CHARGE_CRITICAL
    if remaining < low:
        return CHARGE_LOW
    return CHARGE_OK


class BatteryMonitor:
    """The warning level of one pack, latched upwards while armed."""

    def __init__(self) -> None:
        self.level = CHARGE_OK
        self.level_at_arming = CHARGE_OK
        self._was_armed = False

    def update(self, reading: BatteryReading, armed: bool, params) -> int:
        p = params
        now = warning_level(reading.remaining, p.BAT_LOW_THR, p.BAT_CRIT_THR, p.BAT_EMERGEN_THR)
        if armed and not self._was_armed:
            self.level_at_arming = self.level
        self._was_armed = armed
        self.level = max(self.level, now) if armed else now
        return self.level


class MotorFailureDetector:
    """PX4's undercurrent check per motor (speed check at MavSimple), see the module docstring."""

    def __init__(self, n_motors: int) -> None:
        self.n = int(n_motors)
        self.failed_mask = 0
        # Python lists, not arrays: the check runs every 4 ms tick over 4-8 motors, where numpy's
        # per-call overhead (asarray, nan_to_num, masks) was most of a tick's failsafe cost.
        self._since_us = [-1] * self.n
        self._has_current = [False] * self.n

    def reset(self) -> None:
        self.failed_mask = 0
        self._since_us = [-1] * self.n
        self._has_current = [False] * self.n

    def update(self, t_us: int, esc: EscReading, command: np.ndarray, params) -> int:
        """New failures this tick, as a mask (the failures so far are in ``failed_mask``)."""
        n = self.n
        u_all = command.tolist() if hasattr(command, "tolist") else list(command)
        thr = params.FD_ACT_MOT_THR
        timeout_us = int(params.FD_ACT_MOT_TOUT) * 1000
        since, has_current = self._since_us, self._has_current
        by_current = esc.current_A is not None
        if by_current:
            cur = esc.current_A.tolist()
            c2t = params.FD_ACT_MOT_C2T
        else:
            om = esc.omega_rad_s.tolist()
            om_fail = SPEED_FAIL_FRACTION * esc.omega_max_rad_s
        new = 0
        n_u = len(u_all)
        for i in range(n):
            u = abs(u_all[i]) if i < n_u else 0.0
            if by_current:
                c = cur[i]
                if c > 1e-6:
                    has_current[i] = True
                # A NaN command compares False: never flagged, as nan_to_num's 0 was not.
                bad = u > thr and c < u * c2t and has_current[i]
            else:
                bad = u > thr and om[i] < om_fail * u
            if not bad:
                since[i] = -1
                continue
            if since[i] < 0:
                since[i] = t_us
            bit = 1 << i
            if t_us - since[i] > timeout_us and not self.failed_mask & bit:
                new |= bit
        self.failed_mask |= new
        return new
