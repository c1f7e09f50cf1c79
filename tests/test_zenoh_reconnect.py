"""`mavsitl echo` and `mavsitl run` in every start order, as real processes on loopback.

A viewer is usually started before the simulator (a dashboard, a logger, a CI job that subscribes
before the vehicle boots), and a simulator is restarted under a running viewer: the echo waits for it,
says so once, and sees every run's samples. Every process is started here and killed by PID in a
finally; every wait has a timeout.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time

import pytest
from procs import ROOT, end

from mavsitl.link.zenoh_mirror import free_loopback_port

pytest.importorskip("zenoh")

class Proc:
    """A child process whose stdout and stderr lines are collected by threads, so no read blocks."""

    def __init__(self, args: list[str]) -> None:
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.out: list[str] = []
        self.err: list[str] = []
        for stream, sink in ((self.p.stdout, self.out), (self.p.stderr, self.err)):
            threading.Thread(target=self._pump, args=(stream, sink), daemon=True).start()

    @staticmethod
    def _pump(stream, sink: list[str]) -> None:
        for line in stream:
            sink.append(line.rstrip("\n"))

    def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            if self.p.poll() is not None and not predicate():
                time.sleep(0.2)  # the pumps may still hold the last lines
                if predicate():
                    return
                raise AssertionError(f"{what}: pid {self.p.pid} exited {self.p.returncode}; "
                                     f"stderr: {self.err[-5:]}")
            time.sleep(0.02)
        raise AssertionError(f"{what}: not within {timeout_s} s; stdout tail {self.out[-3:]}, "
                             f"stderr {self.err[-5:]}")

    def kill(self) -> None:
        end(self.p)


@contextlib.contextmanager
def started(args: list[str]):
    proc = Proc(args)
    try:
        yield proc
    finally:
        proc.kill()


def run_cmd(port: int, vehicle: str, duration_s: float, speed: str = "2") -> list[str]:
    return [sys.executable, "-m", "mavsitl.cli", "run", "--no-gcs", "--speed", speed, "--duration",
            str(duration_s), "--vehicle", vehicle, "--zenoh-listen", f"tcp/127.0.0.1:{port}"]


def echo_cmd(port: int, key: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mavsitl.cli", "echo", key, "--json", "--zenoh-connect",
            f"tcp/127.0.0.1:{port}", *extra]


def states(echo: Proc, vehicle: str) -> list[int]:
    """The t_us of every state sample of ``vehicle`` the echo printed so far."""
    key = f"mavsitl/{vehicle}/state"
    return [row["payload"]["t_us"] for row in map(json.loads, list(echo.out)) if row["key"] == key]


def test_an_echo_started_first_waits_and_then_sees_the_run():
    port = free_loopback_port()
    with started(echo_cmd(port, "mavsitl/*/state", "--timeout", "120")) as echo:
        echo.wait_for(lambda: any("waiting for" in line for line in echo.err), 30, "the waiting line")
        time.sleep(1.5)  # well past the first retries: the echo must keep waiting, not give up
        assert echo.p.poll() is None, echo.err
        assert [line for line in echo.err if "waiting for" in line] == \
            [f"mavsitl echo: waiting for tcp/127.0.0.1:{port} ..."]
        with started(run_cmd(port, "first", 3.0)) as run:
            echo.wait_for(lambda: len(states(echo, "first")) >= 20, 90, "20 state samples of the run")
            run.p.wait(90)
            assert run.p.returncode == 0, run.err
    t = states(echo, "first")
    # 50 Hz on the simulated-time grid: consecutive samples 20 ms apart (Zenoh delivers in order).
    steps = {b - a for a, b in zip(t, t[1:], strict=False)}
    assert steps == {20_000}, sorted(steps)[:5]


def test_an_echo_started_after_the_run_needs_no_wait():
    port = free_loopback_port()
    with started(run_cmd(port, "up", 60.0, speed="1")) as run:
        run.wait_for(lambda: any(line.startswith("Zenoh mirror:") for line in run.out), 90, "the run's start")
        with started(echo_cmd(port, "mavsitl/up/state", "--count", "25", "--timeout", "30")) as echo:
            echo.p.wait(60)
            time.sleep(0.2)
            assert echo.p.returncode == 0, echo.err
            assert not any("waiting for" in line for line in echo.err), echo.err
            t = states(echo, "up")
            assert len(t) == 25
            assert all(b - a == 20_000 for a, b in zip(t, t[1:], strict=False)), t


def test_an_echo_sees_a_restarted_run():
    """The first run ends; a second one on the same port starts under the same echo, which sees it."""
    port = free_loopback_port()
    with started(run_cmd(port, "first", 30.0)) as first:
        first.wait_for(lambda: any(line.startswith("Zenoh mirror:") for line in first.out), 90,
                       "the first run's start")
        with started(echo_cmd(port, "mavsitl/*/state", "--timeout", "120")) as echo:
            echo.wait_for(lambda: len(states(echo, "first")) >= 10, 60, "the first run's samples")
            first.p.wait(90)
            assert first.p.returncode == 0, first.err
            n_first = len(states(echo, "first"))
            time.sleep(1.0)  # the echo has lost its peer by now
            assert echo.p.poll() is None, echo.err
            with started(run_cmd(port, "second", 3.0)) as second:
                echo.wait_for(lambda: len(states(echo, "second")) >= 20, 90, "the second run's samples")
                second.p.wait(90)
                assert second.p.returncode == 0, second.err
    assert len(states(echo, "first")) == n_first  # nothing of the first run came twice
    t2 = states(echo, "second")
    assert all(b - a == 20_000 for a, b in zip(t2, t2[1:], strict=False)), t2[:10]
    assert t2[-1] == 3_000_000, t2[-3:]  # the second run's last due state, at its --duration
