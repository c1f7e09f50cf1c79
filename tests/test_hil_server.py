"""End to end: HilServer in a thread, tests/px4_standin.py (pymavlink) in another process, TCP and UDP."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2

from mavsitl import cli
from mavsitl.cli.run import add_hil_arguments
from mavsitl.engine.hil_server import HilOptions, build_server
from mavsitl.frames import euler_from_quat
from mavsitl.link import hil
from mavsitl.physics.airframe import load_airframe

STANDIN = str(Path(__file__).with_name("px4_standin.py"))
EPOCH_US = 1_700_000_000_000_000
G = 9.80665


@contextlib.contextmanager
def session(
    kind: str, standin_args: list[str], *, airframe="iris", speed=None, on_step=None, timeout_s=120, **opts
):
    """Server + stand-in wired over `kind` (tcp: mavsitl tcpin; udpout: mavsitl sends to the stand-in's
    port; udpin: mavsitl binds, the stand-in sends first). Yields (server, finish) where finish() waits
    for the stand-in and returns its summary."""
    proc = None
    srv = None
    try:
        if kind == "udpout":
            proc = subprocess.Popen(
                [sys.executable, STANDIN, "--hil", "udpin:127.0.0.1:0", *standin_args],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            port = int(proc.stdout.readline().split()[1])
            uri = f"udpout:127.0.0.1:{port}"
        else:
            uri = "tcpin:127.0.0.1:0" if kind == "tcp" else "udpin:127.0.0.1:0"
        o = HilOptions(
            hil_uri=uri, speed=speed, airframe=airframe, utc_epoch_us=EPOCH_US, status_interval_s=0, **opts
        )
        srv = build_server(o, on_step=on_step)
        opened_wall = time.perf_counter()
        srv.start()
        if kind != "udpout":
            port = srv.transport.local_address[1]
            scheme = "tcp" if kind == "tcp" else "udpout"
            proc = subprocess.Popen(
                [sys.executable, STANDIN, "--hil", f"{scheme}:127.0.0.1:{port}", *standin_args],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )

        def finish() -> dict:
            out, err = proc.communicate(timeout=timeout_s)
            assert proc.returncode == 0, err
            stats = json.loads(out.strip().splitlines()[-1])
            # udpout: the stand-in bound first and waits; mavsitl "connects" when it opens its link, so
            # the latency counts from there, not from the stand-in's bind (which includes building the
            # server in this test).
            if kind == "udpout" and stats.get("first_sensor_wall") is not None:
                stats["first_sensor_after_connect_s"] = stats["first_sensor_wall"] - opened_wall
            return stats

        yield srv, finish
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if srv is not None:
            srv.stop()
        assert srv is None or srv.error is None, srv.error


def _read(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.mark.parametrize("kind", ["tcp", "udpout", "udpin"])
def test_stream_rates_clock_and_ground_values(kind, tmp_path):
    af = load_airframe("iris")
    rec = tmp_path / "rec.jsonl"
    samples = {"imu": {}, "gps": {}}

    def on_step(v, block, u):
        samples["imu"][block.t_us] = block.imu
        if block.gps is not None:
            samples["gps"][block.gps.t_us] = block.gps

    with session(
        kind, ["--hover-u", "0", "--until-s", "10", "--record", str(rec), "--record-fields"], on_step=on_step
    ) as (srv, finish):
        stats = finish()
        sensors = srv.sensors
    # The simulator speaks first, at its first 50 ms receive poll after the connection: waiting for a
    # reply or a lockstep timeout (5 s) fails this; this VM's own stalls of up to ~0.1 s (0.137 s seen
    # in CI, as in the reconnect test below) do not.
    assert stats["first_sensor_after_connect_s"] < 0.25 and stats["first_sensor_before_reply"]
    assert stats["sensor"] == 2500 and stats["time_steps_bad"] == 0 and stats["time_steps_ok"] == 2499
    assert abs(stats["mag_flagged"] - 1000) <= 1 and abs(stats["baro_flagged"] - 500) <= 1
    assert abs(stats["gps"] - 100) <= 1
    rows = _read(rec)
    S = [r for r in rows if r["m"] == "S"]
    assert [r["t"] for r in S] == list(range(4000, 10_000_001, 4000))
    assert all(r["id"] == 0 and r["f"] & 0x3F == 0x3F for r in S)
    # The link carries exactly what the sensors produced (float32 on the wire).
    for r in S[::50]:
        np.testing.assert_allclose(
            [r["xacc"], r["yacc"], r["zacc"]], samples["imu"][r["t"]].accel_frd_m_s2, rtol=1e-6, atol=1e-6
        )
    zacc = np.array([r["zacc"] for r in S])
    acfg = sensors.cfg.imu.accel
    sigma = acfg.noise_density_m_s2_per_sqrt_Hz * math.sqrt(250.0)
    bias_bound = 4 * (acfg.turn_on_bias_sigma_m_s2 + acfg.bias_random_walk_m_s3_per_sqrt_Hz * math.sqrt(10.0))
    assert abs(zacc.mean() + af.gravity_m_s2) <= 4 * sigma / math.sqrt(len(zacc)) + bias_bound
    assert abs(zacc.std() / sigma - 1) < 0.1
    baro = [r for r in S if r["f"] & 0x1A00 == 0x1A00]
    bcfg = sensors.cfg.baro
    isa_hPa = 1013.25 * (1 - 0.0065 * 488.0 / 288.15) ** 5.25588
    p = np.array([r["abs_pressure"] for r in baro])
    assert isa_hPa == pytest.approx(956.0, abs=0.05)
    assert abs(p.mean() - isa_hPa) <= 4 * math.hypot(bcfg.pressure_noise_sigma_Pa, bcfg.bias_sigma_Pa) / 100
    assert all(
        abs(r["temperature"] - (15.0 - 0.0065 * 488.0)) < 0.5 and abs(r["pressure_alt"] - 488) < 5
        for r in baro
    )
    mag = np.array([[r["xmag"], r["ymag"], r["zmag"]] for r in S if r["f"] & 0x1C0 == 0x1C0])
    mcfg = sensors.cfg.mag
    b_ref = sensors.mag_reference_ned_gauss  # WMM at home; level, nose north: FRD = NED
    msig = mcfg.noise_density_gauss_per_sqrt_Hz * math.sqrt(mcfg.rate_hz)
    np.testing.assert_allclose(mag.mean(axis=0), b_ref, atol=4 * msig / math.sqrt(len(mag)) + 0.002)
    gps = [r for r in rows if r["m"] == "G"]
    for r in gps:
        s = samples["gps"][r["t"] - EPOCH_US]
        assert (
            abs(r["lat"] * 1e-7 - s.lat_deg) * 111_320 < 0.01
            and abs(r["lon"] * 1e-7 - s.lon_deg) * 75_000 < 0.01
        )
        assert (
            abs(r["alt"] * 1e-3 - s.alt_msl_m) < 0.001
            and r["fix_type"] == 3
            and r["satellites_visible"] >= 10
        )
    Q = [r for r in rows if r["m"] == "Q"]
    assert len(Q) > 1900  # PX4's 5000 µs interval, asked for with SET_MESSAGE_INTERVAL
    for r in Q[::100]:
        assert (
            abs(r["lat"] * 1e-7 - 47.397742) * 111_320 < 0.01
            and abs(r["lon"] * 1e-7 - 8.545594) * 75_000 < 0.01
        )
        assert abs(r["alt"] * 1e-3 - 488.0) < 0.01 and r["q"] == [1.0, 0.0, 0.0, 0.0]
    assert stats["commands_sent"] >= 1 and stats["ack"] == stats["commands_sent"]
    assert stats["ack_result"] == m2.MAV_RESULT_ACCEPTED and stats["heartbeat"] >= 10


@pytest.mark.parametrize("kind", ["tcp", "udpout"])
def test_lockstep_withheld_reply_freezes_time_then_alternates(kind, tmp_path):
    rec = tmp_path / "rec.jsonl"
    with session(
        kind,
        [
            "--hover-u",
            "0",
            "--until-s",
            "42",
            "--withhold-after",
            "500",
            "--withhold-s",
            "2",
            "--record",
            str(rec),
        ],
    ) as (srv, finish):
        # Wait until the withhold starts (t ≈ 2.0 s sim), then watch time for ~1.5 s.
        deadline = time.monotonic() + 20
        while srv.vehicle.t_us < 500 * 4000 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        t_a = srv.vehicle.t_us
        time.sleep(1.5)
        t_b = srv.vehicle.t_us
        stats = finish()
    assert t_a == t_b and 500 * 4000 <= t_a <= 503 * 4000  # frozen while the answer is withheld
    assert stats.get("sensor_during_withhold", 0) == 0
    rows = _read(rec)
    seq = [(r["m"], r["t"]) for r in rows if r["m"] in "SA"]
    # Strict alternation S(t), A(t), S(t+4000), ... for every step after the first reply (> 10,000 steps).
    first_a = next(i for i, x in enumerate(seq) if x[0] == "A")
    body = seq[first_a - 1 :]
    assert len(body) // 2 >= 10_000
    for k in range(0, len(body) - 1, 2):
        assert body[k][0] == "S" and body[k + 1] == ("A", body[k][1])
        if k:
            assert body[k][1] == body[k - 2][1] + 4000
    w = {r["t"]: r["w"] for r in rows if r["m"] == "S"}
    assert w[t_a + 4000] - w[t_a] >= 1.95  # the next sensor waited for the withheld answer


def _closed_loop(frame_af: str, mixer_frame: str, kind: str, extra: list[str] = (), until_s: float = 32.0):
    af = load_airframe(frame_af)
    log = []

    def on_step(v, block, u):
        if v.t_us % 20_000 == 0:
            log.append((v.t_us, -v.p_ned_m[2], *euler_from_quat(v.q_nb_wxyz)))

    with session(
        kind,
        [
            "--mode",
            "controller",
            "--frame",
            mixer_frame,
            "--hover-u",
            str(af.hover_command()),
            "--until-s",
            str(until_s),
            *extra,
        ],
        airframe=frame_af,
        on_step=on_step,
    ) as (srv, finish):
        stats = finish()
        snap = srv.snapshot()
    a = np.array(log)
    hold = a[(a[:, 0] >= 12e6) & (a[:, 0] <= until_s * 1e6)]
    assert len(hold) >= 990
    return stats, snap, hold


@pytest.mark.parametrize(
    "frame_af, mixer_frame", [("iris", "iris"), ("hexa_x", "hexa_x"), ("octa_x", "octa_x")]
)
def test_closed_loop_takeoff_and_hold(frame_af, mixer_frame):
    stats, snap, hold = _closed_loop(frame_af, mixer_frame, "tcp")
    assert np.abs(hold[:, 1] - 5.0).max() <= 0.3
    assert np.degrees(np.abs(hold[:, 2:4])).max() <= 2.0
    assert snap["controls_non_finite"] == 0 and snap["link_bad_crc"] == 0


@pytest.mark.parametrize("kind", ["tcp", "udpout"])
def test_faults_garbage_and_nan_controls(kind):
    stats, snap, hold = _closed_loop(
        "iris", "iris", kind, ["--garbage", "10000", "--nan-every", "100"], until_s=42.0
    )
    assert stats["garbage_sent"] == 10_000
    errors = snap["link_bad_crc"] + snap["link_unknown"] + snap["link_truncated"]
    assert errors >= 10_000
    assert snap["actuators_received"] == stats["replies"]  # no genuine frame was lost
    assert snap["controls_non_finite"] == stats["replies"] // 100
    assert np.abs(hold[:, 1] - 5.0).max() <= 0.3
    assert np.degrees(np.abs(hold[:, 2:4])).max() <= 2.0


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_twenty_reconnects_keep_state_and_leak_nothing():
    o = HilOptions(hil_uri="tcpin:127.0.0.1:0", speed=None, utc_epoch_us=EPOCH_US, status_interval_s=0)
    srv = build_server(o).open()
    fds0, threads0 = _fds(), threading.active_count()
    srv.start()
    port = srv.transport.local_address[1]
    mav = m2.MAVLink(None, 1, 1)
    last_t = 0
    try:
        for _cycle in range(20):
            s = socket.create_connection(("127.0.0.1", port), timeout=2)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t0 = time.perf_counter()
            got = []
            while len(got) < 25:
                for m in mav.parse_buffer(s.recv(65536)) or []:
                    if m.get_msgId() == m2.MAVLINK_MSG_ID_HIL_SENSOR:
                        if not got:
                            # At the first 50 ms receive poll after the accept: a reconnect that waits
                            # for a lockstep timeout (5 s) or several polls fails this; this VM's own
                            # stalls of up to ~0.1 s (0.127 s measured once in CI) do not.
                            assert time.perf_counter() - t0 < 0.25
                        got.append(m.time_usec)
                        s.sendall(
                            hil.to_mavlink_hil_actuator_controls(m.time_usec, [0.0] * 4, False).pack(mav)
                        )
            assert got[0] > last_t and np.all(np.diff(got) == 4000)  # time carries on across connections
            last_t = got[-1]
            s.close()
            deadline = time.monotonic() + 2
            while srv.transport.connected and time.monotonic() < deadline:
                time.sleep(0.005)
            assert not srv.transport.connected
        assert srv.snapshot()["transport_connections"] == 20
    finally:
        srv.stop()
    assert threading.active_count() == threads0
    srv_fds = _fds()
    assert srv_fds <= fds0 - 1  # the listening socket is closed too


def test_second_autopilot_is_refused(caplog):
    o = HilOptions(hil_uri="tcpin:127.0.0.1:0", speed=1.0, utc_epoch_us=EPOCH_US, status_interval_s=0)
    srv = build_server(o).start()
    a = b = None
    try:
        port = srv.transport.local_address[1]
        a = socket.create_connection(("127.0.0.1", port), timeout=2)
        a.recv(100)
        b = socket.create_connection(("127.0.0.1", port), timeout=2)
        b.settimeout(2)
        assert b.recv(100) == b""
        assert srv.snapshot()["transport_refused_peers"] == 1
        assert any("refused a second autopilot" in r.message for r in caplog.records)
    finally:
        for s in (a, b):
            if s is not None:
                s.close()
        srv.stop()


def run_px4(*words: str) -> int:
    """`mavsitl run --autopilot px4 ...` as a user types it, without the mirror."""
    return cli.main(["run", "--autopilot", "px4", "--no-zenoh", *words])


def test_help_documents_every_option():
    p = argparse.ArgumentParser()
    add_hil_arguments(p)
    text = p.format_help()
    for action in p._actions:
        if action.option_strings and action.dest != "help":
            assert action.help and action.option_strings[0] in text
    for words in ("tcpin:127.0.0.1:4560", "udpout", "udpin", "PX4_SIM_SPEED_FACTOR", "4560+N"):
        assert words in text


def test_run_hil_wrong_uri_and_busy_port(capsys):
    assert run_px4("--hil", "bogus:1", "--duration", "0.1") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mavsitl run: error: link URI 'bogus:1'")
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    try:
        port = blocker.getsockname()[1]
        assert run_px4("--hil", f"tcpin:127.0.0.1:{port}", "--duration", "0.1") == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [
            f"mavsitl run: error: cannot open tcpin:127.0.0.1:{port}: the port is already in use "
            "(another simulator or PX4 instance?)"
        ]
    finally:
        blocker.close()


def test_run_hil_prints_start_block_and_counters(capsys):
    assert run_px4("--hil", "udpout:127.0.0.1:14999", "--duration", "0.2", "--speed", "max",
                   "--instance", "2") == 0
    out = capsys.readouterr().out
    assert "sending to UDP 127.0.0.1:15001" in out and "simulator_mavlink start -u 15001" in out
    assert "system id 3" in out and "final: t=0.200s" in out and "sent sensor=50" in out
    assert run_px4("--hil", "tcpin:127.0.0.1:0", "--duration", "0", "--speed", "5") == 0
    out = capsys.readouterr().out
    assert "listening on TCP 127.0.0.1:" in out and "PX4_SIM_SPEED_FACTOR=5 make px4_sitl none_iris" in out
