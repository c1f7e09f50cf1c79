"""A pymavlink stand-in for PX4 SITL's side of the HIL link; run as a separate process.

    python tests/px4_standin.py --hil tcp:127.0.0.1:4560 --mode echo --hover-u 0.68 --until-s 10

Independent of mavsitl's link code on purpose (raw sockets + pymavlink's own ``parse_buffer``), so it
cross-checks mavsitl's framing and units. Behaves as PX4 does on the wire: sends a HEARTBEAT and a
COMMAND_LONG SET_MESSAGE_INTERVAL(HIL_STATE_QUATERNION, --truth-us) on connect, answers every
HIL_SENSOR(id 0) with one HIL_ACTUATOR_CONTROLS(time_usec = that sensor's time, flags = lockstep).

Modes:
  echo        controls = --hover-u on every motor, armed (the bench's echo autopilot).
  controller  PD on HIL_STATE_QUATERNION only: take off to --alt-m and hold, level, heading held;
              mixer from PX4's geometry tables for --frame quad_x|iris|hexa_x|octa_x (PX4 motor order).
Faults: --withhold-after N --withhold-s S (stop answering for S wall seconds after N answers, reading
on); --garbage K (mix K bad frames, in thirds random / truncated / CRC-corrupted, into what it sends);
--nan-every N (motor 0 NaN in every Nth answer).

Output: ``--record FILE`` gets one JSON line per received message of interest; at exit one JSON line
with a summary goes to stdout. A udpin link prints ``PORT <n>`` first so the test learns the port.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import socket
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import common as m2

# PX4 geometry: (x, y) FRD and spin (+1 = CCW, KM > 0), in PX4 output order (reference §4).
FRAMES = {
    "quad_x": [((0.15, 0.15), 1), ((-0.15, -0.15), 1), ((0.15, -0.15), -1), ((-0.15, 0.15), -1)],
    "iris": [((0.1515, 0.245), 1), ((-0.1515, -0.1875), 1), ((0.1515, -0.245), -1), ((-0.1515, 0.1875), -1)],
    "hexa_x": [
        ((0.0, 0.5), -1),
        ((0.0, -0.5), 1),
        ((0.43, -0.25), -1),
        ((-0.43, 0.25), 1),
        ((0.43, 0.25), 1),
        ((-0.43, -0.25), -1),
    ],
    "octa_x": [
        ((0.924, 0.383), -1),
        ((-0.924, -0.383), -1),
        ((0.383, 0.924), 1),
        ((-0.924, 0.383), 1),
        ((0.924, -0.383), 1),
        ((-0.383, -0.924), 1),
        ((0.383, -0.924), -1),
        ((-0.383, 0.924), -1),
    ],
}


def mixer(frame: str) -> np.ndarray:
    """n×4 pseudo-inverse of the normalized effectiveness [thrust, roll, pitch, yaw] per rotor thrust."""
    cols = [(1.0, -y, x, 0.05 * s) for (x, y), s in FRAMES[frame]]
    B = np.array(cols).T
    return np.linalg.pinv(B)


class Link:
    def __init__(self, uri: str) -> None:
        scheme, host, port = uri.split(":")
        self.scheme, self.addr = scheme, (host, int(port))
        self.peer = None
        if scheme == "tcp":
            deadline = time.monotonic() + 10
            while True:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                try:
                    s.connect(self.addr)
                    break
                except OSError:
                    s.close()
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.01)
            self.sock = s
        elif scheme == "udpin":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(self.addr)
            print(f"PORT {self.sock.getsockname()[1]}", flush=True)
        elif scheme == "udpout":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.connect(self.addr)
            self.peer = self.addr
        else:
            raise SystemExit(f"px4_standin: unsupported URI {uri!r}")
        self.connected_wall = time.perf_counter()

    def recv(self, timeout_s: float) -> bytes:
        r, _, _ = select.select([self.sock], [], [], timeout_s)
        if not r:
            return b""
        try:
            if self.scheme == "udpin":
                data, self.peer = self.sock.recvfrom(65536)
                return data
            data = self.sock.recv(65536)
        except ConnectionRefusedError:
            return b""
        if not data and self.scheme == "tcp":
            raise EOFError
        return data

    def send(self, data: bytes) -> bool:
        """False when the datagram could not leave (no peer yet, or the port was refused)."""
        if self.scheme == "tcp":
            self.sock.sendall(data)
        elif self.scheme == "udpin":
            if self.peer is None:
                return False
            self.sock.sendto(data, self.peer)
        else:
            try:
                self.sock.send(data)
            except ConnectionRefusedError:
                return False
        return True


def garbage_frames(rng: np.random.Generator, mav: m2.MAVLink, k: int) -> list[bytes]:
    """k bad frames: random bytes (with a start marker), truncated real frames, CRC-corrupted ones."""
    out = []
    for i in range(k):
        kind = i % 3
        real = m2.MAVLink_hil_actuator_controls_message(int(rng.integers(1 << 40)), [0.5] * 16, 128, 1).pack(
            mav
        )
        if kind == 0:
            b = bytes(rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8))
            out.append(b"\xfd" + b)
        elif kind == 1:
            out.append(real[: int(rng.integers(1, len(real) - 1))])
        else:
            b = bytearray(real)
            j = int(rng.integers(10, len(b) - 2))
            b[j] ^= 0x5A
            out.append(bytes(b))
    return out


def euler(q):
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


class Controller:
    """Altitude + attitude PD (+ altitude I) on ground truth; outputs motor u in PX4 order."""

    def __init__(self, frame: str, hover_u: float, alt_m: float, climb_delay_s: float) -> None:
        self.M = mixer(frame)
        self.n = self.M.shape[0]
        self.hover_u = hover_u
        self.alt_m = alt_m
        self.climb_delay_s = climb_delay_s
        self.alt0 = None
        self.yaw0 = None
        self.integ = 0.0
        self.t_prev = None
        self.truth = None

    def controls(self, t_s: float) -> list[float]:
        tr = self.truth
        if tr is None:
            return [0.0] * self.n
        q, rates, alt_m, vz_up = tr
        if self.alt0 is None:
            self.alt0 = alt_m
            self.yaw0 = euler(q)[2]
        dt = 0.004 if self.t_prev is None else max(1e-4, min(0.05, t_s - self.t_prev))
        self.t_prev = t_s
        target = 0.0 if t_s < self.climb_delay_s else min(self.alt_m, (t_s - self.climb_delay_s) * 1.5)
        h = alt_m - self.alt0
        err = target - h
        self.integ = max(-0.3, min(0.3, self.integ + 0.3 * err * dt))
        roll, pitch, yaw = euler(q)
        tilt = max(0.5, math.cos(roll) * math.cos(pitch))
        thrust = (1.0 + 0.6 * err - 0.5 * vz_up + self.integ) / tilt
        thrust = max(0.1, min(1.8, thrust))
        dyaw = math.atan2(math.sin(yaw - self.yaw0), math.cos(yaw - self.yaw0))
        tau = np.array(
            [-6.0 * roll - 1.5 * rates[0], -6.0 * pitch - 1.5 * rates[1], -2.0 * dyaw - 1.0 * rates[2]]
        )
        # Normalized: 1 = hover thrust per rotor; torques scaled into rotor-thrust fractions.
        f = self.M @ np.array([thrust, 0.04 * tau[0], 0.04 * tau[1], 0.02 * tau[2]]) * self.n
        f = np.clip(f, 0.0, 3.0)
        return list(np.clip(self.hover_u * np.sqrt(f), 0.0, 1.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hil", required=True)
    ap.add_argument("--mode", choices=("echo", "controller"), default="echo")
    ap.add_argument("--hover-u", type=float, default=0.5)
    ap.add_argument("--n-motors", type=int, default=4)
    ap.add_argument("--frame", default="iris")
    ap.add_argument("--alt-m", type=float, default=5.0)
    ap.add_argument("--climb-delay-s", type=float, default=1.0)
    ap.add_argument("--truth-us", type=float, default=5000)
    ap.add_argument("--until-s", type=float, default=None, help="exit after a HIL_SENSOR at this sim time")
    ap.add_argument("--max-wall-s", type=float, default=120.0)
    ap.add_argument("--no-reply", action="store_true", help="never answer (stay in free-run)")
    ap.add_argument("--withhold-after", type=int, default=-1)
    ap.add_argument("--withhold-s", type=float, default=0.0)
    ap.add_argument("--garbage", type=int, default=0)
    ap.add_argument("--garbage-seed", type=int, default=1)
    ap.add_argument("--nan-every", type=int, default=0)
    ap.add_argument("--record", default=None)
    ap.add_argument("--record-fields", action="store_true", help="record every field of sensor/gps/truth")
    args = ap.parse_args(argv)

    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    link = Link(args.hil)
    rec = open(args.record, "w") if args.record else None
    ctl = (
        Controller(args.frame, args.hover_u, args.alt_m, args.climb_delay_s)
        if args.mode == "controller"
        else None
    )
    n = ctl.n if ctl else args.n_motors
    rng = np.random.default_rng(args.garbage_seed)
    bad = garbage_frames(rng, mav, args.garbage) if args.garbage else []
    bad_i = 0
    hello = m2.MAVLink_heartbeat_message(m2.MAV_TYPE_QUADROTOR, m2.MAV_AUTOPILOT_PX4, 0, 0, 3, 3).pack(
        mav
    ) + m2.MAVLink_command_long_message(
        0, 0, m2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, args.truth_us, 0, 0, 0, 0, 0
    ).pack(mav)
    stats = {
        "sensor": 0,
        "gps": 0,
        "truth": 0,
        "heartbeat": 0,
        "ack": 0,
        # The hello is repeated until the first HIL_SENSOR comes, and each COMMAND_LONG sent is owed its
        # own COMMAND_ACK; how many went out depends on timing.
        "commands_sent": 0,
        "replies": 0,
        "bad": 0,
        "first_sensor_after_connect_s": None,
        "mag_flagged": 0,
        "baro_flagged": 0,
        "time_steps_ok": 0,
        "time_steps_bad": 0,
        "garbage_sent": 0,
    }

    def say_hello() -> None:
        stats["commands_sent"] += link.send(hello)

    say_hello()
    last_t = None
    wall_end = time.monotonic() + args.max_wall_s
    withhold_until = None
    hello_again = time.monotonic() + 0.2
    if ctl is not None:
        traj = []
    try:
        while time.monotonic() < wall_end:
            try:
                data = link.recv(0.2)
            except EOFError:
                break
            if not data:
                if link.scheme == "udpout" and stats["sensor"] == 0 and time.monotonic() > hello_again:
                    say_hello()
                    hello_again = time.monotonic() + 0.2
                continue
            if link.scheme == "udpin" and stats["sensor"] == 0:
                say_hello()  # PX4 -u learns the simulator's address from its first datagram
            msgs = mav.parse_buffer(data) or []
            done = False
            for msg in msgs:
                mid = msg.get_msgId()
                if mid == m2.MAVLINK_MSG_ID_HIL_SENSOR:
                    now = time.perf_counter()
                    if stats["sensor"] == 0:
                        stats["first_sensor_after_connect_s"] = now - link.connected_wall
                        # perf_counter is CLOCK_MONOTONIC, comparable with the test process's clock.
                        stats["first_sensor_wall"] = now
                        stats["first_sensor_before_reply"] = stats["replies"] == 0
                    stats["sensor"] += 1
                    t = msg.time_usec
                    if last_t is not None:
                        stats["time_steps_ok" if t - last_t == 4000 else "time_steps_bad"] += 1
                    last_t = t
                    f = msg.fields_updated
                    stats["mag_flagged"] += (f & 0x1C0) == 0x1C0
                    stats["baro_flagged"] += (f & 0x1A00) == 0x1A00
                    if rec:
                        row = {"m": "S", "t": t, "w": now, "f": f}
                        if args.record_fields:
                            row.update(
                                {
                                    k: getattr(msg, k)
                                    for k in (
                                        "xacc",
                                        "yacc",
                                        "zacc",
                                        "xgyro",
                                        "ygyro",
                                        "zgyro",
                                        "xmag",
                                        "ymag",
                                        "zmag",
                                        "abs_pressure",
                                        "pressure_alt",
                                        "temperature",
                                        "id",
                                    )
                                }
                            )
                        rec.write(json.dumps(row) + "\n")
                    if args.until_s is not None and t >= args.until_s * 1e6:
                        done = True
                    if args.no_reply:
                        continue
                    if withhold_until is None and stats["replies"] == args.withhold_after:
                        withhold_until = time.monotonic() + args.withhold_s
                        # Keep reading, never answer, until the time is up; then answer this sensor.
                        while time.monotonic() < withhold_until:
                            more = link.recv(0.05)
                            for m in (mav.parse_buffer(more) or []) if more else []:
                                if m.get_msgId() == m2.MAVLINK_MSG_ID_HIL_SENSOR:
                                    stats["sensor_during_withhold"] = (
                                        stats.get("sensor_during_withhold", 0) + 1
                                    )
                    if ctl is not None:
                        u = ctl.controls(t * 1e-6)
                        if ctl.truth is not None:
                            traj.append((t, *ctl.truth[2:], *euler(ctl.truth[0])))
                    else:
                        u = [args.hover_u] * n
                    if args.nan_every and (stats["replies"] + 1) % args.nan_every == 0:
                        u = list(u)
                        u[0] = float("nan")
                    out = m2.MAVLink_hil_actuator_controls_message(
                        t, list(u) + [0.0] * (16 - len(u)), 128 | 1, 1
                    ).pack(mav)
                    if bad and bad_i < len(bad):
                        out = bad[bad_i] + out
                        bad_i += 1
                        stats["garbage_sent"] += 1
                    link.send(out)
                    stats["replies"] += 1
                    if rec:
                        rec.write(json.dumps({"m": "A", "t": t, "w": time.perf_counter()}) + "\n")
                elif mid == m2.MAVLINK_MSG_ID_HIL_GPS:
                    stats["gps"] += 1
                    if rec:
                        row = {"m": "G", "t": msg.time_usec}
                        if args.record_fields:
                            row.update(
                                {
                                    k: getattr(msg, k)
                                    for k in (
                                        "lat",
                                        "lon",
                                        "alt",
                                        "eph",
                                        "epv",
                                        "vel",
                                        "vn",
                                        "ve",
                                        "vd",
                                        "cog",
                                        "fix_type",
                                        "satellites_visible",
                                        "id",
                                    )
                                }
                            )
                        rec.write(json.dumps(row) + "\n")
                elif mid == m2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
                    stats["truth"] += 1
                    if ctl is not None:
                        ctl.truth = (
                            msg.attitude_quaternion,
                            (msg.rollspeed, msg.pitchspeed, msg.yawspeed),
                            msg.alt * 1e-3,
                            -msg.vz * 0.01,
                        )
                    if rec and args.record_fields:
                        rec.write(
                            json.dumps(
                                {
                                    "m": "Q",
                                    "t": msg.time_usec,
                                    "q": list(msg.attitude_quaternion),
                                    "lat": msg.lat,
                                    "lon": msg.lon,
                                    "alt": msg.alt,
                                }
                            )
                            + "\n"
                        )
                elif mid == m2.MAVLINK_MSG_ID_HEARTBEAT:
                    stats["heartbeat"] += 1
                elif mid == m2.MAVLINK_MSG_ID_COMMAND_ACK:
                    stats["ack"] += 1
                    stats["ack_result"] = msg.result
                elif mid < 0:
                    stats["bad"] += 1
            if done:
                break
    finally:
        if rec:
            rec.close()
        if ctl is not None and args.record:
            np.save(args.record + ".traj.npy", np.array(traj))
        link.sock.close()
    print(json.dumps(stats), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
