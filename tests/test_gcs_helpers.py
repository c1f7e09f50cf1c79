"""Shared pieces of the GCS-link tests: a pymavlink ground station on a private port, a fake vehicle.

No tests here. The ground station is a plain UDP socket with pymavlink's MAVLink 2 dialect object
(system 255, component 190, as QGroundControl), bound to port 0 so nothing else on the machine can
interfere; the vehicle's link is configured to send to it.
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
from pymavlink.dialects.v20 import common as m2

from mavsitl.autopilot.params import AutopilotParams, ParameterStore
from mavsitl.link.gcs import Endpoint, GcsLink, GcsOptions, Snapshot, px4_custom_mode


class GroundStation:
    """A MAVLink ground station: send, and collect what the vehicle sends back."""

    def __init__(self, sysid: int = 255, compid: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = m2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.vehicle_addr: tuple[str, int] | None = None
        self.received: list = []

    def send(self, msg, addr: tuple[str, int] | None = None) -> None:
        self.sock.sendto(msg.pack(self.mav), addr or self.vehicle_addr)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.vehicle_addr)

    def drain(self) -> list:
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                break
            self.vehicle_addr = self.vehicle_addr or addr
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    out.append(m)
        self.received.extend(out)
        return out

    def close(self) -> None:
        self.sock.close()


class FakeVehicle:
    """The autopilot's command surface with scripted answers; records every call."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.params = ParameterStore(AutopilotParams())
        self.events: list[tuple[int, str]] = []
        self.mission: list = []
        self.answers: dict[str, tuple[bool, str]] = {}
        self.snap = Snapshot(
            armed=False,
            mode="AUTO.LOITER",
            custom_mode=px4_custom_mode("AUTO.LOITER"),
            landed_state=m2.MAV_LANDED_STATE_ON_GROUND,
            armable=True,
            p_ned_m=np.zeros(3),
            v_ned_m_s=np.zeros(3),
            q_nb_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
            w_frd_rad_s=np.zeros(3),
            home_ned_m=np.zeros(3),
            mission_current=0,
            mission_count=0,
            mission_state=m2.MISSION_STATE_NO_MISSION,
            mission_reached=-1,
        )

    @property
    def status(self) -> Snapshot:
        return self.snap

    def pop_events(self):
        out, self.events = self.events, []
        return out

    def _call(self, name: str, *args):
        self.calls.append((name, *args))
        return self.answers.get(name, (True, ""))

    def arm(self, force=False):
        return self._call("arm", force)

    def disarm(self, force=False):
        return self._call("disarm", force)

    def takeoff(self, alt_rel_m=None):
        return self._call("takeoff", alt_rel_m)

    def land(self):
        return self._call("land")

    def return_to_launch(self):
        return self._call("return_to_launch")

    def hold(self):
        return self._call("hold")

    def set_mode(self, name):
        return self._call("set_mode", name)

    def reposition(self, lat_deg=math.nan, lon_deg=math.nan, alt_msl_m=math.nan, yaw_rad=math.nan):
        return self._call("reposition", lat_deg, lon_deg, alt_msl_m, yaw_rad)

    def load_mission(self, items):
        self.calls.append(("load_mission", list(items)))
        ans = self.answers.get("load_mission", (True, ""))
        if ans[0]:
            self.mission = list(items)
        return ans

    def start_mission(self):
        return self._call("start_mission")

    def set_mission_current(self, seq):
        return self._call("set_mission_current", seq)

    def change_speed(self, speed_m_s, speed_type=1):
        # A horizontal change is recorded as before (speed only), the others with their type.
        if speed_type == 1:
            return self._call("change_speed", speed_m_s)
        return self._call("change_speed", speed_m_s, speed_type)

    def set_offboard_setpoint(self, sp):
        return self._call("set_offboard_setpoint", sp)


def make_link(vehicle, gs: GroundStation, **kw) -> GcsLink:
    """A vehicle link that sends to the ground station's private port from an ephemeral port."""
    opts = GcsOptions(endpoints=(Endpoint("gcs", "127.0.0.1", gs.port, "127.0.0.1", 0),), **kw)
    link = GcsLink(vehicle, opts).open()
    gs.vehicle_addr = link.local_addresses["gcs"]
    return link


def exchange(link: GcsLink, gs: GroundStation, msg=None, *, t_us: int | None = None, rounds: int = 3) -> list:
    """Send ``msg`` (if any), let the vehicle service it, and return what came back."""
    if msg is not None:
        gs.send(msg)
    out = []
    for _ in range(rounds):
        time.sleep(0.002)  # loopback delivery
        link.service(link._t_us if t_us is None else t_us)
        time.sleep(0.002)
        out.extend(gs.drain())
    return out


def of_type(msgs, name: str) -> list:
    return [m for m in msgs if m.get_type() == name]


def texts(msgs) -> list[str]:
    """The STATUSTEXTs of ``msgs`` with chunked ones (id != 0) reassembled."""
    out: list[str] = []
    parts: dict[int, list[str]] = {}
    for m in of_type(msgs, "STATUSTEXT"):
        if m.id == 0:
            out.append(m.text)
            continue
        parts.setdefault(m.id, []).append(m.text)
        if len(m.text) < 50:
            out.append("".join(parts.pop(m.id)))
    out.extend("".join(p) for p in parts.values())
    return out


def free_udp_port() -> int:
    """A UDP port nobody on 127.0.0.1 uses right now (bind 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimThread:
    """The simulator ticking in a background thread at ``speed`` × real time until :meth:`close`.

    Every hook (the GCS link's service among them) runs in that thread, so the link answers a client
    within one tick of wall time, as it does under ``mavsitl run``. An exception in the loop is kept
    and raised again by :meth:`check` / :meth:`close`, so a broken simulator fails the test loudly.
    """

    def __init__(self, sim, speed: float) -> None:
        import threading

        self.sim = sim
        self.speed = speed
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="mavsitl-sim", daemon=True)

    def _run(self) -> None:
        try:
            self.sim.run(predicate=lambda s: self._stop.is_set(), speed=self.speed)
        except BaseException as exc:  # handed to the test thread
            self.error = exc

    def start(self) -> SimThread:
        self._thread.start()
        return self

    def check(self) -> None:
        if self.error is not None:
            raise RuntimeError(f"the simulator thread died at t = {self.sim.t_s:.2f} s") from self.error
        if not self._thread.is_alive() and not self._stop.is_set():
            raise RuntimeError("the simulator thread stopped by itself")

    def wait(self, pred, sim_s: float, what: str, poll_s: float = 0.02):
        """Poll ``pred()`` until it returns a truthy value; fail after ``sim_s`` simulated seconds.

        A wall-clock bound (3× the paced duration + 10 s) catches a simulator that stopped ticking.
        """
        t_end_us = self.sim.t_us + int(sim_s * 1e6)
        wall_end = time.monotonic() + 3.0 * sim_s / self.speed + 10.0
        while True:
            self.check()
            got = pred()
            if got:
                return got
            if self.sim.t_us > t_end_us or time.monotonic() > wall_end:
                raise AssertionError(f"{what}: not within {sim_s} s simulated (t = {self.sim.t_s:.1f} s)")
            time.sleep(poll_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10.0)
        if self._thread.is_alive():
            raise RuntimeError("the simulator thread did not stop within 10 s")
        self.check()


def test_one_px4_mode_table_for_the_autopilot_and_the_link():
    """The link's PX4 custom modes are the autopilot's: every FlightMode encodes and decodes through the
    one table (PX4's main/sub modes of the custom-mode union)."""
    from mavsitl.autopilot.modes import FlightMode, px4_custom_mode, px4_mode_name

    for m in FlightMode:
        assert px4_custom_mode(m.px4_name) == m.custom_mode
        assert px4_mode_name(m.custom_mode) == m.px4_name
