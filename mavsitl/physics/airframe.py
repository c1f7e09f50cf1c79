"""Airframe files: the vehicle's parameters as a frozen dataclass, loaded from TOML and validated.

A preset lives in ``mavsitl/airframes/<name>.toml``; a user passes a path to their own file just as
easily. Every field name carries its unit; every line of a preset carries its source in a comment.

Geometry and sign conventions (FRD body frame):

- ``[[rotors]]`` are listed in the airframe's own rotor order; ``channel_to_rotor[i]`` is the rotor
  driven by autopilot output channel i (PX4's Motor(i+1)), so PX4's motor numbering works unchanged.
- ``spin = "ccw"`` means counter-clockwise seen from above; its reaction torque yaws the nose right
  (+z FRD), as PX4's ``CA_ROTORi_KM > 0``.
- The actuation matrix in FRD maps squared rotor speeds to (T, τx, τy, τz) with T positive up along
  −z: for a rotor at (x, y), column (b, −y·b, x·b, ±d). The paper's Table 3 is written in a z-up frame
  (x forward, y left, z up); ``A_frd = diag(1, 1, −1, −1)·A_paper``.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path

import numpy as np

from mavsitl import config
from mavsitl.config import ConfigError, param
from mavsitl.physics.battery import BatterySpec

G_M_S2 = 9.80665  # standard gravity, as PX4's CONSTANTS_ONE_G

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class RotorSpec:
    position_frd_m: Vec3 = param(
        (0.0, 0.0, 0.0), unit="m", doc="rotor hub position from the centre of mass, FRD",
        check=config.all_finite(),
    )
    spin: str = param(unit="1", doc="'ccw' or 'cw', seen from above", check=config.one_of("ccw", "cw"))


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class MotorSpec:
    resistance_ohm: float = param(unit="ohm", doc="armature resistance R", check=config.positive())
    torque_constant_N_m_A: float = param(unit="N*m/A", doc="motor constant K_m", check=config.positive())
    back_emf_constant_V_s_rad: float = param(
        unit="V*s/rad", doc="electrical constant K_e", check=config.positive()
    )
    max_voltage_V: float = param(unit="V", doc="maximum armature voltage v_max", check=config.positive())
    lag_time_constant_s: float = param(
        0.0, unit="s", doc="MavSimple only: first-order lag of Ω towards u·Ω_max (0 = none)",
        check=config.non_negative(),
    )


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class BodyDrag:
    linear_N_per_m_s: Vec3 = param(
        (0.0, 0.0, 0.0), unit="N/(m/s)", doc="linear drag per body axis", check=config.all_non_negative()
    )
    quadratic_N_per_m2_s2: Vec3 = param(
        (0.0, 0.0, 0.0), unit="N/(m/s)^2", doc="quadratic drag per body axis", check=config.all_non_negative()
    )
    rotor_N_s2_per_rad_m: float = param(
        0.0, unit="N/((rad/s)*(m/s))",
        doc="rotor drag (H-force) per rotor, F = -k*|Omega|*v_air in the rotor plane "
            "(Gazebo's rotorDragCoefficient; 0 = none)",
        check=config.non_negative(),
    )


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class GroundSpec:
    crash_speed_m_s: float = param(
        3.0, unit="m/s", doc="a touchdown faster than this is a crash event", check=config.positive()
    )
    rotor_height_m: float = param(
        0.0, unit="m",
        doc="height of the rotor discs above the ground when the vehicle rests, for the ground effect "
            "(0 = no ground effect; needs propeller_length_m)",
        check=config.non_negative(),
    )


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Airframe:
    name: str = param(unit="1", doc="preset name")
    mass_kg: float = param(unit="kg", doc="total mass m_o", check=config.positive())
    inertia_kg_m2: Mat3 = param(unit="kg*m^2", doc="inertia tensor J about the centre of mass, FRD")
    thrust_coeff_N_s2: float = param(
        unit="N*s^2/rad^2", doc="rotor thrust constant b", check=config.positive()
    )
    drag_coeff_N_m_s2: float = param(
        unit="N*m*s^2/rad^2", doc="rotor drag constant d", check=config.positive()
    )
    motor: MotorSpec = param(unit="1", doc="DC motor parameters (eq. 31)")
    rotors: tuple[RotorSpec, ...] = param((), unit="1", doc="rotor geometry and spin, in rotor order")
    description: str = param("", unit="1", doc="one line for `mavsitl airframes`")
    source: str = param("", unit="1", doc="where the numbers come from")
    model: str = param(
        "full", unit="1", doc="default model level", check=config.one_of("base", "simple", "full")
    )
    rotor_inertia_kg_m2: float | None = param(
        None, unit="kg*m^2", doc="rotor moment of inertia I_zzm (or give the propeller's mass and length)",
        check=config.positive(),
    )
    propeller_mass_kg: float | None = param(
        None, unit="kg", doc="propeller mass m_p, for I_zzm = m_p l_p^2 / 12 (eq. 35)",
        check=config.positive(),
    )
    propeller_length_m: float | None = param(
        None, unit="m", doc="propeller length l_p (tip to tip), for eq. (35) and the ground effect's R",
        check=config.positive(),
    )
    actuation_matrix_frd: tuple[tuple[float, ...], ...] | None = param(
        None, unit="N*s^2 / N*m*s^2", doc="explicit 4×n A in FRD (overrides the one derived from rotors)"
    )
    channel_to_rotor: tuple[int, ...] | None = param(
        None, unit="1", doc="rotor index driven by autopilot output channel i (default: identity)"
    )
    gravity_m_s2: float = param(
        G_M_S2, unit="m/s^2", doc="gravitational acceleration of the world the airframe flies in",
        check=config.positive(),
    )
    drag: BodyDrag = param(BodyDrag(), unit="1", doc="aerodynamic body drag (off by default)")
    ground: GroundSpec = param(GroundSpec(), unit="1", doc="ground contact")
    battery: BatterySpec | None = param(
        None, unit="1", doc="the pack that feeds the motors (default: cells for v_max, the defaults)")

    def __post_init__(self) -> None:
        J = np.asarray(self.inertia_kg_m2, dtype=float)
        if not np.all(np.isfinite(J)) or not np.allclose(J, J.T, rtol=0, atol=1e-15):
            raise ValueError("field 'inertia_kg_m2': expected a finite symmetric 3×3 matrix")
        eig = np.linalg.eigvalsh(J)
        if eig.min() <= 1e-12 * max(eig.max(), 1e-30):
            raise ValueError(
                f"field 'inertia_kg_m2': expected a positive-definite (non-singular) matrix, "
                f"eigenvalues {eig.tolist()}"
            )
        if self.rotor_inertia_kg_m2 is None and (
            self.propeller_mass_kg is None or self.propeller_length_m is None
        ):
            raise ValueError(
                "field 'rotor_inertia_kg_m2': missing (give it, or both propeller_mass_kg and "
                "propeller_length_m for eq. 35)"
            )
        if self.actuation_matrix_frd is None:
            if len(self.rotors) < 4:
                raise ValueError(
                    f"field 'rotors': expected at least 4 rotors (or actuation_matrix_frd), "
                    f"got {len(self.rotors)}"
                )
        else:
            rows = self.actuation_matrix_frd
            if len(rows) != 4 or len({len(r) for r in rows}) != 1 or len(rows[0]) < 4:
                raise ValueError("field 'actuation_matrix_frd': expected 4 rows of n >= 4 numbers each")
            if self.rotors and len(self.rotors) != len(rows[0]):
                raise ValueError(
                    f"field 'actuation_matrix_frd': has {len(rows[0])} columns but {len(self.rotors)} rotors"
                )
            if not np.all(np.isfinite(np.asarray(rows, dtype=float))):
                raise ValueError("field 'actuation_matrix_frd': expected finite numbers")
        if self.ground.rotor_height_m > 0.0 and self.propeller_length_m is None:
            raise ValueError(
                "field 'ground.rotor_height_m': the ground effect needs the rotor radius; give "
                "propeller_length_m (or set rotor_height_m = 0 for no ground effect)"
            )
        A = self.actuation_matrix
        if np.linalg.matrix_rank(A / np.abs(A).max(axis=1, keepdims=True)) < 4:
            raise ValueError(
                "field 'actuation_matrix_frd': the actuation matrix is rank-deficient (rank < 4): "
                "thrust, roll, pitch and yaw cannot all be controlled"
            )
        n = A.shape[1]
        if self.channel_to_rotor is not None:
            if sorted(self.channel_to_rotor) != list(range(n)):
                raise ValueError(
                    f"field 'channel_to_rotor': expected a permutation of 0..{n - 1}, "
                    f"got {list(self.channel_to_rotor)}"
                )

    # Derived quantities ----------------------------------------------------------------------------

    @property
    def n_rotors(self) -> int:
        if self.actuation_matrix_frd is not None:
            return len(self.actuation_matrix_frd[0])
        return len(self.rotors)

    @property
    def actuation_matrix(self) -> np.ndarray:
        """A (4×n) in FRD: [T, τx, τy, τz] = A·Ω²."""
        if self.actuation_matrix_frd is not None:
            return np.array(self.actuation_matrix_frd, dtype=float)
        b, d = self.thrust_coeff_N_s2, self.drag_coeff_N_m_s2
        cols = []
        for r in self.rotors:
            x, y, _ = r.position_frd_m
            cols.append((b, -y * b, x * b, d if r.spin == "ccw" else -d))
        return np.array(cols, dtype=float).T

    @property
    def spin_signs(self) -> np.ndarray:
        """+1 for a CCW rotor (seen from above), −1 for CW: sign of A's yaw row (eq. 30, FRD)."""
        return np.sign(self.actuation_matrix[3])

    @property
    def rotor_inertia(self) -> float:
        """I_zzm, given or from eq. (35)."""
        if self.rotor_inertia_kg_m2 is not None:
            return self.rotor_inertia_kg_m2
        assert self.propeller_mass_kg is not None and self.propeller_length_m is not None
        return self.propeller_mass_kg * self.propeller_length_m**2 / 12.0

    @property
    def rotor_radius_m(self) -> float | None:
        """R = l_p / 2, if the propeller's length is given."""
        return None if self.propeller_length_m is None else self.propeller_length_m / 2.0

    @property
    def channel_map(self) -> np.ndarray:
        if self.channel_to_rotor is None:
            return np.arange(self.n_rotors)
        return np.array(self.channel_to_rotor, dtype=int)

    @property
    def max_rotor_speed_rad_s(self) -> float:
        """Ω_max: the stationary state of eq. (31) at v_max, the positive root of
        d·Ω² + (K_m K_e / R)·Ω − (K_m / R)·v_max = 0 (eq. 34)."""
        return self.stationary_rotor_speed(self.motor.max_voltage_V)

    def stationary_rotor_speed(self, voltage_V: float | np.ndarray) -> float | np.ndarray:
        m, d = self.motor, self.drag_coeff_N_m_s2
        a1 = m.torque_constant_N_m_A * m.back_emf_constant_V_s_rad / m.resistance_ohm
        c = m.torque_constant_N_m_A / m.resistance_ohm * np.asarray(voltage_V, dtype=float)
        return (-a1 + np.sqrt(a1 * a1 + 4 * d * c)) / (2 * d)

    def stationary_voltage(self, omega_rad_s: float | np.ndarray) -> float | np.ndarray:
        """v = K_e·Ω + R·d·Ω²/K_m: the voltage that holds Ω in steady state."""
        m = self.motor
        om = np.asarray(omega_rad_s, dtype=float)
        return (m.back_emf_constant_V_s_rad * om
                + m.resistance_ohm * self.drag_coeff_N_m_s2 * om**2 / m.torque_constant_N_m_A)

    @property
    def weight_N(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Ω_0 with all rotors equal: Σ b_i Ω_0² = m·g."""
        return float(np.sqrt(self.weight_N / self.actuation_matrix[0].sum()))

    @property
    def thrust_to_weight(self) -> float:
        return float(self.actuation_matrix[0].sum() * self.max_rotor_speed_rad_s**2 / self.weight_N)

    def hover_command(self, level: str | None = None) -> float:
        """The normalized command u that hovers, for the given model level (default: the airframe's)."""
        level = level or self.model
        om0 = self.hover_rotor_speed_rad_s
        if level == "full":
            return float(self.stationary_voltage(om0) / self.motor.max_voltage_V)
        return om0 / self.max_rotor_speed_rad_s

    def summary(self) -> dict:
        return {
            "name": self.name,
            "description": self.description,
            "rotors": self.n_rotors,
            "mass_kg": self.mass_kg,
            "hover_rotor_speed_rad_s": round(self.hover_rotor_speed_rad_s, 4),
            "max_rotor_speed_rad_s": round(float(self.max_rotor_speed_rad_s), 4),
            "hover_command": round(self.hover_command(), 4),
            "thrust_to_weight": round(self.thrust_to_weight, 3),
            "model": self.model,
        }


def preset_names() -> list[str]:
    pkg = resources.files("mavsitl.airframes")
    return sorted(p.name.removesuffix(".toml") for p in pkg.iterdir() if p.name.endswith(".toml"))


def airframe_path(name_or_path: str | Path) -> Path:
    """The TOML file of a preset name or a path (the file may carry a [sensors] table too)."""
    s = str(name_or_path)
    if s in preset_names():
        return Path(str(resources.files("mavsitl.airframes") / f"{s}.toml"))
    return Path(s)


def load_airframe(name_or_path: str | Path) -> Airframe:
    """A preset by name (``pelican``) or an airframe TOML file by path."""
    s = str(name_or_path)
    if s in preset_names():
        ref = resources.files("mavsitl.airframes") / f"{s}.toml"
        with resources.as_file(ref) as p:
            return _load_file(p, display=f"{s}.toml")
    if not s:
        raise ConfigError(f"airframe '': expected a preset ({', '.join(preset_names())}) or a TOML file")
    p = Path(s)
    problem = config.file_problem(p)
    if problem is not None and p.suffix != ".toml":
        # Neither a preset nor a file: the name was most likely meant as a preset.
        raise ConfigError(
            f"unknown airframe '{s}': not a preset ({', '.join(preset_names())}) and "
            f"{'no such file' if problem == 'file not found' else f'not an airframe file ({problem})'}")
    return _load_file(p, display=str(p))


def _load_file(path: Path, display: str) -> Airframe:
    table = config.load_toml(path)
    # A [sensors] table configures this airframe's sensor suite; mavsitl.sensors reads and checks it.
    table.pop("sensors", None)
    battery = table.get("battery")
    motor = table.get("motor")
    if isinstance(battery, dict) and "cells" not in battery and isinstance(motor, dict):
        # As spec_for_airframe: the cells whose nominal voltage is the motors' v_max.
        from mavsitl.physics.battery import cells_for_voltage

        vmax = motor.get("max_voltage_V")
        if isinstance(vmax, int | float) and vmax > 0:
            table["battery"] = {"cells": cells_for_voltage(vmax), **battery}
    try:
        return config.build(Airframe, table, file=display)
    except ConfigError as exc:
        # load_toml names the real path; build names the display name.
        raise ConfigError(str(exc)) from None
