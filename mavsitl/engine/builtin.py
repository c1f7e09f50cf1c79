"""The built-in autopilot as an engine backend, in process.

System state:  the autopilot (estimator, controllers, commander, navigator, missions).
System input:  the block's samples (and the truth, when the user asks to fly on it); what the vehicle's
               power module and ESCs would report: the battery (``engine.battery``: its voltage,
               current and remaining charge; none without a battery model) and, per output channel,
               the motor currents (MavFull only) and rotor speeds (MavFull and MavSimple; MavBase has
               no ESC telemetry).
System output: the motor commands per output channel, u ∈ [0, 1]; the autopilot's status and log columns.
Parameters:    the autopilot itself; ``truth``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mavsitl.autopilot.failsafe import BatteryReading, EscReading


class BuiltinBackend:
    """Answers every block at once: the autopilot's update at the block's end time."""

    name = "builtin"

    def __init__(self, autopilot: Any, *, truth: bool = False) -> None:
        self.autopilot = autopilot
        self.truth = bool(truth)
        # Rotor order → PX4's output channels, as the ESCs are numbered.
        self._chan = np.asarray(autopilot.airframe.channel_map, dtype=np.int64)
        self._omega_max_rad_s = float(autopilot.airframe.max_rotor_speed_rad_s)

    @property
    def armed(self) -> bool:
        return bool(self.autopilot.armed)

    @property
    def mode_name(self) -> str:
        return str(self.autopilot.mode.px4_name)

    @property
    def mission_item(self) -> int | None:
        ap = self.autopilot
        return int(ap.mission_current) if len(ap.mission) else None

    def ready(self, engine: Any) -> bool:
        return True

    def exchange(self, engine: Any, readings: Any) -> np.ndarray:
        v = engine.vehicle
        bat = engine.battery
        battery = None if bat is None else BatteryReading(float(bat.voltage_V), float(bat.current_A),
                                                          float(bat.remaining))
        return self.autopilot.update(v.t_us, readings, v if self.truth else None, battery=battery,
                                     esc=self._esc(v))

    def _esc(self, v: Any) -> EscReading | None:
        if v.level == "base":
            return None
        chan = self._chan
        # The magnitude: a rotor braked towards a lower command draws a reverse current for a while, which
        # an ESC reports as current flowing; taken as signed it reads as "too low" for the whole descent
        # (PX4's check is known for exactly that false alarm), while a dead motor reads 0 either way.
        current = np.abs(v.current_A[chan]) if v.level == "full" else None
        return EscReading(current, v.omega_rad_s[chan], self._omega_max_rad_s)

    def log_values(self) -> tuple:
        ap = self.autopilot
        est, sp = ap.estimate, ap.setpoint
        return (est.p_ned_m, est.v_ned_m_s, est.q_nb_wxyz, sp[0:3], sp[3:6],
                ap.controller.thrust_N if ap.armed else 0.0, ap.mode.custom_mode, ap.landed_state)

    def close(self) -> None:
        pass
