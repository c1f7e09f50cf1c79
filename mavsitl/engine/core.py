"""The engine: one block loop for every autopilot.

System state:  the vehicle (physics truth), the sensor suite, the backend (the autopilot behind its
               interface), the motor commands ``u`` held over the block, the clock ``t_us`` (the
               vehicle's), the battery, the log, hooks and timers.
System input:  the backend's motor commands, once per block; the run limits of :meth:`Engine.run`.
System output: the log (:class:`SimLog`, or rows streamed to a file), the ``on_step`` hooks after
               every block, the :meth:`Engine.add_timer` callbacks on their own simulated-time grid,
               the kept readings (:meth:`Engine.keep_readings`).
Parameters:    the vehicle, the sensor suite, the backend, home, the log rate, the battery spec, the
               wind (:class:`mavsitl.physics.wind.Wind`, acting through the vehicle's airspeed).

One block is the PX4 simulator API's lockstep step, 4000 µs (one HIL_SENSOR):

1. the backend says whether a block may run now (an external autopilot may not be connected yet);
2. physics advances 4000 µs with ``u`` held, in 1 ms steps up to each sensor event, and the sensor
   suite samples at each event (:func:`mavsitl.engine.block.advance_block`);
3. the pacer waits for the block end's wall-clock instant (real time, a factor; nothing at max);
4. the backend gets the samples new in the block (IMU at t; mag, baro, GPS when new) — what
   HIL_SENSOR(time_usec = t) and HIL_GPS carry — and returns the commands that answer them: the
   built-in autopilot computes them at once; an external one in lockstep is waited for;
5. ``u`` is applied for the next block; the battery, the log, the hooks and the due timers run.

So everything attached here — the log, the mirror, the battery, scenario events — works for every
backend at once, and the same seed gives the same flight in-process and over HIL, block for block.

A consumer that needs something only every few blocks (the Zenoh mirror: state at 50 Hz) registers a
timer rather than an ``on_step`` hook: a Python call per block costs ~0.2 µs, a due-time comparison
~40 ns.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import threading
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from mavsitl.engine.block import advance_block
from mavsitl.physics.battery import motor_power_W  # loaded with the sensors anyway; used every tick
from mavsitl.sensors.samples import SensorReadings
from mavsitl.sensors.suite import NEVER_US

BLOCK_US = 4000  # one HIL_SENSOR period (250 Hz), the autopilot's tick
GUST_STREAM = 0x6057  # the generator of a Wind made for an event's gust in calm air (unused: no turbulence)


class RunOutcome(enum.Enum):
    """Why :meth:`Engine.run` returned."""

    TIME = "the requested simulated time was reached"
    PREDICATE = "the predicate became true"
    STOPPED = "stop() was called"


class Backend(Protocol):
    """An autopilot behind the engine: the block's samples in, motor commands out, its status out.

    ``armed``, ``mode_name`` and ``mission_item`` are what the engine's consumers (the mirror, the
    log) read of it after each block; ``log_values`` fills the autopilot's columns of a log row."""

    name: str
    armed: bool
    mode_name: str
    mission_item: int | None

    def ready(self, engine: Engine) -> bool:
        """Whether a block may run now; may wait (≲ 50 ms) for the autopilot."""

    def exchange(self, engine: Engine, readings: SensorReadings) -> np.ndarray | None:
        """The block's samples, at ``engine.t_us``; the commands for the next block (None: keep)."""

    def log_values(self) -> tuple:
        """(est_p_ned_m, est_v_ned_m_s, est_q_nb_wxyz, sp_p_ned_m, sp_v_ned_m_s, thrust_N,
        custom_mode, landed_state) — NaN where the autopilot does not say."""

    def close(self) -> None: ...


def _arr(unit: str, doc: str) -> Any:
    return dataclasses.field(metadata={"unit": unit, "doc": doc})


@dataclasses.dataclass(frozen=True, slots=True)
class SimLog:
    """Time-aligned arrays (row i is one instant), units in the field metadata."""

    t_s: np.ndarray = _arr("s", "simulated time")
    p_ned_m: np.ndarray = _arr("m", "truth position, NED (N×3)")
    v_ned_m_s: np.ndarray = _arr("m/s", "truth velocity, NED")
    q_nb_wxyz: np.ndarray = _arr("1", "truth attitude FRD→NED (N×4)")
    w_frd_rad_s: np.ndarray = _arr("rad/s", "truth body rates, FRD")
    omega_rad_s: np.ndarray = _arr("rad/s", "rotor speeds (N×n, rotor order)")
    est_p_ned_m: np.ndarray = _arr("m", "estimated position, NED (NaN: the autopilot does not say)")
    est_v_ned_m_s: np.ndarray = _arr("m/s", "estimated velocity, NED")
    est_q_nb_wxyz: np.ndarray = _arr("1", "estimated attitude FRD→NED")
    sp_p_ned_m: np.ndarray = _arr("m", "position setpoint, NED (NaN: not controlled)")
    sp_v_ned_m_s: np.ndarray = _arr("m/s", "velocity setpoint / feed-forward, NED")
    u: np.ndarray = _arr("1", "motor commands per output channel, [0, 1] (N×n), applied from this instant")
    thrust_N: np.ndarray = _arr("N", "collective thrust commanded (NaN: the autopilot does not say)")
    armed: np.ndarray = _arr("1", "armed flag")
    custom_mode: np.ndarray = _arr("1", "PX4 custom_mode of the flight mode (0: unknown)")
    landed_state: np.ndarray = _arr("1", "MAV_LANDED_STATE_* (0: undefined)")
    battery_V: np.ndarray = _arr("V", "battery terminal voltage (NaN: no battery model)")
    on_ground: np.ndarray = _arr("1", "truth: the vehicle rests on the ground plane")
    wind_ned_m_s: np.ndarray = _arr("m/s", "the air's velocity at the vehicle, NED (mean, gusts, turbulence)")
    battery_A: np.ndarray = _arr("A", "battery current, positive discharging (NaN: no battery model)")
    battery_remaining: np.ndarray = _arr("1", "battery charge left, 0..1 (NaN: no battery model)")

    @property
    def n(self) -> int:
        return int(self.t_s.shape[0])

    def euler_rad(self) -> np.ndarray:
        """Truth (roll, pitch, yaw) per row (ZYX)."""
        return _euler(self.q_nb_wxyz)

    def est_euler_rad(self) -> np.ndarray:
        return _euler(self.est_q_nb_wxyz)

    def attitude_error_rad(self) -> np.ndarray:
        """Angle of the rotation between estimated and true attitude, per row."""
        q, e = self.q_nb_wxyz, self.est_q_nb_wxyz
        dot = np.abs(np.sum(q * e, axis=1)).clip(0.0, 1.0)
        return 2.0 * np.arccos(dot)

    def units(self) -> dict[str, str]:
        return {f.name: f.metadata["unit"] for f in dataclasses.fields(self)}

    def docs(self) -> dict[str, str]:
        return {f.name: f.metadata["doc"] for f in dataclasses.fields(self)}

    def between(self, t0_s: float, t1_s: float) -> SimLog:
        m = (self.t_s >= t0_s) & (self.t_s <= t1_s)
        return SimLog(**{f.name: getattr(self, f.name)[m] for f in dataclasses.fields(self)})


def _euler(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def log_widths(n_rotors: int) -> dict[str, int]:
    """Columns per SimLog field (0: one value per row)."""
    vec = {"p_ned_m": 3, "v_ned_m_s": 3, "q_nb_wxyz": 4, "w_frd_rad_s": 3, "est_p_ned_m": 3,
           "est_v_ned_m_s": 3, "est_q_nb_wxyz": 4, "sp_p_ned_m": 3, "sp_v_ned_m_s": 3,
           "omega_rad_s": n_rotors, "u": n_rotors, "wind_ned_m_s": 3}
    return {f.name: vec.get(f.name, 0) for f in dataclasses.fields(SimLog)}


def log_schema(n_rotors: int) -> Any:
    """The engine's log columns: SimLog's fields, their units and docs, per-row widths and dtypes."""
    from mavsitl.engine.recorder import LogSchema

    return LogSchema.from_fields(SimLog, log_widths(n_rotors),
                                 {"armed": np.bool_, "custom_mode": np.int64, "landed_state": np.int64,
                                  "on_ground": np.bool_})


def log_row(engine: Engine) -> tuple:
    """One log row of ``engine`` now, in SimLog's field order (the recorders copy the values)."""
    v, b = engine.vehicle, engine.backend
    est_p, est_v, est_q, sp_p, sp_v, thrust, custom_mode, landed_state = b.log_values()
    bat = engine.battery
    return (v.t_us * 1e-6, v.p_ned_m, v.v_ned_m_s, v.q_nb_wxyz, v.w_frd_rad_s, v.omega_rad_s, est_p, est_v,
            est_q, sp_p, sp_v, engine.u, thrust, b.armed, custom_mode, landed_state,
            math.nan if bat is None else bat.voltage_V, v.on_ground, v.wind_ned_m_s,
            math.nan if bat is None else bat.current_A, math.nan if bat is None else bat.remaining)


def log_metadata(engine: Engine, **extra: Any) -> dict:
    """What a log file says of its run besides the rows."""
    import mavsitl

    h = engine.home
    return {"mavsitl_version": mavsitl.__version__, "airframe": engine.airframe.name,
            "model_level": engine.level, "autopilot": engine.backend.name, "seed": engine.seed,
            "home": {"lat_deg": h.lat_deg, "lon_deg": h.lon_deg, "alt_msl_m": h.alt_msl_m},
            "log_rate_hz": engine.log_rate_hz, **extra}


class Engine:
    """Vehicle + SensorSuite + a Backend on one clock; ``with Engine(...) as engine: engine.run(...)``."""

    def __init__(
        self,
        vehicle: Any,
        sensors: Any,
        backend: Backend,
        *,
        home: Any,
        seed: int = 0,
        log_rate_hz: float = 50.0,
        battery: Any = None,
        keep_log: bool = True,
        wind: Any = None,
    ) -> None:
        if BLOCK_US % vehicle.dt_us:
            raise ValueError(f"physics_dt_us: expected a divisor of {BLOCK_US} µs, got {vehicle.dt_us}")
        if not (log_rate_hz >= 0 and math.isfinite(log_rate_hz)):
            raise ValueError(f"log_rate_hz: expected a finite number >= 0 (0 = no log), got {log_rate_hz}")
        self.vehicle = vehicle
        self.airframe = vehicle.airframe
        self.level = vehicle.level
        self.sensors = sensors
        self.backend = backend
        self.home = home
        self.seed = int(seed)
        self.battery = battery
        self.wind = None if wind is None or wind.cfg.calm else wind  # a mavsitl.physics.wind.Wind
        self.faults: Any = None  # mavsitl.engine.faults.Faults, made by the first inject_fault
        self.on_step: list[Callable[[Engine], None]] = []
        self._timers: list[list] = []  # [due_us, callback], see add_timer
        self._timer_due_us = NEVER_US
        self._kept_readings: list[SensorReadings] | None = None
        self.u = np.zeros(self.airframe.n_rotors)
        self.ticks = 0
        self._stop = False
        self._stop_event: threading.Event | None = None
        self._last_imu = None
        self.readings = SensorReadings()  # what the backend got at the last block
        self.pacer: Any = None  # the pacer of the run under way (None outside run or at max speed)
        self.last_pacer: Any = None  # the last run's, for its statistics
        self._log_every = 0 if log_rate_hz == 0 else max(1, round(1e6 / BLOCK_US / log_rate_hz))
        self.log_rate_hz = 0.0 if not self._log_every else 1e6 / BLOCK_US / self._log_every
        self._recorders: list[Any] = []
        self._memory = None
        if keep_log and self._log_every:
            from mavsitl.engine.recorder import MemoryLog

            self._memory = MemoryLog(log_schema(self.airframe.n_rotors))
        if self._memory is not None:
            self._recorders.append(self._memory)
        self._log: SimLog | None = None
        self._battery_last_us = vehicle.t_us
        self._v_max = float(self.airframe.motor.max_voltage_V)
        self._supply_V = self._v_max

    # Context manager -------------------------------------------------------------------------------

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Detach everything; close the streamed logs (written whole) and the backend."""
        self.on_step.clear()
        self._timers.clear()
        self._timer_due_us = NEVER_US
        self._kept_readings = None
        for rec in self._recorders:
            if rec is not self._memory:
                rec.close()
        self._recorders = [r for r in self._recorders if r is self._memory]
        self.backend.close()

    # Attachments ------------------------------------------------------------------------------------

    def record_to(self, writer: Any) -> None:
        """Stream every log row to ``writer`` (``add(row)`` in SimLog's field order, ``close()``), which
        the engine closes with itself. Needs a log rate > 0."""
        if not self._log_every:
            raise ValueError("record_to: the engine keeps no log (log_rate_hz = 0)")
        self._recorders.append(writer)

    def open_log(self, path: str, **metadata: Any) -> Any:
        """Stream the log to ``path`` (its extension picks the format); written whole when the engine
        closes, also after Ctrl-C or SIGTERM. Raises ValueError naming a path it cannot write."""
        from mavsitl.engine.recorder import open_log_writer

        writer = open_log_writer(path, log_schema(self.airframe.n_rotors), log_metadata(self, **metadata))
        self.record_to(writer)
        return writer

    def add_gust(self, gust: Any) -> None:
        """Add a :class:`mavsitl.physics.wind.GustSpec` (from its own start_s) to the air, calm air
        included (a gust needs no generator)."""
        if self.wind is None:
            from mavsitl.physics.wind import Wind, WindConfig

            self.wind = Wind(WindConfig(), np.random.default_rng([self.seed, GUST_STREAM]), BLOCK_US * 1e-6)
        self.wind.add_gust(gust)

    def inject_fault(self, spec: Any) -> None:
        """Add a :class:`mavsitl.engine.faults.FaultSpec` (active on its own start and duration). Its
        noise comes from a generator of its own, seeded by the run's seed, so the sensors' streams
        are the same with or without faults until a fault acts."""
        if self.faults is None:
            from mavsitl.engine.faults import FAULT_STREAM, Faults

            self.faults = Faults(self, np.random.default_rng([self.seed, FAULT_STREAM]))
        self.faults.inject(spec)

    def add_timer(self, callback: Callable[[Engine], int], first_us: int = 0) -> Callable[[], None]:
        """Call ``callback(engine)`` after the first block that ends at ``t_us >= first_us`` (a timer
        added by a timer runs from the next block on); it returns the simulated µs at which it wants its
        next call. Returns a function that removes the timer, also from inside a callback."""
        entry = [int(first_us), callback]
        self._timers.append(entry)
        self._timer_due_us = min(self._timer_due_us, entry[0])

        def remove() -> None:
            for i, e in enumerate(self._timers):
                if e is entry:
                    del self._timers[i]
                    break
            entry[1] = None  # a pass that is running skips it
            self._timer_due_us = min((e[0] for e in self._timers), default=NEVER_US)

        return remove

    def _run_timers(self) -> None:
        t = self.vehicle.t_us
        for entry in list(self._timers):
            callback = entry[1]
            if callback is not None and entry[0] <= t:
                nxt = int(callback(self))
                entry[0] = nxt if nxt > t else t + 1  # a callback cannot hold the loop on one block
        self._timer_due_us = min((e[0] for e in self._timers), default=NEVER_US)

    def keep_readings(self) -> list[SensorReadings]:
        """From now on every block appends what the backend got (``engine.readings``) to the returned
        list, which its one consumer empties (a timer does, on its own grid); see release_readings."""
        if self._kept_readings is not None:
            raise RuntimeError("keep_readings: the readings are already kept for another consumer")
        self._kept_readings = []
        return self._kept_readings

    def release_readings(self) -> None:
        """Stop keeping readings (the consumer of keep_readings is gone)."""
        self._kept_readings = None

    # Clock -----------------------------------------------------------------------------------------

    @property
    def t_us(self) -> int:
        return self.vehicle.t_us

    @property
    def t_s(self) -> float:
        return self.vehicle.t_us * 1e-6

    @property
    def physics_steps(self) -> int:
        return self.vehicle.t_us // self.vehicle.dt_us

    def stop(self) -> None:
        """Make :meth:`run` return after the current block (callable from a hook or a signal handler)."""
        self._stop = True

    def stop_requested(self) -> bool:
        """Whether the run under way is to end (a backend's wait ends early then)."""
        return self._stop or (self._stop_event is not None and self._stop_event.is_set())

    # The block -------------------------------------------------------------------------------------

    def tick(self) -> bool:
        """One block, if the backend is ready for it (see the module doc); False when it was not."""
        backend = self.backend
        if not backend.ready(self):
            return False
        v = self.vehicle
        wind = self.wind
        if wind is not None:
            # Held over the block (the air moves on its own grid, see physics.wind).
            v.set_wind(wind.step(v.t_us, v.p_ned_m, v.v_ned_m_s))
        faults = self.faults
        if faults is not None:
            faults.update(v.t_us)
        imu, mag, baro, gps = advance_block(v, self.sensors, BLOCK_US)
        if imu is None:
            imu = self._last_imu  # a slower IMU: repeat its last sample, as a real driver would
        self._last_imu = imu
        readings = SensorReadings(imu, mag, baro, gps)
        if faults is not None:
            readings = faults.readings(readings, v.t_us)
        self.readings = readings
        kept = self._kept_readings
        if kept is not None:
            kept.append(readings)
        pacer = self.pacer
        if pacer is not None:
            pacer.wait_until(v.t_us)
        u = backend.exchange(self, readings)
        if u is not None:
            self.u[:] = u
        v.set_motor_commands(self.u)
        bat = self.battery
        if bat is not None:
            t = v.t_us
            bat.step((t - self._battery_last_us) * 1e-6, motor_power_W(self.airframe, v))
            self._battery_last_us = t
            # The pack feeds the ESCs: its sagging voltage caps this block's motor voltage (MavFull:
            # the voltage at which pack and motors agree now; else the pack's at the last load).
            # Only a change below v_max changes anything.
            if self.level == "full":
                bus_V = bat.bus_voltage_V(self.airframe.motor, v.rotor_u, v.omega_rad_s, v.A5[6])
            else:
                bus_V = bat.voltage_V
            supply_V = min(bus_V, self._v_max)
            if supply_V != self._supply_V:
                self._supply_V = supply_V
                v.set_supply_voltage(supply_V)
        self.ticks += 1
        if self._log_every and self.ticks % self._log_every == 0 and self._recorders:
            row = log_row(self)
            for rec in self._recorders:
                rec.add(row)
            self._log = None
        for hook in self.on_step:
            hook(self)
        if v.t_us >= self._timer_due_us:
            self._run_timers()
        return True

    def run(
        self,
        until_us: int | None = None,
        predicate: Callable[[Engine], bool] | None = None,
        *,
        speed: float | None = None,
        max_us: int | None = None,
        stop_event: threading.Event | None = None,
    ) -> RunOutcome:
        """Run blocks until ``until_us`` (absolute simulated µs), the predicate is true, stop() or
        ``stop_event``.

        ``speed``: None = as fast as possible (an external autopilot in lockstep: as fast as it
        answers), else simulated seconds per wall second. ``max_us`` bounds a predicate run (raises
        TimeoutError when reached without the predicate).
        """
        if until_us is None and predicate is None and max_us is None and stop_event is None:
            raise ValueError(
                "run() needs until_us, a predicate, max_us or stop_event (it would never return)")
        from mavsitl.clock import Pacer

        self.pacer = Pacer(speed) if speed is not None else None
        if self.pacer is not None:
            self.pacer.start(self.t_us)
        self._stop = False
        self._stop_event = stop_event
        try:
            while True:
                if until_us is not None and self.t_us >= until_us:
                    return RunOutcome.TIME
                if max_us is not None and self.t_us >= max_us:
                    if predicate is not None and until_us is None:
                        raise TimeoutError(
                            f"run(): predicate still false at t = {self.t_s:.3f} s (max_us reached)"
                        )
                    return RunOutcome.TIME
                stepped = self.tick()
                if self.stop_requested():
                    return RunOutcome.STOPPED
                if stepped and predicate is not None and predicate(self):
                    return RunOutcome.PREDICATE
        finally:
            self.last_pacer, self.pacer = self.pacer, None

    def run_for(self, duration_s: float, **kw: Any) -> RunOutcome:
        return self.run(until_us=self.t_us + int(round(duration_s * 1e6)), **kw)

    # Log -----------------------------------------------------------------------------------------------

    @property
    def log(self) -> SimLog:
        """The rows kept in memory so far (empty when the engine keeps none)."""
        if self._log is None:
            if self._memory is None:
                from mavsitl.engine.recorder import MemoryLog

                return SimLog(**MemoryLog(log_schema(self.airframe.n_rotors)).arrays())
            self._log = SimLog(**self._memory.arrays())
        return self._log
