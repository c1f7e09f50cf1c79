"""``sensors_realtime_factor``: 1 kHz physics (iris, hovering) plus the whole suite at default rates.

``sensors_wind_realtime_factor``: the same in a steady 8 m/s wind, so the airframe's body and rotor
drag act on an air-relative velocity (the uncontrolled vehicle drifts off with the air; the physics
and the sensors do the same work wherever it is).
"""

from __future__ import annotations

import time

import numpy as np

from mavsitl.geodesy import Home
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.model import Vehicle
from mavsitl.sensors.config import SensorConfig
from mavsitl.sensors.suite import SensorSuite

WIND_NED_M_S = (8.0, 0.0, 0.0)


def _hovering_vehicle(wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Vehicle:
    af = load_airframe("iris")
    veh = Vehicle(af, dt_us=1000, wind_ned_m_s=wind_ned_m_s)
    veh.reset(p_ned_m=(0.0, 0.0, -10.0), omega_rad_s=af.hover_rotor_speed_rad_s)
    veh.set_motor_commands(np.full(af.n_rotors, af.hover_command()))
    return veh


def run_sensors(veh: Vehicle, suite: SensorSuite, until_us: int) -> int:
    """The simulator's stepping protocol: physics up to the next sensor event, then update.

    Returns #samples."""
    dt = veh.dt_us
    n = 0
    while veh.t_us < until_us:
        target = min(suite.next_event_us(), until_us)
        steps = max(1, -((veh.t_us - target) // dt))
        veh.step(steps)
        r = suite.update(veh)
        n += (r.imu is not None) + (r.mag is not None) + (r.baro is not None) + (r.gps is not None)
    return n


def bench_sensors(sim_seconds: float = 20.0, seed: int = 0, quick: bool = False) -> dict:
    """Simulated seconds per wall second for physics + sensors, and for the physics alone."""
    if quick:
        sim_seconds = min(sim_seconds, 5.0)
    until_us = int(sim_seconds * 1e6)
    veh = _hovering_vehicle()
    veh.step(10)  # warm-up: loads the compiled kernel
    t0 = time.perf_counter()
    veh.step(until_us // veh.dt_us)
    physics_wall = time.perf_counter() - t0

    veh = _hovering_vehicle()
    suite = SensorSuite(SensorConfig(), np.random.default_rng(seed), Home(), veh.airframe.gravity_m_s2)
    # Warm-up over the whole span: first-call costs (WMM coefficients, the first GPS fix, first noise
    # blocks, lazily compiled paths) belong to start-up, not to the steady rate measured below.
    run_sensors(veh, suite, until_us)
    veh = _hovering_vehicle()
    suite = SensorSuite(SensorConfig(), np.random.default_rng(seed), Home(), veh.airframe.gravity_m_s2)
    t0 = time.perf_counter()
    n = run_sensors(veh, suite, until_us)
    wall = time.perf_counter() - t0
    veh = _hovering_vehicle(WIND_NED_M_S)
    suite = SensorSuite(SensorConfig(), np.random.default_rng(seed), Home(), veh.airframe.gravity_m_s2)
    t0 = time.perf_counter()
    run_sensors(veh, suite, until_us)
    wall_wind = time.perf_counter() - t0
    return {
        "sensors_realtime_factor": sim_seconds / wall,
        "sensors_wind_realtime_factor": sim_seconds / wall_wind,
        "physics_only_realtime_factor": sim_seconds / physics_wall,
        "sensor_samples_per_sim_s": n / sim_seconds,
        "sim_seconds": sim_seconds,
    }
