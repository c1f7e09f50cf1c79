"""The wind and the faults reach the engine from a scenario file and from `mavsitl run`."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_scenario import SHORT

from mavsitl import cli
from mavsitl.engine.recorder import load_log


def _scenario(tmp_path: Path, extra: str) -> Path:
    p = tmp_path / "scn.toml"
    # The scenario tests' short flight, then the tables under test.
    p.write_text(textwrap.dedent(SHORT) + textwrap.dedent(extra))
    return p


def test_a_scenarios_wind_and_faults_reach_the_flight(tmp_path):
    """[wind] from the east at 4 m/s: every log row's wind is (0, −4, 0); [[faults]] a battery cell of
    the pelican's pack at 5 s: the pack voltage drops by about a cell's share (the load moves it a
    little: 10 % asserted)."""
    p = _scenario(tmp_path, """
        [wind]
        speed_m_s = 4.0
        from_deg = 90.0

        [[faults]]
        unit = "battery"
        kind = "cell"
        value = 1
        start_s = 5.0
    """)
    log = tmp_path / "log.npz"
    assert cli.main(["mission", str(p), "--log", str(log), "--report-dir", str(tmp_path / "rep")]) == 0
    rows = load_log(log)
    assert np.allclose(rows["wind_ned_m_s"], [0.0, -4.0, 0.0], atol=1e-12)
    t, volts = rows["t_s"], rows["battery_V"]
    before = float(np.mean(volts[(t > 4.0) & (t < 4.9)]))
    after = float(np.mean(volts[(t > 5.1) & (t < 6.0)]))
    from mavsitl.physics.airframe import load_airframe
    from mavsitl.physics.battery import spec_for_airframe

    cells = spec_for_airframe(load_airframe("pelican").motor.max_voltage_V).cells
    assert after / before == pytest.approx((cells - 1) / cells, rel=0.10)


def test_a_bad_fault_in_a_scenario_is_one_line_naming_it(tmp_path, capsys):
    p = _scenario(tmp_path, """
        [[faults]]
        unit = "motor"
        kind = "off"
        instance = 9
    """)
    assert cli.main(["mission", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "faults[0]" in err[0] and "4 motors, got motor 9" in err[0]


def _run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "mavsitl.cli", "run", "--speed", "max", "--no-gcs", "--no-zenoh", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def test_mavsitl_run_flies_in_the_wind_it_is_given(tmp_path):
    log = tmp_path / "run.npz"
    r = _run("--duration", "2", "--wind-speed", "5", "--wind-from", "180", "--log", str(log))
    assert r.returncode == 0, r.stderr
    # From the south: the air moves north.
    assert np.allclose(load_log(log)["wind_ned_m_s"], [5.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("args, named", [
    (["--wind-speed", "nan"], "--wind-speed"),
    (["--wind-from", "400"], "--wind-from"),
    (["--fault", "motor:off:instance=9"], "--fault motor:off"),
    (["--fault", "rudder:off"], "--fault"),
    (["--fault", "gps"], "--fault"),
    (["--fault", "baro:bias:value=abc"], "'value'"),
])
def test_bad_world_options_are_one_line_naming_the_option(args, named):
    r = _run("--duration", "1", *args, timeout=60.0)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert named in lines[0] and "Traceback" not in r.stderr, r.stderr
