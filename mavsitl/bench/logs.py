"""`mavsitl bench --only logs`: what logging costs at --speed max, per format.

The loop is the zenoh group's: the Simulator (pelican, MavFull, estimator, autopilot) hovering at 10 m,
ticked as fast as it goes. Each format logs the engine's rows at 50 Hz and every sensor sample (what
``mavsitl run --log`` writes; a .tlog also its HIL messages, with no ground-station link attached).
``log_overhead_pct_<fmt>`` is the extra CPU time of the process per simulated second against the
same loop with no log (CPU time, not wall: the load of other processes on a shared machine does not
land on one side only). Each format's writer stays open over ``pairs`` pairs of short segments (2 s
simulated), one segment with it attached, one without, the order alternating from pair to pair, so
the two sides of a pair see the same machine, the same hover and the same caches; the figure is the
median of the pairs' ratios plus the writer's close (the .npz's spool to zip, the .mcap's summary)
spread over its segments. ``log_MB_per_sim_min_<fmt>`` is the size of the file (all of a .csv's
files) per simulated minute. The target (issue #18): <= 10 % for npz and mcap.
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


def bench_logs(quick: bool = False, pairs: int = 25) -> dict:
    from mavsitl.bench import hovering_simulator
    from mavsitl.engine.core import BLOCK_US
    from mavsitl.engine.runlog import open_run_log

    seg_s = 2.0
    pairs = 4 if quick else pairs
    blocks = int(seg_s * 1e6) // BLOCK_US
    sim = hovering_simulator()
    # The hovering simulator keeps no log; the engine only streams rows to writers given a log rate.
    sim._log_every = max(1, round(1e6 / BLOCK_US / 50.0))
    sim.log_rate_hz = 1e6 / BLOCK_US / sim._log_every
    tick = sim.tick
    # As `mavsitl run` does before its loop: the long-lived objects out of the collector's scans, or
    # each full collection the logs' small objects trigger rescans the whole simulator.
    gc.freeze()

    def segment() -> float:
        t0 = time.process_time()
        for _ in range(blocks):
            tick()
        return time.process_time() - t0

    out: dict = {}
    base_cpu: list[float] = []
    with tempfile.TemporaryDirectory(prefix="mavsitl-bench-logs-") as d:
        segment()  # warm: the first segment after the take-off pays for caches and the allocator
        for fmt in FORMATS:
            path = Path(d) / f"run.{fmt}"
            before = list(sim.on_step)
            writer = open_run_log(sim, path)
            hooks = [h for h in sim.on_step if h not in before]

            def attach(on: bool, hooks: list = hooks, writer: object = writer) -> None:
                # Detached as Engine.close detaches: no rows, no samples, the writer still open.
                for h in hooks:
                    (sim.on_step.append if on else sim.on_step.remove)(h)
                (sim._recorders.append if on else sim._recorders.remove)(writer)

            ratios, with_cpu = [], 0.0
            attach(False)
            for r in range(pairs):
                if r % 2 == 0:
                    without = segment()
                    attach(True)
                    with_log = segment()
                    attach(False)
                else:
                    attach(True)
                    with_log = segment()
                    attach(False)
                    without = segment()
                ratios.append(with_log / without)
                base_cpu.append(without)
                with_cpu += with_log
            t0 = time.process_time()
            writer.close()
            close_s = time.process_time() - t0
            pct = 100.0 * (statistics.median(ratios) - 1.0 + close_s / (with_cpu / statistics.median(ratios)))
            out[f"log_overhead_pct_{fmt}"] = round(pct, 1)
            out[f"log_MB_per_sim_min_{fmt}"] = round(_size(path) / (pairs * seg_s / 60.0) / 1e6, 2)
    sim.close()
    return {"log_loop_realtime_factor": round(seg_s / statistics.median(base_cpu), 1), **out}
