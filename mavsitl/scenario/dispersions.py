"""Monte Carlo dispersions: per-run draws of the vehicle, its sensors, the air and home (``[dispersions]``).

Every draw comes from the run's seed alone (a generator of its own, apart from the simulation's), so
``mavsitl mission FILE --seed N`` flies run N's vehicle again, with nothing else to pass. A quantity is
either a **factor** on the scenario's value (``sigma_pct`` or ``uniform_pct``) or an **absolute**
value (``normal = [mean, sigma]`` or ``uniform = [lo, hi]``); normal draws are truncated at 3 σ,
so a 5 % mass never draws a vehicle of negative mass.

A home draw moves the whole scenario: every mission item keeps its north/east offset from home, so a
survey planned in Zurich is the same survey flown at the drawn place (its magnetic field, gravity and
air differ).
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Mapping
from typing import Any

from mavsitl.config import ConfigError

# What a dispersion can draw: name → (kind, unit, what). "factor" quantities take *_pct
# distributions and scale the scenario's value; "absolute" ones take normal/uniform in the unit.
TARGETS: Mapping[str, tuple[str, str, str]] = {
    "mass": ("factor", "1", "airframe mass"),
    "inertia": ("factor", "1", "airframe inertia tensor (all of it)"),
    "thrust_coefficient": ("factor", "1", "rotor thrust coefficient k_f"),
    "torque_coefficient": ("factor", "1", "rotor drag-torque coefficient k_m"),
    "motor_resistance": ("factor", "1", "motor armature resistance R"),
    "motor_constant": ("factor", "1", "motor torque and back-EMF constants K_m, K_e"),
    "motor_time_constant": ("factor", "1", "MavSimple motor lag time constant"),
    "imu_noise": ("factor", "1", "accelerometer and gyro white noise and bias random walk"),
    "mag_noise": ("factor", "1", "magnetometer noise"),
    "baro_noise": ("factor", "1", "barometer noise"),
    "gps_noise": ("factor", "1", "GPS position and velocity noise and drift"),
    "wind_speed_m_s": ("absolute", "m/s", "mean wind speed at the reference height"),
    "wind_from_deg": ("absolute", "deg", "direction the mean wind blows from"),
    "home_lat_deg": ("absolute", "deg", "home latitude (the mission moves with it)"),
    "home_lon_deg": ("absolute", "deg", "home longitude (the mission moves with it)"),
    "home_alt_msl_m": ("absolute", "m", "home altitude above mean sea level"),
}
_DISTRIBUTIONS = {"factor": ("sigma_pct", "uniform_pct"), "absolute": ("normal", "uniform")}
_TRUNCATE_SIGMA = 3.0


@dataclasses.dataclass(frozen=True, slots=True)
class Dispersion:
    """One ``[dispersions]`` entry: ``target`` drawn from ``distribution`` with ``args``."""

    target: str
    distribution: str  # sigma_pct | uniform_pct | normal | uniform
    args: tuple[float, ...]

    def draw(self, rng: Any) -> float:
        """The drawn value: a factor (1 ± ...) or an absolute value in the target's unit."""
        d, a = self.distribution, self.args
        if d == "sigma_pct":
            return 1.0 + _truncated_normal(rng, 0.0, a[0] / 100.0)
        if d == "uniform_pct":
            return 1.0 + float(rng.uniform(-a[0], a[0])) / 100.0
        if d == "normal":
            return _truncated_normal(rng, a[0], a[1])
        return float(rng.uniform(a[0], a[1]))

    def describe(self) -> str:
        a, d = self.args, self.distribution
        if d == "sigma_pct":
            return f"factor 1 + N(0, {a[0]:g} %)"
        if d == "uniform_pct":
            return f"factor 1 + U(-{a[0]:g} %, {a[0]:g} %)"
        return f"N({a[0]:g}, {a[1]:g})" if d == "normal" else f"U({a[0]:g}, {a[1]:g})"


def _truncated_normal(rng: Any, mean: float, sigma: float) -> float:
    if sigma == 0.0:
        return mean
    while True:  # rejection: P(|z| > 3) = 0.27 %, so a second draw is rare and a 20th never comes
        z = float(rng.standard_normal())
        if abs(z) <= _TRUNCATE_SIGMA:
            return mean + sigma * z


def parse(raw: Any, file: str) -> tuple[Dispersion, ...]:
    """The ``[dispersions]`` table, validated; ConfigError naming the entry and what was wrong."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{file}: field 'dispersions': expected a table of quantities, got {raw!r}")
    out = []
    for target, spec in raw.items():
        where = f"{file}: field 'dispersions.{target}'"
        if target not in TARGETS:
            raise ConfigError(f"{where}: unknown quantity (expected one of: {', '.join(TARGETS)})")
        kind, unit, _ = TARGETS[target]
        allowed = _DISTRIBUTIONS[kind]
        if not isinstance(spec, Mapping) or len(spec) != 1 or next(iter(spec)) not in allowed:
            raise ConfigError(f"{where}: expected a table with one of {', '.join(allowed)} "
                              f"(a {kind} quantity), got {spec!r}")
        dist, value = next(iter(spec.items()))
        args = value if isinstance(value, list) else [value]
        n = 1 if dist.endswith("_pct") else 2
        if len(args) != n or not all(isinstance(x, int | float) and not isinstance(x, bool)
                                      and math.isfinite(x) for x in args):
            shape = "a finite number" if n == 1 else "[a, b] of finite numbers"
            raise ConfigError(f"{where}.{dist}: expected {shape}, got {value!r}")
        args = tuple(float(x) for x in args)
        if dist == "sigma_pct" and not 0 <= args[0] < 100 / _TRUNCATE_SIGMA:
            # 3 σ below 100 %: a factor never reaches zero or below.
            raise ConfigError(f"{where}.sigma_pct: expected 0 <= σ < {100 / _TRUNCATE_SIGMA:.1f} %, "
                              f"got {args[0]:g}")
        if dist == "uniform_pct" and not 0 <= args[0] < 100:
            raise ConfigError(f"{where}.uniform_pct: expected 0 <= p < 100 %, got {args[0]:g}")
        if dist == "normal" and args[1] < 0:
            raise ConfigError(f"{where}.normal: sigma must be >= 0, got {args[1]:g}")
        if dist == "uniform" and args[1] < args[0]:
            raise ConfigError(f"{where}.uniform: expected lo <= hi, got [{args[0]:g}, {args[1]:g}]")
        lo, hi = _range(dist, args)
        _check_absolute(target, lo, hi, f"{where}.{dist}")
        out.append(Dispersion(target, dist, args))
    return tuple(out)


def _range(dist: str, args: tuple[float, ...]) -> tuple[float, float]:
    if dist == "normal":
        return args[0] - _TRUNCATE_SIGMA * args[1], args[0] + _TRUNCATE_SIGMA * args[1]
    if dist == "uniform":
        return args
    return -math.inf, math.inf


def _check_absolute(target: str, lo: float, hi: float, where: str) -> None:
    """Refuse a range that can draw what the file's own field would refuse (checked over the whole
    range, so a bad draw is an error now, not a failure in run 37)."""
    bounds = {"wind_speed_m_s": (0.0, 100.0), "home_lat_deg": (-89.9, 89.9), "home_lon_deg": (-180.0, 180.0),
              "home_alt_msl_m": (-1000.0, 11000.0)}.get(target)
    if bounds is not None and not (bounds[0] <= lo and hi <= bounds[1]):
        raise ConfigError(f"{where}: draws from {lo:g} to {hi:g} (3 σ for a normal); {target} must stay in "
                          f"[{bounds[0]:g}, {bounds[1]:g}]")


def draw(dispersions: tuple[Dispersion, ...], seed: int) -> dict[str, float]:
    """The run's drawn values, in file order, from ``seed`` alone."""
    import numpy as np

    if not dispersions:
        return {}
    # Streams of their own, keyed by the seed: the simulation's streams draw the same noise whether or
    # not the vehicle is dispersed.
    # One stream per quantity, keyed by its name: adding an entry to the table leaves the others' draws.
    return {d.target: d.draw(np.random.default_rng([int(seed), 0x5EED_D15, zlib.crc32(d.target.encode())]))
            for d in dispersions}


def _scale_noise(cfg: Any, k: float) -> Any:
    """Every white-noise and drift figure of a sensor config (fields naming noise, drift or a bias
    walk) times ``k``; nested configs too."""
    changes = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            changes[f.name] = _scale_noise(v, k)
        elif isinstance(v, float) and any(w in f.name for w in ("noise", "drift", "random_walk", "bias_sigma",
                                                                 "bias_density")):
            changes[f.name] = v * k
    return dataclasses.replace(cfg, **changes)


def apply(scn: Any, drawn: Mapping[str, float]) -> Any:
    """The scenario with the drawn values in it (a new Scenario; ``scn`` is unchanged)."""
    if not drawn:
        return scn
    af, sensors, wind, home, mission = scn.airframe, scn.sensors, scn.spec.wind, scn.home, scn.mission
    g = drawn.get
    af_changes: dict[str, Any] = {}
    if "mass" in drawn:
        af_changes["mass_kg"] = af.mass_kg * g("mass")
    if "inertia" in drawn:
        af_changes["inertia_kg_m2"] = tuple(tuple(x * g("inertia") for x in row) for row in af.inertia_kg_m2)
    if "thrust_coefficient" in drawn:
        af_changes["thrust_coeff_N_s2"] = af.thrust_coeff_N_s2 * g("thrust_coefficient")
    if "torque_coefficient" in drawn:
        af_changes["drag_coeff_N_m_s2"] = af.drag_coeff_N_m_s2 * g("torque_coefficient")
    motor = af.motor
    if "motor_resistance" in drawn:
        motor = dataclasses.replace(motor, resistance_ohm=motor.resistance_ohm * g("motor_resistance"))
    if "motor_constant" in drawn:
        k = g("motor_constant")
        motor = dataclasses.replace(motor, torque_constant_N_m_A=motor.torque_constant_N_m_A * k,
                                    back_emf_constant_V_s_rad=motor.back_emf_constant_V_s_rad * k)
    if "motor_time_constant" in drawn:
        tau = motor.lag_time_constant_s * g("motor_time_constant")
        motor = dataclasses.replace(motor, lag_time_constant_s=tau)
    if motor is not af.motor:
        af_changes["motor"] = motor
    if af_changes:
        try:
            af = dataclasses.replace(af, **af_changes)
        except ValueError as exc:
            raise ConfigError(f"{scn.path}: dispersions: the drawn airframe is not valid ({exc})") from None
        if af.thrust_to_weight <= 1.0:
            raise ConfigError(f"{scn.path}: dispersions: the drawn airframe cannot lift itself "
                              f"(thrust-to-weight {af.thrust_to_weight:.3f}; draws {dict(drawn)})")
    sensor_changes = {unit: _scale_noise(getattr(sensors, unit), g(f"{unit}_noise"))
                      for unit in ("imu", "mag", "baro", "gps") if f"{unit}_noise" in drawn}
    if sensor_changes:
        sensors = dataclasses.replace(sensors, **sensor_changes)
    wind_changes = {}
    if "wind_speed_m_s" in drawn:
        wind_changes["speed_m_s"] = max(0.0, g("wind_speed_m_s"))
    if "wind_from_deg" in drawn:
        wind_changes["from_deg"] = g("wind_from_deg") % 360.0
    if wind_changes:
        wind = dataclasses.replace(wind, **wind_changes)
    if any(k in drawn for k in ("home_lat_deg", "home_lon_deg", "home_alt_msl_m")):
        new_home = type(home)(g("home_lat_deg", home.lat_deg), g("home_lon_deg", home.lon_deg),
                              g("home_alt_msl_m", home.alt_msl_m))
        mission = tuple(_move_item(it, home, new_home) for it in mission)
        home = new_home
    spec = scn.spec if wind is scn.spec.wind else dataclasses.replace(scn.spec, wind=wind)
    # The autopilot keeps the file's airframe: its controller and allocator are built for the nominal
    # vehicle, and fly the drawn one as a real autopilot flies a real, slightly different vehicle.
    return dataclasses.replace(scn, airframe=af, sensors=sensors, spec=spec, home=home, mission=mission,
                               nominal_airframe=scn.nominal_airframe or scn.airframe)


def _move_item(it: Any, old: Any, new: Any) -> Any:
    """The item at the same north/east offset and height above the new home (an item with no position,
    or not in a global frame, stays as it is)."""
    from mavsitl.geodesy import LocalFrame
    from mavsitl.mission import GLOBAL_FRAMES, RELATIVE_FRAMES

    if it.frame not in GLOBAL_FRAMES or (it.x == 0 and it.y == 0):
        return it
    n, e, _ = LocalFrame(old).to_ned(it.x * 1e-7, it.y * 1e-7, old.alt_msl_m)
    lat, lon, _ = LocalFrame(new).to_geodetic(n, e, 0.0)
    z = it.z if it.frame in RELATIVE_FRAMES else it.z + (new.alt_msl_m - old.alt_msl_m)
    return dataclasses.replace(it, x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=z)
