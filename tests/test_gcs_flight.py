"""pymavlink as a ground station flies the real simulator (built-in autopilot) through the GCS link.

The simulator runs as fast as possible in the test thread; the ground station's socket is serviced
between ticks, so every wire exchange happens exactly as with a real-time simulator, only faster.
Everything is checked on what arrives over the wire.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import GroundStation, of_type, texts

from mavsitl.autopilot.autopilot import expo_deadzone
from mavsitl.engine.simulator import Simulator
from mavsitl.frames import euler_from_quat
from mavsitl.geodesy import LocalFrame
from mavsitl.link import gcs

NAN = math.nan
TAKEOFF_ALT_M = 10.0


class Flight:
    """The simulator + link + ground station, with waits bounded in simulated time."""

    def __init__(self, sim, link, gs) -> None:
        self.sim, self.link, self.gs = sim, link, gs
        self.all: list = []

    def step(self, ticks: int = 25) -> list:
        for _ in range(ticks):
            self.sim.tick()
        got = self.gs.drain()
        self.all.extend(got)
        return got

    def until(self, pred, max_s: float, what: str) -> list:
        """Run until ``pred(new_messages)`` is true; fail with ``what`` after max_s simulated seconds."""
        t_end = self.sim.t_us + int(max_s * 1e6)
        seen: list = []
        while self.sim.t_us < t_end:
            new = self.step()
            seen.extend(new)
            if pred(seen):
                return seen
        raise AssertionError(
            f"{what}: not seen within {max_s} s (t = {self.sim.t_s:.1f} s); last texts {texts(seen)[-5:]}"
        )

    def command(self, command: int, *p: float, frame: int | None = None) -> m2.MAVLink_command_ack_message:
        p = list(p) + [NAN] * (7 - len(p))
        if frame is None:
            msg = self.gs.mav.command_long_encode(1, 1, command, 0, *p)
        else:
            msg = self.gs.mav.command_int_encode(
                1, 1, frame, command, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6]
            )
        self.gs.send(msg)
        seen = self.until(
            lambda ms: any(m.get_type() == "COMMAND_ACK" and m.command == command for m in ms),
            0.5,
            f"COMMAND_ACK of {command}",
        )
        return [m for m in seen if m.get_type() == "COMMAND_ACK" and m.command == command][0]

    def last(self, name: str):
        return [m for m in self.all if m.get_type() == name][-1]


@contextlib.contextmanager
def flight_session(*, seed: int, link_name: str):
    """A pelican Simulator with one GCS link (named as PX4's) to a pymavlink ground station."""
    gs = GroundStation()
    sim = Simulator.from_options(airframe="pelican", seed=seed, log_rate_hz=0)
    opts = gcs.GcsOptions(endpoints=(gcs.Endpoint(link_name, "127.0.0.1", gs.port, "127.0.0.1", 0),))
    link = gcs.attach(sim, opts)
    gs.vehicle_addr = link.local_addresses[link_name]
    try:
        yield Flight(sim, link, gs)
    finally:
        link.close()
        sim.close()
        gs.close()


@pytest.fixture
def flight():
    with flight_session(seed=3, link_name="gcs") as f:
        yield f


def square(frame: LocalFrame, side_m: float, alt_m: float, gs) -> list:
    pts = [(side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)]
    items = []
    for i, (n, e) in enumerate(pts):
        lat, lon, _ = frame.to_geodetic(n, e, 0.0)
        items.append(
            gs.mav.mission_item_int_encode(
                1,
                1,
                i,
                m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                m2.MAV_CMD_NAV_WAYPOINT,
                int(i == 0),
                1,
                0.5,
                1.0,
                0.0,
                NAN,
                round(lat * 1e7),
                round(lon * 1e7),
                alt_m,
            )
        )
    return items


def upload(f: Flight, items: list) -> int:
    """Upload as a ground station does, answering every MISSION_REQUEST_INT; the MISSION_ACK's result."""
    f.gs.send(f.gs.mav.mission_count_encode(1, 1, len(items), 0))
    for _ in range(10 * len(items) + 10):
        for m in f.step(1):
            if m.get_type() == "MISSION_REQUEST_INT":
                f.gs.send(items[m.seq])
            elif m.get_type() == "MISSION_ACK":
                return m.type
    raise AssertionError("upload: no MISSION_ACK")


ITEM_FIELDS = (
    "seq",
    "frame",
    "command",
    "current",
    "autocontinue",
    "param1",
    "param2",
    "param3",
    "param4",
    "x",
    "y",
    "z",
    "mission_type",
)


def same_item(a, b) -> bool:
    for f in ITEM_FIELDS:
        va, vb = getattr(a, f), getattr(b, f)
        if isinstance(va, float) and math.isnan(va) and isinstance(vb, float) and math.isnan(vb):
            continue
        if va != vb:
            return False
    return True


def test_pymavlink_ground_station_flies_a_mission(flight):
    f, gs = flight, flight.gs
    mav = gs.mav
    # Discover: a HEARTBEAT from 1/1, PX4 quadrotor.
    hb = f.until(lambda ms: of_type(ms, "HEARTBEAT"), 2.0, "HEARTBEAT")
    h = of_type(hb, "HEARTBEAT")[0]
    assert (h.get_srcSystem(), h.get_srcComponent(), h.autopilot, h.type) == (
        1,
        1,
        m2.MAV_AUTOPILOT_PX4,
        m2.MAV_TYPE_QUADROTOR,
    )
    # AUTOPILOT_VERSION.
    assert (
        f.command(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result
        == m2.MAV_RESULT_ACCEPTED
    )
    f.step(1)
    assert f.last("AUTOPILOT_VERSION").capabilities & m2.MAV_PROTOCOL_CAPABILITY_MISSION_INT

    # The full parameter list: param_count values, indices 0..N-1, each once.
    gs.send(mav.param_request_list_encode(1, 1))
    pv = f.until(
        lambda ms: (
            of_type(ms, "PARAM_VALUE")
            and len({m.param_index for m in of_type(ms, "PARAM_VALUE")})
            >= of_type(ms, "PARAM_VALUE")[0].param_count
        ),
        2.0,
        "the full parameter list",
    )
    pv = of_type(pv, "PARAM_VALUE")
    n = pv[0].param_count
    assert sorted(m.param_index for m in pv) == list(range(n)) and {m.param_count for m in pv} == {n}
    names = {m.param_id: m for m in pv}
    assert len(names) == n and n == f.link.params.count
    for name in ("MIS_TAKEOFF_ALT", "RTL_RETURN_ALT", "MPC_XY_CRUISE", "COM_DISARM_LAND", "BAT1_CAPACITY"):
        assert name in names
    assert names["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5)
    assert names["RTL_RETURN_ALT"].param_value == pytest.approx(60.0)

    # Set parameters (MAVSDK's set_takeoff_altitude does exactly this), echoed as PARAM_VALUE.
    for name, value in (("MIS_TAKEOFF_ALT", TAKEOFF_ALT_M), ("RTL_RETURN_ALT", 15.0)):
        gs.send(mav.param_set_encode(1, 1, name.encode(), value, m2.MAV_PARAM_TYPE_REAL32))
        echo = f.until(
            lambda ms, name=name: [m for m in of_type(ms, "PARAM_VALUE") if m.param_id == name],
            0.5,
            f"PARAM_VALUE {name}",
        )
        assert [m for m in of_type(echo, "PARAM_VALUE") if m.param_id == name][0].param_value == value
    assert f.sim.autopilot.params.get("MIS_TAKEOFF_ALT") == TAKEOFF_ALT_M

    # Wait for the pre-arm bit, then take off as QGC does: NAV_TAKEOFF first (accepted disarmed), then arm.
    f.until(
        lambda ms: any(
            m.onboard_control_sensors_health & m2.MAV_SYS_STATUS_PREARM_CHECK
            for m in of_type(ms, "SYS_STATUS")
        ),
        30.0,
        "SYS_STATUS pre-arm check",
    )
    assert f.command(m2.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7).result == m2.MAV_RESULT_ACCEPTED
    assert f.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m2.MAV_RESULT_ACCEPTED
    home = f.last("HOME_POSITION")
    f.until(
        lambda ms: any(m.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED for m in of_type(ms, "HEARTBEAT")),
        2.0,
        "armed HEARTBEAT",
    )
    # Takeoff ends in Hold at MIS_TAKEOFF_ALT.
    f.until(
        lambda ms: any(
            m.custom_mode == gcs.px4_custom_mode("AUTO.LOITER") and m.base_mode & 128
            for m in of_type(ms, "HEARTBEAT")
        ),
        40.0,
        "Hold after takeoff",
    )
    f.step(750)  # 3 s in Hold
    g = f.last("GLOBAL_POSITION_INT")
    assert g.relative_alt * 1e-3 == pytest.approx(TAKEOFF_ALT_M, abs=0.5)
    assert f.last("EXTENDED_SYS_STATE").landed_state == m2.MAV_LANDED_STATE_IN_AIR

    # Upload a 4-waypoint mission, download it back identical.
    frame = LocalFrame(f.sim.home)
    items = square(frame, 20.0, TAKEOFF_ALT_M, gs)
    assert upload(f, items) == m2.MAV_MISSION_ACCEPTED
    gs.send(mav.mission_request_list_encode(1, 1, 0))
    cnt = of_type(f.until(lambda ms: of_type(ms, "MISSION_COUNT"), 0.5, "MISSION_COUNT"), "MISSION_COUNT")[0]
    assert cnt.count == 4
    for i in range(4):
        gs.send(mav.mission_request_int_encode(1, 1, i, 0))
    got = of_type(
        f.until(lambda ms: len(of_type(ms, "MISSION_ITEM_INT")) >= 4, 0.5, "4 items"), "MISSION_ITEM_INT"
    )
    gs.send(mav.mission_ack_encode(1, 1, m2.MAV_MISSION_ACCEPTED, 0))
    assert all(same_item(a, b) for a, b in zip(sorted(got, key=lambda m: m.seq), items, strict=True))

    # Start it and see every item reached, then mission_state COMPLETE.
    assert f.command(m2.MAV_CMD_MISSION_START, 0, 3).result == m2.MAV_RESULT_ACCEPTED
    seen = f.until(
        lambda ms: any(m.mission_state == m2.MISSION_STATE_COMPLETE for m in of_type(ms, "MISSION_CURRENT")),
        120.0,
        "MISSION_CURRENT COMPLETE",
    )
    assert [m.seq for m in of_type(seen, "MISSION_ITEM_REACHED")] == [0, 1, 2, 3]
    reached_texts = [t for t in texts(seen) if "reached" in t]
    assert len(reached_texts) == 4
    # The last waypoint is the takeoff point: the vehicle is back over home at 10 m.
    g = f.last("GLOBAL_POSITION_INT")
    n, e, d = frame.to_ned(g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3)
    hn, he, _ = frame.to_ned(home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3)
    assert math.hypot(n - hn, e - he) < 3.0

    # Return: climbs to RTL_RETURN_ALT, comes home, lands and disarms by itself.
    assert f.command(m2.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == m2.MAV_RESULT_ACCEPTED
    f.until(
        lambda ms: any(m.custom_mode == gcs.px4_custom_mode("AUTO.RTL") for m in of_type(ms, "HEARTBEAT")),
        2.0,
        "Return mode",
    )
    seen = f.until(
        lambda ms: any(not m.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED for m in of_type(ms, "HEARTBEAT")),
        90.0,
        "disarmed HEARTBEAT",
    )
    rel = [m.relative_alt * 1e-3 for m in of_type(seen, "GLOBAL_POSITION_INT")]
    assert max(rel) == pytest.approx(15.0, abs=1.0)  # RTL_RETURN_ALT as set above
    f.step(250)
    assert f.last("EXTENDED_SYS_STATE").landed_state == m2.MAV_LANDED_STATE_ON_GROUND
    g = f.last("GLOBAL_POSITION_INT")
    n, e, _ = frame.to_ned(g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3)
    assert math.hypot(n - hn, e - he) < 2.0
    # Truth: standing on the ground. The reported altitude is the estimate's (baro drift state), which
    # after this flight reads ~0.5 m below home: 1 m is the EKF's height accuracy here.
    assert f.sim.vehicle.on_ground and abs(g.relative_alt) < 1000
    all_texts = texts(f.all)
    for needle in ("Armed", "Takeoff", "reached", "Landing detected", "Disarmed"):
        assert any(needle in t for t in all_texts), needle
    # The battery drained by the flight, by the motors' power.
    b = f.last("BATTERY_STATUS")
    assert 1 <= b.current_consumed and b.battery_remaining < 100


def test_every_reach_of_a_do_jump_mission_is_announced_in_order(flight):
    """Takeoff, DO_CHANGE_SPEED, two waypoints, DO_JUMP back to the first once, a last waypoint.
    The autopilot reaches 0 and 1 in one tick (the DO_ item right after the takeoff) and 2, 3 twice;
    the ground station gets one MISSION_ITEM_REACHED per reach, in that order (DO_JUMP itself is
    not reached, as in PX4)."""
    f, gs = flight, flight.gs
    mav = gs.mav
    frame = LocalFrame(f.sim.home)
    alt_m = 5.0

    def item(seq, mav_frame, command, p=(0.0, 0.0, 0.0, NAN), x=0, y=0, z=alt_m):
        return mav.mission_item_int_encode(1, 1, seq, mav_frame, command, 0, 1, *p, x, y, z)

    def wp(seq, n, e):
        lat, lon, _ = frame.to_geodetic(n, e, 0.0)
        return item(
            seq,
            m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            m2.MAV_CMD_NAV_WAYPOINT,
            (0.0, 1.0, 0.0, NAN),
            round(lat * 1e7),
            round(lon * 1e7),
        )

    items = [
        item(0, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_CMD_NAV_TAKEOFF),
        item(1, m2.MAV_FRAME_MISSION, m2.MAV_CMD_DO_CHANGE_SPEED, (1.0, 5.0, -1.0, 0.0), z=0.0),
        wp(2, 12.0, 0.0),
        wp(3, 12.0, 12.0),
        item(4, m2.MAV_FRAME_MISSION, m2.MAV_CMD_DO_JUMP, (2.0, 1.0, 0.0, 0.0), z=0.0),  # to 2, once
        wp(5, 0.0, 0.0),
    ]
    f.until(
        lambda ms: any(
            m.onboard_control_sensors_health & m2.MAV_SYS_STATUS_PREARM_CHECK
            for m in of_type(ms, "SYS_STATUS")
        ),
        30.0,
        "SYS_STATUS pre-arm check",
    )
    assert upload(f, items) == m2.MAV_MISSION_ACCEPTED
    assert f.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m2.MAV_RESULT_ACCEPTED
    assert f.command(m2.MAV_CMD_MISSION_START, 0, len(items) - 1).result == m2.MAV_RESULT_ACCEPTED
    seen = f.until(
        lambda ms: any(m.mission_state == m2.MISSION_STATE_COMPLETE for m in of_type(ms, "MISSION_CURRENT")),
        120.0,
        "MISSION_CURRENT COMPLETE",
    )
    expected = [0, 1, 2, 3, 2, 3, 5]
    assert f.sim.autopilot.reached_since(0) == expected
    assert [m.seq for m in of_type(seen, "MISSION_ITEM_REACHED")] == expected
    assert [t for t in texts(seen) if t.endswith("reached")] == [
        f"Mission item {s} reached" for s in expected
    ]


def rc_bits(m) -> tuple[bool, bool, bool]:
    """SYS_STATUS RC receiver (present, enabled, healthy)."""
    rc = m2.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    return tuple(
        bool(v & rc)
        for v in (
            m.onboard_control_sensors_present,
            m.onboard_control_sensors_enabled,
            m.onboard_control_sensors_health,
        )
    )


def test_manual_control_flies_posctl_and_the_rc_bits_follow_the_sticks(flight):
    """MANUAL_CONTROL at 20 Hz from a pymavlink ground station: POSCTL with x = 500 (pitch 0.5)
    flies north at the shaped stick speed expo_deadzone(0.5)·MPC_VEL_MANUAL, centred sticks stop
    and hold; SYS_STATUS (at 10 Hz) shows the RC receiver present and healthy while sticks arrive,
    and unhealthy COM_RC_LOSS_T after they stop, when the RC-loss failsafe (Return) follows."""
    f, gs, sim = flight, flight.gs, flight.sim
    ap, mav = sim.autopilot, gs.mav
    par = ap.params
    f.until(lambda ms: of_type(ms, "HEARTBEAT"), 2.0, "HEARTBEAT")
    assert (
        f.command(m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAVLINK_MSG_ID_SYS_STATUS, 100_000).result
        == m2.MAV_RESULT_ACCEPTED
    )
    gs.send(mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", TAKEOFF_ALT_M, m2.MAV_PARAM_TYPE_REAL32))
    seen = f.until(
        lambda ms: any(
            m.onboard_control_sensors_health & m2.MAV_SYS_STATUS_PREARM_CHECK
            for m in of_type(ms, "SYS_STATUS")
        ),
        30.0,
        "SYS_STATUS pre-arm check",
    )
    # No sticks yet: PX4's "No manual control input" — not present, enabled, unhealthy.
    assert {rc_bits(m) for m in of_type(seen, "SYS_STATUS")} == {(False, True, False)}
    assert f.command(m2.MAV_CMD_NAV_TAKEOFF).result == m2.MAV_RESULT_ACCEPTED
    assert f.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m2.MAV_RESULT_ACCEPTED
    f.until(
        lambda ms: any(
            m.custom_mode == gcs.px4_custom_mode("AUTO.LOITER") and m.base_mode & 128
            for m in of_type(ms, "HEARTBEAT")
        ),
        40.0,
        "Hold after takeoff",
    )

    n_sent = [0]

    def sticks(seconds: float, x: int = 0, y: int = 0, z: int = 500, r: int = 0) -> list:
        """MANUAL_CONTROL every 50 ms simulated (12 and 13 ticks alternately) for ``seconds``."""
        got = []
        for _ in range(int(round(seconds * 20))):
            gs.send(mav.manual_control_encode(1, x, y, z, r, 0))
            got.extend(f.step(12 + n_sent[0] % 2))
            n_sent[0] += 1
        return got

    sticks(0.5)  # the stream runs before the switch, as QGC's joystick does
    gs.send(mav.manual_control_encode(1, 0, 0, 500, 0, 0))
    assert f.command(m2.MAV_CMD_DO_SET_MODE, 129, 3, 0).result == m2.MAV_RESULT_ACCEPTED  # POSCTL
    got = sticks(3.0)
    assert ap.status.mode_name == "POSCTL"
    p_hold = sim.vehicle.p_ned_m.copy()

    # Pitch 0.5 forward: north (the heading is 0) at the shaped speed, altitude held.
    yaw = float(euler_from_quat(sim.vehicle.q_nb_wxyz)[2])
    speed = expo_deadzone(0.5, par.get("MPC_XY_MAN_EXPO"), par.get("MPC_HOLD_DZ")) * par.get("MPC_VEL_MANUAL")
    v_expected = speed * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    got += sticks(4.0, x=500)
    vs = []
    for _ in range(20):  # the last 2 s of 6: steady state
        got += sticks(0.1, x=500)
        vs.append(sim.vehicle.v_ned_m_s.copy())
    vs = np.array(vs)
    assert abs(math.degrees(yaw)) < 3.0
    assert np.max(np.linalg.norm(vs - v_expected, axis=1)) < 0.15, (vs.mean(axis=0), v_expected)
    assert sim.vehicle.p_ned_m[0] - p_hold[0] > 0.8 * speed * 5.0
    assert abs(sim.vehicle.p_ned_m[2] - p_hold[2]) < 0.5

    # Centred: it brakes and holds where it stopped.
    got += sticks(4.0)
    p_stop = sim.vehicle.p_ned_m.copy()
    got += sticks(3.0)
    assert np.linalg.norm(sim.vehicle.p_ned_m - p_stop) < 0.3
    assert np.linalg.norm(sim.vehicle.v_ned_m_s) < 0.1
    assert ap.status.mode_name == "POSCTL"
    statuses = of_type(got, "SYS_STATUS")
    assert len(statuses) > 100 and {rc_bits(m) for m in statuses} == {(True, True, True)}, [
        rc_bits(m) for m in statuses
    ]

    # The sticks stop: unhealthy COM_RC_LOSS_T later (to the 0.1 s of the stream), then Return.
    t_last = sim.t_s
    loss_s = par.get("COM_RC_LOSS_T")
    timeline = []
    while sim.t_s < t_last + loss_s + 1.0:
        timeline += [(sim.t_s, m) for m in f.step(1)]
    rc = [(t, rc_bits(m)) for t, m in timeline if m.get_type() == "SYS_STATUS"]
    t_lost = next(t for t, b in rc if b != (True, True, True))
    assert all(b == (True, True, True) for t, b in rc if t < t_lost)
    assert all(b == (False, True, False) for t, b in rc if t >= t_lost)
    assert loss_s <= t_lost - t_last <= loss_s + 0.1 + 0.008
    hb = [m for _, m in timeline if m.get_type() == "HEARTBEAT"]
    assert hb and hb[-1].custom_mode == gcs.px4_custom_mode("AUTO.RTL")
    assert any("Manual control lost" in t for t in texts([m for _, m in timeline]))
