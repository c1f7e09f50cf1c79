"""`mavsitl bench --only soak`: does a long run's memory stay flat?

``soak_rss_growth_mb``: `mavsitl run --speed max --duration S` (the built-in autopilot, its ground-station
links and the Zenoh mirror on, no ``--log``) as a child process; its resident memory sampled from
/proc every 0.2 s wall; the figure is the largest RSS of the run's second half minus the RSS at a
quarter of it (by then every kernel is compiled and every buffer has its working size). Without a log
nothing may accumulate, so a run of an hour must stay within 20 MB; the bench flies
``soak_sim_s`` (600 s, 120 s with --quick), the same code path, and the note scales it.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_soak(quick: bool = False, sim_s: float | None = None) -> dict:
    sim_s = sim_s if sim_s is not None else (120.0 if quick else 600.0)
    cmd = [sys.executable, "-m", "mavsitl.cli", "run", "--speed", "max", "--duration", str(sim_s),
           "--gcs-udp", f"127.0.0.1:{_free_port(socket.SOCK_DGRAM)}",
           "--zenoh-listen", f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"]
    samples: list[tuple[float, float]] = []
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        deadline = time.monotonic() + 60.0 + sim_s  # well above any --speed max run here
        while p.poll() is None and time.monotonic() < deadline:
            rss = _rss_mb(p.pid)
            if rss is not None:
                samples.append((time.monotonic(), rss))
            time.sleep(0.2)
        out = p.communicate(timeout=30)[0] if p.poll() is not None else ""
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    started = next((line for line in out.splitlines() if line.startswith("mavsitl: stopped at")), None)
    if started is None or len(samples) < 8:
        raise RuntimeError(f"the soak run did not finish: {out[-400:]!r}")
    # The first samples are the start (imports, the compile-ahead flight): skip to a quarter of the run.
    n = len(samples)
    base = samples[n // 4][1]
    late = max(r for _, r in samples[n // 2:])
    wall = samples[-1][0] - samples[0][0]
    return {
        "soak_sim_s": sim_s,
        "soak_rss_mb": round(late, 1),
        "soak_rss_growth_mb": round(late - base, 2),
        "soak_wall_s": round(wall, 1),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(bench_soak(quick="--quick" in sys.argv), indent=2))
