"""`mavsitl run` with the built-in autopilot, as a user starts it: a separate process."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from procs import process, read_line
from pymavlink.dialects.v20 import common as mav


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_demo_mission_flies_the_square_and_lands_at_home(tmp_path):
    log = tmp_path / "run.npz"
    port = _free_udp_port()
    proc = subprocess.run(
        [sys.executable, "-m", "mavsitl.cli", "run", "--demo", "--speed", "max", "--duration", "120",
         "--no-zenoh", "--gcs-udp", f"127.0.0.1:{port}", "--log", str(log)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "demo mission started" in proc.stdout
    data = np.load(log)
    p = data["p_ned_m"]
    assert data["t_s"][-1] == pytest.approx(120.0, abs=0.05)
    # The square's corners (20 m side at 10 m) were visited ...
    for corner in ((20, 0), (20, 20), (0, 20)):
        d = np.min(np.hypot(p[:, 0] - corner[0], p[:, 1] - corner[1]) + np.abs(p[:, 2] + 10.0))
        assert d < 2.0, f"corner {corner} missed by {d:.2f} m"
    # ... and the vehicle came back, landed within 1 m of home and disarmed.
    assert np.hypot(*p[-1, :2]) < 1.0 and p[-1, 2] == 0.0
    assert data["armed"][-1] == 0 and data["armed"].max() == 1


@pytest.mark.realtime
def test_default_run_is_a_px4_vehicle_for_a_ground_station():
    """The README's main job in real time: a ground station on the GCS port sees a PX4 quadrotor."""
    port = _free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", port))
    gcs.settimeout(0.5)
    proc = subprocess.Popen(
        [sys.executable, "-m", "mavsitl.cli", "run", "--no-zenoh", "--gcs-udp", f"127.0.0.1:{port}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        parser = mav.MAVLink(None)
        heartbeats = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(heartbeats) < 6:
            try:
                data = gcs.recv(4096)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT":
                    heartbeats.append((time.monotonic(), msg))
        assert len(heartbeats) >= 6
        hb = heartbeats[-1][1]
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_QUADROTOR
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        # Real time: heartbeats at 1 Hz of wall time, not at the speed of the machine. Counted after the
        # first (start-up) beat over 4 s; ±20 % tells 1x from 2x or 0.5x, and holds on this VM, whose
        # sleeps stall up to ~0.1 s and make a 1x run go ~0.93x (the pacer re-anchors after a stall).
        assert heartbeats[-1][0] - heartbeats[1][0] == pytest.approx(4.0, rel=0.2)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate(timeout=10)
        gcs.close()
    assert "airframe 'pelican'" in out and "stopped at" in out


def test_the_run_compiles_every_flight_kernel_before_its_clock_starts():
    """In a fresh interpreter, _compile_ahead leaves no numba entry point of physics, estimator, control
    or allocation that a take-off calls still to compile (or load) during the real-time run: the ones a
    flight calls afterwards are exactly those already compiled."""
    script = """
import importlib, json
from numba.core.registry import CPUDispatcher
from mavsitl.cli import run as runner
from mavsitl.engine.simulator import Simulator
MODS = ["mavsitl.physics.kernel", "mavsitl.autopilot.estimator", "mavsitl.autopilot.control",
        "mavsitl.autopilot.allocation"]
def compiled():
    out = {}
    for m in MODS:
        for name, obj in vars(importlib.import_module(m)).items():
            if isinstance(obj, CPUDispatcher):
                out[m.rsplit(".", 1)[1] + "." + name] = len(obj.signatures)
    return out
runner._compile_ahead(Simulator, {"airframe": "iris", "level": None, "seed": 4, "sensors": None,
                                  "truth": False, "home": None})
before = compiled()
sim = Simulator.from_options(airframe="iris", seed=4)
ap = sim.autopilot
sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
ap.arm(); ap.takeoff(8.0); sim.run_for(15.0)
print(json.dumps([before, compiled()]))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    import json

    before, after = json.loads(out.stdout.strip().splitlines()[-1])
    assert after == before
    for name in ("kernel.rk4_steps", "estimator.predict", "estimator.fuse", "control.control_step",
                 "allocation.allocate", "allocation.unallocated_wrench"):
        assert before[name] >= 1, name


def test_the_zenoh_clock_carries_each_gcs_links_counters():
    """`mavsitl run` with a ground station that sends HEARTBEATs: the clock key's ``links`` holds the
    gcs link's counters, never decreasing, its datagrams sent equal to what the station got up to the
    last clock (within the ticks after it), its messages received at most the station's heartbeats."""
    import json

    zenoh = pytest.importorskip("zenoh")
    from mavsitl.link.zenoh_mirror import free_loopback_port, session_config

    gs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gs.bind(("127.0.0.1", 0))
    gs.settimeout(0.05)
    zport = free_loopback_port()
    session = zenoh.open(session_config(zenoh, listen=(), connect=(f"tcp/127.0.0.1:{zport}",),
                                        config_file=None))
    clocks: list[dict] = []
    sub = session.declare_subscriber("mavsitl/lk/clock",
                                     lambda s: clocks.append(json.loads(s.payload.to_bytes())))
    proc = subprocess.Popen(
        [sys.executable, "-m", "mavsitl.cli", "run", "--speed", "2", "--duration", "6", "--vehicle", "lk",
         "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--gcs-udp", f"127.0.0.1:{gs.getsockname()[1]}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got, heartbeats, vehicle = 0, 0, None
    me = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    try:
        deadline = time.monotonic() + 60
        next_hb = 0.0
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                _, vehicle = gs.recvfrom(65536)
                got += 1
            except TimeoutError:
                pass
            if vehicle is not None and time.monotonic() >= next_hb:
                gs.sendto(me.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(me),
                          vehicle)
                heartbeats += 1
                next_hb = time.monotonic() + 0.25
        out, err = proc.communicate(timeout=30)
        while True:  # what was still queued when the run ended
            try:
                gs.recvfrom(65536)
                got += 1
            except TimeoutError:
                break
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
        sub.undeclare()
        session.close()
        gs.close()
    assert proc.returncode == 0, err
    links = [c["links"]["gcs"] for c in clocks]
    assert len(links) >= 4, clocks
    for name in ("sent", "received", "send_errors", "bad", "peers"):
        values = [c[name] for c in links]
        assert values == sorted(values) or name == "peers", (name, values)
    last = links[-1]
    # The last clock is the run's last due step (6 s); what the station got after it is the one tick
    # that follows (the streams send ~40 messages per simulated second).
    assert clocks[-1]["t_us"] == 6_000_000
    assert got - 10 <= last["sent"] <= got
    assert 1 <= last["received"] <= heartbeats and last["bad"] == 0 and last["peers"] == 1
    assert last["send_errors"] == 0


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sigterm_ends_a_run_as_ctrl_c_does(tmp_path):
    """`docker stop`, systemd and CI timeouts send SIGTERM: the run stops at its next tick, prints its
    summary, writes its whole log and closes its mirror, with exit code 0, as after Ctrl-C."""
    log = tmp_path / "run.npz"
    with process([sys.executable, "-m", "mavsitl.cli", "run", "--speed", "max", "--duration", "100000",
                  "--gcs-udp", f"127.0.0.1:{_free_udp_port()}",
                  "--zenoh-listen", f"tcp/127.0.0.1:{_free_tcp_port()}", "--log", str(log)]) as proc:
        lines = [read_line(proc, 60)]
        while "Ctrl-C stops" not in lines[-1]:
            lines.append(read_line(proc, 60))
        assert any(x.startswith("Zenoh mirror: mavsitl/") for x in lines), lines
        time.sleep(1.0)  # a few hundred simulated seconds at full speed
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    stopped = [x for x in out.splitlines() if x.startswith("mavsitl: stopped at t = ")]
    assert len(stopped) == 1 and f"log written to {log}" in out
    t_stop_s = float(stopped[0].split("t = ")[1].split()[0])
    t_log_s = np.load(log)["t_s"]
    # It ran, faster than real time, until the signal (how fast is the bench's figure, not this test's).
    assert t_stop_s > 1.0
    assert t_log_s[-1] <= t_stop_s and t_stop_s - t_log_s[-1] < 0.2  # the log reaches the stop


def test_sigterm_ends_a_px4_run_waiting_for_its_autopilot():
    """`mavsitl run --autopilot px4` waits for PX4 on its HIL port; SIGTERM ends the wait as Ctrl-C
    does: the server closes and prints its final counters, exit code 0."""
    with process([sys.executable, "-m", "mavsitl.cli", "run", "--autopilot", "px4", "--no-zenoh",
                  "--hil", f"tcpin:127.0.0.1:{_free_tcp_port()}"]) as proc:
        while "Zenoh mirror:" not in read_line(proc, 60):  # the startup block's last line
            pass
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert any(x.startswith("final: ") for x in out.splitlines()), out
