"""ZenohOptions / CLI parsing, start-up failure handling, rate limiting, the rows the mirror builds from a
vehicle and a simulator (bit for bit), schema warnings and echo's decoding (in process)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import socket
import subprocess
import sys
import types

import numpy as np
import pytest

from mavsitl.config import ConfigError
from mavsitl.link import zenoh_mirror as M
from mavsitl.link import zenoh_schema as S
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.model import Vehicle

INFO = {"airframe": "iris", "airframe_params": {}, "run": {}}


def parse(argv):
    p = argparse.ArgumentParser()
    p.add_argument("--instance", type=int, default=0)
    M.add_arguments(p)
    return p.parse_args(argv)


def test_defaults_are_loopback_peer_per_instance():
    o = M.options_from_args(parse([]), 3)
    assert o.enabled and o.vehicle_name == "3" and o.listen_endpoints == ("tcp/127.0.0.1:7450",)
    assert o.connect == () and o.config_file is None
    assert dict(o.rates_hz) == {"state": 50.0, "imu": 0.0, "mag": 0.0, "baro": 0.0, "gps": 0.0,
                                "actuators": 50.0, "status": 10.0, "clock": 1.0}
    zenoh = pytest.importorskip("zenoh")
    cfg = M.session_config(zenoh, listen=o.listen_endpoints, connect=o.connect, config_file=None)
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7450"]
    assert json.loads(cfg.get_json("transport/link/tx/queue/congestion_control/drop/wait_before_drop")) == 0
    # Zenoh's shared-memory transport leaves /dev/shm/<id>.zenoh behind every session: off.
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False


def test_cli_options():
    o = M.options_from_args(parse(["--vehicle", "uav7", "--zenoh-connect", "tcp/10.0.0.5:7447",
                                   "--zenoh-connect", "tls/r2:7447", "--zenoh-listen", "tcp/127.0.0.1:9000",
                                   "--zenoh-rate", "state=100", "--zenoh-rate", "imu=25"]), 0)
    assert o.vehicle_name == "uav7" and o.connect == ("tcp/10.0.0.5:7447", "tls/r2:7447")
    assert o.listen_endpoints == ("tcp/127.0.0.1:9000",)
    assert o.rates_hz["state"] == 100.0 and o.rates_hz["imu"] == 25.0 and o.rates_hz["clock"] == 1.0
    assert not M.options_from_args(parse(["--no-zenoh"]), 0).enabled


@pytest.mark.parametrize(("argv", "message"), [
    (["--zenoh-rate", "state"], "expected KEY=HZ"),
    (["--zenoh-rate", "stat=5"], "unknown key 'stat'"),
    (["--zenoh-rate", "state=-1"], "expected a rate >= 0"),
    (["--vehicle", "a/b"], "one Zenoh key chunk"),
    (["--zenoh-connect", "10.0.0.5:7447"], "expected a Zenoh endpoint"),
    (["--zenoh-config", "/nonexistent/zenoh.json5"], "file not found"),
])
def test_bad_options_name_the_option(argv, message):
    with pytest.raises(ConfigError, match=message):
        M.options_from_args(parse(argv), 0)


def test_config_file_keeps_its_settings_and_scouting_stays_off(tmp_path):
    zenoh = pytest.importorskip("zenoh")
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7446"] },'
                 ' scouting: { gossip: { enabled: true } } }')
    o = M.options_from_args(parse(["--zenoh-config", str(f)]), 0)
    assert o.listen_endpoints is None
    cfg = M.session_config(zenoh, listen=o.listen_endpoints, connect=o.connect, config_file=o.config_file)
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7446"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False  # unset in the file: off
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is True     # set in the file: kept


def test_port_in_use_is_one_warning_and_no_mirror():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        lines: list[str] = []
        opts = M.ZenohOptions(vehicle="x", listen=(f"tcp/127.0.0.1:{port}",))
        m = M.ZenohMirror.open(opts, INFO, log=lines.append)
    assert m is None
    assert len(lines) == 1 and "\n" not in lines[0] and lines[0].startswith("warning: Zenoh mirror off")
    assert f"tcp/127.0.0.1:{port}" in lines[0]


def test_disabled_opens_nothing():
    assert M.ZenohMirror.open(M.ZenohOptions(enabled=False), INFO) is None


def test_zenoh_is_imported_lazily():
    code = ("import sys, argparse, mavsitl.link.zenoh_mirror as m, mavsitl.link.zenoh_echo as e;"
            "p = argparse.ArgumentParser(); m.add_arguments(p); e.add_arguments(argparse.ArgumentParser());"
            "m.options_from_args(p.parse_args([]), 0); print('zenoh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"


def test_options_are_checked():
    with pytest.raises(ValueError, match="burst_interval_s"):
        M.ZenohOptions(burst_interval_s=2.0)
    assert not hasattr(M.ZenohOptions(), "process")  # one mirror, the same on every machine


class Recorder:
    """Stands in for the mirror's puts: every message as (key name, payload), decoded on demand."""

    def __init__(self, mirror: M.ZenohMirror) -> None:
        self.messages: list[tuple[str, bytes]] = []
        self.mirror = mirror
        mirror._put = self.put  # the instance attribute shadows the method: nothing reaches Zenoh

    def put(self, name: str, payload: bytes | None) -> int:
        if payload is None:
            return 0
        self.messages.append((name, payload))
        self.mirror.published += 1
        return 1

    def samples(self, name: str) -> list[dict]:
        key = S.key_expr(self.mirror.vehicle, S.key_spec(name).suffix)
        return [x for n, p in self.messages if n == name for x in S.decode(key, p)]


@pytest.fixture
def mirror():
    lines: list[str] = []
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="unit", listen=(f"tcp/127.0.0.1:{M.free_loopback_port()}",),
                                          rates_hz={"status": 4.0}), INFO, log=lines.append)
    assert m is not None, lines
    m.test_log = lines
    try:
        yield m
    finally:
        m.close()


def test_rates_run_on_a_simulated_time_grid(mirror):
    rec = Recorder(mirror)
    v = Vehicle(load_airframe("iris"))
    # 1 kHz steps with jitter-free integer time: 50 Hz state → every 20th step, from t = 0.
    for t in range(0, 1_000_001, 1000):
        v.t_us = t
        mirror.on_step(t, v)
    mirror.flush()
    assert [x["t_us"] for x in rec.samples("state")] == list(range(0, 1_000_001, 20000))
    # Irregular calls: the first call at or after each 250 ms grid point takes a status, nothing between.
    calls = [0, 100_000, 249_999, 250_001, 260_000, 740_000, 760_000, 999_999, 1_000_000]
    status = {"armed": False, "mode": "MANUAL", "mission_item": None, "battery_voltage_V": None,
              "battery_current_A": None, "battery_remaining_pct": None}
    for t in calls:
        mirror.capture(t + 2_000_000, v, status=lambda: status)
    mirror.flush()
    assert [x["t_us"] - 2_000_000 for x in rec.samples("status")] == [0, 250_001, 740_000, 760_000, 1_000_000]
    # Rate 0 (the sensors' default): every sample.
    assert [mirror._take("imu", t) for t in (5, 6, 7, 7000)] == [True] * 4


def test_on_step_publishes_what_is_due(mirror):
    rec = Recorder(mirror)
    v = Vehicle(load_airframe("iris"))
    calls = {"status": 0, "clock": 0}

    def status():
        calls["status"] += 1
        return {"armed": True, "mode": "HOLD", "mission_item": None, "battery_voltage_V": 12.0,
                "battery_current_A": 1.0, "battery_remaining_pct": 50.0}

    def clock():
        calls["clock"] += 1
        return {"wall_time_s": 0.0, "real_time_factor": 1.0, "steps": 0, "links": {}}

    for t in range(0, 2_000_001, 1000):
        mirror.on_step(t, v, [0.5] * 4, status, clock)
    # 2 s: state 101, actuators 101 (50 Hz), status 9 (4 Hz), clock 3 (1 Hz) — built only when due.
    assert calls == {"status": 9, "clock": 3}
    mirror.flush()  # this loop outruns real time: the last burst may still be waiting
    counts = {k: len(rec.samples(k)) for k in ("state", "actuators", "status", "clock")}
    assert counts == {"state": 101, "actuators": 101, "status": 9, "clock": 3}
    assert rec.samples("actuators")[0]["u_channels"] == [0.5] * 4
    # A release at the first due step, then every burst_interval_s of wall time or MAX_RECORDS due
    # steps: a few rows messages, none of more than MAX_RECORDS rows.
    state_messages = [S.decode_rows(p)[0] for n, p in rec.messages if n == "state"]
    assert len(state_messages) < 101 / 5 and max(map(len, state_messages)) <= M.MAX_RECORDS
    assert mirror.dropped == 0
    clocks = rec.samples("clock")
    assert clocks[-1]["zenoh_published"] > clocks[0]["zenoh_published"]


def test_sensor_samples_become_rows_with_their_documented_fields(mirror):
    """Sensor samples handed in (as the HIL server does) come out as rows, every field bit for bit; an
    undocumented extra field is one warning and left out; a sample without a documented field cannot be
    encoded: one warning, the message dropped, counted."""
    rec = Recorder(mirror)

    @dataclasses.dataclass
    class OddImu:
        t_us: int
        accel_frd_m_s2: np.ndarray
        gyro_frd_rad_s: np.ndarray
        temperature_degC: float

    rng = np.random.default_rng(5)
    sent = [OddImu(t, rng.standard_normal(3), rng.standard_normal(3), 20.0) for t in range(0, 40_000, 4000)]
    for x in sent:
        assert mirror.publish_sensor("imu", x)
    mirror.flush()
    got = rec.samples("imu")
    assert [g["t_us"] for g in got] == [x.t_us for x in sent]
    for g, x in zip(got, sent, strict=True):
        assert g["accel_frd_m_s2"] == x.accel_frd_m_s2.tolist()
        assert g["gyro_frd_rad_s"] == x.gyro_frd_rad_s.tolist()
    assert list(got[0]) == ["t_us", "accel_frd_m_s2", "gyro_frd_rad_s"]
    assert len(mirror.test_log) == 1 and "undocumented ['temperature_degC']" in mirror.test_log[0]

    @dataclasses.dataclass
    class ShortBaro:
        t_us: int
        pressure_hPa: float

    mirror.publish_sensor("baro", ShortBaro(0, 1013.25))
    mirror.flush()
    assert rec.samples("baro") == [] and mirror.dropped == 1
    assert "cannot encode a baro message" in mirror.test_log[-1]


def _state_of(mirror, v, t_us):
    rec = Recorder(mirror)
    v.t_us = t_us
    mirror.capture(t_us, v)
    mirror.flush()
    (state,) = rec.samples("state")
    return state, rec


def test_state_row_of_a_tilted_moving_vehicle_is_its_properties_bit_for_bit(mirror):
    from mavsitl.frames import euler_from_quat, quat_from_euler

    af = load_airframe("pelican")
    v = Vehicle(af, level="full")
    q = quat_from_euler(0.3, -0.2, 2.5)
    v.reset(p_ned_m=(1.0, -2.0, -3.0), v_ned_m_s=(0.5, 0.25, -1.0), q_nb_wxyz=q, w_frd_rad_s=(0.1, -0.2, 0.3))
    v.set_motor_commands(np.array([0.6, 0.5, 0.55, 0.65]))
    v.step(5)
    p, rec = _state_of(mirror, v, v.t_us)
    np.testing.assert_allclose(p["rpy_rad"], euler_from_quat(v.q_nb_wxyz), rtol=0, atol=1e-14)
    assert p["lat_deg"] is None and p["alt_msl_m"] is None  # no home, no geodesy
    for name in ("p_ned_m", "v_ned_m_s", "a_ned_m_s2", "q_nb_wxyz", "w_frd_rad_s", "omega_rad_s", "current_A",
                 "voltage_V"):
        assert p[name] == getattr(v, name).tolist(), name
    for name in ("power_W", "on_ground", "crashed"):
        assert p[name] == getattr(v, name), name
    assert mirror._truth.calls == []  # every array field came from the arrays behind the properties
    (payload,) = [pl for n, pl in rec.messages if n == "state"]
    assert payload[:4] == S.ROWS_MAGIC and len(payload) == 16 + 8 * S.row_width(S.key_spec("state"), 4)


@pytest.mark.parametrize("level", ["simple", "base"])
def test_state_voltages_are_null_below_mavfull(mirror, level):
    v = Vehicle(load_airframe("iris"), level=level)
    v.step(3)
    p, _ = _state_of(mirror, v, v.t_us)
    assert v.voltage_V is None and p["voltage_V"] is None
    assert p["omega_rad_s"] == v.omega_rad_s.tolist() and p["current_A"] == v.current_A.tolist()


def test_state_voltages_are_clamped_like_the_model(mirror):
    """Commanded voltages outside [0, v_max] (set_voltages) come out as Vehicle.voltage_V clamps them."""
    af = load_airframe("iris")
    v = Vehicle(af, level="full")
    vmax = af.motor.max_voltage_V
    for k, volts in enumerate(([-1.0, 0.0, vmax, vmax + 3.0], [0.5, 1e-300, -0.0, vmax * 0.999])):
        v.set_voltages(np.array(volts))
        p, _ = _state_of(mirror, v, 20_000 * (k + 1))
        assert p["voltage_V"] == v.voltage_V.tolist() == np.clip(volts, 0.0, vmax).tolist()
    assert mirror._truth.vmax == vmax


def test_a_replaced_state_array_is_noticed(mirror):
    v = Vehicle(load_airframe("iris"))
    r = M._TruthReader(v)
    assert r.capture() is not None
    v.x = v.x.copy()  # a model that reallocates its state must not be read from the stale array
    assert r.capture() is None
    v.x[0:3] = (1.0, 2.0, 3.0)
    p, _ = _state_of(mirror, v, 0)
    assert p["p_ned_m"] == [1.0, 2.0, 3.0]


def _sample_as_json(sample) -> dict:
    """A second encoding of a sample: field by field with tolist(), as the schema names them."""
    return {f.name: (getattr(sample, f.name).tolist() if hasattr(getattr(sample, f.name), "tolist")
                     else getattr(sample, f.name)) for f in dataclasses.fields(sample)}


@pytest.mark.parametrize(("imu_hz", "imu_rate_hz", "finish", "first_tick"),
                         [(250.0, 0.0, "detach", False), (200.0, 0.0, "detach", False),
                          (200.0, 0.0, "flush", False), (250.0, 100.0, "detach", False),
                          (200.0, 0.0, "flush", True), (250.0, 0.0, "detach", True)])
def test_attached_simulator_publishes_every_sample_the_autopilot_got_once_and_unaltered(
        imu_hz, imu_rate_hz, finish, first_tick):
    """A Simulator flies 3.05 s (off every grid) with the mirror attached; a subscriber in this process
    decodes every sensor sample the autopilot received exactly once (a 200 Hz IMU repeats samples
    across 250 Hz ticks), bit for bit, the last ticks' samples too; with an IMU rate limit, the first
    sample at or after each multiple of its period. State on the 20 ms grid equals the vehicle at
    those ticks, and the status comes from the autopilot. The mirror's flush() alone also takes the
    last ticks' samples."""
    zenoh = pytest.importorskip("zenoh")
    import time

    from mavsitl.engine.simulator import Simulator

    port = M.free_loopback_port()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0,
                                 sensors={"imu": {"rate_hz": imu_hz}})
    opts = M.ZenohOptions(vehicle="hook", listen=(f"tcp/127.0.0.1:{port}",), rates_hz={"imu": imu_rate_hz})
    mirror = M.ZenohMirror.open(opts, INFO, home=sim.home)
    assert mirror is not None
    got: list[tuple[str, dict]] = []
    session = zenoh.open(M.session_config(zenoh, listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                          config_file=None, mode="client"))
    try:
        sub = session.declare_subscriber(
            "mavsitl/hook/**", lambda s: got.extend((str(s.key_expr), x)
                                                    for x in S.decode(str(s.key_expr), s.payload.to_bytes())))
        assert mirror.wait_for_subscribers(10.0)
        time.sleep(0.3)  # every key's subscription, not only the state's
        seen: dict[str, list] = {"imu": [], "mag": [], "baro": [], "gps": []}
        truth: dict[int, dict] = {}  # t_us → the vehicle, commands and autopilot status at that tick

        def record(s):  # runs before the mirror's timer, on the same tick
            for kind, lst in seen.items():
                x = getattr(s.readings, kind)
                if x is not None and (not lst or lst[-1] is not x):
                    lst.append(x)
            v = s.vehicle  # every tick: the mirror's grid is checked against it below
            st = s.autopilot.status
            truth[s.t_us] = {"p_ned_m": v.p_ned_m.tolist(), "q_nb_wxyz": v.q_nb_wxyz.tolist(),
                             "omega_rad_s": v.omega_rad_s.tolist(), "u_channels": s.u.tolist(),
                             "armed": st.armed, "mode": st.mode_name}

        if first_tick:
            sim.tick()
        sim.on_step.append(record)
        detach = M.attach_simulator(mirror, sim)
        sim.autopilot.takeoff(5.0)
        sim.run(until_us=3_052_000)
        if finish == "flush":
            mirror.flush()
        else:
            detach()
        last_imu_us = seen["imu"][-1].t_us
        if imu_rate_hz:  # the newest sample at or after a multiple of the 10 ms period
            last_imu_us = next(x.t_us for x in seen["imu"] if x.t_us >= last_imu_us // 10_000 * 10_000)
        # Wait for the last sample of every key: they arrive in the order of the final release's puts.
        # The status key too: it is released on its own 100 ms grid and can arrive after the others.
        last = {"state": max(truth) // 20_000 * 20_000, "actuators": max(truth) // 20_000 * 20_000,
                "status": max(truth) // 100_000 * 100_000,
                "sensor/imu": last_imu_us,
                **{f"sensor/{k}": seen[k][-1].t_us for k in ("mag", "baro", "gps")}}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not all(
                any(k.endswith("/" + w) and p["t_us"] == t for k, p in list(got)) for w, t in last.items()):
            time.sleep(0.05)
        sub.undeclare()
    finally:
        session.close()
        mirror.close()
    received = {kind: [p for k, p in got if k == f"mavsitl/hook/sensor/{kind}"] for kind in seen}
    t_end = sim.t_us
    assert t_end == 3_052_000
    n_ticks = t_end // 4000 - first_tick  # the ticks seen (the first one's samples come before)
    # 200 Hz: the sample at t = 0 too, which the first tick delivers.
    assert len(seen["imu"]) == (n_ticks if imu_hz == 250.0 else 3_050_000 // 5000 + 1 - first_tick)
    if imu_rate_hz:  # the first sample at or after each 10 ms
        limited, next_us = [], 0
        for x in seen["imu"]:
            if x.t_us >= next_us:
                limited.append(x)
                next_us = (x.t_us // 10_000 + 1) * 10_000
        seen["imu"] = limited
        assert len(limited) == 3_050_000 // 10_000 + 1
    for kind, samples in seen.items():
        assert samples, kind
        assert received[kind] == [_sample_as_json(x) for x in samples], kind
    states = {p["t_us"]: p for k, p in got if k.endswith("/state")}
    acts = {p["t_us"]: p for k, p in got if k.endswith("/actuators")}
    # The first step after attaching (t = 4 or 8 ms) publishes, then the 20 ms grid of simulated time.
    t_first = 8000 if first_tick else 4000
    assert sorted(states) == [t_first, *range(20_000, t_end + 1, 20_000)]
    for t in states:
        row = truth[t]
        for name in ("p_ned_m", "q_nb_wxyz", "omega_rad_s"):
            assert states[t][name] == row[name], (t, name)
        assert acts[t]["u_channels"] == row["u_channels"]
    statuses = [p for k, p in got if k.endswith("/status")]
    assert [p["t_us"] for p in statuses] == [t_first, *range(100_000, t_end + 1, 100_000)]
    for p in statuses:
        row = truth[p["t_us"]]
        assert (p["armed"], p["mode"]) == (row["armed"], row["mode"])
        assert p["mission_item"] is None and p["battery_voltage_V"] is None


def test_attach_takes_a_status_callable_instead_of_the_autopilot():
    """An external autopilot has no sim.autopilot: attach_simulator's ``status`` replaces it."""
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(airframe="iris", seed=1, log_rate_hz=0)
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="ext", listen=(f"tcp/127.0.0.1:{M.free_loopback_port()}",)),
                           INFO)
    assert m is not None
    rec = Recorder(m)
    proxy = types.SimpleNamespace(vehicle=sim.vehicle, u=sim.u, sensors=sim.sensors, add_timer=sim.add_timer,
                                  keep_readings=sim.keep_readings, release_readings=sim.release_readings)
    ext = {"armed": True, "mode": "EXTERNAL", "mission_item": None, "battery_voltage_V": 11.1,
           "battery_current_A": None, "battery_remaining_pct": None}
    try:
        detach = M.attach_simulator(m, proxy, status=lambda: ext)
        sim.run_for(0.25)
        detach()
    finally:
        m.close()
        sim.close()
    statuses = rec.samples("status")
    assert [s["t_us"] for s in statuses] == [4000, 100_000, 200_000]
    assert all({k: v for k, v in s.items() if k != "t_us"} == ext for s in statuses)
    assert len(rec.samples("imu")) == sim.t_us // 4000  # one per tick, the first tick's at t = 4 ms


def test_a_mirror_closed_while_attached_lets_the_simulator_fly_on():
    """close() before the detach (an error path of a caller): the timer keeps being called or not,
    nothing more is published or kept, and the detach afterwards is harmless."""
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(airframe="iris", seed=2, log_rate_hz=0)
    port = M.free_loopback_port()
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="early", listen=(f"tcp/127.0.0.1:{port}",)), INFO)
    assert m is not None
    try:
        detach = M.attach_simulator(m, sim)
        sim.run_for(0.3)
        m.close()
        published = m.published
        assert published >= 3  # state, actuators and the sensors' rows at least
        t_before = sim.t_us
        sim.run_for(0.3)
        assert sim.t_us == t_before + 300_000
        assert len(sim._kept_readings or []) <= 1
        detach()
        assert m.published == published
    finally:
        m.close()
        sim.close()


def test_echo_decodes_rows_and_json_and_wraps_anything_else():
    from mavsitl.link import zenoh_echo as E

    rows = np.array([[4000.0, 1013.0, 15.0, 100.0], [8000.0, 1012.5, 15.0, 104.0]])
    payload = S.encode_rows(rows, 0)
    samples = E._samples("mavsitl/0/sensor/baro", payload)
    assert samples == [
        {"t_us": 4000, "pressure_hPa": 1013.0, "temperature_degC": 15.0, "pressure_alt_m": 100.0},
        {"t_us": 8000, "pressure_hPa": 1012.5, "temperature_degC": 15.0, "pressure_alt_m": 104.0}]
    assert E._rows(samples[0]) == [samples[0]] and E._rows([1, 2]) == [{"value": [1, 2]}]
    line = E._json_line("mavsitl/0/sensor/baro", samples[1])
    assert line.endswith("\n") and json.loads(line) == {"key": "mavsitl/0/sensor/baro", "payload": samples[1]}
    raw = b'{"t_us":8000,"armed":true}'
    assert E._samples("mavsitl/0/status", raw) == [{"t_us": 8000, "armed": True}]
    assert E._samples('odd"key', b"\xff not json") == [{"raw": "\ufffd not json"}]
    with pytest.raises(ValueError, match="rows payload"):
        S.decode_rows(payload[:-8])
