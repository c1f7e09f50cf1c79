"""MavBase / MavSimple / MavFull: a vehicle (or a batch of N) stepped by the compiled kernel.

System state:  see :mod:`mavsitl.physics.kernel` (NED position and velocity, quaternion FRD→NED,
               FRD body rates, rotor speeds, ground flags), exposed as named views.
System input:  ``set_motor_commands(u)``: normalized u ∈ [0, 1] per autopilot output channel, mapped
               through the airframe's channel→rotor map to the level's input (MavFull: v = u·v_max;
               MavSimple: Ω = u·Ω_max), with v_max replaced by the battery's voltage when it is lower
               (``set_supply_voltage``); or the level's raw input (``set_wrench``,
               ``set_rotor_speeds``, ``set_voltages``); the wind (``set_wind``) for the aerodynamics.
System output: truth (``p_ned_m``, ``v_ned_m_s``, ``a_ned_m_s2``, ``q_nb_wxyz``, ``w_frd_rad_s``,
               ``wdot_frd_rad_s2``, ``omega_rad_s``, ``current_A``, ``power_W``), contact events.
Parameters:    an :class:`~mavsitl.physics.airframe.Airframe`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from mavsitl.physics import kernel as K
from mavsitl.physics.airframe import Airframe

LEVELS = {"base": K.LEVEL_BASE, "simple": K.LEVEL_SIMPLE, "full": K.LEVEL_FULL}


class DivergenceError(RuntimeError):
    """The physics state became non-finite or left its physical limits; names the state."""


@dataclasses.dataclass(frozen=True, slots=True)
class ContactEvent:
    t_us: int
    speed_m_s: float
    crashed: bool


def pack_params(af: Airframe, level: str, *, max_speed_m_s: float = 500.0, max_rate_rad_s: float = 500.0,
                wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's flat parameter vector P and the 5×n matrix [A; spin]."""
    if level not in LEVELS:
        raise ValueError(f"unknown model level {level!r} (expected one of {', '.join(LEVELS)})")
    P = np.zeros(K.NP)
    J = np.asarray(af.inertia_kg_m2, dtype=float)
    P[K.P_MASS] = af.mass_kg
    P[K.P_G] = af.gravity_m_s2
    P[K.P_J:K.P_J + 9] = J.ravel()
    P[K.P_JINV:K.P_JINV + 9] = np.linalg.inv(J).ravel()
    P[K.P_IZZM] = af.rotor_inertia
    P[K.P_LEVEL] = LEVELS[level]
    P[K.P_R] = af.motor.resistance_ohm
    P[K.P_KM] = af.motor.torque_constant_N_m_A
    P[K.P_KE] = af.motor.back_emf_constant_V_s_rad
    P[K.P_VMAX] = af.motor.max_voltage_V
    P[K.P_D] = af.drag_coeff_N_m_s2
    P[K.P_OMEGA_MAX] = af.max_rotor_speed_rad_s
    P[K.P_LAG_TAU] = af.motor.lag_time_constant_s
    P[K.P_DRAG_LIN:K.P_DRAG_LIN + 3] = af.drag.linear_N_per_m_s
    P[K.P_DRAG_QUAD:K.P_DRAG_QUAD + 3] = af.drag.quadratic_N_per_m2_s2
    P[K.P_CRASH_SPEED] = af.ground.crash_speed_m_s
    P[K.P_MAX_SPEED] = max_speed_m_s
    P[K.P_MAX_RATE] = max_rate_rad_s
    P[K.P_WIND:K.P_WIND + 3] = wind_ned_m_s
    P[K.P_ROTOR_DRAG] = af.drag.rotor_N_s2_per_rad_m
    P[K.P_GE_HEIGHT] = af.ground.rotor_height_m
    # 1 where there is no ground effect keeps the kernel's division defined either way.
    P[K.P_GE_RADIUS] = af.rotor_radius_m if af.ground.rotor_height_m > 0.0 else 1.0
    n = af.n_rotors
    A5 = np.vstack([af.actuation_matrix, af.spin_signs[None, :], np.ones((1, n)), np.ones((1, n))])
    return P, np.ascontiguousarray(A5)


_STATE_NAMES = ["p_n", "p_e", "p_d", "v_n", "v_e", "v_d", "q_w", "q_x", "q_y", "q_z", "w_x", "w_y", "w_z"]


class Vehicle:
    """One vehicle. ``step(dt_us)`` advances it; the named properties are views of the state."""

    def __init__(self, airframe: Airframe, *, level: str | None = None, dt_us: int = 1000,
                 wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        if dt_us <= 0:
            raise ValueError(f"dt_us must be > 0, got {dt_us}")
        self.airframe = airframe
        self.level = level or airframe.model
        self.n = airframe.n_rotors
        self.dt_us = int(dt_us)
        self.P, self.A5 = pack_params(airframe, self.level, wind_ned_m_s=wind_ned_m_s)
        self.x = np.zeros(K.NX_BASE + self.n)
        self.inp = np.zeros(max(self.n, 5))
        self.aux = np.zeros(K.NAUX_BASE + self.n)
        self._status = np.zeros(1, dtype=np.int64)
        self._work = np.zeros((6, self.x.shape[0]))
        self._chan = airframe.channel_map
        self._omega_max = float(airframe.max_rotor_speed_rad_s)
        self._v_max = float(airframe.motor.max_voltage_V)
        self._supply_V = self._v_max
        # What u = 1 means at the supply voltage: the voltage (MavFull) or the rotor speed (the others).
        self._u_volts = self._supply_V
        self._u_omega = self._omega_max
        self._rotor_u = np.zeros(self.n)
        self._inp_rotors = self.inp[: self.n]  # a view: inp is only ever written in place
        self.t_us = 0
        self.events: list[ContactEvent] = []
        self.reset()

    # State -----------------------------------------------------------------------------------------

    def reset(self, *, p_ned_m=(0.0, 0.0, 0.0), v_ned_m_s=(0.0, 0.0, 0.0), q_nb_wxyz=(1.0, 0.0, 0.0, 0.0),
              w_frd_rad_s=(0.0, 0.0, 0.0), omega_rad_s: float | np.ndarray = 0.0, t_us: int = 0) -> None:
        x = self.x
        x[0:3] = p_ned_m
        x[3:6] = v_ned_m_s
        q = np.asarray(q_nb_wxyz, dtype=float)
        x[6:10] = q / np.linalg.norm(q)
        x[10:13] = w_frd_rad_s
        x[13:13 + self.n] = omega_rad_s
        on_ground = x[2] >= 0.0 and not np.any(x[3:6]) and not np.any(x[10:13])
        x[13 + self.n] = 1.0 if on_ground else 0.0
        x[14 + self.n] = 0.0
        if on_ground:
            x[2] = 0.0
        self.inp[:] = 0.0
        self._rotor_u[:] = 0.0
        self._commanded = False  # whether inp came from motor commands (the supply voltage rescales it)
        self.aux[:] = 0.0
        self.t_us = int(t_us)
        self.events.clear()

    @property
    def p_ned_m(self) -> np.ndarray:
        return self.x[0:3]

    @property
    def wind_ned_m_s(self) -> np.ndarray:
        """The air's velocity (NED, m/s) the drag acts against; a view, set with :meth:`set_wind`."""
        return self.P[K.P_WIND:K.P_WIND + 3]

    def set_wind(self, wind_ned_m_s: Any) -> None:
        # Called every block in wind: three scalar checks instead of numpy's on a 3-vector (~3x less).
        n, e, d = wind_ned_m_s
        if not (math.isfinite(n) and math.isfinite(e) and math.isfinite(d)):
            raise ValueError(f"set_wind: expected finite numbers, got {wind_ned_m_s!r}")
        P = self.P
        P[K.P_WIND] = n
        P[K.P_WIND + 1] = e
        P[K.P_WIND + 2] = d

    @property
    def v_ned_m_s(self) -> np.ndarray:
        return self.x[3:6]

    @property
    def q_nb_wxyz(self) -> np.ndarray:
        return self.x[6:10]

    @property
    def w_frd_rad_s(self) -> np.ndarray:
        return self.x[10:13]

    @property
    def omega_rad_s(self) -> np.ndarray:
        return self.x[13:13 + self.n]

    @property
    def on_ground(self) -> bool:
        return bool(self.x[13 + self.n] > 0.5)

    @property
    def crashed(self) -> bool:
        return bool(self.x[14 + self.n] > 0.5)

    @property
    def a_ned_m_s2(self) -> np.ndarray:
        """dv/dt at the end of the last step (kinematic acceleration, gravity included)."""
        return self.aux[0:3]

    @property
    def wdot_frd_rad_s2(self) -> np.ndarray:
        return self.aux[3:6]

    @property
    def current_A(self) -> np.ndarray:
        return self.aux[7:7 + self.n]

    @property
    def voltage_V(self) -> np.ndarray | None:
        """Armature voltages commanded (MavFull), clamped to [0, v_max] as the kernel applies them."""
        if self.level != "full":
            return None
        return np.clip(self.inp[: self.n], 0.0, self.P[K.P_VMAX])

    @property
    def power_W(self) -> float:
        return float(self.aux[7 + self.n])

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6

    # Inputs ----------------------------------------------------------------------------------------

    @property
    def rotor_u(self) -> np.ndarray:
        """The normalized commands in rotor order, clamped to [0, 1], as last set (a view: read only)."""
        return self._rotor_u

    @property
    def supply_voltage_V(self) -> float:
        """The voltage the ESCs are fed with (the battery's terminal voltage; v_max without one)."""
        return self._supply_V

    def set_supply_voltage(self, volts: float) -> None:
        """Feed the ESCs from ``volts`` (the battery's terminal voltage), which caps what a motor command
        can give: MavFull v_i = u_i·min(V, v_max); MavSimple and MavBase Ω_i = u_i·Ω_s(min(V, v_max)),
        Ω_s the motor's stationary speed at that voltage (eq. 31), so a sagging pack loses thrust at
        every level. Applies to the commands in force at once."""
        try:
            v = float(volts)
        except (TypeError, ValueError):
            v = math.nan
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"set_supply_voltage: expected a finite voltage >= 0 V, got {volts!r}")
        self._supply_V = v
        v_esc = min(v, self._v_max)
        self._u_volts = v_esc
        if self.level != "full":
            # Only the levels without motor electrics need the speed (numpy on a scalar: ~8 µs, which
            # MavFull, called every block while the pack sags, does not pay).
            self._u_omega = float(self.airframe.stationary_rotor_speed(v_esc))
        if self._commanded:
            self._apply_rotor_u()

    def set_motor_commands(self, u_channels: np.ndarray) -> None:
        """Normalized commands per autopilot output channel (PX4 order), each clamped to [0, 1]; a
        rotor whose channel is not given gets 0. u = 1 is the supply voltage (see set_supply_voltage)."""
        # Called once per 4 ms block: one kernel call for MavFull and MavSimple (the six ufuncs and
        # indexings it replaces were 5 % of a Simulator tick).
        u = np.asarray(u_channels, dtype=float)
        if self.level != "base" and u.ndim == 1:
            scale = self._u_volts if self.level == "full" else self._u_omega
            K.set_rotor_inputs(u, self._chan, self._rotor_u, scale, self._inp_rotors)
            self._commanded = True
            return
        u = u[: self.n]
        rotor_u = self._rotor_u
        if len(u) < self.n:
            rotor_u[:] = 0.0
        rotor_u[self._chan[: len(u)]] = u
        np.maximum(rotor_u, 0.0, out=rotor_u)  # NaN stays NaN, as with np.clip
        np.minimum(rotor_u, 1.0, out=rotor_u)
        self._apply_rotor_u()

    def _apply_rotor_u(self) -> None:
        rotor_u = self._rotor_u
        if self.level == "full":
            np.multiply(rotor_u, self._u_volts, out=self._inp_rotors)
        elif self.level == "simple":
            np.multiply(rotor_u, self._u_omega, out=self._inp_rotors)
        else:
            # The vehicle's own rotor rows (a fault may have changed them), an unpowered motor still.
            omega = rotor_u * self._u_omega * self.A5[6]
            # The rotors' momentum along body z (physical sign, see kernel): its gyroscopic torque
            # −ω × h acts at MavBase too when the wrench comes from motor commands.
            h_z = -self.airframe.rotor_inertia * float(self.A5[4] @ omega)
            self.set_wrench(*(self.A5[0:4] @ omega**2), h_rotor_z_N_m_s=h_z)
        self._commanded = True

    def set_voltages(self, voltage_V: np.ndarray) -> None:
        """Raw armature voltages (MavFull), clamped to [0, v_max] by the kernel; the supply voltage
        does not limit them (it limits motor commands)."""
        self._require("full")
        self.inp[: self.n] = voltage_V
        self._commanded = False

    def set_rotor_speeds(self, omega_rad_s: np.ndarray) -> None:
        self._require("simple")
        self.inp[: self.n] = omega_rad_s
        self._commanded = False

    def set_wrench(self, thrust_N: float, tau_x_N_m: float, tau_y_N_m: float, tau_z_N_m: float,
                   h_rotor_z_N_m_s: float = 0.0) -> None:
        self._require("base")
        self.inp[0:5] = (thrust_N, tau_x_N_m, tau_y_N_m, tau_z_N_m, h_rotor_z_N_m_s)
        self._commanded = False  # _apply_rotor_u sets it again after its own call

    def _require(self, level: str) -> None:
        if self.level != level:
            raise ValueError(f"this input is for the '{level}' model level; the vehicle runs '{self.level}'")

    # Stepping --------------------------------------------------------------------------------------

    def step(self, nsteps: int = 1) -> None:
        """Advance nsteps physics steps of dt_us with the input held; raises DivergenceError."""
        dt = self.dt_us * 1e-6
        remaining = nsteps
        while remaining > 0:
            taken = K.rk4_steps(self.x, self.inp, dt, remaining, self.P, self.A5, self.aux, self._work,
                                self._status)
            self.t_us += taken * self.dt_us
            remaining -= taken
            status = int(self._status[0])
            if status == K.STATUS_OK:
                continue
            if status == K.STATUS_DIVERGED:
                raise DivergenceError(self._divergence_message())
            self.events.append(ContactEvent(self.t_us, float(self.aux[6]), status == K.STATUS_CRASH))

    def _divergence_message(self) -> str:
        names = _STATE_NAMES + [f"omega[{i}]" for i in range(self.n)]
        # x has one more slot than names (x[13 + n], on_ground): zip stops at the last rotor speed
        bad = [n for n, v in zip(names, self.x, strict=False) if not math.isfinite(v)]
        if not bad:
            vmax, wmax = self.P[K.P_MAX_SPEED], self.P[K.P_MAX_RATE]
            bad = [n for n, v in zip(names[3:6], self.x[3:6], strict=True) if abs(v) > vmax]
            bad += [n for n, v in zip(names[10:13], self.x[10:13], strict=True) if abs(v) > wmax]
        return (f"physics diverged at t = {self.t_us * 1e-6:.6f} s: state {', '.join(bad) or 'quaternion'} "
                f"is non-finite or out of bounds (|v| ≤ {self.P[K.P_MAX_SPEED]:g} m/s, "
                f"|ω| ≤ {self.P[K.P_MAX_RATE]:g} rad/s); input {self.inp.tolist()}")


class VehicleBatch:
    """N vehicles of one airframe stepped together by the same kernel as :class:`Vehicle`."""

    def __init__(self, airframe: Airframe, n_vehicles: int, *, level: str | None = None,
                 dt_us: int = 1000) -> None:
        self.airframe = airframe
        self.level = level or airframe.model
        self.n = airframe.n_rotors
        self.dt_us = int(dt_us)
        self.P, self.A5 = pack_params(airframe, self.level)
        self.X = np.zeros((n_vehicles, K.NX_BASE + self.n))
        self.X[:, 6] = 1.0
        self.X[:, 13 + self.n] = 1.0
        self.INP = np.zeros((n_vehicles, max(self.n, 5)))
        self.AUX = np.zeros((n_vehicles, K.NAUX_BASE + self.n))
        self.STATUS = np.zeros(n_vehicles, dtype=np.int64)
        self._work = np.zeros((n_vehicles, 6, self.X.shape[1]))
        self.t_us = 0

    def step(self) -> np.ndarray:
        """One step for every vehicle; returns the per-vehicle STATUS_* codes."""
        K.rk4_step_batch(self.X, self.INP, self.dt_us * 1e-6, self.P, self.A5, self.AUX, self._work,
                         self.STATUS)
        self.t_us += self.dt_us
        return self.STATUS
