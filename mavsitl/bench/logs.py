"""`mavsitl bench --only logs`: what logging costs at --speed max, per format.

The loop is the zenoh group's: the Simulator (pelican, MavFull, estimator, autopilot) hovering at 10 m,
ticked as fast as it goes. Each format logs the engine's rows at 50 Hz and every sensor sample (what
``mavsitl run --log`` writes; a .tlog also its HIL messages, with no ground-station link attached).
``log_overhead_pct_<fmt>`` is the extra wall time per simulated second against the same loop with no
log; segments without and with each log are flown in turn, ``repeats`` times, and each figure is the
median, so a change of the machine's load hits them alike. ``log_MB_per_sim_min_<fmt>`` is the size of
the file (all of a .csv's files) per simulated minute. The target (issue #18): <= 10 % for npz and mcap.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

FORMATS = ("npz", "mcap", "csv", "tlog")


def _size(path: Path) -> int:
    if path.suffix == ".csv":
        return sum(p.stat().st_size for p in path.parent.glob(path.stem + ".*"))
    return path.stat().st_size


def bench_logs(quick: bool = False, repeats: int = 5) -> dict:
    from mavsitl.bench import hovering_simulator
    from mavsitl.engine.core import BLOCK_US
    from mavsitl.engine.runlog import open_run_log

    seg_s = 5.0 if quick else 20.0
    blocks = int(seg_s * 1e6) // BLOCK_US
    sim = hovering_simulator()
    # The hovering simulator keeps no log; the engine only streams rows to writers given a log rate.
    sim._log_every = max(1, round(1e6 / BLOCK_US / 50.0))
    sim.log_rate_hz = 1e6 / BLOCK_US / sim._log_every
    tick = sim.tick
    walls: dict[str, list[float]] = {"none": [], **{f: [] for f in FORMATS}}
    sizes: dict[str, list[float]] = {f: [] for f in FORMATS}
    with tempfile.TemporaryDirectory(prefix="mavsitl-bench-logs-") as d:
        for r in range(1 if quick else repeats):
            for fmt in ("none", *FORMATS):
                path = Path(d) / f"r{r}.{fmt}"
                writer = None if fmt == "none" else open_run_log(sim, path)
                hooks = list(sim.on_step)
                t0 = time.perf_counter()
                for _ in range(blocks):
                    tick()
                if writer is not None:
                    # Detach as Engine.close would, the close (the .npz's spool to zip) timed with the run.
                    sim._recorders.remove(writer)
                    for h in hooks:
                        sim.on_step.remove(h)
                    writer.close()
                walls[fmt].append(time.perf_counter() - t0)
                if writer is not None:
                    sizes[fmt].append(_size(path) / (seg_s / 60.0) / 1e6)
    sim.close()
    base = statistics.median(walls["none"])
    out = {"log_loop_realtime_factor": round(seg_s / base, 1)}
    for fmt in FORMATS:
        out[f"log_overhead_pct_{fmt}"] = round(100.0 * (statistics.median(walls[fmt]) / base - 1.0), 1)
        out[f"log_MB_per_sim_min_{fmt}"] = round(statistics.median(sizes[fmt]), 2)
    return out
