"""The Zenoh mirror across processes, loopback only: rates, values, schema, info, listing, congestion,
sockets.

A publisher process (tests/zenoh_publisher.py) steps a Vehicle and calls the mirror as the simulator's
loop does; subscribers run in this process or as `mavsitl echo` processes. Every process is started
here and killed by PID in a finally; every wait has a timeout.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mavsitl import config
from mavsitl.link import zenoh_schema as S
from mavsitl.link.zenoh_mirror import free_loopback_port, session_config
from mavsitl.physics.airframe import load_airframe

zenoh = pytest.importorskip("zenoh")

ROOT = Path(__file__).resolve().parents[1]
PUBLISHER = Path(__file__).with_name("zenoh_publisher.py")
SIM_S = 10.0


# Processes and sockets --------------------------------------------------------------------------------

@contextlib.contextmanager
def process(args: list[str], **kw):
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, **kw)
    try:
        yield p
    finally:
        if p.poll() is None:  # once reaped, its PID may be another process's
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGCONT)
                os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        for stream in (p.stdout, p.stderr):
            if stream:
                stream.close()


def gone(pid: int) -> bool:
    """No such process, or only its zombie entry (it has exited; its reaper has not run yet)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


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


def publisher(vehicle: str, port: int, *extra: str):
    return process([sys.executable, str(PUBLISHER), "--vehicle", vehicle, "--listen", f"tcp/127.0.0.1:{port}",
                    *extra])


def open_session(connect=(), listen=(), mode="peer"):
    return zenoh.open(session_config(zenoh, listen=tuple(listen), connect=tuple(connect), config_file=None,
                                     mode=mode))


def _addr4(h: str) -> str:
    ip, port = h.split(":")
    return ".".join(str(b) for b in bytes.fromhex(ip)[::-1]) + f":{int(port, 16)}"


def _addr6(h: str) -> str:
    ip, port = h.split(":")
    raw = b"".join(bytes.fromhex(ip[i:i + 8])[::-1] for i in range(0, 32, 8))
    import ipaddress

    return f"[{ipaddress.IPv6Address(raw)}]:{int(port, 16)}"


def socket_census(pid: int) -> list[tuple[str, str, str, str, int]]:
    """(proto, local, remote, tcp state, tx_queue bytes) of every inet socket the process holds."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            m = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(f"/proc/{pid}/fd/{fd}"))
            if m:
                inodes.add(int(m.group(1)))
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6"):
        with open(f"/proc/{pid}/net/{proto}") as fh:
            lines = fh.read().splitlines()[1:]
        for line in lines:
            cols = line.split()
            if int(cols[9]) in inodes:
                dec = _addr6 if proto.endswith("6") else _addr4
                out.append((proto, dec(cols[1]), dec(cols[2]), cols[3], int(cols[4].split(":")[0], 16)))
    return out


def descendants(pid: int) -> list[int]:
    """Every live descendant of pid (the mirror's publisher process, the resource tracker ...)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        with contextlib.suppress(OSError):
            with open(f"/proc/{entry}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def process_tree_census(pid: int) -> list[tuple[str, str, str, str, int]]:
    """socket_census of pid and of every descendant: the mirror's sockets live in its child process."""
    out = socket_census(pid)
    for c in descendants(pid):
        with contextlib.suppress(OSError):  # a descendant that exited meanwhile
            out += socket_census(c)
    return out


def assert_loopback_only(pid: int, tree: bool = True) -> list:
    census = process_tree_census(pid) if tree else socket_census(pid)
    for proto, local, remote, _state, _txq in census:
        assert proto in ("tcp", "tcp6"), \
            f"pid {pid} holds a {proto} socket {local} → {remote} (no UDP allowed)"
        assert local.startswith(("127.0.0.1:", "[::1]:", "[::ffff:127.0.0.1]:")), \
            f"pid {pid}: {proto} {local}"
        assert remote.startswith(("127.0.0.1:", "0.0.0.0:", "[::1]:", "[::]:", "[::ffff:127.0.0.1]:")), \
            f"pid {pid}: {proto} {local} → {remote}"
    return census


# One 10-s flight, observed from this process -------------------------------------------------------------

@pytest.fixture(scope="module", params=[True, False], ids=["process", "in_process"])
def flight(request, tmp_path_factory):
    """Fly SIM_S of simulated time at 10× real time with every key published; collect all samples.
    Once with the mirror's publisher process (the default), once in process."""
    port = free_loopback_port()
    log = tmp_path_factory.mktemp("zenoh") / "truth.jsonl"
    samples: list[tuple[str, dict]] = []
    lock = threading.Lock()
    mode = ("--process",) if request.param else ()
    with publisher("v1", port, "--sim-s", str(SIM_S), "--speed", "10", "--sensors", "--log", str(log),
                   "--wait-sub", "20", "--linger", "30", *mode) as pub:
        assert read_line(pub, 60) == "READY"
        session = open_session(connect=[f"tcp/127.0.0.1:{port}"])
        try:
            def on_sample(s):
                with lock:
                    samples.append((str(s.key_expr), json.loads(s.payload.to_bytes())))

            sub = session.declare_subscriber("mavsitl/v1/**", on_sample)
            done = json.loads(read_line(pub, 60))
            assert done["done"] and done["dropped"] == 0
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:  # until the last clock sample is in
                with lock:
                    if any(k.endswith("/state") and p["t_us"] == done["t_us"] for k, p in samples):
                        break
                time.sleep(0.05)
            census = {"publisher": assert_loopback_only(pub.pid),
                      "publisher_parent": socket_census(pub.pid),
                      "publisher_children": descendants(pub.pid),
                      "subscriber": assert_loopback_only(os.getpid(), tree=False)}
            replies = list(session.get("mavsitl/v1/info", timeout=5.0))
            info = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
            sub.undeclare()
        finally:
            session.close()
    truth = [json.loads(line) for line in log.read_text().splitlines()]
    with lock:
        return {"samples": list(samples), "truth": truth, "census": census, "info": info, "port": port,
                "done": done, "process": request.param}


def by_key(flight, suffix: str) -> list[dict]:
    return [p for k, p in flight["samples"] if k == f"mavsitl/v1/{suffix}"]


def sensor_samples(flight, kind: str) -> list[dict]:
    """The samples of every batch of a sensor key, in arrival order."""
    return [s for batch in by_key(flight, f"sensor/{kind}") for s in batch["samples"]]


def test_sensor_batches_carry_every_sample_once_in_order(flight):
    # The publisher hands in IMU every 4 ms, mag 10 ms, baro 20 ms, GPS 100 ms over SIM_S (t = 0 included).
    for kind, every_us in (("imu", 4000), ("mag", 10_000), ("baro", 20_000), ("gps", 100_000)):
        t_us = [s["t_us"] for s in sensor_samples(flight, kind)]
        assert t_us == list(range(0, int(SIM_S * 1e6) + 1, every_us)), kind
        for batch in by_key(flight, f"sensor/{kind}"):
            assert batch["t_us"] == batch["samples"][-1]["t_us"], "top-level t_us is the newest sample's"
            # One batch per 100 ms grid point (batch_hz 10), holding the samples since the previous one.
            assert batch["t_us"] - batch["samples"][0]["t_us"] < 100_000
    imu = sensor_samples(flight, "imu")
    assert len(by_key(flight, "sensor/imu")) == round(SIM_S * 10) + 1 and len(imu) == 2501
    g = load_airframe("iris").gravity_m_s2
    at_rest = imu[0]  # on the ground at t = 0: the specific force is -g along body z, no rotation
    np.testing.assert_allclose(at_rest["accel_frd_m_s2"], [0.0, 0.0, -g], rtol=0, atol=1e-12)
    assert at_rest["gyro_frd_rad_s"] == [0.0, 0.0, 0.0]


def test_state_arrives_at_its_rate_on_simulated_time(flight):
    states = by_key(flight, "state")
    t_us = np.array([s["t_us"] for s in states])
    assert np.all(np.diff(t_us) > 0), "state samples out of order or duplicated"
    # 50 Hz over SIM_S of simulated time: ±5 % on the count, and exactly the 20 ms grid.
    n = np.count_nonzero(t_us < SIM_S * 1e6)
    assert abs(n / SIM_S - 50.0) <= 0.05 * 50.0, f"{n} samples in {SIM_S} s"
    assert n == 500
    np.testing.assert_array_equal(t_us, np.arange(0, int(SIM_S * 1e6) + 1, 20000))


def test_state_values_equal_the_simulators_own_log(flight):
    states = {s["t_us"]: s for s in by_key(flight, "state")}
    truth = flight["truth"]
    assert len(truth) == len(states) == 501
    moved = 0.0
    for row in truth:
        s = states[row["t_us"]]
        for name in ("p_ned_m", "v_ned_m_s", "a_ned_m_s2", "q_nb_wxyz", "w_frd_rad_s", "omega_rad_s",
                     "current_A", "power_W", "on_ground", "crashed", "lat_deg", "lon_deg", "alt_msl_m"):
            assert s[name] == row[name], f"t_us={row['t_us']} {name}: {s[name]} != {row[name]}"
        # Euler angles: the mirror's float formulas vs mavsitl.frames on numpy (a second implementation).
        np.testing.assert_allclose(s["rpy_rad"], row["rpy_rad"], rtol=0, atol=1e-12)
        # Voltages: the mirror reads the model's input; the log derives it from u and the channel map.
        np.testing.assert_allclose(s["voltage_V"], row["voltage_V"], rtol=1e-15, atol=1e-12)
        moved = max(moved, abs(s["p_ned_m"][2]), abs(s["rpy_rad"][0]))
    assert moved > 0.05, "the flight did not move: the comparison would be vacuous"
    acts = {a["t_us"]: a for a in by_key(flight, "actuators")}
    assert [acts[r["t_us"]]["u_channels"] for r in truth] == [r["u_channels"] for r in truth]


def test_payloads_match_the_documented_schema(flight):
    documented = S.parse_markdown((ROOT / "docs" / "zenoh.md").read_text())
    n = load_airframe("iris").n_rotors
    received: dict[str, list[dict]] = {}
    for key, payload in flight["samples"]:
        received.setdefault(key.removeprefix("mavsitl/v1/"), []).append(payload)
    received["info"] = flight["info"]
    assert set(received) == set(documented), "documented keys and published keys differ"
    for suffix, fields in documented.items():
        top, sample_fields = S.split_batch_fields(fields)
        names = [f for f, _t, _u in top]
        sample_names = [f for f, _t, _u in sample_fields]
        assert bool(sample_fields) == suffix.startswith("sensor/"), suffix
        for payload in received[suffix]:
            assert list(payload) == names, f"{suffix}: payload fields {list(payload)} != documented {names}"
            for name, type_, _unit in top:
                assert S.value_matches(type_, payload[name], n), \
                    f"{suffix}.{name}={payload[name]!r} is not {type_}"
            for sample in payload.get(S.SAMPLES, []) if sample_fields else []:
                assert list(sample) == sample_names, f"{suffix}: sample fields {list(sample)}"
                for name, type_, _unit in sample_fields:
                    assert S.value_matches(type_, sample[name], n), \
                        f"{suffix}.samples[].{name}={sample[name]!r} is not {type_}"
    # Per-key message counts over SIM_S at the documented default rates: sensor batches on the 10 Hz
    # grid (GPS only where a fix arrived), and inside them every sample at the script's own rates.
    expected = {"state": 501, "actuators": 501, "status": 101, "clock": 11, "sensor/imu": 101,
                "sensor/mag": 101, "sensor/baro": 101, "sensor/gps": 101}
    assert {k: len(v) for k, v in received.items() if k != "info"} == expected
    in_batches = {k: sum(len(b["samples"]) for b in received[f"sensor/{k}"])
                  for k in ("imu", "mag", "baro", "gps")}
    assert in_batches == {"imu": 2501, "mag": 1001, "baro": 501, "gps": 101}


def test_info_answers_the_airframe_parameters(flight):
    assert len(flight["info"]) == 1
    info = flight["info"][0]
    af = load_airframe("iris")
    assert info["vehicle"] == "v1" and info["airframe"] == "iris"
    assert info["airframe_params"] == json.loads(json.dumps(config.to_dict(af)))
    assert info["airframe_params"]["mass_kg"] == af.mass_kg
    assert info["run"]["speed"] == 10.0
    assert info["keys"]["mavsitl/v1/state"] == 50.0 and info["keys"]["mavsitl/v1/sensor/imu"] == 0.0
    assert info["t_us"] == flight["done"]["t_us"]


def test_socket_census_is_loopback_only_without_udp(flight):
    pub = flight["census"]["publisher"]
    listening = [c for c in pub if c[3] == "0A"]
    assert [c[1] for c in listening] == [f"127.0.0.1:{flight['port']}"], pub
    assert any(c[3] == "01" for c in pub), "the publisher had no established connection: census is vacuous"
    if flight["process"]:
        # Process mode: the simulator's own process holds no socket, its publisher child all.
        assert flight["census"]["publisher_children"], "no publisher process under the simulator"
        assert flight["census"]["publisher_parent"] == [], flight["census"]["publisher_parent"]
    else:
        assert sorted(flight["census"]["publisher_parent"]) == sorted(pub)
    assert all(c[0] in ("tcp", "tcp6") for c in flight["census"]["subscriber"])


def test_two_simulators_on_one_router_are_both_listed():
    """Two publishers connect to a Zenoh router; `mavsitl echo --list` through the router sees both."""
    router_port = free_loopback_port()
    router = open_session(listen=[f"tcp/127.0.0.1:{router_port}"], mode="router")
    try:
        connect = ["--connect", f"tcp/127.0.0.1:{router_port}", "--sim-s", "0.5", "--linger", "60"]
        with publisher("alpha", free_loopback_port(), "--airframe", "iris", *connect) as a, \
                publisher("bravo", free_loopback_port(), "--airframe", "pelican", *connect) as b:
            for p in (a, b):
                assert read_line(p, 60) == "READY"
                assert json.loads(read_line(p, 60))["done"]
            with process([sys.executable, "-m", "mavsitl.link.zenoh_echo", "--list", "--json",
                          "--timeout", "5", "--zenoh-connect", f"tcp/127.0.0.1:{router_port}"]) as echo:
                out, err = echo.communicate(timeout=30)
                for pid in (a.pid, b.pid):
                    assert_loopback_only(pid)
            assert echo.returncode == 0, err
            infos = {i["vehicle"]: i for i in map(json.loads, out.splitlines())}
            assert sorted(infos) == ["alpha", "bravo"]
            for name, af_name in (("alpha", "iris"), ("bravo", "pelican")):
                af = load_airframe(af_name)
                assert infos[name]["airframe"] == af_name
                assert infos[name]["airframe_params"]["inertia_kg_m2"] == [list(r) for r in af.inertia_kg_m2]
                assert infos[name]["keys"][f"mavsitl/{name}/state"] == 50.0
    finally:
        router.close()


@pytest.mark.realtime
@pytest.mark.parametrize("mode", [(), ("--process",)], ids=["in-process", "publisher-process"])
def test_a_subscriber_that_stops_reading_leaves_the_real_time_factor_unchanged(mode):
    """SIGSTOP a `mavsitl echo` reading every key at 10 kHz of IMU; the paced loop's RTF stays put, in
    either mirror mode (the publisher process is what `mavsitl run` uses on x86-64)."""
    port = free_loopback_port()
    with publisher("v2", port, "--sim-s", "110", "--speed", "10", "--sensors", "--imu-hz", "1000",
                   "--wait-sub", "20", "--rtf-window", "0.5", *mode) as pub:
        assert read_line(pub, 60) == "READY"
        with process([sys.executable, "-m", "mavsitl.link.zenoh_echo", "--json",
                      "--zenoh-connect", f"tcp/127.0.0.1:{port}"]) as echo:
            # The echo's stdout pipe is never read either: once it fills, the echo blocks too.
            windows: list[dict] = []
            stopped_at = None
            max_txq = 0
            while True:
                line = read_line(pub, 30)
                row = json.loads(line)
                if "done" in row:
                    break
                windows.append(row)
                # 7 windows before the stop: one VM stall and its catch-up (5.95, 14.04 seen) do not
                # move their mean by 0.5 when a third window also falls in a stall (8.30, in CI).
                if stopped_at is None and row["wall_s"] >= 4.0:
                    os.kill(echo.pid, signal.SIGSTOP)
                    stopped_at = row["wall_s"]
                if stopped_at is not None:
                    txq = [c[4] for c in process_tree_census(pub.pid) if c[3] == "01"]
                    max_txq = max([max_txq, *txq])
            assert stopped_at is not None
    before = [w["rtf"] for w in windows if 0.5 < w["wall_s"] < stopped_at]
    after = [w["rtf"] for w in windows if w["wall_s"] > stopped_at + 1.0]
    ref = float(np.mean(before))  # a stall caught up makes one window slow and the next fast
    assert abs(ref - 10.0) < 0.5, f"the paced loop did not reach its target before the stall: {before}"
    assert len(after) >= 8
    assert abs(np.mean(after) / ref - 1.0) <= 0.05, f"RTF before {ref:.3f}, after {after}"
    # No mirror call blocked on the stalled subscriber. A blocking publisher would stall every call once
    # Zenoh's queue is full (hundreds per window); this VM alone stalls the process for 20-100 ms about
    # once a second, whatever runs, and such a stall lands in a mirror call now and then.
    after_windows = [w for w in windows if w["wall_s"] > stopped_at]
    slow = sum(w["slow_mirror_calls"] for w in after_windows)
    worst_ms = max(w["worst_mirror_call_ms"] for w in after_windows)
    assert slow <= 3, f"{slow} mirror calls over 20 ms while the subscriber was stopped"
    assert worst_ms < 250.0, f"a mirror call took {worst_ms:.1f} ms while the subscriber was stopped"
    # The stall was real: the publisher's socket to the stopped subscriber had data queued it could not send.
    assert max_txq > 64 * 1024, f"max send queue {max_txq} B: the subscriber never congested"
