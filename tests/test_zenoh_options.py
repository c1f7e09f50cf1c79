"""ZenohOptions / CLI parsing, start-up failure handling, rate limiting and schema warnings (in process)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import socket
import subprocess
import sys

import numpy as np
import pytest

from mavsitl.config import ConfigError
from mavsitl.link import zenoh_mirror as M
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


def test_cli_options():
    o = M.options_from_args(parse(["--vehicle", "uav7", "--zenoh-connect", "tcp/10.0.0.5:7447",
                                   "--zenoh-connect", "tls/r2:7447", "--zenoh-listen", "tcp/127.0.0.1:9000",
                                   "--zenoh-rate", "state=100", "--zenoh-rate", "imu=25"]), 0)
    assert o.vehicle_name == "uav7" and o.connect == ("tcp/10.0.0.5:7447", "tls/r2:7447")
    assert o.listen_endpoints == ("tcp/127.0.0.1:9000",)
    assert o.rates_hz["state"] == 100.0 and o.rates_hz["imu"] == 25.0 and o.rates_hz["clock"] == 1.0
    assert not M.options_from_args(parse(["--no-zenoh"]), 0).enabled


def test_mavsitl_run_uses_the_publisher_process_where_it_can_run(monkeypatch):
    """x86-64: the publisher process unless --zenoh-in-process; elsewhere in process, and asking for
    the process there is an error naming the machine."""
    monkeypatch.setattr(M.platform, "machine", lambda: "x86_64")
    assert M.options_from_args(parse([]), 0).process is True
    assert M.options_from_args(parse(["--zenoh-in-process"]), 0).process is False
    assert M.options_from_args(parse(["--zenoh-process"]), 0).process is True
    monkeypatch.setattr(M.platform, "machine", lambda: "aarch64")
    assert M.options_from_args(parse([]), 0).process is False
    with pytest.raises(ConfigError, match="aarch64"):
        M.options_from_args(parse(["--zenoh-process"]), 0)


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


@pytest.mark.parametrize("process", [True, False], ids=["process", "in_process"])
def test_port_in_use_is_one_warning_and_no_mirror(process):
    import multiprocessing

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        lines: list[str] = []
        opts = M.ZenohOptions(vehicle="x", listen=(f"tcp/127.0.0.1:{port}",), process=process)
        m = M.ZenohMirror.open(opts, INFO, log=lines.append)
    assert not [p for p in multiprocessing.active_children() if p.name.startswith("mavsitl-zenoh")]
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


def test_in_process_is_the_default_and_options_are_checked():
    assert M.ZenohOptions().process is False
    assert M.ZenohOptions(process=True).process is True  # this test machine is x86-64
    for kw, message in (({"start_timeout_s": 0}, "start_timeout_s"),
                        ({"poll_interval_s": 2.0}, "poll_interval_s"), ({"ring_rows": 1}, "ring_rows")):
        with pytest.raises(ValueError, match=message):
            M.ZenohOptions(**kw)


@pytest.fixture(params=[True, False], ids=["process", "in_process"])
def mirror(request):
    lines: list[str] = []
    m = M.ZenohMirror.open(M.ZenohOptions(vehicle="unit", listen=(f"tcp/127.0.0.1:{M.free_loopback_port()}",),
                                          rates_hz={"status": 4.0}, process=request.param), INFO,
                           log=lines.append)
    assert m is not None, lines
    m.test_log = lines
    try:
        yield m
    finally:
        m.close()


def test_rates_run_on_a_simulated_time_grid(mirror):
    v = Vehicle(load_airframe("iris"))
    # 1 kHz steps with jitter-free integer time: 50 Hz state → every 20th step, from t = 0.
    published = [t for t in range(0, 1_000_001, 1000) if mirror.maybe_publish_state(t, v)]
    assert published == list(range(0, 1_000_001, 20000))
    # Irregular calls: the first call at or after each 250 ms grid point publishes, nothing in between.
    calls = [0, 100_000, 249_999, 250_001, 260_000, 740_000, 760_000, 999_999, 1_000_000]
    status = {"armed": False, "mode": "MANUAL", "mission_item": None, "battery_voltage_V": None,
              "battery_current_A": None, "battery_remaining_pct": None}
    assert [t for t in calls if mirror.publish_status(t, status)] == [0, 250_001, 740_000, 760_000, 1_000_000]
    # Rate 0 (the sensors' default): every sample.
    s = [mirror._take("imu", t) for t in (5, 6, 7, 7000)]
    assert s == [True] * 4


def test_on_step_publishes_what_is_due(mirror):
    v = Vehicle(load_airframe("iris"))
    calls = {"status": 0, "clock": 0}

    def status():
        calls["status"] += 1
        return {"armed": True, "mode": "HOLD", "mission_item": None, "battery_voltage_V": 12.0,
                "battery_current_A": 1.0, "battery_remaining_pct": 50.0}

    def clock():
        calls["clock"] += 1
        return {"wall_time_s": 0.0, "real_time_factor": 1.0, "steps": 0, "links": {}}

    before = mirror.published
    for t in range(0, 2_000_001, 1000):
        mirror.on_step(t, v, [0.5] * 4, status, clock)
    # 2 s: state 101, actuators 101 (50 Hz), status 9 (4 Hz), clock 3 (1 Hz) — built only when due.
    assert calls == {"status": 9, "clock": 3}
    mirror.flush()  # this loop outruns real time: the last burst may still be waiting
    assert mirror.published - before == 101 + 101 + 9 + 3
    assert mirror.dropped == 0


def test_undocumented_sample_fields_warn_once(mirror):
    @dataclasses.dataclass
    class OddImu:
        t_us: int
        accel_frd_m_s2: np.ndarray
        gyro_frd_rad_s: np.ndarray
        temperature_degC: float

    for t in range(3):
        assert mirror.publish_sensor("imu", OddImu(t, np.zeros(3), np.zeros(3), 20.0))
        mirror.flush()  # the check runs when a sample class is first encoded
    assert len(mirror.test_log) == 1 and "undocumented ['temperature_degC']" in mirror.test_log[0]


def test_state_payload_of_a_tilted_moving_vehicle(mirror):
    from mavsitl.frames import euler_from_quat, quat_from_euler

    af = load_airframe("pelican")
    v = Vehicle(af, level="full")
    q = quat_from_euler(0.3, -0.2, 2.5)
    v.reset(p_ned_m=(1.0, -2.0, -3.0), v_ned_m_s=(0.5, 0.25, -1.0), q_nb_wxyz=q, w_frd_rad_s=(0.1, -0.2, 0.3))
    v.set_motor_commands(np.array([0.6, 0.5, 0.55, 0.65]))
    v.step(5)
    p = mirror.state_payload(v.t_us, v)
    np.testing.assert_allclose(p["rpy_rad"], euler_from_quat(v.q_nb_wxyz), rtol=0, atol=1e-14)
    assert p["lat_deg"] is None  # no home, no geodesy
    decoded = json.loads(mirror._encode(p))
    # The reader's lists (one tolist() per model array) equal the Vehicle's own properties exactly.
    for name in ("p_ned_m", "v_ned_m_s", "a_ned_m_s2", "q_nb_wxyz", "w_frd_rad_s", "omega_rad_s", "current_A",
                 "voltage_V"):
        assert decoded[name] == getattr(v, name).tolist(), name
    for name in ("power_W", "on_ground", "crashed"):
        assert decoded[name] == getattr(v, name), name
    assert mirror._truth.calls == []  # every array field came from the fast path


def test_state_voltages_are_clamped_like_the_model():
    """Commanded voltages outside [0, v_max] (set_voltages) come out as Vehicle.voltage_V clamps them."""
    af = load_airframe("iris")
    v = Vehicle(af, level="full")
    r = M._TruthReader(v)
    vmax = af.motor.max_voltage_V
    assert r.vmax == vmax
    for volts in ([-1.0, 0.0, vmax, vmax + 3.0], [0.5, 1e-300, -0.0, vmax * 0.999]):
        v.set_voltages(np.array(volts))
        assert r.read()["voltage_V"] == v.voltage_V.tolist() == np.clip(volts, 0.0, vmax).tolist()


def test_a_replaced_state_array_is_noticed():
    v = Vehicle(load_airframe("iris"))
    r = M._TruthReader(v)
    assert r.read()["p_ned_m"] == v.p_ned_m.tolist()
    v.x = v.x.copy()  # a model that reallocates its state must not be read from the stale array
    assert r.read() is None



def _sample_as_json(sample) -> dict:
    """A second encoding of a sample: field by field with tolist(), as the issue defines the payload."""
    return {f.name: (getattr(sample, f.name).tolist() if hasattr(getattr(sample, f.name), "tolist")
                     else getattr(sample, f.name)) for f in dataclasses.fields(sample)}


@pytest.mark.parametrize(("imu_hz", "process", "imu_rate_hz", "finish", "first_tick"),
                         [(250.0, True, 0.0, "detach", False), (200.0, True, 0.0, "detach", False),
                          (250.0, False, 0.0, "detach", False), (200.0, False, 0.0, "flush", False),
                          (250.0, False, 100.0, "detach", False), (250.0, True, 100.0, "detach", False),
                          (200.0, True, 0.0, "flush", False),
                          (200.0, False, 0.0, "flush", True), (250.0, True, 0.0, "detach", True),
                          (200.0, True, 0.0, "flush", True), (250.0, True, 0.0, "nowait", True)])
def test_attached_simulator_publishes_every_sample_the_autopilot_got_once_and_unaltered(
        imu_hz, process, imu_rate_hz, finish, first_tick):
    """A Simulator flies 3.05 s (off the batch grid) with the mirror attached; a subscriber in this
    process gets every sensor sample the autopilot received exactly once (a 200 Hz IMU repeats samples
    across 250 Hz ticks), bit for bit, the last ticks' samples too; with an IMU rate limit, the first
    sample at or after each multiple of its period. State on the 20 ms grid equals the vehicle at those
    ticks, and the status comes from the autopilot. Either mirror's flush() alone also takes the last
    ticks' samples; so does a detach that does not wait for the publisher process (the bench's).
    Attached after the first tick (and without a rate limit) the publisher process
    takes the samples from the sensor suite's tapes, not the sample objects."""
    zenoh = pytest.importorskip("zenoh")
    from mavsitl.sim import Simulator

    port = M.free_loopback_port()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0,
                                 sensors={"imu": {"rate_hz": imu_hz}})
    opts = M.ZenohOptions(vehicle="hook", listen=(f"tcp/127.0.0.1:{port}",), process=process,
                          rates_hz={"imu": imu_rate_hz})
    mirror = M.ZenohMirror.open(opts, INFO, home=sim.home)
    assert mirror is not None
    got: list[tuple[str, dict]] = []
    session = zenoh.open(M.session_config(zenoh, listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                          config_file=None, mode="client"))
    try:
        sub = session.declare_subscriber(
            "mavsitl/hook/**", lambda s: got.append((str(s.key_expr), json.loads(s.payload.to_bytes()))))
        assert mirror.wait_for_subscribers(10.0)
        import time

        time.sleep(0.3)  # every key's subscription, not only the state's
        seen: dict[str, list] = {"imu": [], "mag": [], "baro": [], "gps": []}
        truth: dict[int, dict] = {}  # t_us → the vehicle, commands and autopilot status at that tick

        def record(s):  # runs before the mirror's hook, on the same tick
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
        assert (getattr(mirror, "_tapes", None) is not None) == (first_tick and process)
        sim.autopilot.takeoff(5.0)
        sim.run(until_us=3_052_000)
        if finish == "flush":
            mirror.flush()
        else:
            detach(wait=finish != "nowait")
        # The last state and the last IMU batch: the publisher process writes the state rows as they
        # come and the samples at its releases, so the final batches may arrive well after the state.
        last_imu_us = seen["imu"][-1].t_us
        if imu_rate_hz:  # the newest sample at or after a multiple of the 10 ms period
            last_imu_us = next(x.t_us for x in seen["imu"] if x.t_us >= last_imu_us // 10_000 * 10_000)
        last = {"state": max(truth) // 20_000 * 20_000, "sensor/imu": last_imu_us}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not all(
                any(k.endswith("/" + w) and p["t_us"] == t for k, p in list(got)) for w, t in last.items()):
            time.sleep(0.05)
        sub.undeclare()
    finally:
        session.close()
        mirror.close()
    received = {kind: [s for k, p in got if k == f"mavsitl/hook/sensor/{kind}" for s in p["samples"]]
                for kind in seen}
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


def test_echo_table_shows_one_row_per_sample_of_a_batch():
    from mavsitl.link import zenoh_echo as E

    batch = {"t_us": 8000, "samples": [{"t_us": 4000, "pressure_hPa": 1013.0},
                                       {"t_us": 8000, "pressure_hPa": 1012.5}]}
    assert E._rows(batch) == batch["samples"]
    state = {"t_us": 20000, "p_ned_m": [0.0, 0.0, -1.0]}
    assert E._rows(state) == [state]
    assert E._rows({"t_us": 1, "samples": [], "x": 2}) == [{"t_us": 1, "samples": [], "x": 2}]
    assert E._rows([1, 2]) == [{"value": [1, 2]}]


def test_echo_json_line_copies_a_json_payload_and_wraps_anything_else():
    from mavsitl.link import zenoh_echo as E

    raw = b'{"t_us":8000,"samples":[{"t_us":8000,"pressure_hPa":1012.5}]}'
    line = E._json_line("mavsitl/0/sensor/baro", raw)
    assert line.endswith("\n")
    assert json.loads(line) == {"key": "mavsitl/0/sensor/baro", "payload": json.loads(raw)}
    assert json.loads(E._json_line('odd"key', b"\xff not json")) == {"key": 'odd"key',
                                                                     "payload": {"raw": "\ufffd not json"}}


def test_process_mode_is_refused_off_x86_64(monkeypatch):
    # Its lock-free rings rely on x86-64 store ordering; elsewhere the user gets the reason, not a race.
    monkeypatch.setattr(M.platform, "machine", lambda: "aarch64")
    with pytest.raises(ValueError, match="x86-64.*aarch64"):
        M.ZenohOptions(process=True)
    assert M.ZenohOptions().process is False
