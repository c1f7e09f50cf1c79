"""`mavsitl bench --only mission`: a mission flown in-process at 1 kHz physics on the sensor estimator.

The flight is the tests' standard one on the default airframe of `mavsitl run` (pelican, MavFull):
pre-arm, takeoff to 10 m, 30 s hold, a 4-waypoint 50 m square, RTL, landing, auto-disarm; all in one
Simulator (physics 1 kHz RK4, sensors, EKF, controllers). ``mission_realtime_factor`` is simulated
seconds per wall second over the whole flight (start-up and the compile cache excluded).

``mission_wind_realtime_factor``: the same flight in a 5 m/s wind with moderate Dryden turbulence
(the airframe's own body and rotor drag act in every flight). ``wind_tick_cost_pct`` is what that
wind adds to the mean tick; ``turbulence_tick_cost_pct`` what the turbulence adds to a flight in the
same mean wind without it, the part the issue's 10 % bar is about. The three flights are flown in
turn, ``repeats`` times, and each figure is the median, so a change of the machine's load during the
bench hits all three alike.

``mission_startup_s``: wall seconds from the start of a ``mavsitl mission`` process (interpreter
start-up, imports, the scenario's validation, the simulator's construction, the numba cache's
loading) to its first tick, on a small fixed scenario (:data:`STARTUP_SCENARIO`); the median of
``STARTUP_RUNS`` processes after one that warms the compile cache. The child stops at its first tick,
which it reports on stdout as ``time.monotonic()`` (one clock for both processes on Linux and macOS).
``mission_startup_cpu_s`` is the CPU time (user + system) of the same processes, start to exit at
that tick: on a machine shared with other work it moves much less than the wall time.
"""

from __future__ import annotations

import time

STARTUP_RUNS = 5
STARTUP_SCENARIO = """\
name = "startup"
airframe = "pelican"
seed = 1
duration_s = 1.0
end = "duration"
"""
# The child: `mavsitl mission FILE`, with the engine's tick replaced by "print the clock and leave".
# Importing the engine first changes nothing a run would not import anyway.
_STARTUP_CHILD = """\
import os, sys, time
from mavsitl.engine import core
def _first_tick(self, *args, **kwargs):
    sys.stdout.write("first tick %r\\n" % time.monotonic())
    sys.stdout.flush()
    os._exit(0)
core.Engine.tick = _first_tick
from mavsitl.cli import main
sys.exit(main(["mission", sys.argv[1]]))
"""


def measure_mission_startup(runs: int = STARTUP_RUNS) -> tuple[float, float]:
    """Median (wall s, CPU s) from process start to the first tick of `mavsitl mission` (module doc)."""
    import resource
    import statistics
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "startup.toml"
        path.write_text(STARTUP_SCENARIO)
        cmd = [sys.executable, "-c", _STARTUP_CHILD, str(path)]
        out, cpu = [], []
        for k in range(runs + 1):  # the first warms the compile cache
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.monotonic()
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            line = next((x for x in res.stdout.splitlines() if x.startswith("first tick ")), None)
            if line is None:
                raise RuntimeError(f"mission_startup_s: the child never ticked (exit {res.returncode}): "
                                   f"{res.stderr.strip().splitlines()[-1:] or res.stdout.strip()}")
            if k:
                out.append(float(line.split()[-1]) - t0)
                cpu.append(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
    return statistics.median(out), statistics.median(cpu)


def fly_standard_mission(
    airframe: str = "pelican",
    *,
    seed: int = 0,
    hold_s: float = 30.0,
    truth: bool = False,
    log_rate_hz: float = 0.0,
    max_s: float = 600.0,
    wind: dict | None = None,
):
    """(sim, script) after the standard flight; raises RuntimeError if the script failed."""
    from mavsitl.autopilot.script import FlightScript, standard_plan
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(
        airframe=airframe, seed=seed, truth=truth, log_rate_hz=log_rate_hz, params={"RTL_RETURN_ALT": 15.0},
        wind=wind,
    )
    script = FlightScript(standard_plan(sim.home, hold_s=hold_s))
    sim.on_step.append(lambda s: script.step(s.autopilot))
    sim.run(predicate=lambda s: script.done, max_us=int(max_s * 1e6))
    if script.state != "done":
        raise RuntimeError(f"standard mission {script.state}: {script.failure}")
    return sim, script


def bench_mission(quick: bool = False, repeats: int = 3) -> dict:
    import statistics

    from mavsitl.engine.core import BLOCK_US

    # Warm the compile caches (numba) so the figure is the steady-state loop.
    fly_standard_mission(hold_s=1.0, max_s=120.0)
    hold_s = 5.0 if quick else 30.0
    flights = {"calm": None, "mean_wind": MEAN_WIND, "turbulent": WINDY}
    tick_us: dict[str, list[float]] = {name: [] for name in flights}
    walls: list[float] = []
    sim_s = 0.0
    for _ in range(1 if quick else repeats):
        for name, wind in flights.items():
            t0 = time.perf_counter()
            sim, _ = fly_standard_mission(hold_s=hold_s, wind=wind)
            wall = time.perf_counter() - t0
            tick_us[name].append(wall / sim.ticks * 1e6)
            if name == "calm":
                walls.append(wall)
                sim_s = sim.t_s
    med = {name: statistics.median(v) for name, v in tick_us.items()}
    startup_s, startup_cpu_s = measure_mission_startup(3 if quick else STARTUP_RUNS)
    return {
        "mission_realtime_factor": round(BLOCK_US / med["calm"], 1),
        "mission_sim_s": round(sim_s, 3),
        "mission_wall_s": round(statistics.median(walls), 3),
        "mission_tick_us": round(med["calm"], 1),
        "mission_wind_realtime_factor": round(BLOCK_US / med["turbulent"], 1),
        "wind_tick_cost_pct": round(100.0 * (med["turbulent"] / med["calm"] - 1.0), 1),
        "turbulence_tick_cost_pct": round(100.0 * (med["turbulent"] / med["mean_wind"] - 1.0), 1),
        "mission_startup_s": round(startup_s, 3),
        "mission_startup_cpu_s": round(startup_cpu_s, 3),
    }


MEAN_WIND = {"speed_m_s": 5.0, "from_deg": 250.0}
WINDY = {**MEAN_WIND, "turbulence": "moderate"}
