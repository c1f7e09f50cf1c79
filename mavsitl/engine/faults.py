"""Faults injected into the simulated world: motors, sensors and the battery, on the engine's clock.

A fault acts on what the autopilot is given, never on the autopilot: a dead motor gets no power
whatever it is commanded, a GPS without a fix sends samples with ``fix_type`` 0, so the built-in
autopilot and an external one over HIL (PX4's own failure detection) face the same failure. Each fault
is active from ``start_s`` for ``duration_s`` of simulated time (0: to the end of the run); the
engine applies them once per block.

Units and kinds (the names follow PX4's MAV_CMD_INJECT_FAILURE: FAILURE_UNIT_*, FAILURE_TYPE_*):

=========  ===========================================================================================
motor      ``off`` (no power: the rotor spins down as its motor model says); ``efficiency`` (the
           rotor's thrust and torque scaled by ``value`` in [0, 1], a damaged propeller);
           ``prop_lost`` (efficiency 0: the motor still turns, the propeller is gone).
           ``instance`` is PX4's motor number (the output channel, 1-based); 0: every motor.
accel,     ``stuck`` (the last sample before the fault, repeated with fresh timestamps), ``bias``
gyro, mag  (``vector`` added, in the sensor's unit and axes), ``noise`` (white noise added so the
           total per-sample σ is ``value`` × the configured one), ``delay`` (``value`` s; the gyro
           and the accelerometer come in one IMU sample, so either delays both), ``interference``
           (mag only: a field of ``vector`` gauss per ampere of the motors' total current, as a
           power lead near the compass makes), ``dropout`` (mag only: no samples), ``intermittent``
           (mag, baro and gps: samples for the first half of every ``value`` s from the fault's
           start, none for the second half, a loose connector).
baro       ``dropout``, ``stuck``, ``bias`` (``value`` m added to the pressure altitude, the pressure
           moved consistently by the ISA), ``noise``, ``delay`` (``value`` s), ``intermittent``.
gps        ``dropout``, ``stuck``, ``no_fix`` (fix type 1 NO_FIX, no satellites), ``bias`` (``vector`` m
           N, E, D added to the position: a jump), ``noise`` (white position and velocity noise, the
           total per-fix σ ``value`` × the configured white one; eph/epv stay: the receiver does not
           know), ``jamming`` (eph and epv grow by ``value`` m per s, one satellite is lost every 2 s,
           below 4 the fix is lost, and the position wanders off by as much as eph/epv say: see
           :class:`_Wander`), ``delay``, ``intermittent``.
battery    ``cell`` (``value`` cells of the pack fail short: its voltage drops by their share).
=========  ===========================================================================================
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from mavsitl import config
from mavsitl.config import param

KINDS: dict[str, tuple[str, ...]] = {
    "motor": ("off", "efficiency", "prop_lost"),
    "accel": ("stuck", "bias", "noise", "delay"),
    "gyro": ("stuck", "bias", "noise", "delay"),
    "mag": ("dropout", "stuck", "bias", "noise", "interference", "delay", "intermittent"),
    "baro": ("dropout", "stuck", "bias", "noise", "delay", "intermittent"),
    "gps": ("dropout", "stuck", "no_fix", "bias", "noise", "jamming", "delay", "intermittent"),
    "battery": ("cell",),
}
FAULT_STREAM = 0xFA17  # the faults' generator: SeedSequence([seed, FAULT_STREAM])
JAMMING_SATELLITE_LOSS_S = 2.0
MIN_FIX_SATELLITES = 4
# The jammed fix's wander: slow against the 10 Hz fixes and EKF2's innovation gates (it reads as a
# drift, not as noise, as a real degraded solution does), fast enough that its RMS over a minute is
# the eph it reports rather than one frozen offset.
JAMMING_WANDER_TIME_S = 5.0


def _sample_of(unit: str) -> str:
    """The sample a unit's faults act on: the gyro and the accelerometer share the IMU's."""
    return "imu" if unit in ("accel", "gyro") else unit


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class FaultSpec:
    unit: str = param(unit="1", doc="what fails: " + ", ".join(KINDS), check=config.one_of(*KINDS))
    kind: str = param(unit="1", doc="how it fails (see mavsitl.engine.faults)")
    start_s: float = param(0.0, unit="s", doc="simulated time the fault begins",
                           check=config.non_negative())
    duration_s: float = param(0.0, unit="s", doc="how long it lasts (0: to the end)",
                              check=config.non_negative())
    instance: int = param(0, unit="1", doc="motor number, 1-based (0: every motor)",
                          check=config.Check(lambda v: 0 <= v <= 16, "an integer from 0 to 16"))
    value: float = param(math.nan, unit="1", doc="the kind's number: efficiency, σ factor, bias m, delay s, "
                                                 "eph growth m/s, failed cells, intermittence period s",
                         check=config.Check(lambda v: not math.isinf(v), "a finite number"))
    vector: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), unit="1", doc="the bias or interference vector", check=config.all_finite())

    def __post_init__(self) -> None:
        if self.unit in KINDS and self.kind not in KINDS[self.unit]:
            raise ValueError(f"field 'kind': a {self.unit} fault is one of {', '.join(KINDS[self.unit])}, "
                             f"got {self.kind!r}")
        need_value = {"efficiency", "noise", "delay", "jamming", "cell", "intermittent"}
        if self.unit == "baro":
            need_value.add("bias")
        if self.kind in need_value and math.isnan(self.value):
            raise ValueError(f"field 'value': a {self.unit} {self.kind} fault needs a value")
        if self.kind == "efficiency" and not 0.0 <= self.value <= 1.0:
            raise ValueError(f"field 'value': an efficiency is in [0, 1], got {self.value}")
        if self.kind == "noise" and not self.value >= 1.0:
            raise ValueError(f"field 'value': a noise factor is >= 1, got {self.value}")
        if self.kind in ("delay", "jamming", "intermittent") and not self.value > 0.0:
            raise ValueError(f"field 'value': a {self.kind} fault needs a value > 0, got {self.value}")
        if self.kind == "cell" and not (self.value >= 1 and float(self.value).is_integer()):
            raise ValueError(f"field 'value': the failed cells are a whole number >= 1, got {self.value}")

    def active(self, t_us: int) -> bool:
        t0 = round(self.start_s * 1e6)
        return t_us >= t0 and (self.duration_s == 0.0 or t_us < t0 + round(self.duration_s * 1e6))


def build_fault(table: dict, *, file: str = "<config>", prefix: str = "fault") -> FaultSpec:
    return config.build(FaultSpec, table, file=file, prefix=prefix)


def parse_fault(text: str, *, where: str = "--fault") -> FaultSpec:
    """``UNIT:KIND[:key=value,...]`` (e.g. ``motor:off:instance=1,start_s=20``, ``gps:bias:vector=50/0/0``)
    → a FaultSpec; ConfigError naming ``where`` and the field when it is not one."""
    parts = text.split(":", 2)
    if len(parts) < 2 or not parts[0] or not parts[1]:
        raise config.ConfigError(f"{where}: expected UNIT:KIND[:key=value,...], got {text!r}")
    table: dict = {"unit": parts[0], "kind": parts[1]}
    for item in (parts[2].split(",") if len(parts) == 3 and parts[2] else []):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise config.ConfigError(f"{where}: expected key=value, got {item!r} in {text!r}")
        try:
            if key == "vector":
                table[key] = [float(v) for v in value.split("/")]
            elif key == "instance":
                table[key] = int(value)
            else:
                table[key] = float(value)
        except ValueError:
            raise config.ConfigError(f"{where}: field '{key}': not a number: {value!r}") from None
    return build_fault(table, file=where, prefix="")


def check_fits(engine: Any, spec: FaultSpec, healthy_cells: int | None = None) -> None:
    """ValueError naming the field when ``spec`` names something this engine's vehicle lacks
    (``healthy_cells``: the pack's cells before any failed; default: as it is now)."""
    if spec.unit == "battery" and engine.battery is None:
        raise ValueError("a battery fault needs a battery model (this run has none)")
    if spec.unit == "motor" and spec.instance > engine.airframe.n_rotors:
        raise ValueError(f"field 'instance': the airframe has {engine.airframe.n_rotors} motors, "
                         f"got motor {spec.instance}")
    if spec.unit == "battery":
        cells = engine.battery.spec.cells if healthy_cells is None else healthy_cells
        if spec.value >= cells:
            raise ValueError(f"field 'value': the pack has {cells} cells; {int(spec.value)} cannot fail")


def _silent(faults: list[FaultSpec], t_us: int) -> bool:
    """Whether a sensor gives no sample at t_us: dropped out, or in the off half of an intermittence."""
    for s in faults:
        if s.kind == "dropout":
            return True
        if s.kind == "intermittent":
            period_us = max(2, round(s.value * 1e6))
            if (t_us - round(s.start_s * 1e6)) % period_us >= period_us // 2:
                return True
    return False


def _noise_sigmas(sensor_config: Any) -> dict[str, Any]:
    """Per-sample white-noise σ of each sensor as configured (density × √rate); the GPS's per axis,
    position N, E, D (m) then velocity N, E, D (m/s)."""
    c = sensor_config
    imu_hz = c.imu.rate_hz
    g = c.gps
    return {"accel": c.imu.accel.noise_density_m_s2_per_sqrt_Hz * math.sqrt(imu_hz),
            "gyro": c.imu.gyro.noise_density_rad_s_per_sqrt_Hz * math.sqrt(imu_hz),
            "mag": c.mag.noise_density_gauss_per_sqrt_Hz * math.sqrt(c.mag.rate_hz),
            "baro": c.baro.pressure_noise_sigma_Pa,
            "gps": np.array([g.horizontal_noise_sigma_m, g.horizontal_noise_sigma_m, g.vertical_noise_sigma_m,
                             g.horizontal_velocity_noise_sigma_m_s, g.horizontal_velocity_noise_sigma_m_s,
                             g.vertical_velocity_noise_sigma_m_s])}


class _Wander:
    """How far a jammed fix has wandered: per axis (N, E, D) a critically damped second-order
    Gauss-Markov process x'' + 2a x' + a² x = √(4a³) w (a = 1/τ, w unit white noise), stationary with
    var x = 1, var x' = a² and no cross term, scaled by the σ the caller asks for. Second order so
    that the velocity error is the position error's own rate (σ x', the growth of σ left out: it is
    unbounded at the onset), not an independent noise an estimator would see disagree with it."""

    def __init__(self, rng: np.random.Generator, tau_s: float) -> None:
        self._rng = rng
        self._a = 1.0 / tau_s
        self._x: np.ndarray | None = None  # (3, 2): (x, x') per axis
        self._t_us = 0
        self._steps: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def offsets(self, t_us: int, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position m, velocity m/s) NED of the fix at ``t_us``, the process at ``sigma`` (3,)."""
        a = self._a
        if self._x is None:
            # From its stationary law: σ x has the asked-for RMS from the first fix on.
            self._x = self._rng.standard_normal((3, 2)) * (1.0, a)
        elif t_us > self._t_us:
            dt_us = t_us - self._t_us
            step = self._steps.get(dt_us)
            if step is None:
                from mavsitl.physics.wind import discretize_closed_form

                # The Dryden v/w filters' double pole: their exact discretization, one block of it.
                phi, chol = discretize_closed_form(a, a, a, 4.0 * a**3, dt_us * 1e-6)
                step = self._steps[dt_us] = (phi[1:3, 1:3].T.copy(), chol[1:3, 1:3].T.copy())
            phi_t, chol_t = step
            self._x = self._x @ phi_t + self._rng.standard_normal((3, 2)) @ chol_t
        self._t_us = max(self._t_us, t_us)
        return sigma * self._x[:, 0], sigma * self._x[:, 1]


class Faults:
    """The engine's injected faults: :meth:`inject` a :class:`FaultSpec`; the engine calls
    :meth:`update` before each block, :meth:`readings` on what the sensors gave and :meth:`motors`
    on the commands."""

    def __init__(self, engine: Any, rng: np.random.Generator) -> None:
        self.engine = engine
        self._rng = rng
        self.specs: list[FaultSpec] = []
        self.active: list[FaultSpec] = []
        self._sigma = _noise_sigmas(engine.sensors.cfg) if hasattr(engine.sensors, "cfg") else {}
        self._a5 = engine.vehicle.A5.copy()  # the healthy rotors
        self._cells = None if engine.battery is None else engine.battery.spec.cells
        self._last: dict[str, Any] = {}   # the newest healthy sample of each sensor (for 'stuck')
        self._held: dict[str, Any] = {}   # the sample a stuck sensor repeats
        self._delayed: dict[str, collections.deque] = {}
        self._rngs: dict[int, np.random.Generator] = {}
        self._wanders: dict[int, _Wander] = {}
        self._imu_given: Any = None  # the IMU sample the autopilot got at the last block

    def check(self, spec: FaultSpec) -> None:
        """ValueError when ``spec`` cannot be injected here (see :func:`check_fits`)."""
        check_fits(self.engine, spec, self._cells)

    def inject(self, spec: FaultSpec) -> None:
        self.check(spec)
        self.specs.append(spec)
        # Each fault its own stream: adding one does not change another's noise.
        self._rngs[id(spec)] = self._rng.spawn(1)[0]

    def end(self, unit: str, instance: int, t_us: int) -> int:
        """End the ``unit`` faults under way at ``t_us`` (those still to begin are kept); for a motor,
        ``instance`` 0 ends every motor's, another only that motor's (a fault on every motor goes on
        for the others). Returns how many ended; the change acts from the next block on."""
        ended = 0
        for s in list(self.specs):
            if s.unit != unit or not s.active(t_us):
                continue
            if unit == "motor" and instance != 0 and s.instance not in (0, instance):
                continue
            ended += 1
            rng = self._rngs.pop(id(s))
            self._wanders.pop(id(s), None)
            self.specs.remove(s)
            run_s = t_us * 1e-6 - s.start_s
            if run_s > 0.0:
                # Kept, ended, so that a log or report still shows the fault it had.
                kept = dataclasses.replace(s, duration_s=run_s)
                self.specs.append(kept)
                self._rngs[id(kept)] = rng
            if unit == "motor" and s.instance == 0 and instance != 0:
                rest_s = 0.0 if s.duration_s == 0.0 else s.start_s + s.duration_s - t_us * 1e-6
                for k in range(1, self.engine.airframe.n_rotors + 1):
                    if k != instance:
                        self.inject(dataclasses.replace(s, instance=k, start_s=t_us * 1e-6,
                                                        duration_s=rest_s))
        return ended

    # Per block -------------------------------------------------------------------------------------

    def update(self, t_us: int) -> None:
        active = [s for s in self.specs if s.active(t_us)]
        if active == self.active:
            return
        for s in active:
            if s not in self.active and s.kind == "stuck":
                self._held[s.unit] = self._last.get(_sample_of(s.unit))
        for s in self.active:
            if s not in active and s.kind == "delay":
                name = _sample_of(s.unit)
                if not any(a.kind == "delay" and _sample_of(a.unit) == name for a in active):
                    self._delayed.pop(name, None)  # back to live samples; the held-back ones are lost
        self.active = active
        self._apply_rotors()
        self._apply_battery()

    def _motors_of(self, spec: FaultSpec) -> list[int]:
        """Rotor indices of a motor fault (instance = output channel, 1-based)."""
        chan = self.engine.airframe.channel_map
        return list(range(len(chan))) if spec.instance == 0 else [int(chan[spec.instance - 1])]

    def _apply_rotors(self) -> None:
        a5 = self._a5.copy()
        for s in self.active:
            if s.unit != "motor":
                continue
            for r in self._motors_of(s):
                if s.kind == "off":
                    a5[6, r] = 0.0  # open circuit: no current, the rotor coasts down on its drag
                else:
                    # The propeller's thrust, its torque and the aerodynamic load on the motor scale
                    # together (a lost one: none; the motor then runs up towards its no-load speed).
                    e = 0.0 if s.kind == "prop_lost" else s.value
                    a5[0:4, r] *= e
                    a5[5, r] *= e
        self.engine.vehicle.A5[:] = a5

    def _apply_battery(self) -> None:
        bat = self.engine.battery
        if bat is None:
            return
        failed = sum(int(s.value) for s in self.active if s.unit == "battery")
        cells = max(1, self._cells - failed)
        if bat.spec.cells != cells:
            bat.set_spec(dataclasses.replace(bat.spec, cells=cells))

    def readings(self, readings: Any, t_us: int) -> Any:
        """The readings the autopilot gets, each sensor's faults applied."""
        from mavsitl.sensors.samples import SensorReadings

        imu, mag, baro, gps = readings.imu, readings.mag, readings.baro, readings.gps
        if imu is not None:
            self._last["imu"] = imu
        for name, sample in (("mag", mag), ("baro", baro), ("gps", gps)):
            if sample is not None:
                self._last[name] = sample
        by_unit: dict[str, list[FaultSpec]] = {}
        for s in self.active:
            by_unit.setdefault(s.unit, []).append(s)
        # A sensor stuck from before its first sample holds its first one.
        for unit in ("accel", "gyro", "mag", "baro", "gps"):
            stuck = unit in by_unit and any(s.kind == "stuck" for s in by_unit[unit])
            if stuck and self._held.get(unit) is None:
                self._held[unit] = self._last.get(_sample_of(unit))
        # Stuck first, then the additive faults, whatever order they were injected in.
        for faults in by_unit.values():
            faults.sort(key=lambda f: f.kind != "stuck")
        imu_faults = by_unit.get("accel", []) + by_unit.get("gyro", [])
        if imu is not None and imu_faults:
            imu = self._imu(imu, by_unit)
        if any(s.kind == "delay" for s in imu_faults):
            due = self._delay("imu", imu, imu_faults, t_us)
            # Nothing due yet (the delay's first value s): the last sample again, as the engine does
            # for an IMU slower than the block; a gap would be a dropout, which HIL cannot carry.
            imu = due if due is not None else self._imu_given
        self._imu_given = imu
        if "mag" in by_unit:
            mag = self._delay("mag", self._mag(mag, by_unit["mag"], t_us), by_unit["mag"], t_us)
        if "baro" in by_unit:
            baro = self._delay("baro", self._baro(baro, by_unit["baro"], t_us), by_unit["baro"], t_us)
        if "gps" in by_unit:
            gps = self._delay("gps", self._gps(gps, by_unit["gps"], t_us), by_unit["gps"], t_us)
        return SensorReadings(imu, mag, baro, gps)

    # Per sensor ------------------------------------------------------------------------------------

    def _vec(self, unit: str, value: np.ndarray, faults: list[FaultSpec],
             held: np.ndarray | None) -> np.ndarray:
        out = np.array(value, dtype=float)
        for s in faults:
            if s.kind == "stuck" and held is not None:
                out = np.array(held, dtype=float)
            elif s.kind == "bias":
                out = out + s.vector
            elif s.kind == "noise":
                sigma = self._sigma.get(unit, 0.0) * math.sqrt(s.value**2 - 1.0)
                out = out + sigma * self._rngs[id(s)].standard_normal(3)
            elif s.kind == "interference":
                out = out + np.asarray(s.vector) * float(np.sum(self.engine.vehicle.current_A))
        return out

    def _imu(self, imu: Any, by_unit: dict) -> Any:
        accel, gyro = imu.accel_frd_m_s2, imu.gyro_frd_rad_s
        if "accel" in by_unit:
            h = self._held.get("accel")
            accel = self._vec("accel", accel, by_unit["accel"], None if h is None else h.accel_frd_m_s2)
        if "gyro" in by_unit:
            h = self._held.get("gyro")
            gyro = self._vec("gyro", gyro, by_unit["gyro"], None if h is None else h.gyro_frd_rad_s)
        return dataclasses.replace(imu, accel_frd_m_s2=accel, gyro_frd_rad_s=gyro)

    def _mag(self, mag: Any, faults: list[FaultSpec], t_us: int) -> Any:
        if mag is None or _silent(faults, t_us):
            return None
        h = self._held.get("mag")
        return dataclasses.replace(mag, field_frd_gauss=self._vec(
            "mag", mag.field_frd_gauss, faults, None if h is None else h.field_frd_gauss))

    def _baro(self, baro: Any, faults: list[FaultSpec], t_us: int) -> Any:
        from mavsitl.sensors.atmosphere import isa_pressure_Pa, pressure_altitude_m

        if baro is None or _silent(faults, t_us):
            return None
        p_pa, temp = baro.pressure_hPa * 100.0, baro.temperature_degC
        for s in faults:
            if s.kind == "stuck" and self._held.get("baro") is not None:
                p_pa, temp = self._held["baro"].pressure_hPa * 100.0, self._held["baro"].temperature_degC
            elif s.kind == "bias":
                p_pa = isa_pressure_Pa(pressure_altitude_m(p_pa) + s.value)
            elif s.kind == "noise":
                extra_pa = self._sigma.get("baro", 0.0) * math.sqrt(s.value**2 - 1.0)
                p_pa += extra_pa * float(self._rngs[id(s)].standard_normal())
        return dataclasses.replace(baro, pressure_hPa=p_pa / 100.0, temperature_degC=temp,
                                   pressure_alt_m=pressure_altitude_m(p_pa))

    def _gps(self, gps: Any, faults: list[FaultSpec], t_us: int) -> Any:
        if gps is None or _silent(faults, t_us):
            return None
        out = gps
        for s in faults:
            if s.kind == "stuck" and self._held.get("gps") is not None:
                h = self._held["gps"]
                out = dataclasses.replace(h, t_us=out.t_us)
            elif s.kind == "no_fix":
                # GPS_FIX_TYPE_NO_FIX (1): a receiver that is there but has no solution (0 means
                # no GPS at all); PX4 treats both as no position.
                out = dataclasses.replace(out, fix_type=1, satellites_visible=0)
            elif s.kind == "bias":
                out = self._gps_moved(out, s.vector)
            elif s.kind == "noise":
                sigma = self._sigma.get("gps", 0.0) * math.sqrt(s.value**2 - 1.0)
                e = sigma * self._rngs[id(s)].standard_normal(6)
                out = self._gps_moved(out, e[:3], e[3:])
            elif s.kind == "jamming":
                since_s = max(0.0, out.t_us * 1e-6 - s.start_s)  # on the fix's own clock
                sats = max(0, out.satellites_visible - int(since_s // JAMMING_SATELLITE_LOSS_S))
                fix = out.fix_type if sats >= MIN_FIX_SATELLITES else 1
                eph0, epv0 = out.eph_m, out.epv_m
                eph, epv = eph0 + s.value * since_s, epv0 + s.value * since_s
                # On top of the healthy error (eph0, epv0: its own RMS) so that the total's RMS is
                # the grown eph (DRMS: N and E share it) and epv.
                sig_h = math.sqrt(0.5 * (eph * eph - eph0 * eph0))
                sigma = np.array([sig_h, sig_h, math.sqrt(epv * epv - epv0 * epv0)])
                wander = self._wanders.get(id(s))
                if wander is None:
                    wander = self._wanders[id(s)] = _Wander(self._rngs[id(s)], JAMMING_WANDER_TIME_S)
                dp, dv = wander.offsets(out.t_us, sigma)
                out = dataclasses.replace(self._gps_moved(out, dp, dv), eph_m=eph, epv_m=epv,
                                          satellites_visible=sats, fix_type=fix)
        return out

    def _gps_moved(self, gps: Any, offset_ned_m: Any, dv_ned_m_s: Any = None) -> Any:
        from mavsitl.geodesy import LocalFrame

        frame = LocalFrame(self.engine.home)
        n, e, d = frame.to_ned(gps.lat_deg, gps.lon_deg, gps.alt_msl_m)
        lat, lon, alt = frame.to_geodetic(n + offset_ned_m[0], e + offset_ned_m[1], d + offset_ned_m[2])
        if dv_ned_m_s is None:
            return dataclasses.replace(gps, lat_deg=lat, lon_deg=lon, alt_msl_m=alt)
        vn, ve, vd = (float(x) for x in np.add(gps.vel_ned_m_s, dv_ned_m_s))
        course = math.degrees(math.atan2(ve, vn)) % 360.0
        # As the GPS model: a tiny negative angle rounds up to 360.0, out of [0, 360).
        course = 0.0 if course >= 360.0 else course
        return dataclasses.replace(gps, lat_deg=lat, lon_deg=lon, alt_msl_m=alt,
                                   vel_ned_m_s=np.array((vn, ve, vd)), ground_speed_m_s=math.hypot(vn, ve),
                                   course_deg=course)

    def _delay(self, name: str, sample: Any, faults: list[FaultSpec], t_us: int) -> Any:
        # The longest, when the gyro and the accelerometer both delay their one IMU sample.
        delay = max((s.value for s in faults if s.kind == "delay"), default=None)
        if delay is None:
            return sample
        q = self._delayed.setdefault(name, collections.deque())
        if sample is not None:
            q.append((t_us + round(delay * 1e6), sample))  # on top of the sensor's own latency
        out = None
        while q and q[0][0] <= t_us:
            out = q.popleft()[1]  # the newest that is due (at most one per block, as live)
        return out


# MAV_CMD_INJECT_FAILURE from a ground station ------------------------------------------------------
#
# What PX4 SITL does with it (commander's FailureInjector, simulator_mavlink's failure injections and
# the newer failure_injection table): param1 FAILURE_UNIT, param2 FAILURE_TYPE, param3 instance
# (1-based, 0 = every instance); FAILURE_TYPE_OK clears the unit; a new type replaces the unit's
# earlier one; a pair it cannot do is answered UNSUPPORTED. The sizes below are ours (PX4's sensor
# simulators have none: they block or freeze a sensor), each a clearly visible failure rather than
# a subtle one, so that a ground station or a test sees it act.

FAILURE_UNITS: dict[int, str] = {0: "gyro", 1: "accel", 2: "mag", 3: "baro", 4: "gps", 100: "battery",
                                 101: "motor"}
ABSENT_UNITS: dict[int, str] = {5: "optical flow sensor", 6: "visual-inertial odometry",
                                7: "distance sensor", 8: "airspeed sensor", 102: "servo",
                                103: "avoidance system", 104: "RC receiver", 105: "MAVLink signal"}
FAILURE_TYPES = ("ok", "off", "stuck", "garbage", "wrong", "slow", "delayed", "intermittent")
GARBAGE_NOISE_FACTOR = 10.0  # GARBAGE: the sensor's white-noise σ × 10
WRONG_BIAS: dict[str, tuple[float, float, float]] = {
    "gyro": (0.1, 0.0, 0.0),   # rad/s about x (5.7 °/s): a rate the estimator's gyro bias cannot absorb
    "accel": (1.0, 0.0, 0.0),  # m/s² along x: 5.8° of apparent tilt
    "mag": (0.2, 0.0, 0.0),    # gauss along x: a large fraction of the earth's 0.2-0.6 gauss
    "gps": (50.0, 0.0, 0.0),   # m north: a position jump
}
WRONG_BARO_M = 20.0  # m added to the pressure altitude
WRONG_MOTOR_EFFICIENCY = 0.5  # thrust and torque halved (PX4 falsifies the ESC report instead)
WRONG_BATTERY_CELLS = 1  # one cell fails short
SLOW_DELAY_S = 0.25
DELAYED_DELAY_S = 0.5
INTERMITTENT_PERIOD_S = 2.0  # 1 s of samples, 1 s without

_NONE = (0.0, 0.0, 0.0)
# (unit, FAILURE_TYPE name) → (kind, value, vector); a pair missing here is UNSUPPORTED.
_FROM_TYPE: dict[tuple[str, str], tuple[str, float, tuple[float, float, float]]] = {
    ("gyro", "stuck"): ("stuck", math.nan, _NONE),
    ("gyro", "garbage"): ("noise", GARBAGE_NOISE_FACTOR, _NONE),
    ("gyro", "wrong"): ("bias", math.nan, WRONG_BIAS["gyro"]),
    ("gyro", "slow"): ("delay", SLOW_DELAY_S, _NONE),
    ("gyro", "delayed"): ("delay", DELAYED_DELAY_S, _NONE),
    ("accel", "stuck"): ("stuck", math.nan, _NONE),
    ("accel", "garbage"): ("noise", GARBAGE_NOISE_FACTOR, _NONE),
    ("accel", "wrong"): ("bias", math.nan, WRONG_BIAS["accel"]),
    ("accel", "slow"): ("delay", SLOW_DELAY_S, _NONE),
    ("accel", "delayed"): ("delay", DELAYED_DELAY_S, _NONE),
    ("mag", "off"): ("dropout", math.nan, _NONE),
    ("mag", "stuck"): ("stuck", math.nan, _NONE),
    ("mag", "garbage"): ("noise", GARBAGE_NOISE_FACTOR, _NONE),
    ("mag", "wrong"): ("bias", math.nan, WRONG_BIAS["mag"]),
    ("mag", "slow"): ("delay", SLOW_DELAY_S, _NONE),
    ("mag", "delayed"): ("delay", DELAYED_DELAY_S, _NONE),
    ("mag", "intermittent"): ("intermittent", INTERMITTENT_PERIOD_S, _NONE),
    ("baro", "off"): ("dropout", math.nan, _NONE),
    ("baro", "stuck"): ("stuck", math.nan, _NONE),
    ("baro", "garbage"): ("noise", GARBAGE_NOISE_FACTOR, _NONE),
    ("baro", "wrong"): ("bias", WRONG_BARO_M, _NONE),
    ("baro", "slow"): ("delay", SLOW_DELAY_S, _NONE),
    ("baro", "delayed"): ("delay", DELAYED_DELAY_S, _NONE),
    ("baro", "intermittent"): ("intermittent", INTERMITTENT_PERIOD_S, _NONE),
    ("gps", "off"): ("dropout", math.nan, _NONE),
    ("gps", "stuck"): ("stuck", math.nan, _NONE),
    ("gps", "garbage"): ("noise", GARBAGE_NOISE_FACTOR, _NONE),
    ("gps", "wrong"): ("bias", math.nan, WRONG_BIAS["gps"]),
    ("gps", "slow"): ("delay", SLOW_DELAY_S, _NONE),
    ("gps", "delayed"): ("delay", DELAYED_DELAY_S, _NONE),
    ("gps", "intermittent"): ("intermittent", INTERMITTENT_PERIOD_S, _NONE),
    ("battery", "wrong"): ("cell", WRONG_BATTERY_CELLS, _NONE),
    ("motor", "off"): ("off", math.nan, _NONE),
    ("motor", "wrong"): ("efficiency", WRONG_MOTOR_EFFICIENCY, _NONE),
}

# Why a pair we have the unit for is not done, for the ground station's STATUSTEXT.
_WHY_NOT: dict[tuple[str, str], str] = {
    ("gyro", "off"): "an IMU without samples is not modelled (HIL_SENSOR always carries them); use STUCK",
    ("accel", "off"): "an IMU without samples is not modelled (HIL_SENSOR always carries them); use STUCK",
    ("motor", "stuck"): "a motor cannot be held at one speed here; use OFF or WRONG",
    ("battery", "off"): "the battery powers the motors; switching it off is not modelled",
}


class UnsupportedFailure(Exception):
    """A FAILURE_UNIT or FAILURE_TYPE this vehicle does not have or cannot do (MAV_RESULT_UNSUPPORTED)."""


@dataclasses.dataclass(frozen=True, slots=True)
class FailureRequest:
    """A MAV_CMD_INJECT_FAILURE as faults: end ``unit``'s faults under way (for ``instance``), then
    inject ``specs`` (none: FAILURE_TYPE_OK, only the end)."""

    unit: str
    type_name: str
    instance: int
    specs: tuple[FaultSpec, ...]


def from_inject_failure(unit: int, failure_type: int, instance: int, t_s: float) -> FailureRequest:
    """The faults of MAV_CMD_INJECT_FAILURE (``unit`` param1, ``failure_type`` param2, ``instance``
    param3, all already whole numbers) at simulated time ``t_s``, each to the end of the run.

    ========  =========  ======  =========  ============  =============  ============
    unit      OFF        STUCK   GARBAGE    WRONG         SLOW, DELAYED  INTERMITTENT
    ========  =========  ======  =========  ============  =============  ============
    gyro      —          stuck   noise ×10  +0.1 rad/s x  0.25 s, 0.5 s  —
    accel     —          stuck   noise ×10  +1 m/s² x     0.25 s, 0.5 s  —
    mag       dropout    stuck   noise ×10  +0.2 G x      0.25 s, 0.5 s  2 s period
    baro      dropout    stuck   noise ×10  +20 m         0.25 s, 0.5 s  2 s period
    gps       dropout    stuck   noise ×10  +50 m north   0.25 s, 0.5 s  2 s period
    battery   —          —       —          1 cell fails  —              —
    motor     off        —       —          thrust ×0.5   —              —
    ========  =========  ======  =========  ============  =============  ============

    "—" is UNSUPPORTED; OK ends the unit's faults. A gyro or accelerometer delay delays the whole IMU
    sample (they come in one). Raises :class:`UnsupportedFailure` for a unit the
    vehicle lacks or a pair marked "—", ValueError for an instance that does not exist (one of each
    sensor and the battery: 0 or 1; a motor: 0 to 16, checked against the airframe by the engine).
    """
    if unit in ABSENT_UNITS:
        raise UnsupportedFailure(f"this vehicle has no {ABSENT_UNITS[unit]}")
    if unit not in FAILURE_UNITS:
        raise UnsupportedFailure(f"unknown failure unit {unit}")
    if not 0 <= failure_type < len(FAILURE_TYPES):
        raise UnsupportedFailure(f"unknown failure type {failure_type}")
    name, type_name = FAILURE_UNITS[unit], FAILURE_TYPES[failure_type]
    if name == "motor":
        if not 0 <= instance <= 16:
            raise ValueError(f"motor {instance}: motors are numbered 1 to 16 (0: every motor)")
    elif instance not in (0, 1):
        raise ValueError(f"{name} {instance}: this vehicle has one {name} (instance 1, or 0 for all)")
    if type_name == "ok":
        return FailureRequest(name, type_name, instance, ())
    how = _FROM_TYPE.get((name, type_name))
    if how is None:
        why = _WHY_NOT.get((name, type_name), "not modelled")
        raise UnsupportedFailure(f"{name} {type_name.upper()}: {why}")
    kind, value, vector = how
    spec = FaultSpec(unit=name, kind=kind, start_s=max(0.0, t_s), instance=instance if name == "motor" else 0,
                     value=value, vector=vector)
    return FailureRequest(name, type_name, instance, (spec,))


def ground_station_injector(engine: Any) -> Callable[[int, int, int], tuple[int, str]]:
    """The ``inject_failure`` callback of :class:`mavsitl.link.gcs.GcsLink` for ``engine``: takes
    param1..3 of MAV_CMD_INJECT_FAILURE as whole numbers, acts at the engine's current time and
    returns (MAV_RESULT, a text for the ground station). Called between blocks, from the loop."""
    from pymavlink.dialects.v20 import common as mavlink

    def inject(unit: int, failure_type: int, instance: int) -> tuple[int, str]:
        t_us = engine.vehicle.t_us
        try:
            req = from_inject_failure(unit, failure_type, instance, t_us * 1e-6)
            for spec in req.specs:
                if engine.faults is None:
                    check_fits(engine, spec)
                else:
                    engine.faults.check(spec)
        except UnsupportedFailure as exc:
            return mavlink.MAV_RESULT_UNSUPPORTED, str(exc)
        except ValueError as exc:
            return mavlink.MAV_RESULT_DENIED, str(exc)
        which = req.unit if req.unit != "motor" else (
            "every motor" if req.instance == 0 else f"motor {req.instance}")
        # A unit is in one failure mode at a time (as PX4's failure table): the new one replaces it.
        ended = 0 if engine.faults is None else engine.faults.end(req.unit, req.instance, t_us)
        for spec in req.specs:
            engine.inject_fault(spec)
        if not req.specs:
            return mavlink.MAV_RESULT_ACCEPTED, f"{which} ok" + ("" if ended else " (nothing had failed)")
        spec = req.specs[0]
        detail = spec.kind if math.isnan(spec.value) else f"{spec.kind} {spec.value:g}"
        if any(spec.vector):
            detail += " " + "/".join(f"{v:g}" for v in spec.vector)
        return mavlink.MAV_RESULT_ACCEPTED, f"{which} {req.type_name} ({detail})"

    return inject
