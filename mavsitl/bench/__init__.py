"""`mavsitl bench`: the performance figures, measured on this machine.

Each group is measured by the module that owns the hot path; this module only collects them. Figures
are wall-clock measurements, so they vary by a few percent between runs; compare before/after on the
same machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from importlib import import_module
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mavsitl.engine.simulator import Simulator

GROUPS: dict[str, tuple[str, str]] = {
    "physics": ("mavsitl.bench", "bench_physics"),
    "sensors": ("mavsitl.bench.sensors", "bench_sensors"),
    "hil": ("mavsitl.bench.hil", "bench_hil"),
    "mission": ("mavsitl.bench.mission", "bench_mission"),
    "zenoh": ("mavsitl.bench", "bench_zenoh_on_the_simulator"),
    "soak": ("mavsitl.bench.soak", "bench_soak"),
    "logs": ("mavsitl.bench.logs", "bench_logs"),
    "suite": ("mavsitl.bench.suite", "bench_suite"),
}


def _best_of(fn: Callable[[], float], repeats: int) -> float:
    return min(fn() for _ in range(repeats))


def bench_physics(quick: bool = False) -> dict:
    """physics_realtime_factor, batch_vehicle_steps_per_s, startup_s (see the physics issue)."""
    import numpy as np

    from mavsitl.physics.airframe import load_airframe
    from mavsitl.physics.model import Vehicle, VehicleBatch

    af = load_airframe("iris")
    steps = 20_000 if quick else 100_000

    def single() -> float:
        # One vehicle, MavFull, 1 kHz RK4, one Python call per step (the loop's real call pattern).
        v = Vehicle(af, level="full")
        v.set_motor_commands(np.full(4, af.hover_command() * 1.02))
        step = v.step
        t0 = time.perf_counter()
        for _ in range(steps):
            step(1)
        return time.perf_counter() - t0

    wall = _best_of(single, 3)
    n_batch = 1000
    batch_steps = 200 if quick else 1000

    def batch() -> float:
        b = VehicleBatch(af, n_batch, level="full")
        b.INP[:, :4] = af.hover_command() * 1.02 * af.motor.max_voltage_V
        t0 = time.perf_counter()
        for _ in range(batch_steps):
            b.step()
        return time.perf_counter() - t0

    bwall = _best_of(batch, 3)
    return {
        "physics_realtime_factor": round(steps * 1e-3 / wall, 1),
        "physics_step_us": round(wall / steps * 1e6, 3),
        "batch_vehicle_steps_per_s": round(n_batch * batch_steps / bwall),
        "startup_s": round(measure_startup(), 3),
    }


def measure_startup() -> float:
    """Import plus first step in a fresh interpreter (the compile cache is warm after the first run)."""
    code = (
        "import time; t0 = time.perf_counter();"
        "from mavsitl.physics.airframe import load_airframe;"
        "from mavsitl.physics.model import Vehicle;"
        "v = Vehicle(load_airframe('iris')); v.step(1);"
        "print(time.perf_counter() - t0)"
    )
    cmd = [sys.executable, "-c", code]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)  # warms the cache if it was cold
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return time.perf_counter() - t0


def hovering_simulator() -> Simulator:
    """The zenoh group's loop: a pelican (seed 0, no log) past its pre-arm checks, 15 s after a
    take-off to 10 m (also tools/mirror_callgrind.py's twins)."""
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(airframe="pelican", seed=0, log_rate_hz=0)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=60_000_000)
    ap.takeoff(10.0)
    ap.arm()
    sim.run_for(15.0)
    return sim


def bench_zenoh_on_the_simulator(quick: bool = False) -> dict:
    """zenoh_overhead_pct on the loop `mavsitl run` runs: the Simulator (physics, sensors, estimator,
    autopilot) hovering at 10 m, with the mirror attached (state, every sensor sample, actuators,
    status, clock at their default rates) on vs off, a subscriber decoding every key."""
    from mavsitl.engine.simulator import BLOCK_US
    from mavsitl.link.zenoh_mirror import attach_simulator, bench_zenoh

    sim = hovering_simulator()

    def run_loop(mirror, steps: int) -> None:
        # steps are 1 ms physics steps, as in the mirror's own bench; one tick is BLOCK_US of them.
        detach = None if mirror is None else attach_simulator(mirror, sim)
        try:
            for _ in range(steps * 1000 // BLOCK_US):
                sim.tick()
        finally:
            if detach is not None:
                detach()  # hands the last samples to Zenoh: the loop's own work, timed

    figures = bench_zenoh(quick=quick, run_loop=run_loop)
    sim.close()
    return figures


def run(only: list[str] | None = None, quick: bool = False) -> dict:
    figures: dict = {"python": sys.version.split()[0], "cpu_count": os.cpu_count()}
    for group, (modname, fn) in GROUPS.items():
        if only and group not in only:
            continue
        try:
            mod = import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name != modname:
                raise
            figures[f"{group}_skipped"] = "not built yet"
            continue
        figures.update(getattr(mod, fn)(quick=quick))
    return figures
