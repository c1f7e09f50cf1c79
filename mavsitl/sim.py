"""The in-process simulator: physics, sensors and the built-in autopilot on one integer-µs clock.

System state:  the vehicle (physics truth), the sensor suite, the autopilot, the clock ``t_us``.
System input:  commands to ``sim.autopilot`` between ticks (the ground-station link does this from an
               ``on_step`` hook); the run limits of :meth:`Simulator.run`.
System output: :class:`SimLog` (truth, estimate, setpoints and commands, time-aligned, with units),
               the ``on_step`` callbacks after every tick, the :meth:`Simulator.add_timer` callbacks
               on their own simulated-time grid, the kept readings (:meth:`Simulator.keep_readings`).
Parameters:    :meth:`Simulator.from_options` (airframe, model level, seed, sensor configuration,
               autopilot parameters, home, ``truth``, log rate, physics step).

One tick is the HIL lockstep block of :mod:`mavsitl.link.hil_server`, step for step, so that the
built-in autopilot flies the same trajectory in-process and as ``mavsitl autopilot --hil``:

1. physics advances 4000 µs with the motor commands u of the previous tick held, in 1 ms steps
   up to each sensor event, and the sensor suite samples at each event;
2. at the block's end t the autopilot receives the samples new in the block (IMU at t; mag, baro,
   GPS when new) — what HIL_SENSOR(time_usec = t) and HIL_GPS carry — and returns u;
3. the hooks run, then the timers that are due; u is applied to the motors for the next block.

A consumer that needs something only every few ticks (the Zenoh mirror: state at 50 Hz, sensor
batches) registers a timer rather than an ``on_step`` hook: a Python call per tick costs ~0.2 µs,
1.5 % of a tick at --speed max, while a due-time comparison costs ~40 ns.

Random numbers: ``numpy.random.default_rng(seed)`` is handed to the sensor suite, which spawns one
independent child per sensor (``SeedSequence.spawn``), so adding a sensor leaves the others'
streams unchanged; the HIL server seeds its suite the same way, so a seed gives the same sensor
streams in-process and over HIL. Later consumers (wind, scenarios) spawn further children.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl.autopilot.autopilot import Autopilot
from mavsitl.autopilot.params import AutopilotParams, ParameterStore, default_params
from mavsitl.block import advance_block
from mavsitl.geodesy import Home
from mavsitl.physics.airframe import Airframe, load_airframe
from mavsitl.physics.model import Vehicle
from mavsitl.sensors.config import SensorConfig, load_sensor_config
from mavsitl.sensors.samples import SensorReadings
from mavsitl.sensors.suite import NEVER_US, SensorSuite

BLOCK_US = 4000  # one HIL_SENSOR period (250 Hz), the autopilot's tick


class RunOutcome(enum.Enum):
    """Why :meth:`Simulator.run` returned."""

    TIME = "the requested simulated time was reached"
    PREDICATE = "the predicate became true"
    STOPPED = "stop() was called"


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
    est_p_ned_m: np.ndarray = _arr("m", "estimated position, NED")
    est_v_ned_m_s: np.ndarray = _arr("m/s", "estimated velocity, NED")
    est_q_nb_wxyz: np.ndarray = _arr("1", "estimated attitude FRD→NED")
    sp_p_ned_m: np.ndarray = _arr("m", "position setpoint, NED (NaN: not controlled)")
    sp_v_ned_m_s: np.ndarray = _arr("m/s", "velocity setpoint / feed-forward, NED")
    u: np.ndarray = _arr("1", "motor commands per output channel, [0, 1] (N×n)")
    thrust_N: np.ndarray = _arr("N", "collective thrust commanded")
    armed: np.ndarray = _arr("1", "armed flag")
    custom_mode: np.ndarray = _arr("1", "PX4 custom_mode of the flight mode")
    landed_state: np.ndarray = _arr("1", "MAV_LANDED_STATE_*")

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

    def between(self, t0_s: float, t1_s: float) -> SimLog:
        m = (self.t_s >= t0_s) & (self.t_s <= t1_s)
        return SimLog(**{f.name: getattr(self, f.name)[m] for f in dataclasses.fields(self)})


def _euler(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


class _Recorder:
    def __init__(self) -> None:
        self.rows: dict[str, list] = {f.name: [] for f in dataclasses.fields(SimLog)}

    def add(self, sim: Simulator) -> None:
        v, ap, r = sim.vehicle, sim.autopilot, self.rows
        est = ap.estimate
        S = ap.setpoint
        r["t_s"].append(v.t_us * 1e-6)
        r["p_ned_m"].append(v.p_ned_m.copy())
        r["v_ned_m_s"].append(v.v_ned_m_s.copy())
        r["q_nb_wxyz"].append(v.q_nb_wxyz.copy())
        r["w_frd_rad_s"].append(v.w_frd_rad_s.copy())
        r["omega_rad_s"].append(v.omega_rad_s.copy())
        r["est_p_ned_m"].append(est.p_ned_m.copy())
        r["est_v_ned_m_s"].append(est.v_ned_m_s.copy())
        r["est_q_nb_wxyz"].append(est.q_nb_wxyz.copy())
        r["sp_p_ned_m"].append(S[0:3].copy())
        r["sp_v_ned_m_s"].append(S[3:6].copy())
        r["u"].append(sim.u.copy())
        r["thrust_N"].append(ap.controller.thrust_N if ap.armed else 0.0)
        r["armed"].append(ap.armed)
        r["custom_mode"].append(ap.mode.custom_mode)
        r["landed_state"].append(ap.landed_state)

    def freeze(self, n_rotors: int) -> SimLog:
        out = {}
        for name, rows in self.rows.items():
            if rows:
                out[name] = np.array(rows)
            else:
                width = {
                    "p_ned_m": 3,
                    "v_ned_m_s": 3,
                    "q_nb_wxyz": 4,
                    "w_frd_rad_s": 3,
                    "est_p_ned_m": 3,
                    "est_v_ned_m_s": 3,
                    "est_q_nb_wxyz": 4,
                    "sp_p_ned_m": 3,
                    "sp_v_ned_m_s": 3,
                    "omega_rad_s": n_rotors,
                    "u": n_rotors,
                }.get(name)
                out[name] = np.zeros((0, width)) if width else np.zeros(0)
        return SimLog(**out)


class Simulator:
    """Vehicle + SensorSuite + Autopilot on one clock; ``with Simulator.from_options(...) as sim:``."""

    def __init__(
        self,
        airframe: Airframe,
        *,
        level: str | None = None,
        sensor_config: SensorConfig | None = None,
        params: AutopilotParams | None = None,
        home: Home | None = None,
        seed: int = 0,
        physics_dt_us: int = 1000,
        truth: bool = False,
        log_rate_hz: float = 50.0,
        start_at_home: bool = True,
    ) -> None:
        if BLOCK_US % physics_dt_us:
            raise ValueError(f"physics_dt_us: expected a divisor of {BLOCK_US} µs, got {physics_dt_us}")
        if not (log_rate_hz >= 0 and math.isfinite(log_rate_hz)):
            raise ValueError(f"log_rate_hz: expected a finite number >= 0 (0 = no log), got {log_rate_hz}")
        self.airframe = airframe
        self.level = level or airframe.model
        self.home = home or Home()
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.vehicle = Vehicle(airframe, level=self.level, dt_us=physics_dt_us)
        self.sensor_config = sensor_config or SensorConfig()
        # The suite spawns its children first (one per sensor); later consumers spawn after it.
        self.sensors = SensorSuite(self.sensor_config, self.rng, self.home, airframe.gravity_m_s2)
        self.autopilot = Autopilot(airframe, params, self.home, self.level, start_at_home=start_at_home)
        self.truth = bool(truth)
        self.on_step: list[Callable[[Simulator], None]] = []
        self._timers: list[list] = []  # [due_us, callback], see add_timer
        self._timer_due_us = NEVER_US
        self._kept_readings: list[SensorReadings] | None = None
        self.u = np.zeros(airframe.n_rotors)
        self.ticks = 0
        self._stop = False
        self._last_imu = None
        self.readings = SensorReadings()  # what the autopilot got at the last tick
        self._log_every = 0 if log_rate_hz == 0 else max(1, round(1e6 / BLOCK_US / log_rate_hz))
        self._rec = _Recorder()
        self._log: SimLog | None = None

    @classmethod
    def from_options(
        cls,
        *,
        airframe: str | Path | Airframe = "pelican",
        level: str | None = None,
        seed: int = 0,
        sensors: str | Path | SensorConfig | Mapping[str, Any] | None = None,
        params: AutopilotParams | Mapping[str, float] | None = None,
        home: Home | None = None,
        truth: bool = False,
        log_rate_hz: float = 50.0,
        physics_dt_us: int = 1000,
        start_at_home: bool = True,
    ) -> Simulator:
        """Build from names and plain values: an airframe preset or file, a sensor TOML file or nested
        override dict, autopilot parameters by PX4 name (applied over the airframe's defaults)."""
        af = airframe if isinstance(airframe, Airframe) else load_airframe(airframe)
        if isinstance(sensors, SensorConfig):
            cfg = sensors
        elif isinstance(sensors, Mapping):
            cfg = load_sensor_config(None, sensors)
        else:
            cfg = load_sensor_config(sensors)
        lvl = level or af.model
        if isinstance(params, AutopilotParams):
            ap_params = params
        else:
            store = ParameterStore(default_params(af, lvl))
            for name, value in (params or {}).items():
                store.set(name, value)
            ap_params = store.values
        return cls(
            af,
            level=lvl,
            sensor_config=cfg,
            params=ap_params,
            home=home,
            seed=seed,
            truth=truth,
            log_rate_hz=log_rate_hz,
            physics_dt_us=physics_dt_us,
            start_at_home=start_at_home,
        )

    # Context manager -------------------------------------------------------------------------------

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.on_step.clear()
        self._timers.clear()
        self._timer_due_us = NEVER_US
        self._kept_readings = None

    # Timers and kept readings -----------------------------------------------------------------------

    def add_timer(self, callback: Callable[[Simulator], int], first_us: int = 0) -> Callable[[], None]:
        """Call ``callback(sim)`` after the first tick that ends at ``t_us >= first_us`` (a timer added
        by a timer runs from the next tick on); it returns the simulated µs at which it wants its next
        call. Returns a function that removes the timer, also from inside a callback."""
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
        timers = self._timers
        if len(timers) == 1:  # one consumer (the mirror): no copy, no min() (~1 µs cold, 50 Hz)
            entry = timers[0]
            callback = entry[1]
            if callback is not None and entry[0] <= t:
                nxt = int(callback(self))
                entry[0] = nxt if nxt > t else t + 1
            if len(timers) == 1 and timers[0] is entry:
                self._timer_due_us = entry[0]
                return
            self._timer_due_us = min((e[0] for e in timers), default=NEVER_US)
            return
        for entry in list(self._timers):
            callback = entry[1]
            if callback is not None and entry[0] <= t:
                nxt = int(callback(self))
                entry[0] = nxt if nxt > t else t + 1  # a callback cannot hold the loop on one tick
        self._timer_due_us = min((e[0] for e in self._timers), default=NEVER_US)

    def keep_readings(self) -> list[SensorReadings]:
        """From now on every tick appends what the autopilot got (``sim.readings``) to the returned
        list, which its one consumer empties (a timer does, on its own grid); see release_readings."""
        if self._kept_readings is not None:
            raise RuntimeError("Simulator.keep_readings: the readings are already kept for another consumer")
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
        """Make :meth:`run` return after the current tick (callable from a hook)."""
        self._stop = True

    # The tick --------------------------------------------------------------------------------------

    def _block(self) -> SensorReadings:
        """Physics and sensors for one block (the HIL server's too); the block's newest samples."""
        imu, mag, baro, gps = advance_block(self.vehicle, self.sensors, BLOCK_US)
        if imu is None:
            imu = self._last_imu  # a slower IMU: repeat its last sample, as the HIL server does
        self._last_imu = imu
        return SensorReadings(imu, mag, baro, gps)

    def tick(self) -> None:
        """One 4 ms block: physics + sensors with u held, then the autopilot, then the hooks."""
        readings = self.readings = self._block()
        kept = self._kept_readings
        if kept is not None:
            kept.append(readings)
        v = self.vehicle
        u = self.autopilot.update(v.t_us, readings, v if self.truth else None)
        self.u[:] = u
        v.set_motor_commands(self.u)
        self.ticks += 1
        if self._log_every and self.ticks % self._log_every == 0:
            self._rec.add(self)
            self._log = None
        for hook in self.on_step:
            hook(self)
        if v.t_us >= self._timer_due_us:
            self._run_timers()

    def run(
        self,
        until_us: int | None = None,
        predicate: Callable[[Simulator], bool] | None = None,
        *,
        speed: float | None = None,
        max_us: int | None = None,
    ) -> RunOutcome:
        """Tick until ``until_us`` (absolute simulated µs), the predicate is true, or stop().

        ``speed``: None = as fast as possible, else simulated seconds per wall second. ``max_us``
        bounds a predicate run (raises TimeoutError when reached without the predicate).
        """
        if until_us is None and predicate is None and max_us is None:
            raise ValueError("run() needs until_us, a predicate or max_us (it would never return)")
        pacer = None
        if speed is not None:
            from mavsitl.clock import Pacer

            pacer = Pacer(speed)
            pacer.start(self.t_us)
        self._stop = False
        while True:
            if until_us is not None and self.t_us >= until_us:
                return RunOutcome.TIME
            if max_us is not None and self.t_us >= max_us:
                if predicate is not None and until_us is None:
                    raise TimeoutError(
                        f"run(): predicate still false at t = {self.t_s:.3f} s (max_us reached)"
                    )
                return RunOutcome.TIME
            if pacer is not None:
                pacer.wait_until(self.t_us + BLOCK_US)
            self.tick()
            if self._stop:
                return RunOutcome.STOPPED
            if predicate is not None and predicate(self):
                return RunOutcome.PREDICATE

    def run_for(self, duration_s: float, **kw: Any) -> RunOutcome:
        return self.run(until_us=self.t_us + int(round(duration_s * 1e6)), **kw)

    # Log -----------------------------------------------------------------------------------------------

    @property
    def log(self) -> SimLog:
        if self._log is None:
            self._log = self._rec.freeze(self.airframe.n_rotors)
        return self._log
