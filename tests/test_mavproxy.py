"""MAVProxy (headless, commands on stdin) sees the real simulator: the vehicle, its PX4 mode names, its
parameters (list, read, set), its mission (``wp list`` burst download, ``wp clear``), arming and a mode
change, all decoded by MAVProxy from what the GCS link sends and checked against the simulator.

MAVProxy runs as a child process on a private port (``--master=udpin:127.0.0.1:PORT``, the vehicle's
"gcs" endpoint sends there), with ``--no-state`` (no logs written) and its default modules less
``ftp``: the vehicle does not implement MAVLink-FTP, and MAVProxy would spend 10 s on an FTP
parameter download before falling back to PARAM_REQUEST_LIST, which is the path tested here. The
process is killed by its PID in every case. Skipped, with the reason, only when MAVProxy is absent.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from test_gcs_helpers import SimThread, free_udp_port

from mavsitl.cli.run import demo_mission_items
from mavsitl.engine.simulator import Simulator
from mavsitl.link import gcs

SPEED = 5.0
MODULES = "log,signing,wp,rally,fence,param,relay,tuneopt,arm,mode,calibration,rc,auxopt,misc,cmdlong,battery"


def mavproxy_executable() -> str:
    here = Path(sys.executable).parent / "mavproxy.py"
    exe = str(here) if here.exists() else shutil.which("mavproxy.py")
    if exe is None:
        pytest.skip("MAVProxy is not installed (no mavproxy.py beside the interpreter or on PATH)")
    return exe


class MavProxy:
    """A MAVProxy child: write commands to its stdin, wait for regexes in its output."""

    def __init__(self, exe: str, port: int, cwd: Path) -> None:
        self.proc = subprocess.Popen(
            [exe, f"--master=udpin:127.0.0.1:{port}", "--no-state", f"--default-modules={MODULES}"],
            cwd=cwd,  # whatever it writes (way.txt, mav.parm) lands in the test's directory
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        )
        self.lines: list[str] = []
        self._cursor = 0
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            # The prompt ("LOITER> ") is printed without a newline, in front of the next line.
            self.lines.append(re.sub(r"^(?:[A-Z_.]+> )+", "", line.rstrip("\n")))

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout_s: float = 10.0, loop: SimThread | None = None) -> re.Match:
        """The first line from the cursor on that matches; the cursor moves past it."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout_s
        while True:
            while self._cursor < len(self.lines):
                line = self.lines[self._cursor]
                self._cursor += 1
                m = rx.search(line)
                if m:
                    return m
            if loop is not None:
                loop.check()
            if time.monotonic() > end or self.proc.poll() is not None:
                raise AssertionError(
                    f"MAVProxy: no line matching {pattern!r} within {timeout_s} s; last lines "
                    f"{self.lines[-8:]} (exit code {self.proc.poll()})"
                )
            time.sleep(0.02)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10.0)
        self._reader.join(5.0)


@pytest.fixture
def setup(tmp_path):
    exe = mavproxy_executable()
    port = free_udp_port()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    link = gcs.attach(
        sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("gcs", "127.0.0.1", port, "127.0.0.1", 0),))
    )
    # A mission on board to download (as `mavsitl run --mission FILE` loads one).
    items = demo_mission_items(sim.home)
    assert sim.autopilot.load_mission(items).accepted
    link.missions.set_items([gcs.mission_item_to_wire(it) for it in items])
    loop = SimThread(sim, SPEED).start()
    mp = None
    try:
        mp = MavProxy(exe, port, tmp_path)
        yield sim, link, loop, mp
    finally:
        try:
            if mp is not None:
                mp.close()
        finally:
            try:
                loop.close()
            finally:
                link.close()
                sim.close()


def test_mavproxy_sees_vehicle_modes_and_parameters(setup):
    sim, link, loop, mp = setup
    ap = sim.autopilot
    mp.expect(r"Detected vehicle 1:1 on link 0", 15.0, loop)
    # Its PX4 mode name, decoded by pymavlink's PX4 table from our custom_mode (the vehicle starts in Hold).
    mp.expect(r"^Mode LOITER$", 5.0, loop)
    assert ap.status.mode_name == "AUTO.LOITER"

    # The whole parameter list: MAVProxy counts what arrived against param_count.
    n = int(mp.expect(r"Received (\d+) parameters", 20.0, loop).group(1))
    assert n == link.params.count
    mp.send("param show MIS_TAKEOFF_ALT")
    value = float(mp.expect(r"^MIS_TAKEOFF_ALT\s+(\S+)$", 5.0, loop).group(1))
    assert value == pytest.approx(ap.params.get("MIS_TAKEOFF_ALT"), abs=1e-6)
    mp.send("param show COM_DISARM_PRFLT")  # a float of the autopilot: the PARAM_VALUE of the list
    value = float(mp.expect(r"^COM_DISARM_PRFLT\s+(\S+)$", 5.0, loop).group(1))
    assert value == pytest.approx(ap.params.get("COM_DISARM_PRFLT"), abs=1e-6)
    mp.send("param set MPC_XY_CRUISE 7.5")
    loop.wait(lambda: ap.params.get("MPC_XY_CRUISE") == 7.5, 5.0, "MPC_XY_CRUISE set by MAVProxy")
    # The echo updates MAVProxy's own copy; its stdin and its link are served by one loop in no set
    # order, so a "param show" right after the vehicle took the value may still print the old one:
    # asked again (at most 5 times, 1 s apart) until MAVProxy has the echo.
    shown = []
    for _ in range(5):
        mp.send("param show MPC_XY_CRUISE")
        shown.append(float(mp.expect(r"^MPC_XY_CRUISE\s+(\S+)$", 5.0, loop).group(1)))
        if shown[-1] == 7.5:
            break
        time.sleep(1.0)  # the simulator runs on in its own thread meanwhile
    assert shown[-1] == 7.5, shown

    # The mode list MAVProxy offers for a PX4 vehicle; every mode of ours that MAVProxy names maps, by
    # pymavlink's table, to the custom_mode the vehicle uses for it.
    mp.send("mode")
    names = mp.expect(r"Available modes:\s+(.*)$", 5.0, loop)
    offered = {s.strip() for s in names.group(1).split(",")}
    for mp_name, ours in {
        "LOITER": "AUTO.LOITER",
        "MISSION": "AUTO.MISSION",
        "RTL": "AUTO.RTL",
        "LAND": "AUTO.LAND",
        "TAKEOFF": "AUTO.TAKEOFF",
        "OFFBOARD": "OFFBOARD",
        "POSCTL": "POSCTL",
        "ALTCTL": "ALTCTL",
        "MANUAL": "MANUAL",
    }.items():
        assert mp_name in offered
        _, main, sub = mavutil.px4_map[mp_name]
        assert gcs.px4_mode_name((sub << 24) | (main << 16)) == ours

    # The mission: `wp list` asks for every item at once (MISSION_REQUEST_INT 0..N-1 back to back).
    n_items = len(link.missions.items)
    mp.send("wp list")
    mp.expect(rf"Requesting {n_items} waypoints", 5.0, loop)
    rows = []
    for _ in range(n_items):
        m = mp.expect(r"^(\d+) (\d+) (-?[\d.]+) (-?[\d.]+) (-?[\d.]+) p1=", 5.0, loop)
        rows.append(
            (int(m.group(1)), int(m.group(2)), float(m.group(3)), float(m.group(4)), float(m.group(5)))
        )
    for row, it in zip(rows, link.missions.items, strict=True):
        assert row[:2] == (it.command, it.frame)
        if it.command == 16:  # waypoints: lat/lon to the wire's 1e-7 deg, relative altitude
            assert row[2:4] == pytest.approx((it.x * 1e-7, it.y * 1e-7), abs=1e-7)
            assert row[4] == pytest.approx(it.z, abs=1e-6)
    mp.send("wp clear")
    mp.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 5.0, loop)
    loop.wait(lambda: len(ap.mission) == 0, 2.0, "mission cleared by MAVProxy")

    # Arm (MAVProxy's COMMAND_LONG with zeros, not NaN), seen back in the HEARTBEAT.
    loop.wait(lambda: ap.status.prearm_ok, 40.0, "pre-arm checks")
    mp.send("arm throttle")
    mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 5.0, loop)
    mp.expect(r"^ARMED$", 5.0, loop)
    assert ap.armed
    # A mode change as MAVProxy users must send it to a PX4 vehicle (its `mode RTL` has a known bug).
    mp.send("long DO_SET_MODE 129 4 5")
    mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", 5.0, loop)
    mp.expect(r"^Mode RTL$", 5.0, loop)
    assert ap.status.mode_name == "AUTO.RTL"
    mp.send("disarm")
    mp.expect(r"^DISARMED$", 5.0, loop)
    assert not ap.armed
    # The autopilot's own texts reach MAVProxy as STATUSTEXT ("AP: ...").
    texts = [line for line in mp.lines if line.startswith("AP: ")]
    assert "AP: Armed by external command" in texts and "AP: Mode AUTO.RTL" in texts
