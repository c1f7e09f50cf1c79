"""`mavsitl bench --only logs`: what logging costs at --speed max, per format.

The loop is the zenoh group's: the Simulator (pelican, MavFull, estimator, autopilot) hovering at 10 m,
ticked as fast as it goes. Each format logs the engine's rows at 50 Hz and every sensor sample (what
``mavsitl run --log`` writes; a .tlog also its HIL messages, with no ground-station link attached).
``log_overhead_pct_<fmt>`` is the extra CPU time of the process per simulated second against the
same loop with no log (CPU time, not wall: the other agents' and jobs' load on a shared machine does
not land in one segment and not the other). Each format is flown in pairs of segments, one without and
one with its log, the order alternating from pair to pair (the loop warms, the hover drifts: neither
side always comes first), ``repeats`` pairs; the figure is the median of the pairs' ratios. The
close of a log (the .npz's spool to zip, the .mcap's summary) counts in its segment.
``log_MB_per_sim_min_<fmt>`` is the size of the file (all of a .csv's files) per simulated minute.
The target (issue #18): <= 10 % for npz and mcap.
"""

from __future__ import annotations

import gc
import statistics
import tempfile
import time
from pathlib import Path

FORMATS = ("npz", "mcap", "csv", "tlog")


def _size(path: Path) -> int:
    if path.suffix == ".csv":
        return sum(p.stat().st_size for p in path.parent.glob(path.stem + ".*"))
    return path.stat().st_size


def bench_logs(quick: bool = False, repeats: int = 7) -> dict:
    from mavsitl.bench import hovering_simulator
    from mavsitl.engine.core import BLOCK_US
    from mavsitl.engine.runlog import open_run_log

    seg_s = 3.0 if quick else 10.0
    repeats = 2 if quick else repeats
    blocks = int(seg_s * 1e6) // BLOCK_US
    sim = hovering_simulator()
    # The hovering simulator keeps no log; the engine only streams rows to writers given a log rate.
    sim._log_every = max(1, round(1e6 / BLOCK_US / 50.0))
    sim.log_rate_hz = 1e6 / BLOCK_US / sim._log_every
    tick = sim.tick
    # As `mavsitl run` does before its loop: the long-lived objects out of the collector's scans, or
    # each full collection the logs' small objects trigger rescans the whole simulator.
    gc.freeze()
    ratios: dict[str, list[float]] = {f: [] for f in FORMATS}
    base_cpu: list[float] = []
    sizes: dict[str, list[float]] = {f: [] for f in FORMATS}

    def segment(path: Path | None) -> float:
        writer = None if path is None else open_run_log(sim, path)
        hooks = list(sim.on_step)
        t0 = time.process_time()
        for _ in range(blocks):
            tick()
        if writer is not None:
            # Detach as Engine.close would, the close (the .npz's spool to zip) timed with the run.
            sim._recorders.remove(writer)
            for h in hooks:
                sim.on_step.remove(h)
            writer.close()
        return time.process_time() - t0

    with tempfile.TemporaryDirectory(prefix="mavsitl-bench-logs-") as d:
        segment(None)  # warm: the first segment after the take-off pays for caches and the allocator
        for r in range(repeats):
            for fmt in FORMATS:
                path = Path(d) / f"r{r}.{fmt}"
                if r % 2 == 0:
                    without, with_log = segment(None), segment(path)
                else:
                    with_log, without = segment(path), segment(None)
                ratios[fmt].append(with_log / without)
                base_cpu.append(without)
                sizes[fmt].append(_size(path) / (seg_s / 60.0) / 1e6)
    sim.close()
    out = {"log_loop_realtime_factor": round(seg_s / statistics.median(base_cpu), 1)}
    for fmt in FORMATS:
        out[f"log_overhead_pct_{fmt}"] = round(100.0 * (statistics.median(ratios[fmt]) - 1.0), 1)
        out[f"log_MB_per_sim_min_{fmt}"] = round(statistics.median(sizes[fmt]), 2)
    return out
