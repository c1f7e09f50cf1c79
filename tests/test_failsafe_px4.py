"""The failsafe state machine against PX4's commander (failsafe/framework.cpp, failsafe.cpp), the
control allocator's CA_FAILURE_MODE 1 and the HEARTBEAT stream:

- HEARTBEAT system_status is CRITICAL while armed with a failsafe action in force
  (vehicle_status.failsafe), ACTIVE otherwise, STANDBY disarmed;
- a Return asked for while a landing (or a return) is under way is only a warning: one text, no
  "switching to", no "Failsafe activated", the landing goes on;
- a refused mode request is not a pilot takeover;
- CA_FAILURE_MODE 1 removes the first failed motor only, and only if it failed alone;
- BAT_LOW_THR > BAT_CRIT_THR > BAT_EMERGEN_THR is enforced on set, within PX4's ranges.

The battery flights use a nearly empty 1500 mAh pack on the quad_x: in a hover it loses about 0.25 %
of its charge a second, so a level is crossed a few seconds after the mode it must meet is set, and
the emergency level comes about 8 s after the critical one, before a landing from 10 m is down.
"""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_motor_failure import _hover as hover

from mavsitl.autopilot.allocation import Allocator
from mavsitl.autopilot.params import AutopilotParams, ParamError, ParameterStore, survives_one_motor
from mavsitl.engine.faults import FaultSpec
from mavsitl.engine.simulator import Simulator
from mavsitl.link.gcs import snapshot_of, to_mavlink_heartbeat
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.battery import Battery, spec_for_airframe

CRITICAL = 0.07  # PX4's BAT_CRIT_THR default
EMERGENCY = 0.05  # PX4's BAT_EMERGEN_THR default
FD_TOUT_S = 0.100  # PX4's FD_ACT_MOT_TOUT


def _system_status(ap) -> int:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = to_mavlink_heartbeat(mav, snapshot_of(ap.status), mavlink.MAV_TYPE_QUADROTOR)
    return mav.decode(bytearray(msg.pack(mav))).system_status


def _battery_flight(soc: float, params: dict | None = None, capacity_mAh: float = 1500.0):
    """Armed and climbing to 10 m on a nearly empty pack; returns (sim, battery, events list)."""
    af = load_airframe("quad_x")
    bat = Battery(spec_for_airframe(af.motor.max_voltage_V, capacity_mAh=capacity_mAh, initial_soc=soc,
                                    min_remaining=0.0))
    sim = Simulator.from_options(airframe=af, seed=2, log_rate_hz=0, battery=bat, params=params)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    ap.pop_events()
    assert ap.takeoff(10.0).accepted and ap.arm().accepted
    events: list = []
    sim.on_step.append(lambda s: events.extend(ap.pop_events()))
    return sim, bat, events


def _texts(events) -> list[str]:
    return [e.text for e in events]


def test_heartbeat_is_critical_during_a_battery_return_and_active_once_the_pilot_takes_over():
    sim, bat, events = _battery_flight(0.10)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.mode.px4_name == "AUTO.LOITER", max_us=sim.t_us + 30_000_000)
    assert _system_status(ap) == mavlink.MAV_STATE_ACTIVE and not ap.status.failsafe
    sim.run(predicate=lambda s: ap.mode.px4_name == "AUTO.RTL", max_us=sim.t_us + 60_000_000)
    assert "Critical battery level: switching to Return" in _texts(events)
    assert ap.status.failsafe and _system_status(ap) == mavlink.MAV_STATE_CRITICAL
    # A refused request (MANUAL is not flown in the air) is not a takeover: still in failsafe.
    assert not ap.set_mode("MANUAL").accepted
    assert ap.status.failsafe and _system_status(ap) == mavlink.MAV_STATE_CRITICAL
    assert ap.mode.px4_name == "AUTO.RTL"
    # An accepted switch is: the failsafe is over, HEARTBEAT says ACTIVE again.
    assert ap.set_mode("AUTO.LOITER").accepted
    assert not ap.status.failsafe and _system_status(ap) == mavlink.MAV_STATE_ACTIVE
    sim.close()


def test_a_refused_mode_request_keeps_a_failsafe_in_force_so_a_lesser_one_does_not_act():
    """Return in force (critical); a refused request; a motor-failure Hold (less severe than Return)
    must not act: had the refusal cleared the failsafe, it would have switched the vehicle to Hold."""
    sim, bat, events = _battery_flight(0.10, params={"COM_ACT_FAIL_ACT": 1})
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.mode.px4_name == "AUTO.RTL", max_us=sim.t_us + 90_000_000)
    assert not ap.set_mode("MANUAL").accepted
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=1, start_s=sim.t_s))
    sim.run_for(FD_TOUT_S + 0.05)
    assert "Motor failure: Motor 1 undercurrent detected" in _texts(events)
    assert "Failsafe activated: switching to Hold" not in _texts(events)
    assert ap.mode.px4_name == "AUTO.RTL"
    sim.close()


def test_a_critical_battery_while_landing_is_one_warning_and_the_landing_goes_on():
    """COM_LOW_BAT_ACT 3 asks for a Return at critical; the pilot is landing already. PX4 turns the
    Return into a warning (getSelectedAction: "If already landing, do not go into RTL"): exactly
    "Critical battery level, land now", nothing else, no failsafe state. The emergency level's Land is
    an action again (PX4 has no such exception for Land): switching to Land, Failsafe activated."""
    sim, bat, events = _battery_flight(0.095)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.mode.px4_name == "AUTO.LOITER", max_us=sim.t_us + 30_000_000)
    sim.run(predicate=lambda s: bat.remaining < CRITICAL + 0.004, max_us=sim.t_us + 60_000_000)
    assert bat.remaining > CRITICAL
    assert ap.set_mode("AUTO.LAND").accepted
    start = len(events)
    sim.run(predicate=lambda s: bat.remaining < CRITICAL, max_us=sim.t_us + 30_000_000)
    sim.run_for(0.1)
    crit = [e for e in events[start:] if "battery" in e.text.lower() or "ailsafe" in e.text]
    assert _texts(crit) == ["Critical battery level, land now"]
    assert crit[0].severity == mavlink.MAV_SEVERITY_CRITICAL
    assert ap.mode.px4_name == "AUTO.LAND" and not ap.status.failsafe
    assert _system_status(ap) == mavlink.MAV_STATE_ACTIVE
    sim.run(predicate=lambda s: bat.remaining < EMERGENCY or not ap.armed, max_us=sim.t_us + 60_000_000)
    assert ap.armed and not ap.landed, "the emergency level must come before touchdown"
    sim.run_for(0.1)
    texts = [t for t in _texts(events[start:]) if "battery" in t.lower() or "ailsafe" in t]
    assert texts == ["Critical battery level, land now", "Emergency battery level: switching to Land",
                     "Failsafe activated"]
    assert ap.mode.px4_name == "AUTO.LAND" and ap.status.failsafe
    assert _system_status(ap) == mavlink.MAV_STATE_CRITICAL
    sim.close()


def test_a_critical_battery_while_returning_is_only_a_warning():
    """PX4: "If already in RTL, do not go into RTL again" — the pilot's Return goes on, one warning."""
    sim, bat, events = _battery_flight(0.09)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.mode.px4_name == "AUTO.LOITER", max_us=sim.t_us + 30_000_000)
    assert ap.set_mode("AUTO.RTL").accepted
    start = len(events)
    sim.run(predicate=lambda s: bat.remaining < CRITICAL, max_us=sim.t_us + 60_000_000)
    sim.run_for(0.1)
    texts = [t for t in _texts(events[start:]) if "battery" in t.lower() or "ailsafe" in t]
    assert texts == ["Critical battery level, land now"]
    assert ap.mode.px4_name == "AUTO.RTL" and not ap.status.failsafe
    sim.close()


def _hexa_hover(params: dict | None = None) -> Simulator:
    return hover("hexa_x", params=params)


def test_ca_failure_mode_removes_the_first_failure_only():
    """PX4's REMOVE_FIRST_FAILING_MOTOR: motor 1 is taken out; motor 3 failing later is reported but
    the allocation keeps it (PX4 handles only a first failure). HEARTBEAT is CRITICAL from the first
    failure's Land on."""
    sim = _hexa_hover()
    ap = sim.autopilot
    first = int(sim.airframe.channel_map[0])
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=1, start_s=sim.t_s))
    sim.run_for(FD_TOUT_S + 0.05)
    assert ap.controller.allocator.failed_rotors == (first,)
    assert ap.mode.px4_name == "AUTO.LAND" and _system_status(ap) == mavlink.MAV_STATE_CRITICAL
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=3, start_s=sim.t_s))
    sim.run_for(FD_TOUT_S + 0.05)
    texts = _texts(ap.pop_events())
    assert "Motor failure: Motor 3 undercurrent detected" in texts
    assert ap.status.motor_failure_mask == 0b101
    assert ap.controller.allocator.failed_rotors == (first,)
    sim.close()


def test_ca_failure_mode_removes_nothing_when_two_motors_fail_together():
    """Two motors found on the same tick: PX4 handles a failure only if exactly one motor failed."""
    sim = _hexa_hover({"COM_ACT_FAIL_ACT": 0})
    ap = sim.autopilot
    t0 = sim.t_s
    for instance in (1, 4):
        sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=instance, start_s=t0))
    sim.run_for(FD_TOUT_S + 0.05)
    events = ap.pop_events()
    found = [e for e in events if e.text.startswith("Motor failure")]
    assert _texts(found) == ["Motor failure: Motor 1 undercurrent detected",
                             "Motor failure: Motor 4 undercurrent detected"]
    assert found[0].t_us == found[1].t_us
    assert ap.controller.allocator.failed_rotors == ()
    sim.close()


def test_battery_threshold_ranges_are_px4s():
    store = ParameterStore(AutopilotParams())
    assert store.range_of("BAT_LOW_THR") == (0.12, 0.4)
    assert store.range_of("BAT_CRIT_THR") == (0.05, 0.1)
    assert store.range_of("BAT_EMERGEN_THR") == (0.03, 0.07)


@pytest.mark.parametrize("name, value, names", [
    ("BAT_EMERGEN_THR", 0.07, ("BAT_CRIT_THR", "BAT_EMERGEN_THR")),  # equal to critical
    ("BAT_CRIT_THR", 0.05, ("BAT_CRIT_THR", "BAT_EMERGEN_THR")),  # equal to emergency
    ("BAT_EMERGEN_THR", 0.07, ("BAT_CRIT_THR",)),
])
def test_a_battery_threshold_out_of_order_is_refused_with_both_names(name, value, names):
    store = ParameterStore(AutopilotParams())
    before = store.values
    with pytest.raises(ParamError) as exc:
        store.set(name, value)
    for n in names:
        assert n in str(exc.value)
    assert store.values == before


def test_battery_thresholds_move_in_a_valid_order_and_together():
    store = ParameterStore(AutopilotParams())
    assert store.set("BAT_CRIT_THR", 0.1) == 0.1
    assert store.set("BAT_EMERGEN_THR", 0.07) == 0.07
    # Lowering both at once: one at a time, critical first would hit emergency's 0.07.
    with pytest.raises(ParamError):
        store.set("BAT_CRIT_THR", 0.06)
    store.set_many({"BAT_CRIT_THR": 0.06, "BAT_EMERGEN_THR": 0.04})
    assert (store.get("BAT_CRIT_THR"), store.get("BAT_EMERGEN_THR")) == (0.06, 0.04)
    with pytest.raises(ParamError):
        store.set_many({"BAT_LOW_THR": 0.12, "BAT_EMERGEN_THR": 0.07})  # above critical 0.06
    assert store.get("BAT_LOW_THR") == 0.15  # nothing of a refused table is set


def test_survives_one_motor_is_a_rank_test_the_hexa_passes_by_giving_up_yaw():
    assert not survives_one_motor(load_airframe("quad_x"))
    for name in ("hexa_x", "octa_x"):
        assert survives_one_motor(load_airframe(name))
    # The claim it does not make: at a yaw-free hover wrench the hexa without motor 1 gives up yaw
    # (last_code 1), the octa gives everything (last_code 0).
    for name, code in (("hexa_x", 1), ("octa_x", 0)):
        af = load_airframe(name)
        alloc = Allocator(af)
        alloc.set_failed_rotors([int(af.channel_map[0])])
        alloc.wrench_to_commands([af.weight_N, 0.0, 0.0, 0.0])
        assert alloc.last_code == code, name
