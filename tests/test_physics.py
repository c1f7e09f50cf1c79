"""Physics: MavBase / MavSimple / MavFull against analytic solutions, the paper and a second
implementation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mavsitl import frames
from mavsitl.physics import kernel as K
from mavsitl.physics.airframe import BodyDrag, load_airframe
from mavsitl.physics.model import DivergenceError, Vehicle, VehicleBatch, pack_params

PAPER_OMEGA0 = 569.3572  # rad/s, Table 1


def airborne(v: Vehicle, z_m: float = -100.0, omega=0.0, **kw) -> None:
    v.reset(p_ned_m=(0.0, 0.0, z_m), omega_rad_s=omega, **kw)


def no_aero(name: str):
    """A preset without body drag, rotor drag and ground effect: the rigid-body and contact
    solutions below leave them out (tests/test_aero.py tests them)."""
    af = load_airframe(name)
    return dataclasses.replace(af, drag=BodyDrag(), ground=dataclasses.replace(af.ground, rotor_height_m=0.0))


# --- MavSimple hover ------------------------------------------------------------------------------


def test_pelican_hover_speed_matches_table1():
    af = load_airframe("pelican")
    b = af.thrust_coeff_N_s2
    # b·Ω0² = m·g/4 to 1e-4 relative (Table 1's Ω0 and Tables 2-3's m, b).
    assert b * PAPER_OMEGA0**2 == pytest.approx(af.mass_kg * af.gravity_m_s2 / 4, rel=1e-4)


def test_pelican_simple_hover_after_liftoff_has_zero_vertical_acceleration():
    af = no_aero("pelican")
    v = Vehicle(af, level="simple")
    om0 = af.hover_rotor_speed_rad_s
    assert om0 == pytest.approx(PAPER_OMEGA0, rel=1e-6)
    v.set_rotor_speeds(np.full(4, om0 * 1.02))
    v.step(1000)
    assert not v.on_ground and v.p_ned_m[2] < -0.05
    v.set_rotor_speeds(np.full(4, om0))
    v.step(10)
    assert abs(v.a_ned_m_s2[2]) < 1e-9
    assert np.all(np.abs(v.w_frd_rad_s) < 1e-12)


# --- MavFull motor model --------------------------------------------------------------------------


def test_pelican_full_hover_voltage_holds_omega0():
    af = load_airframe("pelican")
    m = af.motor
    om0 = af.hover_rotor_speed_rad_s
    v_hover = (m.back_emf_constant_V_s_rad * om0
               + m.resistance_ohm * af.drag_coeff_N_m_s2 * om0**2 / m.torque_constant_N_m_A)
    assert v_hover == pytest.approx(6.27, abs=0.01)
    veh = Vehicle(af, level="full")
    airborne(veh, omega=om0)
    veh.set_voltages(np.full(4, v_hover))
    veh.step(2000)
    np.testing.assert_allclose(veh.omega_rad_s, om0, rtol=1e-9)
    assert abs(veh.a_ned_m_s2[2]) < 1e-6
    # Current and power are the stationary ones: i = (v − K_e Ω)/R, P = Σ v·i.
    i0 = (v_hover - m.back_emf_constant_V_s_rad * om0) / m.resistance_ohm
    np.testing.assert_allclose(veh.current_A, i0, rtol=1e-8)
    assert veh.power_W == pytest.approx(4 * v_hover * i0, rel=1e-8)


def test_pelican_max_rotor_speed_is_the_root_of_eq34():
    af = load_airframe("pelican")
    m = af.motor
    a = af.drag_coeff_N_m_s2
    b = m.torque_constant_N_m_A * m.back_emf_constant_V_s_rad / m.resistance_ohm
    c = -m.torque_constant_N_m_A / m.resistance_ohm * m.max_voltage_V
    roots = np.roots([a, b, c])
    om_max = roots[roots > 0][0]
    assert af.max_rotor_speed_rad_s == pytest.approx(om_max, rel=1e-12)
    assert om_max == pytest.approx(950, abs=1)
    # And the simulated motor at v_max settles there.
    veh = Vehicle(af, level="full")
    airborne(veh, z_m=-1e4)
    veh.set_voltages(np.full(4, m.max_voltage_V))
    veh.step(1000)
    np.testing.assert_allclose(veh.omega_rad_s, om_max, rtol=1e-6)


def test_voltage_step_time_constant_matches_linearization():
    af = load_airframe("pelican")
    m = af.motor
    om0 = af.hover_rotor_speed_rad_s
    tau = af.rotor_inertia / (m.torque_constant_N_m_A * m.back_emf_constant_V_s_rad / m.resistance_ohm
                              + 2 * af.drag_coeff_N_m_s2 * om0)
    v0 = float(af.stationary_voltage(om0))
    dv = 0.01 * v0  # small step: the linearization holds
    om_final = float(af.stationary_rotor_speed(v0 + dv))
    veh = Vehicle(af, level="full", dt_us=100)
    airborne(veh, omega=om0)
    veh.set_voltages(np.full(4, v0 + dv))
    t, om = [0.0], [om0]
    for _ in range(int(5 * tau / 1e-4)):
        veh.step(1)
        t.append(veh.t_s)
        om.append(veh.omega_rad_s[0])
    frac = (np.array(om) - om0) / (om_final - om0)
    t63 = np.interp(1 - np.exp(-1), frac, t)
    assert t63 == pytest.approx(tau, rel=0.02)


def test_rotor_inertia_from_propeller_eq35():
    af = load_airframe("iris")
    assert af.rotor_inertia_kg_m2 is None
    assert af.rotor_inertia == pytest.approx(af.propeller_mass_kg * af.propeller_length_m**2 / 12, rel=1e-15)


# --- actuation matrix -----------------------------------------------------------------------------


def test_pelican_actuation_matrix_equals_table3():
    af = load_airframe("pelican")
    b, d, arm = af.thrust_coeff_N_s2, af.drag_coeff_N_m_s2, 0.211
    A_paper = np.array([[b, b, b, b], [arm * b, 0, -arm * b, 0], [0, -arm * b, 0, arm * b], [-d, d, -d, d]])
    # z-up (x fwd, y left, z up) → FRD flips y and z: thrust stays positive-up, τy and τz change sign.
    A_frd = np.diag([1.0, 1.0, -1.0, -1.0]) @ A_paper
    np.testing.assert_allclose(af.actuation_matrix, A_frd, rtol=0, atol=1e-12 * b)
    assert np.max(np.abs(af.actuation_matrix - A_frd)) <= 1e-12


def test_every_preset_is_flyable(preset):
    assert 0.3 <= preset.hover_command() <= 0.8
    assert preset.thrust_to_weight >= 1.5
    A = preset.actuation_matrix
    assert np.linalg.matrix_rank(A / np.abs(A).max(axis=1, keepdims=True)) == 4
    assert preset.n_rotors >= 4


def test_motor_commands_follow_the_channel_map():
    af = load_airframe("pelican")
    v = Vehicle(af, level="simple")
    u = np.array([0.1, 0.2, 0.3, 0.4])  # PX4 quad +: M1 right, M2 left, M3 front, M4 rear
    v.set_motor_commands(u)
    om_max = af.max_rotor_speed_rad_s
    # Paper rotors: R1 left, R2 front, R3 right, R4 rear.
    np.testing.assert_allclose(v.inp[:4], np.array([0.2, 0.3, 0.1, 0.4]) * om_max, rtol=1e-15)


# --- rigid body -----------------------------------------------------------------------------------


def test_free_fall_is_half_g_t_squared():
    af = no_aero("iris")
    v = Vehicle(af, level="full")
    airborne(v, z_m=-100.0)
    for _ in range(2):
        v.step(1000)
        t = v.t_s
        assert v.p_ned_m[2] == pytest.approx(-100.0 + 0.5 * af.gravity_m_s2 * t * t, abs=1e-9)
    assert np.allclose(v.p_ned_m[:2], 0.0, atol=1e-15)


def _torque_free_body():
    af = dataclasses.replace(load_airframe("pelican"),
                             inertia_kg_m2=((1e-2, 0, 0), (0, 2e-2, 0), (0, 0, 3e-2)))
    v = Vehicle(af, level="base")
    return af, v


def test_torque_free_body_conserves_momentum_and_energy():
    af, v = _torque_free_body()
    J = np.diag([1e-2, 2e-2, 3e-2])
    airborne(v, z_m=-1e4, w_frd_rad_s=(1.0, 0.5, -2.0), q_nb_wxyz=frames.quat_from_euler(0.3, -0.2, 1.0))
    v.set_wrench(0.0, 0.0, 0.0, 0.0)

    def invariants():
        R = frames.dcm_from_quat(v.q_nb_wxyz)
        w = v.w_frd_rad_s
        return R @ (J @ w), 0.5 * w @ J @ w

    L0, E0 = invariants()
    for _ in range(10):
        v.step(1000)
        L, E = invariants()
        assert np.linalg.norm(L - L0) / np.linalg.norm(L0) < 1e-8
        assert abs(E - E0) / E0 < 1e-8


def test_spin_near_intermediate_axis_flips():
    _, v = _torque_free_body()
    airborne(v, z_m=-1e4, w_frd_rad_s=(1e-3, 5.0, 1e-3))
    v.set_wrench(0.0, 0.0, 0.0, 0.0)
    wy = []
    for _ in range(10000):
        v.step(1)
        wy.append(v.w_frd_rad_s[1])
    wy = np.array(wy)
    # The Dzhanibekov effect: the spin about the intermediate axis reverses, and comes back.
    assert wy.min() < -0.99 * 5.0
    assert np.any(np.diff(np.sign(wy)) != 0)


def test_gyroscopic_torque_is_minus_omega_cross_rotor_momentum(preset):
    af = preset
    n = af.n_rotors
    P, A5 = pack_params(af, "simple")
    rng = np.random.default_rng(7)
    omega = af.hover_rotor_speed_rad_s * (1 + 0.2 * rng.standard_normal(n))
    w = np.array([0.7, -1.3, 0.4])
    x = np.zeros(K.NX_BASE + n)
    x[2] = -100.0  # out of ground effect, which would scale the roll and pitch torques
    x[6] = 1.0
    x[10:13] = w
    x[13:13 + n] = omega
    xdot = np.zeros_like(x)
    aux = np.zeros(K.NAUX_BASE + n)
    K.derivatives(x, np.zeros(max(n, 5)), P, A5, xdot, aux)
    J = np.asarray(af.inertia_kg_m2)
    tau = af.actuation_matrix[1:4] @ omega**2
    coupling = J @ xdot[10:13] - (tau - np.cross(w, J @ w))
    # Rotor momentum from the spin directions alone: a CCW rotor (seen from above) spins about −z FRD.
    spin_axis_z = np.array([-1.0 if r.spin == "ccw" else 1.0 for r in af.rotors])
    h = np.array([0.0, 0.0, af.rotor_inertia * np.sum(spin_axis_z * omega)])
    np.testing.assert_allclose(coupling, -np.cross(w, h), rtol=0, atol=1e-12)
    assert np.linalg.norm(h) > 1e-4  # the test is not vacuous

    P[K.P_IZZM] = 0.0
    K.derivatives(x, np.zeros(max(n, 5)), P, A5, xdot, aux)
    coupling0 = J @ xdot[10:13] - (tau - np.cross(w, J @ w))
    np.testing.assert_allclose(coupling0, 0.0, atol=1e-12)


def test_ccw_rotors_yaw_the_nose_right(preset):
    af = preset
    v = Vehicle(af, level="simple")
    om0 = af.hover_rotor_speed_rad_s
    ccw = np.array([r.spin == "ccw" for r in af.rotors])
    om = np.where(ccw, om0 * 1.05, om0 * 0.95)
    airborne(v, z_m=-1000.0, omega=om)
    v.set_rotor_speeds(om)
    v.step(100)
    tau_z = af.actuation_matrix[3] @ om**2
    assert tau_z > 0
    # A CCW rotor's reaction torque is +z FRD (nose right); the body yaws opposite to those rotors.
    assert v.w_frd_rad_s[2] == pytest.approx(tau_z / af.inertia_kg_m2[2][2] * v.t_s, rel=0.02)
    assert frames.euler_from_quat(v.q_nb_wxyz)[2] > 0


def test_rotor_spin_up_turns_the_body_by_its_momentum_change():
    """MavFull, quad_x level in the air, the CCW pair at hover + 0.5 V and the CW pair at − 0.5 V for
    0.9 s: roll and pitch torques cancel, so ω = (0, 0, r) and −ω × h, −ω × Jω vanish, and the yaw
    momentum balance is exact: J_zz r(t) = Σ spin_i (d ∫Ω_i² dt + I_zzm ΔΩ_i). The second term is
    the reaction to the rotors' spin-up (the paper's eq. 27 omits it)."""
    af = load_airframe("quad_x")
    v = Vehicle(af, level="full", dt_us=250)
    om0 = af.hover_rotor_speed_rad_s
    airborne(v, z_m=-1000.0, omega=om0)
    spin = np.array([1.0 if r.spin == "ccw" else -1.0 for r in af.rotors])
    v.set_voltages(af.stationary_voltage(np.full(4, om0)) + 0.5 * spin)
    omegas = [v.omega_rad_s.copy()]
    for _ in range(3600):
        v.step(1)
        omegas.append(v.omega_rad_s.copy())
    om = np.array(omegas)
    dt = v.dt_us * 1e-6
    # Simpson's rule on the 250 µs samples: the rotor speeds are smooth (errors ~1e-12 here).
    from scipy.integrate import simpson

    int_om2 = simpson(om**2, dx=dt, axis=0)
    d, izzm, jzz = af.drag_coeff_N_m_s2, af.rotor_inertia, af.inertia_kg_m2[2][2]
    steady = float(spin @ (d * int_om2))
    reaction = float(spin @ (izzm * (om[-1] - om[0])))
    assert v.w_frd_rad_s[2] * jzz == pytest.approx(steady + reaction, rel=1e-6)
    assert abs(v.w_frd_rad_s[0]) < 1e-9 and abs(v.w_frd_rad_s[1]) < 1e-9
    assert abs(reaction) > 0.2 * abs(steady)  # the spin-up term matters here


def test_a_lagged_rotor_speed_command_is_clamped_to_omega_max():
    af = dataclasses.replace(load_airframe("pelican"), motor=dataclasses.replace(
        load_airframe("pelican").motor, lag_time_constant_s=0.02))
    v = Vehicle(af, level="simple")
    airborne(v, z_m=-1000.0)
    v.set_rotor_speeds(np.full(af.n_rotors, 2000.0))
    v.step(400)  # 20 time constants
    np.testing.assert_allclose(v.omega_rad_s, af.max_rotor_speed_rad_s, rtol=1e-8)


def test_mavbase_motor_commands_carry_the_rotor_momentum():
    """At MavBase, motor commands give the wrench and h_z = −I_zzm Σ spin_i Ω_i, so a rolling vehicle
    feels −ω × h as at the other levels."""
    af = load_airframe("quad_x")
    v = Vehicle(af, level="base")
    u = np.array([0.6, 0.5, 0.55, 0.45])
    v.set_motor_commands(u)
    omega = np.zeros(4)
    omega[af.channel_map] = u * af.max_rotor_speed_rad_s
    spin = np.array([1.0 if r.spin == "ccw" else -1.0 for r in af.rotors])
    assert v.inp[4] == pytest.approx(-af.rotor_inertia * float(spin @ omega), rel=1e-12)
    assert abs(v.inp[4]) > 1e-5


def test_loop_through_90_and_180_degrees_pitch():
    _, v = _torque_free_body()
    airborne(v, z_m=-1e4, w_frd_rad_s=(0.0, np.pi, 0.0))
    v.set_wrench(0.0, 0.0, 0.0, 0.0)
    for _ in range(1, 11):
        v.step(100)
        t = v.t_s
        q_expected = np.array([np.cos(np.pi * t / 2), 0.0, np.sin(np.pi * t / 2), 0.0])
        np.testing.assert_allclose(v.q_nb_wxyz, q_expected, atol=1e-10)
    assert np.all(np.isfinite(v.x))
    # After 1 s at π rad/s the nose points straight back down the original path: 180° of pitch.
    R = frames.dcm_from_quat(v.q_nb_wxyz)
    np.testing.assert_allclose(R @ [1, 0, 0], [-1, 0, 0], atol=1e-9)


def _paper_mavbase_rhs(af, thrust_N, tau_frd, h_z):
    """The paper's eqs. (1), (6), (8), (27) in their own form: Euler angles and body velocity.

    Written in FRD (the paper's z-up frame flipped), independently of the kernel: state
    (x_ned, Ψ = (φ, θ, ψ), v_body, P_body).
    """
    J = np.asarray(af.inertia_kg_m2)
    Jinv = np.linalg.inv(J)
    m, g = af.mass_kg, af.gravity_m_s2

    def rhs(_t, s):
        phi, th, psi = s[3:6]
        vb, w = s[6:9], s[9:12]
        R = frames.dcm_from_euler(phi, th, psi)
        xdot = R @ vb  # (1)
        psidot = frames.euler_rates_matrix(phi, th) @ w  # (6), (7)
        # (8) in FRD: thrust along −z, gravity rotated into the body, minus S·v.
        grav_b = g * np.array([-np.sin(th), np.sin(phi) * np.cos(th), np.cos(phi) * np.cos(th)])
        vdot = np.array([0.0, 0.0, -thrust_N / m]) + grav_b - np.cross(w, vb)
        h = np.array([0.0, 0.0, h_z])
        wdot = Jinv @ (tau_frd - np.cross(w, J @ w) - np.cross(w, h))  # (27)
        return np.concatenate([xdot, psidot, vdot, wdot])

    return rhs


def test_quaternion_solution_matches_euler_rate_form_at_small_angles():
    af = no_aero("pelican")
    v = Vehicle(af, level="base")
    thrust, tau, hz = 1.1 * af.weight_N, np.array([2e-4, -3e-4, 1e-4]), 4.3011e-5 * 40.0
    airborne(v, z_m=-100.0, v_ned_m_s=(0.5, -0.2, 0.1))
    v.set_wrench(thrust, *tau, h_rotor_z_N_m_s=hz)
    ref = solve_ivp(_paper_mavbase_rhs(af, thrust, tau, hz), (0, 1.0),
                    np.r_[0, 0, -100.0, 0, 0, 0, 0.5, -0.2, 0.1, 0, 0, 0],
                    method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True)
    for _ in range(10):
        v.step(100)
        s = ref.sol(v.t_s)
        eul = frames.euler_from_quat(v.q_nb_wxyz)
        assert np.max(np.abs(eul - s[3:6])) < 1e-6
        assert np.max(np.abs(v.p_ned_m - s[0:3])) < 1e-6
        R = frames.dcm_from_euler(*s[3:6])
        assert np.max(np.abs(v.v_ned_m_s - R @ s[6:9])) < 1e-6
    assert np.max(np.abs(eul)) > 0.005  # the manoeuvre did turn the vehicle


# --- integrator -----------------------------------------------------------------------------------


def _manoeuvre(dt_us: int, t_end_s: float = 5.0) -> np.ndarray:
    af = load_airframe("quad_x")
    v = Vehicle(af, level="full", dt_us=dt_us)
    om0 = af.hover_rotor_speed_rad_s
    airborne(v, z_m=-1000.0, omega=om0)
    volts = af.stationary_voltage(om0 * np.array([1.02, 0.99, 1.01, 0.985]))
    v.set_voltages(volts)
    v.step(int(round(t_end_s * 1e6 / dt_us)))
    return v.x.copy()


def _reference(t_end_s: float = 5.0) -> np.ndarray:
    af = load_airframe("quad_x")
    P, A5 = pack_params(af, "full")
    om0 = af.hover_rotor_speed_rad_s
    n = 4
    x0 = np.zeros(K.NX_BASE + n)
    x0[2], x0[6], x0[13:17] = -1000.0, 1.0, om0
    inp = np.zeros(5)
    inp[:4] = af.stationary_voltage(om0 * np.array([1.02, 0.99, 1.01, 0.985]))
    aux = np.zeros(K.NAUX_BASE + n)

    def f(_t, x):
        xd = np.zeros_like(x)
        K.derivatives(x, inp, P, A5, xd, aux)
        return xd

    sol = solve_ivp(f, (0, t_end_s), x0, method="DOP853", rtol=1e-12, atol=1e-12)
    return sol.y[:, -1]


def test_rk4_is_fourth_order_and_agrees_with_solve_ivp():
    ref = _reference()
    err = {dt: np.max(np.abs(_manoeuvre(dt)[0:3] - ref[0:3])) for dt in (1000, 8000, 4000)}
    ratio = err[8000] / err[4000]
    assert ratio == pytest.approx(16.0, rel=0.2)
    assert err[1000] < 1e-6
    assert np.linalg.norm(ref[0:3] - [0, 0, -1000.0]) > 1.0  # it was a real manoeuvre


# --- ground contact -------------------------------------------------------------------------------


def test_resting_on_the_ground_for_60_s_does_not_move(preset):
    v = Vehicle(preset)
    p0 = v.p_ned_m.copy()
    v.set_motor_commands(np.zeros(preset.n_rotors))
    v.step(60_000)
    assert np.max(np.abs(v.p_ned_m - p0)) < 1e-6
    assert v.on_ground and not v.crashed and not v.events


def test_idle_thrust_below_weight_stays_on_the_ground():
    af = load_airframe("iris")
    v = Vehicle(af)
    v.set_motor_commands(np.full(4, 0.5 * af.hover_command()))
    v.step(5000)
    assert v.on_ground and v.p_ned_m[2] == 0.0 and np.all(v.v_ned_m_s == 0.0)


def test_gentle_touchdown_comes_to_rest():
    af = no_aero("iris")
    v = Vehicle(af)
    # Descending at 0.5 m/s with the rotors at hover speed: the descent rate holds until touchdown.
    airborne(v, z_m=-0.2, v_ned_m_s=(0.0, 0.0, 0.5), omega=af.hover_rotor_speed_rad_s)
    v.set_motor_commands(np.full(4, af.hover_command()))
    v.step(2000)
    assert v.on_ground and not v.crashed
    assert len(v.events) == 1 and not v.events[0].crashed
    assert v.events[0].speed_m_s == pytest.approx(0.5, abs=0.05)
    assert v.p_ned_m[2] == 0.0 and np.all(v.v_ned_m_s == 0.0)
    v.step(5000)
    assert v.p_ned_m[2] == 0.0 and len(v.events) == 1


def test_fast_impact_is_a_crash_event_not_nan():
    af = no_aero("iris")
    v = Vehicle(af)
    h = 10.0**2 / (2 * af.gravity_m_s2)  # falls from rest to 10 m/s
    airborne(v, z_m=-h)
    v.step(3000)
    assert v.crashed and len(v.events) == 1
    ev = v.events[0]
    assert ev.crashed and ev.speed_m_s == pytest.approx(10.0, abs=0.02)
    assert ev.t_us == pytest.approx(1e6 * np.sqrt(2 * h / af.gravity_m_s2), abs=1000)
    assert np.all(np.isfinite(v.x)) and v.p_ned_m[2] == 0.0


def test_divergence_names_the_state():
    af = load_airframe("pelican")
    v = Vehicle(af, level="base")
    airborne(v, z_m=-1e6)
    v.set_wrench(0.0, 1e3, 0.0, 0.0)  # absurd roll torque: ω grows past the limit
    with pytest.raises(DivergenceError, match="w_x"):
        v.step(100_000)


# --- batches --------------------------------------------------------------------------------------


def test_batch_equals_single_vehicles_bit_for_bit():
    af = load_airframe("hexa_x")
    rng = np.random.default_rng(3)
    n_veh = 5
    batch = VehicleBatch(af, n_veh)
    singles = [Vehicle(af) for _ in range(n_veh)]
    u = rng.uniform(0.55, 0.75, size=(n_veh, 6))
    for j, s in enumerate(singles):
        s.set_motor_commands(u[j])
        batch.INP[j, :6] = s.inp[:6]
    for _ in range(500):
        batch.step()
    for j, s in enumerate(singles):
        s.step(500)
        np.testing.assert_array_equal(batch.X[j], s.x)


@pytest.mark.parametrize("name", ["pelican", "iris", "hexa_x", "octa_x"])
@pytest.mark.parametrize("level", ["full", "simple", "base"])
def test_motor_commands_match_a_plain_reference_mapping(name, level):
    """set_motor_commands against the plain formula: clamp each channel to [0, 1], put channel i on
    rotor channel_map[i] (rotors of missing channels get 0), scale by v_max (MavFull) or the top rotor
    speed (MavSimple), or form the wrench A·(u·ω_max)² (MavBase); bit for bit, NaN kept."""
    af = load_airframe(name)
    v = Vehicle(af, level=level)
    rng = np.random.default_rng(7)
    for _ in range(100):
        u = rng.uniform(-0.5, 1.5, rng.integers(1, af.n_rotors + 3))
        if rng.random() < 0.2:
            u[rng.integers(len(u))] = np.nan
        v.set_motor_commands(u)
        rotor = np.zeros(af.n_rotors)
        for i, x in enumerate(u[: af.n_rotors]):
            rotor[af.channel_map[i]] = x if np.isnan(x) else min(max(x, 0.0), 1.0)
        if level == "full":
            np.testing.assert_array_equal(v.inp[: af.n_rotors], rotor * af.motor.max_voltage_V)
        elif level == "simple":
            np.testing.assert_array_equal(v.inp[: af.n_rotors], rotor * af.max_rotor_speed_rad_s)
        else:
            # The vehicle forms it with its own (C-ordered) copy of A, the reference with the airframe's
            # (Fortran-ordered): BLAS sums in another order, so the last bit may differ.
            want = af.actuation_matrix @ (rotor * af.max_rotor_speed_rad_s) ** 2
            np.testing.assert_allclose(v.inp[:4], want, rtol=1e-14, atol=1e-14 * np.abs(want).max())
