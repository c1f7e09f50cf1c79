"""A log streamed from a running Simulator through attach_log_writer (what a scenario's run uses), and
the .tlog's system id following the vehicle's instance."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mavsitl.engine.runlog import attach_log_writer


def _fly(sim, seconds: float) -> None:
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=60_000_000)
    assert ap.takeoff(3.0).accepted and ap.arm().accepted
    sim.run_for(seconds)


def test_a_scenario_log_streams_rows_and_raw_samples_and_ends_with_the_checks(tmp_path):
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(airframe="pelican", seed=11, log_rate_hz=50)
    imu_seen: list = []

    def keep(e) -> None:  # the reference: every new IMU sample object, once
        s = e.readings.imu
        if s is not None and (not imu_seen or s is not imu_seen[-1]):
            imu_seen.append(s)

    handle = attach_log_writer(sim, tmp_path / "m.npz", {"scenario": {"name": "hover"}, "seed": 11})
    sim.on_step.append(keep)
    _fly(sim, 3.0)
    ref = list(imu_seen)  # every sample the log saw, the last block's included
    handle.detach()  # the run is over; its checks come later
    sim.run_for(1.0)  # not logged any more
    rows = sim.log
    sim.close()
    assert not handle.closed  # detached: the engine did not close it
    handle.finish(outcome="passed", checks=[{"name": "max_alt", "passed": True, "worst_t_s": 2.5}])
    assert handle.closed
    with np.load(tmp_path / "m.npz") as z:
        n = len(z["t_s"])
        # The rows until the detach, bit for bit those the engine kept.
        assert n == len(rows.t_s) - 50 and np.array_equal(z["t_s"], rows.t_s[:n])
        assert np.array_equal(z["p_ned_m"], rows.p_ned_m[:n])
        t_imu = z["imu.t_s"]
        assert t_imu.tolist() == [s.t_us * 1e-6 for s in ref]
        assert np.array_equal(z["imu.gyro_frd_rad_s"], np.array([s.gyro_frd_rad_s for s in ref]))
        meta = json.loads(str(z["metadata_json"][()]))["metadata"]
    assert meta["scenario"] == {"name": "hover"} and meta["outcome"] == "passed"
    assert meta["checks"][0]["worst_t_s"] == 2.5 and meta["airframe"] == "pelican"
    handle.finish()  # once is enough: nothing happens


def test_a_log_the_engine_closed_first_is_whole_and_refuses_late_metadata(tmp_path):
    from mavsitl.engine.logformats.read import read_log
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(airframe="pelican", seed=2, log_rate_hz=50)
    handle = attach_log_writer(sim, tmp_path / "m.mcap", {"scenario": {"name": "x"}})
    sim.run_for(1.5)
    n = len(sim.log.t_s)
    sim.close()  # Ctrl-C or an error in the run: the engine closes the log with itself
    d = read_log(tmp_path / "m.mcap")
    assert d.complete and d.n == n
    assert len(d.streams["imu"]["t_s"]) == pytest.approx(250 * 1.5, abs=2)
    with pytest.raises(ValueError, match="closed with its engine before finish"):
        handle.finish(outcome="stopped")
    handle.finish()


@pytest.mark.parametrize("system_id", [1, 3])
def test_every_tlog_frame_carries_the_vehicles_system_id(tmp_path, system_id):
    """PX4 instance N is system 1 + N; a .tlog of instance 2 whose frames said system 1 replayed as
    instance 0's vehicle."""
    from pymavlink import mavutil

    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(airframe="pelican", seed=2, log_rate_hz=50)
    handle = attach_log_writer(sim, tmp_path / "m.tlog", system_id=system_id)
    sim.run_for(1.0)
    sim.close()
    assert handle.closed
    conn = mavutil.mavlink_connection(str(tmp_path / "m.tlog"), dialect="common")
    systems, kinds = set(), set()
    try:
        while (m := conn.recv_match()) is not None:
            assert m.get_type() != "BAD_DATA"
            systems.add(m.get_srcSystem())
            kinds.add(m.get_type())
    finally:
        conn.close()
    assert systems == {system_id}
    assert {"HEARTBEAT", "HIL_STATE_QUATERNION", "HIL_SENSOR", "STATUSTEXT"} <= kinds


def test_a_bad_system_id_is_refused_naming_it(tmp_path):
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(airframe="pelican", seed=2, log_rate_hz=50)
    with sim, pytest.raises(ValueError, match="system_id: expected an int 1..255, got 0"):
        attach_log_writer(sim, tmp_path / "m.tlog", system_id=0)
