"""The PX4 streams of :mod:`mavsitl.link.gcs_streams` against the simulator's truth and state.

One flight (pelican, seed 3, the built-in autopilot): on the ground until 8 s, then a takeoff to 5 m
and hover. Three links: ``gcs`` (PX4's normal mode), ``api`` (PX4's onboard mode) and ``probe``, whose
streams are set to every block (4 ms) so its last message of a stream is the state at the end of the
run, comparable with the autopilot's and the simulator's state read right then.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2
from test_gcs_helpers import FakeVehicle, GroundStation, exchange, make_link, of_type

from mavsitl.engine.simulator import Simulator
from mavsitl.frames import euler_from_quat
from mavsitl.geodesy import LocalFrame
from mavsitl.link import gcs
from mavsitl.link import gcs_streams as xs

TAKEOFF_S = 8.0
ALT_M = 5.0
M = m2
EXTRA = {
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: "ESTIMATOR_STATUS",
    M.MAVLINK_MSG_ID_ODOMETRY: "ODOMETRY",
    M.MAVLINK_MSG_ID_WIND_COV: "WIND_COV",
    M.MAVLINK_MSG_ID_HIGHRES_IMU: "HIGHRES_IMU",
    M.MAVLINK_MSG_ID_SCALED_IMU: "SCALED_IMU",
    M.MAVLINK_MSG_ID_VIBRATION: "VIBRATION",
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: "SERVO_OUTPUT_RAW",
    M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: "ACTUATOR_OUTPUT_STATUS",
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: "ATTITUDE_TARGET",
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: "POSITION_TARGET_LOCAL_NED",
    M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: "POSITION_TARGET_GLOBAL_INT",
}
# PX4's configure_streams_to_default (mavlink_main.cpp), normal and onboard mode.
PX4_NORMAL_HZ = {"ESTIMATOR_STATUS": 0.5, "ODOMETRY": 0, "WIND_COV": 0.5, "HIGHRES_IMU": 0, "SCALED_IMU": 0,
                 "VIBRATION": 0.1, "SERVO_OUTPUT_RAW": 1.0, "ACTUATOR_OUTPUT_STATUS": 0,
                 "ATTITUDE_TARGET": 2.0, "POSITION_TARGET_LOCAL_NED": 1.5, "POSITION_TARGET_GLOBAL_INT": 1.0}
PX4_ONBOARD_HZ = {"ESTIMATOR_STATUS": 1.0, "ODOMETRY": 30.0, "WIND_COV": 10.0, "HIGHRES_IMU": 50.0,
                  "SCALED_IMU": 0, "VIBRATION": 0.5, "SERVO_OUTPUT_RAW": 10.0, "ACTUATOR_OUTPUT_STATUS": 0,
                  "ATTITUDE_TARGET": 10.0, "POSITION_TARGET_LOCAL_NED": 10.0,
                  "POSITION_TARGET_GLOBAL_INT": 10.0}


class Flight:
    """The simulator with three links to three pymavlink ground stations; messages kept by link with the
    simulated time of the block that sent them."""

    def __init__(self) -> None:
        self.sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
        self.readings = self.sim.keep_readings()
        self.gs = {name: GroundStation() for name in ("gcs", "api", "probe")}
        for g in self.gs.values():
            # The probe link sends ~300 datagrams per 0.1 s: room for them between two drains (the
            # kernel caps this at net.core.rmem_max; a drop would show as a gap in the time stamps).
            g.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        eps = tuple(gcs.Endpoint(n, "127.0.0.1", g.port, "127.0.0.1", 0) for n, g in self.gs.items())
        self.link = gcs.attach(self.sim, gcs.GcsOptions(endpoints=eps))
        for name, g in self.gs.items():
            g.vehicle_addr = self.link.local_addresses[name]
        self.got: dict[str, list[tuple[float, object]]] = {n: [] for n in self.gs}
        self.imu_samples: list = []
        self.sim.on_step.append(self._keep_imu)

    def _keep_imu(self, sim) -> None:
        # The second implementation of VIBRATION reads the same samples (deduplicated by time).
        for r in self.readings:
            if r.imu is not None and (not self.imu_samples or self.imu_samples[-1].t_us != r.imu.t_us):
                self.imu_samples.append(r.imu)
        self.readings.clear()

    def run(self, until_s: float, chunk_us: int = 50_000) -> None:
        """Run to ``until_s`` simulated, draining the sockets every ``chunk_us`` (the receive buffers
        hold well over 0.1 s of every stream)."""
        while self.sim.t_us < until_s * 1e6:
            self.sim.run(until_us=min(self.sim.t_us + chunk_us, int(until_s * 1e6)))
            t = self.sim.t_s
            for name, g in self.gs.items():
                self.got[name].extend((t, m) for m in g.drain())

    def command(self, name: str, command: int, *p: float) -> list:
        g = self.gs[name]
        p = list(p) + [0.0] * (7 - len(p))
        g.send(g.mav.command_long_encode(1, 1, command, 0, *p))
        before = len(self.got[name])
        self.run(self.sim.t_s + 0.02, chunk_us=4000)
        return [m for _, m in self.got[name][before:]]

    def last(self, link: str, name: str):
        msgs = [m for _, m in self.got[link] if m.get_type() == name]
        assert msgs, f"no {name} on link {link}"
        return msgs[-1]

    def count(self, link: str, name: str, t0_s: float, t1_s: float) -> int:
        return sum(1 for t, m in self.got[link] if t0_s < t <= t1_s and m.get_type() == name)

    def close(self) -> None:
        self.link.close()
        self.sim.close()
        for g in self.gs.values():
            g.close()


@pytest.fixture(scope="module")
def flight():
    f = Flight()
    try:
        for mid in EXTRA:  # the probe link: every stream at every block
            ack = of_type(f.command("probe", M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 4000), "COMMAND_ACK")
            assert ack and ack[-1].result == M.MAV_RESULT_ACCEPTED, EXTRA[mid]
        f.run(TAKEOFF_S - 1.0)
        f.disarmed = {name: f.last("probe", name) for name in ("SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS")}
        f.run(TAKEOFF_S)
        ap = f.sim.autopilot
        assert ap.arm().accepted and ap.takeoff(ALT_M).accepted
        f.run(20.0)
        yield f
    finally:
        f.close()


def ack_of(msgs, command):
    acks = [m for m in of_type(msgs, "COMMAND_ACK") if m.command == command]
    assert len(acks) == 1, acks
    return acks[0]


# Rates -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("link, table", [("gcs", PX4_NORMAL_HZ), ("api", PX4_ONBOARD_HZ)])
def test_px4_default_rates_per_link_mode_in_simulated_time(flight, link, table):
    t0, t1 = 10.0, 20.0  # hovering: every source exists
    for name, hz in table.items():
        n = flight.count(link, name, t0, t1)
        if name == "WIND_COV":
            # PX4 sends it only with a wind estimate (vehicle_wind); the built-in EKF has none.
            assert n == 0
        else:
            assert abs(n - hz * (t1 - t0)) <= 1, (name, n, hz)


def test_set_message_interval_turns_a_px4_off_stream_on_and_off(flight):
    f = flight
    t0 = f.sim.t_s
    for mid, us in ((M.MAVLINK_MSG_ID_ODOMETRY, 50_000), (M.MAVLINK_MSG_ID_SCALED_IMU, 100_000),
                    (M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, 200_000),
                    (M.MAVLINK_MSG_ID_HIGHRES_IMU, 40_000)):
        assert ack_of(f.command("gcs", M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, us),
                      M.MAV_CMD_SET_MESSAGE_INTERVAL).result == M.MAV_RESULT_ACCEPTED
    t1 = f.sim.t_s
    f.run(t1 + 4.0)
    rates = (("ODOMETRY", 20), ("SCALED_IMU", 10), ("ACTUATOR_OUTPUT_STATUS", 5), ("HIGHRES_IMU", 25))
    for name, hz in rates:
        assert abs(f.count("gcs", name, t1, t1 + 4.0) - 4.0 * hz) <= 1, name
        assert f.count("gcs", name, 0.0, t0) == 0, name  # off by default on a normal-mode link
    got = f.command("gcs", M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SCALED_IMU)
    assert of_type(got, "MESSAGE_INTERVAL")[-1].interval_us == 100_000
    for mid in (M.MAVLINK_MSG_ID_ODOMETRY, M.MAVLINK_MSG_ID_SCALED_IMU):
        f.command("gcs", M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 0)  # 0: back to PX4's default, off here
    t2 = f.sim.t_s
    f.run(t2 + 1.0)
    assert f.count("gcs", "ODOMETRY", t2, t2 + 1.0) == 0 and f.count("gcs", "SCALED_IMU", t2, t2 + 1.0) == 0
    got = f.command("gcs", M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SCALED_IMU)
    assert of_type(got, "MESSAGE_INTERVAL")[-1].interval_us == -1  # off


def test_request_message_answers_each_stream_once_and_refuses_wind_without_an_estimate(flight):
    for mid, name in EXTRA.items():
        got = flight.command("api", M.MAV_CMD_REQUEST_MESSAGE, mid)
        result = ack_of(got, M.MAV_CMD_REQUEST_MESSAGE).result
        if name == "WIND_COV":
            assert result == M.MAV_RESULT_DENIED
        else:
            assert result == M.MAV_RESULT_ACCEPTED, name


# Fields against the truth and the state ----------------------------------------------------------------


def angle_between(q1, q2) -> float:
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q1, q2)))))


def test_odometry_frames_estimate_and_covariance_diagonal(flight):
    from mavsitl.autopilot.estimator import E_P, E_TH, E_V

    o = flight.last("probe", "ODOMETRY")
    v = flight.sim.vehicle
    assert (o.frame_id, o.child_frame_id) == (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED)
    assert o.estimator_type == M.MAV_ESTIMATOR_TYPE_AUTOPILOT and o.quality == 0
    assert o.time_usec == flight.sim.t_us
    assert np.allclose((o.x, o.y, o.z), v.p_ned_m, atol=1.0)  # the estimator's accuracy (GPS + baro)
    assert np.allclose((o.vx, o.vy, o.vz), v.v_ned_m_s, atol=0.3)
    assert math.degrees(angle_between(o.q, v.q_nb_wxyz)) < 2.0
    assert np.allclose((o.rollspeed, o.pitchspeed, o.yawspeed), v.w_frd_rad_s, atol=0.05)
    d = np.diag(flight.sim.autopilot.ekf.P)
    pose = np.array(o.pose_covariance)
    vel = np.array(o.velocity_covariance)
    diag_pose, diag_vel = [0, 6, 11, 15, 18, 20], [0, 6, 11]
    assert np.allclose(pose[diag_pose], np.r_[d[E_P:E_P + 3], d[E_TH:E_TH + 3]], rtol=1e-6)
    assert np.allclose(vel[diag_vel], d[E_V:E_V + 3], rtol=1e-6)
    assert np.isnan(np.delete(pose, diag_pose)).all() and np.isnan(np.delete(vel, diag_vel)).all()


def test_highres_and_scaled_imu_are_the_last_samples_in_mavlink_units(flight):
    from mavsitl.autopilot.estimator import X_BA, X_BG

    tap = flight.link.sensors
    imu, mag, baro = tap.imu, tap.mag, tap.baro
    h = flight.last("probe", "HIGHRES_IMU")
    X = flight.sim.autopilot.ekf.X
    assert h.time_usec == imu.t_us
    assert np.allclose((h.xacc, h.yacc, h.zacc), imu.accel_frd_m_s2 - X[X_BA:X_BA + 3], rtol=1e-6, atol=1e-6)
    assert np.allclose((h.xgyro, h.ygyro, h.zgyro), imu.gyro_frd_rad_s - X[X_BG:X_BG + 3], atol=1e-6)
    assert np.allclose((h.xmag, h.ymag, h.zmag), mag.field_frd_gauss, rtol=1e-6)
    assert h.abs_pressure == pytest.approx(baro.pressure_hPa, rel=1e-6)
    assert h.pressure_alt == pytest.approx(baro.pressure_alt_m, rel=1e-6)
    assert h.temperature == pytest.approx(baro.temperature_degC, rel=1e-6)
    # Hovering: the specific force is −g along body z within the noise and the controller's wobble.
    assert h.zacc == pytest.approx(-flight.sim.airframe.gravity_m_s2, abs=0.5)
    assert h.fields_updated & 0b111111 == 0b111111 and not h.fields_updated & (1 << 10)
    # Every block to this link: the magnetometer (100 Hz) and barometer (50 Hz) bits are set only in
    # the messages after a new sample, i.e. in 100/250 and 50/250 of them.
    probe = [m for t, m in flight.got["probe"] if 10.0 < t <= 20.0 and m.get_type() == "HIGHRES_IMU"]
    mag_share = sum(1 for m in probe if m.fields_updated & (0b111 << 6) == 0b111 << 6) / len(probe)
    baro_share = sum(1 for m in probe if m.fields_updated & 0b1101000000000 == 0b1101000000000) / len(probe)
    cfg = flight.sim.sensors.cfg
    assert mag_share == pytest.approx(cfg.mag.rate_hz / cfg.imu.rate_hz, abs=0.01)
    assert baro_share == pytest.approx(cfg.baro.rate_hz / cfg.imu.rate_hz, abs=0.01)
    s = flight.last("probe", "SCALED_IMU")
    assert s.time_boot_ms == imu.t_us // 1000
    assert (s.xacc, s.yacc, s.zacc) == tuple(int(a * 1000 / 9.80665) for a in imu.accel_frd_m_s2)
    assert (s.xgyro, s.ygyro, s.zgyro) == tuple(int(w * 1000) for w in imu.gyro_frd_rad_s)
    assert (s.xmag, s.ymag, s.zmag) == tuple(int(b * 1000) for b in mag.field_frd_gauss)
    assert s.temperature == 0  # the simulated IMU has no thermometer


def test_vibration_metrics_against_a_second_implementation(flight):
    a = np.array([s.accel_frd_m_s2 for s in flight.imu_samples])
    w = np.array([s.gyro_frd_rad_s for s in flight.imu_samples])

    def filtered(x):
        out = 0.0
        for v in x:
            out = 0.99 * out + 0.01 * v
        return out

    accel = filtered(np.linalg.norm(np.diff(a, axis=0), axis=1))
    gyro = filtered(np.linalg.norm(np.diff(w, axis=0), axis=1))
    coning = filtered(np.linalg.norm(np.cross(w[1:], w[:-1]), axis=1))
    v = flight.last("probe", "VIBRATION")
    assert (v.vibration_x, v.vibration_y, v.vibration_z) == pytest.approx((coning, gyro, accel), rel=1e-5)
    assert accel > 0.0 and (v.clipping_0, v.clipping_1, v.clipping_2) == (0, 0, 0)  # hovering: no clipping


def test_accel_clipping_counts_samples_at_the_range_per_axis():
    from mavsitl.sensors.samples import ImuSample, SensorReadings

    tap = xs.SensorTap(accel_range_m_s2=100.0)
    for t, acc in enumerate(((0, 0, -9.8), (99.9, 0, -9.8), (99.9, -100.0, -9.8), (99.8, 0, -9.8))):
        imu = ImuSample(t * 4000, np.array(acc, dtype=float), np.zeros(3))
        tap.feed(SensorReadings(imu=imu))
        tap.feed(SensorReadings(imu=imu))  # the engine's repeat of a slower IMU: counted once
    assert tap.clipping == [2, 1, 0]  # 0.999 of the range: 99.9 clips, 99.8 does not


def test_servo_outputs_are_px4_sitl_pwm_of_the_motor_commands(flight):
    n = flight.sim.airframe.n_rotors
    s = flight.last("probe", "SERVO_OUTPUT_RAW")
    pwm = [getattr(s, f"servo{i + 1}_raw") for i in range(16)]
    u = flight.sim.autopilot.u
    assert pwm[:n] == [round(1000 + 1000 * ui) for ui in u] and pwm[n:] == [0] * (16 - n)
    assert all(1000 < p < 2000 for p in pwm[:n])
    a = flight.last("probe", "ACTUATOR_OUTPUT_STATUS")
    assert a.active == n and list(a.actuator[:n]) == pwm[:n] and not any(a.actuator[n:])
    d = flight.disarmed["SERVO_OUTPUT_RAW"]
    assert [getattr(d, f"servo{i + 1}_raw") for i in range(n)] == [900] * n  # PWM_MAIN_DIS while disarmed


def test_estimator_status_is_the_estimators_health(flight):
    e = flight.last("probe", "ESTIMATOR_STATUS")
    st = flight.sim.autopilot.status
    ratios = dict(st.estimator_test_ratios)
    assert e.flags == st.estimator_flags
    assert e.flags & M.ESTIMATOR_ATTITUDE and e.flags & M.ESTIMATOR_POS_HORIZ_ABS
    assert (e.vel_ratio, e.pos_horiz_ratio, e.pos_vert_ratio, e.mag_ratio) == pytest.approx(
        (ratios["gps_vel"], ratios["gps_pos"], ratios["baro"], ratios["heading"]), rel=1e-6, abs=1e-9)
    assert (e.pos_horiz_accuracy, e.pos_vert_accuracy) == pytest.approx(st.estimator_accuracy[:2], rel=1e-6)


def test_attitude_and_position_targets_are_the_controllers_setpoints(flight):
    from mavsitl.autopilot.control import D_QSP, D_RATE_SP

    ap, v = flight.sim.autopilot, flight.sim.vehicle
    a = flight.last("probe", "ATTITUDE_TARGET")
    D = ap.controller.D
    assert a.type_mask == 0
    assert np.allclose(a.q, D[D_QSP:D_QSP + 4], atol=1e-6)
    assert np.allclose((a.body_roll_rate, a.body_pitch_rate, a.body_yaw_rate), D[D_RATE_SP:D_RATE_SP + 3],
                       atol=1e-6)
    assert a.thrust == pytest.approx(ap.status.thrust, rel=1e-6)
    # Hovering: the setpoint is level and near the attitude flown.
    assert math.degrees(angle_between(a.q, v.q_nb_wxyz)) < 3.0
    p = flight.last("probe", "POSITION_TARGET_LOCAL_NED")
    assert p.coordinate_frame == M.MAV_FRAME_LOCAL_NED
    # Holding after the takeoff: a position target (with velocity feed-forward), no yaw rate.
    assert p.type_mask == M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    assert p.z == pytest.approx(-ALT_M, abs=0.1) and math.hypot(p.x, p.y) < 0.5
    assert np.allclose((p.x, p.y, p.z), v.p_ned_m, atol=0.3)  # the vehicle holds it
    g = flight.last("probe", "POSITION_TARGET_GLOBAL_INT")
    lat, lon, alt = LocalFrame(flight.sim.home).to_geodetic(p.x, p.y, p.z)
    assert g.coordinate_frame == M.MAV_FRAME_GLOBAL and g.type_mask == p.type_mask
    assert (g.lat_int, g.lon_int) == pytest.approx((lat * 1e7, lon * 1e7), abs=1)
    assert g.alt == pytest.approx(alt, abs=1e-3) and g.alt == pytest.approx(flight.sim.home.alt_msl_m + ALT_M,
                                                                              abs=0.1)
    assert (g.vx, g.vy, g.vz, g.yaw) == pytest.approx((p.vx, p.vy, p.vz, p.yaw))
    assert abs(math.degrees(float(euler_from_quat(v.q_nb_wxyz)[2]) - p.yaw)) < 3.0


def test_no_controller_setpoint_streams_while_disarmed():
    """PX4 publishes no attitude or position setpoint with the motors off: nothing is sent."""
    gs = GroundStation()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("api", "127.0.0.1", gs.port),)))
    try:
        got = []
        while sim.t_us < 3_000_000:
            sim.run(until_us=sim.t_us + 100_000)
            got += gs.drain()
        names = {m.get_type() for m in got}
        assert {"SERVO_OUTPUT_RAW", "HIGHRES_IMU", "ODOMETRY", "ESTIMATOR_STATUS"} <= names
        assert not names & {"ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_GLOBAL_INT"}
    finally:
        link.close()
        sim.close()
        gs.close()


# A vehicle without the sources ---------------------------------------------------------------------------


class WindVehicle(FakeVehicle):
    def wind_estimate(self):
        return (3.0, -4.0, 0.25, 0.5)


def test_wind_cov_is_sent_from_a_wind_estimate_and_nothing_else_without_sources():
    gs = GroundStation()
    veh = WindVehicle()
    link = make_link(veh, gs)
    try:
        got = exchange(link, gs, t_us=0)
        w = of_type(got, "WIND_COV")
        assert len(w) == 1
        wind = (w[0].wind_x, w[0].wind_y, w[0].wind_z, w[0].var_horiz)
        assert wind == pytest.approx((3.0, -4.0, 0.0, 0.75))
        # A fake vehicle has no estimator, controller, outputs or sensors: those streams send nothing.
        names = {m.get_type() for m in got}
        assert not names & (set(EXTRA.values()) - {"WIND_COV"})
    finally:
        link.close()
        gs.close()


def test_mavsdk_subscribes_to_the_streams_it_was_denied(tmp_path):
    """MAVSDK's set_rate_odometry / set_rate_imu / set_rate_scaled_imu / set_rate_actuator_output_status
    were refused (SET_MESSAGE_INTERVAL DENIED): now accepted, and what arrives matches the truth."""
    mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python 4.x (pip install mavsdk) not installed")
    from mavsdk.plugins.telemetry import Telemetry
    from test_gcs_helpers import SimThread, free_udp_port

    port = free_udp_port()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("api", "127.0.0.1", port),)))
    loop = SimThread(sim, 2.0).start()
    client = None
    try:
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        client = mavsdk.Mavsdk(cfg)
        client.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = client.first_autopilot(15.0)
        assert system is not None, "no autopilot discovered within 15 s"
        tel = Telemetry(system)
        for fn in (tel.set_rate_odometry, tel.set_rate_imu, tel.set_rate_scaled_imu,
                   tel.set_rate_actuator_output_status):
            fn(20.0)  # raises on a refusal (COMMAND_DENIED before)
        seen: dict[str, object] = {}
        handles = [
            (tel.unsubscribe_odometry, tel.subscribe_odometry(lambda o, *_: seen.__setitem__("odom", o))),
            (tel.unsubscribe_imu, tel.subscribe_imu(lambda i, *_: seen.__setitem__("imu", i))),
            (tel.unsubscribe_actuator_output_status,
             tel.subscribe_actuator_output_status(lambda a, *_: seen.__setitem__("act", a))),
        ]
        loop.wait(lambda: len(seen) == 3, 10.0, "odometry, imu and actuator outputs from MAVSDK")
        o, imu, act = seen["odom"], seen["imu"], seen["act"]
        truth = sim.vehicle.p_ned_m
        assert np.allclose((o.position_body.x_m, o.position_body.y_m, o.position_body.z_m), truth, atol=1.0)
        a = imu.acceleration_frd
        assert (a.forward_m_s2, a.right_m_s2, a.down_m_s2) == pytest.approx((0.0, 0.0, -9.81), abs=0.5)
        assert list(act.actuator[:4]) == [900.0] * 4  # on the ground, disarmed
        for unsubscribe, h in handles:
            unsubscribe(h)
    finally:
        try:
            loop.close()
        finally:
            if client is not None:
                client.destroy()
            link.close()
            sim.close()


def test_mavsdk_grpc_subscribes_to_odometry_and_imu(tmp_path):
    """The same through mavsdk_server (mavsdk-grpc): set_rate_* accepted, values against the truth."""
    from test_gcs_helpers import SimThread, free_udp_port
    from test_mavsdk import GrpcClient

    port = free_udp_port()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("api", "127.0.0.1", port),)))
    loop = SimThread(sim, 2.0).start()
    client = None
    try:
        client = GrpcClient(port, tmp_path / "mavsdk_server.log")
        tel = client.drone.telemetry
        for set_rate in (tel.set_rate_odometry, tel.set_rate_imu, tel.set_rate_actuator_output_status):
            client.run(set_rate(20.0))  # raises TelemetryError on a refusal (COMMAND_DENIED before)

        async def first(stream):
            async for value in stream():
                return value

        o = client.run(first(tel.odometry), 10.0)
        imu = client.run(first(tel.imu), 10.0)
        act = client.run(first(tel.actuator_output_status), 10.0)
        assert np.allclose((o.position_body.x_m, o.position_body.y_m, o.position_body.z_m),
                           sim.vehicle.p_ned_m, atol=1.0)
        a = imu.acceleration_frd
        assert (a.forward_m_s2, a.right_m_s2, a.down_m_s2) == pytest.approx((0.0, 0.0, -9.81), abs=0.5)
        assert list(act.actuator[:4]) == [900.0] * 4
    finally:
        try:
            if client is not None:
                client.close()
        finally:
            try:
                loop.close()
            finally:
                link.close()
                sim.close()
