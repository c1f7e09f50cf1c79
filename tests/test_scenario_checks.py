"""Faults on scenario events, the at-least checks, the failsafe checks and the time of the worst value,
each recomputed from the run's own log and report."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_scenario import SHORT

from mavsitl import cli
from mavsitl.config import ConfigError
from mavsitl.engine.recorder import load_log
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.battery import spec_for_airframe
from mavsitl.scenario import load_scenario

LOG_PERIOD_S = 1.0 / 50.0  # the scenarios' default log rate


def _fly(tmp_path: Path, extra: str, *, rc: int) -> tuple[dict, dict]:
    p = tmp_path / "scn.toml"
    p.write_text(textwrap.dedent(SHORT) + textwrap.dedent(extra))
    log = tmp_path / "log.npz"
    got = cli.main(["mission", str(p), "--log", str(log), "--report-dir", str(tmp_path / "rep")])
    report = json.loads((tmp_path / "rep" / "scn.seed3.report.json").read_text())
    assert got == rc, report["checks"]
    return report, load_log(log)


def _check(report: dict, name: str) -> dict:
    return next(c for c in report["checks"] if c["name"] == name)


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """The short flight with a cell failure half a second after the takeoff completes, and checks that
    fail on purpose so their worst instants can be compared with the log."""
    tmp = tmp_path_factory.mktemp("checks")
    return _fly(tmp, """
        [[faults]]
        unit = "battery"
        kind = "cell"
        value = 1
        on = "takeoff_complete"
        delay_s = 0.5

        [[assert]]
        check = "max_altitude_m"
        limit = 1.0

        [[assert]]
        check = "min_altitude_m"
        limit = 2.0
        from_s = 3.8
        to_s = 4.6
        name = "low_in_window"

        [[assert]]
        check = "min_altitude_m"
        limit = 3.5
        from_s = 3.8
        to_s = 4.6
        name = "too_low_in_window"

        [[assert]]
        check = "reached_horizontal_speed_m_s"
        limit = 5.0

        [[assert]]
        check = "min_airborne_s"
        limit = 1.0

        [[assert]]
        check = "no_failsafe"
    """, rc=1)


def test_a_fault_on_an_event_starts_its_delay_after_that_event(flown):
    report, log = flown
    (fault,) = report["faults"]
    t_event = report["milestones"]["takeoff_complete"]
    assert fault["start_s"] == pytest.approx(t_event + 0.5, abs=1e-9)
    assert fault["trigger"] == "on takeoff_complete + 0.5 s"
    t, volts = log["t_s"], log["battery_V"]
    # One of the pelican pack's cells gone: the voltage steps down within one log period of the start,
    # by about a cell's share (the load moves it: 10 %).
    start = fault["start_s"]
    before = volts[(t > start - 0.5) & (t < start - LOG_PERIOD_S)]
    after = volts[(t > start + LOG_PERIOD_S) & (t < start + 0.5)]
    cells = spec_for_airframe(load_airframe("pelican").motor.max_voltage_V).cells
    assert after.mean() / before.mean() == pytest.approx((cells - 1) / cells, rel=0.10)
    # The flight's largest step down between two log rows is the fault's, not before it.
    k = int(np.argmin(np.diff(volts)))
    assert start <= t[k + 1] < start + LOG_PERIOD_S + 1e-9


def test_a_failed_max_check_says_when_its_worst_value_was(flown):
    report, log = flown
    c = _check(report, "max_altitude_m")
    alt = -log["p_ned_m"][:, 2]
    assert not c["passed"]
    assert c["measured"] == pytest.approx(alt.max(), abs=1e-12)
    assert c["worst_t_s"] == pytest.approx(log["t_s"][np.argmax(alt)], abs=1e-12)


def test_the_at_least_checks_hold_the_windows_lowest_or_highest_value_to_the_limit(flown):
    report, log = flown
    t, alt = log["t_s"], -log["p_ned_m"][:, 2]
    w = (t >= 3.8 - 1e-9) & (t <= 4.6 + 1e-9)
    for name, limit in (("low_in_window", 2.0), ("too_low_in_window", 3.5)):
        low = _check(report, name)
        assert low["measured"] == pytest.approx(alt[w].min(), abs=1e-12)
        assert low["worst_t_s"] == pytest.approx(t[w][np.argmin(alt[w])], abs=1e-12)
        assert low["passed"] == (alt[w].min() >= limit)
    # A 3 m hover between the takeoff and the landing: the one passes, the other fails.
    assert _check(report, "low_in_window")["passed"] and not _check(report, "too_low_in_window")["passed"]

    fast = _check(report, "reached_horizontal_speed_m_s")
    speed = np.hypot(log["v_ned_m_s"][:, 0], log["v_ned_m_s"][:, 1])
    assert fast["measured"] == pytest.approx(speed.max(), abs=1e-12)
    assert not fast["passed"]  # a vertical flight never reaches 5 m/s

    air = _check(report, "min_airborne_s")
    # Airborne from the truth's lift-off to the kernel's touchdown event, within a log period at each end
    # (the autopilot's own "airborne" milestone waits for its land detector).
    lift_off_s = log["t_s"][np.argmax(~log["on_ground"].astype(bool))]
    airborne = report["touchdowns"][-1]["t_s"] - lift_off_s
    assert air["measured"] == pytest.approx(airborne, abs=2 * LOG_PERIOD_S)
    assert air["passed"]


def test_no_failsafe_passes_a_calm_flight(flown):
    report, _ = flown
    assert _check(report, "no_failsafe")["passed"]


def test_a_fix_lost_in_the_air_is_a_failsafe_the_checks_time_from_the_faults_start(tmp_path):
    report, _ = _fly(tmp_path, """
        [[faults]]
        unit = "gps"
        kind = "no_fix"
        on = "takeoff_complete"

        [[assert]]
        check = "failsafe_within_s"
        limit = 10.0

        [[assert]]
        check = "no_failsafe"

        [[assert]]
        check = "failsafe_within_s"
        limit = 10.0
        text = "battery"
        name = "battery_failsafe"
    """, rc=1)
    (fault,) = report["faults"]
    first = next(e for e in report["events"]
                 if e["t_s"] >= fault["start_s"] and "failsafe" in e["text"].lower())
    within = _check(report, "failsafe_within_s")
    assert within["passed"]
    assert within["measured"] == pytest.approx(first["t_s"] - fault["start_s"], abs=1e-9)
    assert within["worst_t_s"] == pytest.approx(first["t_s"], abs=1e-9)
    none = _check(report, "no_failsafe")
    assert not none["passed"] and none["worst_t_s"] == pytest.approx(first["t_s"], abs=1e-9)
    # Matched by text: no battery message in this flight.
    assert not _check(report, "battery_failsafe")["passed"]


@pytest.mark.parametrize("extra, named", [
    ('[[faults]]\nunit = "gps"\nkind = "no_fix"\non = "armed"\nstart_s = 3.0\n', "faults[0].start_s"),
    ('[[faults]]\nunit = "gps"\nkind = "no_fix"\non = "item_reached"\n', "faults[0].item"),
    ('[[faults]]\nunit = "gps"\nkind = "no_fix"\non = "armed"\nitem = 2\n', "faults[0].item"),
    ('[[faults]]\nunit = "gps"\nkind = "no_fix"\non = "lift_off"\n', "faults[0].on"),
    ('[[assert]]\ncheck = "no_failsafe"\ntext = "(unclosed"\n', "assert[0].text"),
    ('[[assert]]\ncheck = "max_altitude_m"\nlimit = 3.0\ntext = "x"\n', "assert[0].text"),
])
def test_bad_triggers_and_texts_are_refused_naming_the_field(tmp_path, extra, named):
    p = tmp_path / "bad.toml"
    p.write_text(textwrap.dedent(SHORT) + extra)
    with pytest.raises(ConfigError, match=named.replace("[", r"\[").replace("]", r"\]")):
        load_scenario(p)


def test_a_scenarios_battery_table_drains_into_the_autopilots_battery_failsafe(tmp_path):
    """A 400 mAh pack at 10 % that drains to empty (min_remaining 0) under a 5 m hover: the pelican's
    draw takes it below BAT_CRIT_THR (7 %) in the air, COM_LOW_BAT_ACT 3 returns, the emergency level
    lands, and the flight ends disarmed. The check times the critical message from the arming, and the
    message comes when coulomb counting of the logged current says the charge crossed 7 %."""
    p = tmp_path / "scn.toml"
    p.write_text(textwrap.dedent("""
        duration_s = 120.0
        seed = 3
        log_rate_hz = 250.0
        [battery]
        capacity_mAh = 400.0
        initial_soc = 0.10
        min_remaining = 0.0
        [params]
        COM_LOW_BAT_ACT = 3
        [[actions]]
        on = "prearm_ok"
        do = "arm"
        [[actions]]
        on = "armed"
        do = "takeoff"
        alt_m = 5.0
        [[assert]]
        check = "failsafe_within_s"
        text = "Critical battery"
        from_s = 1.0
        limit = 60.0
        [[assert]]
        check = "no_crash"
    """))
    log_path = tmp_path / "log.npz"
    rc = cli.main(["mission", str(p), "--log", str(log_path), "--report-dir", str(tmp_path / "rep")])
    report = json.loads((tmp_path / "rep" / "scn.seed3.report.json").read_text())
    assert rc == 0, (report["checks"], report["run"]["problems"])
    log = load_log(log_path)
    crit = next(e for e in report["events"] if "Critical battery" in e["text"])
    c = _check(report, "failsafe_within_s")
    assert c["measured"] == pytest.approx(crit["t_s"] - 1.0, abs=1e-9)
    # Every 4 ms block in the log: the current each row shows is the one its block drew.
    t, amps = log["t_s"], log["battery_A"]
    drawn_mAh = np.cumsum(amps * 0.004) / 3.6
    remaining = 0.10 - drawn_mAh / 400.0
    assert np.allclose(np.maximum(remaining, 0.0), log["battery_remaining"], atol=1e-9)
    t_cross = t[np.argmax(remaining < 0.07)]
    assert crit["t_s"] == pytest.approx(t_cross, abs=0.0041)
    assert any("Emergency battery" in e["text"] for e in report["events"])


def test_a_bad_battery_field_is_refused_naming_it(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(textwrap.dedent(SHORT) + "[battery]\ncells = 40\n")
    with pytest.raises(ConfigError, match=r"battery\.cells"):
        load_scenario(p)


def test_a_gust_on_an_event_blows_its_1_minus_cos_from_that_event(tmp_path):
    """[wind] gusts with on/delay_s: none of it before, then exactly
    U/2·(1 − cos(2π(t − t0)/T)) from the south (the air moves north), held over each 4 ms block (a log
    row shows the wind of the block it ends)."""
    report, log = _fly(tmp_path, """
        [wind]
        gusts = [{on = "takeoff_complete", delay_s = 0.5, duration_s = 2.0, peak_m_s = 5.0, from_deg = 180.0}]
    """, rc=0)
    (gust,) = report["event_gusts"]
    t0 = report["milestones"]["takeoff_complete"] + 0.5
    assert gust["start_s"] == pytest.approx(t0, abs=1e-9)
    t = log["t_s"] - 0.004  # the block's start
    tau = t - t0
    inside = (tau >= -1e-9) & (tau <= 2.0)
    want_n = np.where(inside, 0.5 * 5.0 * (1.0 - np.cos(2.0 * np.pi * np.clip(tau, 0.0, 2.0) / 2.0)), 0.0)
    wind = log["wind_ned_m_s"]
    assert np.allclose(wind[:, 0], want_n, atol=1e-9)
    assert np.allclose(wind[:, 1:], 0.0, atol=1e-9)
    assert wind[:, 0].max() == pytest.approx(5.0, abs=0.05)


def test_a_gust_may_not_have_both_a_time_and_an_event(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(textwrap.dedent(SHORT) + '[wind]\ngusts = [{on = "armed", start_s = 2.0, duration_s = 1.0, '
                 'peak_m_s = 3.0}]\n')
    with pytest.raises(ConfigError, match=r"wind\.gusts\[0\]\.start_s"):
        load_scenario(p)


def test_a_params_table_moves_the_battery_thresholds_as_one_change(tmp_path):
    """Set one at a time, BAT_EMERGEN_THR = 0.07 first would meet BAT_CRIT_THR's 0.07 and be refused;
    as a table (a scenario's, Simulator.from_options') only the result must be ordered."""
    from mavsitl.engine.simulator import Simulator

    ok = "[params]\nBAT_EMERGEN_THR = 0.07\nBAT_CRIT_THR = 0.10\nBAT_LOW_THR = 0.12\n"
    p = tmp_path / "ok.toml"
    p.write_text(textwrap.dedent(SHORT) + ok)
    scn = load_scenario(p)
    assert (scn.params.BAT_LOW_THR, scn.params.BAT_CRIT_THR, scn.params.BAT_EMERGEN_THR) == (0.12, 0.10, 0.07)
    sim = Simulator.from_options(airframe="quad_x", log_rate_hz=0,
                                 params={"BAT_EMERGEN_THR": 0.07, "BAT_CRIT_THR": 0.10, "BAT_LOW_THR": 0.12})
    assert sim.autopilot.params.values.BAT_EMERGEN_THR == 0.07
    sim.close()
    bad = tmp_path / "bad.toml"
    bad.write_text(textwrap.dedent(SHORT) + "[params]\nBAT_CRIT_THR = 0.05\nBAT_EMERGEN_THR = 0.07\n")
    with pytest.raises(ConfigError, match=r"field 'params': .*BAT_CRIT_THR must be above BAT_EMERGEN_THR"):
        load_scenario(bad)
