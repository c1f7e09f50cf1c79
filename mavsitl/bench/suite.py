"""`mavsitl bench --only suite`: ``suite_wall_s``, the wall time of a fixed synthetic suite run as CI
runs it (``mavsitl mission DIR --jobs 2 --quiet`` in a fresh process, process start to exit).

The suite: 30 scenario files (6 with ``--quick``) on the iris, each a take-off to 10 m, a square of
side 40 + 4k m (k the file's index) flown at PX4's default cruise speed, return and land: about 70
simulated minutes for the 30. ``suite_sim_s`` is their simulated total, ``suite_runs_per_s`` the
throughput; compare figures from the same machine.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_SCENARIO = """
name = "bench_square_{k:02d}"
airframe = "iris"
seed = {k}
duration_s = 600.0
[[mission.items]]
command = "takeoff"
alt_m = 10.0
[[mission.items]]
command = "waypoint"
north_m = {side}
east_m = 0.0
alt_m = 10.0
[[mission.items]]
command = "waypoint"
north_m = {side}
east_m = {side}
alt_m = 10.0
[[mission.items]]
command = "waypoint"
north_m = 0.0
east_m = {side}
alt_m = 10.0
[[mission.items]]
command = "rtl"
[[actions]]
on = "prearm_ok"
do = "arm"
[[actions]]
on = "armed"
do = "start_mission"
[[assert]]
check = "all_items_reached"
[[assert]]
check = "no_crash"
"""


def write_suite(d: Path, n: int) -> None:
    for k in range(n):
        (d / f"square_{k:02d}.toml").write_text(_SCENARIO.format(k=k, side=40.0 + 4.0 * k))


def bench_suite(quick: bool = False, jobs: int = 2) -> dict:
    n = 6 if quick else 30
    with tempfile.TemporaryDirectory(prefix="mavsitl-bench-suite-") as tmp:
        d = Path(tmp)
        write_suite(d, n)
        cmd = [sys.executable, "-m", "mavsitl.cli", "mission", str(d), "--jobs", str(jobs), "--quiet",
               "--report-dir", str(d / "out")]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            raise RuntimeError(f"the bench suite failed (exit {res.returncode}): {res.stdout[-2000:]}"
                               f"{res.stderr[-2000:]}")
        reports = [json.loads(p.read_text()) for p in sorted((d / "out").glob("*.report.json"))]
    sim_s = sum(r["run"]["sim_time_s"] for r in reports)
    return {
        "suite_runs": len(reports),
        "suite_jobs": jobs,
        "suite_sim_s": round(sim_s, 1),
        "suite_wall_s": round(wall, 2),
        "suite_runs_per_s": round(len(reports) / wall, 3),
        "suite_realtime_factor": round(sim_s / wall, 1),
    }
