"""What a ground station is told of a failure: HEARTBEAT's system_status after a flight termination (the
CRITICAL of a failsafe in force: tests/test_failsafe_px4.py) and
BATTERY_STATUS's charge_state at the autopilot's own BAT_*_THR level (PX4 reports its warning level,
not the pack's), through the link's real encoders and pymavlink's decoder."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from mavsitl.engine.faults import FaultSpec
from mavsitl.engine.simulator import Simulator
from mavsitl.link.gcs import snapshot_of, to_mavlink_battery_status, to_mavlink_heartbeat
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.battery import Battery, spec_for_airframe


def _decode(msg) -> object:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.decode(bytearray(msg.pack(mav)))


def _mav():
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def test_a_terminated_quad_says_flight_termination_and_a_flying_one_active():
    af = load_airframe("quad_x")
    sim = Simulator.from_options(airframe=af, seed=4, log_rate_hz=0)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff(5.0).accepted and ap.arm().accepted
    sim.run_for(6.0)
    beat = _decode(to_mavlink_heartbeat(_mav(), snapshot_of(ap.status), mavlink.MAV_TYPE_QUADROTOR))
    assert beat.system_status == mavlink.MAV_STATE_ACTIVE
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=1, start_s=sim.t_s))
    sim.run_for(0.5)  # past FD_ACT_MOT_TOUT: the quad terminates (COM_ACT_FAIL_ACT 4 on a quad)
    assert ap.status.flight_terminated
    beat = _decode(to_mavlink_heartbeat(_mav(), snapshot_of(ap.status), mavlink.MAV_TYPE_QUADROTOR))
    assert beat.system_status == mavlink.MAV_STATE_FLIGHT_TERMINATION
    sim.close()


def test_battery_status_says_the_autopilots_warning_level():
    """A pack at 6 %: the autopilot's level is CRITICAL (BAT_CRIT_THR 7 %, above BAT_EMERGEN_THR 5 %);
    with the thresholds moved (BAT_CRIT_THR 0.05, BAT_LOW_THR 0.20 stays above) the autopilot says LOW
    and so does BATTERY_STATUS, whatever the pack's own copy of the thresholds says."""
    af = load_airframe("quad_x")
    for params, want in ((None, mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL),
                         # Emergency first: one at a time, critical must stay above it (ParamError).
                         ({"BAT_EMERGEN_THR": 0.03, "BAT_CRIT_THR": 0.05},
                          mavlink.MAV_BATTERY_CHARGE_STATE_LOW)):
        bat = Battery(spec_for_airframe(af.motor.max_voltage_V, initial_soc=0.06, min_remaining=0.0))
        sim = Simulator.from_options(airframe=af, seed=4, log_rate_hz=0, battery=bat, params=params)
        sim.run_for(1.0)
        st = snapshot_of(sim.autopilot.status)
        assert st.battery_warning == want
        msg = _decode(to_mavlink_battery_status(_mav(), bat, st.battery_warning))
        assert msg.charge_state == want
        assert msg.battery_remaining == 6
        sim.close()
