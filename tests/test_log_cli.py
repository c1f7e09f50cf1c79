"""`mavsitl log` (summary, conversion) and what a real `mavsitl run --log` leaves after SIGTERM and
SIGKILL, in every format."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from procs import process, read_line

FORMATS = ("npz", "csv", "mcap", "tlog")
RUN = [sys.executable, "-m", "mavsitl.cli", "run", "--no-zenoh", "--no-gcs", "--demo"]


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavsitl.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo mission for 60 s at --speed max, logged as .npz."""
    d = tmp_path_factory.mktemp("demo")
    p = subprocess.run([*RUN, "--speed", "max", "--duration", "60", "--log", str(d / "run.npz")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return d


def test_summary_numbers_match_the_log(demo):
    p = _cli("log", str(demo / "run.npz"), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    with np.load(demo / "run.npz") as z:
        t, pz, v = z["t_s"], z["p_ned_m"][:, 2], z["v_ned_m_s"]
        q = z["q_nb_wxyz"]
    assert s["rows"] == len(t) and s["duration_s"] == pytest.approx(t[-1] - t[0], abs=1e-9)
    assert s["airframe"] == "pelican" and s["seed"] == 0 and s["model_level"] == "full"
    assert s["max_alt_m"] == pytest.approx(-pz.min(), abs=1e-9)
    assert s["max_horizontal_speed_m_s"] == pytest.approx(np.hypot(v[:, 0], v[:, 1]).max(), abs=1e-9)
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1, 1)))
    assert s["max_tilt_deg"] == pytest.approx(tilt.max(), abs=1e-9)
    assert [e["text"] for e in s["events"]][:1] == ["armed"]
    assert s["sensors"]["imu"]["rate_hz"] == pytest.approx(250, rel=0.01)
    assert s["crashes"] == []
    text = _cli("log", str(demo / "run.npz")).stdout
    assert f"altitude     max {s['max_alt_m']:.2f} m" in text and "airframe     pelican" in text


@pytest.mark.parametrize("ext", ["mcap", "csv", "tlog"])
def test_conversion_keeps_every_row_and_sample(demo, tmp_path, ext):
    from mavsitl.engine.logformats.read import read_log

    out = tmp_path / f"c.{ext}"
    p = _cli("log", str(demo / "run.npz"), "--to", str(out))
    assert p.returncode == 0, p.stderr
    assert p.stderr == ""  # not a TTY: no progress
    src, got = read_log(demo / "run.npz"), read_log(out)
    assert got.n == src.n
    def counts(d):
        return {k: len(s["t_s"]) for k, s in d.streams.items()}

    assert counts(got) == counts(src)
    if ext == "tlog":  # MAVLink's integers: mm and degE7 (~1 cm)
        assert np.max(np.abs(got.rows["p_ned_m"] - src.rows["p_ned_m"])) < 0.02
    else:
        for k, a in src.rows.items():
            assert np.array_equal(got.rows[k], a, equal_nan=True), k
    assert got.metadata["airframe"] == "pelican"


def test_bad_input_is_one_line(tmp_path):
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    for args, what in ((["log", str(tmp_path / "none.npz")], "no such file"),
                       (["log", str(tmp_path / "x.npz")], "cannot read"),
                       (["log", str(tmp_path / "x.npz"), "--to", str(tmp_path / "y.txt")], "unsupported")):
        p = _cli(*args)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert what in p.stderr and "Traceback" not in p.stderr


# Signals --------------------------------------------------------------------------------------------


def _wait_for_rows(path: Path, proc, timeout_s: float = 120.0) -> None:
    """Until the run's output is on disk past its start (a spool or the file itself grows)."""
    deadline = time.monotonic() + timeout_s
    cands = [path, path.with_name(path.name + ".partial.npy")]
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        if any(c.exists() and c.stat().st_size > 200_000 for c in cands):
            return
        time.sleep(0.1)
    raise AssertionError(f"no log output within {timeout_s} s")


@pytest.mark.parametrize("ext", FORMATS)
def test_sigterm_leaves_a_complete_log(tmp_path, ext):
    from mavsitl.engine.logformats.read import read_log

    log = tmp_path / f"run.{ext}"
    with process([*RUN, "--speed", "max", "--duration", "3600", "--log", str(log)]) as p:
        _wait_for_rows(log, p)
        os.kill(p.pid, signal.SIGTERM)
        out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    stopped = float(out.split("stopped at t = ")[1].split()[0])
    d = read_log(log)
    assert d.complete
    # Every row up to the stop: 50 Hz from 0.02 s.
    assert d.rows["t_s"][-1] == pytest.approx(stopped, abs=0.021)
    assert np.allclose(np.diff(d.rows["t_s"]), 0.02, atol=1e-6)
    assert len(d.streams["imu"]["t_s"]) == pytest.approx(250 * stopped, abs=3)
    assert not list(tmp_path.glob("*.partial*"))


@pytest.mark.parametrize("ext", FORMATS)
def test_sigkill_leaves_a_readable_log_missing_about_a_second(tmp_path, ext):
    """At --speed 1 the simulated time at the kill is the wall time since the loop started (the
    start-up block's last line), to within the pacing's jitter."""
    from mavsitl.engine.logformats.read import read_log

    log = tmp_path / f"run.{ext}"
    with process([*RUN, "--speed", "1", "--duration", "3600", "--log", str(log)]) as p:
        while "Ctrl-C stops" not in read_line(p, 120):
            pass
        t0 = time.monotonic()
        time.sleep(4.0)
        os.kill(p.pid, signal.SIGKILL)
        killed_at_s = time.monotonic() - t0
        p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL
    d = read_log(log.with_name(log.name + ".partial.npy") if ext == "npz" else log)
    t = d.rows["t_s"]
    # Lost: at most the second since the last flush (50 rows), plus 0.3 s for the start-up line's
    # delivery and the pacing.
    assert killed_at_s - 1.3 <= t[-1] <= killed_at_s + 0.3, (t[-1], killed_at_s)
    assert np.allclose(np.diff(t), 0.02, atol=1e-6) and t[0] == pytest.approx(0.02, abs=1e-9)
    assert len(d.streams["imu"]["t_s"]) > 200 * (killed_at_s - 1.5)


def test_a_tlog_of_instance_n_carries_system_id_1_plus_n(tmp_path):
    """PX4's `px4 -i 2` is system 3 on every link; its tlog says so, as QGroundControl's would."""
    from pymavlink import mavutil

    log = tmp_path / "i2.tlog"
    res = subprocess.run([sys.executable, "-m", "mavsitl.cli", "run", "--instance", "2", "--speed", "max",
                          "--duration", "3", "--no-gcs", "--no-zenoh", "--log", str(log)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    m = mavutil.mavlink_connection(str(log))
    systems = set()
    while (msg := m.recv_match()) is not None:
        if msg.get_type() != "BAD_DATA":
            systems.add(msg.get_srcSystem())
    assert systems == {3}
