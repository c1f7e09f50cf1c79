"""The mirror's publisher process: ring overflow, stuck children, start-up timeout, no orphans.

Every process is started here (or by a process started here) and ended by PID in a finally; every wait
has a timeout. Zenoh sessions are loopback-only with scouting off.
"""

from __future__ import annotations

import contextlib
import functools
import json
import multiprocessing
import os
import signal
import sys
import time

import numpy as np
import pytest
from test_zenoh import PUBLISHER, descendants, gone, process, read_line

from mavsitl.geodesy import Home
from mavsitl.link import zenoh_mirror as M
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.model import Vehicle

zenoh = pytest.importorskip("zenoh")

INFO = {"airframe": "iris", "airframe_params": {}, "run": {}}


def _wait_gone(pids: list[int], timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = [p for p in pids if not gone(p)]
        if not left:
            return []
        time.sleep(0.05)
    return [p for p in pids if not gone(p)]


@contextlib.contextmanager
def stopped(pid: int):
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)


@pytest.fixture
def mirror_and_subscriber():
    port = M.free_loopback_port()
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="ring", listen=(f"tcp/127.0.0.1:{port}",), ring_rows=64,
                                          process=True), INFO)
    assert m is not None
    got: list[tuple[str, dict]] = []
    session = zenoh.open(M.session_config(zenoh, listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                          config_file=None, mode="client"))
    try:
        sub = session.declare_subscriber(
            "mavsitl/ring/**", lambda s: got.append((str(s.key_expr), json.loads(s.payload.to_bytes()))))
        assert m.wait_for_subscribers(10.0) and m.wait_for_subscribers(10.0, "clock")
        yield m, got
        sub.undeclare()
    finally:
        session.close()
        m.close()


def test_a_stalled_publisher_process_loses_the_oldest_rows_counted_in_the_clock(mirror_and_subscriber):
    """The child is stopped while the loop writes 200 states into a 64-row ring: the loop never waits,
    the child publishes the newest 64, and the 136 overwritten ones are counted and reported."""
    m, got = mirror_and_subscriber
    v = Vehicle(load_airframe("iris"))
    with stopped(m.child_pid):
        t0 = time.perf_counter()
        grid = [t for t in range(0, 200 * 20_000, 1000) if m.maybe_publish_state(t, v)]
        wrote_s = time.perf_counter() - t0
    assert len(grid) == 200 and wrote_s < 0.5, wrote_s
    m.flush()
    assert m.dropped == 136
    m.publish_clock(grid[-1] + 1000, {"wall_time_s": 1.0, "real_time_factor": 1.0, "steps": 1, "links": {}})
    m.flush()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not any(k.endswith("/clock") for k, _ in list(got)):
        time.sleep(0.05)
    states = [p["t_us"] for k, p in got if k.endswith("/state")]
    assert states == grid[-64:]  # the newest rows, in order, each once
    clock = [p for k, p in got if k.endswith("/clock")]
    assert len(clock) == 1
    assert clock[0]["zenoh_dropped"] == 136 and clock[0]["zenoh_published"] == 64


def test_close_ends_a_stuck_publisher_process_within_its_timeout():
    port = M.free_loopback_port()
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="stuck", listen=(f"tcp/127.0.0.1:{port}",), process=True),
                           INFO)
    assert m is not None
    pid = m.child_pid
    try:
        os.kill(pid, signal.SIGSTOP)  # never answers, never drains, SIGTERM stays pending
        t0 = time.monotonic()
        m.close(timeout_s=1.0)
        took_s = time.monotonic() - t0
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    # close's own timeout, one second for SIGTERM, then SIGKILL (which a stopped process does not block).
    assert took_s < 3.5, took_s
    assert gone(pid)


def test_a_publisher_process_that_does_not_report_in_time_is_one_warning_and_the_in_process_mirror():
    """The process cannot start in time: one warning, no child left, and the mirror runs on the loop."""
    lines: list[str] = []
    before = {p.pid for p in multiprocessing.active_children()}
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="slow", listen=(f"tcp/127.0.0.1:{M.free_loopback_port()}",),
                                          process=True, start_timeout_s=0.001), INFO, log=lines.append)
    try:
        assert type(m) is M.ZenohMirror and not m.options.process
        assert len(lines) == 1 and "0.001 s" in lines[0] and "from the simulation loop instead" in lines[0]
        assert {p.pid for p in multiprocessing.active_children()} == before
        v = Vehicle(load_airframe("iris"))
        assert [m.maybe_publish_state(t, v) for t in (0, 10_000, 20_000)] == [True, False, True]
        m.flush()
        assert m.published == 2 and m.dropped == 0
    finally:
        if m is not None:
            m.close()


def test_the_publisher_process_exits_when_the_simulator_is_killed():
    """SIGKILL the simulator (no close, no atexit): its publisher process notices and exits."""
    port = M.free_loopback_port()
    with process([sys.executable, str(PUBLISHER), "--vehicle", "orphan", "--listen", f"tcp/127.0.0.1:{port}",
                  "--sim-s", "0.2", "--linger", "60", "--process"]) as pub:
        assert read_line(pub, 60) == "READY"
        assert json.loads(read_line(pub, 60))["done"]
        kids = descendants(pub.pid)
        spawned = []
        for pid in kids:
            with contextlib.suppress(OSError), open(f"/proc/{pid}/cmdline", "rb") as fh:
                if b"multiprocessing" in fh.read():
                    spawned.append(pid)
        assert spawned, f"no publisher process under pid {pub.pid}: {kids}"
        try:
            os.kill(pub.pid, signal.SIGKILL)
            pub.wait(10)
            assert _wait_gone(kids, 10.0) == [], "a child of the killed simulator is still running"
        finally:
            for pid in kids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


def _keep_bytes(out: list, sample) -> None:
    out.append((str(sample.key_expr), sample.payload.to_bytes()))


def test_process_and_in_process_mirrors_publish_the_same_bytes():
    """The same calls into both modes: every payload byte for byte (one encoder, two capture paths)."""
    from mavsitl.sensors.samples import BaroSample, GpsSample, ImuSample

    af = load_airframe("pelican")
    out: dict[bool, list[tuple[str, bytes]]] = {}
    for proc in (True, False):
        port = M.free_loopback_port()
        opts = M.ZenohOptions(vehicle="same", listen=(f"tcp/127.0.0.1:{port}",), process=proc)
        m = M.ZenohMirror.open(opts, INFO, home=Home())
        assert m is not None
        got: list[tuple[str, bytes]] = []
        on_sample = functools.partial(_keep_bytes, got)
        session = zenoh.open(M.session_config(zenoh, listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                              config_file=None, mode="client"))
        try:
            sub = session.declare_subscriber("mavsitl/same/**", on_sample)
            assert m.wait_for_subscribers(10.0)
            time.sleep(0.3)
            v = Vehicle(af, level="full")
            rng = np.random.default_rng(7)
            modes = ["MANUAL", "POSCTL", "AUTO.MISSION"]
            for i in range(600):
                u = np.clip(0.55 + 0.1 * rng.standard_normal(af.n_rotors), 0, 1)
                v.set_motor_commands(u)
                v.step(1)
                t = v.t_us
                if i % 4 == 0:
                    m.publish_sensor("imu", ImuSample(t, rng.standard_normal(3), rng.standard_normal(3)))
                    last_imu_us = t
                if i % 20 == 0:
                    m.publish_sensor("baro", BaroSample(t, 1013.25 + rng.standard_normal(), 15.0, float(i)))
                if i % 100 == 0:
                    m.publish_sensor("gps", GpsSample(t, 47.4 + 1e-7 * i, 8.5, 488.0, rng.standard_normal(3),
                                                      1.5, 359.9, 0.3, 0.4, 3, 11))

                def status(i=i, mode=modes[i // 250]):
                    return {"armed": i > 100, "mode": mode, "mission_item": None if i < 300 else 2,
                            "battery_voltage_V": 12.1, "battery_current_A": None,
                            "battery_remaining_pct": 80.0}

                def clock(t=t):
                    return {"wall_time_s": 0.5, "real_time_factor": 2.0, "steps": t // 1000,
                            "links": {"gcs": {"rx": 3, "tx": 4}, "hil": {}}}

                m.on_step(t, v, u, status, clock)
            m.flush()
            deadline = time.monotonic() + 10
            last = {"state": v.t_us, "sensor/imu": last_imu_us}  # the final message of two keys
            while time.monotonic() < deadline and not all(
                    any(k.endswith(suffix) and json.loads(p)["t_us"] == t for k, p in list(got))
                    for suffix, t in last.items()):
                time.sleep(0.05)
            time.sleep(0.2)  # the other keys' last messages went out in the same burst
            sub.undeclare()
        finally:
            session.close()
            m.close()
        out[proc] = got
    for proc in out:  # the counters differ by design: which mode handed over how many so far
        out[proc] = [(k, p) for k, p in out[proc] if not k.endswith("/clock")]
    by_key = {proc: {} for proc in out}
    for proc, msgs in out.items():
        for k, p in msgs:
            by_key[proc].setdefault(k, []).append(p)
    assert set(by_key[True]) == set(by_key[False]) and len(by_key[True]) == 6
    for k in by_key[True]:
        assert by_key[True][k] == by_key[False][k], k


@pytest.mark.parametrize(("ring_rows", "speed", "first_tick", "reattach", "rates"),
                         [(4096, None, False, False, {}), (4096, None, True, False, {}),
                          (128, 2.0, True, False, {}), (4096, None, False, True, {}),
                          (4096, None, True, False, {"state": 100.0, "actuators": 25.0})],
                         ids=["readings", "tapes", "tapes-rings-wrap", "reattached", "state-100-actuators-25"])
def test_both_modes_attached_to_a_simulator_publish_the_same_bytes(ring_rows, speed, first_tick, reattach,
                                                                   rates):
    """Two simulators with one seed fly the same take-off, one mirrored in process, one by the
    publisher process (its truth rows, sensor samples and flat status records): every payload but
    the clock's counters is the same, byte for byte, and the state is on the 20 ms grid. Attached
    before the first tick, the process reads the sensor samples from the kept readings (bulk copies);
    after it, from the sensor suite's tapes (its first block also holds the t = 0 samples, which the
    autopilot does not all get). With 128-row rings the sensor rings wrap around up to five times;
    paced at 2x, they hold 256 ms of the child's lag (this VM stops a process for up to ~100 ms), so
    nothing is lost. Detached at 1.2 s and attached again (the process mode reuses its row writer,
    now with tapes), the streams go on without a gap or a repeat. With the state and the commands on
    different grids the process mode's timer takes its general path (rows with either or both)."""
    from mavsitl.sim import Simulator

    out: dict[bool, dict[str, list[bytes]]] = {}
    for proc in (True, False):
        port = M.free_loopback_port()
        sim = Simulator.from_options(airframe="hexa_x", seed=11, log_rate_hz=0)
        opts = M.ZenohOptions(vehicle="twin", listen=(f"tcp/127.0.0.1:{port}",), process=proc,
                              ring_rows=ring_rows, rates_hz=rates)
        m = M.ZenohMirror.open(opts, INFO, home=sim.home)
        assert m is not None and (type(m) is not M.ZenohMirror) == proc
        got: list[tuple[str, bytes]] = []
        session = zenoh.open(M.session_config(zenoh, listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                              config_file=None, mode="client"))
        try:
            sub = session.declare_subscriber("mavsitl/twin/**", functools.partial(_keep_bytes, got))
            assert m.wait_for_subscribers(10.0)
            time.sleep(0.3)
            if first_tick:
                sim.tick()
            detach = M.attach_simulator(m, sim)
            if proc:
                assert (m._tapes is not None) == first_tick
                # which of the timer's two paths runs (the inlined one needs one grid for both keys)
                assert sim._timers[0][1].__name__ == ("due" if rates else "due_same_rate")
            sim.autopilot.takeoff(4.0)
            if reattach:
                sim.run_for(1.2 - sim.t_s, speed=speed)
                detach()
                detach = M.attach_simulator(m, sim)
                if proc:
                    assert m._tapes is not None
            sim.run_for(2.5 - sim.t_s, speed=speed)
            detach()
            if proc:
                assert m.dropped == 0
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not any(
                    k.endswith("/state") and json.loads(p)["t_us"] == 2_500_000 for k, p in list(got)):
                time.sleep(0.05)
            time.sleep(0.3)  # the other keys' last messages went out in the same burst
            sub.undeclare()
        finally:
            session.close()
            m.close()
            sim.close()
        keys: dict[str, list[bytes]] = {}
        for k, p in got:
            if not k.endswith("/clock"):  # its counters differ by design
                keys.setdefault(k, []).append(p)
        out[proc] = keys
    assert set(out[True]) == set(out[False]) and len(out[True]) == 7
    for k in out[True]:
        assert out[True][k] == out[False][k], k
    first_us = 8000 if first_tick else 4000
    state_us = round(1e6 / rates.get("state", 50.0))
    states = [json.loads(p)["t_us"] for p in out[True]["mavsitl/twin/state"]]
    # On the 4 ms ticks: the first tick at or after each multiple of the period.
    assert states == sorted({first_us, *(-(-t // 4000) * 4000 for t in range(state_us, 2_500_001, state_us))})
    act_us = round(1e6 / rates.get("actuators", 50.0))
    actuators = [json.loads(p)["t_us"] for p in out[True]["mavsitl/twin/actuators"]]
    assert actuators == [first_us, *range(act_us, 2_500_001, act_us)]
    imu = [s["t_us"] for p in out[True]["mavsitl/twin/sensor/imu"] for s in json.loads(p)["samples"]]
    # One 250 Hz sample per 4 ms tick, as the autopilot got it, from the first tick after attaching.
    assert imu == list(range(8000 if first_tick else 4000, 2_500_001, 4000))


def test_a_mirror_closed_while_attached_lets_the_simulator_fly_on():
    """close() before the detach (an error path of a caller): the timer keeps being called, nothing
    more is published or kept, and the detach afterwards is harmless."""
    from mavsitl.sim import Simulator

    sim = Simulator.from_options(airframe="iris", seed=2, log_rate_hz=0)
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="early", listen=(f"tcp/127.0.0.1:{M.free_loopback_port()}",),
                                          process=True), INFO)
    assert m is not None
    try:
        sim.tick()
        detach = M.attach_simulator(m, sim)
        sim.run_for(0.3)
        m.close()
        published = m.published
        assert published >= 15 + 15  # 50 Hz state and actuators for 0.3 s
        t_before = sim.t_us
        sim.run_for(0.3)
        assert sim.t_us == t_before + 300_000
        detach()
        assert m.published == published and sim.sensors.start_tape(250.0)["imu"].released() == 0
    finally:
        m.close()
        sim.close()


def test_the_largest_release_reaches_a_subscriber_whole():
    """Releases held back for a whole second of wall time are cut at MAX_MARKS batch marks (6.4 s of
    simulated time at 10 batches a second, ~300 KB of sensor batches put at once): a subscriber that
    reads on gets every IMU sample of 20 simulated seconds at full speed, none lost in Zenoh's
    transmit queue (its tail was dropped silently with the loop's queue: 4 batches, no wait)."""
    from mavsitl.link.zenoh_process import MAX_MARKS
    from mavsitl.sim import Simulator

    assert MAX_MARKS == 64
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    port = M.free_loopback_port()
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="burst", listen=(f"tcp/127.0.0.1:{port}",), process=True,
                                          burst_interval_s=1.0), INFO, home=sim.home)
    assert m is not None
    got: list[bytes] = []
    session = zenoh.open(M.session_config(zenoh, listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                          config_file=None, mode="client"))
    try:
        sub = session.declare_subscriber("mavsitl/burst/sensor/imu",
                                         lambda s: got.append(s.payload.to_bytes()))
        assert m.wait_for_subscribers(10.0, "imu")
        sim.tick()  # attached after the first tick: the tapes, one batch per 100 ms mark
        t0 = sim.t_us
        detach = M.attach_simulator(m, sim)
        sim.run_for(20.0)
        detach()
        want = list(range(t0 + 4000, sim.t_us + 1, 4000))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and \
                sum(len(json.loads(p)["samples"]) for p in list(got)) < len(want):
            time.sleep(0.05)
        sub.undeclare()
        assert m.dropped == 0
    finally:
        session.close()
        m.close()
        sim.close()
    assert [s["t_us"] for p in got for s in json.loads(p)["samples"]] == want
