"""`mavsitl bench --only mission`: a mission flown in-process at 1 kHz physics on the sensor estimator.

The flight is the tests' standard one on the default airframe of `mavsitl run` (pelican, MavFull):
pre-arm, takeoff to 10 m, 30 s hold, a 4-waypoint 50 m square, RTL, landing, auto-disarm; all in one
Simulator (physics 1 kHz RK4, sensors, EKF, controllers). ``mission_realtime_factor`` is simulated
seconds per wall second over the whole flight (start-up and the compile cache excluded).

``mission_wind_realtime_factor``: the same flight in a 5 m/s wind with moderate Dryden turbulence
and body drag on the airframe; ``wind_tick_cost_pct`` is what the wind adds to the mean tick.
"""

from __future__ import annotations

import time


def fly_standard_mission(
    airframe: str = "pelican",
    *,
    seed: int = 0,
    hold_s: float = 30.0,
    truth: bool = False,
    log_rate_hz: float = 0.0,
    max_s: float = 600.0,
    wind: dict | None = None,
    drag_N_per_m_s: float = 0.0,
):
    """(sim, script) after the standard flight; raises RuntimeError if the script failed."""
    from mavsitl.autopilot.script import FlightScript, standard_plan
    from mavsitl.engine.simulator import Simulator

    af: object = airframe
    if drag_N_per_m_s:
        import dataclasses

        from mavsitl.physics.airframe import BodyDrag, load_airframe

        drag = BodyDrag(linear_N_per_m_s=(drag_N_per_m_s,) * 3)
        af = dataclasses.replace(load_airframe(airframe), drag=drag)
    sim = Simulator.from_options(
        airframe=af, seed=seed, truth=truth, log_rate_hz=log_rate_hz, params={"RTL_RETURN_ALT": 15.0},
        wind=wind,
    )
    script = FlightScript(standard_plan(sim.home, hold_s=hold_s))
    sim.on_step.append(lambda s: script.step(s.autopilot))
    sim.run(predicate=lambda s: script.done, max_us=int(max_s * 1e6))
    if script.state != "done":
        raise RuntimeError(f"standard mission {script.state}: {script.failure}")
    return sim, script


def bench_mission(quick: bool = False) -> dict:
    # Warm the compile caches (numba) so the figure is the steady-state loop.
    fly_standard_mission(hold_s=1.0, max_s=120.0)
    t0 = time.perf_counter()
    sim, _ = fly_standard_mission(hold_s=5.0 if quick else 30.0)
    wall = time.perf_counter() - t0
    tick_us = wall / sim.ticks * 1e6
    t0 = time.perf_counter()
    windy, _ = fly_standard_mission(hold_s=5.0 if quick else 30.0, wind=WINDY, drag_N_per_m_s=0.25)
    wall_w = time.perf_counter() - t0
    tick_w_us = wall_w / windy.ticks * 1e6
    return {
        "mission_realtime_factor": round(sim.t_s / wall, 1),
        "mission_sim_s": round(sim.t_s, 3),
        "mission_wall_s": round(wall, 3),
        "mission_tick_us": round(tick_us, 1),
        "mission_wind_realtime_factor": round(windy.t_s / wall_w, 1),
        "wind_tick_cost_pct": round(100.0 * (tick_w_us / tick_us - 1.0), 1),
    }


WINDY = {"speed_m_s": 5.0, "from_deg": 250.0, "turbulence": "moderate"}
