"""The Zenoh mirror across processes, loopback only: rates, values bit for bit, the documented rows
columns, schema, info, listing, `mavsitl echo`, congestion, sockets.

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
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from procs import process, read_line

from mavsitl import config
from mavsitl.link import zenoh_schema as S
from mavsitl.link.zenoh_mirror import free_loopback_port, session_config
from mavsitl.physics.airframe import load_airframe

zenoh = pytest.importorskip("zenoh")

ROOT = Path(__file__).resolve().parents[1]
PUBLISHER = Path(__file__).with_name("zenoh_publisher.py")
SIM_S = 10.0


# Processes and sockets --------------------------------------------------------------------------------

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

@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """Fly SIM_S of simulated time at 10× real time with every key published; collect every message."""
    port = free_loopback_port()
    log = tmp_path_factory.mktemp("zenoh") / "truth.jsonl"
    messages: list[tuple[str, bytes, str]] = []  # (key, payload, encoding) as received
    lock = threading.Lock()
    with publisher("v1", port, "--sim-s", str(SIM_S), "--speed", "10", "--sensors", "--log", str(log),
                   "--wait-sub", "20", "--linger", "30") as pub:
        assert read_line(pub, 60) == "READY"
        session = open_session(connect=[f"tcp/127.0.0.1:{port}"])
        try:
            def on_sample(s):
                with lock:
                    messages.append((str(s.key_expr), s.payload.to_bytes(), str(s.encoding)))

            sub = session.declare_subscriber("mavsitl/v1/**", on_sample)
            done = json.loads(read_line(pub, 60))
            assert done["done"] and done["dropped"] == 0
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:  # until the last state sample is in
                with lock:
                    if any(k.endswith("/state") and S.decode(k, p)[-1]["t_us"] == done["t_us"]
                           for k, p, _e in messages):
                        break
                time.sleep(0.05)
            census = {"publisher": assert_loopback_only(pub.pid),
                      "publisher_children": descendants(pub.pid),
                      "subscriber": assert_loopback_only(os.getpid(), tree=False)}
            replies = list(session.get("mavsitl/v1/info", timeout=5.0))
            info = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
            sub.undeclare()
        finally:
            session.close()
    truth = [json.loads(line) for line in log.read_text().splitlines()]
    with lock:
        samples = [(k, x) for k, p, _e in messages for x in S.decode(k, p)]
        return {"messages": list(messages), "samples": samples, "truth": truth, "census": census,
                "info": info, "port": port, "done": done}


def by_key(flight, suffix: str) -> list[dict]:
    """Every sample of a key, decoded, in arrival order."""
    return [p for k, p in flight["samples"] if k == f"mavsitl/v1/{suffix}"]


def sensor_samples(flight, kind: str) -> list[dict]:
    return by_key(flight, f"sensor/{kind}")


def messages_of(flight, suffix: str) -> list[bytes]:
    return [p for k, p, _e in flight["messages"] if k == f"mavsitl/v1/{suffix}"]


def test_sensor_messages_carry_every_sample_once_in_order(flight):
    # The publisher hands in IMU every 4 ms, mag 10 ms, baro 20 ms, GPS 100 ms over SIM_S (t = 0 included).
    for kind, every_us in (("imu", 4000), ("mag", 10_000), ("baro", 20_000), ("gps", 100_000)):
        t_us = [s["t_us"] for s in sensor_samples(flight, kind)]
        assert t_us == list(range(0, int(SIM_S * 1e6) + 1, every_us)), kind
        # Each message holds the samples since the previous one, oldest first: fewer messages than
        # samples for the fast sensors (at 10× real time a 50 ms burst holds 0.5 s of samples).
        n_messages = len(messages_of(flight, f"sensor/{kind}"))
        assert 1 <= n_messages <= len(t_us)
    assert len(messages_of(flight, "sensor/imu")) < 2501 / 10
    imu = sensor_samples(flight, "imu")
    g = load_airframe("iris").gravity_m_s2
    at_rest = imu[0]  # on the ground at t = 0: the specific force is -g along body z, no rotation
    np.testing.assert_allclose(at_rest["accel_frd_m_s2"], [0.0, 0.0, -g], rtol=0, atol=1e-12)
    assert at_rest["gyro_frd_rad_s"] == [0.0, 0.0, 0.0]


def test_rows_keys_use_the_rows_encoding_and_the_others_json(flight):
    encodings = {k.removeprefix("mavsitl/v1/"): e for k, _p, e in flight["messages"]}
    for k in S.KEYS:
        if not k.queryable:
            assert encodings[k.suffix] == (S.ROWS_ENCODING if k.rows else "application/json"), k.suffix
    for k, p, _e in flight["messages"]:
        spec = S.spec_of_key(k)
        assert (p[:4] == S.ROWS_MAGIC) == spec.rows, k


ECEF_ULP_M = float(np.spacing(6_378_137.0))  # one float64 step at the WGS-84 equatorial radius


def test_rows_decoded_with_the_documented_columns_equal_the_simulators_numbers(flight):
    """The raw state and actuator messages, cut with numpy at the columns docs/zenoh.md gives (not with
    the schema module's own decoder), hold the publisher's own numbers bit for bit: the doc describes
    what the encoder writes."""
    documented = S.parse_markdown((ROOT / "docs" / "zenoh.md").read_text())
    truth = {r["t_us"]: r for r in flight["truth"]}
    n_rotors = load_airframe("iris").n_rotors
    checked = 0
    for suffix, fields in (("state", ("p_ned_m", "v_ned_m_s", "a_ned_m_s2", "q_nb_wxyz", "w_frd_rad_s",
                                      "omega_rad_s", "current_A", "power_W", "lat_deg", "lon_deg",
                                      "alt_msl_m")),
                           ("actuators", ("u_channels",))):
        cells = {f: c for f, _t, _u, c in documented[suffix].fields}
        for payload in messages_of(flight, suffix):
            magic, rows, cols, n = struct.unpack_from("<4sIII", payload)
            assert (magic, n) == (b"MVR1", n_rotors)
            assert len(payload) == 16 + 8 * rows * cols
            table = np.frombuffer(payload, dtype="<f8", offset=16).reshape(rows, cols)
            a, b = S.parse_column_cell(cells["t_us"], n)
            for row in table:
                t_us = int(row[a])
                assert row[a] == t_us
                want = truth[t_us]
                for name in fields:
                    a2, b2 = S.parse_column_cell(cells[name], n)
                    got = row[a2:b2].tolist()
                    expect = want[name] if isinstance(want[name], list) else [want[name]]
                    if name in ("lat_deg", "lon_deg", "alt_msl_m"):
                        # The mirror's numpy WGS-84 formulas against the scalar ones of mavsitl.geodesy:
                        # both go through ECEF, where one ulp is 0.93 nm at the Earth's radius, so the
                        # altitudes may differ by a few of those (seen: 1.9 nm); 4 ulps allowed.
                        np.testing.assert_allclose(got, expect, rtol=1e-14, atol=4 * ECEF_ULP_M, err_msg=name)
                    else:
                        assert got == expect, (suffix, t_us, name, got, expect)
                checked += 1
    assert checked == 2 * 501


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
                     "current_A", "power_W", "on_ground", "crashed"):
            assert s[name] == row[name], f"t_us={row['t_us']} {name}: {s[name]} != {row[name]}"
        # Geodetic position and Euler angles: the mirror's numpy formulas against mavsitl.geodesy's and
        # mavsitl.frames' (a second implementation each).
        np.testing.assert_allclose([s["lat_deg"], s["lon_deg"]], [row["lat_deg"], row["lon_deg"]],
                                   rtol=0, atol=1e-12)
        assert abs(s["alt_msl_m"] - row["alt_msl_m"]) < 1e-8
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
    for key, sample in flight["samples"]:
        received.setdefault(key.removeprefix("mavsitl/v1/"), []).append(sample)
    received["info"] = flight["info"]
    assert set(received) == set(documented), "documented keys and published keys differ"
    for suffix, doc in documented.items():
        names = [f for f, _t, _u, _c in doc.fields]
        assert doc.payload == S.key_spec(S.spec_of_key(f"mavsitl/v1/{suffix}").name).payload
        for sample in received[suffix]:
            assert list(sample) == names, f"{suffix}: fields {list(sample)} != documented {names}"
            for name, type_, _unit, _col in doc.fields:
                assert S.value_matches(type_, sample[name], n), \
                    f"{suffix}.{name}={sample[name]!r} is not {type_}"
    # Per-key sample counts over SIM_S at the documented default rates, and the sensors at the script's.
    expected = {"state": 501, "actuators": 501, "status": 101, "clock": 11, "sensor/imu": 2501,
                "sensor/mag": 1001, "sensor/baro": 501, "sensor/gps": 101}
    assert {k: len(v) for k, v in received.items() if k != "info"} == expected
    # status and clock: one JSON message per sample; the rows keys: a few messages of many rows each.
    assert len(messages_of(flight, "status")) == 101 and len(messages_of(flight, "clock")) == 11
    assert len(messages_of(flight, "state")) < 501 / 5


def test_info_answers_the_airframe_parameters(flight):
    assert len(flight["info"]) == 1
    info = flight["info"][0]
    af = load_airframe("iris")
    assert info["vehicle"] == "v1" and info["airframe"] == "iris"
    assert info["airframe_params"] == json.loads(json.dumps(config.to_dict(af)))
    assert info["airframe_params"]["mass_kg"] == af.mass_kg
    assert info["run"]["speed"] == 10.0
    assert info["keys"]["mavsitl/v1/state"] == 50.0 and info["keys"]["mavsitl/v1/sensor/imu"] == 0.0
    assert info["encoding"]["mavsitl/v1/state"] == S.ROWS_ENCODING
    assert info["encoding"]["mavsitl/v1/status"] == info["encoding"]["mavsitl/v1/info"] == "application/json"
    assert info["t_us"] == flight["done"]["t_us"]


def test_socket_census_is_loopback_only_without_udp(flight):
    pub = flight["census"]["publisher"]
    listening = [c for c in pub if c[3] == "0A"]
    assert [c[1] for c in listening] == [f"127.0.0.1:{flight['port']}"], pub
    assert any(c[3] == "01" for c in pub), "the publisher had no established connection: census is vacuous"
    assert flight["census"]["publisher_children"] == [], "the mirror starts no process"
    assert all(c[0] in ("tcp", "tcp6") for c in flight["census"]["subscriber"])


def test_echo_prints_every_sample_decoded_with_its_named_fields():
    """`mavsitl echo --json` prints one JSON line per sample of the rows messages, named as documented;
    the table prints one row per sample with the same values (6 significant digits)."""
    port = free_loopback_port()
    echo = [sys.executable, "-m", "mavsitl.link.zenoh_echo", "--zenoh-connect", f"tcp/127.0.0.1:{port}"]
    with publisher("ec", port, "--sim-s", "2", "--speed", "2", "--sensors", "--wait-sub", "30",
                   "--linger", "20") as pub:
        assert read_line(pub, 60) == "READY"
        with process([*echo, "mavsitl/ec/**", "--json", "--duration", "12"]) as js, \
                process([*echo, "mavsitl/ec/sensor/imu", "--count", "40", "--timeout", "30"]) as table:
            assert json.loads(read_line(pub, 60))["done"]
            js_out, js_err = js.communicate(timeout=60)
            table_out, table_err = table.communicate(timeout=60)
    assert js.returncode == 0, js_err
    assert table.returncode == 0, table_err
    lines = [json.loads(x) for x in js_out.splitlines()]
    per_key: dict[str, list[dict]] = {}
    for line in lines:
        assert list(line) == ["key", "payload"]
        per_key.setdefault(line["key"].removeprefix("mavsitl/ec/"), []).append(line["payload"])
    for suffix in ("state", "actuators", "sensor/imu", "sensor/mag", "sensor/baro", "sensor/gps", "status",
                   "clock"):
        names = [f.name for f in S.spec_of_key(f"mavsitl/ec/{suffix}").fields]
        assert per_key[suffix] and all(list(p) == names for p in per_key[suffix]), suffix
    assert [p["t_us"] for p in per_key["state"]] == list(range(0, 2_000_001, 20_000))
    imu = {p["t_us"]: p for p in per_key["sensor/imu"]}
    assert sorted(imu) == list(range(0, 2_000_001, 4000))
    rows = table_out.splitlines()
    assert rows[0].split() == ["key", "t", "[s]", "fields"] and len(rows) == 41
    for row in rows[1:]:
        m = re.fullmatch(r"mavsitl/ec/sensor/imu +(\S+)  accel_frd_m_s2=(\[.*\])  "
                         r"gyro_frd_rad_s=(\[.*\])", row)
        assert m, row
        want = imu[round(float(m.group(1)) * 1e6)]
        for text, name in ((m.group(2), "accel_frd_m_s2"), (m.group(3), "gyro_frd_rad_s")):
            np.testing.assert_allclose(json.loads(text), want[name], rtol=1e-5, atol=1e-9, err_msg=name)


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
def test_a_subscriber_that_stops_reading_leaves_the_real_time_factor_unchanged():
    """SIGSTOP a `mavsitl echo` reading every key at 1 kHz of IMU; the paced loop's RTF stays put."""
    port = free_loopback_port()
    # The target is well below what the loop can do on a slow VM (10-12x with the echo decoding every
    # message, on the 2-core CI machine): a VM that loses half its CPU for a few seconds, as this one
    # does, then still catches up, so the windows measure the stopped subscriber, not the machine.
    speed = 5.0
    with publisher("v2", port, "--sim-s", f"{11 * speed:g}", "--speed", f"{speed:g}", "--sensors",
                   "--imu-hz", "1000", "--wait-sub", "20", "--rtf-window", "0.5") as pub:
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
    # Medians: a subscriber that blocked the loop would slow every window after the stop, while a VM
    # stall slows a window or three and the catch-up speeds the next ones. A mean moved 5 % when a
    # stall fell in the last windows, before its catch-up (2.95, 3.85 last, in CI: mean 4.74, median
    # 4.98 of 5).
    ref = float(np.median(before))
    assert abs(ref / speed - 1.0) < 0.05, f"the paced loop missed its target before the stall: {before}"
    assert len(after) >= 8
    assert abs(np.median(after) / ref - 1.0) <= 0.05, f"RTF before {ref:.3f}, after {after}"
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
