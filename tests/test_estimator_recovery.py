"""The estimate recovers: PX4 EKF2's resets after a bounded time of rejected innovations (issue 15, 2).

Each flight is in process at --speed max (no sockets, no processes). Faults are injected between the
sensors and the autopilot by wrapping the autopilot's update: the sensors themselves stay untouched.

Times are PX4's (mavsitl.autopilot.estimator): a GPS position rejected alone is reset after
2 × RESET_TIMEOUT_MAX_US = 14 s, the barometer after HGT_FUSION_TIMEOUT_MAX_US = 5 s, a vertical
inertial runaway after BAD_ACC_RESET_DELAY_US = 0.5 s, GPS position and velocity together after 7 s.
A timeout is checked at each sample of its sensor, so it fires within one sample period (GPS 0.2 s,
baro 0.02 s at the defaults) after the time, counted from the last accepted sample before the fault.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavsitl.autopilot.autopilot import FlightMode
from mavsitl.autopilot.estimator import (
    BAD_ACC_RESET_DELAY_US,
    EKF_GPS_GLITCH,
    EKF_POS_HORIZ_ABS,
    HGT_FUSION_TIMEOUT_MAX_US,
    RESET_TIMEOUT_MAX_US,
)
from mavsitl.autopilot.params import (
    DERIVED_P_BAND,
    AutopilotParams,
    ParamError,
    ParameterStore,
    default_params,
)
from mavsitl.engine.faults import FaultSpec
from mavsitl.engine.simulator import Simulator
from mavsitl.link.params import ParamServer
from mavsitl.physics.airframe import load_airframe, preset_names

GPS_PERIOD_US = 200_000  # the GPS sample period (5 Hz default): a GPS timeout fires within one
BARO_PERIOD_US = 100_000  # generous bound on the baro sample period
# The estimate's error in a steady hover is a few decimetres (EKF2_GPS_P_NOISE 0.5 m white, 0.3 m drift):
# 2 m is four times the GPS noise.
EST_TOL_M = 2.0


class Faults:
    """Shift the GPS position or the barometric altitude the autopilot receives (sensors unchanged)."""

    def __init__(self, sim: Simulator) -> None:
        self.gps_north_m = 0.0
        self.baro_up_m = 0.0
        ap = sim.autopilot
        self._update = ap.update
        # Degrees of latitude per metre on a sphere: within 1 % of WGS-84, 0.5 m in 50 m.
        self._dlat_per_m = math.degrees(1.0 / 6_371_000.0)
        ap.update = self._faulty_update

    def _faulty_update(self, t_us, readings, truth=None, **inputs):
        gps, baro = readings.gps, readings.baro
        if gps is not None and self.gps_north_m:
            gps = dataclasses.replace(gps, lat_deg=gps.lat_deg + self.gps_north_m * self._dlat_per_m)
        if baro is not None and self.baro_up_m:
            baro = dataclasses.replace(baro, pressure_alt_m=baro.pressure_alt_m + self.baro_up_m)
        if gps is not readings.gps or baro is not readings.baro:
            readings = dataclasses.replace(readings, gps=gps, baro=baro)
        return self._update(t_us, readings, truth, **inputs)  # the battery and ESC readings, unchanged


def _breaks_its_propellers_in_a_crash(sim: Simulator) -> None:
    """The impacts below are tens of m/s: the propellers break (all of them lost, from the crash on),
    so the vehicle stays where it fell whatever the autopilot commands; with them intact it flies off
    again on the wrong estimate, which is not what these tests are about. The failure detector is off in
    these flights (FD_ACT_EN 0) for the same reason."""
    def hook(s):
        if s.vehicle.crashed:
            s.inject_fault(FaultSpec(unit="motor", kind="prop_lost", instance=0, start_s=s.t_s))
            s.on_step.remove(hook)

    sim.on_step.append(hook)


def _hover(alt_m: float = 10.0, airframe: str = "pelican", params=None) -> Simulator:
    sim = Simulator.from_options(airframe=airframe, seed=11, log_rate_hz=0,
                                 params={"MIS_TAKEOFF_ALT": alt_m, "MPC_TKO_SPEED": 3.0, **(params or {})})
    ap = sim.autopilot
    sim.run(until_us=3_000_000)
    assert ap.arm().accepted and ap.takeoff().accepted
    sim.run(predicate=lambda s: ap.mode is FlightMode.AUTO_LOITER, max_us=30_000_000)
    sim.run_for(3.0)
    return sim


def _event_times(ap, prefix: str) -> list[int]:
    return [e.t_us for e in ap.events if e.text.startswith(prefix)]


def _est_error_m(sim) -> float:
    return float(np.linalg.norm(sim.autopilot.estimate.p_ned_m - sim.vehicle.p_ned_m))


def _land_and_disarm(sim, max_s: float = 40.0) -> None:
    ap = sim.autopilot
    assert ap.land().accepted
    sim.run(predicate=lambda s: not ap.armed, max_us=sim.t_us + int(max_s * 1e6))
    assert "Disarmed by landing" in [e.text for e in ap.events]
    assert sim.vehicle.on_ground


def test_gps_jump_of_50_m_is_rejected_then_reset_after_14_s_and_back():
    sim = _hover()
    ap = sim.autopilot
    faults = Faults(sim)
    hold_ned = sim.vehicle.p_ned_m.copy()
    t_jump = sim.t_us
    faults.gps_north_m = 50.0
    # The jump alone is rejected: the estimate keeps to the truth on the GPS velocity, and no failsafe
    # (the velocity still aids, so the position stays valid).
    worst = 0.0

    def watch(s):
        nonlocal worst
        if s.t_us < t_jump + 2 * RESET_TIMEOUT_MAX_US - GPS_PERIOD_US:
            worst = max(worst, _est_error_m(s))

    sim.on_step.append(watch)
    sim.run_for(2 * RESET_TIMEOUT_MAX_US * 1e-6 - 1.0)
    assert worst <= EST_TOL_M
    assert ap.status.estimator_flags & EKF_GPS_GLITCH
    assert ap.status.estimator_flags & EKF_POS_HORIZ_ABS
    assert not _event_times(ap, "Failsafe")
    sim.run_for(1.5)
    resets = _event_times(ap, "GPS fusion timeout - reset to GPS")
    assert len(resets) == 1
    assert 0 <= resets[0] - (t_jump + 2 * RESET_TIMEOUT_MAX_US) <= GPS_PERIOD_US
    # Reset to the measurement: the estimate is where the GPS says, 50 m north of the truth.
    err = ap.estimate.p_ned_m[:2] - sim.vehicle.p_ned_m[:2]
    assert err[0] == pytest.approx(50.0, abs=EST_TOL_M) and abs(err[1]) <= EST_TOL_M
    assert not ap.status.estimator_flags & EKF_GPS_GLITCH
    # The glitch ends: the GPS is right again, rejected as a jump of 50 m, reset 14 s later.
    sim.run_for(3.0)
    t_back = sim.t_us
    faults.gps_north_m = 0.0
    sim.run_for(2 * RESET_TIMEOUT_MAX_US * 1e-6 + 1.0)
    resets = _event_times(ap, "GPS fusion timeout - reset to GPS")
    assert len(resets) == 2
    assert 0 <= resets[1] - (t_back + 2 * RESET_TIMEOUT_MAX_US) <= GPS_PERIOD_US
    assert _est_error_m(sim) <= EST_TOL_M
    # It holds where it was before the glitch, and lands there.
    sim.run_for(10.0)
    assert np.hypot(*(sim.vehicle.p_ned_m[:2] - hold_ned[:2])) <= EST_TOL_M
    _land_and_disarm(sim)
    assert np.hypot(*(sim.vehicle.p_ned_m[:2] - hold_ned[:2])) <= EST_TOL_M


def test_baro_step_of_20_m_reset_after_5_s_and_flight_unaffected():
    sim = _hover()
    ap = sim.autopilot
    faults = Faults(sim)
    hold_ned = sim.vehicle.p_ned_m.copy()
    t_step = sim.t_us
    faults.baro_up_m = 20.0
    worst = 0.0

    def watch(s):
        nonlocal worst
        worst = max(worst, abs(s.autopilot.estimate.p_ned_m[2] - s.vehicle.p_ned_m[2]))

    sim.on_step.append(watch)
    sim.run_for(HGT_FUSION_TIMEOUT_MAX_US * 1e-6 + 1.0)
    resets = _event_times(ap, "baro hgt timeout - reset baro offset to gps hgt")
    assert len(resets) == 1
    assert 0 <= resets[0] - (t_step + HGT_FUSION_TIMEOUT_MAX_US) <= BARO_PERIOD_US
    assert not _event_times(ap, "bad vertical accel")
    # The GPS height kept the estimate, and once re-referenced the barometer is fused again.
    sim.run_for(2.0)
    assert worst <= 1.0  # GPS vertical noise 1.5 × 0.5 m, and the baro noise 0.3 m
    assert ap.ekf.innovation_ratios["baro"] <= 1.0
    assert "baro" not in ap.ekf.rejecting()
    assert abs(sim.vehicle.p_ned_m[2] - hold_ned[2]) <= 1.0
    _land_and_disarm(sim)
    assert np.hypot(*(sim.vehicle.p_ned_m[:2] - hold_ned[:2])) <= EST_TOL_M


@pytest.mark.parametrize("name", ["MSL_ROLLRATE_P", "MSL_PITCHRATE_P"])
def test_rate_gain_out_of_its_stable_range_is_refused(name):
    sim = Simulator.from_options(airframe="pelican", seed=1, log_rate_hz=0)
    store = sim.autopilot.params
    before = store.get(name)
    for bad in (2.5, 0.0, 36.0, 500.0):
        with pytest.raises(ParamError, match="out of range"):
            store.set(name, bad)
        assert store.get(name) == before


@pytest.mark.parametrize("airframe", ["pelican", "iris"])
@pytest.mark.parametrize("end", [0, 1])  # the ends of MSL_ROLLRATE_P's range (0.4 and 1.4 × the default)
def test_rate_gain_at_the_ends_of_its_range_flies_and_lands(airframe, end):
    sim = _hover(airframe=airframe)
    ap = sim.autopilot
    gain = ap.params.range_of("MSL_ROLLRATE_P")[end]
    hold_ned = sim.vehicle.p_ned_m.copy()
    # The 2.5 1/s is refused (the value kept), as PX4 refuses a PARAM_SET out of range.
    with pytest.raises(ParamError):
        ap.params.set("MSL_ROLLRATE_P", 2.5)
    ap.params.set("MSL_ROLLRATE_P", gain)
    ap.params.set("MSL_PITCHRATE_P", gain)
    w = []
    sim.on_step.append(lambda s: w.append(s.vehicle.w_frd_rad_s[:2].copy()))
    sim.run_for(6.0)
    # A limit cycle (2.5 1/s: ±70° of roll) has rate amplitudes of rad/s; a hover 0.01–0.05 rad/s rms.
    assert np.sqrt(np.mean(np.square(w))) <= 0.1
    assert _est_error_m(sim) <= EST_TOL_M
    _land_and_disarm(sim)
    assert np.hypot(*(sim.vehicle.p_ned_m[:2] - hold_ned[:2])) <= EST_TOL_M
    assert _est_error_m(sim) <= EST_TOL_M


def test_tumble_at_60_m_estimate_reset_lands_and_disarms():
    """The issue's flight: body rates at the limit for 2.5 s at 60 m, and the vehicle hits the ground
    (here forced: zero thrust until the impact, then AUTO.LAND). The ground contact stops it without
    an acceleration the IMU could see, so the estimate keeps the fall's vertical velocity: PX4's
    bad-vertical-accel reset (0.5 s) puts the height back on the baro. The feet settling flat is seen
    by the gyro, so the tilt and with it the horizontal estimate hold: no GPS reset and no failsafe
    (when the ground snapped the tilt unseen, the horizontal estimate diverged too: the GPS reset
    after 7 s, the local-position failsafe after 5 s). It lands and disarms."""
    sim = _hover(alt_m=60.0, params={"MPC_TKO_SPEED": 5.0, "FD_ACT_EN": 0})
    _breaks_its_propellers_in_a_crash(sim)
    ap = sim.autopilot
    sim.run(predicate=lambda s: -s.vehicle.p_ned_m[2] > 59.5, max_us=sim.t_us + 30_000_000)
    limits = ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX")
    w_max = [math.radians(ap.params.get(n)) for n in limits]
    t_end = sim.t_us + 2_500_000

    def stream(s):
        if s.ticks % 5 == 0 and not s.vehicle.crashed:
            ap.set_offboard_rates(w_max if s.t_us < t_end else (0.0, 0.0, 0.0), 0.0)

    sim.on_step.append(stream)
    sim.run_for(0.05)
    assert ap.set_mode("OFFBOARD").accepted
    sim.run(predicate=lambda s: s.vehicle.crashed, max_us=sim.t_us + 15_000_000)
    t_impact = sim.t_us
    assert ap.set_mode("AUTO.LAND").accepted
    # The last GPS sample accepted before the first horizontal reset: PX4's timeouts count from it.
    last_aided_us = [0]

    def watch(s):
        ekf = ap.ekf
        if ekf.reset_count_xy == 0:
            last_aided_us[0] = max(ekf.t_hor_pos_fuse_us, ekf.t_hor_vel_fuse_us)

    sim.on_step.append(watch)
    sim.run(predicate=lambda s: not ap.armed, max_us=t_impact + 40_000_000)
    # Bounded: every reset comes PX4's timeout after the divergence, not never.
    vert = _event_times(ap, "bad vertical accel - reset to baro")
    assert vert and 0 <= vert[0] - t_impact <= BAD_ACC_RESET_DELAY_US + GPS_PERIOD_US + BARO_PERIOD_US
    assert _event_times(ap, "GPS fusion timeout - reset to GPS") == []
    assert _event_times(ap, "Failsafe activated") == []
    # The GPS kept being fused up to the disarm: the horizontal estimate never left it.
    assert last_aided_us[0] >= sim.t_us - 2 * GPS_PERIOD_US
    disarm = _event_times(ap, "Disarmed by landing")
    # The vertical reset, the land detector (0.3 s) and COM_DISARM_LAND (2 s): measured 2.9 s.
    assert disarm and (disarm[0] - t_impact) * 1e-6 <= 4.0
    assert sim.vehicle.on_ground
    assert _est_error_m(sim) <= EST_TOL_M
    # Once disarmed on a good estimate the pre-arm checks pass again.
    sim.run_for(2.0)
    assert ap.prearm_check() == (True, "")


def test_a_diverged_estimate_fails_the_prearm_checks():
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    ap = sim.autopilot
    sim.run(until_us=4_000_000)
    assert ap.prearm_check() == (True, "")
    faults = Faults(sim)
    faults.gps_north_m = 50.0
    sim.run_for(1.5)
    ok, why = ap.prearm_check()
    assert not ok and "estimate diverged: GPS position innovations rejected" in why
    assert not ap.arm().accepted


# The review's tumble (issue 15, item 2, second review): body rates at MC_*RATE_MAX for 2.5 s with a
# fixed thrust, then the offboard signal is lost (Hold), and the vehicle hits the ground. Before the
# fixes: five GPS resets of 141-367 m and four failsafe activations in 40 s at thrust 0.35, disarmed
# 46 s after the impact, because the reset moved position and velocity only (the tilt stayed tens of
# degrees off, see estimator.TILT_FROM_ACCEL_SIGMA_RAD) and the failsafe had no hysteresis.
MAX_GPS_RESETS = 2
MAX_FAILSAFES = 1
# Impact to disarm: the bad-accel height resets (0.5 s each), the GPS reset (7 s after the last
# accepted sample), the land detector (0.3 s) and COM_DISARM_LAND (2 s): about 10 s; measured 9.6-10.7 s
# (seed 11, thrust 0, 0.35, 0.6, hover), one GPS reset and one failsafe each.
DISARM_AFTER_IMPACT_S = 14.0


@pytest.mark.parametrize("thrust", [0.0, 0.35, 0.6, "hover"])
def test_tumble_into_the_ground_resets_at_most_twice_and_disarms(thrust):
    sim = _hover(alt_m=60.0, params={"MPC_TKO_SPEED": 5.0, "FD_ACT_EN": 0})
    _breaks_its_propellers_in_a_crash(sim)
    ap = sim.autopilot
    if thrust == "hover":
        thrust = ap.controller.hover_thrust_N / ap.controller.max_thrust_N
    limits = ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX")
    w_max = [math.radians(ap.params.get(n)) for n in limits]
    t_end = sim.t_us + 2_500_000

    def stream(s):
        if s.ticks % 5 == 0 and s.t_us < t_end:
            ap.set_offboard_rates(w_max, thrust)

    sim.on_step.append(stream)
    sim.run_for(0.05)
    assert ap.set_mode("OFFBOARD").accepted
    sim.run(predicate=lambda s: s.vehicle.crashed or s.vehicle.on_ground, max_us=sim.t_us + 30_000_000)
    t_impact = sim.t_us
    if not sim.vehicle.crashed:
        # At 0.6 the rotors' thrust brings it out of the tumble: it comes down slowly in Hold (0.09 m/s
        # at contact) instead of falling. Nothing to land from: it rests there, its estimate with it
        # (Hold commands no descent, so neither this land detector nor PX4's confirms a landing).
        assert sim.vehicle.events[-1].speed_m_s < 0.5
        sim.run_for(20.0)
        assert len(_event_times(ap, "GPS fusion timeout - reset to GPS")) <= MAX_GPS_RESETS
        assert len(_event_times(ap, "Failsafe activated")) <= MAX_FAILSAFES
        assert sim.vehicle.on_ground and not sim.vehicle.crashed
        assert _est_error_m(sim) <= EST_TOL_M
        return
    sim.run(predicate=lambda s: not ap.armed, max_us=t_impact + 60_000_000)
    gps = _event_times(ap, "GPS fusion timeout - reset to GPS")
    fs = _event_times(ap, "Failsafe activated")
    disarm = _event_times(ap, "Disarmed by landing")
    assert len(gps) <= MAX_GPS_RESETS, [e.text for e in ap.events]
    assert len(fs) <= MAX_FAILSAFES, [e.text for e in ap.events]
    assert disarm and (disarm[0] - t_impact) * 1e-6 <= DISARM_AFTER_IMPACT_S
    assert sim.vehicle.on_ground
    assert _est_error_m(sim) <= EST_TOL_M


def test_the_failsafe_has_px4s_hysteresis_and_probation():
    """PX4's check_posvel_validity: invalid beyond COM_VEL_FS_EVH only 2.5 × the limit once valid,
    valid again below the limit after a probation grown COM_POS_FS_GAIN-fold while invalid."""
    from mavsitl.autopilot import autopilot as A

    sim = _hover(alt_m=40.0, params={"MPC_TKO_SPEED": 5.0})  # the failsafe's descent outlasts 21 s
    ap = sim.autopilot
    assert ap.local_position_ok() == (True, "")
    evh = ap.params.get("COM_VEL_FS_EVH")
    acc = [0.0]
    real = ap.ekf.accuracy
    ap.ekf.accuracy = lambda: (*real()[:2], acc[0], real()[3])
    acc[0] = 2.0 * evh  # beyond the limit, within 2.5 × it: still valid
    sim.run_for(1.0)
    assert ap.local_position_ok()[0] and not _event_times(ap, "Failsafe")
    acc[0] = 2.6 * evh
    sim.run_for(2.0)  # 2 s invalid: the probation grows to 1 + 10 × 2 = 21 s
    assert not ap.local_position_ok()[0] and len(_event_times(ap, "Failsafe")) == 1
    acc[0] = 0.5 * evh
    t_good = sim.t_us
    sim.run(predicate=lambda s: ap.local_position_ok()[0], max_us=t_good + 40_000_000)
    expected_s = A.POSVEL_PROBATION_MIN_US * 1e-6 + ap.params.get("COM_POS_FS_GAIN") * 2.0
    # 0.1 s: a few ticks of growth either side of the changes (4 ms × COM_POS_FS_GAIN each)
    assert not ap.landed
    assert (sim.t_us - t_good) * 1e-6 == pytest.approx(expected_s, abs=0.1)


def _slow_motor_pelican():
    af = load_airframe("pelican")
    return dataclasses.replace(af, rotor_inertia_kg_m2=2.0 * af.rotor_inertia_kg_m2)


@pytest.mark.parametrize("airframe", [*preset_names(), "slow-motor pelican"])
@pytest.mark.parametrize("level", ["ideal", "simple", "full"])
def test_every_airframe_accepts_its_own_derived_defaults(airframe, level):
    af = _slow_motor_pelican() if airframe == "slow-motor pelican" else load_airframe(airframe)
    defaults = default_params(af, level)
    store = ParameterStore(defaults)
    for f in dataclasses.fields(AutopilotParams):
        v = getattr(defaults, f.name)
        assert store.set(f.name, v) == v
        lo, hi = store.range_of(f.name)
        assert lo <= v <= hi
    # The derived gains' ranges are the band around the default (4 decimals of rounding).
    d = defaults.MSL_ROLLRATE_P
    lo, hi = store.range_of("MSL_ROLLRATE_P")
    assert lo == pytest.approx(DERIVED_P_BAND[0] * d, abs=1e-4)
    assert hi == pytest.approx(DERIVED_P_BAND[1] * d, abs=1e-4)


def test_slow_motor_defaults_are_the_reviewers_numbers():
    d = default_params(_slow_motor_pelican(), "full")
    # The review's values (2 × rotor inertia: τ doubles, k_rate = 0.55/τ halves), to 0.01.
    assert d.MSL_ROLLRATE_P == pytest.approx(6.94, abs=0.01)
    assert d.MC_ROLL_P == pytest.approx(2.17, abs=0.01)
    assert d.MSL_YAWRATE_P == pytest.approx(1.25, abs=0.01)


def test_an_out_of_range_params_file_is_clamped_with_one_warning_each(tmp_path, caplog):
    af = load_airframe("pelican")
    defaults = default_params(af, af.model)
    store = ParameterStore(defaults)
    path = tmp_path / "old.params"
    rows = {"MC_ROLL_P": 2.0, "MPC_XY_P": 3.0, "MSL_YAWRATE_I": 8.0, "MPC_Z_VEL_I_ACC": 5.0}
    text = "".join(f"1\t1\t{n}\t{v}\t9\n" for n, v in rows.items())
    path.write_text("# written before the ranges\n" + text)
    from pymavlink.dialects.v20 import common as m2

    server = ParamServer([store], mav=m2.MAVLink(None), file=path)
    with caplog.at_level("WARNING", logger="mavsitl.gcs"):
        assert server.load() == 4
    lines = [r.getMessage() for r in caplog.records]
    # MC_ROLL_P = 2 is inside the Pelican's derived band (0.4-1.4 × 4.34 1/s): loaded as it is.
    assert store.get("MC_ROLL_P") == 2.0
    del rows["MC_ROLL_P"]
    assert len(lines) == 3
    for name, v in rows.items():
        lo, hi = store.range_of(name)
        want = min(max(v, lo), hi)
        assert want != v
        assert store.get(name) == pytest.approx(want, abs=1e-9)
        (line,) = [t for t in lines if f" {name} = " in t]
        assert "old.params" in line and f"[{lo:g}, {hi:g}]" in line
