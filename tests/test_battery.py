"""The battery model against closed-form solutions, and its input from the physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.battery import (
    LIPO_OCV_CELL_V,
    Battery,
    BatteryParams,
    BatterySpec,
    BatteryState,
    motor_power_W,
    spec_for_airframe,
)
from mavsitl.physics.model import Vehicle


def flat(v_cell: float = 4.0, **kw) -> BatterySpec:
    """A pack with a constant OCV, so that constant power means a constant current; it drains to empty
    (no PX4-SITL-style floor) unless told otherwise."""
    kw.setdefault("min_remaining", 0.0)
    return BatterySpec(ocv_soc=(0.0, 1.0), ocv_cell_V=(v_cell, v_cell), **kw)


@pytest.mark.parametrize("p_W", [0.0, 50.0, 230.0, 900.0])
def test_pack_current_solves_the_power_balance(p_W):
    b = Battery(BatterySpec(idle_current_A=0.0))
    i = b.pack_current_A(p_W)
    e, r = b.open_circuit_V(), b.spec.internal_resistance_ohm
    assert (e - r * i) * i == pytest.approx(p_W, rel=1e-12, abs=1e-9)
    assert i <= e / (2 * r)  # the physical (low-current) root


def test_zero_resistance_is_power_over_voltage_and_overdemand_is_clamped():
    b = Battery(flat(internal_resistance_ohm=0.0, idle_current_A=0.0))
    assert b.pack_current_A(240.0) == pytest.approx(240.0 / 12.0, rel=1e-15)
    b = Battery(flat(internal_resistance_ohm=0.1, idle_current_A=0.0))
    # E²/(4R) = 144/0.4 = 360 W is the most this pack delivers: at E/(2R) = 60 A.
    assert b.pack_current_A(1000.0) == pytest.approx(60.0)
    b.step(1.0, 1000.0)
    assert b.voltage_V == pytest.approx(6.0)


def test_constant_power_drains_linearly_with_ohmic_sag():
    spec = flat(internal_resistance_ohm=0.02, idle_current_A=0.5, capacity_mAh=5000.0)
    b = Battery(spec)
    p = 200.0
    e, r = 12.0, 0.02
    i_load = (e - math.sqrt(e * e - 4 * r * p)) / (2 * r)
    i = i_load + 0.5
    dt, n = 0.004, 150_000  # 600 s
    for _ in range(n):
        b.step(dt, p)
    t = dt * n
    assert b.current_A == pytest.approx(i, rel=1e-12)
    assert b.voltage_V == pytest.approx(e - r * i, rel=1e-12)
    assert b.consumed_mAh == pytest.approx(i * t / 3.6, rel=1e-9)
    assert b.remaining == pytest.approx(1.0 - i * t / 3.6 / 5000.0, rel=1e-9)
    assert b.time_remaining_s() == pytest.approx((5000.0 * 3.6 - i * t) / i, rel=1e-9)
    assert b.consumed_J == pytest.approx((e - r * i) * i * t, rel=1e-9)


def test_open_circuit_voltage_follows_the_lipo_curve():
    b = Battery(BatterySpec(cells=4, idle_current_A=0.0, initial_soc=0.5))
    assert b.open_circuit_V() == pytest.approx(4 * 3.82)
    assert b.open_circuit_V(1.0) == pytest.approx(4 * 4.20) and b.open_circuit_V(0.0) == pytest.approx(
        4 * 3.27
    )
    assert b.open_circuit_V(0.45) == pytest.approx(4 * (3.79 + 3.82) / 2)  # linear between breakpoints
    assert len(LIPO_OCV_CELL_V) == 13
    b.step(0.1, 0.0)
    assert b.cell_voltage_V == pytest.approx(3.82)


def test_charge_states_and_an_empty_pack():
    spec = flat(capacity_mAh=100.0, internal_resistance_ohm=0.0, idle_current_A=0.0)
    b = Battery(spec)
    assert b.charge_state == BatteryState.OK
    b.step(0.86 * 360.0 / 10.0, 120.0)  # 10 A for 86% of the capacity
    assert b.remaining == pytest.approx(0.14) and b.charge_state == BatteryState.LOW
    b.step(0.08 * 36.0, 120.0)
    assert b.charge_state == BatteryState.CRITICAL
    b.step(36.0, 120.0)
    assert b.remaining == 0.0 and b.charge_state == BatteryState.EMERGENCY and b.time_remaining_s() == 0.0


def test_spec_validation():
    with pytest.raises(ValueError, match="ocv_soc"):
        BatterySpec(ocv_soc=(0.0, 0.7, 0.5, 1.0), ocv_cell_V=(3.3, 3.7, 3.8, 4.2))
    with pytest.raises(ValueError, match="as many values"):
        BatterySpec(ocv_soc=(0.0, 1.0), ocv_cell_V=(3.3, 3.7, 4.2))
    with pytest.raises(ValueError, match="critical_remaining"):
        BatterySpec(low_remaining=0.05, critical_remaining=0.1)


def test_cells_from_the_airframe_voltage():
    assert spec_for_airframe(11.1).cells == 3
    assert spec_for_airframe(14.8).cells == 4
    assert spec_for_airframe(22.2).cells == 6


def test_parameters_change_the_pack_and_reject_bad_values():
    b = Battery(BatterySpec())
    reg = BatteryParams(b)
    assert reg.names() == ["BAT1_N_CELLS", "BAT1_CAPACITY", "BAT1_R_INTERNAL", "SIM_BAT_MIN_PCT"]
    # PX4 SITL's floor in percent: the pack's min_remaining as a fraction; out of 0..100 refused.
    assert reg.get("SIM_BAT_MIN_PCT") == pytest.approx(50.0)
    reg.set("SIM_BAT_MIN_PCT", 20.0)
    assert b.spec.min_remaining == pytest.approx(0.20)
    with pytest.raises(ValueError, match=r"SIM_BAT_MIN_PCT: expected 0\.\.100 %"):
        reg.set("SIM_BAT_MIN_PCT", 150.0)
    assert reg.get("BAT1_N_CELLS") == 3 and isinstance(reg.get("BAT1_N_CELLS"), int)
    b.step(360.0, 0.0)  # 0.5 A idle for 6 min: 50 mAh
    reg.set("BAT1_CAPACITY", 1000.0)
    assert b.remaining == pytest.approx(1.0 - 50.0 / 1000.0)
    with pytest.raises(ValueError, match="BAT1_CAPACITY"):
        reg.set("BAT1_CAPACITY", -5.0)
    with pytest.raises(ValueError, match="BAT1_N_CELLS"):
        reg.set("BAT1_N_CELLS", 20)
    assert reg.get("BAT1_CAPACITY") == 1000.0


def test_motor_power_from_the_physics_at_hover_matches_the_motor_equations():
    af = load_airframe("pelican")
    om0 = af.hover_rotor_speed_rad_s
    m = af.motor
    i = af.drag_coeff_N_m_s2 * om0**2 / m.torque_constant_N_m_A  # the current that holds Ω0 against drag
    v = m.back_emf_constant_V_s_rad * om0 + m.resistance_ohm * i
    expected = af.n_rotors * v * i
    full = Vehicle(af, level="full")
    full.reset()
    full.set_motor_commands(np.full(af.n_rotors, af.hover_command("full")))
    full.step(2000)  # 2 s: the motors settle at Ω0 (τ ≈ 0.1 s)
    assert full.omega_rad_s == pytest.approx(np.full(4, om0), rel=1e-3)
    assert motor_power_W(af, full) == pytest.approx(expected, rel=2e-3)
    # Level 'simple' has no motor electrics: the steady-state estimate gives the same power.
    simple = Vehicle(af, level="simple")
    simple.reset()
    simple.set_motor_commands(np.full(af.n_rotors, af.hover_command("simple")))
    simple.step(2000)
    assert motor_power_W(af, simple) == pytest.approx(expected, rel=2e-3)
    # The pelican hovers on ~21 A of motor current (5.2 A each): P/V of a 3S pack.
    assert expected / 11.1 == pytest.approx(4 * i * v / 11.1) and 4 * i == pytest.approx(20.7, abs=0.1)


def test_the_pack_stops_draining_at_its_floor_as_px4_sitls_simulated_battery():
    """Default floor 50 % (SIM_BAT_MIN_PCT): 10 A for longer than half the capacity stops exactly there;
    a pack that starts below its floor stays where it starts."""
    b = Battery(flat(capacity_mAh=100.0, internal_resistance_ohm=0.0, idle_current_A=0.0,
                     min_remaining=0.5))
    b.step(0.6 * 36.0, 120.0)  # 60 % of the charge asked for
    assert b.remaining == pytest.approx(0.5, abs=1e-15)
    b.step(100.0, 120.0)
    assert b.remaining == pytest.approx(0.5, abs=1e-15)
    assert b.current_A == pytest.approx(10.0)  # the load still flows: only the charge is held
    low = Battery(flat(capacity_mAh=100.0, initial_soc=0.2, min_remaining=0.5))
    low.step(10.0, 120.0)
    assert low.remaining == pytest.approx(0.2, abs=1e-15)
    assert BatterySpec().min_remaining == 0.5


@pytest.mark.parametrize("soc, u", [(1.0, 0.2), (0.3, 0.7), (0.05, 1.0)])
def test_the_bus_voltage_is_where_the_pack_and_the_kernels_motors_agree(soc, u):
    """V = E' − R·P(V)/V with P(V) from the kernel's own motor equations (derivatives at u·V), solved
    by bracketing: the closed form agrees to 1e-9 V, spin-up (Ω = 0) included."""
    from scipy.optimize import brentq

    from mavsitl.physics import kernel as K

    af = load_airframe("iris")
    veh = Vehicle(af)
    spec = spec_for_airframe(af.motor.max_voltage_V, initial_soc=soc, min_remaining=0.0)
    bat = Battery(spec)
    rng = np.random.default_rng(7)
    for omega in (np.zeros(af.n_rotors), rng.uniform(0.3, 0.9, af.n_rotors) * af.max_rotor_speed_rad_s):
        veh.reset(p_ned_m=(0.0, 0.0, -5.0), omega_rad_s=omega)
        rotor_u = np.full(af.n_rotors, u)
        rotor_u[1] = 0.0  # one idle motor
        powered = veh.A5[6].copy()

        def mismatch(v_bus: float, rotor_u: np.ndarray = rotor_u) -> float:
            inp = np.zeros_like(veh.inp)
            inp[: af.n_rotors] = rotor_u * v_bus
            xdot, aux = np.zeros_like(veh.x), np.zeros_like(veh.aux)
            K.derivatives(veh.x, inp, veh.P, veh.A5, xdot, aux)
            p_W = max(float(aux[7 + af.n_rotors]), 0.0)
            e = bat.open_circuit_V() - spec.internal_resistance_ohm * spec.idle_current_A
            return v_bus - (e - spec.internal_resistance_ohm * p_W / v_bus)

        expected = brentq(mismatch, 1e-3, af.motor.max_voltage_V * 1.5, xtol=1e-13)
        got = bat.bus_voltage_V(af.motor, rotor_u, veh.omega_rad_s, powered)
        assert got == pytest.approx(expected, abs=1e-9)


def test_the_iris_pack_is_its_files_and_a_scenario_or_override_replaces_fields():
    """An airframe's [battery] is its pack (the iris's, sized for the draw of Gazebo's motor constants);
    without one the cells follow v_max."""
    iris = load_airframe("iris")
    spec = spec_for_airframe(iris)
    assert (spec.cells, spec.capacity_mAh, spec.internal_resistance_ohm) == (3, 5100.0, 0.006)
    assert spec_for_airframe(iris, initial_soc=0.4).initial_soc == 0.4
    pelican = load_airframe("pelican")
    assert pelican.battery is None and spec_for_airframe(pelican) == spec_for_airframe(11.1)
