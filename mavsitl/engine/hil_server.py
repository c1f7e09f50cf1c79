"""The engine with an external autopilot over the PX4 simulator API (:mod:`mavsitl.link.hil_backend`).

:class:`HilServer` builds the engine for one HIL link and runs it in a thread or the caller's; the
protocol is the backend's, the loop, the clock, the battery, the log and the hooks are the engine's,
the same as with the built-in autopilot.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from mavsitl.engine.core import BLOCK_US, Engine
from mavsitl.link.hil_backend import HilBackend, HilCounters, HilOptions
from mavsitl.link.transport import Transport

__all__ = ["HilBlock", "HilCounters", "HilOptions", "HilServer", "build_server"]

log = logging.getLogger("mavsitl.hil")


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
        options: HilOptions = HilOptions(),  # noqa: B008 — frozen
        *,
        home: Any = None,
        transport: Transport | None = None,
        on_step: Callable[[Any, HilBlock, np.ndarray], None] | None = None,
        status: Callable[[str], None] | None = None,
        log_rate_hz: float = 0.0,
        battery: Any = None,
        wind: Any = None,
        keep_log: bool = False,
    ) -> None:
        from mavsitl.geodesy import Home

        self.options = options
        self.home = home if home is not None else Home()
        self.backend = HilBackend(options, n_motors=vehicle.airframe.n_rotors, home=self.home,
                                  transport=transport, status=status)
        self.engine = Engine(vehicle, sensors, self.backend, home=self.home, seed=options.seed,
                             log_rate_hz=log_rate_hz, battery=battery, keep_log=keep_log, wind=wind)
        self.on_step = on_step
        self.engine.on_step.append(self._hook)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def _hook(self, engine: Engine) -> None:
        if self.on_step is not None:
            r, b = engine.readings, self.backend
            self.on_step(engine.vehicle,
                         HilBlock(engine.t_us, r.imu, r.mag, r.baro, r.gps, b.u.copy(), b.armed),
                         b.u)

    # What the engine and the backend hold ----------------------------------------------------------------

    @property
    def vehicle(self) -> Any:
        return self.engine.vehicle

    @property
    def sensors(self) -> Any:
        return self.engine.sensors

    @property
    def transport(self) -> Transport:
        return self.backend.transport

    @property
    def counters(self) -> HilCounters:
        return self.backend.counters

    @property
    def control_counters(self) -> Any:
        return self.backend.control_counters

    @property
    def lockstep(self) -> bool:
        return self.backend.lockstep

    @property
    def armed(self) -> bool:
        return self.backend.armed

    @property
    def pacer(self) -> Any:
        """The pacer of the run under way, else of the last run (its jitter statistics)."""
        return self.engine.pacer or self.engine.last_pacer or self.backend.free_pacer

    # Lifecycle ----------------------------------------------------------------------------------------

    def open(self) -> HilServer:
        """Open the transport now (raises UriError/TransportError) rather than in ``run``, and load the
        compiled physics kernel, so the first HIL_SENSOR leaves within milliseconds of a connection."""
        self.backend.open()
        from mavsitl.physics.model import Vehicle

        v = self.vehicle
        if isinstance(v, Vehicle):
            Vehicle(v.airframe, level=v.level, dt_us=v.dt_us).step(1)
        return self

    def close(self) -> None:
        self.engine.close()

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

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> HilCounters:
        """Serve until ``stop`` is set or ``duration_s`` (default: options.duration_s) simulated seconds."""
        stop = stop or self._stop
        duration_s = self.options.duration_s if duration_s is None else duration_s
        end_us = None if duration_s is None else self.vehicle.t_us + int(round(duration_s * 1e6))
        _ = self.transport
        self.engine.run(until_us=end_us, stop_event=stop, speed=self.options.speed)
        return self.counters

    # Reporting ------------------------------------------------------------------------------------------

    def snapshot(self) -> dict:
        """All counters as one flat dict (link, stream, controls, clock)."""
        d = self.backend.snapshot()
        d["t_us"] = self.vehicle.t_us
        d["pacer_resyncs"] = self.pacer.resyncs + self.backend.free_pacer.resyncs
        return d

    def realtime_factor(self) -> float:
        return self.backend.realtime_factor()

    def status_line(self, now: float | None = None) -> str:
        return self.backend.status_line(now)


def build_server(
    options: HilOptions,
    *,
    status: Callable[[str], None] | None = None,
    transport: Transport | None = None,
    on_step=None,
    log_rate_hz: float = 0.0,
    keep_log: bool = False,
    airframe: Any = None,
    sensor_config: Any = None,
    wind_config: Any = None,
    battery_spec: Any = None,
) -> HilServer:
    """Airframe, vehicle, sensor suite, battery and server for ``options`` (the transport opens on
    ``open()``); ``airframe`` and ``sensor_config`` objects replace the options' names (a scenario
    has them already); ``wind_config`` (a :class:`mavsitl.physics.wind.WindConfig`) sets the air,
    ``battery_spec`` (a :class:`mavsitl.physics.battery.BatterySpec`) the pack (default: the
    airframe's voltage's)."""
    from mavsitl.geodesy import Home
    from mavsitl.physics.airframe import airframe_path, load_airframe
    from mavsitl.physics.battery import Battery, spec_for_airframe
    from mavsitl.physics.model import Vehicle
    from mavsitl.physics.wind import make_wind
    from mavsitl.sensors.config import sensor_config_for_run
    from mavsitl.sensors.suite import SensorSuite

    af = airframe if airframe is not None else load_airframe(options.airframe)
    vehicle = Vehicle(af, level=options.level, dt_us=options.physics_dt_us)
    home = options.home if options.home is not None else Home()
    rng = np.random.default_rng(options.seed)
    cfg = sensor_config if sensor_config is not None else sensor_config_for_run(
        airframe_path(options.airframe), options.sensors_file)
    sensors = SensorSuite(cfg, rng, home, af.gravity_m_s2)
    battery = Battery(battery_spec or spec_for_airframe(af))
    wind = make_wind(wind_config, rng, BLOCK_US * 1e-6)  # after the suite's children: as in-process
    return HilServer(vehicle, sensors, options, home=home, transport=transport, on_step=on_step,
                     status=status, log_rate_hz=log_rate_hz, battery=battery, keep_log=keep_log, wind=wind)
