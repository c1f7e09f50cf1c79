"""The built-in autopilot as an engine backend, in process.

System state:  the autopilot (estimator, controllers, commander, navigator, missions).
System input:  the block's samples (and the truth, when the user asks to fly on it).
System output: the motor commands per output channel, u ∈ [0, 1]; the autopilot's status and log columns.
Parameters:    the autopilot itself; ``truth``.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class BuiltinBackend:
    """Answers every block at once: the autopilot's update at the block's end time."""

    name = "builtin"

    def __init__(self, autopilot: Any, *, truth: bool = False) -> None:
        self.autopilot = autopilot
        self.truth = bool(truth)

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
        return self.autopilot.update(v.t_us, readings, v if self.truth else None)

    def log_values(self) -> tuple:
        ap = self.autopilot
        est, sp = ap.estimate, ap.setpoint
        return (est.p_ned_m, est.v_ned_m_s, est.q_nb_wxyz, sp[0:3], sp[3:6],
                ap.controller.thrust_N if ap.armed else 0.0, ap.mode.custom_mode, ap.landed_state)

    def close(self) -> None:
        pass
