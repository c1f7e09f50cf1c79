"""Child processes in tests: start, read with a timeout, and end only what the test started."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def end(p: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGKILL p by its PID unless it has been reaped already (then its PID may be another process's);
    a stopped process is continued first, so that it can die."""
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p.pid, signal.SIGCONT)
            os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout_s)


@contextlib.contextmanager
def process(args: list[str], **kw):
    """A child with stdout and stderr as text pipes, ended at exit (also when the test fails)."""
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, **kw)
    try:
        yield p
    finally:
        end(p)
        for stream in (p.stdout, p.stderr):
            if stream:
                stream.close()


def read_line(p: subprocess.Popen, timeout_s: float) -> str:
    """One stdout line of p, or fail after timeout_s (readline alone could wait forever)."""
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(p.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout_s)
    if not box:
        raise AssertionError(f"no output from pid {p.pid} within {timeout_s} s")
    if not box[0]:
        raise AssertionError(f"pid {p.pid} exited ({p.poll()}): {p.stderr.read()}")
    return box[0].strip()
