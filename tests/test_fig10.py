"""The paper's Fig. 10 experiment on the pelican preset (Section 4)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from mavsitl.cli import fig10


@pytest.fixture(scope="module")
def result():
    return fig10.run_fig10("pelican")


def test_every_state_settles_within_one_second(result):
    # The paper: "the system states have been stabilized within 1 second" (2 % band of each step).
    for name, ts in result.settling_s.items():
        assert 0.0 < ts <= 1.0, f"{name} settles in {ts:.3f} s"


def test_overshoot_in_z_and_pitch_is_minor(result):
    assert result.overshoot_pct["z"] <= 10.0
    assert result.overshoot_pct["pitch"] <= 10.0


def test_altitude_loss_during_the_attitude_manoeuvre(result):
    assert result.altitude_loss_m <= 0.2


def test_final_states_on_their_references(result):
    np.testing.assert_allclose(result.z_m[-1], -3.0, atol=0.01)
    np.testing.assert_allclose(np.degrees(result.euler_rad[-1]), fig10.ATT_STEP_DEG, atol=0.1)


def test_metrics_against_an_independent_computation(result):
    # Settling time recomputed directly from the samples: the first instant after which z stays in the band.
    t, z = result.t_s, result.z_m
    m = (t >= fig10.T_Z_STEP_S) & (t < fig10.T_ATT_STEP_S)
    inside = np.abs(z[m] - (-3.0)) <= 0.02
    first_always_inside = next(i for i in range(len(inside)) if inside[i:].all())
    assert result.settling_s["z"] == pytest.approx(t[m][first_always_inside] - fig10.T_Z_STEP_S, abs=1e-9)


def test_png_and_text_are_written(tmp_path):
    pytest.importorskip("matplotlib")
    out, txt = tmp_path / "fig10.png", tmp_path / "fig10.txt"
    code = fig10.main(argparse.Namespace(out=str(out), airframe="pelican", text=str(txt)))
    assert code == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = txt.read_text()
    assert "settling" in text and "altitude loss" in text
