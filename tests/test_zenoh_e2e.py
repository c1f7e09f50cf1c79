"""The Zenoh mirror of a real `mavsitl run` (built-in autopilot, sensors, GCS off) in another process.

The subscriber here decodes the state key's rows: its samples come at the configured rate, and the
values equal the run's own log of the same steps (`--log`, recorded at 50 Hz on the same 20 ms grid)
bit for bit.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mavsitl.link import zenoh_schema as S
from mavsitl.link.zenoh_mirror import free_loopback_port, session_config

zenoh = pytest.importorskip("zenoh")


def test_state_key_rate_and_values_match_the_run_log(tmp_path):
    port = free_loopback_port()
    log = tmp_path / "run.npz"
    duration_s = 20.0
    session = zenoh.open(session_config(zenoh, listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                        config_file=None))
    samples: list[dict] = []
    lock = threading.Lock()

    def on_sample(s):
        with lock:
            samples.extend(S.decode(str(s.key_expr), s.payload.to_bytes()))

    sub = session.declare_subscriber("mavsitl/e2e/state", on_sample)
    proc = subprocess.Popen(
        [sys.executable, "-m", "mavsitl.cli", "run", "--demo", "--speed", "4", "--duration", str(duration_s),
         "--no-gcs", "--vehicle", "e2e", "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--log", str(log)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
        time.sleep(0.2)
        sub.undeclare()
        session.close()
    assert proc.returncode == 0, err
    with lock:
        got = {p["t_us"]: p for p in samples}
    # The subscriber connects while the simulator is already running: judge the 10 s that follow
    # the first sample received.
    t0 = min(got)
    assert t0 < duration_s * 1e6 - 10.5e6, f"the subscriber connected only at t = {t0} µs"
    window = [t for t in got if t0 <= t < t0 + 10_000_000]
    assert len(window) == pytest.approx(500, rel=0.05)
    assert all(t % 20_000 == 0 for t in window)
    data = np.load(log)
    t_log = np.round(data["t_s"] * 1e6).astype(np.int64)
    index = {int(t): i for i, t in enumerate(t_log)}
    matched = 0
    for t in window:
        i = index.get(t)
        if i is None:
            continue
        matched += 1
        p = got[t]
        for name in ("p_ned_m", "v_ned_m_s", "q_nb_wxyz", "omega_rad_s"):  # the same float64s
            assert p[name] == data[name][i].tolist(), (t, name)
    assert matched >= 0.95 * len(window)
    assert max(-got[t]["p_ned_m"][2] for t in window) > 5.0  # it flew
