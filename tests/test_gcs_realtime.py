"""Wall-clock timing of the GCS link with the real simulator paced at real time (speed 1).

Clients time out on the wall clock: MAVSDK resends a command after 0.5 s and gives up after ~2 s,
QGC after 3 s; MAVSDK calls a system disconnected after 3 s without a HEARTBEAT. This checks, in
wall time, that the simulator loop (ticking in its own thread, as under ``mavsitl run``) answers
every command within one tick, sends the autopilot's STATUSTEXT with the ACK, and keeps the
HEARTBEAT at 1 Hz.
"""

from __future__ import annotations

import math
import select
import statistics
import time

import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import GroundStation, SimThread, texts

from mavsitl.engine.simulator import Simulator
from mavsitl.link import gcs

NAN = math.nan
# Typical: one 4 ms tick plus scheduling. Worst case: this machine is a VM whose vCPUs stall now and
# then: a bare `time.sleep(0.002)` loop on an idle machine overslept 6 times by 16-178 ms in 15 s
# (median 0.09 ms). So the median is held to a tick-sized bound, the worst case to MAVSDK's 0.5 s
# command timeout less a margin: what a client needs.
TYPICAL_LATENCY_S = 0.015
MAX_LATENCY_S = 0.4
# HEARTBEAT follows simulated time. After a VM stall of up to Pacer.resync_s (0.5 s) the pacer catches
# up, so the heartbeat due during the stall goes out late and the next one on schedule: one gap grows
# by the stall and the next shrinks by it (0.77 s seen in CI), never to a burst (the stream keeps its
# phase, one message per due time). MAVSDK declares a system lost after 3 s without one. The median gap
# is the schedule itself.
HEARTBEAT_GAP_S = (0.5, 1.5)
HEARTBEAT_MEDIAN_GAP_S = (0.985, 1.015)

pytestmark = pytest.mark.realtime


@pytest.fixture
def rt():
    gs = GroundStation()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    ep = gcs.Endpoint("gcs", "127.0.0.1", gs.port, "127.0.0.1", 0)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(ep,)))
    gs.vehicle_addr = link.local_addresses["gcs"]
    loop = SimThread(sim, 1.0).start()
    try:
        yield sim, gs, loop
    finally:
        try:
            loop.close()
        finally:
            link.close()
            sim.close()
            gs.close()


def collect(gs: GroundStation, until, timeout_s: float) -> list[tuple[float, object]]:
    """(wall arrival time, message) as they come, until ``until(got)`` or the timeout."""
    got: list[tuple[float, object]] = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        select.select([gs.sock], [], [], 0.005)
        now = time.monotonic()
        for m in gs.drain():
            got.append((now, m))
        if until(got):
            return got
    raise AssertionError(f"timed out after {timeout_s} s; got {sorted({m.get_type() for _, m in got})}")


def command(gs, cmd: int, *p: float):
    p = list(p) + [NAN] * (7 - len(p))
    t0 = time.monotonic()
    gs.send(gs.mav.command_long_encode(1, 1, cmd, 0, *p))
    return t0


def ack_of(got, cmd):
    return next(((t, m) for t, m in got if m.get_type() == "COMMAND_ACK" and m.command == cmd), None)


def test_acks_statustexts_and_heartbeat_in_wall_time(rt):
    sim, gs, loop = rt
    # HEARTBEAT at 1 Hz of wall time (a VM stall lengthens a gap; the lost time stays lost).
    hb = collect(gs, lambda g: sum(m.get_type() == "HEARTBEAT" for _, m in g) >= 6, 10.0)
    t_hb = [t for t, m in hb if m.get_type() == "HEARTBEAT"]
    gaps = [b - a for a, b in zip(t_hb, t_hb[1:], strict=False)]
    assert all(HEARTBEAT_GAP_S[0] < g < HEARTBEAT_GAP_S[1] for g in gaps), gaps
    assert HEARTBEAT_MEDIAN_GAP_S[0] < statistics.median(gaps) < HEARTBEAT_MEDIAN_GAP_S[1], gaps

    # 20 requests: each ACK, and the requested message after it, within one tick or so.
    lat = []
    for _ in range(20):
        t0 = command(gs, m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        got = collect(gs, lambda g: any(m.get_type() == "AUTOPILOT_VERSION" for _, m in g), 1.0)
        t_ack, ack = ack_of(got, m2.MAV_CMD_REQUEST_MESSAGE)
        t_msg = next(t for t, m in got if m.get_type() == "AUTOPILOT_VERSION")
        assert ack.result == m2.MAV_RESULT_ACCEPTED and t_msg >= t_ack
        lat.append(t_msg - t0)
    assert statistics.median(lat) < TYPICAL_LATENCY_S and max(lat) < MAX_LATENCY_S, sorted(lat)

    # Arm after the pre-arm checks: the ACK and the autopilot's "Armed" STATUSTEXT together.
    loop.wait(lambda: sim.autopilot.status.prearm_ok, 30.0, "pre-arm checks")
    t0 = command(gs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    got = collect(gs, lambda g: any("Armed" in t for t in texts([m for _, m in g])), 1.0)
    t_ack, ack = ack_of(got, m2.MAV_CMD_COMPONENT_ARM_DISARM)
    t_txt = next(t for t, m in got if m.get_type() == "STATUSTEXT" and "Armed" in m.text)
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    assert t_ack - t0 < MAX_LATENCY_S and t_txt - t0 < MAX_LATENCY_S

    # A refusal: DENIED and its reason, as fast.
    t0 = command(gs, m2.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    got = collect(gs, lambda g: any("OFFBOARD denied" in t for t in texts([m for _, m in g])), 1.0)
    t_ack, ack = ack_of(got, m2.MAV_CMD_DO_SET_MODE)
    t_txt = next(t for t, m in got if m.get_type() == "STATUSTEXT" and "OFFBOARD denied" in m.text)
    assert ack.result == m2.MAV_RESULT_DENIED
    assert t_ack - t0 < MAX_LATENCY_S and t_txt - t0 < MAX_LATENCY_S

    # Disarm: likewise.
    t0 = command(gs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    got = collect(gs, lambda g: any("Disarmed" in t for t in texts([m for _, m in g])), 1.0)
    t_ack, ack = ack_of(got, m2.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack.result == m2.MAV_RESULT_ACCEPTED and t_ack - t0 < MAX_LATENCY_S
    assert not sim.autopilot.armed
