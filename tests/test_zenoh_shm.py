"""Nothing in /dev/shm: a `mavsitl run` with its mirror and a `mavsitl echo` reading it map no shared
memory while they run and leave no file behind, whether they end normally or are killed with SIGKILL.

Zenoh 1.x turns its shared-memory transport on by default, and each session then creates
/dev/shm/<id>.zenoh that nothing removes (not even a clean close); session_config turns it off, and the
mirror has no shared memory of its own. Every process is started here and killed by PID in a finally;
every wait has a timeout.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time

import pytest
from procs import process, read_line

from mavsitl.link.zenoh_mirror import free_loopback_port

pytest.importorskip("zenoh")

SHM = "/dev/shm"


def shm_files() -> set[str]:
    return set(os.listdir(SHM))


def shm_maps(pid: int) -> list[str]:
    """The /dev/shm files a live process has mapped."""
    with open(f"/proc/{pid}/maps") as fh:
        return sorted({line.split(maxsplit=5)[-1].strip() for line in fh if f" {SHM}/" in line})


def _commands(port: int, vehicle: str, duration_s: float, speed: str) -> tuple[list[str], list[str]]:
    run = [sys.executable, "-m", "mavsitl.cli", "run", "--no-gcs", "--speed", speed,
           "--duration", str(duration_s), "--vehicle", vehicle, "--zenoh-listen", f"tcp/127.0.0.1:{port}"]
    echo = [sys.executable, "-m", "mavsitl.cli", "echo", f"mavsitl/{vehicle}/**", "--json",
            "--timeout", "60", "--zenoh-connect", f"tcp/127.0.0.1:{port}"]
    return run, echo


@pytest.mark.skipif(not os.path.isdir(SHM), reason="no /dev/shm on this machine")
def test_a_run_and_its_echo_leave_nothing_in_dev_shm():
    before = shm_files()
    port = free_loopback_port()
    run, echo = _commands(port, "shm", 5.0, "1")  # real time: the echo connects well before the end
    with process([*echo, "--count", "200"]) as e, process(run) as r:
        while "Ctrl-C stops" not in read_line(r, 60):  # the start-up block's last line: the mirror is up
            pass
        assert '"key"' in read_line(e, 30)  # the echo is connected and decoding
        mapped = {"run": shm_maps(r.pid), "echo": shm_maps(e.pid)}
        out, err = r.communicate(timeout=120)
        e.communicate(timeout=60)
    assert r.returncode == 0, err
    assert mapped == {"run": [], "echo": []}
    left = sorted(shm_files() - before)
    assert left == [], f"left in {SHM}: {left}"


@pytest.mark.skipif(not os.path.isdir(SHM), reason="no /dev/shm on this machine")
def test_a_killed_run_and_echo_leave_nothing_in_dev_shm():
    before = shm_files()
    port = free_loopback_port()
    run, echo = _commands(port, "shmkill", 100_000.0, "2")
    with process(echo) as e, process(run) as r:
        while "Ctrl-C stops" not in read_line(r, 60):
            pass
        assert '"key"' in read_line(e, 30)
        time.sleep(0.5)
        for p in (r, e):
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGKILL)
            p.wait(10)
    left = sorted(shm_files() - before)
    assert left == [], f"left in {SHM}: {left}"
