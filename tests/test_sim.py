"""The in-process Simulator: the tick structure, seeding, the log."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mavsitl.engine.simulator import BLOCK_US, RunOutcome, SimLog, Simulator


def test_tick_delivers_what_a_hil_block_carries():
    # Per 4 ms tick: IMU every tick; mag (100 Hz), baro (50 Hz) and GPS (10 Hz) when new.
    with Simulator.from_options(airframe="iris", seed=1, log_rate_hz=0) as sim:
        counts = {"imu": 0, "mag": 0, "baro": 0, "gps": 0}
        imu_times = []

        def count(s):
            r = s.readings
            for k in counts:
                if getattr(r, k) is not None:
                    counts[k] += 1
            imu_times.append(r.imu.t_us)

        sim.on_step.append(count)
        assert sim.run(until_us=1_000_000) is RunOutcome.TIME
    assert sim.ticks == 250 and sim.t_us == 1_000_000 and sim.physics_steps == 1000
    assert imu_times == list(range(BLOCK_US, 1_000_001, BLOCK_US))  # the IMU sample at the tick time
    # Samples at t = 0 ride with the first tick: [0, 1 s] holds 101 mag and 51 baro samples; the GPS
    # fixes of 0..0.9 s arrive 10 ms late (EKF2_GPS_DELAY), the 1.0 s one after this second.
    assert counts == {"imu": 250, "mag": 101, "baro": 51, "gps": 10}


def _flight(seed, **kw):
    sim = Simulator.from_options(airframe="iris", seed=seed, log_rate_hz=25, **kw)
    sim.run(until_us=2_000_000)
    sim.autopilot.arm()
    sim.autopilot.takeoff(3.0)
    sim.run(until_us=6_000_000)
    return sim


def test_same_seed_same_run_other_seed_other_noise():
    a, b, c = _flight(5), _flight(5), _flight(6)
    for f in dataclasses.fields(SimLog):
        np.testing.assert_array_equal(getattr(a.log, f.name), getattr(b.log, f.name))
    assert not np.array_equal(a.log.est_p_ned_m, c.log.est_p_ned_m)


def test_adding_a_sensor_leaves_the_others_streams_unchanged():
    # With the magnetometer off, the IMU stream (spawned child) is bit-identical.
    s1 = Simulator.from_options(airframe="iris", seed=4, log_rate_hz=0)
    s2 = Simulator.from_options(airframe="iris", seed=4, log_rate_hz=0, sensors={"mag": {"enabled": False}})
    acc1, acc2 = [], []
    s1.on_step.append(lambda s: acc1.append(s.readings.imu.accel_frd_m_s2.copy()))
    s2.on_step.append(lambda s: acc2.append(s.readings.imu.accel_frd_m_s2.copy()))
    s1.run(until_us=400_000)
    s2.run(until_us=400_000)
    np.testing.assert_array_equal(np.array(acc1), np.array(acc2))


def test_log_is_time_aligned_with_units():
    sim = _flight(5)
    lg = sim.log
    assert lg.n == 6_000_000 // (10 * BLOCK_US)  # 25 Hz = every 10th tick
    np.testing.assert_allclose(np.diff(lg.t_s), 0.04, atol=1e-12)
    for f in dataclasses.fields(SimLog):
        assert getattr(lg, f.name).shape[0] == lg.n
        assert f.metadata["unit"]
    assert lg.units()["p_ned_m"] == "m"
    assert lg.u.shape == (lg.n, 4)
    # The final row is the truth at that instant.
    np.testing.assert_array_equal(lg.p_ned_m[-1], sim.vehicle.p_ned_m)
    assert lg.between(2.0, 3.0).t_s.min() >= 2.0


def test_run_predicate_stop_and_limits():
    sim = Simulator.from_options(airframe="iris", log_rate_hz=0)
    assert sim.run(predicate=lambda s: s.t_us >= 40_000, max_us=1_000_000) is RunOutcome.PREDICATE
    assert sim.t_us == 40_000
    sim.on_step.append(lambda s: s.stop() if s.ticks == 20 else None)
    assert sim.run(until_us=1_000_000) is RunOutcome.STOPPED and sim.ticks == 20
    with pytest.raises(TimeoutError, match="predicate still false"):
        sim.run(predicate=lambda s: False, max_us=200_000)
    with pytest.raises(ValueError, match="needs until_us"):
        sim.run()


@pytest.mark.realtime
def test_speed_paces_against_the_wall_clock():
    import time

    sim = Simulator.from_options(airframe="iris", log_rate_hz=0)
    sim.run(until_us=40_000)  # compile caches warm
    # 2 s simulated at 2x: 1 s of wall time. The tolerance covers this VM's stalls (~1 per second of
    # 20-90 ms, after which the pacer re-anchors), not a wrong speed (0.5 s or 2 s).
    t0 = time.perf_counter()
    sim.run(until_us=sim.t_us + 2_000_000, speed=2.0)
    assert time.perf_counter() - t0 == pytest.approx(1.0, abs=0.15)


def test_bad_options_are_named():
    from mavsitl.autopilot.params import ParamError
    from mavsitl.config import ConfigError

    with pytest.raises(ParamError, match="unknown parameter 'MPC_FOO'"):
        Simulator.from_options(params={"MPC_FOO": 1.0})
    with pytest.raises(ParamError, match=r"MPC_XY_CRUISE: 99.0 is out of range \[0.5, 20\] m/s"):
        Simulator.from_options(params={"MPC_XY_CRUISE": 99.0})
    with pytest.raises(ConfigError, match="gps.rate_hz"):
        Simulator.from_options(sensors={"gps": {"rate_hz": -1.0}})
    with pytest.raises(ValueError, match="physics_dt_us"):
        Simulator.from_options(physics_dt_us=3000)


def test_timers_run_on_their_own_grid_and_kept_readings_are_every_ticks():
    """A timer asking for every 20 ms runs at the first tick at or after each multiple (4 ms ticks:
    exactly on it); one returning a past time runs again at the next tick; a removed timer stops. The
    kept readings are the objects the autopilot got, one per tick, in order."""
    with Simulator.from_options(airframe="iris", seed=2, log_rate_hz=0) as sim:
        grid, eager, seen = [], [], []
        sim.on_step.append(lambda s: seen.append(s.readings))

        def every_20ms(s):
            grid.append(s.t_us)
            return (s.t_us // 20_000 + 1) * 20_000

        def behind(s):
            eager.append(s.t_us)
            return 0  # in the past: the simulator calls it again at the next tick, not in a loop

        sim.add_timer(every_20ms, first_us=20_000)
        remove = sim.add_timer(behind)
        kept = sim.keep_readings()
        with pytest.raises(RuntimeError, match="already kept"):
            sim.keep_readings()
        sim.run(until_us=40_000)
        remove()
        sim.run(until_us=200_000)
        assert grid == list(range(20_000, 200_001, 20_000))
        assert eager == list(range(BLOCK_US, 40_001, BLOCK_US))
        assert len(kept) == len(seen) == 50 and all(a is b for a, b in zip(kept, seen, strict=True))
        sim.release_readings()
        sim.run(until_us=204_000)
        assert len(kept) == 50


def test_a_timer_removed_by_another_during_a_pass_does_not_run():
    with Simulator.from_options(airframe="iris", seed=2, log_rate_hz=0) as sim:
        calls = []
        removers = {}

        def first(s):
            calls.append(("first", s.t_us))
            removers["second"]()
            return s.t_us + BLOCK_US

        def second(s):
            calls.append(("second", s.t_us))
            return s.t_us + BLOCK_US

        sim.add_timer(first)
        removers["second"] = sim.add_timer(second)
        sim.run(until_us=3 * BLOCK_US)
        assert calls == [("first", t) for t in (4000, 8000, 12000)]
