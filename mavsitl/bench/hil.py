"""`mavsitl bench` figures of the HIL link, against an echo autopilot in another process.

- ``hil_lockstep_realtime_factor``: lockstep over UDP at ``--speed max``, iris, 1 kHz physics, the
  full sensor suite, HIL_STATE_QUATERNION at PX4's 5000 µs; simulated s per wall s once lockstep runs.
- ``hil_cpu_ms_per_sim_s``: in the same run, mavsitl's own CPU time (this process's user + system,
  all threads) per simulated second: what the simulator costs the machine, apart from the autopilot.
- ``realtime_jitter_p99_ms``: at 1×, the 99th percentile of |send time − schedule| of HIL_SENSOR.
- ``realtime_cpu_pct``: this process's CPU time over the same window, % of one core.
- ``machine_late_sends_pct``: the share of a 250 Hz schedule's instants at which the machine had
  stopped even a busy process for long enough to make that send > 0.5 ms late
  (``mavsitl.clock.measure_stalls``): the floor under the jitter figure, whatever the pacer does.

The echo autopilot is ``tests/px4_standin.py --mode echo`` when the source tree is present, else an
equivalent built-in copy of its loop (``_echo_main``) run with ``python -m mavsitl.bench.hil``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time


def _start_echo(hover_u: float, spin: bool) -> tuple[subprocess.Popen, int]:
    cmd = [
        sys.executable,
        "-m",
        "mavsitl.bench.hil",
        "--echo",
        str(hover_u),
        "spin" if spin else "block",
    ]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    if not line.startswith("PORT "):
        p.kill()
        raise RuntimeError(f"echo autopilot did not start: {line!r} {p.stderr.read()}")
    return p, int(line.split()[1])


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def _measure(speed: float | None, sim_s: float) -> dict:
    from mavsitl.engine.hil_server import HilOptions, build_server

    opts = HilOptions(hil_uri="udpout:127.0.0.1:14560", speed=speed, status_interval_s=0)
    probe = build_server(opts)  # only for the hover command of the airframe
    hover_u = probe.vehicle.airframe.hover_command()
    probe.close()
    echo, port = _start_echo(hover_u, spin=speed is None)
    try:
        opts = HilOptions(hil_uri=f"udpout:127.0.0.1:{port}", speed=speed, status_interval_s=0)
        marks: dict = {}

        def on_step(vehicle, block, u) -> None:
            if "t0" not in marks and server.lockstep:
                marks["t0"] = (time.perf_counter(), time.process_time(), vehicle.t_us)

        server = build_server(opts, on_step=on_step).open()
        stop = threading.Event()
        server.run(stop, duration_s=sim_s)
        wall1, cpu1, t1 = time.perf_counter(), time.process_time(), server.vehicle.t_us
        server.close()
        if "t0" not in marks:
            raise RuntimeError("the echo autopilot never answered: no lockstep")
        wall0, cpu0, t0 = marks["t0"]
        return {
            "rtf": (t1 - t0) * 1e-6 / (wall1 - wall0),
            "cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
            "cpu_ms_per_sim_s": 1e3 * (cpu1 - cpu0) / ((t1 - t0) * 1e-6),
            "jitter_p99_ms": server.pacer.jitter.percentile_ms(99),
            "jitter_p90_ms": server.pacer.jitter.percentile_ms(90),
            "jitter_p50_ms": server.pacer.jitter.percentile_ms(50),
            "jitter_max_ms": server.pacer.jitter.max_ms(),
            "snapshot": server.snapshot(),
        }
    finally:
        _stop(echo)


def bench_hil(quick: bool = False, realtime_s: float | None = None) -> dict:
    """The HIL figures; ``realtime_s`` shortens the 30 s real-time measurement (quick: 5 s)."""
    lock = _measure(None, 10.0 if quick else 60.0)
    rt_s = realtime_s if realtime_s is not None else (5.0 if quick else 30.0)
    rt = _measure(1.0, rt_s)
    from mavsitl.clock import measure_stalls

    stalls = measure_stalls(2.0 if quick else 5.0)
    return {
        "hil_lockstep_realtime_factor": round(lock["rtf"], 1),
        "hil_exchange_us": round(1e6 * 0.004 / lock["rtf"], 1),
        "hil_cpu_ms_per_sim_s": round(lock["cpu_ms_per_sim_s"], 1),
        "realtime_jitter_p99_ms": round(rt["jitter_p99_ms"], 3),
        "realtime_jitter_p90_ms": round(rt["jitter_p90_ms"], 3),
        "realtime_jitter_p50_ms": round(rt["jitter_p50_ms"], 3),
        "realtime_cpu_pct": round(rt["cpu_pct"], 1),
        "realtime_jitter_max_ms": round(rt["jitter_max_ms"], 3),
        "realtime_resyncs": rt["snapshot"]["pacer_resyncs"],
        "realtime_window_s": rt_s,
        # The machine itself: how often it stops a busy process (see clock.measure_stalls); above 1 %
        # late sends, realtime_jitter_p99_ms <= 0.5 is out of any pacer's reach.
        "machine_stalls_per_s": round(stalls["stalls_per_s"], 1),
        "machine_late_sends_pct": round(stalls["late_sends_pct"], 2),
        "machine_longest_stall_ms": round(stalls["longest_stall_ms"], 1),
    }


def _echo_main(hover_u: float, spin: bool) -> int:
    """The minimal echo autopilot: bind UDP, answer each HIL_SENSOR at hover (PX4's -u mode)."""
    import select
    import socket

    from pymavlink.dialects.v20 import common as m2

    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    print(f"PORT {s.getsockname()[1]}", flush=True)
    controls = [hover_u] * 4 + [0.0] * 12
    msg = m2.MAVLink_hil_actuator_controls_message(0, controls, 129, 1)
    sensor_id = m2.MAVLINK_MSG_ID_HIL_SENSOR
    idle_since = time.monotonic()
    while True:
        # At max speed busy-poll (a core of its own): the figure is mavsitl's cost, not this process's
        # wake-up latency. At 1x block, as PX4 does, so as not to steal the simulator's core.
        try:
            data, peer = s.recvfrom(65536)
        except BlockingIOError:
            if not spin or time.monotonic() - idle_since > 0.002:
                select.select([s], [], [], 30.0 if time.monotonic() - idle_since < 30.0 else 0)
                if time.monotonic() - idle_since > 30.0:
                    return 0
            continue
        idle_since = time.monotonic()
        for m in mav.parse_buffer(data) or ():
            if m.get_msgId() == sensor_id:
                msg.time_usec = m.time_usec
                s.sendto(msg.pack(mav), peer)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--echo":
        sys.exit(_echo_main(float(sys.argv[2]), sys.argv[3] == "spin"))
    print(json.dumps(bench_hil(quick="--quick" in sys.argv), indent=2))
