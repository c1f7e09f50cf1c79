"""A vehicle that touches down tilted settles flat at the kernel's leveling rate, and its body rates say
so: integrating them (what a gyro gives an estimator) reproduces the attitude step by step, where a
one-step snap would leave the estimate at the old tilt."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavsitl.physics import kernel as K
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.model import Vehicle

DT_S = 1e-3


def _mul(a, b):
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return np.array([a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3, a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
                     a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1, a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0])


def _tilt_rad(q) -> float:
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2))))


def _yaw_rad(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@pytest.mark.parametrize("roll_deg, pitch_deg, yaw_deg", [(0.0, 10.0, 30.0), (-7.0, 4.0, -120.0)])
def test_a_tilted_touchdown_levels_at_the_leveling_rate_and_the_gyro_sees_it(roll_deg, pitch_deg, yaw_deg):
    veh = Vehicle(load_airframe("pelican"), dt_us=1000)
    r, p, y = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    q = _mul(_mul(np.array([math.cos(y / 2), 0, 0, math.sin(y / 2)]),
                  np.array([math.cos(p / 2), 0, math.sin(p / 2), 0])),
             np.array([math.cos(r / 2), math.sin(r / 2), 0, 0]))
    veh.reset(p_ned_m=(0.0, 0.0, -1e-4), v_ned_m_s=(0.0, 0.0, 0.5), q_nb_wxyz=q)
    veh.step(1)  # the touchdown step
    assert veh.on_ground
    tilt0 = _tilt_rad(q)
    rate = K.GROUND_LEVELING_RATE_RAD_S
    # The touchdown step levels by one step already: from the attitude it touched down with.
    gyro_q = q.copy()
    steps_to_flat = math.ceil(tilt0 / (rate * DT_S))
    for k in range(1, steps_to_flat + 5):
        w = veh.w_frd_rad_s.copy()
        angle = float(np.linalg.norm(w)) * DT_S
        if angle > 0:
            axis = w / np.linalg.norm(w)
            gyro_q = _mul(gyro_q, np.concatenate([[math.cos(angle / 2)], axis * math.sin(angle / 2)]))
        # The attitude is the integral of the rates (about a fixed axis the step is exact).
        assert np.allclose(np.sign(gyro_q[0]) * gyro_q, np.sign(veh.q_nb_wxyz[0]) * veh.q_nb_wxyz, atol=1e-9)
        assert _tilt_rad(veh.q_nb_wxyz) == pytest.approx(max(tilt0 - k * rate * DT_S, 0.0), abs=1e-9)
        # The swing about a horizontal axis keeps the Euler heading of a pure pitch or roll exactly and
        # moves it only at second order otherwise (bounded by |roll·pitch|).
        assert _yaw_rad(veh.q_nb_wxyz) == pytest.approx(_yaw_rad(q), abs=max(1e-9, abs(r * p)))
        veh.step(1)
    # Flat: heading only, at rest.
    assert veh.q_nb_wxyz[1] == 0.0 and veh.q_nb_wxyz[2] == 0.0
    assert np.all(veh.w_frd_rad_s == 0.0)


def _touchdown_speed_m_s(airframe) -> float:
    """Take off to 3 m, hold, land; the vertical speed at contact."""
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(airframe=airframe, seed=2, log_rate_hz=0)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff(3.0).accepted and ap.arm().accepted
    sim.run_for(8.0)
    assert ap.land().accepted
    sim.run(predicate=lambda s: bool(s.vehicle.events), max_us=sim.t_us + 30_000_000)
    speed = sim.vehicle.events[0].speed_m_s
    sim.close()
    return speed


def test_the_ground_cushion_slows_the_touchdown_below_the_land_speed():
    """Without ground effect the pelican touches down at MPC_LAND_SPEED (0.7 m/s); with it (4.8 % more
    thrust at its rest height, z/R = 1.17) the last half metre is slower."""
    import dataclasses

    af = load_airframe("pelican")
    no_cushion = dataclasses.replace(af, ground=dataclasses.replace(af.ground, rotor_height_m=0.0))
    free = _touchdown_speed_m_s(no_cushion)
    cushioned = _touchdown_speed_m_s(af)
    assert free == pytest.approx(0.7, abs=0.05)
    assert cushioned < free - 0.03


def test_a_lift_off_while_settling_keeps_none_of_the_settling_rate():
    """The settling rotation is the ground's kinematics: a vehicle that lifts off mid-way (full,
    balanced thrust: no torque) leaves with no body rate, where it kept 2 rad/s and swung over."""
    af = load_airframe("pelican")
    veh = Vehicle(af, dt_us=1000, level="simple")
    th = math.radians(10.0)
    veh.reset(p_ned_m=(0.0, 0.0, -1e-4), v_ned_m_s=(0.0, 0.0, 0.5),
              q_nb_wxyz=(math.cos(th / 2), 0.0, math.sin(th / 2), 0.0))
    veh.step(1)
    assert veh.on_ground and abs(veh.w_frd_rad_s[1]) == pytest.approx(K.GROUND_LEVELING_RATE_RAD_S)
    veh.set_motor_commands(np.ones(af.n_rotors))
    for _ in range(50):
        veh.step(1)
        if not veh.on_ground:
            break
    assert not veh.on_ground
    assert np.abs(veh.w_frd_rad_s).max() < 1e-9
    tilt = _tilt_rad(veh.q_nb_wxyz)
    veh.step(200)
    assert _tilt_rad(veh.q_nb_wxyz) == pytest.approx(tilt, abs=1e-9)  # no swing: it holds its attitude
