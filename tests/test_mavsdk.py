"""MAVSDK flies the real simulator: libmavsdk in-process (``mavsdk`` 4.x) and ``mavsdk_server`` over gRPC.

Both clients run the same flight against the built-in autopilot through the GCS link's "api" endpoint
on private ports: connect, health all OK, parameters (takeoff and return altitude), arm, takeoff, goto,
mission upload / download / run / finished, Return, then land + disarm by command (in-process client)
or Return's own landing and auto-disarm (gRPC client). Everything the client reports is checked against
the simulator's truth, with the tolerance of the estimator (1 m) or of the controller (named per check).

The simulator ticks in a background thread at :data:`SPEED` × real time: MAVSDK's timeouts are wall
time (0.5 s per command, 3 s heartbeat), and the link answers within one tick, so speed only shortens
the flight. Each client is skipped, with the reason, only when its package is not installed.
"""

from __future__ import annotations

import asyncio
import math
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from test_gcs_helpers import SimThread, free_udp_port

from mavsitl.engine.simulator import Simulator
from mavsitl.frames import euler_from_quat
from mavsitl.geodesy import LocalFrame
from mavsitl.link import gcs

SPEED = 5.0  # simulated s per wall s; 20 Hz offboard streams stay ≥ 2 Hz simulated up to 10
TAKEOFF_ALT_M = 8.0
RTL_ALT_M = 15.0
GOTO_NE_M = (15.0, 10.0)
GOTO_YAW_DEG = 90.0
# A triangle from the goto point (relative altitudes), ending away from home so Return has to fly.
MISSION_NED = ((15.0, -10.0, 12.0), (-5.0, -10.0, 10.0), (-8.0, 6.0, TAKEOFF_ALT_M))
EST_TOL_M = 1.0  # the estimator's position accuracy here (GPS + baro)


class Vehicle:
    """The simulator + its GCS link on private ports, ticking in a thread."""

    def __init__(self) -> None:
        self.client_port = free_udp_port()
        self.sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
        ep = gcs.Endpoint("api", "127.0.0.1", self.client_port, "127.0.0.1", 0)
        self.link = gcs.attach(self.sim, gcs.GcsOptions(endpoints=(ep,)))
        self.frame = LocalFrame(self.sim.home)
        self.track: list[tuple[float, np.ndarray, bool]] = []
        self.sim.on_step.append(self._record)
        self.loop = SimThread(self.sim, SPEED)

    def _record(self, sim) -> None:
        if sim.ticks % 25 == 0:  # 10 Hz of truth, appended from the simulator thread
            self.track.append((sim.t_s, sim.vehicle.p_ned_m.copy(), sim.autopilot.armed))

    def p_ned(self) -> np.ndarray:
        return self.sim.vehicle.p_ned_m.copy()

    def close(self) -> None:
        try:
            self.loop.close()
        finally:
            self.link.close()
            self.sim.close()


@pytest.fixture
def vehicle():
    v = Vehicle()
    try:
        yield v
    finally:
        v.close()


# ---------------------------------------------------------------------------------------------------
# The two clients behind one small interface (values in SI / degrees as MAVSDK gives them).


class NativeClient:
    """``mavsdk`` 4.x: libmavsdk loaded in-process through ctypes; blocking calls release the GIL."""

    name = "mavsdk (libmavsdk in-process)"

    def __init__(self, port: int) -> None:
        mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python 4.x (pip install mavsdk) not installed")
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.info import Info
        from mavsdk.plugins.mission import Mission
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry

        self._m = mavsdk
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        self.mavsdk = mavsdk.Mavsdk(cfg)
        self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = self.mavsdk.first_autopilot(15.0)
        assert system is not None, "no autopilot discovered within 15 s"
        self.system = system
        self.action, self.info, self.mission = Action(system), Info(system), Mission(system)
        self.param, self.telemetry = Param(system), Telemetry(system)
        self.texts: list[str] = []
        self._text_handle = self.telemetry.subscribe_status_text(lambda st, *_: self.texts.append(st.text))

    def connected(self) -> bool:
        return self.system.is_connected()

    def version(self):
        v = self.info.get_version()
        return v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch

    def health(self):
        return self.telemetry.health()

    def set_takeoff_altitude(self, h):
        self.action.set_takeoff_altitude(h)

    def get_takeoff_altitude(self):
        return self.action.get_takeoff_altitude()

    def set_rtl_altitude(self, h):
        self.action.set_return_to_launch_altitude(h)

    def set_param_float(self, name, v):
        self.param.set_param_float(name, v)

    def arm(self):
        self.action.arm()

    def disarm(self):
        self.action.disarm()

    def takeoff(self):
        self.action.takeoff()

    def land(self):
        self.action.land()

    def rtl(self):
        self.action.return_to_launch()

    def goto(self, lat, lon, alt_amsl, yaw_deg):
        self.action.goto_location(lat, lon, alt_amsl, yaw_deg)

    def armed(self) -> bool:
        return self.telemetry.armed()

    def flight_mode(self) -> str:
        return self.telemetry.flight_mode().name

    def landed_state(self) -> str:
        return self.telemetry.landed_state().name

    def position(self):
        p = self.telemetry.position()
        return p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, p.relative_altitude_m

    def upload(self, wps):
        from mavsdk.plugins.mission import MissionItem, MissionPlan

        items = [
            MissionItem(latitude_deg=la, longitude_deg=lo, relative_altitude_m=h, acceptance_radius_m=1.0)
            for la, lo, h in wps
        ]
        self.mission.upload_mission(MissionPlan(items))

    def download(self):
        plan = self.mission.download_mission()
        return [(i.latitude_deg, i.longitude_deg, i.relative_altitude_m) for i in plan.mission_items]

    def start_mission(self):
        self.mission.start_mission()

    def mission_finished(self) -> bool:
        return self.mission.is_mission_finished()

    def mission_progress(self):
        p = self.mission.mission_progress()
        return p.current, p.total

    def idle(self, s: float) -> None:
        time.sleep(s)

    def close(self) -> None:
        self.telemetry.unsubscribe_status_text(self._text_handle)
        self.mavsdk.destroy()


class GrpcClient:
    """``mavsdk-grpc``: the gRPC API against a ``mavsdk_server`` process that this client starts and kills."""

    name = "mavsdk-grpc (mavsdk_server)"

    def __init__(self, port: int, log_path: Path) -> None:
        mg = pytest.importorskip(
            "mavsdk_grpc", reason="mavsdk-grpc (pip install mavsdk-grpc, ships mavsdk_server) not installed"
        )
        binary = Path(mg.__file__).parent / "bin" / "mavsdk_server"
        if not binary.exists():
            pytest.skip(f"mavsdk-grpc has no mavsdk_server binary for this platform ({binary})")
        self.loop = asyncio.new_event_loop()
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in close()
        # Started here, not by System.connect(), so the test owns the PID and kills exactly it. `-p 0`:
        # the server picks a free gRPC port and logs it once it has discovered the vehicle.
        self.proc = subprocess.Popen(
            [str(binary), "-p", "0", f"udpin://127.0.0.1:{port}"],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
        self.latest: dict[str, object] = {}
        self.texts: list[str] = []
        self._tasks: list[asyncio.Task] = []
        try:
            grpc_port = self._grpc_port(log_path, 20.0)
            self.drone = mg.System(mavsdk_server_address="127.0.0.1", port=grpc_port)
            self.run(self.drone.connect(), 20.0)
            self.run(self._first_connected(), 20.0)
            for name, stream in (
                ("armed", self.drone.telemetry.armed),
                ("flight_mode", self.drone.telemetry.flight_mode),
                ("landed_state", self.drone.telemetry.landed_state),
                ("position", self.drone.telemetry.position),
                ("health", self.drone.telemetry.health),
                ("progress", self.drone.mission.mission_progress),
            ):
                self._tasks.append(self.loop.create_task(self._follow(name, stream)))
            self._tasks.append(self.loop.create_task(self._follow_texts()))
        except BaseException:
            self.close()
            raise

    def _grpc_port(self, log_path: Path, timeout_s: float) -> int:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = re.search(rb"Server set to listen on [0-9.]+:(\d+)", log_path.read_bytes())
            if m:
                return int(m.group(1))
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(
            f"mavsdk_server: no gRPC port within {timeout_s} s (exit code {self.proc.poll()}); "
            f"log: {log_path.read_bytes()[-600:]!r}"
        )

    def run(self, coro, timeout_s: float = 10.0):
        return self.loop.run_until_complete(asyncio.wait_for(coro, timeout_s))

    async def _first_connected(self):
        async for st in self.drone.core.connection_state():
            if st.is_connected:
                return

    async def _follow(self, name, stream):
        async for v in stream():
            self.latest[name] = v

    async def _follow_texts(self):
        async for st in self.drone.telemetry.status_text():
            self.texts.append(st.text)

    def _get(self, name):
        if name not in self.latest:
            self.idle(0.05)
        return self.latest.get(name)

    def idle(self, s: float) -> None:
        self.run(asyncio.sleep(s), s + 5.0)

    def connected(self) -> bool:
        return True  # _first_connected returned

    def version(self):
        v = self.run(self.drone.info.get_version())
        return v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch

    def health(self):
        return self._get("health")

    def set_takeoff_altitude(self, h):
        self.run(self.drone.action.set_takeoff_altitude(h))

    def get_takeoff_altitude(self):
        return self.run(self.drone.action.get_takeoff_altitude())

    def set_rtl_altitude(self, h):
        self.run(self.drone.action.set_return_to_launch_altitude(h))

    def set_param_float(self, name, v):
        self.run(self.drone.param.set_param_float(name, v))

    def arm(self):
        self.run(self.drone.action.arm())

    def disarm(self):
        self.run(self.drone.action.disarm())

    def takeoff(self):
        self.run(self.drone.action.takeoff())

    def land(self):
        self.run(self.drone.action.land())

    def rtl(self):
        self.run(self.drone.action.return_to_launch())

    def goto(self, lat, lon, alt_amsl, yaw_deg):
        self.run(self.drone.action.goto_location(lat, lon, alt_amsl, yaw_deg))

    def armed(self):
        return self._get("armed")

    def flight_mode(self):
        m = self._get("flight_mode")
        return None if m is None else m.name

    def landed_state(self):
        m = self._get("landed_state")
        return None if m is None else m.name

    def position(self):
        p = self._get("position")
        assert p is not None, "no position telemetry"
        return p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, p.relative_altitude_m

    def upload(self, wps):
        from mavsdk_grpc.mission import MissionItem, MissionPlan

        nan = math.nan
        items = [
            MissionItem(
                la, lo, h, nan, False, nan, nan,
                MissionItem.CameraAction.NONE, nan, nan, 1.0, nan, nan, MissionItem.VehicleAction.NONE,
            )
            for la, lo, h in wps
        ]  # fmt: skip
        self.run(self.drone.mission.upload_mission(MissionPlan(items)), 15.0)

    def download(self):
        plan = self.run(self.drone.mission.download_mission(), 15.0)
        return [(i.latitude_deg, i.longitude_deg, i.relative_altitude_m) for i in plan.mission_items]

    def start_mission(self):
        self.run(self.drone.mission.start_mission())

    def mission_finished(self):
        return self.run(self.drone.mission.is_mission_finished())

    def mission_progress(self):
        p = self._get("progress")
        return (p.current, p.total) if p is not None else (None, None)

    def close(self) -> None:
        try:
            for t in self._tasks:
                t.cancel()
            if self._tasks:
                self.loop.run_until_complete(asyncio.gather(*self._tasks, return_exceptions=True))
        finally:
            try:
                self.proc.kill()
                self.proc.wait(10.0)
            finally:
                self._log.close()
                self.loop.close()


# ---------------------------------------------------------------------------------------------------
# The flight.


def _wait(v: Vehicle, client, pred, sim_s: float, what: str):
    """Poll ``pred()`` while the client's event loop (if any) keeps running."""
    t_end = v.sim.t_us + int(sim_s * 1e6)
    wall_end = time.monotonic() + 3.0 * sim_s / SPEED + 15.0
    while True:
        v.loop.check()
        got = pred()
        if got:
            return got
        if v.sim.t_us > t_end or time.monotonic() > wall_end:
            raise AssertionError(
                f"{client.name}: {what}: not within {sim_s} s simulated (t = {v.sim.t_s:.1f} s, "
                f"mode {client.flight_mode()}, texts {client.texts[-4:]})"
            )
        client.idle(0.02)


def _ne_of(v: Vehicle, lat: float, lon: float) -> np.ndarray:
    n, e, _ = v.frame.to_ned(lat, lon, v.sim.home.alt_msl_m)
    return np.array([n, e])


def fly(v: Vehicle, c, *, land_by_command: bool) -> None:
    sim, ap = v.sim, v.sim.autopilot
    home = sim.home
    assert c.connected()
    # AUTOPILOT_VERSION as MAVSDK decodes it: PX4 v1.15.0.
    assert _wait(v, c, lambda: c.version() if c.version()[0] else None, 5.0, "version") == (1, 15, 0)

    # Health: every field MAVSDK gates on, and the pre-arm bit.
    def healthy():
        h = c.health()
        return h is not None and all(
            (
                h.is_gyrometer_calibration_ok,
                h.is_accelerometer_calibration_ok,
                h.is_magnetometer_calibration_ok,
                h.is_local_position_ok,
                h.is_global_position_ok,
                h.is_home_position_ok,
                h.is_armable,
            )
        )

    _wait(v, c, healthy, 40.0, "health all OK and armable")
    assert ap.status.prearm_ok

    # Parameters through MAVSDK's own calls (PARAM_SET + PARAM_VALUE echo on PX4).
    c.set_takeoff_altitude(TAKEOFF_ALT_M)
    assert c.get_takeoff_altitude() == pytest.approx(TAKEOFF_ALT_M)
    c.set_rtl_altitude(RTL_ALT_M)
    assert ap.params.get("MIS_TAKEOFF_ALT") == TAKEOFF_ALT_M
    assert ap.params.get("RTL_RETURN_ALT") == RTL_ALT_M
    if land_by_command:
        c.set_param_float("COM_DISARM_LAND", -1.0)  # no auto-disarm: the client disarms
        assert ap.params.get("COM_DISARM_LAND") == -1.0

    # Arm, take off: Takeoff, then Hold at MIS_TAKEOFF_ALT.
    c.arm()
    _wait(v, c, lambda: c.armed(), 2.0, "armed telemetry")
    assert ap.armed
    c.takeoff()
    _wait(v, c, lambda: c.flight_mode() == "TAKEOFF", 2.0, "TAKEOFF mode")
    _wait(v, c, lambda: c.flight_mode() == "HOLD", 40.0, "HOLD after takeoff")
    _wait(v, c, lambda: c.landed_state() == "IN_AIR", 2.0, "IN_AIR")
    c.idle(2.0 / SPEED)  # settle
    assert -v.p_ned()[2] == pytest.approx(TAKEOFF_ALT_M, abs=0.5)  # controller hold accuracy
    lat, lon, amsl, rel = c.position()
    assert rel == pytest.approx(-v.p_ned()[2], abs=EST_TOL_M)
    assert amsl == pytest.approx(home.alt_msl_m - v.p_ned()[2], abs=EST_TOL_M)
    assert np.linalg.norm(_ne_of(v, lat, lon) - v.p_ned()[:2]) < EST_TOL_M

    # Goto (DO_SET_MODE Hold + COMMAND_INT DO_REPOSITION, AMSL altitude, yaw in rad).
    tn, te = GOTO_NE_M
    glat, glon, _ = v.frame.to_geodetic(tn, te, 0.0)
    c.goto(glat, glon, home.alt_msl_m + TAKEOFF_ALT_M, GOTO_YAW_DEG)

    def at_goto():
        p, vel = v.p_ned(), sim.vehicle.v_ned_m_s
        return np.hypot(p[0] - tn, p[1] - te) < 0.5 and np.linalg.norm(vel) < 0.3

    _wait(v, c, at_goto, 30.0, "at the goto point")
    assert c.flight_mode() == "HOLD"
    assert -v.p_ned()[2] == pytest.approx(TAKEOFF_ALT_M, abs=0.5)
    yaw = math.degrees(float(euler_from_quat(sim.vehicle.q_nb_wxyz)[2]))
    assert (yaw - GOTO_YAW_DEG + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=5.0)

    # Mission: upload, download back identical, start, every waypoint flown through, finished.
    wps = [(*v.frame.to_geodetic(n, e, 0.0)[:2], h) for n, e, h in MISSION_NED]
    c.upload(wps)
    assert len(ap.mission) == len(wps)
    got = c.download()
    assert len(got) == len(wps)
    for (la, lo, h), (gla, glo, gh) in zip(wps, got, strict=True):
        assert (gla, glo) == pytest.approx((la, lo), abs=1e-7)  # 1e-7 deg: the wire's resolution
        assert gh == pytest.approx(h, abs=1e-4)
    t_start = sim.t_s
    c.start_mission()
    _wait(v, c, lambda: c.flight_mode() == "MISSION", 2.0, "MISSION mode")
    _wait(v, c, lambda: c.mission_finished(), 120.0, "mission finished")
    assert c.mission_progress() == (len(wps), len(wps))
    track = [(t, p) for t, p, _ in list(v.track) if t >= t_start]
    for (n, e, h), wp in zip(MISSION_NED, wps, strict=True):
        closest = min(np.linalg.norm(p - np.array([n, e, -h])) for _, p in track)
        assert closest < 1.5, f"waypoint {wp}: closest approach {closest:.2f} m"  # acceptance 1 m + hold
    _wait(v, c, lambda: c.flight_mode() == "HOLD", 5.0, "HOLD after the mission")

    # Return: climbs to RTL_RETURN_ALT, comes home.
    t_rtl = sim.t_s
    c.rtl()
    _wait(v, c, lambda: c.flight_mode() == "RETURN_TO_LAUNCH", 2.0, "RETURN_TO_LAUNCH mode")
    if land_by_command:
        _wait(v, c, lambda: np.hypot(*v.p_ned()[:2]) < 1.0, 60.0, "Return over home")
        c.land()
        _wait(v, c, lambda: c.flight_mode() == "LAND", 2.0, "LAND mode")
        _wait(v, c, lambda: c.landed_state() == "ON_GROUND", 60.0, "ON_GROUND")
        c.idle(3.0 / SPEED)
        assert ap.armed, "auto-disarm was switched off: the vehicle must still be armed"
        c.disarm()
        _wait(v, c, lambda: not c.armed(), 2.0, "disarmed telemetry")
    else:
        _wait(v, c, lambda: c.landed_state() == "ON_GROUND", 90.0, "ON_GROUND after Return")
        _wait(v, c, lambda: not c.armed(), 5.0, "auto-disarm after Return")
    assert not ap.armed and sim.vehicle.on_ground
    rtl_alts = [-p[2] for t, p, _ in list(v.track) if t >= t_rtl]
    assert max(rtl_alts) == pytest.approx(RTL_ALT_M, abs=1.0)
    assert np.hypot(*v.p_ned()[:2]) < 1.5  # landed at home (takeoff point)
    for needle in ("Takeoff", "Landing detected"):
        assert any(needle in t for t in c.texts), (needle, c.texts)


def test_mavsdk_native_flies_the_simulator(vehicle):
    vehicle.loop.start()
    c = NativeClient(vehicle.client_port)
    try:
        fly(vehicle, c, land_by_command=True)
    finally:
        c.close()


def test_mavsdk_grpc_flies_the_simulator(vehicle, tmp_path):
    vehicle.loop.start()
    c = GrpcClient(vehicle.client_port, tmp_path / "mavsdk_server.log")
    try:
        fly(vehicle, c, land_by_command=False)
    finally:
        c.close()
