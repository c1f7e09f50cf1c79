"""Allocation, the control cascade and the gains derived from the airframe."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavsitl.autopilot import control as C
from mavsitl.autopilot.allocation import Allocator
from mavsitl.autopilot.params import default_params, motor_time_constant_s, param_info
from mavsitl.frames import euler_from_quat, quat_from_euler
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.model import Vehicle

PRESETS = ["pelican", "iris", "hexa_x", "octa_x"]


@pytest.mark.parametrize("name", PRESETS)
def test_hover_wrench_gives_the_airframes_hover_command(name):
    # Second implementation: Airframe.hover_command (stationary voltage of Ω_0 / v_max).
    af = load_airframe(name)
    u = Allocator(af).wrench_to_commands(np.array([af.weight_N, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(u, af.hover_command(), rtol=1e-12)


@pytest.mark.parametrize("name", PRESETS)
def test_unsaturated_wrench_is_reproduced_exactly_through_A(name):
    af = load_airframe(name)
    alloc = Allocator(af)
    wrench = np.array([1.2 * af.weight_N, 0.08, -0.05, 0.01])
    u = alloc.wrench_to_commands(wrench)
    assert alloc.last_code == 0
    # Back through the physics' own mapping: MavFull stationary Ω of v = u·v_max, rotor order.
    om = np.zeros(af.n_rotors)
    om[af.channel_map] = af.stationary_rotor_speed(u * af.motor.max_voltage_V)
    np.testing.assert_allclose(af.actuation_matrix @ om**2, wrench, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", PRESETS)
def test_saturation_gives_up_yaw_and_keeps_thrust_roll_pitch(name):
    af = load_airframe(name)
    alloc = Allocator(af)
    A = af.actuation_matrix
    yaw_max = np.abs(A[3]).sum() * alloc.om2_max  # far beyond what the rotors can give with this thrust
    wrench = np.array([1.5 * af.weight_N, 0.05, 0.03, yaw_max])
    u = alloc.wrench_to_commands(wrench)
    assert alloc.last_code == 1
    om = np.zeros(af.n_rotors)
    om[af.channel_map] = af.stationary_rotor_speed(u * af.motor.max_voltage_V)
    got = A @ om**2
    np.testing.assert_allclose(got[:3], wrench[:3], rtol=1e-9)
    assert 0 < got[3] < wrench[3]  # yaw kept in its direction, reduced
    assert np.all(u <= 1.0) and np.all(u >= 0.0)
    # The saturation the rate loop's anti-windup reads: only yaw short, upwards, by what A·Ω² lacks.
    np.testing.assert_allclose(alloc.unallocated, [0.0, 0.0, 0.0, wrench[3] - got[3]], rtol=1e-6, atol=0)
    alloc.wrench_to_commands(-wrench * np.array([-1.0, 1.0, 1.0, 1.0]))  # the same, yaw the other way
    assert alloc.unallocated[3] < 0 and np.all(alloc.unallocated[:3] == 0.0)
    alloc.wrench_to_commands(np.array([af.weight_N, 0.01, 0.0, 0.0]))
    assert alloc.last_code == 0 and np.all(alloc.unallocated == 0.0)


def test_collective_shift_is_reported_as_thrust_short_and_torques_delivered():
    af = load_airframe("iris")
    alloc = Allocator(af)
    wrench = np.array([alloc.max_thrust_N, 0.5, 0.0, 0.0])
    alloc.wrench_to_commands(wrench)
    got = af.actuation_matrix @ alloc._om2
    assert alloc.last_code == 2
    assert alloc.unallocated[0] == pytest.approx(wrench[0] - got[0], rel=1e-9) and alloc.unallocated[0] > 0
    np.testing.assert_array_equal(alloc.unallocated[1:], 0.0)  # roll (and zero yaw) delivered


def test_collective_is_shifted_before_roll_pitch_is_reduced():
    af = load_airframe("iris")
    alloc = Allocator(af)
    # Full collective with a roll demand: the roll spread fits only if the collective comes down.
    wrench = np.array([alloc.max_thrust_N, 0.5, 0.0, 0.0])
    alloc.wrench_to_commands(wrench)
    assert alloc.last_code == 2
    om2 = alloc._om2
    got = af.actuation_matrix @ om2
    assert got[1] == pytest.approx(0.5, rel=1e-9)
    assert got[0] < alloc.max_thrust_N


@pytest.mark.parametrize("name", PRESETS)
def test_motor_time_constant_matches_the_physics_step_response(name):
    # Linearized eq. (31) at Ω_0 against the MavFull model's response to a small voltage step.
    af = load_airframe(name)
    tau = motor_time_constant_s(af, "full")
    v = Vehicle(af, level="full", dt_us=100)
    om0 = af.hover_rotor_speed_rad_s
    v.reset(p_ned_m=(0, 0, -100.0), omega_rad_s=om0)
    v0 = af.stationary_voltage(om0)
    v.set_voltages(np.full(af.n_rotors, v0 * 1.01))
    om_end = af.stationary_rotor_speed(v0 * 1.01)
    v.step(int(round(tau / 1e-4)))
    frac = (v.omega_rad_s[0] - om0) / (om_end - om0)
    assert frac == pytest.approx(1 - math.exp(-1), abs=0.01)


def test_rate_gains_derived_from_the_motor_lag():
    pel, iris = load_airframe("pelican"), load_airframe("iris")
    p = default_params(pel)
    assert p.MSL_ROLLRATE_P == pytest.approx(0.55 / motor_time_constant_s(pel, "full"), rel=1e-3)
    assert default_params(iris).MSL_ROLLRATE_P == 25.0  # fast motors: capped


def test_every_parameter_name_fits_a_mavlink_param_id():
    # PARAM_VALUE / PARAM_SET carry param_id as char[16] (no terminator when all 16 are used).
    names = [i.name for i in param_info()]
    too_long = [n for n in names if len(n) > 16]
    assert too_long == []
    assert all(n.isascii() and n == n.upper() for n in names)
    assert len(set(names)) == len(names)


def _fly_attitude(af, q_sp, thrust, seconds, *, level=None):
    v = Vehicle(af, level=level)
    v.reset(p_ned_m=(0, 0, -20.0), omega_rad_s=af.hover_rotor_speed_rad_s)
    ctl = C.Controller(af, default_params(af, level), level)
    S = C.empty_setpoint()
    S[C.S_Q : C.S_Q + 4] = q_sp
    S[C.S_THRUST] = thrust
    out = []
    codes = []
    for _ in range(int(seconds / 0.004)):
        u = ctl.update(C.CTRL_ATT, v.p_ned_m, v.v_ned_m_s, v.a_ned_m_s2, v.q_nb_wxyz, v.w_frd_rad_s, S, 0.004)
        v.set_motor_commands(u)
        v.step(4)
        out.append(euler_from_quat(v.q_nb_wxyz))
        codes.append(ctl.allocator.last_code)
    return np.array(out), np.array(codes), v


@pytest.mark.parametrize("name", PRESETS)
def test_full_yaw_demand_while_climbing_keeps_roll_and_pitch(name):
    af = load_airframe(name)
    # Full collective (climbing at > 1.5 g) and a yaw setpoint 179° away: the rate loop asks for the
    # maximum yaw rate, whose torque the rotors cannot give at this collective.
    eul, codes, v = _fly_attitude(af, quat_from_euler(0.0, 0.0, math.radians(179.0)), 0.95, 3.0)
    assert (codes == 1).sum() > 25, "the case must actually saturate the yaw"
    assert v.v_ned_m_s[2] < -1.0  # climbing
    assert np.degrees(np.abs(eul[:, :2])).max() <= 2.0


@pytest.mark.parametrize("name", PRESETS)
def test_position_step_settles(name):
    af = load_airframe(name)
    v = Vehicle(af)
    v.reset(p_ned_m=(0, 0, -10.0), omega_rad_s=af.hover_rotor_speed_rad_s)
    ctl = C.Controller(af, default_params(af))
    S = C.empty_setpoint()
    S[C.S_POS : C.S_POS + 3] = (3.0, -2.0, -11.0)
    S[C.S_YAW] = math.radians(30.0)
    for _ in range(int(12 / 0.004)):
        u = ctl.update(C.CTRL_POS, v.p_ned_m, v.v_ned_m_s, v.a_ned_m_s2, v.q_nb_wxyz, v.w_frd_rad_s, S, 0.004)
        v.set_motor_commands(u)
        v.step(4)
    np.testing.assert_allclose(v.p_ned_m, (3.0, -2.0, -11.0), atol=0.02)
    assert euler_from_quat(v.q_nb_wxyz)[2] == pytest.approx(math.radians(30.0), abs=math.radians(0.2))


def _rate_tick(ctl, w_frd, rate_sp, unallocated):
    """One CTRL_RATE update from hover with the allocator's previous-tick shortfall preset."""
    af = ctl.airframe
    S = C.empty_setpoint()
    S[C.S_RATE : C.S_RATE + 3] = rate_sp
    S[C.S_THRUST] = af.weight_N / ctl.max_thrust_N
    ctl.allocator.unallocated[:] = unallocated
    q = np.array([1.0, 0.0, 0.0, 0.0])
    ctl.update(C.CTRL_RATE, np.zeros(3), np.zeros(3), np.zeros(3), q, np.asarray(w_frd, float), S, 0.004)


def test_rate_integrator_freezes_on_the_axis_and_sign_the_allocator_saturated():
    # PX4 RateControl: saturation_positive stops integrating positive errors, saturation_negative
    # negative ones, per axis; the other sign and the other axes integrate ki·e·dt as usual.
    af = load_airframe("pelican")
    p = default_params(af)
    ki = np.array([p.MSL_ROLLRATE_I, p.MSL_PITCHRATE_I, p.MSL_YAWRATE_I])
    e = np.array([0.2, -0.3, 0.5])
    ctl = C.Controller(af, p)
    _rate_tick(ctl, np.zeros(3), e, [0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(ctl.I[C.I_RATE : C.I_RATE + 3], ki * e * 0.004, rtol=1e-12)
    # Yaw short upwards (its positive error frozen), pitch short downwards (its negative frozen),
    # roll short downwards while its error is positive (integrates: that unwinds the saturation).
    ctl = C.Controller(af, p)
    _rate_tick(ctl, np.zeros(3), e, [0.0, -0.01, -0.01, 0.01])
    np.testing.assert_allclose(ctl.I[C.I_RATE : C.I_RATE + 3], [ki[0] * e[0] * 0.004, 0.0, 0.0], rtol=1e-12)
    # Yaw short upwards with a negative error: integrates.
    ctl = C.Controller(af, p)
    _rate_tick(ctl, np.zeros(3), -e, [0.0, 0.0, 0.0, 0.01])
    assert ctl.I[C.I_RATE + 2] == pytest.approx(-ki[2] * e[2] * 0.004, rel=1e-12)
    # The allocator's flags of this tick are what the next tick reads; a reset clears them.
    ctl.reset()
    assert np.all(ctl.allocator.unallocated == 0.0)


@pytest.mark.parametrize("name", PRESETS)
def test_rate_integrator_limit_is_a_fraction_of_each_axis_full_scale(name):
    # PX4's MC_*R_INT_LIM = 0.3 of the normalized (full-scale) torque, here as angular acceleration:
    # full scale = half the rotors at Ω_max and half stopped, Σ|A_k|·Ω_max²/2, over J_kk.
    af = load_airframe(name)
    ctl = C.Controller(af, default_params(af))
    A = af.actuation_matrix
    full = np.abs(A[1:]).sum(axis=1) * float(af.max_rotor_speed_rad_s) ** 2 / 2.0
    lim = 0.3 * full / np.diag(np.asarray(af.inertia_kg_m2, dtype=float))
    np.testing.assert_allclose(ctl.G[C.G_RATE_ILIM : C.G_RATE_ILIM + 3], lim, rtol=1e-12)
    ctl.I[C.I_RATE : C.I_RATE + 3] = lim * np.array([1.0, -1.0, 1.0])
    _rate_tick(ctl, np.zeros(3), [1.0, -1.0, 1.0], [0.0, 0.0, 0.0, 0.0])  # pushing further out
    np.testing.assert_array_equal(ctl.I[C.I_RATE : C.I_RATE + 3], lim * np.array([1.0, -1.0, 1.0]))


@pytest.mark.parametrize("ctrl", [C.CTRL_RATE, C.CTRL_ATT])
def test_setpoint_thrust_is_a_fraction_of_the_maximum_clamped_for_headroom(ctrl):
    # PX4's normalized thrust: T = thrust·max_thrust_N (every rotor at Ω_max); above 0.9 of it the
    # controller's ceiling G_THR_MAX holds (attitude authority at full collective).
    af = load_airframe("iris")
    ctl = C.Controller(af, default_params(af))
    t_max = Allocator(af).max_thrust_N
    full = af.actuation_matrix[0].sum() * af.max_rotor_speed_rad_s**2
    assert ctl.max_thrust_N == t_max == pytest.approx(full, rel=1e-12)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for thrust, want in [(0.0, 0.0), (0.37, 0.37), (0.9, 0.9), (0.95, 0.9), (1.0, 0.9)]:
        S = C.empty_setpoint()
        S[C.S_THRUST] = thrust
        S[C.S_Q : C.S_Q + 4] = q
        ctl.update(ctrl, np.zeros(3), np.zeros(3), np.zeros(3), q, np.zeros(3), S, 0.004)
        assert ctl.thrust_N == pytest.approx(want * t_max, rel=1e-12)
        assert ctl.thrust == pytest.approx(want, rel=1e-12)


def _rate_loop_reference(kp, ki, tau_s, r, seconds, dt=0.004, sub=40, lead_s=0.0):
    """The rate loop as designed, linear: ω̇ = a, a lags a_cmd by the rotor τ, a_cmd = kp·e + ∫ki·e.

    ``lead_s``: yaw's zero. The yaw torque is the rotors' drag torque d Ω² plus the reaction to their
    spin-up I_zzm Ω̇, so a(s)/a_cmd(s) = (1 + T_z s)/(1 + τ s) with T_z = I_zzm / (2 d Ω_0)."""
    w = a = integ = 0.0
    out = []
    h = dt / sub
    for _ in range(int(round(seconds / dt))):
        e = r - w
        a_cmd = kp * e + integ
        integ += ki * e * dt
        for _ in range(sub):
            da = (a_cmd - a) / tau_s if tau_s > 0 else 0.0
            a = a + da * h if tau_s > 0 else a_cmd
            w += (a + lead_s * da) * h
        out.append(w)
    return np.array(out)


@pytest.mark.parametrize("name", PRESETS)
@pytest.mark.parametrize(("axis", "rate"), [(0, 0.6), (1, -0.4), (2, 0.5)])
def test_body_rate_setpoint_is_tracked_with_the_attitude_loop_open(name, axis, rate):
    # CTRL_RATE (offboard body rates): the rate loop alone, a step from hover on one axis. The
    # response must be the designed loop's — P+I on angular acceleration behind the rotor lag τ —
    # with the other axes undisturbed (J, ω×Jω and the allocation decouple them).
    af = load_airframe(name)
    p = default_params(af)
    v = Vehicle(af)
    v.reset(p_ned_m=(0, 0, -50.0), omega_rad_s=af.hover_rotor_speed_rad_s)
    ctl = C.Controller(af, p)
    S = C.empty_setpoint()
    S[C.S_RATE : C.S_RATE + 3] = [rate if k == axis else math.nan for k in range(3)]  # NaN: hold 0
    S[C.S_THRUST] = af.weight_N / ctl.max_thrust_N  # normalized thrust: hover
    w = []
    for _ in range(int(2.0 / 0.004)):
        q_in = v.q_nb_wxyz.copy()
        u = ctl.update(C.CTRL_RATE, v.p_ned_m, v.v_ned_m_s, v.a_ned_m_s2, q_in, v.w_frd_rad_s, S, 0.004)
        v.set_motor_commands(u)
        v.step(4)
        w.append(v.w_frd_rad_s.copy())
    w = np.array(w)
    kp, ki = [
        (p.MSL_ROLLRATE_P, p.MSL_ROLLRATE_I),
        (p.MSL_PITCHRATE_P, p.MSL_PITCHRATE_I),
        (p.MSL_YAWRATE_P, p.MSL_YAWRATE_I),
    ][axis]
    tau = motor_time_constant_s(af, af.model)
    lead = af.rotor_inertia / (2.0 * af.drag_coeff_N_m_s2 * af.hover_rotor_speed_rad_s) if axis == 2 else 0.0
    ref = _rate_loop_reference(kp, ki, tau, rate, 2.0, lead_s=lead if tau > 0 else 0.0)
    np.testing.assert_allclose(w[:, axis], ref, atol=0.003)
    assert np.abs(np.delete(w, axis, axis=1)).max() <= 0.002
    assert abs(w[-1, axis] - rate) <= 0.1 * abs(rate)  # and on its way to the setpoint (the I tail)
    assert ctl.thrust_N == pytest.approx(af.weight_N, rel=1e-12)
    # The reported attitude setpoint is the present attitude (nothing to track).
    np.testing.assert_array_equal(ctl.D[C.D_QSP : C.D_QSP + 4], q_in)
