"""The HIL simulator loop: mavsitl as a PX4 SITL backend (the PX4 simulator MAVLink API).

System state:  the vehicle (physics truth), the sensor suite, the link (peer, lockstep flag, the
               actuator messages received but not yet consumed), counters.
System input:  HIL_ACTUATOR_CONTROLS (motor commands u ∈ [0, 1] in PX4 output order), HEARTBEAT,
               COMMAND_LONG SET_MESSAGE_INTERVAL, from the transport.
System output: HIL_SENSOR every 4 ms simulated, HIL_GPS at the GPS rate, HIL_STATE_QUATERNION at the
               requested interval, HEARTBEAT at 1 Hz simulated; an optional ``on_step`` callback per block.
Parameters:    :class:`HilOptions`.

One block (4000 µs, one HIL_SENSOR): physics advances in 1 ms steps up to each sensor event
(``SensorSuite.next_event_us``), the suite samples at that instant, and at the block's end the block's
newest samples go out; mag and baro are flagged only in the block in which they are new.

Clock:
- Link opens → HIL_SENSOR streams at once, free-running at ``speed`` (real time for ``max``, so PX4's
  boot scripts, which run on wall time, see a sane clock).
- First HIL_ACTUATOR_CONTROLS → lockstep: each further block waits for one actuator message. With
  ``speed`` set the block's HIL_SENSOR also waits for its wall-clock instant; with ``max`` it goes as
  soon as the physics is done.
- A wait longer than ``lockstep_timeout_s`` is logged with the HIL_SENSOR time it waits to be answered.
  Over TCP the wait goes on (a paused PX4 resumes; a dead one closes the socket). Over UDP, where a dead
  peer is silent, the link falls back to free-running so a restarted autopilot can boot.
- Peer lost (TCP) → the vehicle stays as it was, paused, motors off; the next connection starts a new
  free-run. PX4 itself never reconnects: restart PX4 after restarting mavsitl.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import gc
import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from mavsitl.clock import Pacer
from mavsitl.link import hil
from mavsitl.link.transport import Transport, TransportError, UriError, open_transport, parse_uri

log = logging.getLogger("mavsitl.hil")

DEFAULT_TCP_URI = "tcpin:127.0.0.1:4560"
BLOCK_US = hil.HIL_SENSOR_PERIOD_US
SPIN_WAIT_S = 5e-4  # --speed max: busy-poll this long for the actuator answer before blocking


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class HilOptions:
    hil_uri: str = DEFAULT_TCP_URI  # base URI; its port is shifted by ``instance``
    instance: int = 0  # PX4's -i N: port + N, system id 1 + N
    speed: float | None = 1.0  # simulated s per wall s; None = as fast as the autopilot answers
    seed: int = 0
    airframe: str = "iris"
    lockstep_timeout_s: float = 5.0
    truth_interval_us: int = 5000  # HIL_STATE_QUATERNION default interval (0 = off) until asked
    status_interval_s: float = 10.0  # wall s between status lines (0 = only at exit)
    heartbeat_interval_us: int = 1_000_000
    duration_s: float | None = None  # simulated s, None = until stopped
    utc_epoch_us: int | None = None  # UNIX µs of simulated t = 0 for HIL_GPS; None = wall clock at start
    physics_dt_us: int = 1000
    home: Any = None  # geodesy.Home; None = PX4's default home
    sensors_file: str | None = None  # applied over the airframe file's [sensors] table

    def __post_init__(self) -> None:
        parse_uri(self.hil_uri)
        if self.instance < 0:
            raise ValueError(f"instance: expected an integer >= 0, got {self.instance}")
        if self.speed is not None and not self.speed > 0:
            raise ValueError(f"speed: expected a number > 0 or None (max), got {self.speed}")
        if not self.lockstep_timeout_s > 0:
            raise ValueError(f"lockstep_timeout_s: expected a number > 0, got {self.lockstep_timeout_s}")
        if self.truth_interval_us < 0:
            raise ValueError(f"truth_interval_us: expected >= 0 (0 = off), got {self.truth_interval_us}")
        if BLOCK_US % self.physics_dt_us:
            raise ValueError(f"physics_dt_us: expected a divisor of {BLOCK_US}, got {self.physics_dt_us}")

    @property
    def link_uri(self):
        return parse_uri(self.hil_uri).with_port_offset(self.instance)

    @property
    def system_id(self) -> int:
        return 1 + self.instance


@dataclasses.dataclass(slots=True)
class HilCounters:
    blocks: int = 0
    sensor_sent: int = 0
    mag_flagged: int = 0
    baro_flagged: int = 0
    gps_sent: int = 0
    truth_sent: int = 0
    heartbeats_sent: int = 0
    actuators_received: int = 0
    actuator_time_mismatch: int = 0
    heartbeats_received: int = 0
    commands_received: int = 0
    other_messages: int = 0
    lockstep_timeouts: int = 0
    free_run_blocks: int = 0
    lockstep_blocks: int = 0


@dataclasses.dataclass(frozen=True, slots=True)
class HilBlock:
    """What one block produced: the samples sent (None when not new) and the controls applied."""

    t_us: int
    imu: Any
    mag: Any
    baro: Any
    gps: Any
    controls: np.ndarray
    armed: bool


class HilServer:
    """The simulator side of the HIL link. Use ``run(stop_event)`` in a thread (or the main thread),
    or ``start()``/``stop()``; ``snapshot()`` gives consistent counters from another thread."""

    def __init__(
        self,
        vehicle: Any,
        sensors: Any,
        options: HilOptions = HilOptions(),
        *,  # noqa: B008
        home: Any = None,
        transport: Transport | None = None,
        on_step: Callable[[Any, HilBlock, np.ndarray], None] | None = None,
        status: Callable[[str], None] | None = None,
    ) -> None:
        from mavsitl.geodesy import Home, LocalFrame

        self.vehicle = vehicle
        self.sensors = sensors
        self.options = options
        self.home = home if home is not None else Home()
        self._frame = LocalFrame(self.home)
        self.on_step = on_step
        self._status = status
        self._transport = transport
        self.codec = hil.HilCodec(options.system_id, 51)  # 51: a free component id, as jMAVSim
        self.counters = HilCounters()
        self.control_counters = hil.ControlCounters()
        n = vehicle.airframe.n_rotors
        self.n_motors = n
        self._u = np.zeros(n)
        self._zero_u = np.zeros(n)
        self.armed = False
        self.lockstep = False
        self._pending: collections.deque = collections.deque()
        self._unanswered: collections.deque = collections.deque(maxlen=256)
        self._generation = -1
        self._truth_interval_us = options.truth_interval_us
        self._next_truth_us = 0
        self._next_heartbeat_us = 0
        self._last_sensor_t_us = -1
        self._utc_epoch_us = options.utc_epoch_us
        self.pacer = Pacer(options.speed)
        self.free_pacer = Pacer(options.speed if options.speed is not None else 1.0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._imu = None
        self._heartbeat = hil.to_mavlink_heartbeat(hil.mav_type_for_rotors(n))
        self._steps_per_block = BLOCK_US // options.physics_dt_us
        self._wall_start: float | None = None
        self._sim_start_us = vehicle.t_us
        self._last_status_wall = 0.0
        self._last_status_sim_us = vehicle.t_us
        self._waiting_since: float | None = None
        self.error: BaseException | None = None

    # Lifecycle ----------------------------------------------------------------------------------------

    @property
    def transport(self) -> Transport:
        if self._transport is None:
            self._transport = open_transport(
                self.options.link_uri, peer_timeout_s=self.options.lockstep_timeout_s
            )
        return self._transport

    def open(self) -> HilServer:
        """Open the transport now (raises UriError/TransportError) rather than in ``run``, and load the
        compiled physics kernel, so the first HIL_SENSOR leaves within milliseconds of a connection."""
        _ = self.transport
        from mavsitl.physics.model import Vehicle

        v = self.vehicle
        if isinstance(v, Vehicle):
            Vehicle(v.airframe, level=v.level, dt_us=v.dt_us).step(1)
        return self

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()

    def start(self) -> HilServer:
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_guarded, name="mavsitl-hil", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"HIL server thread did not stop within {timeout_s} s")
            self._thread = None
        self.close()

    def __enter__(self) -> HilServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run_guarded(self) -> None:
        try:
            self.run(self._stop)
        except BaseException as exc:  # surfaced to the owner through .error
            self.error = exc
            log.exception("HIL server stopped on an error")

    # The loop -----------------------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> HilCounters:
        """Serve until ``stop`` is set or ``duration_s`` (default: options.duration_s) simulated seconds."""
        stop = stop or self._stop
        duration_s = self.options.duration_s if duration_s is None else duration_s
        end_us = None if duration_s is None else self.vehicle.t_us + int(round(duration_s * 1e6))
        tr = self.transport
        if self._utc_epoch_us is None:
            self._utc_epoch_us = int(time.time() * 1e6) - self.vehicle.t_us
        self._wall_start = time.perf_counter()
        self._last_status_wall = self._wall_start
        status_every = self.options.status_interval_s
        while not stop.is_set():
            if end_us is not None and self.vehicle.t_us >= end_us:
                break
            if not tr.connected:
                self._on_peer_lost()
                self._process(tr.recv(0.05), tr)
                continue
            if tr.generation != self._generation:
                self._on_new_peer(tr.generation)
            if self.lockstep:
                if not self._await_actuator(tr, stop):
                    continue
            elif not self._drain(tr):
                continue
            self._block()
            if status_every > 0 and self._status is not None:
                now = time.perf_counter()
                if now - self._last_status_wall >= status_every:
                    self._status(self.status_line(now))
        return self.counters

    def _on_new_peer(self, generation: int) -> None:
        self._generation = generation
        self.codec.reset()
        self._pending.clear()
        self._unanswered.clear()
        self.lockstep = False
        self.free_pacer.reanchor(self.vehicle.t_us)
        self._next_heartbeat_us = self.vehicle.t_us

    def _on_peer_lost(self) -> None:
        if self.lockstep or self.armed or self._u.any():
            self.lockstep = False
            self.armed = False
            self._u[:] = 0.0
            self.vehicle.set_motor_commands(self._zero_u)

    def _drain(self, tr: Transport) -> bool:
        """Free-run: take whatever arrived; the newest actuator message starts the lockstep. False when
        the block must wait (lockstep started with HIL_SENSORs still unanswered)."""
        data = tr.recv(0.0)
        while data:
            self._process(data, tr)
            data = tr.recv(0.0)
        if not self._pending:
            return True
        msg = self._pending[-1]
        self._pending.clear()
        stale = self._apply(msg)
        self.lockstep = True
        self.pacer.reanchor(self.vehicle.t_us)
        log.info("lockstep on at t = %.3f s (first HIL_ACTUATOR_CONTROLS)", self.vehicle.t_us * 1e-6)
        # HIL_SENSORs sent in free-run after the one just answered are still in flight: wait for their
        # answers before stepping, so the autopilot is not left one step behind for the whole flight.
        return not stale

    def _await_actuator(self, tr: Transport, stop: threading.Event) -> bool:
        """Block until one HIL_ACTUATOR_CONTROLS is available and apply it. False if the wait ended
        otherwise (stop, lost peer, UDP timeout fallback)."""
        pending = self._pending
        while pending:
            if not self._apply(pending.popleft()):
                return True
        if self.options.speed is None:
            # As fast as possible: poll a little before blocking. A blocked thread's wake-up costs
            # ~50 µs on a VM, a large part of the ~100 µs exchange; at a set speed the wait is free.
            spin_end = time.perf_counter() + SPIN_WAIT_S
            while time.perf_counter() < spin_end:
                data = tr.recv(0.0)
                if data:
                    self._process(data, tr)
                    while pending:
                        if not self._apply(pending.popleft()):
                            return True
        t0 = time.monotonic()
        timeout = self.options.lockstep_timeout_s
        next_report = t0 + timeout
        while True:
            data = tr.recv(0.05)
            if data:
                self._process(data, tr)
                while pending:
                    if not self._apply(pending.popleft()):
                        return True
                    t0 = time.monotonic()  # a (stale) answer is progress
            if not tr.connected or tr.generation != self._generation or stop.is_set():
                return False
            now = time.monotonic()
            if now >= next_report:
                self.counters.lockstep_timeouts += 1
                log.warning(
                    "lockstep: no HIL_ACTUATOR_CONTROLS for %.1f s; awaiting the answer to HIL_SENSOR "
                    "time_usec=%d (t = %.3f s) from %s",
                    now - t0,
                    self._last_sensor_t_us,
                    self._last_sensor_t_us * 1e-6,
                    tr.describe(),
                )
                if tr.is_datagram:
                    log.warning(
                        "lockstep: UDP peer presumed gone; free-running until the next actuator message"
                    )
                    tr.drop_peer()
                    self._on_peer_lost()
                    if tr.connected:
                        self._generation = tr.generation
                        self.codec.reset()
                        self.free_pacer.reanchor(self.vehicle.t_us)
                    return False
                next_report = now + timeout

    def _process(self, data: bytes, tr: Transport) -> None:
        if not data:
            return
        c = self.counters
        for msg in self.codec.feed(data, datagram=tr.is_datagram):
            mid = msg._header.msgId
            if mid == hil.MSG_HIL_ACTUATOR_CONTROLS:
                self._pending.append(msg)
                c.actuators_received += 1
            elif mid == hil.MSG_HEARTBEAT:
                c.heartbeats_received += 1
            elif mid == hil.MSG_COMMAND_LONG:
                c.commands_received += 1
                self._command(msg, tr)
            else:
                c.other_messages += 1

    def _command(self, msg: Any, tr: Transport) -> None:
        from pymavlink.dialects.v20 import common as m2

        if msg.command == m2.MAV_CMD_SET_MESSAGE_INTERVAL and int(msg.param1) == hil.MSG_HIL_STATE_QUATERNION:
            interval = msg.param2
            if interval < 0:
                self._truth_interval_us = 0
            elif interval == 0:
                self._truth_interval_us = self.options.truth_interval_us
            else:
                self._truth_interval_us = int(interval)
            self._next_truth_us = self.vehicle.t_us
            log.info("HIL_STATE_QUATERNION interval set to %d µs", self._truth_interval_us)
            result = m2.MAV_RESULT_ACCEPTED
        else:
            result = m2.MAV_RESULT_UNSUPPORTED
        tr.send(self.codec.pack(hil.to_mavlink_command_ack(msg.command, result)))

    def _apply(self, msg: Any) -> bool:
        """Apply the controls; True when they answer an older HIL_SENSOR than the newest one sent."""
        unanswered = self._unanswered
        t = msg.time_usec
        stale = False
        if t in unanswered:
            while unanswered.popleft() != t:
                pass
            stale = bool(unanswered)
        else:
            # Not one of ours (an autopilot with its own clock): never hold the simulation on it.
            if self.lockstep:
                self.counters.actuator_time_mismatch += 1
            unanswered.clear()
        self.armed = bool(msg.mode & hil.ARMED_FLAG)
        if self.armed:
            hil.sanitize_motor_controls(msg.controls, self.n_motors, self._u, self.control_counters)
        else:
            self._u[:] = 0.0
        self.vehicle.set_motor_commands(self._u)
        return stale

    def _block(self) -> None:
        """Physics and sensors for one 4 ms block, then the messages of its end instant."""
        from mavsitl.block import advance_block

        v = self.vehicle
        imu, mag, baro, gps = advance_block(v, self.sensors, BLOCK_US)
        if imu is None:
            imu = self._imu  # an IMU slower than 250 Hz: repeat its last sample, as a real driver would
            if imu is None:
                imu = _zero_imu(v.t_us)
        self._imu = imu
        t = v.t_us
        c = self.counters
        c.blocks += 1
        if self.lockstep:
            c.lockstep_blocks += 1
            pacer = self.pacer
        else:
            c.free_run_blocks += 1
            pacer = self.free_pacer
        pack = self.codec.pack
        out = pack(hil.to_mavlink_hil_sensor(t, imu, mag, baro))
        if mag is not None:
            c.mag_flagged += 1
        if baro is not None:
            c.baro_flagged += 1
        if gps is not None:
            out += pack(hil.to_mavlink_hil_gps(self._utc_epoch_us + gps.t_us, gps))
            c.gps_sent += 1
        if self._truth_interval_us and t >= self._next_truth_us:
            out += pack(hil.to_mavlink_hil_state_quaternion(self._truth(v)))
            c.truth_sent += 1
            self._next_truth_us += self._truth_interval_us
            if self._next_truth_us <= t:
                self._next_truth_us = t + self._truth_interval_us
        if t >= self._next_heartbeat_us:
            out += pack(self._heartbeat)
            c.heartbeats_sent += 1
            self._next_heartbeat_us = t + self.options.heartbeat_interval_us
        pacer.wait_until(t)
        self._transport.send(out)
        pacer.record(t)
        self._last_sensor_t_us = t
        self._unanswered.append(t)
        c.sensor_sent += 1
        if self.on_step is not None:
            self.on_step(v, HilBlock(t, imu, mag, baro, gps, self._u.copy(), self.armed), self._u)

    def _truth(self, v: Any) -> hil.TruthSample:
        p = v.p_ned_m
        lat, lon, alt = self._frame.to_geodetic(float(p[0]), float(p[1]), float(p[2]))
        vel = v.v_ned_m_s
        return hil.TruthSample(
            t_us=v.t_us,
            q_nb_wxyz=v.q_nb_wxyz,
            w_frd_rad_s=v.w_frd_rad_s,
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=alt,
            v_ned_m_s=vel,
            a_ned_m_s2=v.a_ned_m_s2,
            airspeed_m_s=float(np.sqrt(vel @ vel)),
        )

    # Reporting ------------------------------------------------------------------------------------------

    def snapshot(self) -> dict:
        """All counters as one flat dict (link, stream, controls, clock)."""
        d = dataclasses.asdict(self.counters)
        d.update({f"link_{k}": v for k, v in dataclasses.asdict(self.codec.stream.counters).items()})
        d.update({f"controls_{k}": v for k, v in dataclasses.asdict(self.control_counters).items()})
        if self._transport is not None:
            d.update({f"transport_{k}": v for k, v in dataclasses.asdict(self._transport.counters).items()})
        d["t_us"] = self.vehicle.t_us
        d["lockstep"] = self.lockstep
        d["armed"] = self.armed
        d["pacer_resyncs"] = self.pacer.resyncs + self.free_pacer.resyncs
        return d

    def realtime_factor(self) -> float:
        if self._wall_start is None:
            return float("nan")
        wall = time.perf_counter() - self._wall_start
        return (self.vehicle.t_us - self._sim_start_us) * 1e-6 / wall if wall > 0 else float("nan")

    def status_line(self, now: float | None = None) -> str:
        now = time.perf_counter() if now is None else now
        dwall = now - self._last_status_wall
        dsim = (self.vehicle.t_us - self._last_status_sim_us) * 1e-6
        self._last_status_wall, self._last_status_sim_us = now, self.vehicle.t_us
        c, sc, cc = self.counters, self.codec.stream.counters, self.control_counters
        tc = self._transport.counters if self._transport is not None else None
        rtf = dsim / dwall if dwall > 0 else float("nan")
        mode = (
            "lockstep"
            if self.lockstep
            else ("free-run" if self._transport and self._transport.connected else "waiting for autopilot")
        )
        parts = [
            f"t={self.vehicle.t_us * 1e-6:.3f}s",
            f"rtf={rtf:.2f} (avg {self.realtime_factor():.2f})",
            mode,
            "armed" if self.armed else "disarmed",
            f"sent sensor={c.sensor_sent} gps={c.gps_sent} truth={c.truth_sent} hb={c.heartbeats_sent}",
            f"recv actuator={c.actuators_received} hb={c.heartbeats_received} cmd={c.commands_received}",
            f"link-errors crc={sc.bad_crc} unknown={sc.unknown} truncated={sc.truncated} "
            f"garbage-bytes={sc.garbage_bytes}",
            f"controls nan={cc.non_finite} clamped={cc.clamped}",
            f"lockstep-timeouts={c.lockstep_timeouts}",
        ]
        if tc is not None:
            parts.append(f"connections={tc.connections} refused={tc.refused_peers + tc.foreign_datagrams}")
        if self.pacer.realtime:
            parts.append(f"jitter p99={self.pacer.jitter.percentile_ms(99):.3f}ms")
        return "  ".join(parts)


def _zero_imu(t_us: int):
    from mavsitl.sensors.samples import ImuSample

    return ImuSample(t_us, np.zeros(3), np.zeros(3))


# ---------------------------------------------------------------------------------------------------
# Command line (the lead's `mavsitl run --autopilot px4` calls these)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The HIL-only options of `mavsitl run --autopilot px4` (the common ones are the CLI's)."""
    g = parser.add_argument_group(
        "PX4 / external autopilot over HIL (--autopilot px4)",
        "PX4 SITL's simulator MAVLink API over TCP or UDP, MAVLink 2, lockstep. The port in --hil is the "
        "base: --instance N adds N (PX4 'px4 -i N' connects to TCP 4560+N). PX4 never reconnects: restart "
        "PX4 after restarting mavsitl. For --speed X, start PX4 with PX4_SIM_SPEED_FACTOR=X.",
    )
    g.add_argument(
        "--hil",
        default=DEFAULT_TCP_URI,
        metavar="URI",
        help="HIL link: tcpin:HOST:PORT (default tcpin:127.0.0.1:4560: mavsitl listens, PX4 "
        "connects), udpout:HOST:PORT (send to the port the autopilot binds, PX4's "
        "'simulator_mavlink start -u 14560') or udpin:HOST:PORT (bind, answer the sender)",
    )
    g.add_argument(
        "--lockstep-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="log a lockstep wait for HIL_ACTUATOR_CONTROLS longer than S wall seconds; over UDP "
        "the peer is then presumed gone and mavsitl free-runs (default 5)",
    )
    g.add_argument(
        "--truth-interval",
        type=int,
        default=5000,
        metavar="US",
        help="HIL_STATE_QUATERNION interval in µs until the autopilot asks with "
        "SET_MESSAGE_INTERVAL (default 5000, as PX4 asks; 0 = off)",
    )
    g.add_argument(
        "--status-interval",
        type=float,
        default=10.0,
        metavar="S",
        help="print counters and the real-time factor every S wall seconds (default 10; 0 = only at exit)",
    )


def _arg(args: argparse.Namespace, name: str, default: Any) -> Any:
    v = getattr(args, name, None)
    return default if v is None else v


def options_from_args(args: argparse.Namespace) -> HilOptions:
    speed = getattr(args, "speed_factor", None) if hasattr(args, "speed_factor") else 1.0
    return HilOptions(
        hil_uri=_arg(args, "hil", DEFAULT_TCP_URI),
        instance=_arg(args, "instance", 0),
        speed=speed,
        seed=_arg(args, "seed", 0),
        airframe=_arg(args, "airframe", "iris"),
        lockstep_timeout_s=_arg(args, "lockstep_timeout", 5.0),
        truth_interval_us=_arg(args, "truth_interval", 5000),
        status_interval_s=_arg(args, "status_interval", 10.0),
        duration_s=getattr(args, "duration", None),
        home=getattr(args, "home_obj", None),
        sensors_file=getattr(args, "sensors", None),
    )


def px4_start_hint(options: HilOptions, port: int) -> list[str]:
    """The lines that tell a user how to start PX4 against this link."""
    u = options.link_uri
    n = options.instance
    speed_env = f"PX4_SIM_SPEED_FACTOR={options.speed:g} " if options.speed not in (None, 1.0) else ""
    lines = []
    if u.scheme == "tcpin":
        host_env = "" if u.host in ("127.0.0.1", "localhost", "0.0.0.0") else f"PX4_SIM_HOSTNAME={u.host} "
        if port != 4560 + n:
            lines.append(
                f"  note: PX4 -i {n} connects to TCP {4560 + n}; this link listens on {port} "
                f"(use --instance {port - 4560} or the default port)"
                if port >= 4560
                else f"  note: PX4 connects to TCP 4560+N; this link listens on {port}"
            )
        lines.append(
            f"  start PX4:  {speed_env}{host_env}make px4_sitl none_iris"
            + (
                ""
                if n == 0
                else f"   (instance {n}: {speed_env}{host_env}./build/px4_sitl_default/bin/px4 -i {n})"
            )
        )
    elif u.scheme == "udpout":
        lines.append(
            f"  start PX4 in UDP mode: it must bind UDP {port}: in PX4's shell, instead of the "
            f"default TCP: simulator_mavlink start -u {port}"
        )
        if speed_env:
            lines.append(f"  and set {speed_env.strip()} in PX4's environment")
    else:
        lines.append(
            f"  the autopilot sends to UDP {u.host}:{port} first; mavsitl answers the sender "
            f"(e.g. mavsitl autopilot --hil udpout:{u.host}:{port})"
        )
    if options.speed is None:
        lines.append(
            "  --speed max: lockstep as fast as the autopilot answers; PX4's wall-clock link "
            "timeouts do not scale (set PX4_SIM_SPEED_FACTOR to the expected factor)"
        )
    return lines


def run_hil(args: argparse.Namespace) -> int:
    """`mavsitl run --autopilot px4`: returns the exit code (2 with one error line for user errors)."""
    from mavsitl.config import ConfigError

    def fail(msg: str) -> int:
        print(f"mavsitl run: error: {msg}", file=sys.stderr)
        return 2

    try:
        options = options_from_args(args)
    except (UriError, ValueError) as exc:
        return fail(str(exc))
    try:
        server = build_server(options, status=print)
    except ConfigError as exc:
        return fail(str(exc))
    try:
        server.open()
    except (UriError, TransportError) as exc:
        return fail(str(exc))
    try:
        mirror = _open_mirror(args, options, server)
    except (ConfigError, ValueError) as exc:
        server.close()
        return fail(str(exc))
    tr = server.transport
    host, port = (
        tr.local_address
        if options.link_uri.scheme in ("tcpin", "udpin")
        else (options.link_uri.host, options.link_uri.port)
    )
    speed = (
        "max (lockstep, as fast as the autopilot answers)" if options.speed is None else f"{options.speed:g}x"
    )
    af = server.vehicle.airframe
    print(
        f"mavsitl {options.airframe} ({af.n_rotors} rotors) for an external autopilot, instance "
        f"{options.instance}, system id {options.system_id}, speed {speed}, seed {options.seed}"
    )
    if options.link_uri.scheme == "tcpin":
        print(
            f"  HIL: listening on TCP {host}:{port} (MAVLink 2; HIL_SENSOR 250 Hz, HIL_GPS, "
            f"HIL_STATE_QUATERNION in; HIL_ACTUATOR_CONTROLS out of the autopilot)"
        )
    elif options.link_uri.scheme == "udpout":
        print(
            f"  HIL: sending to UDP {host}:{port} from "
            f"{tr.local_address[0]}:{tr.local_address[1]} (MAVLink 2)"
        )
    else:
        print(f"  HIL: bound to UDP {host}:{port}; answering the sender (MAVLink 2)")
    for line in px4_start_hint(options, port):
        print(line)
    print(
        "  Ctrl-C stops; counters every "
        + (f"{options.status_interval_s:g} s" if options.status_interval_s > 0 else "run (at exit)"),
        flush=True,
    )
    print("  Zenoh mirror: " + ("on (mavsitl echo --list to see it)" if mirror is not None else "off"), flush=True)
    gc.freeze()  # the run's long-lived objects, out of the collector's scans (see mavsitl.cli.main)
    from mavsitl.cli import stop_on_sigterm

    stop = threading.Event()
    try:
        with stop_on_sigterm(stop.set):
            server.run(stop)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        if mirror is not None:
            mirror.close()
    print("final: " + server.status_line(), flush=True)
    return 0


def _open_mirror(args: argparse.Namespace, options: HilOptions, server: HilServer):
    """The Zenoh mirror of this HIL run, fed from the server's per-block hook (None when off or failed)."""
    from mavsitl.link import zenoh_mirror

    if not hasattr(args, "zenoh_listen"):  # a caller that built its own namespace without mirror options
        return None
    zopts = zenoh_mirror.options_from_args(args, options.instance)
    if not zopts.enabled:
        return None
    run_cfg = {"autopilot": "external (HIL)", "hil_uri": options.hil_uri, "seed": options.seed,
               "speed": options.speed, "instance": options.instance}
    mirror = zenoh_mirror.ZenohMirror.open(zopts, zenoh_mirror.make_info(server.vehicle.airframe, run_cfg),
                                           home=server.home)
    if mirror is None:
        return None
    wall0 = time.monotonic()
    last_armed = [False]

    def status() -> dict:
        return {"armed": last_armed[0], "mode": "EXTERNAL", "mission_item": -1,
                "battery_voltage_V": None, "battery_current_A": None, "battery_remaining_pct": None}

    def clock() -> dict:
        wall = max(time.monotonic() - wall0, 1e-9)
        return {"wall_time_s": wall, "real_time_factor": server.vehicle.t_us * 1e-6 / wall,
                "steps": server.vehicle.t_us // server.vehicle.dt_us, "links": server.snapshot()}

    def hook(vehicle: Any, block: HilBlock, u: np.ndarray) -> None:
        last_armed[0] = bool(block.armed)
        for kind in ("imu", "mag", "baro", "gps"):
            sample = getattr(block, kind)
            if sample is not None:
                mirror.publish_sensor(kind, sample)
        mirror.on_step(block.t_us, vehicle, u, status, clock)

    server.on_step = hook
    return mirror


def build_server(
    options: HilOptions,
    *,
    status: Callable[[str], None] | None = None,
    transport: Transport | None = None,
    on_step=None,
) -> HilServer:
    """Airframe, vehicle, sensor suite and server for ``options`` (the transport opens on ``open()``)."""
    from mavsitl.geodesy import Home
    from mavsitl.physics.airframe import airframe_path, load_airframe
    from mavsitl.physics.model import Vehicle
    from mavsitl.sensors.config import sensor_config_for_run
    from mavsitl.sensors.suite import SensorSuite

    af = load_airframe(options.airframe)
    vehicle = Vehicle(af, dt_us=options.physics_dt_us)
    home = options.home if options.home is not None else Home()
    rng = np.random.default_rng(options.seed)
    cfg = sensor_config_for_run(airframe_path(options.airframe), options.sensors_file)
    sensors = SensorSuite(cfg, rng, home, af.gravity_m_s2)
    return HilServer(
        vehicle, sensors, options, home=home, transport=transport, on_step=on_step, status=status
    )
