"""Every log format read back by an independent reader and compared with the run that wrote it.

The run: the built-in autopilot's take-off and hover on a pelican (12 s after pre-arm), logged to
.npz, .csv, .mcap and .tlog at once (one engine, four writers), with a test hook beside them that
keeps every sensor sample the backend got. The references are the engine's own in-memory log
(``sim.log``) and that hook's samples; the readers are ``np.load``, the csv module, the mcap package's
reader and pymavlink's ``mavutil.mavlink_connection`` — none of them mavsitl code.
"""

from __future__ import annotations

import csv
import json
import math
import socket
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavsitl.engine.recorder import open_log_writer
from mavsitl.engine.runlog import open_run_log
from mavsitl.geodesy import LocalFrame

FORMATS = ("npz", "csv", "mcap", "tlog")


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    from mavsitl.engine.simulator import Simulator

    d = tmp_path_factory.mktemp("logs")
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=50)
    writers = {ext: open_run_log(sim, d / f"run.{ext}") for ext in FORMATS}
    samples: dict[str, list] = {"imu": [], "mag": [], "baro": [], "gps": []}
    last: dict[str, object] = {}

    def keep(e) -> None:  # the reference: every new sample object, once
        for k in samples:
            x = getattr(e.readings, k)
            if x is not None and x is not last.get(k):
                last[k] = x
                samples[k].append(x)

    sim.on_step.append(keep)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=60_000_000)
    assert ap.takeoff(5.0).accepted and ap.arm().accepted
    sim.run_for(12.0)
    log = sim.log
    sim.close()
    assert all(w.closed for w in writers.values())
    return {"dir": d, "log": log, "samples": samples, "home": sim.home,
            "meta": writers["npz"].metadata}


def _cols(log) -> dict[str, np.ndarray]:
    import dataclasses

    return {f.name: getattr(log, f.name) for f in dataclasses.fields(log)}


# .npz --------------------------------------------------------------------------------------------


def test_npz_holds_the_rows_bit_for_bit_the_samples_and_the_metadata(flown):
    with np.load(flown["dir"] / "run.npz") as z:
        for name, want in _cols(flown["log"]).items():
            assert z[name].tobytes() == np.ascontiguousarray(want).tobytes(), name
        imu = flown["samples"]["imu"]
        assert z["imu.t_s"].tolist() == [s.t_us * 1e-6 for s in imu]
        assert np.array_equal(z["imu.accel_frd_m_s2"], np.array([s.accel_frd_m_s2 for s in imu]))
        gps = flown["samples"]["gps"]
        assert np.array_equal(z["gps.lat_deg"], [g.lat_deg for g in gps])
        assert z["gps.fix_type"].dtype == np.int64
        baro = flown["samples"]["baro"]
        assert np.array_equal(z["baro.pressure_hPa"], [b.pressure_hPa for b in baro])
        mag = flown["samples"]["mag"]
        assert np.array_equal(z["mag.field_frd_gauss"], np.array([m.field_frd_gauss for m in mag]))
        doc = json.loads(str(z["metadata_json"]))
    meta = doc["metadata"]
    assert meta["airframe"] == "pelican" and meta["seed"] == 3 and meta["model_level"] == "full"
    assert meta["home"] == {"lat_deg": flown["home"].lat_deg, "lon_deg": flown["home"].lon_deg,
                            "alt_msl_m": flown["home"].alt_msl_m}
    assert meta["mavsitl_version"] and "start_unix_us" in meta
    # Units of every array: the rows' columns and every stream's.
    assert doc["columns"]["battery_A"]["unit"] == "A" and doc["columns"]["wind_ned_m_s"]["unit"] == "m/s"
    assert doc["streams"]["imu"]["accel_frd_m_s2"]["unit"] == "m/s^2"
    assert all(c["unit"] for s in doc["streams"].values() for c in s.values())
    # The sensors' own rates over the 12 s flown: IMU 250 Hz, GPS 10 Hz (± one sample at the ends).
    dur = flown["log"].t_s[-1] - flown["log"].t_s[0]
    assert len(imu) / dur == pytest.approx(250, rel=0.02) and len(gps) / dur == pytest.approx(10, rel=0.05)


# .csv --------------------------------------------------------------------------------------------


def test_csv_rows_and_sibling_sensor_files_read_with_the_csv_module(flown):
    d = flown["dir"]
    with open(d / "run.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    assert header[0] == "t_s [s]" and "p_ned_m.2 [m]" in header and "battery_V [V]" in header
    log = _cols(flown["log"])
    assert len(body) == len(log["t_s"])
    i = 0
    for name, a in log.items():
        a2 = a.reshape(len(a), -1)
        for k in range(a2.shape[1]):
            got = [r[i] for r in body]
            i += 1
            if a.dtype.kind == "f":
                # Shortest round-trip text: the same float64s (NaN where the log says NaN).
                want = a2[:, k]
                g = np.array([float(x) for x in got])
                assert np.array_equal(g, want, equal_nan=True), (name, k)
            else:
                assert [int(x) for x in got] == a2[:, k].astype(np.int64).tolist(), (name, k)
    assert i == len(header)
    with open(d / "run.imu.csv", newline="") as fh:
        imu = list(csv.DictReader(fh))
    ref = flown["samples"]["imu"]
    assert len(imu) == len(ref)
    assert all(float(r["gyro_frd_rad_s.1 [rad/s]"]) == s.gyro_frd_rad_s[1]
               for r, s in zip(imu, ref, strict=True))
    with open(d / "run.gps.csv", newline="") as fh:
        gps = list(csv.DictReader(fh))
    want = [g.satellites_visible for g in flown["samples"]["gps"]]
    assert [int(r["satellites_visible [1]"]) for r in gps] == want
    meta = json.loads((d / "run.meta.json").read_text())
    assert meta["metadata"]["seed"] == 3 and meta["columns"]["u"]["width"] == 4


# .mcap -------------------------------------------------------------------------------------------


def test_mcap_read_with_the_mcap_reader_one_channel_per_stream_with_unit_tagged_schemas(flown):
    from mcap.reader import make_reader

    with open(flown["dir"] / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/mavsitl/state", "/mavsitl/imu", "/mavsitl/mag", "/mavsitl/baro",
                               "/mavsitl/gps"}
        msgs: dict[str, list] = {t: [] for t in topics}
        times: dict[str, list] = {t: [] for t in topics}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            msgs[channel.topic].append(json.loads(message.data))
            times[channel.topic].append(message.log_time)
            js = json.loads(schema.data)
            assert set(js["properties"]) == set(msgs[channel.topic][-1])
            assert all("unit" in p for p in js["properties"].values())
        meta = json.loads(next(m for m in reader.iter_metadata() if m.name == "mavsitl.end").metadata["json"])
    assert summary.statistics.message_count == sum(len(v) for v in msgs.values())
    log = _cols(flown["log"])
    state = msgs["/mavsitl/state"]
    assert len(state) == len(log["t_s"])
    for name, a in log.items():
        got = [m[name] for m in state]
        if a.dtype.kind == "f":
            g = np.array([[math.nan if x is None else x for x in v] if isinstance(v, list) else
                          (math.nan if v is None else v) for v in got])
            assert np.array_equal(g, a, equal_nan=True), name
        else:
            assert np.array_equal(np.array(got), a), name
    ref = flown["samples"]["imu"]
    assert [m["accel_frd_m_s2"] for m in msgs["/mavsitl/imu"]] == [s.accel_frd_m_s2.tolist() for s in ref]
    # Log times: start_unix_us + the simulated time, in ns.
    t0_ns = meta["metadata"]["start_unix_us"] * 1000
    assert times["/mavsitl/imu"] == [t0_ns + s.t_us * 1000 for s in ref]
    assert meta["metadata"]["airframe"] == "pelican"


# .tlog -------------------------------------------------------------------------------------------


def _tlog_records(path: Path) -> list[tuple[int, bytes]]:
    """(timestamp µs, frame) by the tlog layout itself: 8 bytes big-endian, then one MAVLink 2 frame."""
    data = path.read_bytes()
    out, i = [], 0
    while i < len(data):
        (ts,) = struct.unpack(">Q", data[i:i + 8])
        assert data[i + 8] == 0xFD, f"no MAVLink 2 frame at byte {i + 8}"
        n = 10 + data[i + 9] + 2 + (13 if data[i + 10] & 1 else 0)
        out.append((ts, data[i + 8:i + 8 + n]))
        i += 8 + n
    return out


def test_tlog_every_message_read_by_pymavlink_and_matching_the_run(flown):
    from pymavlink import mavutil

    path = flown["dir"] / "run.tlog"
    records = _tlog_records(path)
    conn = mavutil.mavlink_connection(str(path))
    got = []
    while True:
        m = conn.recv_match()
        if m is None:
            break
        got.append(m)
    conn.close()
    assert [m.get_type() for m in got if m.get_type() == "BAD_DATA"] == []
    assert len(got) == len(records)  # pymavlink reads every message the file holds
    ts = [r[0] for r in records]
    assert ts == sorted(ts) and all(t % 4 == 0 for t in ts)  # link 0 in MAVProxy's two low bits
    assert [round(m._timestamp * 1e6) for m in got] == ts
    kinds = {m.get_type() for m in got}
    assert {"HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT", "HIL_STATE_QUATERNION", "HIL_SENSOR",
            "HIL_GPS", "HIL_ACTUATOR_CONTROLS", "STATUSTEXT"} <= kinds
    log = flown["log"]
    truth = [m for m in got if m.get_type() == "HIL_STATE_QUATERNION"]
    assert [m.time_usec for m in truth] == [round(t * 1e6) for t in log.t_s]
    frame = LocalFrame(flown["home"])
    geo = np.array([frame.to_geodetic(*p) for p in log.p_ned_m])
    lat = np.array([m.lat for m in truth]) * 1e-7
    alt = np.array([m.alt for m in truth]) * 1e-3
    # degE7 and mm: the rounding of the MAVLink integers (1e-7 deg ~ 1.1 cm).
    assert np.max(np.abs(lat - geo[:, 0])) <= 0.5e-7 + 1e-12 and np.max(np.abs(alt - geo[:, 2])) <= 0.5e-3
    q = np.array([m.attitude_quaternion for m in truth])
    assert np.max(np.abs(q - log.q_nb_wxyz)) < 1e-7  # float32
    sensors = [m for m in got if m.get_type() == "HIL_SENSOR"]
    ref = flown["samples"]["imu"]
    assert [m.time_usec for m in sensors] == [s.t_us for s in ref]
    acc = np.array([(m.xacc, m.yacc, m.zacc) for m in sensors])
    assert np.max(np.abs(acc - np.array([s.accel_frd_m_s2 for s in ref]))) < 1e-5  # float32 of ~10 m/s²
    # A magnetometer sample is in the HIL_SENSOR of its block (fields_updated bits 6-8).
    assert sum(bool(m.fields_updated & 0x1C0) for m in sensors) == len(flown["samples"]["mag"])
    gps = [m for m in got if m.get_type() == "HIL_GPS"]
    assert [g.lat for g in gps] == [round(s.lat_deg * 1e7) for s in flown["samples"]["gps"]]
    act = [m for m in got if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert np.max(np.abs(np.array([m.controls[:4] for m in act]) - log.u)) < 1e-6
    assert [bool(m.mode & 128) for m in act] == log.armed.tolist()
    first = next(m for m in got if m.get_type() == "STATUSTEXT")
    assert first.text.startswith("mavsitl ") and first.get_srcComponent() == 51


# `mavsitl run` and `mavsitl mission` --------------------------------------------------------------


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_run_tlog_holds_the_frames_the_ground_station_received(tmp_path):
    """`mavsitl run --log x.tlog`: the vehicle's frames on its GCS link, the very datagrams a ground
    station on that link got, plus the simulator's HIL messages."""
    import threading

    port = _free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    gcs.bind(("127.0.0.1", port))
    gcs.settimeout(0.2)
    received: list[bytes] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            try:
                received.append(gcs.recv(65536))
            except TimeoutError:
                continue

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    log = tmp_path / "run.tlog"
    try:
        proc = subprocess.run([sys.executable, "-m", "mavsitl.cli", "run", "--speed", "4", "--duration", "6",
                               "--no-zenoh", "--gcs-udp", f"127.0.0.1:{port}", "--log", str(log)],
                              capture_output=True, text=True, timeout=240)
    finally:
        done.set()
        t.join(5)
        gcs.close()
    assert proc.returncode == 0, proc.stderr
    frames = [f for _, f in _tlog_records(log)]
    vehicle = [f for f in frames if f[5:7] == b"\x01\x01"]  # system 1, component 1
    assert len(received) > 100
    # Every datagram the station got is in the log, in the order it was sent.
    # (A subsequence match: the same bytes recur once the sequence number wraps.)
    j = 0
    for k, r in enumerate(received):
        while j < len(vehicle) and vehicle[j] != r:
            j += 1
        assert j < len(vehicle), f"datagram {k} of {len(received)} is not in the log"
        j += 1
    # and the log has nothing the link did not send (a loopback at 4x loses none of ~1000 datagrams).
    assert len(vehicle) == len(received)
    assert any(f[7:10] == b"\x6b\x00\x00" for f in frames)  # HIL_SENSOR (107) beside them


@pytest.mark.parametrize("cmd", ["run", "mission"])
@pytest.mark.parametrize("name", ["run.txt", "run.NPZX", "run"])
def test_an_unknown_log_extension_is_one_line_naming_the_supported_ones(tmp_path, cmd, name):
    square = Path(__file__).resolve().parents[1] / "examples" / "square.toml"
    args = (["run", "--speed", "max", "--duration", "1", "--no-zenoh", "--no-gcs"] if cmd == "run"
            else ["mission", str(square)])
    p = subprocess.run([sys.executable, "-m", "mavsitl.cli", *args, "--log", str(tmp_path / name)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert "--log" in lines[0] and ".npz, .csv, .mcap, .tlog" in lines[0] and name in lines[0]
    assert sorted(x.name for x in tmp_path.iterdir()) == []


@pytest.mark.parametrize("ext", FORMATS)
def test_mission_log_in_every_format_carries_the_run(tmp_path, ext):
    from mavsitl.engine.logformats.read import read_log

    square = Path(__file__).resolve().parents[1] / "examples" / "square.toml"
    log = tmp_path / f"m.{ext}"
    p = subprocess.run([sys.executable, "-m", "mavsitl.cli", "mission", str(square), "--log", str(log)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    d = read_log(log)
    assert d.n > 1000 and d.metadata["airframe"]
    if ext != "tlog":
        assert d.metadata["scenario"]["name"] == "square" and d.metadata["outcome"] == "completed"
        assert d.metadata["touchdowns"] and d.metadata["checks"]
    else:  # a tlog: the telemetry made from the rows, since no link fed it
        assert d.rows["armed"].any()


def test_a_writer_refuses_a_sample_of_a_stream_it_was_not_given(tmp_path):
    from mavsitl.engine.core import log_schema

    for ext in FORMATS:
        with open_log_writer(tmp_path / f"x.{ext}", log_schema(4), {}) as w, \
                pytest.raises(ValueError, match="no stream 'imu'"):
            w.add_sample("imu", (0.0, np.zeros(3), np.zeros(3)))
