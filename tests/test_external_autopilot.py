"""The PX4 path end to end with a real second process: `mavsitl autopilot --hil` as the external
autopilot of `mavsitl run --autopilot px4` (its log) and of `mavsitl mission --autopilot px4
--autopilot-cmd ...` (a scenario's actions, events and checks over its MAVLink link).

Every process is started here (the autopilot by mavsitl itself, through --autopilot-cmd) and ends
within its bounds; ports are picked free on 127.0.0.1.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MAVSITL = [sys.executable, "-m", "mavsitl.cli"]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mavsitl(*words: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([*MAVSITL, *words], capture_output=True, text=True, cwd=ROOT, timeout=timeout_s)


SCENARIO = """
name = "{name}"
airframe = "iris"
duration_s = 90
end = "disarmed"

[params]
RTL_RETURN_ALT = 5.0  # set on the autopilot with PARAM_SET before the flight (PX4's default is 60 m)
NAV_RCL_ACT = 2       # an INT32 parameter: PX4's bytewise encoding, both ways

[[mission.items]]
command = "takeoff"
alt_m = 5

[[mission.items]]
command = "waypoint"
north_m = 15
east_m = 0
alt_m = 5

[[mission.items]]
command = "rtl"

[[actions]]
do = "arm"
on = "prearm_ok"

[[actions]]
do = "start_mission"
on = "armed"
delay_s = 0.5

[[assert]]
check = "all_items_reached"

[[assert]]
check = "landed_within_m_of_home"
limit = 2.0

[[assert]]
check = "max_altitude_m"
limit = {alt_limit}
"""


def fly_scenario(tmp_path: Path, name: str,
                 alt_limit: float) -> tuple[subprocess.CompletedProcess, dict, str]:
    scn = tmp_path / f"{name}.toml"
    scn.write_text(textwrap.dedent(SCENARIO.format(name=name, alt_limit=alt_limit)))
    hil, gcs = free_port(), free_port(socket.SOCK_DGRAM)
    cmd = (f"{sys.executable} -m mavsitl.cli autopilot --hil tcp:127.0.0.1:{hil} --airframe iris "
           f"--gcs-udp 127.0.0.1:{gcs}")
    out = mavsitl("mission", str(scn), "--autopilot", "px4", "--hil", f"tcpin:127.0.0.1:{hil}",
                  "--autopilot-gcs", f"127.0.0.1:{gcs}", "--autopilot-cmd", cmd, "--autopilot-timeout", "60",
                  "--report-dir", str(tmp_path), "--junit", str(tmp_path / f"{name}.xml"),
                  "--log", str(tmp_path / f"{name}.npz"))
    report = json.loads(next(tmp_path.glob(f"{name}.seed*.report.json")).read_text())
    return out, report, (tmp_path / f"{name}.xml").read_text()


def test_a_scenario_against_an_external_autopilot_passes_and_fails_on_its_checks(tmp_path):
    ok, report, junit = fly_scenario(tmp_path, "ext_pass", alt_limit=7.0)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert report["passed"] and report["checks_passed"] == 3, report
    reached = report["mission"]["reached"]
    assert sorted(int(k) for k in reached) == [0, 1, 2], reached
    alt = next(c for c in report["checks"] if c["check"] == "max_altitude_m")["measured"]
    assert 4.5 <= alt <= 7.0, alt  # the takeoff altitude, 5 m, as the truth log has it
    log = np.load(tmp_path / "ext_pass.npz")
    assert (-log["p_ned_m"][:, 2]).max() == pytest.approx(alt, abs=1e-9)  # the check reads the same log
    assert log["armed"].any() and not log["armed"][-1]
    assert 'failures="0"' in junit
    # The same flight with a limit it cannot meet: the check fails, the run does not, exit code 1.
    bad, report, junit = fly_scenario(tmp_path, "ext_fail", alt_limit=3.0)
    assert bad.returncode == 1, bad.stdout + bad.stderr
    failed = [c["check"] for c in report["checks"] if not c["passed"]]
    assert failed == ["max_altitude_m"], report["checks"]
    assert report["run"]["outcome"] == "completed"
    assert 'failures="1"' in junit and "FAIL  max_altitude_m" in bad.stdout


def test_an_autopilot_that_never_connects_fails_the_run_within_its_timeout(tmp_path):
    scn = tmp_path / "noap.toml"
    scn.write_text(textwrap.dedent(SCENARIO.format(name="noap", alt_limit=7.0)))
    hil, gcs = free_port(), free_port(socket.SOCK_DGRAM)
    out = mavsitl("mission", str(scn), "--autopilot", "px4", "--hil", f"tcpin:127.0.0.1:{hil}",
                  "--autopilot-gcs", f"127.0.0.1:{gcs}", "--autopilot-timeout", "2",
                  "--autopilot-cmd", f"{sys.executable} -c 'import time; time.sleep(120)'", timeout_s=60)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "no autopilot within 2 s (waiting for its HIL link)" in out.stdout


def test_an_autopilot_that_exits_fails_the_run_with_its_exit_code_and_output(tmp_path):
    scn = tmp_path / "dies.toml"
    scn.write_text(textwrap.dedent(SCENARIO.format(name="dies", alt_limit=7.0)))
    out = mavsitl("mission", str(scn), "--autopilot", "px4", "--hil", f"tcpin:127.0.0.1:{free_port()}",
                  "--autopilot-gcs", f"127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
                  "--autopilot-cmd",
                  f"{sys.executable} -c 'print(\"no simulator here\"); raise SystemExit(3)'",
                  timeout_s=60)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "the autopilot exited with code 3 (no simulator here)" in out.stdout


def test_checks_that_need_the_builtin_autopilot_are_refused_for_an_external_one(tmp_path):
    scn = tmp_path / "ekf.toml"
    scn.write_text(textwrap.dedent(SCENARIO.format(name="ekf", alt_limit=7.0)) + textwrap.dedent("""
        [[assert]]
        check = "estimator_position_rms_m"
        limit = 1.0
        """))
    out = mavsitl("mission", str(scn), "--autopilot", "px4", timeout_s=60)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        f"mavsitl mission: error: {scn}: check estimator_position_rms_m needs the built-in autopilot's "
        "estimate or setpoints; an external autopilot's are not in the truth log"]


def test_mavsitl_run_px4_writes_a_complete_log(tmp_path):
    """`mavsitl run --autopilot px4 --log F` against `mavsitl autopilot --hil --fly`: every row of the
    run, the truth and the autopilot's motor commands, whole after the run ends."""
    hil = free_port()
    log = tmp_path / "px4.npz"
    run = subprocess.Popen([*MAVSITL, "run", "--autopilot", "px4", "--speed", "max", "--no-zenoh",
                            "--hil", f"tcpin:127.0.0.1:{hil}", "--duration", "40", "--log", str(log)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        mavsitl("autopilot", "--hil", f"tcp:127.0.0.1:{hil}", "--fly", "--hold", "1", "--no-gcs",
                "--max-time", "40", timeout_s=240)
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(10)
    assert run.returncode == 0, err
    assert f"log written to {log} (2000 rows)" in out, out
    d = np.load(log)
    t = d["t_s"]
    assert len(t) == 2000 and np.allclose(np.diff(t), 0.02) and t[-1] == pytest.approx(40.0)
    assert d["armed"].any(), "the autopilot never armed"
    assert (-d["p_ned_m"][:, 2]).max() > 2.0  # it took off
    assert (d["u"][d["armed"]] > 0).all()  # the motor commands of an armed vehicle, as PX4 sent them
    assert np.isnan(d["est_p_ned_m"]).all()  # an external autopilot's estimate is not in the truth log
    meta = json.loads(str(d["metadata_json"]))
    assert meta["metadata"]["autopilot"] == "px4" and meta["metadata"]["airframe"] == "iris"
