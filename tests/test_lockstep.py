"""Lockstep as PX4's simulator interface means it: the lockstep flag of HIL_ACTUATOR_CONTROLS decides.

A small autopilot in a thread of this process talks to the engine's HIL backend over loopback TCP with
pymavlink. It stamps each answer with the HIL_SENSOR time it answers and encodes that time in its
first control, so the test can tell exactly which answer the engine applied after every block.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2

from mavsitl.engine.hil_server import HilOptions, build_server

DELTA = 1e-3  # the second answer's control differs from the first by this much


def control_for(t_us: int) -> float:
    """The control that answers the HIL_SENSOR of time t_us: a sawtooth in [0.1, 0.9) over 0.8 s."""
    return 0.1 + (t_us % 800_000) / 1_000_000


class Autopilot(threading.Thread):
    """Answers every HIL_SENSOR ``answers`` times (the k-th answer's control + k·DELTA), with or without
    the lockstep flag, until ``stop`` is set."""

    def __init__(self, port: int, *, answers: int, lockstep: bool) -> None:
        super().__init__(daemon=True)
        self.port, self.answers, self.flags = port, answers, 1 if lockstep else 0
        self.stop = threading.Event()
        self.sensors: list[tuple[int, float]] = []  # (time_usec, wall time of arrival)
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._serve()
        except BaseException as exc:  # surfaced to the test
            self.error = exc

    def _serve(self) -> None:
        mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        mav.robust_parsing = True
        with socket.create_connection(("127.0.0.1", self.port), timeout=5) as sock:
            sock.settimeout(0.2)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # as PX4 does: no Nagle delay
            while not self.stop.is_set():
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    return
                for msg in mav.parse_buffer(data) or []:
                    if msg.get_msgId() != m2.MAVLINK_MSG_ID_HIL_SENSOR:
                        continue
                    t = msg.time_usec
                    self.sensors.append((t, time.monotonic()))
                    for k in range(self.answers):
                        if k:
                            time.sleep(5e-4)  # the repeat comes late, after the engine has moved on
                        controls = [control_for(t) + k * DELTA, 0.5, 0.5, 0.5] + [0.0] * 12
                        sock.sendall(m2.MAVLink_hil_actuator_controls_message(t, controls, 128, self.flags)
                                     .pack(mav))


def serve(*, speed: float | None, answers: int, lockstep: bool, wall_s: float):
    """Run the engine against the autopilot for about ``wall_s``; (applied, server, autopilot) where
    applied holds (t_us, u[0]) after every block."""
    applied: list[tuple[int, float]] = []
    srv = build_server(HilOptions(hil_uri="tcpin:127.0.0.1:0", speed=speed, airframe="iris",
                                  status_interval_s=0),
                       on_step=lambda v, block, u: applied.append((block.t_us, float(u[0]))))
    srv.start()
    ap = Autopilot(srv.transport.local_address[1], answers=answers, lockstep=lockstep)
    try:
        ap.start()
        time.sleep(wall_s)
    finally:
        ap.stop.set()
        srv.stop()
        ap.join(5)
    assert srv.error is None, srv.error
    assert ap.error is None, ap.error
    return applied, srv, ap


def test_a_double_answering_autopilot_has_its_newest_command_applied_within_one_block():
    applied, srv, ap = serve(speed=None, answers=2, lockstep=True, wall_s=3.0)
    c = srv.counters
    assert srv.lockstep and c.lockstep_blocks > 500, c
    # The last block's wait was ended by the stop, not by its answer: it has none to compare.
    locked = applied[-c.lockstep_blocks:-1]
    # After every lockstep block the command applied answers that very block's HIL_SENSOR (the first
    # answer, or the second when it came in the same read): no block of latency, ever.
    lag = [abs(u - control_for(t)) for t, u in locked]
    assert max(lag) <= DELTA + 1e-6, max(lag)
    # Each block's second answer came after the engine had moved on: counted as stale, not as an answer.
    assert c.stale_answers >= 0.5 * c.lockstep_blocks, (c.stale_answers, c.lockstep_blocks)
    assert c.actuators_received >= 2 * c.lockstep_blocks - 2


def test_a_single_answering_autopilot_is_exactly_one_answer_per_block():
    applied, srv, ap = serve(speed=None, answers=1, lockstep=True, wall_s=2.0)
    c = srv.counters
    locked = applied[-c.lockstep_blocks:-1]  # the last block's wait was ended by the stop
    assert c.lockstep_blocks > 300
    assert all(u == pytest.approx(control_for(t), abs=1e-6) for t, u in locked)
    # Only the answers to the HIL_SENSORs still in flight when the lockstep started come late.
    assert c.stale_answers <= c.free_run_blocks and c.actuator_time_mismatch == 0


def test_an_autopilot_without_the_lockstep_flag_is_paced_by_the_wall_clock():
    wall_s = 3.0
    applied, srv, ap = serve(speed=1.0, answers=1, lockstep=False, wall_s=wall_s)
    c = srv.counters
    assert not srv.lockstep and c.lockstep_blocks == 0 and c.free_run_blocks > 0
    t = np.array([s[0] for s in ap.sensors]) * 1e-6
    wall = np.array([s[1] for s in ap.sensors])
    # 1x: simulated time advances with the wall clock (a VM stall of up to 0.5 s is caught up).
    rate = (t[-1] - t[0]) / (wall[-1] - wall[0])
    assert rate == pytest.approx(1.0, abs=0.05), rate
    # Free-running: every applied command is the newest that had arrived, a few blocks old at most.
    ages = [(t_us - _answered_phase_us(u)) % 800_000 for t_us, u in applied[len(applied) // 4:]]
    assert np.median(ages) <= 2 * 4000 and max(ages) <= 25 * 4000, (np.median(ages), max(ages))


def _answered_phase_us(u: float) -> int:
    """The HIL_SENSOR time modulo 0.8 s (on the block grid) that a control answers."""
    return int(round((u - 0.1) * 1_000_000 / 4000)) * 4000


def test_a_free_running_autopilot_at_max_speed_still_runs_in_real_time():
    """Until an autopilot says lockstep, a `--speed max` run streams at 1x: PX4 boots on wall time."""
    applied, srv, ap = serve(speed=None, answers=1, lockstep=False, wall_s=2.0)
    t = np.array([s[0] for s in ap.sensors]) * 1e-6
    wall = np.array([s[1] for s in ap.sensors])
    assert (t[-1] - t[0]) / (wall[-1] - wall[0]) == pytest.approx(1.0, abs=0.05)
