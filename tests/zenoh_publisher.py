"""A stand-in simulator for the Zenoh tests: steps a Vehicle at 1 kHz and calls the mirror as the loop will.

Run by tests/test_zenoh.py in its own process. It prints ``READY`` once the mirror is open, flies
``--sim-s`` seconds of simulated time (sensor samples handed in before each step's
``on_step``, as ``attach_simulator`` does) at ``--speed`` × real time (0: as fast as possible), writes its
own JSON-lines log of the truth at every 20 ms of simulated time (the state rate's grid) and stays
alive ``--linger`` seconds for queries. With ``--rtf-window S`` it prints one JSON line per S seconds
of wall time with the real-time factor achieved in that window.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time

import numpy as np

from mavsitl.frames import euler_from_quat
from mavsitl.geodesy import Home, LocalFrame
from mavsitl.link.zenoh_mirror import ZenohMirror, ZenohOptions, make_info
from mavsitl.physics.airframe import load_airframe
from mavsitl.physics.model import Vehicle


# The sensor samples as the brief of the sensor issue defines them (t_us plus SI fields).
@dataclasses.dataclass(frozen=True, slots=True)
class ImuSample:
    t_us: int
    accel_frd_m_s2: np.ndarray
    gyro_frd_rad_s: np.ndarray


@dataclasses.dataclass(frozen=True, slots=True)
class MagSample:
    t_us: int
    field_frd_gauss: np.ndarray


@dataclasses.dataclass(frozen=True, slots=True)
class BaroSample:
    t_us: int
    pressure_hPa: float
    temperature_degC: float
    pressure_alt_m: float


@dataclasses.dataclass(frozen=True, slots=True)
class GpsSample:
    t_us: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    vel_ned_m_s: np.ndarray
    ground_speed_m_s: float
    course_deg: float
    eph_m: float
    epv_m: float
    fix_type: int
    satellites_visible: int


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicle", required=True)
    ap.add_argument("--airframe", default="iris")
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--sim-s", type=float, default=10.0)
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--log", default=None)
    ap.add_argument("--sensors", action="store_true")
    ap.add_argument("--imu-hz", type=float, default=250.0)
    ap.add_argument("--wait-sub", type=float, default=0.0, help="wait up to S s for a state subscriber")
    ap.add_argument("--linger", type=float, default=0.0)
    ap.add_argument("--rtf-window", type=float, default=0.0)
    a = ap.parse_args()

    af = load_airframe(a.airframe)
    home = Home()
    frame = LocalFrame(home)
    v = Vehicle(af, level="full")
    run = {"speed": a.speed, "sim_s": a.sim_s, "seed": 0, "autopilot": "test-script"}
    opts = ZenohOptions(vehicle=a.vehicle, listen=tuple(a.listen), connect=tuple(a.connect))
    mirror = ZenohMirror.open(opts, make_info(af, run), home=home)
    if mirror is None:
        print("FAILED", flush=True)
        return 2
    print("READY", flush=True)
    if a.wait_sub and not mirror.wait_for_subscribers(a.wait_sub):
        print("NO-SUBSCRIBER", flush=True)
        return 3
    if a.wait_sub:
        time.sleep(0.3)  # let every key's subscription propagate, not only the state's

    log = open(a.log, "w") if a.log else None  # noqa: SIM115 — closed below
    hover = af.hover_command()
    phases = np.array([0.0, 1.3, 2.1, 4.0])
    g = af.gravity_m_s2
    n_steps = round(a.sim_s * 1000)
    imu_every = max(1, round(1000 / a.imu_hz))
    wall0 = time.perf_counter()
    win_t0, win_sim0 = wall0, 0
    t0_status = time.perf_counter()
    u_applied = np.zeros(af.n_rotors)
    worst_call_s = 0.0  # the longest single mirror call in the current window
    slow_calls = [0]  # mirror calls over 20 ms in the current window

    def timed(c0: float) -> float:
        d = time.perf_counter() - c0
        if d > 0.02:
            slow_calls[0] += 1
        return d

    def status() -> dict:
        return {"armed": True, "mode": "OFFBOARD", "mission_item": 2, "battery_voltage_V": 12.1,
                "battery_current_A": float(np.sum(v.current_A)), "battery_remaining_pct": 87.5}

    def clock() -> dict:
        return {"wall_time_s": time.perf_counter() - t0_status, "real_time_factor": a.speed,
                "steps": v.t_us // 1000, "links": {"hil": {"rx_msgs": 0, "tx_msgs": 0}}}

    for i in range(n_steps + 1):
        t_s = v.t_us * 1e-6
        u = np.clip(hover + 0.04 + 0.05 * np.sin(2 * math.pi * 0.7 * t_s + phases), 0.0, 1.0)
        if i:
            v.set_motor_commands(u)
            u_applied = u
            v.step(1)
        t = v.t_us
        u_list = u.tolist()
        if log is not None and t % 20000 == 0:
            lat, lon, alt = frame.to_geodetic(*v.p_ned_m.tolist())
            log.write(json.dumps({
                "t_us": t, "p_ned_m": v.p_ned_m.tolist(), "v_ned_m_s": v.v_ned_m_s.tolist(),
                "a_ned_m_s2": v.a_ned_m_s2.tolist(), "q_nb_wxyz": v.q_nb_wxyz.tolist(),
                "rpy_rad": euler_from_quat(v.q_nb_wxyz).tolist(), "w_frd_rad_s": v.w_frd_rad_s.tolist(),
                "omega_rad_s": v.omega_rad_s.tolist(), "current_A": v.current_A.tolist(),
                "voltage_V": (u_applied[np.argsort(af.channel_map)] * af.motor.max_voltage_V).tolist(),
                "power_W": v.power_W, "on_ground": v.on_ground, "crashed": v.crashed,
                "lat_deg": lat, "lon_deg": lon, "alt_msl_m": alt, "u_channels": u_list,
            }) + "\n")
        if a.sensors:
            from mavsitl.frames import rotate_ned_to_frd

            if i % imu_every == 0:
                f = rotate_ned_to_frd(v.q_nb_wxyz, v.a_ned_m_s2 - np.array([0.0, 0.0, g]))
                c0 = time.perf_counter()
                mirror.publish_sensor("imu", ImuSample(t, f, v.w_frd_rad_s.copy()))
                worst_call_s = max(worst_call_s, timed(c0))
            if i % 10 == 0:
                field_ned_gauss = np.array([0.21, 0.01, 0.43])
                mirror.publish_sensor("mag", MagSample(t, rotate_ned_to_frd(v.q_nb_wxyz, field_ned_gauss)))
            if i % 20 == 0:
                h = -v.p_ned_m[2]
                p_hPa = 1013.25 * (1 - 2.25577e-5 * h) ** 5.25588
                mirror.publish_sensor("baro", BaroSample(t, p_hPa, 15.0, float(h)))
            if i % 100 == 0:
                lat, lon, alt = frame.to_geodetic(*v.p_ned_m.tolist())
                vel = v.v_ned_m_s.copy()
                mirror.publish_sensor("gps", GpsSample(
                    t, lat, lon, alt, vel, float(math.hypot(vel[0], vel[1])),
                    math.degrees(math.atan2(vel[1], vel[0])) % 360.0, 0.3, 0.4, 3, 10))
        # After the step's sensor samples, as the simulator's hook does: a batch due now carries them.
        c0 = time.perf_counter()
        mirror.on_step(t, v, u_list, status, clock)
        worst_call_s = max(worst_call_s, timed(c0))
        if i == 1:
            # The first step's one-time costs (loading the compiled kernels, the first sensor samples and
            # mirror calls) are not a deficit for the pacer to catch up.
            wall0 = win_t0 = time.perf_counter()
        if a.speed > 0:
            ahead_s = v.t_us * 1e-6 / a.speed - (time.perf_counter() - wall0)
            if ahead_s > 0.002:
                time.sleep(ahead_s)
        if a.rtf_window:
            now = time.perf_counter()
            if now - win_t0 >= a.rtf_window:
                print(json.dumps({"wall_s": now - wall0, "rtf": (v.t_us - win_sim0) * 1e-6 / (now - win_t0),
                                  "worst_mirror_call_ms": worst_call_s * 1e3,
                                  "slow_mirror_calls": slow_calls[0]}), flush=True)
                win_t0, win_sim0, worst_call_s, slow_calls[0] = now, v.t_us, 0.0, 0
    if log is not None:
        log.close()
    mirror.flush()
    print(json.dumps({"done": True, "t_us": v.t_us, "published": mirror.published, "dropped": mirror.dropped,
                      "wall_s": time.perf_counter() - wall0}), flush=True)
    time.sleep(a.linger)
    mirror.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
