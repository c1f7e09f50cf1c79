"""The same flight in-process and with `mavsitl autopilot` as a separate process over UDP lockstep."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from mavsitl.autopilot.autopilot import LAND_DETECT_PERIOD_US
from mavsitl.autopilot.script import FlightScript, standard_plan
from mavsitl.engine.hil_server import HilOptions, HilServer
from mavsitl.engine.simulator import Simulator
from mavsitl.geodesy import Home
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.model import Vehicle
from mavsitl.sensors.config import SensorConfig
from mavsitl.sensors.suite import SensorSuite

SEED = 3
HOLD_S = 5.0


def _in_process(airframe: str, truth: bool):
    sim = Simulator.from_options(
        airframe=airframe, seed=SEED, params={"RTL_RETURN_ALT": 15.0}, log_rate_hz=250, truth=truth
    )
    script = FlightScript(standard_plan(sim.home, hold_s=HOLD_S))
    sim.on_step.append(lambda s: script.step(s.autopilot))
    sim.run(predicate=lambda s: script.done, max_us=300_000_000)
    assert script.state == "done", script.failure
    return sim


def _over_hil(airframe: str, truth: bool, tmp_path):
    af = load_airframe(airframe)
    home = Home()
    vehicle = Vehicle(af)
    sensors = SensorSuite(SensorConfig(), np.random.default_rng(SEED), home, af.gravity_m_s2)
    positions: dict[int, np.ndarray] = {}
    stop = threading.Event()
    seen = {"armed": False}

    def on_step(v, block, _u):
        positions[v.t_us] = v.p_ned_m.copy()
        if block.armed:
            seen["armed"] = True
        elif seen["armed"]:
            stop.set()  # the autopilot disarmed after landing

    server = HilServer(
        vehicle,
        sensors,
        HilOptions(
            hil_uri="udpin:127.0.0.1:0",
            speed=None,
            airframe=airframe,
            seed=SEED,
            status_interval_s=0.0,
            lockstep_timeout_s=5.0,
        ),
        home=home,
        on_step=on_step,
    )
    server.open()
    port = server.transport.local_address[1]
    report = tmp_path / "report.json"
    cmd = [
        sys.executable,
        "-m",
        "mavsitl.cli",
        "autopilot",
        "--hil",
        f"udpout:127.0.0.1:{port}",
        "--airframe",
        airframe,
        "--fly",
        "--hold",
        str(HOLD_S),
        "--param",
        "RTL_RETURN_ALT=15.0",
        "--timeout",
        "20",
        "--report",
        str(report),
        "--no-gcs",  # the default ground-station ports are not this test's to take
    ] + (["--truth"] if truth else [])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    thread = threading.Thread(target=server.run, args=(stop,), kwargs={"duration_s": 300.0}, daemon=True)
    try:
        thread.start()
        thread.join(timeout=240)
        out, err = proc.communicate(timeout=60)
    finally:
        stop.set()
        thread.join(timeout=10)
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        server.close()
    assert proc.returncode == 0, err.decode()
    return json.loads(report.read_text()), positions, server


@pytest.mark.parametrize("truth", [False, True], ids=["estimator", "truth"])
def test_same_flight_in_process_and_over_udp_lockstep(truth, tmp_path):
    sim = _in_process("iris", truth)
    rep, positions, server = _over_hil("iris", truth, tmp_path)
    assert rep["script_state"] == "done"
    # Lockstep: every HIL_SENSOR the autopilot saw was answered by one HIL_ACTUATOR_CONTROLS, none lost.
    assert server.counters.actuators_received == rep["ticks"]
    assert server.counters.lockstep_timeouts == 0
    assert server.counters.actuator_time_mismatch == 0
    if not truth:
        # The same flight to the tick until the touchdown: every event before the landing at the same
        # instant. From the touchdown on the feet settle flat with body rates the gyro sees, which reach
        # the autopilot in HIL_SENSOR's float32 and in process in float64: the land detector's instant
        # (10 Hz) may move by one period, never more.
        landing = next(i for i, e in enumerate(sim.autopilot.events) if e.text == "Landing detected")
        assert [e[0] for e in rep["events"]][:landing] == [e.t_us for e in sim.autopilot.events][:landing]
        assert [e[2] for e in rep["events"]] == [e.text for e in sim.autopilot.events]
        assert abs(rep["ticks"] - sim.ticks) <= LAND_DETECT_PERIOD_US // 4000
    else:
        # On raw truth rounded to cm/s and degE7 (no filter in between), the touchdown instant moves by
        # the few-cm trajectory difference (~20 ms at 0.7 m/s), which can fall across one of the 10 Hz
        # land-detector instants: the end can move by one detector period, never more.
        assert abs(rep["ticks"] - sim.ticks) <= LAND_DETECT_PERIOD_US // 4000
        assert [e[2] for e in rep["events"]] == [e.text for e in sim.autopilot.events]
    # The trajectory follows the in-process one within 5 cm at every tick.
    lg = sim.log
    t_us = np.round(lg.t_s * 1e6).astype(int)
    common = [(t, p) for t, p in zip(t_us, lg.p_ned_m, strict=False) if t <= max(positions)]
    assert len(common) >= len(t_us) - LAND_DETECT_PERIOD_US // 4000
    err = np.array([np.linalg.norm(positions[t] - p) for t, p in common])
    assert err.max() <= 0.05, f"max deviation {err.max():.4f} m at t = {common[err.argmax()][0] * 1e-6:.3f} s"
    assert [r[0] for r in rep["reached"]] == [s for s, _, _ in sim.autopilot.reached_log]
