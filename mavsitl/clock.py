"""Wall-clock pacing of simulated time: real time, a speed factor, or as fast as possible.

System input:  the simulated time (integer µs) at which the caller wants to act next.
System output: a wait until the wall-clock instant that maps to it, and statistics of how far the
               actual instants fell from that schedule (jitter) and how fast simulated time ran.
Parameters:    ``speed`` (simulated seconds per wall second; None = as fast as possible),
               ``spin_s`` (the last 0.1 ms of each wait is spent polling the clock, because
               ``time.sleep`` overshoots by 50–60 µs on Linux (the default timer slack); at
               250 Hz the spin costs 2.5 % of one core; 0.25 ms cost 6 % and bought nothing on a VM
               whose sleeps overshoot by milliseconds).

The schedule is ``wall(t_sim) = wall_0 + (t_sim − t_sim_0) / speed``. A caller that falls behind by
up to ``resync_s`` (0.5 s) catches up: the blocks due meanwhile run back to back, so simulated time
keeps the wall's pace on average (a VM that stops the process for 20–100 ms several times a second
made a 1× run go 0.93–0.96× when every stall over 20 ms re-anchored the schedule). An autopilot in
lockstep only sees simulated time, so the burst is invisible to it. Further behind (a debugger, a
suspended process), the schedule is re-anchored at the present instead of bursting seconds of
blocks; the late sample is recorded in the jitter statistics and every re-anchor is counted in
``resyncs``.

PX4 must be told the same factor: ``PX4_SIM_SPEED_FACTOR=<speed>`` in its environment, so that its
wall-clock timeouts (data-link and RC loss) scale with it.
"""

from __future__ import annotations

import math
import time

import numpy as np


class JitterStats:
    """Deviation of event instants from their schedule, in seconds, in a bounded ring of samples."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self._buf = np.zeros(capacity)
        self._n = 0

    def add(self, deviation_s: float) -> None:
        self._buf[self._n % len(self._buf)] = deviation_s
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, len(self._buf))

    def values_s(self) -> np.ndarray:
        return self._buf[: len(self)].copy()

    def percentile_ms(self, q: float) -> float:
        """The q-th percentile of |deviation| in ms (NaN without samples)."""
        if len(self) == 0:
            return float("nan")
        return float(np.percentile(np.abs(self._buf[: len(self)]), q) * 1e3)

    def max_ms(self) -> float:
        if len(self) == 0:
            return float("nan")
        return float(np.abs(self._buf[: len(self)]).max() * 1e3)

    def reset(self) -> None:
        self._n = 0


class Pacer:
    """Maps simulated µs to wall-clock instants and waits for them."""

    def __init__(
        self,
        speed: float | None = 1.0,
        *,
        spin_s: float = 1e-4,
        resync_s: float = 0.5,
        clock=time.perf_counter,
        sleep=time.sleep,
    ) -> None:
        if speed is not None and not (speed > 0 and np.isfinite(speed)):
            raise ValueError(
                f"speed must be a finite number > 0 or None (as fast as possible), got {speed!r}"
            )
        self.speed = speed
        self.spin_s = spin_s
        self.resync_s = resync_s
        self._clock = clock
        self._sleep = sleep
        self._anchor_wall: float | None = None
        self._anchor_sim_us = 0
        self.resyncs = 0
        self.jitter = JitterStats()
        self._start_wall: float | None = None
        self._start_sim_us = 0

    @property
    def realtime(self) -> bool:
        return self.speed is not None

    def start(self, sim_t_us: int) -> None:
        """Anchor the schedule: ``sim_t_us`` is now."""
        now = self._clock()
        self._anchor_wall, self._anchor_sim_us = now, sim_t_us
        if self._start_wall is None:
            self._start_wall, self._start_sim_us = now, sim_t_us

    def reanchor(self, sim_t_us: int) -> None:
        """Start a new schedule at the present without touching the statistics (after a pause)."""
        self._anchor_wall, self._anchor_sim_us = self._clock(), sim_t_us

    def target_wall(self, sim_t_us: int) -> float:
        assert self._anchor_wall is not None and self.speed is not None
        return self._anchor_wall + (sim_t_us - self._anchor_sim_us) * 1e-6 / self.speed

    def wait_until(self, sim_t_us: int) -> float:
        """Block until the wall instant of ``sim_t_us`` (no-op at max speed); returns the lateness in s
        (negative = early, which only happens at max speed, i.e. never here) and records it."""
        if self._anchor_wall is None:
            self.start(sim_t_us)
        if self.speed is None:
            return 0.0
        target = self.target_wall(sim_t_us)
        clock = self._clock
        now = clock()
        if target - now > self.spin_s:
            self._sleep(target - now - self.spin_s)
            now = clock()
        while now < target:
            now = clock()
        late = now - target
        if late > self.resync_s:
            self.resyncs += 1
            self.reanchor(sim_t_us)
        return late

    def record(self, sim_t_us: int, at_wall: float | None = None) -> None:
        """Record the deviation of an event that happened at ``at_wall`` (default now) from the schedule."""
        if self.speed is None or self._anchor_wall is None:
            return
        self.jitter.add((self._clock() if at_wall is None else at_wall) - self.target_wall(sim_t_us))

    def realtime_factor(self, sim_t_us: int) -> float:
        """Simulated seconds per wall second since ``start``."""
        if self._start_wall is None:
            return float("nan")
        wall = self._clock() - self._start_wall
        return (sim_t_us - self._start_sim_us) * 1e-6 / wall if wall > 0 else float("nan")


def measure_stalls(duration_s: float, *, period_s: float = 0.004, threshold_s: float = 5e-4,
                   clock=time.perf_counter) -> dict:
    """How often the machine stops a process that never sleeps: busy-read the clock for ``duration_s``
    and collect the gaps between consecutive readings longer than ``threshold_s``.

    A busy loop reads the clock every ~0.1 µs, so a longer gap is time the process was not running
    (a VM's vCPU descheduled by its host, another task on the core). ``late_sends_pct`` is the share
    of the instants of a ``period_s`` schedule (HIL_SENSOR at 250 Hz) that fall inside a gap at least
    ``threshold_s`` before its end: a send due then goes out more than ``threshold_s`` late whatever
    the pacer does, sleeping or spinning. When it exceeds 1 %, the 99th percentile of send jitter
    cannot be below ``threshold_s`` on that machine.
    """
    t0 = prev = clock()
    t_end = t0 + duration_s
    gaps: list[tuple[float, float]] = []
    while prev < t_end:
        now = clock()
        if now - prev > threshold_s:
            gaps.append((prev - t0, now - t0))
        prev = now
    wall = prev - t0
    # Schedule instants k·period_s with a < k·period_s < b − threshold_s, per gap (a, b).
    late = sum(max(0, math.ceil((b - threshold_s) / period_s) - math.floor(a / period_s) - 1)
               for a, b in gaps)
    return {
        "stalls_per_s": len(gaps) / wall,
        "stalled_ms_per_s": sum(b - a for a, b in gaps) * 1e3 / wall,
        "longest_stall_ms": max((b - a for a, b in gaps), default=0.0) * 1e3,
        "late_sends_pct": 100.0 * late / max(1, int(wall / period_s)),
    }
