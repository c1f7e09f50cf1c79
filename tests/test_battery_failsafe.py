"""PX4's low-battery failsafe in the built-in autopilot: the texts, severities and actions at each level.

A 300 mAh pack on the quad_x drains through BAT_LOW_THR (0.15), BAT_CRIT_THR (0.07) and
BAT_EMERGEN_THR (0.05) within seconds of flight, so the whole chain is flown faster than real time.
The battery's remaining charge is what the autopilot reads at the next block: each message must come
within one 4 ms block of the threshold crossing seen in the truth.
"""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavsitl.autopilot.failsafe import (
    CHARGE_CRITICAL,
    CHARGE_EMERGENCY,
    CHARGE_LOW,
    CHARGE_OK,
    BatteryMonitor,
    BatteryReading,
)
from mavsitl.autopilot.params import AutopilotParams
from mavsitl.engine.simulator import Simulator
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.battery import Battery, spec_for_airframe

BLOCK_S = 0.004
THRESHOLDS = {"low": 0.15, "critical": 0.07, "emergency": 0.05}  # PX4's BAT_*_THR defaults


def _flight(params: dict | None = None, *, soc: float = 0.17, until_disarm: bool = True):
    """Take off to 10 m on a nearly empty pack; returns (sim, events, first crossing time per level)."""
    af = load_airframe("quad_x")
    bat = Battery(spec_for_airframe(af.motor.max_voltage_V, capacity_mAh=300.0, initial_soc=soc,
                                    min_remaining=0.0))
    sim = Simulator.from_options(airframe=af, seed=2, log_rate_hz=0, battery=bat, params=params)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    ap.pop_events()
    assert ap.takeoff(10.0).accepted and ap.arm().accepted
    events, crossed, modes = [], {}, []

    def hook(s):
        for e in ap.pop_events():
            events.append(e)
        for name, thr in THRESHOLDS.items():
            if name not in crossed and bat.remaining < thr:
                crossed[name] = s.t_s
        modes.append((s.t_s, ap.mode.px4_name))

    sim.on_step.append(hook)
    if until_disarm:
        sim.run(predicate=lambda s: not ap.armed, max_us=sim.t_us + 60_000_000)
    else:
        sim.run(predicate=lambda s: "emergency" in crossed, max_us=sim.t_us + 60_000_000)
        sim.run_for(2.0)
    return sim, events, crossed, modes


def _at(events, text):
    hits = [e for e in events if e.text == text]
    assert len(hits) == 1, f"{text!r} sent {len(hits)} times: {[e.text for e in events]}"
    return hits[0]


def _mode_at(modes, t_s):
    return next(m for t, m in modes if t >= t_s - 1e-9)


def test_return_at_critical_and_land_at_emergency_within_a_block_of_each_threshold():
    """COM_LOW_BAT_ACT = 3 (mavsitl's default; PX4's is 0): low warns, critical returns, emergency lands."""
    sim, events, crossed, modes = _flight()
    assert set(crossed) == set(THRESHOLDS)
    low = _at(events, "Low battery level, return advised")
    crit = _at(events, "Critical battery level: switching to Return")
    emerg = _at(events, "Emergency battery level: switching to Land")
    assert low.severity == mavlink.MAV_SEVERITY_WARNING
    assert crit.severity == emerg.severity == mavlink.MAV_SEVERITY_CRITICAL
    assert sum(e.text == "Failsafe activated" for e in events) == 2  # PX4's STATUSTEXT, once per action
    for name, ev in (("low", low), ("critical", crit), ("emergency", emerg)):
        delay_s = ev.t_us * 1e-6 - crossed[name]
        assert 0.0 <= delay_s <= BLOCK_S + 1e-9, f"{name}: {delay_s * 1e3:.1f} ms after the crossing"
    # The mode changes in the same tick as the message.
    assert _mode_at(modes, crit.t_us * 1e-6) == "AUTO.RTL"
    assert _mode_at(modes, emerg.t_us * 1e-6) == "AUTO.LAND"
    # Each level once: nothing more after the emergency, and the landing ends in a disarm.
    assert not any("battery" in e.text for e in events if e.t_us > emerg.t_us)
    assert not sim.autopilot.armed and not sim.vehicle.crashed


def test_land_at_critical_with_com_low_bat_act_2():
    sim, events, crossed, modes = _flight({"COM_LOW_BAT_ACT": 2}, until_disarm=False)
    crit = _at(events, "Critical battery level: switching to Land")
    assert 0.0 <= crit.t_us * 1e-6 - crossed["critical"] <= BLOCK_S + 1e-9
    assert _mode_at(modes, crit.t_us * 1e-6) == "AUTO.LAND"
    # Already landing: the emergency level asks for no worse action, so it is only told (PX4).
    emerg = _at(events, "Emergency battery level, land immediately")
    assert 0.0 <= emerg.t_us * 1e-6 - crossed["emergency"] <= BLOCK_S + 1e-9
    assert sum(e.text == "Failsafe activated" for e in events) == 1


def test_warning_only_with_com_low_bat_act_0():
    """PX4's default: three warnings with PX4's texts and severities, and the vehicle keeps holding."""
    sim, events, crossed, modes = _flight({"COM_LOW_BAT_ACT": 0}, until_disarm=False)
    expected = (("low", "Low battery level, return advised", mavlink.MAV_SEVERITY_WARNING),
                ("critical", "Critical battery level, land now", mavlink.MAV_SEVERITY_CRITICAL),
                ("emergency", "Emergency battery level, land immediately", mavlink.MAV_SEVERITY_EMERGENCY))
    for name, text, severity in expected:
        ev = _at(events, text)
        assert ev.severity == severity
        assert 0.0 <= ev.t_us * 1e-6 - crossed[name] <= BLOCK_S + 1e-9
    assert not any(e.text == "Failsafe activated" for e in events)
    assert sim.autopilot.mode.px4_name == "AUTO.LOITER" and sim.autopilot.armed


def test_a_critical_pack_on_the_ground_warns_and_refuses_to_arm_without_changing_mode():
    af = load_airframe("quad_x")
    bat = Battery(spec_for_airframe(af.motor.max_voltage_V, initial_soc=0.06, min_remaining=0.0))
    sim = Simulator.from_options(airframe=af, seed=2, log_rate_hz=0, battery=bat)
    ap = sim.autopilot
    sim.run_for(3.0)
    texts = [e.text for e in ap.pop_events()]
    assert texts.count("Critical battery level, land now") == 1  # PX4 warns while disarmed too
    assert ap.status.battery_warning == CHARGE_CRITICAL
    result = ap.arm()
    assert not result.accepted and "Low battery level" in result.reason
    assert ap.mode.px4_name == "AUTO.LOITER"


def test_no_battery_model_no_battery_failsafe():
    sim = Simulator.from_options(airframe="quad_x", seed=2, log_rate_hz=0)
    ap = sim.autopilot
    sim.run_for(2.0)
    st = ap.status
    assert st.battery_warning == CHARGE_OK and st.battery_remaining_pct == -1
    assert not any("battery" in e.text.lower() for e in ap.pop_events())


def test_the_level_only_rises_while_armed_and_follows_the_charge_when_disarmed():
    p = AutopilotParams()
    mon = BatteryMonitor()

    def level(remaining, armed):
        return mon.update(BatteryReading(11.0, 10.0, remaining), armed, p)

    assert level(0.10, armed=True) == CHARGE_LOW
    assert level(0.20, armed=True) == CHARGE_LOW  # a pack recovering under less load: still low
    assert level(0.06, armed=True) == CHARGE_CRITICAL
    assert level(0.20, armed=False) == CHARGE_OK
    assert level(0.10, armed=True) == CHARGE_LOW and mon.level_at_arming == CHARGE_OK


@pytest.mark.parametrize("remaining, want", [(0.151, CHARGE_OK), (0.149, CHARGE_LOW),
                                             (0.069, CHARGE_CRITICAL), (0.049, CHARGE_EMERGENCY)])
def test_levels_at_px4s_thresholds(remaining, want):
    assert BatteryMonitor().update(BatteryReading(11.0, 0.0, remaining), False, AutopilotParams()) == want
