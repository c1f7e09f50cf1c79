"""Wall-clock pacing and the machine-stall meter, on scripted clocks (no real waiting)."""

from __future__ import annotations

import pytest

from mavsitl.clock import Pacer, measure_stalls


class ScriptedClock:
    """A clock that advances 10 µs per reading, plus the gaps it is given at given instants."""

    def __init__(self, gaps_s: dict[float, float], step_s: float = 1e-5) -> None:
        self.t_us = 0
        self.step_us = round(step_s * 1e6)
        self.gaps_us = {round(at * 1e6): round(g * 1e6) for at, g in gaps_s.items()}

    def __call__(self) -> float:
        self.t_us += self.step_us + self.gaps_us.pop(self.t_us, 0)
        return self.t_us * 1e-6


def test_measure_stalls_counts_the_gaps_and_the_sends_they_make_late():
    # 1 s of clock time read every 10 µs, with three gaps: 2 ms from 0.1001 s (no 4 ms instant inside),
    # 10 ms from 0.5001 s (the instants 0.504 and 0.508 inside, each more than 0.5 ms before its end)
    # and 0.4 ms (under the 0.5 ms threshold: not a stall). Each gap adds one 10 µs reading step.
    clock = ScriptedClock({0.10010: 0.002, 0.50010: 0.010, 0.90010: 0.0004})
    got = measure_stalls(1.0, clock=clock)
    assert got["stalls_per_s"] == pytest.approx(2.0, rel=1e-4)
    assert got["longest_stall_ms"] == pytest.approx(10.01, abs=1e-6)
    assert got["stalled_ms_per_s"] == pytest.approx(2.01 + 10.01, rel=1e-4)
    assert got["late_sends_pct"] == pytest.approx(100 * 2 / 250, rel=1e-12)  # 2 of 250 instants


def test_a_gap_that_ends_just_after_an_instant_does_not_count_as_late():
    # A 1.3 ms stall from 0.103 s ends 0.3 ms after the 0.104 s instant: that send is late by less
    # than the threshold, so the stall counts but no late send does.
    got = measure_stalls(0.2, clock=ScriptedClock({0.1030: 0.0013}))
    assert got["late_sends_pct"] == 0.0 and got["stalls_per_s"] == pytest.approx(5.0, rel=1e-4)
    # A 0.48 ms gap (0.49 ms between readings) is no stall at all.
    got = measure_stalls(0.2, clock=ScriptedClock({0.1039: 0.00048}))
    assert got["stalls_per_s"] == 0.0 and got["longest_stall_ms"] == 0.0


class FakeTime:
    """perf_counter and sleep of a scripted machine: sleep overshoots by a fixed amount."""

    def __init__(self, overshoot_s: float = 0.0) -> None:
        self.now = 100.0
        self.overshoot_s = overshoot_s
        self.slept: list[float] = []

    def clock(self) -> float:
        self.now += 1e-6  # every reading costs a microsecond, so a spin loop ends
        return self.now

    def sleep(self, d: float) -> None:
        self.slept.append(d)
        self.now += d + self.overshoot_s


def test_pacer_keeps_the_schedule_at_a_speed_factor():
    t = FakeTime(overshoot_s=1e-4)  # less than the spin margin: the spin absorbs it
    pacer = Pacer(2.0, spin_s=2.5e-4, clock=t.clock, sleep=t.sleep)
    pacer.start(0)
    start = t.now
    for k in range(1, 101):
        late = pacer.wait_until(k * 4000)
        assert 0.0 <= late < 5e-6
    # 100 blocks of 4 ms simulated at 2x: 0.2 s of wall time, each sleep 2 ms minus the spin margin.
    assert t.now - start == pytest.approx(0.2, abs=1e-5)
    assert pacer.resyncs == 0
    assert pacer.realtime_factor(400_000) == pytest.approx(2.0, rel=1e-4)


def test_pacer_catches_up_a_short_stall_and_reanchors_after_a_long_one():
    t = FakeTime()
    pacer = Pacer(1.0, clock=t.clock, sleep=t.sleep)
    pacer.start(0)
    start = t.now
    pacer.wait_until(4000)
    t.now += 0.100  # a VM stall of 100 ms, under resync_s (0.5 s): the schedule is kept
    late = pacer.wait_until(8000)
    assert late == pytest.approx(0.100 - 0.004, abs=1e-4) and pacer.resyncs == 0
    # The blocks due during the stall run back to back, then the pace is the wall's again: 1 s of
    # simulated time still takes 1 s of wall time.
    for k in range(3, 251):
        pacer.wait_until(k * 4000)
    assert t.now - start == pytest.approx(1.0, abs=1e-4)
    # A 2 s pause (a debugger): re-anchored at the present, counted, the next block 4 ms later.
    t.now += 2.0
    late = pacer.wait_until(1_004_000)
    assert late == pytest.approx(2.0 - 0.004, abs=1e-4) and pacer.resyncs == 1
    before = t.now
    assert pacer.wait_until(1_008_000) < 5e-6
    assert t.now - before == pytest.approx(0.004, abs=1e-5)


def test_pacer_rejects_a_bad_speed():
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="speed must be a finite number > 0"):
            Pacer(bad)
