"""A motor dies in a 10 m hover: PX4's failure detector finds it, the allocation is solved again
without it and the failsafe acts (a hexa or an octa lands under control; a quad terminates).

The fault is the engine's (``motor:off``: the motor gets no power), so the autopilot sees it only
through its ESC telemetry, as PX4 would: the motor's current falls below FD_ACT_MOT_C2T × its command.
Detection must come within FD_ACT_MOT_TOUT (100 ms) plus DETECT_MARGIN_S: the current decays within
the motor's electrical time constant (L is not modelled: within one 1 ms physics step), so the margin
is the 4 ms tick on which the check runs, with room for one more.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavsitl.autopilot.allocation import Allocator
from mavsitl.engine.faults import FaultSpec
from mavsitl.engine.simulator import Simulator
from mavsitl.physics.airframe import load_airframe

FD_TOUT_S = 0.100  # PX4's FD_ACT_MOT_TOUT
DETECT_MARGIN_S = 0.012
MAX_TILT_DEG = 20.0  # after the failure (measured: 8.7° hexa_x, 6.3° octa_x)
MAX_DRIFT_M = 1.5  # horizontal, failure to touchdown (measured: 0.44 m hexa_x, 0.03 m octa_x)
MAX_TOUCHDOWN_M_S = 1.0  # PX4's MPC_LAND_SPEED is 0.7 m/s; the presets' crash speed is 3 m/s


def _tilt_deg(q) -> float:
    return math.degrees(math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)))))


def _hover(airframe: str, level: str | None = None, params: dict | None = None) -> Simulator:
    sim = Simulator.from_options(airframe=airframe, level=level, seed=4, log_rate_hz=0, params=params)
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff(10.0).accepted and ap.arm().accepted
    sim.run(predicate=lambda s: ap.mode.px4_name == "AUTO.LOITER", max_us=sim.t_us + 30_000_000)
    sim.run_for(3.0)
    ap.pop_events()
    return sim


class _Watch:
    """Events with their times, the worst tilt and the touchdowns from the failure on."""

    def __init__(self, sim: Simulator, t0_s: float) -> None:
        self.sim, self.t0_s = sim, t0_s
        self.events, self.tilt_max_deg, self.p0 = [], 0.0, sim.vehicle.p_ned_m.copy()
        self.n_contacts = len(sim.vehicle.events)
        sim.on_step.append(self)

    def __call__(self, sim: Simulator) -> None:
        self.events += sim.autopilot.pop_events()
        if sim.t_s >= self.t0_s:
            self.tilt_max_deg = max(self.tilt_max_deg, _tilt_deg(sim.vehicle.q_nb_wxyz))

    def first(self, text: str):
        hits = [e for e in self.events if e.text == text]
        assert hits, f"no {text!r} in {[e.text for e in self.events]}"
        return hits[0]

    def after_s(self, text: str) -> float:
        return self.first(text).t_us * 1e-6 - self.t0_s


@pytest.mark.parametrize("airframe", ["hexa_x", "octa_x"])
def test_one_motor_off_is_detected_the_allocation_resolved_and_the_vehicle_lands(airframe):
    sim = _hover(airframe)
    ap, v = sim.autopilot, sim.vehicle
    t0 = sim.t_s + 0.1
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=1, start_s=t0))
    w = _Watch(sim, t0)
    sim.run(predicate=lambda s: not ap.armed, max_us=sim.t_us + 40_000_000)

    detect_s = w.after_s("Motor failure: Motor 1 undercurrent detected")
    assert FD_TOUT_S <= detect_s <= FD_TOUT_S + DETECT_MARGIN_S
    assert w.first("Failsafe activated: switching to Land").t_us * 1e-6 - t0 == pytest.approx(detect_s)
    assert w.first("Mode AUTO.LAND").t_us * 1e-6 - t0 == pytest.approx(detect_s)
    # Only motor 1: the others, braked by the new allocation, are not taken for dead ones.
    assert [e.text for e in w.events if e.text.startswith("Motor failure")] == [
        "Motor failure: Motor 1 undercurrent detected"]
    contacts = v.events[w.n_contacts:]
    assert contacts and not any(c.crashed for c in contacts)
    touchdown = contacts[0].speed_m_s
    assert touchdown < MAX_TOUCHDOWN_M_S < sim.airframe.ground.crash_speed_m_s
    assert w.tilt_max_deg < MAX_TILT_DEG
    drift = float(np.linalg.norm(v.p_ned_m[:2] - w.p0[:2]))
    assert drift < MAX_DRIFT_M
    assert w.first("Disarmed by landing")
    print(f"{airframe}: detected {detect_s * 1e3:.0f} ms, touchdown {touchdown:.2f} m/s, "
          f"tilt {w.tilt_max_deg:.1f} deg, drift {drift:.2f} m")


def test_a_quad_reports_the_failure_and_terminates():
    """Three rotors cannot hold yaw: PX4 (mainline) has no controller for it; terminate is the default."""
    sim = _hover("quad_x")
    ap = sim.autopilot
    t0 = sim.t_s + 0.1
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=1, start_s=t0))
    w = _Watch(sim, t0)
    outputs = []
    sim.on_step.append(lambda s: outputs.append((s.t_s - t0, s.u.copy())))
    sim.run_for(0.5)
    detect_s = w.after_s("Motor failure: Motor 1 undercurrent detected")
    assert FD_TOUT_S <= detect_s <= FD_TOUT_S + DETECT_MARGIN_S
    texts = ("Failsafe activated: switching to Terminate", "Failsafe activated", "Flight termination active")
    for text in texts:
        assert w.after_s(text) == pytest.approx(detect_s)
    # Every output 0 from the detection tick on.
    assert all(not u.any() for t, u in outputs if t >= detect_s - 1e-9)
    assert any(u.any() for t, u in outputs if t < detect_s - 1e-9)
    st = ap.status
    assert st.flight_terminated and st.motor_failure_mask == 0b1


def test_warning_only_keeps_the_mode_and_the_re_solved_allocation_holds_the_hexa():
    """COM_ACT_FAIL_ACT 0 (PX4's default): reported, allocation re-solved, and the hexa holds its position."""
    sim = _hover("hexa_x", params={"COM_ACT_FAIL_ACT": 0})
    ap, v = sim.autopilot, sim.vehicle
    t0 = sim.t_s + 0.1
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=1, start_s=t0))
    w = _Watch(sim, t0)
    sim.run_for(8.0)
    assert w.first("Motor failure: Motor 1 undercurrent detected")
    assert not any(e.text.startswith("Failsafe") for e in w.events)
    assert ap.mode.px4_name == "AUTO.LOITER"
    assert sim.autopilot.controller.allocator.failed_rotors == (int(sim.airframe.channel_map[0]),)
    assert float(np.linalg.norm(v.p_ned_m - w.p0)) < MAX_DRIFT_M and w.tilt_max_deg < MAX_TILT_DEG


def test_detection_disabled_with_fd_act_en_0():
    sim = _hover("hexa_x", params={"FD_ACT_EN": 0})
    t0 = sim.t_s + 0.1
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=1, start_s=t0))
    w = _Watch(sim, t0)
    sim.run_for(1.0)
    assert not any(e.text.startswith(("Motor failure", "Failsafe")) for e in w.events)


def test_at_mavsimple_the_rotor_speed_is_watched_instead_of_the_current():
    """No motor electrics at MavSimple: a rotor below half its commanded speed for FD_ACT_MOT_TOUT.
    The off rotor spins down through the lag τ: below half after τ·ln 2 at the latest."""
    af = load_airframe("hexa_x")
    tau_s = af.motor.lag_time_constant_s
    sim = _hover("hexa_x", level="simple")
    t0 = sim.t_s + 0.1
    sim.inject_fault(FaultSpec(unit="motor", kind="off", instance=1, start_s=t0))
    w = _Watch(sim, t0)
    sim.run_for(1.0)
    detect_s = w.after_s("Motor failure: Motor 1 speed below its command detected")
    assert FD_TOUT_S <= detect_s <= FD_TOUT_S + tau_s * math.log(2.0) + DETECT_MARGIN_S
    assert sim.autopilot.mode.px4_name == "AUTO.LAND"


@pytest.mark.parametrize("airframe", ["hexa_x", "octa_x"])
def test_the_re_solved_allocation_gives_the_wrench_without_the_failed_rotor(airframe):
    """Thrust, roll and pitch exactly, the failed rotor at 0; yaw too where the rest can balance it (the
    octa), given up first where it cannot (the PNPNPN hexa balances yaw only at the edge of its range)."""
    af = load_airframe(airframe)
    alloc = Allocator(af)
    failed = int(af.channel_map[0])
    alloc.set_failed_rotors([failed])
    wrench = np.array([0.3 * alloc.max_thrust_N, 0.02, -0.01, 0.0])
    u = alloc.wrench_to_commands(wrench)
    assert u[0] == 0.0 and alloc._om2[failed] == 0.0
    got = alloc.A @ alloc._om2
    np.testing.assert_allclose(got[0:3], wrench[0:3], rtol=1e-9, atol=1e-12)
    if airframe == "octa_x":
        assert alloc.last_code == 0 and abs(got[3]) < 1e-12
    else:
        assert alloc.last_code == 1  # yaw reduced, nothing else
    alloc.set_failed_rotors(())
    assert alloc.wrench_to_commands(wrench)[0] > 0.0 and alloc.last_code == 0
