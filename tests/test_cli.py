"""The command line: figures that `mavsitl airframes` prints agree with the physics."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mavsitl import __version__
from mavsitl.physics.airframe import load_airframe, preset_names


def _run(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "mavsitl.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_version():
    proc = _run("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"mavsitl {__version__}"


def test_airframes_json_matches_the_models():
    proc = _run("airframes", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = {r["name"]: r for r in json.loads(proc.stdout)}
    assert sorted(rows) == preset_names()
    for name, row in rows.items():
        af = load_airframe(name)
        assert row["rotors"] == af.n_rotors
        assert row["mass_kg"] == af.mass_kg
        # hover Ω from Σb·Ω² = m·g, hover u from the stationary motor voltage, T/W from Ω_max.
        om0 = (af.mass_kg * af.gravity_m_s2 / af.actuation_matrix[0].sum()) ** 0.5
        assert row["hover_rotor_speed_rad_s"] == pytest.approx(om0, abs=1e-4)
        assert row["hover_command"] == pytest.approx(
            float(af.stationary_voltage(om0)) / af.motor.max_voltage_V, abs=1e-4)
        assert row["thrust_to_weight"] == pytest.approx(
            af.actuation_matrix[0].sum() * af.max_rotor_speed_rad_s**2 / (af.mass_kg * af.gravity_m_s2),
            abs=1e-3)
    assert rows["pelican"]["hover_rotor_speed_rad_s"] == pytest.approx(569.3572, abs=1e-3)


def test_unknown_airframe_is_one_line_exit_2():
    proc = _run("airframes", "nonexistent")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "nonexistent" in proc.stderr


def test_run_px4_help_documents_every_option():
    proc = _run("run", "--autopilot", "px4", "--help")
    assert proc.returncode == 0
    for opt in ("--hil", "--airframe", "--speed", "--seed", "--instance", "--lockstep-timeout",
                "--truth-interval", "--status-interval", "--no-zenoh", "--zenoh-connect"):
        assert opt in proc.stdout
    assert "PX4_SIM_SPEED_FACTOR" in proc.stdout


def test_run_px4_wrong_uri_is_one_line_exit_2():
    proc = _run("run", "--autopilot", "px4", "--hil", "bogus:1.2.3", "--no-zenoh", timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "bogus" in proc.stderr


def test_run_px4_busy_port_is_one_line_exit_2():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = _run("run", "--autopilot", "px4", "--hil", f"tcpin:127.0.0.1:{port}", "--no-zenoh", timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and str(port) in proc.stderr


def test_bad_speed_is_one_line_exit_2():
    proc = _run("run", "--autopilot", "px4", "--speed", "fast", "--no-zenoh")
    assert proc.returncode == 2 and "--speed" in proc.stderr and "Traceback" not in proc.stderr
