"""A LiPo battery pack fed by the motors' electrical power: charge, voltage sag, remaining %.

System state:  charge drawn ``consumed_C`` (coulombs) and energy drawn ``consumed_J``.
System input:  the electrical power the ESCs deliver to the motors ``load_power_W`` (the physics'
               Σ v_i·i_i, or an estimate of it for the levels without motor electrics, see
               :func:`motor_power_W`) plus a constant avionics current ``idle_current_A``.
System output: terminal voltage ``voltage_V`` = n_cells · OCV(soc) − R_pack · I, pack current
               ``current_A`` (A, positive = discharge), remaining charge fraction ``remaining``
               (coulomb counting, 0..1), per-cell voltage, estimated time to empty.
Parameters:    :class:`BatterySpec` (cells, capacity in mAh, pack internal resistance in Ω, the
               open-circuit-voltage curve per cell).

The ESCs are ideal DC-DC converters: the battery delivers the motors' power at its own terminal
voltage, so the pack current solves ``P = (E − R·I)·I`` (E = open-circuit voltage),
``I = (E − sqrt(E² − 4·R·P)) / (2R)``, the root that tends to P/E for R → 0. A demand above the
pack's maximum power E²/(4R) is clamped there (the current at which the terminal voltage is E/2).

The OCV curve is a typical LiPo cell at low discharge rate (4.20 V full, 3.82 V at half charge,
3.27 V empty), the shape that PX4's voltage-based estimate assumes between BAT1_V_EMPTY and
BAT1_V_CHARGED; it is a parameter, and a pack from a data sheet replaces it.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from typing import Any

import numpy as np

from mavsitl import config
from mavsitl.config import param

# A typical LiPo cell's open-circuit voltage over its state of charge (0..1).
LIPO_OCV_SOC = (0.0, 0.05, 0.10, 0.15, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.0)
LIPO_OCV_CELL_V = (3.27, 3.61, 3.69, 3.71, 3.73, 3.77, 3.79, 3.82, 3.87, 3.92, 3.97, 4.06, 4.20)
NOMINAL_CELL_V = 3.7


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class BatterySpec:
    cells: int = param(
        3,
        unit="1",
        doc="cells in series (PX4 BAT1_N_CELLS)",
        check=config.Check(lambda v: 1 <= v <= 14, "an integer in [1, 14]"),
    )
    capacity_mAh: float = param(
        5000.0, unit="mAh", doc="rated capacity (PX4 BAT1_CAPACITY)", check=config.positive()
    )
    internal_resistance_ohm: float = param(
        0.018, unit="ohm", doc="pack internal resistance (PX4 BAT1_R_INTERNAL)", check=config.non_negative()
    )
    idle_current_A: float = param(
        0.5, unit="A", doc="avionics current drawn at all times", check=config.non_negative()
    )
    initial_soc: float = param(
        1.0, unit="1", doc="state of charge at start (fraction of capacity)", check=config.in_range(0.0, 1.0)
    )
    ocv_soc: tuple[float, ...] = param(
        LIPO_OCV_SOC, unit="1", doc="state-of-charge breakpoints, ascending 0..1"
    )
    ocv_cell_V: tuple[float, ...] = param(
        LIPO_OCV_CELL_V, unit="V", doc="open-circuit cell voltage at ocv_soc"
    )
    low_remaining: float = param(
        0.15,
        unit="1",
        doc="remaining fraction below which the state is LOW (PX4 BAT_LOW_THR)",
        check=config.in_range(0.0, 1.0),
    )
    min_remaining: float = param(
        0.5,
        unit="1",
        doc="the pack stops draining at this fraction, as PX4 SITL's simulated battery (SIM_BAT_MIN_PCT "
            "50 %), so a long session does not end in an empty pack; 0: it drains to empty",
        check=config.in_range(0.0, 1.0),
    )
    critical_remaining: float = param(
        0.07,
        unit="1",
        doc="remaining fraction below which the state is CRITICAL (PX4 BAT_CRIT_THR)",
        check=config.in_range(0.0, 1.0),
    )

    def __post_init__(self) -> None:
        s, v = self.ocv_soc, self.ocv_cell_V
        if len(s) != len(v) or len(s) < 2:
            raise ValueError("field 'ocv_cell_V': expected as many values as ocv_soc (at least 2)")
        if s[0] != 0.0 or s[-1] != 1.0 or any(b <= a for a, b in zip(s, s[1:], strict=False)):
            raise ValueError("field 'ocv_soc': expected ascending values from 0 to 1")
        if any(b < a for a, b in zip(v, v[1:], strict=False)) or v[0] <= 0:
            raise ValueError("field 'ocv_cell_V': expected positive voltages, non-decreasing with ocv_soc")
        if self.critical_remaining > self.low_remaining:
            raise ValueError("field 'critical_remaining': expected <= low_remaining")

    @property
    def capacity_C(self) -> float:
        return self.capacity_mAh * 3.6

    @property
    def full_cell_V(self) -> float:
        return self.ocv_cell_V[-1]

    @property
    def empty_cell_V(self) -> float:
        return self.ocv_cell_V[0]


def cells_for_voltage(max_voltage_V: float) -> int:
    """The cells whose nominal voltage is ``max_voltage_V`` (11.1 V → 3S)."""
    return max(1, min(14, round(max_voltage_V / NOMINAL_CELL_V)))


def spec_for_airframe(airframe_or_max_voltage_V: Any, **overrides) -> BatterySpec:
    """The airframe's own pack (its file's ``[battery]``), else one whose nominal voltage matches its
    v_max (11.1 V → 3S) with the defaults; ``overrides`` replace fields. A number is taken as v_max."""
    own = getattr(airframe_or_max_voltage_V, "battery", None)
    if own is not None:
        return dataclasses.replace(own, **overrides) if overrides else own
    v = airframe_or_max_voltage_V
    vmax = float(v if isinstance(v, int | float) else v.motor.max_voltage_V)
    return BatterySpec(cells=cells_for_voltage(vmax), **overrides)


class BatteryState:
    """MAV_BATTERY_CHARGE_STATE values (the numbers of the MAVLink enum)."""

    OK = 1
    LOW = 2
    CRITICAL = 3
    EMERGENCY = 4
    FAILED = 5


class Battery:
    """The pack's state, stepped with the load power over a time step."""

    def __init__(self, spec: BatterySpec) -> None:
        self.spec = spec
        self.consumed_C = (1.0 - spec.initial_soc) * spec.capacity_C
        self.consumed_J = 0.0
        self._tables(spec)
        self.current_A = spec.idle_current_A
        self._ocv_V = self.open_circuit_V()
        self.voltage_V = self._ocv_V - spec.internal_resistance_ohm * self.current_A

    def set_spec(self, spec: BatterySpec) -> None:
        """Change capacity, cells or resistance mid-run (parameter set); the drawn charge is kept."""
        self.spec = spec
        self._tables(spec)
        self._ocv_V = self.open_circuit_V()

    def _tables(self, spec: BatterySpec) -> None:
        # What step() reads every 4 ms block, as floats (the spec's properties each time cost ~15 % of
        # the battery's share of a tick).
        self._xs = tuple(float(x) for x in spec.ocv_soc)
        self._ys = tuple(float(y) for y in spec.ocv_cell_V)
        self._capacity_C = spec.capacity_C
        self._floor_C = (1.0 - spec.min_remaining) * spec.capacity_C

    @property
    def soc(self) -> float:
        """The state of charge, 0..1 (clamped: an over-drawn pack reads 0)."""
        return min(1.0, max(0.0, 1.0 - self.consumed_C / self._capacity_C))

    @property
    def remaining(self) -> float:
        return self.soc

    @property
    def consumed_mAh(self) -> float:
        return self.consumed_C / 3.6

    @property
    def cell_voltage_V(self) -> float:
        return self.voltage_V / self.spec.cells

    @property
    def charge_state(self) -> int:
        r = self.remaining
        if r <= 0.0:
            return BatteryState.EMERGENCY
        if r < self.spec.critical_remaining:
            return BatteryState.CRITICAL
        if r < self.spec.low_remaining:
            return BatteryState.LOW
        return BatteryState.OK

    def time_remaining_s(self) -> float:
        """Time to empty at the present current (inf when no current flows)."""
        if self.current_A <= 0.0:
            return math.inf
        return (self.spec.capacity_C - self.consumed_C) / self.current_A if self.soc > 0 else 0.0

    def open_circuit_V(self, soc: float | None = None) -> float:
        s = self.soc if soc is None else soc
        return self.spec.cells * self._ocv_cell_V(s)

    def _ocv_cell_V(self, soc: float) -> float:
        """np.interp(soc, ocv_soc, ocv_cell_V), the same arithmetic, without converting the tables on
        every call (that conversion was ~10 µs, twice per 4 ms block, a third of a mission's block)."""
        xs, ys = self._xs, self._ys
        if soc <= xs[0]:
            return ys[0]
        if soc >= xs[-1]:
            return ys[-1]
        j = bisect.bisect_right(xs, soc) - 1
        slope = (ys[j + 1] - ys[j]) / (xs[j + 1] - xs[j])
        return slope * (soc - xs[j]) + ys[j]

    def pack_current_A(self, load_power_W: float) -> float:
        """The pack current that delivers ``load_power_W`` plus the idle current at this charge."""
        return self._current_A(self.open_circuit_V(), load_power_W)

    def _current_A(self, e: float, load_power_W: float) -> float:
        sp = self.spec
        r = sp.internal_resistance_ohm
        p = load_power_W if load_power_W > 0.0 else 0.0  # ideal ESCs do not regenerate into the pack
        if r <= 0.0:
            i_load = p / e
        else:
            disc = e * e - 4.0 * r * p
            # Above E²/(4R) the pack cannot deliver: clamp at its maximum-power current.
            i_load = e / (2.0 * r) if disc <= 0.0 else (e - math.sqrt(disc)) / (2.0 * r)
        return i_load + sp.idle_current_A

    def step(self, dt_s: float, load_power_W: float) -> None:
        """Advance by ``dt_s`` with the motors drawing ``load_power_W`` (current held over the step)."""
        sp = self.spec
        soc = min(1.0, max(0.0, 1.0 - self.consumed_C / self._capacity_C))  # self.soc, inlined
        e = sp.cells * self._ocv_cell_V(soc)  # once: the charge drawn changes only below
        self._ocv_V = e  # for bus_voltage_V in the same block (a block's drain moves it by ~1e-6)
        i = self._current_A(e, load_power_W)
        v = e - sp.internal_resistance_ohm * i
        self.current_A = i
        self.voltage_V = v if v > 0.0 else 0.0
        # The floor holds the charge where it is, also a pack that starts below it.
        floor_C = self._floor_C
        if self.consumed_C < floor_C:
            self.consumed_C = min(self.consumed_C + i * dt_s, floor_C)
        self.consumed_J += self.voltage_V * i * dt_s

    def bus_voltage_V(self, motor: Any, rotor_u: np.ndarray, omega_rad_s: np.ndarray,
                      powered: np.ndarray) -> float:
        """The terminal voltage at which this pack and the MavFull motors it feeds agree, for the
        commands and rotor speeds at the start of a block (the ESCs give motor i the voltage u_i·V).

        Motor i draws i_i = (u_i·V − K_e·Ω_i)/R_m, so the motors' power is P(V) = a·V² − b·V with
        a = Σ u_i²/R_m and b = Σ u_i·K_e·Ω_i/R_m over the powered motors; the pack gives
        V = E' − R·P/V (E' its open-circuit voltage less the idle current's drop), whose root is
        V = (E' + R·b)/(1 + R·a). Solved here rather than fed back from the last block's power: a motor
        at stall draws V/R_m, and the one-block lag of that loop rang between E and E/2 at every spin-up.
        """
        sp = self.spec
        r = sp.internal_resistance_ohm
        e = self._ocv_V - r * sp.idle_current_A
        # Python floats over the 4-8 motors: numpy's per-call cost on arrays this small was most of it.
        a = b = 0.0
        for u, om, on in zip(rotor_u.tolist(), omega_rad_s.tolist(), powered.tolist(), strict=True):
            if on > 0.5:
                a += u * u
                b += u * om
        a /= motor.resistance_ohm
        b *= motor.back_emf_constant_V_s_rad / motor.resistance_ohm
        v = (e + r * b) / (1.0 + r * a)
        # Ideal ESCs do not regenerate: a net braking load draws nothing from the pack.
        if v * (a * v - b) < 0.0:
            v = e
        return v if v > 0.0 else 0.0


def motor_power_W(airframe, vehicle) -> float:
    """The motors' electrical power: the physics' Σ v·i at level 'full', else its steady-state estimate.

    Levels 'simple' and 'base' have no motor electrics; with the airframe's motor constants each rotor
    at speed Ω draws i = d·Ω²/K_m (the current that balances the rotor's drag torque) at the voltage
    v = K_e·Ω + R·i that holds Ω, so the battery still drains as a MavFull vehicle's would.
    """
    if vehicle.level == "full":
        return float(vehicle.power_W)
    om = np.abs(np.asarray(vehicle.omega_rad_s, dtype=float))
    m = airframe.motor
    if m is None:
        return 0.0
    i = airframe.drag_coeff_N_m_s2 * om * om / m.torque_constant_N_m_A
    v = m.back_emf_constant_V_s_rad * om + m.resistance_ohm * i
    return float(np.sum(v * i))


class BatteryParams:
    """The pack's PX4 parameters (BAT1_*) as a registry for the parameter protocol."""

    _FIELDS = {
        "BAT1_N_CELLS": ("cells", int),
        "BAT1_CAPACITY": ("capacity_mAh", float),
        "BAT1_R_INTERNAL": ("internal_resistance_ohm", float),
        # PX4 SITL's simulated battery floor, in percent as PX4's parameter.
        "SIM_BAT_MIN_PCT": ("min_remaining", float),
    }
    _SCALE = {"SIM_BAT_MIN_PCT": 100.0}

    def __init__(self, battery: Battery) -> None:
        self.battery = battery

    def names(self) -> list[str]:
        return list(self._FIELDS)

    def get(self, name: str) -> float | int:
        field, _ = self._FIELDS[name]
        return getattr(self.battery.spec, field) * self._SCALE.get(name, 1)

    def set(self, name: str, value: float | int) -> float | int:
        field, tp = self._FIELDS[name]
        v = tp(value)
        if name == "SIM_BAT_MIN_PCT" and not 0.0 <= v <= 100.0:
            raise ValueError(f"{name}: expected 0..100 %, got {value!r}")
        try:
            spec = config.build(
                BatterySpec, {**_spec_table(self.battery.spec), field: v / self._SCALE.get(name, 1)},
                file="parameter", prefix=""
            )
        except config.ConfigError as exc:
            raise ValueError(f"{name}: {str(exc).split(': ', 2)[-1]}") from None
        self.battery.set_spec(spec)
        return v


def _spec_table(spec: BatterySpec) -> dict:
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}
