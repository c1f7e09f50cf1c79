"""`mavsitl autopilot --hil` is a complete external autopilot: ground stations fly it over its own
MAVLink link, as they fly PX4, while `mavsitl run --autopilot px4` simulates the vehicle.

Two real processes on loopback: the simulator (the engine with the HIL backend, listening on TCP) and
the autopilot (connecting to it, as PX4 does, and serving the ground-station link). The ground
station is this test: a pymavlink socket bound to 127.0.0.1 port 0 (so nothing else on the machine
can talk to it), or MAVSDK's native library on a private port. Every port is picked free by binding
port 0; every process is killed by its PID in a ``finally``; every wait has a wall-clock bound.

What the numbers are checked against: the autopilot's own telemetry (the estimator's position, as a
ground station sees it), and the simulator's log (the truth) for the same instants, both on the one
simulated clock (the HIL_SENSOR time is GLOBAL_POSITION_INT's time_boot_ms and the log's t_s).
"""

from __future__ import annotations

import contextlib
import json
import math
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from procs import end
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import GroundStation, texts

from mavsitl.geodesy import Home, LocalFrame
from mavsitl.link.gcs import px4_custom_mode, px4_mode_name

ROOT = Path(__file__).resolve().parents[1]
MAVSITL = [sys.executable, "-m", "mavsitl.cli"]
NAN = math.nan

INSTANCE = 1  # not 0, so the test sees the instance shift the HIL port and the system id
SYSID = 1 + INSTANCE
TAKEOFF_ALT_M = 6.0  # set as MIS_TAKEOFF_ALT; NAV_TAKEOFF goes with param7 NaN, as MAVSDK sends it
RTL_ALT_M = 8.0  # above the mission altitude, so Return climbs first
ACCEPT_M = 1.0  # the waypoints' acceptance radius (param2)
WAYPOINTS_NE_M = ((12.0, 0.0), (12.0, 12.0))  # at TAKEOFF_ALT_M above home
ALT_TOL_M = 0.5  # the controller's altitude hold (the brief's bound)
EST_TOL_M = 1.0  # the estimator against the truth (GPS + baro), as tests/test_mavsdk.py
GPS_TOL_M = 3.0  # a GPS fix against home on the ground: eph is ~0.4 m, this is 7 sigma


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def started(args: list[str], out: Path):
    """A process with stdout and stderr in ``out`` (a file: a pipe nobody reads fills up and stalls the
    writer); killed by its PID at exit unless it ended already."""
    fh = open(out, "w")  # noqa: SIM115 - closed in the finally
    p = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT)
    try:
        yield p
    finally:
        end(p)
        fh.close()


def tail(path: Path, n: int = 1500) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else "(no output)"


def simulator(hil_base: int, speed: str, log: Path) -> list[str]:
    return [*MAVSITL, "run", "--autopilot", "px4", "--speed", speed, "--no-zenoh",
            "--instance", str(INSTANCE), "--hil", f"tcpin:127.0.0.1:{hil_base}", "--duration", "900",
            "--status-interval", "0", "--log", str(log)]


def autopilot(hil_base: int, gcs_port: int, report: Path) -> list[str]:
    # --timeout well above the simulator's start-up (imports, the numba cache) on a loaded machine.
    return [*MAVSITL, "autopilot", "--instance", str(INSTANCE), "--hil", f"tcp:127.0.0.1:{hil_base}",
            "--gcs-udp", f"127.0.0.1:{gcs_port}", "--timeout", "60", "--report", str(report)]


def stop(p: subprocess.Popen, out: Path, timeout_s: float = 60.0) -> None:
    """SIGTERM (the simulator writes its log, the autopilot its report), and wait for exit code 0."""
    p.send_signal(signal.SIGTERM)
    rc = p.wait(timeout_s)
    assert rc == 0, f"pid {p.pid} exited with {rc}: {tail(out)}"


class Vehicle:
    """The autopilot as the ground station hears it: every message kept, with waits on them."""

    def __init__(self, gs: GroundStation, procs: list[tuple[subprocess.Popen, Path]]) -> None:
        self.gs, self.procs = gs, procs
        self.msgs: list = []
        self.foreign: list = []  # messages from any other system or component

    def pump(self, wait_s: float = 0.02) -> None:
        select.select([self.gs.sock], [], [], wait_s)
        for m in self.gs.drain():
            (self.msgs if (m.get_srcSystem(), m.get_srcComponent()) == (SYSID, 1) else self.foreign).append(m)

    def wait(self, pred, wall_s: float, what: str, start: int = 0):
        """Pump until ``pred(msg)`` holds for a message at index ≥ start; (index, message)."""
        end = time.monotonic() + wall_s
        i = start
        while True:
            while i < len(self.msgs):
                if pred(self.msgs[i]):
                    return i, self.msgs[i]
                i += 1
            for p, out in self.procs:
                assert p.poll() is None, f"{what}: pid {p.pid} exited with {p.returncode}: {tail(out)}"
            if time.monotonic() > end:
                last = self.last("HEARTBEAT")
                mode = px4_mode_name(last.custom_mode) if last else None
                raise AssertionError(f"{what}: not within {wall_s} s wall (mode {mode}, texts "
                                     f"{texts(self.msgs)[-4:]}); autopilot: {tail(self.procs[-1][1], 600)}")
            self.pump()

    def last(self, kind: str):
        return next((m for m in reversed(self.msgs) if m.get_type() == kind), None)

    def of(self, kind: str, start: int = 0, stop: int | None = None) -> list:
        return [m for m in self.msgs[start:stop] if m.get_type() == kind]

    def command(self, cmd: int, *params: float, wall_s: float = 10.0) -> int:
        """COMMAND_LONG to the autopilot; the result of its COMMAND_ACK (which must name us)."""
        p = [*params, *[NAN] * (7 - len(params))]
        start = len(self.msgs)
        self.gs.send(self.gs.mav.command_long_encode(SYSID, 1, cmd, 0, *p))
        _, ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, wall_s,
                           f"COMMAND_ACK of {cmd}", start)
        assert (ack.target_system, ack.target_component) == (255, 190)
        return ack.result

    def set_param(self, name: str, value: float) -> float:
        start = len(self.msgs)
        self.gs.send(self.gs.mav.param_set_encode(SYSID, 1, name.encode(), value, m2.MAV_PARAM_TYPE_REAL32))
        _, pv = self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 10.0,
                          f"PARAM_VALUE {name}", start)
        return pv.param_value

    def mode_is(self, name: str):
        return lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px4_custom_mode(name)


def position_ned(frame: LocalFrame, gpi) -> np.ndarray:
    """GLOBAL_POSITION_INT in the simulator's local frame (its home is the frame's origin)."""
    return np.array(frame.to_ned(gpi.lat * 1e-7, gpi.lon * 1e-7, gpi.alt * 1e-3))


def truth_at(log, t_s: float) -> np.ndarray:
    """The simulator's true position at t_s (the log's 50 Hz row nearest to it)."""
    i = int(np.argmin(np.abs(log["t_s"] - t_s)))
    assert abs(log["t_s"][i] - t_s) <= 0.011, f"no log row near t = {t_s} s"
    return log["p_ned_m"][i]


@pytest.mark.timeout(900)
def test_a_ground_station_flies_the_external_autopilot_through_a_mission(tmp_path):
    """Identity, parameters, arm, takeoff, a 2-waypoint mission over the mission protocol, Return and
    the landing, all over the autopilot's own link, with --speed max: the autopilot follows the
    simulated clock, and so does every number checked here."""
    hil = free_tcp_port()
    hil_base = hil - INSTANCE  # both processes add --instance to the base port, as PX4's -i N
    gs = GroundStation()  # bound to 127.0.0.1:0: its port is the autopilot's --gcs-udp
    frame = LocalFrame(Home())  # both processes' default home: the origin of the simulator's frame
    run_out, ap_out = tmp_path / "run.out", tmp_path / "autopilot.out"
    log, report = tmp_path / "run.npz", tmp_path / "report.json"
    try:
        with started(simulator(hil_base, "max", log), run_out) as sim, \
                started(autopilot(hil_base, gs.port, report), ap_out) as ap:
            v = Vehicle(gs, [(sim, run_out), (ap, ap_out)])

            # Identity: PX4's, from system 1 + N, on the link given by --gcs-udp.
            _, hb = v.wait(lambda m: m.get_type() == "HEARTBEAT", 120.0, "the first HEARTBEAT")
            assert hb.autopilot == m2.MAV_AUTOPILOT_PX4 and hb.type == m2.MAV_TYPE_QUADROTOR
            assert px4_mode_name(hb.custom_mode) is not None
            assert not hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED
            started_lines = ap_out.read_text()
            assert "autopilot: airframe 'iris'" in started_lines and f"system id {SYSID}" in started_lines

            # Parameters (PARAM_SET and its echo), and position at 50 Hz so that the position at each
            # MISSION_ITEM_REACHED is at most one 20 ms sample old.
            assert v.set_param("MIS_TAKEOFF_ALT", TAKEOFF_ALT_M) == TAKEOFF_ALT_M
            assert v.set_param("RTL_RETURN_ALT", RTL_ALT_M) == RTL_ALT_M
            gpi_id = m2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
            assert v.command(m2.MAV_CMD_SET_MESSAGE_INTERVAL, gpi_id, 20_000) == m2.MAV_RESULT_ACCEPTED

            # Armable: the estimator converged on the simulator's sensors.
            _, st = v.wait(lambda m: m.get_type() == "SYS_STATUS"
                           and m.onboard_control_sensors_health & m2.MAV_SYS_STATUS_PREARM_CHECK,
                           120.0, "armable (SYS_STATUS PREARM_CHECK)")
            # No battery model in the autopilot's process: none claimed, its values unknown.
            assert not st.onboard_control_sensors_present & m2.MAV_SYS_STATUS_SENSOR_BATTERY
            assert (st.voltage_battery, st.current_battery, st.battery_remaining) == (65535, -1, -1)
            # GPS_RAW_INT is the simulator's last HIL_GPS: a 3D fix, on the ground at home.
            _, gps = v.wait(lambda m: m.get_type() == "GPS_RAW_INT" and m.fix_type == 3, 20.0, "a GPS fix")
            g = frame.to_ned(gps.lat * 1e-7, gps.lon * 1e-7, gps.alt * 1e-3)
            assert np.hypot(g[0], g[1]) < GPS_TOL_M and abs(g[2]) < GPS_TOL_M, g
            assert gps.satellites_visible > 0 and 0 < gps.eph < 200  # cm

            # Arm, take off to MIS_TAKEOFF_ALT: Takeoff, then Hold.
            assert v.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
            i_to = len(v.msgs)
            assert v.command(m2.MAV_CMD_NAV_TAKEOFF) == m2.MAV_RESULT_ACCEPTED
            v.wait(v.mode_is("AUTO.TAKEOFF"), 20.0, "Takeoff mode", i_to)
            i_hold, hold_hb = v.wait(v.mode_is("AUTO.LOITER"), 120.0, "Hold after the takeoff", i_to)
            assert hold_hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED
            _, first = v.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 10.0, "position", i_hold)
            i_end, _ = v.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT"
                              and m.time_boot_ms >= first.time_boot_ms + 2000, 60.0, "2 s of Hold", i_hold)
            climb = [m.relative_alt * 1e-3 for m in v.of("GLOBAL_POSITION_INT", i_to, i_end)]
            held = [m.relative_alt * 1e-3 for m in v.of("GLOBAL_POSITION_INT", i_hold, i_end)]
            assert max(climb) <= TAKEOFF_ALT_M + ALT_TOL_M  # no overshoot beyond the tolerance
            assert all(abs(h - TAKEOFF_ALT_M) <= ALT_TOL_M for h in held), (min(held), max(held))
            t_hold_s = first.time_boot_ms * 1e-3
            hold_est_alt_m = first.relative_alt * 1e-3

            # Upload the mission (MISSION_COUNT, REQUEST_INT, ITEM_INT ..., ACK), in both relative
            # frames clients send (6 by mavsdk_server 4.0.5, 3 by libmavsdk 4.1.0).
            wps = [frame.to_geodetic(n, e, -TAKEOFF_ALT_M)[:2] for n, e in WAYPOINTS_NE_M]
            frames = (m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT)
            i0 = len(v.msgs)
            gs.send(gs.mav.mission_count_encode(SYSID, 1, len(wps), m2.MAV_MISSION_TYPE_MISSION))
            for seq, ((lat, lon), fr) in enumerate(zip(wps, frames, strict=True)):
                v.wait(lambda m, s=seq: m.get_type() == "MISSION_REQUEST_INT" and m.seq == s, 10.0,
                       f"MISSION_REQUEST_INT {seq}", i0)
                gs.send(gs.mav.mission_item_int_encode(
                    SYSID, 1, seq, fr, m2.MAV_CMD_NAV_WAYPOINT, int(seq == 0), 1, 0.0, ACCEPT_M, 0.0, NAN,
                    int(round(lat * 1e7)), int(round(lon * 1e7)), TAKEOFF_ALT_M, m2.MAV_MISSION_TYPE_MISSION))
            _, mack = v.wait(lambda m: m.get_type() == "MISSION_ACK", 10.0, "MISSION_ACK", i0)
            assert mack.type == m2.MAV_MISSION_ACCEPTED
            # ... and download it back: the same items.
            i0 = len(v.msgs)
            gs.send(gs.mav.mission_request_list_encode(SYSID, 1, m2.MAV_MISSION_TYPE_MISSION))
            _, count = v.wait(lambda m: m.get_type() == "MISSION_COUNT", 10.0, "MISSION_COUNT", i0)
            assert count.count == len(wps)
            for seq, (lat, lon) in enumerate(wps):
                gs.send(gs.mav.mission_request_int_encode(SYSID, 1, seq, m2.MAV_MISSION_TYPE_MISSION))
                _, it = v.wait(lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s, 10.0,
                               f"MISSION_ITEM_INT {seq}", i0)
                assert (it.x, it.y, it.z) == (int(round(lat * 1e7)), int(round(lon * 1e7)), TAKEOFF_ALT_M)
                assert it.param2 == ACCEPT_M and it.command == m2.MAV_CMD_NAV_WAYPOINT
            gs.send(gs.mav.mission_ack_encode(SYSID, 1, m2.MAV_MISSION_ACCEPTED, m2.MAV_MISSION_TYPE_MISSION))

            # Start it; each waypoint is announced once, where the vehicle is within its radius.
            i_m = len(v.msgs)
            assert v.command(m2.MAV_CMD_MISSION_START, 0, len(wps) - 1) == m2.MAV_RESULT_ACCEPTED
            v.wait(v.mode_is("AUTO.MISSION"), 20.0, "Mission mode", i_m)
            reached = []  # (seq, t_s, the estimate's distance to the waypoint in m)
            i = i_m
            for seq, (n, e) in enumerate(WAYPOINTS_NE_M):
                i, r = v.wait(lambda m: m.get_type() == "MISSION_ITEM_REACHED", 120.0, f"waypoint {seq}", i)
                assert r.seq == seq
                # The position sent after the announcement: the same service call or ≤ 20 ms later.
                j, gpi = v.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 10.0, "position", i + 1)
                p = position_ned(frame, gpi)
                d = float(np.linalg.norm(p - np.array([n, e, -TAKEOFF_ALT_M])))
                reached.append((seq, gpi.time_boot_ms * 1e-3, d))
                assert d <= ACCEPT_M + 1.0, f"waypoint {seq}: reported {d:.2f} m from it"
                i += 1
            assert len(v.of("MISSION_ITEM_REACHED", i_m)) == len(wps)  # once each
            v.wait(lambda m: m.get_type() == "MISSION_CURRENT"
                   and m.mission_state == m2.MISSION_STATE_COMPLETE, 20.0, "mission complete", i_m)

            # Return: climbs to RTL_RETURN_ALT, comes home, lands, disarms by itself.
            i_rtl = len(v.msgs)
            assert v.command(m2.MAV_CMD_NAV_RETURN_TO_LAUNCH) == m2.MAV_RESULT_ACCEPTED
            v.wait(v.mode_is("AUTO.RTL"), 20.0, "Return mode", i_rtl)
            i_land, landed = v.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE"
                                    and m.landed_state == m2.MAV_LANDED_STATE_ON_GROUND, 180.0,
                                    "ON_GROUND after Return", i_rtl)
            states = {m.landed_state for m in v.of("EXTENDED_SYS_STATE", i_rtl)}
            assert m2.MAV_LANDED_STATE_LANDING in states
            v.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED,
                   30.0, "auto-disarm after the landing", i_land)
            rtl_alts = [m.relative_alt * 1e-3 for m in v.of("GLOBAL_POSITION_INT", i_rtl)]
            assert max(rtl_alts) == pytest.approx(RTL_ALT_M, abs=EST_TOL_M)
            _, last = v.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 10.0, "position", i_land)
            home_err_m = float(np.hypot(*position_ned(frame, last)[:2]))
            assert home_err_m < 1.5  # landed at home (estimate)
            assert v.last("BATTERY_STATUS") is None  # never: no battery model here
            assert not v.foreign, {m.get_type() for m in v.foreign}  # nobody else on this private link
            t_end_s = last.time_boot_ms * 1e-3

            stop(sim, run_out)  # its log, written whole
            stop(ap, ap_out)  # its report
    finally:
        gs.close()

    # The log (the simulator's truth) agrees with what the autopilot reported, at the same instants.
    data = np.load(log)
    assert data["t_s"][-1] >= t_end_s
    hold_true_alt_m = float(-truth_at(data, t_hold_s)[2])
    assert abs(hold_true_alt_m - hold_est_alt_m) <= EST_TOL_M
    assert abs(hold_true_alt_m - TAKEOFF_ALT_M) <= ALT_TOL_M
    true_d = []
    for seq, t_s, _ in reached:
        n, e = WAYPOINTS_NE_M[seq]
        true_d.append(float(np.linalg.norm(truth_at(data, t_s) - np.array([n, e, -TAKEOFF_ALT_M]))))
        assert true_d[-1] <= ACCEPT_M + 1.0, f"waypoint {seq}: truth {true_d[-1]:.2f} m from it when reached"
    p_end = data["p_ned_m"][-1]
    assert p_end[2] == 0.0 and np.hypot(p_end[0], p_end[1]) < 1.5  # on the ground, at home
    assert data["armed"].max() == 1 and data["armed"][-1] == 0
    # The autopilot's report: the reaches it logged, and every event it announced kept for it.
    rep = json.loads(report.read_text())
    assert [r[0] for r in rep["reached"]] == [0, 1] and rep["system_id"] == SYSID
    kept = [e[2] for e in rep["events"]]
    for needle in ("Takeoff detected", "Landing detected"):
        assert any(needle in t for t in kept), kept
    print(f"\nhold {hold_est_alt_m:.2f} m reported, {hold_true_alt_m:.2f} m true (target {TAKEOFF_ALT_M}); "
          + ", ".join(f"wp{s} reached at {t:.2f} s, {d:.2f} m reported, {td:.2f} m true"
                      for (s, t, d), td in zip(reached, true_d, strict=True))
          + f"; RTL max {max(rtl_alts):.2f} m (RTL_RETURN_ALT {RTL_ALT_M}); landed {home_err_m:.2f} m "
          f"reported, {np.hypot(p_end[0], p_end[1]):.2f} m true from home")


# ---------------------------------------------------------------------------------------------------
# MAVSDK: the client MAVSDK users fly PX4 with, on the external autopilot's link.

MAVSDK_SPEED = "4"  # the simulator's pace: MAVSDK's timeouts are wall-clock (0.5 s per command, 3 s
# without a HEARTBEAT), and the autopilot's link answers within one tick whatever the pace
MAVSDK_TAKEOFF_M = 5.0


def test_mavsdk_arms_takes_off_and_lands_the_external_autopilot(tmp_path):
    pytest.importorskip("mavsdk", reason="MAVSDK-Python 4.x (pip install mavsdk) not installed")
    from test_mavsdk import NativeClient

    hil = free_tcp_port()
    hil_base = hil - INSTANCE
    # The client's port: held by a probe until the autopilot's first datagram shows its link is up (so
    # MAVSDK discovers it within its own 15 s), then handed to MAVSDK.
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    run_out, ap_out = tmp_path / "run.out", tmp_path / "autopilot.out"
    log, report = tmp_path / "run.npz", tmp_path / "report.json"
    try:
        with started(simulator(hil_base, MAVSDK_SPEED, log), run_out) as sim, \
                started(autopilot(hil_base, port, report), ap_out) as ap:
            procs = [(sim, run_out), (ap, ap_out)]

            def alive(what: str) -> None:
                for p, out in procs:
                    assert p.poll() is None, f"{what}: pid {p.pid} exited with {p.returncode}: {tail(out)}"

            end = time.monotonic() + 120.0
            while not select.select([probe], [], [], 0.1)[0]:
                alive("the autopilot's first datagram")
                assert time.monotonic() < end, f"no datagram from the autopilot in 120 s: {tail(ap_out)}"
            probe.close()
            c = NativeClient(port)
            try:
                def wait(pred, wall_s: float, what: str):
                    t_end = time.monotonic() + wall_s
                    while not (got := pred()):
                        alive(what)
                        assert time.monotonic() < t_end, (
                            f"MAVSDK: {what}: not within {wall_s} s wall (mode {c.flight_mode()}, "
                            f"texts {c.texts[-4:]})")
                        time.sleep(0.02)
                    return got

                # AUTOPILOT_VERSION as MAVSDK decodes it, then every health field it gates on.
                assert wait(lambda: c.version() if c.version()[0] else None, 20.0, "version") == (1, 15, 0)

                def healthy():
                    h = c.health()
                    return all((h.is_gyrometer_calibration_ok, h.is_accelerometer_calibration_ok,
                                h.is_magnetometer_calibration_ok, h.is_local_position_ok,
                                h.is_global_position_ok, h.is_home_position_ok, h.is_armable))

                wait(healthy, 60.0, "health all OK and armable")
                c.set_takeoff_altitude(MAVSDK_TAKEOFF_M)  # PARAM_SET MIS_TAKEOFF_ALT, as on PX4
                assert c.get_takeoff_altitude() == pytest.approx(MAVSDK_TAKEOFF_M)
                lat0, lon0, _, _ = c.position()

                c.arm()
                wait(c.armed, 10.0, "armed")
                c.takeoff()
                wait(lambda: c.flight_mode() == "HOLD" and c.landed_state() == "IN_AIR", 60.0,
                     "HOLD in the air after the takeoff")
                time.sleep(1.0)  # 4 s simulated of Hold
                rel_held = c.position()[3]
                assert rel_held == pytest.approx(MAVSDK_TAKEOFF_M, abs=ALT_TOL_M)

                c.land()
                wait(lambda: c.flight_mode() == "LAND", 10.0, "LAND mode")
                wait(lambda: c.landed_state() == "ON_GROUND", 60.0, "ON_GROUND")
                wait(lambda: not c.armed(), 30.0, "auto-disarm after the landing")
                lat, lon, _, _ = c.position()
                frame = LocalFrame(Home(lat0, lon0, 0.0))
                drift_m = float(np.hypot(*frame.to_ned(lat, lon, 0.0)[:2]))
                assert drift_m < EST_TOL_M  # landed below the takeoff point
                for needle in ("Takeoff", "Landing detected"):
                    assert any(needle in t for t in c.texts), (needle, c.texts)
            finally:
                c.close()
            stop(sim, run_out)
            stop(ap, ap_out)
    finally:
        probe.close()
    data = np.load(log)
    true_max_m = float(-data["p_ned_m"][:, 2].min())
    assert true_max_m == pytest.approx(MAVSDK_TAKEOFF_M, abs=ALT_TOL_M)  # the truth: no overshoot either
    assert data["p_ned_m"][-1, 2] == 0.0 and data["armed"].max() == 1 and data["armed"][-1] == 0
    print(f"\nMAVSDK: held {rel_held:.2f} m reported (target {MAVSDK_TAKEOFF_M}), {true_max_m:.2f} m true "
          f"at most; landed {drift_m:.2f} m from the takeoff point")


# ---------------------------------------------------------------------------------------------------
# --mission (loaded at start, what --fly flies) and --params-file, as `mavsitl run` has them.

FLY_ALT_M = 5.0


def test_fly_flies_the_mission_loaded_at_start_with_the_params_file(tmp_path):
    """The mission file is the vehicle's mission from the start (a ground station downloads it) and
    --fly flies exactly it; the parameter file applies at start and records a ground station's
    PARAM_SET. Runs until the autopilot ends by itself after the landing, as --fly always did."""
    from mavsitl.mission import MissionItem, save_wpl

    frame = LocalFrame(Home())
    wps = [frame.to_geodetic(n, e, -FLY_ALT_M)[:2] for n, e in WAYPOINTS_NE_M]
    items = [MissionItem.waypoint(i, la, lo, FLY_ALT_M, acceptance_radius_m=ACCEPT_M)
             for i, (la, lo) in enumerate(wps)]
    items.append(MissionItem.return_to_launch(len(items)))
    plan = tmp_path / "square.waypoints"
    save_wpl(items, plan, home=Home())
    params = tmp_path / "vehicle.params"
    # RTL_RETURN_ALT from the file: the Return at the end of the mission climbs to it, which the log shows.
    params.write_text("# Vehicle-Id Component-Id Name Value Type\n"
                      f"{SYSID}\t1\tRTL_RETURN_ALT\t{RTL_ALT_M}\t9\n")
    hil = free_tcp_port()
    hil_base = hil - INSTANCE
    gs = GroundStation()
    run_out, ap_out = tmp_path / "run.out", tmp_path / "autopilot.out"
    log, report = tmp_path / "run.npz", tmp_path / "report.json"
    cmd = [*autopilot(hil_base, gs.port, report), "--fly", "--takeoff-alt", str(FLY_ALT_M), "--hold", "1",
           "--mission", str(plan), "--params-file", str(params)]
    try:
        with started(simulator(hil_base, "max", log), run_out) as sim, started(cmd, ap_out) as ap:
            v = Vehicle(gs, [(sim, run_out), (ap, ap_out)])
            v.wait(lambda m: m.get_type() == "HEARTBEAT", 120.0, "the first HEARTBEAT")
            # The file's mission is the vehicle's before anything flies.
            i0 = len(v.msgs)
            gs.send(gs.mav.mission_request_list_encode(SYSID, 1, m2.MAV_MISSION_TYPE_MISSION))
            _, count = v.wait(lambda m: m.get_type() == "MISSION_COUNT", 10.0, "MISSION_COUNT", i0)
            assert count.count == len(items)
            for it in items:
                gs.send(gs.mav.mission_request_int_encode(SYSID, 1, it.seq, m2.MAV_MISSION_TYPE_MISSION))
                _, got = v.wait(lambda m, s=it.seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s, 10.0,
                                f"MISSION_ITEM_INT {it.seq}", i0)
                assert (got.command, got.x, got.y, got.z) == (it.command, it.x, it.y, it.z)
            gs.send(gs.mav.mission_ack_encode(SYSID, 1, m2.MAV_MISSION_ACCEPTED, m2.MAV_MISSION_TYPE_MISSION))
            # The file's parameter is the vehicle's; a PARAM_SET is written back to the file.
            i0 = len(v.msgs)
            gs.send(gs.mav.param_request_read_encode(SYSID, 1, b"RTL_RETURN_ALT", -1))
            _, pv = v.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "RTL_RETURN_ALT", 10.0,
                           "PARAM_VALUE RTL_RETURN_ALT", i0)
            assert pv.param_value == RTL_ALT_M
            assert v.set_param("MPC_XY_VEL_MAX", 11.0) == 11.0
            # --fly flies it: each waypoint announced once, in order (the RTL item ends in the landing,
            # which is not a "reached"), then the landing and the disarm end the process by itself.
            i_m = len(v.msgs)
            for seq in range(len(wps)):
                v.wait(lambda m, s=seq: m.get_type() == "MISSION_ITEM_REACHED" and m.seq == s, 180.0,
                       f"MISSION_ITEM_REACHED {seq}", i_m)
            v.procs = [(sim, run_out)]
            assert ap.wait(180.0) == 0, tail(ap_out)
            reached = [m.seq for m in v.of("MISSION_ITEM_REACHED", i_m)]
            stop(sim, run_out)
    finally:
        gs.close()
    assert reached == [0, 1]
    rep = json.loads(report.read_text())
    assert rep["script_state"] == "done" and [r[0] for r in rep["reached"]] == [0, 1]
    assert "MPC_XY_VEL_MAX\t11.0\t9" in params.read_text() and "RTL_RETURN_ALT\t8.0\t9" in params.read_text()
    data = np.load(log)
    p = data["p_ned_m"]
    for (n, e), (_, t_us, _) in zip(WAYPOINTS_NE_M, rep["reached"], strict=False):
        d = float(np.linalg.norm(truth_at(data, t_us * 1e-6) - np.array([n, e, -FLY_ALT_M])))
        assert d <= ACCEPT_M + 1.0, f"waypoint at {(n, e)}: truth {d:.2f} m from it when reached"
    assert float(-p[:, 2].min()) == pytest.approx(RTL_ALT_M, abs=EST_TOL_M)  # the file's RTL_RETURN_ALT
    assert p[-1, 2] == 0.0 and np.hypot(p[-1, 0], p[-1, 1]) < 1.5 and data["armed"][-1] == 0


# ---------------------------------------------------------------------------------------------------
# Start-up errors: one line, exit code 2, before any simulator is needed.


@pytest.mark.parametrize("case", ["busy_port", "no_mission_file", "bad_instance", "bad_gcs_udp"])
def test_start_up_errors_name_the_option_and_exit_2(case, tmp_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))  # held for the whole test: the autopilot's local port is taken
    try:
        port = busy.getsockname()[1]
        extra, expected = {
            "busy_port": (["--gcs-udp", f"127.0.0.1:14550:{port}"],
                          f"ground-station link: GCS link 'gcs': local UDP port 127.0.0.1:{port} is in use"),
            "no_mission_file": (["--mission", str(tmp_path / "none.plan")], "none.plan: file not found"),
            "bad_instance": (["--instance", "255"], "--instance: expected an integer from 0 to 253"),
            "bad_gcs_udp": (["--gcs-udp", "127.0.0.1"], "--gcs-udp '127.0.0.1': expected HOST:PORT"),
        }[case]
        out = subprocess.run([*MAVSITL, "autopilot", "--hil", f"tcp:127.0.0.1:{free_tcp_port()}", *extra],
                             capture_output=True, text=True, timeout=120, cwd=ROOT)
    finally:
        busy.close()
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith("mavsitl autopilot: error: ") and expected in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
