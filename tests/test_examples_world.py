"""The two world examples pass every check they declare, and their numbers are the ones asked of them:
the survey's legs hold their track in moderate turbulence; the hexa's motor failure is found within
FD_ACT_MOT_TOUT plus a tick and the vehicle lands slowly, near where it was."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mavsitl import cli
from mavsitl.engine.recorder import load_log
from mavsitl.physics.airframe import load_airframe

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _run(tmp_path: Path, name: str) -> tuple[dict, dict]:
    log = tmp_path / f"{name}.npz"
    rc = cli.main(["mission", str(EXAMPLES / f"{name}.toml"), "--report-dir", str(tmp_path),
                   "--log", str(log)])
    report = json.loads(next(tmp_path.glob(f"{name}.seed*.report.json")).read_text())
    assert rc == 0, [c for c in report["checks"] if not c["passed"]] or report["run"]["problems"]
    return report, load_log(log)


def test_the_survey_in_moderate_turbulence_flies_every_leg_and_lands(tmp_path):
    report, log = _run(tmp_path, "survey_turbulence")
    wind = log["wind_ned_m_s"]
    # The air the run flew in: from 250° (towards 70°) at about the mean, and turbulent (moderate,
    # W20 = 30 kt: σ_w = 0.1·W20 ≈ 1.5 m/s vertical at any height; 30 % asserted over one flight).
    airborne = ~log["on_ground"].astype(bool)
    mean = wind[airborne].mean(axis=0)
    assert np.degrees(np.arctan2(mean[1], mean[0])) % 360 == pytest.approx(70.0, abs=10.0)
    assert np.std(wind[airborne, 2]) == pytest.approx(0.1 * 30 * 0.514444, rel=0.30)
    assert all(c["passed"] for c in report["checks"])


def test_the_hexa_loses_a_motor_detects_it_and_lands_under_control(tmp_path):
    report, log = _run(tmp_path, "hexa_motor_out")
    (fault,) = report["faults"]
    detected = _check(report, "motor_failure_detected")
    assert 0.100 <= detected["measured"] <= 0.112  # FD_ACT_MOT_TOUT, then the next 4 ms tick or two
    # Motor 1's rotor (output channel 1) has no power from the fault on: it coasts on its propeller's
    # drag alone, I_zzm dΩ/dt = −d Ω², so Ω = Ω0 / (1 + d Ω0 (t − t0) / I_zzm) all the way down.
    af = load_airframe("hexa_x")
    rotor = int(af.channel_map[0])
    t = log["t_s"]
    k0 = int(np.argmax(t >= fault["start_s"] + 0.02))  # a row inside the fault
    down = (t >= t[k0]) & (t <= report["touchdowns"][0]["t_s"])
    om0 = log["omega_rad_s"][k0, rotor]
    want = om0 / (1.0 + af.drag_coeff_N_m_s2 * om0 * (t[down] - t[k0]) / af.rotor_inertia)
    assert np.allclose(log["omega_rad_s"][down, rotor], want, rtol=1e-6)
    assert report["touchdowns"][-1]["speed_m_s"] < 1.0
    assert np.hypot(*log["p_ned_m"][-1, :2]) < 2.0


def _check(report: dict, name: str) -> dict:
    return next(c for c in report["checks"] if c["name"] == name)
