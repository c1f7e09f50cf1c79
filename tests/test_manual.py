"""Manual flight: MANUAL_CONTROL sticks in POSCTL and ALTCTL (PX4 semantics), and the RC-loss failsafe.

Every flight runs on the estimator (sensors → EKF), as `mavsitl run` does; the sticks are sent at
25 Hz (QGroundControl's joystick rate). Expected values are computed from the parameters with the
PX4 stick shaping: deadzone MPC_HOLD_DZ rescaled, then expo (1 − e)·x + e·x³.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavsitl.autopilot.autopilot import FlightMode, expo_deadzone
from mavsitl.engine.simulator import Simulator
from mavsitl.physics.airframe import BodyDrag, load_airframe

STICK_PERIOD_TICKS = 10  # 25 Hz at the 250 Hz tick


def _tilt_deg(q) -> float:
    """Angle between body z and the vertical."""
    return math.degrees(math.acos(min(1.0, 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]))))


def _yaw(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class Pilot:
    """A simulator with a stick stream; ``sticks`` is what the joystick holds now."""

    def __init__(
        self, *, params=None, airborne_alt_m: float | None = 10.0, seed: int = 3, truth: bool = False
    ) -> None:
        base = {"MIS_TAKEOFF_ALT": airborne_alt_m or 2.5}
        # Without aerodynamic drag: these tests measure the stick mapping against PX4's parameters,
        # and a drag the velocity loop's integrator takes seconds to cancel would blur every figure.
        iris = dataclasses.replace(load_airframe("iris"), drag=BodyDrag())
        self.sim = Simulator.from_options(
            airframe=iris, seed=seed, log_rate_hz=0, truth=truth, params=base | (params or {})
        )
        self.ap = self.sim.autopilot
        self.sticks = {"pitch": 0.0, "roll": 0.0, "throttle": 0.5, "yaw": 0.0}
        self.streaming = True
        self.samples: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.sim.on_step.append(self._hook)
        self.sim.run(until_us=3_000_000)
        if airborne_alt_m is not None:
            assert self.ap.arm().accepted and self.ap.takeoff().accepted
            self.sim.run(predicate=lambda s: self.ap.mode is FlightMode.AUTO_LOITER, max_us=40_000_000)

    def _hook(self, s) -> None:
        if self.streaming and s.ticks % STICK_PERIOD_TICKS == 0:
            ok, why = self.ap.manual_control(**self.sticks)
            assert ok, why
        v = s.vehicle
        self.samples.append(
            (s.t_s, v.p_ned_m.copy(), v.v_ned_m_s.copy(), v.q_nb_wxyz.copy(), v.w_frd_rad_s.copy())
        )

    def fly(self, seconds: float, **sticks) -> tuple[float, float]:
        """Hold these sticks for ``seconds``; returns the (start, end) simulated times."""
        self.sticks.update(sticks)
        t0 = self.sim.t_s
        self.sim.run_for(seconds)
        return t0, self.sim.t_s

    def window(self, t0: float, t1: float):
        rows = [r for r in self.samples if t0 <= r[0] <= t1]
        t, p, v, q, w = (np.array(c) for c in zip(*rows, strict=True))
        return t, p, v, q, w


@pytest.fixture(scope="module")
def posctl():
    """One POSCTL flight: centred, full forward, centred, full throttle up, half yaw right."""
    pl = Pilot()
    pl.sim.run_for(0.1)  # the stream runs before the switch, as QGC's joystick does
    assert pl.ap.set_mode("POSCTL").accepted
    phases = {
        "centred": pl.fly(10.0),
        "forward": pl.fly(6.0, pitch=1.0),
        "released": pl.fly(12.0, pitch=0.0),
        "climb": pl.fly(4.0, throttle=1.0),
        "settle": pl.fly(3.0, throttle=0.5),
        "yaw": pl.fly(4.0, yaw=0.5),
        "yaw_released": pl.fly(4.0, yaw=0.0),
    }
    return pl, phases


def test_stick_shaping_is_px4s_expo_deadzone():
    # Full deflection is full; the deadzone is rescaled; half stick: x = (0.5 − 0.1)/0.9, then expo.
    assert expo_deadzone(1.0, 0.6, 0.1) == 1.0 and expo_deadzone(-1.0, 0.6, 0.1) == -1.0
    assert expo_deadzone(0.09, 0.6, 0.1) == 0.0
    x = 0.4 / 0.9
    assert expo_deadzone(0.5, 0.6, 0.1) == pytest.approx(0.4 * x + 0.6 * x**3, rel=1e-12)
    assert expo_deadzone(-0.5, 0.0, 0.0) == -0.5


def test_centred_sticks_hold_position_and_altitude(posctl):
    pl, ph = posctl
    t0, t1 = ph["centred"]
    _, p, v, _, _ = pl.window(t0 + 1.0, t1)
    # Hold where the vehicle was when POSCTL was entered (the takeoff point, 10 m up), within the
    # estimator's position error.
    assert np.hypot(p[:, 0] - p[0, 0], p[:, 1] - p[0, 1]).max() <= 0.3
    assert np.abs(p[:, 2] - (-10.0)).max() <= 0.3
    assert np.linalg.norm(v, axis=1).max() <= 0.3


def test_stick_forward_at_heading_0_flies_north_at_mpc_vel_manual(posctl):
    pl, ph = posctl
    p_ = pl.ap.params
    v_max, acc = p_.get("MPC_VEL_MANUAL"), p_.get("MPC_ACC_HOR_MAX")
    t0, t1 = ph["forward"]
    _, _, _, q0, _ = pl.window(t0 - 0.1, t0)
    assert abs(math.degrees(_yaw(q0[-1]))) < 2.0  # heading north
    # Accelerating: the reference slews at MPC_ACC_HOR_MAX; the vehicle follows it with a lag.
    t, _, v, _, _ = pl.window(t0 + 0.5, t0 + 1.5)
    slope = np.polyfit(t, v[:, 0], 1)[0]
    assert slope == pytest.approx(acc, rel=0.06)
    # At speed: north at MPC_VEL_MANUAL (the velocity integrator's overshoot from the ramp < 2.5 %),
    # nothing east, level flight.
    _, p, v, _, _ = pl.window(t0 + 3.5, t1)
    assert np.abs(v[:, 0] - v_max).max() <= 0.025 * v_max
    assert np.abs(v[:, 1]).max() <= 0.15
    assert np.abs(p[:, 2] - (-10.0)).max() <= 0.4


def test_released_sticks_brake_and_hold_the_stopping_point(posctl):
    pl, ph = posctl
    acc = pl.ap.params.get("MPC_ACC_HOR_MAX")
    t0, t1 = ph["released"]
    _, p_rel, v_rel, _, _ = pl.window(t0 - 0.05, t0)
    _, p, v, _, _ = pl.window(t1 - 6.0, t1)
    # Braking at MPC_ACC_HOR_MAX from v: v²/(2a) of the reference, plus the vehicle's lag behind it.
    d_brake = v_rel[-1, 0] ** 2 / (2 * acc)
    travelled = p[0, 0] - p_rel[-1, 0]
    assert d_brake <= travelled <= d_brake + 0.25 * v_rel[-1, 0]
    assert np.hypot(p[:, 0] - p[:, 0].mean(), p[:, 1] - p[:, 1].mean()).max() <= 0.25
    assert np.linalg.norm(v[:, :2], axis=1).max() <= 0.2


def test_throttle_up_climbs_at_mpc_z_vel_max_up(posctl):
    pl, ph = posctl
    t0, t1 = ph["climb"]
    _, _, v, _, _ = pl.window(t0 + 1.5, t1)
    assert -v[:, 2] == pytest.approx(np.full(len(v), pl.ap.params.get("MPC_Z_VEL_MAX_UP")), abs=0.08)
    # Throttle back to the centre: the new altitude is held.
    s0, s1 = ph["settle"]
    _, p, v, _, _ = pl.window(s1 - 1.0, s1)
    assert np.abs(v[:, 2]).max() <= 0.1
    assert np.ptp(p[:, 2]) <= 0.1


def test_yaw_stick_commands_a_yaw_rate_then_holds_the_heading(posctl):
    pl, ph = posctl
    p_ = pl.ap.params
    expected = expo_deadzone(0.5, p_.get("MPC_YAW_EXPO"), p_.get("MPC_HOLD_DZ")) * p_.get("MPC_MAN_Y_MAX")
    t0, t1 = ph["yaw"]
    t, _, _, q, _ = pl.window(t0 + 1.5, t1)
    rate = math.degrees(np.polyfit(t, np.unwrap([_yaw(x) for x in q]), 1)[0])
    # ≈ 34.6 °/s; measured +2.7 %: the yaw-rate loop's I tail after the step (+3.4 % at 2 s on iris,
    # decaying over seconds; its exact shape is pinned by test_control's rate-step test).
    assert rate == pytest.approx(expected, rel=0.05)
    r0, r1 = ph["yaw_released"]
    _, _, _, q, _ = pl.window(r0 + 1.5, r1)
    yaws = np.degrees(np.unwrap([_yaw(x) for x in q]))
    assert np.ptp(yaws) <= 0.5


@pytest.mark.parametrize("stick", [0.5, -1.0])
def test_altctl_tilt_is_the_stick_fraction_of_mpc_man_tilt_max(stick):
    # On ground truth: the estimator's attitude error while accelerating sideways (≈ 0.3°) is not
    # what this checks.
    pl = Pilot(truth=True)
    pl.sim.run_for(0.1)
    assert pl.ap.set_mode("ALTCTL").accepted
    pl.fly(2.0)
    t0, _ = pl.fly(2.0, roll=stick)  # roll: right (east at heading 0) for +
    p_ = pl.ap.params
    frac = expo_deadzone(stick, p_.get("MPC_XY_MAN_EXPO"), p_.get("MPC_HOLD_DZ"))
    expected = abs(frac) * p_.get("MPC_MAN_TILT_MAX")
    _, p, v, q, _ = pl.window(t0 + 1.0, t0 + 2.0)  # after the altitude loop's transient
    tilts = np.array([_tilt_deg(x) for x in q])
    # The altitude loop's share of the vertical force moves the tilt by up to ~0.1° (PX4's ALTCTL has
    # the same: the tilt comes from the wanted force, not from an angle).
    assert tilts == pytest.approx(np.full(len(tilts), expected), abs=0.15)
    assert np.sign(v[-1, 1]) == np.sign(stick) and abs(v[-1, 0]) < 0.1 * abs(v[-1, 1])
    assert np.abs(p[:, 2] - (-10.0)).max() <= 0.3  # altitude held with the throttle centred


def test_altctl_centred_sticks_level_without_position_hold():
    pl = Pilot()
    pl.sim.run_for(0.1)
    assert pl.ap.set_mode("ALTCTL").accepted
    pl.fly(2.0, pitch=1.0)
    t0, t1 = pl.fly(4.0, pitch=0.0)
    _, p, v, q, _ = pl.window(t0 + 1.0, t1)
    assert max(_tilt_deg(x) for x in q) <= 1.0
    # Coasting: ALTCTL does not brake (only the airframe's drag does) — unlike POSCTL.
    assert v[:, 0].min() > 3.0
    assert np.abs(p[:, 2] - (-10.0)).max() <= 0.3


def test_manual_takeoff_and_landing_on_the_sticks():
    pl = Pilot(airborne_alt_m=None)
    ap = pl.ap
    assert ap.set_mode("POSCTL").accepted and ap.arm().accepted
    pl.fly(1.0)  # throttle centred on the ground: idle, no takeoff
    assert ap.landed and pl.sim.vehicle.on_ground
    pl.fly(3.0, throttle=1.0)
    assert not ap.landed and -pl.sim.vehicle.p_ned_m[2] > 4.0
    assert "Takeoff detected" in [e.text for e in ap.events]
    pl.fly(2.0, throttle=0.5)
    pl.fly(12.0, throttle=0.0)  # full descent, MPC_Z_VEL_MAX_DN, until the ground
    texts = [e.text for e in ap.events]
    assert "Landing detected" in texts and ap.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    pl.fly(2.5, throttle=0.0)
    assert not ap.armed and "Disarmed by landing" in [e.text for e in ap.events]


@pytest.mark.parametrize(("act", "mode"), [(2, FlightMode.AUTO_RTL), (1, FlightMode.AUTO_LOITER)])
def test_stick_timeout_triggers_the_rc_loss_failsafe(act, mode):
    pl = Pilot(params={"NAV_RCL_ACT": act, "RTL_RETURN_ALT": 12.0})
    ap = pl.ap
    pl.sim.run_for(0.1)
    assert ap.set_mode("POSCTL").accepted
    pl.fly(1.0, pitch=0.5)
    assert ap.status.manual_input
    pl.streaming = False
    t_last = ap._sticks.t_us
    pl.sim.run(predicate=lambda s: ap.mode is not FlightMode.POSCTL, max_us=pl.sim.t_us + 2_000_000)
    # The first tick more than COM_RC_LOSS_T (0.5 s) after the last stick message.
    assert 500_000 < ap.t_us - t_last <= 504_000
    assert ap.mode is mode and not ap.status.manual_input
    ev = [e for e in ap.pop_events() if e.text.startswith("Manual control lost")]
    assert ev[-1].text == f"Manual control lost: failsafe {mode.px4_name}"
    assert ev[-1].severity == mavlink.MAV_SEVERITY_CRITICAL
    # A manual mode is refused while the sticks are gone; they come back and it is accepted again.
    ok, why = ap.set_mode("POSCTL")
    assert not ok and why == "Switching to POSCTL denied: manual control lost"
    assert ap.manual_control(pitch=0.0, roll=0.0, throttle=0.5, yaw=0.0).accepted
    assert "Manual control regained" in [e.text for e in ap.pop_events()]
    assert ap.set_mode("POSCTL").accepted


def test_bad_stick_values_are_refused_with_the_axis_named():
    sim = Simulator.from_options(airframe="iris", seed=1, log_rate_hz=0)
    ap = sim.autopilot
    assert ap.manual_control(pitch=0.0, roll=0.0, throttle=1.2, yaw=0.0) == (
        False,
        "Manual control denied: throttle = 1.2 outside [0, 1]",
    )
    ok, why = ap.manual_control(pitch=math.nan, roll=0.0, throttle=0.5, yaw=0.0)
    assert not ok and why == "Manual control denied: pitch = nan outside [-1, 1]"
    assert ap._sticks is None


@pytest.mark.parametrize("override", [1, 0])
def test_sticks_moved_in_hold_take_over_in_posctl(override):
    pl = Pilot(params={"COM_RC_OVERRIDE": override})
    ap = pl.ap
    assert ap.mode is FlightMode.AUTO_LOITER  # the sticks stream (centred) since the start
    pl.fly(1.0, pitch=0.29, yaw=-0.29)  # inside COM_RC_STICK_OV (30 %)
    assert ap.mode is FlightMode.AUTO_LOITER
    pl.fly(3.0, pitch=0.6, yaw=0.0)
    if override:
        assert ap.mode is FlightMode.POSCTL
        assert "Pilot took over position control using sticks" in [e.text for e in ap.events]
        shaped = expo_deadzone(0.6, ap.params.get("MPC_XY_MAN_EXPO"), ap.params.get("MPC_HOLD_DZ"))
        assert pl.sim.vehicle.v_ned_m_s[0] == pytest.approx(
            shaped * ap.params.get("MPC_VEL_MANUAL"), rel=0.05
        )
    else:
        assert ap.mode is FlightMode.AUTO_LOITER
        assert np.linalg.norm(pl.sim.vehicle.v_ned_m_s) < 0.3
