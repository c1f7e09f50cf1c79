"""The in-process simulator: the engine with the built-in autopilot as its backend.

:class:`Simulator` is :class:`mavsitl.engine.core.Engine` built from names and plain values (an
airframe preset or file, a model level, a seed, a sensor configuration, autopilot parameters by PX4
name), with :class:`mavsitl.engine.builtin.BuiltinBackend`; the loop, the clock, the log, the hooks and
timers are the engine's, shared with every other backend (PX4 over the simulator API).

Random numbers: ``numpy.random.default_rng(seed)`` is handed to the sensor suite, which spawns one
independent child per sensor (``SeedSequence.spawn``), so adding a sensor leaves the others'
streams unchanged; the HIL backend seeds its suite the same way, so a seed gives the same sensor
streams in-process and over HIL. Later consumers (wind, scenarios) spawn further children.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl.autopilot.autopilot import Autopilot
from mavsitl.autopilot.params import AutopilotParams, ParameterStore, default_params
from mavsitl.engine.builtin import BuiltinBackend
from mavsitl.engine.core import BLOCK_US, Engine, RunOutcome, SimLog
from mavsitl.geodesy import Home
from mavsitl.physics.airframe import Airframe, load_airframe
from mavsitl.physics.model import Vehicle
from mavsitl.physics.wind import WindConfig, build_wind, make_wind
from mavsitl.sensors.config import SensorConfig, load_sensor_config
from mavsitl.sensors.suite import SensorSuite

__all__ = ["BLOCK_US", "RunOutcome", "SimLog", "Simulator"]


class Simulator(Engine):
    """The engine with the built-in autopilot; ``with Simulator.from_options(...) as sim:``."""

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
        battery: Any = None,
        wind: WindConfig | None = None,
        autopilot_airframe: Airframe | None = None,
    ) -> None:
        if BLOCK_US % physics_dt_us:
            raise ValueError(f"physics_dt_us: expected a divisor of {BLOCK_US} µs, got {physics_dt_us}")
        level = level or airframe.model
        home = home or Home()
        rng = np.random.default_rng(int(seed))
        vehicle = Vehicle(airframe, level=level, dt_us=physics_dt_us)
        self.sensor_config = sensor_config or SensorConfig()
        # The suite spawns its children first (one per sensor); later consumers spawn after it.
        sensors = SensorSuite(self.sensor_config, rng, home, airframe.gravity_m_s2)
        self.rng = rng
        # The autopilot's model of the vehicle may be another airframe than the one flown: a Monte Carlo
        # draw flies a perturbed vehicle with the controller built for the nominal one, as a real one is.
        autopilot = Autopilot(autopilot_airframe or airframe, params, home, level,
                              start_at_home=start_at_home)
        self.truth = bool(truth)
        super().__init__(vehicle, sensors, BuiltinBackend(autopilot, truth=truth), home=home, seed=seed,
                         log_rate_hz=log_rate_hz, battery=battery,
                         wind=make_wind(wind, rng, BLOCK_US * 1e-6))

    @property
    def autopilot(self) -> Autopilot:
        return self.backend.autopilot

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
        battery: Any = None,
        wind: WindConfig | Mapping[str, Any] | None = None,
        autopilot_airframe: Airframe | None = None,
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
            # As one change: a table may move the ordered battery thresholds in any order.
            store.set_many(params or {})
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
            battery=battery,
            wind=build_wind(wind) if isinstance(wind, Mapping) else wind,
            autopilot_airframe=autopilot_airframe,
        )
