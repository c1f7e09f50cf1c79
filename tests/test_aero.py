"""Aerodynamics against closed forms: the hover trim in a steady wind (body drag + rotor drag), the
rotor drag against Gazebo's formula, the ground effect against Cheeseman & Bennett, and the battery's
supply voltage limiting the motors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import fsolve

from mavsitl import frames
from mavsitl.physics import kernel as K
from mavsitl.physics.airframe import BodyDrag, load_airframe
from mavsitl.physics.model import Vehicle, pack_params


def _kernel_accel(af, level, x, inp, wind=(0.0, 0.0, 0.0), P=None, A5=None):
    if P is None:
        P, A5 = pack_params(af, level, wind_ned_m_s=wind)
    n = af.n_rotors
    xdot = np.zeros_like(x)
    K.derivatives(x, inp, P, A5, xdot, np.zeros(K.NAUX_BASE + n))
    return xdot


def _state(af, *, p_d=-50.0, q=(1.0, 0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), omega=0.0):
    x = np.zeros(K.NX_BASE + af.n_rotors)
    x[2] = p_d
    x[3:6] = v
    x[6:10] = q
    x[13:13 + af.n_rotors] = omega
    return x


# --- (a) hover tilt in a steady wind ---------------------------------------------------------------


def hover_trim(af, wind_n_m_s: float) -> tuple[float, float]:
    """(pitch θ, rotor speed Ω) holding the vehicle still in a horizontal wind along north, from the
    model's equations written out here (not the kernel's code): equal rotors, yaw 0, v_air = −wind.
    Body axes: v_b = R_y(θ)ᵀ v_air = (−w cos θ, 0, −w sin θ); body drag −q_i|v_bi|v_bi per axis;
    rotor drag −k·nΩ·v_bx along x; thrust Σb·Ω² along −z. North and down forces balance m·g."""
    m, g, n = af.mass_kg, af.gravity_m_s2, af.n_rotors
    qx, _qy, qz = af.drag.quadratic_N_per_m2_s2
    lx, _ly, lz = af.drag.linear_N_per_m_s
    k = af.drag.rotor_N_s2_per_rad_m
    b_sum = af.actuation_matrix[0].sum()

    def residual(z):
        th, om = z
        c, s = math.cos(th), math.sin(th)
        vbx, vbz = -wind_n_m_s * c, -wind_n_m_s * s
        fbx = -(lx * vbx + qx * abs(vbx) * vbx) - k * n * om * vbx
        fbz = -b_sum * om * om - (lz * vbz + qz * abs(vbz) * vbz)
        north = c * fbx + s * fbz
        down = -s * fbx + c * fbz + m * g
        return [north / (m * g), down / (m * g)]

    th, om = fsolve(residual, [0.0, af.hover_rotor_speed_rad_s], xtol=1e-12)
    assert np.max(np.abs(residual([th, om]))) < 1e-12
    return float(th), float(om)


def _pitch_q(theta: float) -> np.ndarray:
    return np.array([math.cos(theta / 2), 0.0, math.sin(theta / 2), 0.0])


@pytest.mark.parametrize("level", ["simple", "base"])
def test_the_kernel_is_at_rest_at_the_analytic_hover_trim(preset, level):
    """At the trim (θ, Ω) of hover_trim the kernel's translational acceleration is ~0 (< 1e-9 m/s²);
    a tilt 1 % off gives a north acceleration of about g·0.01·θ, which is seen (> 30 % of it).
    MavBase takes its rotor drag from the thrust (Σ|Ω| = n·sqrt(T/Σb)), so it trims the same."""
    af = preset
    wind = 5.0
    th, om = hover_trim(af, wind)
    assert abs(math.degrees(th)) > 3.0  # the drag is real: several degrees of tilt at 5 m/s
    inp = np.zeros(max(af.n_rotors, 5))
    if level == "simple":
        inp[:af.n_rotors] = om
    else:
        inp[0] = af.actuation_matrix[0].sum() * om * om
    for scale, lo, hi in ((1.0, 0.0, 1e-9), (1.01, 0.3, 10.0), (0.99, 0.3, 10.0)):
        x = _state(af, q=_pitch_q(th * scale), omega=om)
        a = _kernel_accel(af, level, x, inp, wind=(wind, 0.0, 0.0))[3:6]
        expect = af.gravity_m_s2 * abs(th) * 0.01
        if scale == 1.0:
            assert np.max(np.abs(a)) < hi
        else:
            assert lo * expect < abs(a[0]) < hi * expect


def test_iris_holding_position_in_a_steady_wind_tilts_as_the_trim():
    """The built-in autopilot holds the iris at 10 m in a 5 m/s wind from the south (the air moves
    north); the mean tilt over 15 s of steady hold equals the analytic trim's within 1 %."""
    from mavsitl.engine.simulator import Simulator

    af = load_airframe("iris")
    wind = 5.0
    th, _ = hover_trim(af, wind)  # wind along +north
    sim = Simulator.from_options(airframe="iris", seed=5, log_rate_hz=0,
                                 wind={"speed_m_s": wind, "from_deg": 180.0})
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=60_000_000)
    ap.takeoff(10.0)
    ap.arm()
    sim.run_for(25.0)
    tilts, speeds = [], []

    def sample(engine):
        v = engine.vehicle
        r22 = frames.dcm_from_quat(v.q_nb_wxyz)[2, 2]
        tilts.append(math.acos(min(1.0, r22)))
        speeds.append(np.linalg.norm(v.v_ned_m_s))

    sim.on_step.append(sample)
    sim.run_for(15.0)
    sim.close()
    assert np.mean(speeds) < 0.3  # it holds its position: the ground speed is ~0
    assert float(np.mean(tilts)) == pytest.approx(abs(th), rel=0.01)


# --- (b) rotor drag against Gazebo's motor model -------------------------------------------------


def _gazebo_rotor_drag(k, omegas, v_rel_ned, rotor_axis_ned):
    """gazebo_motor_model.cpp: air_drag = −|Ω|·rotorDragCoefficient·(v_rel − (v_rel·axis)·axis), per
    rotor, v_rel = body velocity − wind, axis the rotor's axis in the world."""
    perp = v_rel_ned - np.dot(v_rel_ned, rotor_axis_ned) * rotor_axis_ned
    return -sum(abs(om) for om in omegas) * k * perp


def _drag_only_rotor(af):
    return dataclasses.replace(af, drag=dataclasses.replace(BodyDrag(), rotor_N_s2_per_rad_m=1.75e-4))


def test_rotor_drag_is_gazebos_formula():
    af = _drag_only_rotor(load_airframe("iris"))
    rng = np.random.default_rng(3)
    omegas = af.hover_rotor_speed_rad_s * (1 + 0.3 * rng.random(4))
    q = frames.quat_from_euler(0.3, -0.4, 2.0)
    v, wind = np.array([3.0, -2.0, 1.5]), np.array([-4.0, 1.0, 0.5])
    x = _state(af, q=q, v=v, omega=omegas)
    P, A5 = pack_params(af, "simple", wind_ned_m_s=wind)
    inp = np.zeros(5)
    inp[:4] = omegas
    a = _kernel_accel(af, "simple", x, inp, P=P, A5=A5)[3:6]
    P0 = P.copy()
    P0[K.P_ROTOR_DRAG] = 0.0
    a0 = _kernel_accel(af, "simple", x, inp, P=P0, A5=A5)[3:6]
    axis = frames.dcm_from_quat(q) @ np.array([0.0, 0.0, -1.0])  # the rotors' thrust axis, NED
    want = _gazebo_rotor_drag(af.drag.rotor_N_s2_per_rad_m, omegas, v - wind, axis) / af.mass_kg
    np.testing.assert_allclose(a - a0, want, rtol=1e-9, atol=0)
    assert np.linalg.norm(want) > 0.5  # the test is not vacuous

    # MavBase: the rotor speeds from the thrust, shared equally.
    T = 17.0
    inp_b = np.array([T, 0.0, 0.0, 0.0, 0.0])
    Pb, A5b = pack_params(af, "base", wind_ned_m_s=wind)
    ab = _kernel_accel(af, "base", x, inp_b, P=Pb, A5=A5b)[3:6]
    Pb[K.P_ROTOR_DRAG] = 0.0
    ab0 = _kernel_accel(af, "base", x, inp_b, P=Pb, A5=A5b)[3:6]
    om_eq = math.sqrt(T / af.actuation_matrix[0].sum())
    want_b = _gazebo_rotor_drag(af.drag.rotor_N_s2_per_rad_m, [om_eq] * 4, v - wind, axis) / af.mass_kg
    np.testing.assert_allclose(ab - ab0, want_b, rtol=1e-9, atol=0)


def test_a_lost_propeller_has_no_rotor_drag():
    af = _drag_only_rotor(load_airframe("iris"))
    omegas = np.array([800.0, 820.0, 790.0, 810.0])
    x = _state(af, v=(2.0, 1.0, 0.0), omega=omegas)
    P, A5 = pack_params(af, "simple")
    A5[5, 1] = 0.0  # the fault's row: no propeller on rotor 1
    inp = np.r_[omegas, 0.0]
    a = _kernel_accel(af, "simple", x, inp, P=P, A5=A5)[3:6]
    P[K.P_ROTOR_DRAG] = 0.0
    a0 = _kernel_accel(af, "simple", x, inp, P=P, A5=A5)[3:6]
    want = _gazebo_rotor_drag(af.drag.rotor_N_s2_per_rad_m, omegas[[0, 2, 3]], np.array([2.0, 1.0, 0.0]),
                              np.array([0.0, 0.0, -1.0])) / af.mass_kg
    np.testing.assert_allclose(a - a0, want, rtol=1e-9, atol=0)


# --- (c) ground effect ---------------------------------------------------------------------------


def cheeseman_bennett(z_over_r: float) -> float:
    """T_IGE / T_OGE = 1 / (1 − (R / 4z)²) (Cheeseman & Bennett 1955)."""
    return 1.0 / (1.0 - (1.0 / (4.0 * z_over_r)) ** 2)


def _thrust_ratio(af, p_d, level="simple"):
    om = af.hover_rotor_speed_rad_s
    inp = np.zeros(5)
    if level == "base":
        inp[0] = af.weight_N
    else:
        inp[:4] = om
    x = _state(af, p_d=p_d, omega=om)
    a_z = _kernel_accel(af, level, x, inp)[5]
    return (af.gravity_m_s2 - a_z) * af.mass_kg / af.weight_N  # thrust over its value out of ground effect


def test_ground_effect_is_cheeseman_bennett_clamped_and_cut_off():
    # A low rotor (2 cm) so that the clamp at z/R = 0.5 is reached above the ground plane.
    af = load_airframe("iris")
    af = dataclasses.replace(af, drag=BodyDrag(), ground=dataclasses.replace(af.ground, rotor_height_m=0.02))
    R, h0 = af.rotor_radius_m, af.ground.rotor_height_m
    for zr in (0.5, 0.55, 0.614, 0.8, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 7.99):
        assert _thrust_ratio(af, h0 - zr * R) == pytest.approx(cheeseman_bennett(zr), rel=1e-9), zr
    assert cheeseman_bennett(7.99) - 1.0 < 1e-3  # the cut-off is within 0.1 % of no effect
    for zr in (0.157, 0.3, 0.49):  # at rest z/R = 0.157: clamped at the formula's limit
        assert _thrust_ratio(af, h0 - zr * R) == pytest.approx(4.0 / 3.0, rel=1e-9), zr
    for zr in (8.0, 10.0, 100.0):
        assert _thrust_ratio(af, h0 - zr * R) == 1.0, zr
    # MavBase: its wrench is the rotors' out of ground effect, scaled alike.
    assert _thrust_ratio(af, h0 - R, level="base") == pytest.approx(cheeseman_bennett(1.0), rel=1e-9)


def test_ground_effect_scales_roll_and_pitch_torques_not_yaw():
    af = load_airframe("quad_x")
    af = dataclasses.replace(af, drag=BodyDrag())
    om = af.hover_rotor_speed_rad_s * np.array([1.05, 0.97, 1.02, 0.99])
    inp = np.r_[om, 0.0]
    x_low, x_high = _state(af, p_d=0.0, omega=om), _state(af, p_d=-50.0, omega=om)
    ratio = cheeseman_bennett(af.ground.rotor_height_m / af.rotor_radius_m)
    P, A5 = pack_params(af, "simple")
    P[K.P_IZZM] = 1e-30  # no gyroscopic or spin-up terms: the torques alone
    low = _kernel_accel(af, "simple", x_low, inp, P=P, A5=A5)[10:13]
    high = _kernel_accel(af, "simple", x_high, inp, P=P, A5=A5)[10:13]
    np.testing.assert_allclose(low[:2], ratio * high[:2], rtol=1e-9)
    assert low[2] == pytest.approx(high[2], rel=1e-9)


def test_no_ground_effect_when_switched_off_and_its_radius_is_required():
    af = load_airframe("iris")
    off = dataclasses.replace(af, drag=BodyDrag(), ground=dataclasses.replace(af.ground, rotor_height_m=0.0))
    assert _thrust_ratio(off, 0.0) == 1.0
    with pytest.raises(ValueError, match="ground.rotor_height_m.*propeller_length_m"):
        dataclasses.replace(load_airframe("pelican"), propeller_length_m=None)


def test_the_presets_lift_off_below_the_hover_command_in_ground_effect_and_land_at_rest(preset):
    """At rest the discs are rotor_height_m up: a command whose thrust out of ground effect is
    halfway between W/ratio and W lifts the vehicle off, and it rises only to where the effect has
    faded to that share (well inside z/R < 8). The iris has it off, as Gazebo's: its real disc height
    (0.078 m) stands in."""
    af = preset
    if af.ground.rotor_height_m == 0.0:
        af = dataclasses.replace(af, ground=dataclasses.replace(af.ground, rotor_height_m=0.078))
    v = Vehicle(af)
    ratio = cheeseman_bennett(max(af.ground.rotor_height_m / af.rotor_radius_m, 0.5))
    om = af.hover_rotor_speed_rad_s * math.sqrt((1.0 + 1.0 / ratio) / 2.0)
    u = float(af.stationary_voltage(om)) / af.motor.max_voltage_V
    assert u < af.hover_command()
    v.set_motor_commands(np.full(af.n_rotors, u))
    heights = []
    for _ in range(300):
        v.step(10)
        heights.append(-v.p_ned_m[2])
    assert max(heights) > 0.01
    assert max(heights) + af.ground.rotor_height_m < 4 * af.rotor_radius_m
    v.set_motor_commands(np.full(af.n_rotors, 0.5 * af.hover_command()))
    v.step(5000)
    assert v.on_ground and not v.crashed


# --- (d) the battery's voltage limits the motors --------------------------------------------------


def test_a_9_volt_supply_limits_the_full_motors_to_their_stationary_speed_at_9_volts():
    af = load_airframe("iris")
    v = Vehicle(af, level="full")
    v.reset(p_ned_m=(0.0, 0.0, -500.0), omega_rad_s=af.hover_rotor_speed_rad_s)
    v.set_motor_commands(np.ones(4))
    v.set_supply_voltage(9.0)  # applies to the commands in force
    np.testing.assert_allclose(v.voltage_V, 9.0, rtol=0, atol=0)
    v.step(3000)
    np.testing.assert_allclose(v.omega_rad_s, af.stationary_rotor_speed(9.0), rtol=1e-6)
    assert af.stationary_rotor_speed(9.0) < 0.85 * af.max_rotor_speed_rad_s
    v.set_supply_voltage(20.0)  # above v_max: the ESC gives v_max
    np.testing.assert_allclose(v.voltage_V, af.motor.max_voltage_V, rtol=0, atol=0)


def test_the_default_supply_is_v_max_and_raw_voltages_are_not_limited():
    af = load_airframe("iris")
    v = Vehicle(af, level="full")
    assert v.supply_voltage_V == af.motor.max_voltage_V
    v.set_motor_commands(np.full(4, 0.5))
    np.testing.assert_allclose(v.voltage_V, 0.5 * af.motor.max_voltage_V, rtol=0, atol=0)
    v.set_voltages(np.full(4, 10.0))
    v.set_supply_voltage(6.0)
    np.testing.assert_allclose(v.voltage_V, 10.0, rtol=0, atol=0)


@pytest.mark.parametrize("level", ["simple", "base"])
def test_a_sagging_supply_scales_the_rotor_speed_range_of_the_other_levels(level):
    """MavSimple and MavBase: u = 1 is the stationary speed at the supply voltage, Ω = u·Ω_s(V)."""
    af = load_airframe("iris")
    v = Vehicle(af, level=level)
    u = np.array([0.9, 0.8, 0.7, 0.6])
    v.set_supply_voltage(9.0)
    v.set_motor_commands(u)
    om = u * af.stationary_rotor_speed(9.0)
    if level == "simple":
        np.testing.assert_allclose(v.inp[:4], om, rtol=1e-15)
    else:
        assert v.inp[0] == pytest.approx(af.actuation_matrix[0] @ om**2, rel=1e-15)


@pytest.mark.parametrize("bad", [math.nan, -0.1, math.inf, "12 V", None])
def test_a_bad_supply_voltage_is_refused(bad):
    v = Vehicle(load_airframe("iris"))
    with pytest.raises(ValueError, match="set_supply_voltage: expected a finite voltage >= 0 V"):
        v.set_supply_voltage(bad)
    assert v.supply_voltage_V == load_airframe("iris").motor.max_voltage_V
