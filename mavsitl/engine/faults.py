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
           total per-sample σ is ``value`` × the configured one), ``interference`` (mag only: a
           field of ``vector`` gauss per ampere of the motors' total current, as a power lead near
           the compass makes), ``dropout`` (mag only: no samples).
baro       ``dropout``, ``stuck``, ``bias`` (``value`` m added to the pressure altitude, the pressure
           moved consistently by the ISA), ``noise``, ``delay`` (``value`` s).
gps        ``dropout``, ``stuck``, ``no_fix`` (fix type 1 NO_FIX, no satellites), ``bias`` (``vector`` m
           N, E, D added to the position: a jump), ``jamming`` (eph and epv grow by ``value`` m per s
           and one satellite is lost every 2 s; below 4 the fix is lost), ``delay``.
battery    ``cell`` (``value`` cells of the pack fail short: its voltage drops by their share).
=========  ===========================================================================================
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any

import numpy as np

from mavsitl import config
from mavsitl.config import param

KINDS: dict[str, tuple[str, ...]] = {
    "motor": ("off", "efficiency", "prop_lost"),
    "accel": ("stuck", "bias", "noise"),
    "gyro": ("stuck", "bias", "noise"),
    "mag": ("dropout", "stuck", "bias", "noise", "interference"),
    "baro": ("dropout", "stuck", "bias", "noise", "delay"),
    "gps": ("dropout", "stuck", "no_fix", "bias", "jamming", "delay"),
    "battery": ("cell",),
}
FAULT_STREAM = 0xFA17  # the faults' generator: SeedSequence([seed, FAULT_STREAM])
JAMMING_SATELLITE_LOSS_S = 2.0
MIN_FIX_SATELLITES = 4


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
                                                 "eph growth m/s, failed cells", check=config.Check(
                                                     lambda v: not math.isinf(v), "a finite number"))
    vector: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), unit="1", doc="the bias or interference vector", check=config.all_finite())

    def __post_init__(self) -> None:
        if self.unit in KINDS and self.kind not in KINDS[self.unit]:
            raise ValueError(f"field 'kind': a {self.unit} fault is one of {', '.join(KINDS[self.unit])}, "
                             f"got {self.kind!r}")
        need_value = {"efficiency", "noise", "delay", "jamming", "cell"}
        if self.unit == "baro":
            need_value.add("bias")
        if self.kind in need_value and math.isnan(self.value):
            raise ValueError(f"field 'value': a {self.unit} {self.kind} fault needs a value")
        if self.kind == "efficiency" and not 0.0 <= self.value <= 1.0:
            raise ValueError(f"field 'value': an efficiency is in [0, 1], got {self.value}")
        if self.kind == "noise" and not self.value >= 1.0:
            raise ValueError(f"field 'value': a noise factor is >= 1, got {self.value}")
        if self.kind in ("delay", "jamming") and not self.value > 0.0:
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


def _noise_sigmas(sensor_config: Any) -> dict[str, float]:
    """Per-sample white-noise σ of each sensor as configured (density × √rate)."""
    c = sensor_config
    imu_hz = c.imu.rate_hz
    return {"accel": c.imu.accel.noise_density_m_s2_per_sqrt_Hz * math.sqrt(imu_hz),
            "gyro": c.imu.gyro.noise_density_rad_s_per_sqrt_Hz * math.sqrt(imu_hz),
            "mag": c.mag.noise_density_gauss_per_sqrt_Hz * math.sqrt(c.mag.rate_hz),
            "baro": c.baro.pressure_noise_sigma_Pa}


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

    def inject(self, spec: FaultSpec) -> None:
        if spec.unit == "battery" and self.engine.battery is None:
            raise ValueError("a battery fault needs a battery model (this run has none)")
        if spec.unit == "motor" and spec.instance > self.engine.airframe.n_rotors:
            raise ValueError(f"field 'instance': the airframe has {self.engine.airframe.n_rotors} motors, "
                             f"got motor {spec.instance}")
        if spec.unit == "battery" and spec.value >= self._cells:
            raise ValueError(f"field 'value': the pack has {self._cells} cells; "
                             f"{int(spec.value)} cannot fail")
        self.specs.append(spec)
        # Each fault its own stream: adding one does not change another's noise.
        self._rngs[id(spec)] = self._rng.spawn(1)[0]

    # Per block -------------------------------------------------------------------------------------

    def update(self, t_us: int) -> None:
        active = [s for s in self.specs if s.active(t_us)]
        if active == self.active:
            return
        for s in active:
            if s not in self.active and s.kind == "stuck":
                self._held[s.unit] = self._last.get("imu" if s.unit in ("accel", "gyro") else s.unit)
        for s in self.active:
            if s not in active and s.kind == "delay":
                self._delayed.pop(s.unit, None)  # back to live samples; the held-back ones are lost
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
                self._held[unit] = self._last.get("imu" if unit in ("accel", "gyro") else unit)
        # Stuck first, then the additive faults, whatever order they were injected in.
        for faults in by_unit.values():
            faults.sort(key=lambda f: f.kind != "stuck")
        if imu is not None and ("accel" in by_unit or "gyro" in by_unit):
            imu = self._imu(imu, by_unit)
        if "mag" in by_unit:
            mag = self._mag(mag, by_unit["mag"])
        if "baro" in by_unit:
            baro = self._delay("baro", self._baro(baro, by_unit["baro"]), by_unit["baro"], t_us)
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

    def _mag(self, mag: Any, faults: list[FaultSpec]) -> Any:
        if mag is None or any(s.kind == "dropout" for s in faults):
            return None
        h = self._held.get("mag")
        return dataclasses.replace(mag, field_frd_gauss=self._vec(
            "mag", mag.field_frd_gauss, faults, None if h is None else h.field_frd_gauss))

    def _baro(self, baro: Any, faults: list[FaultSpec]) -> Any:
        from mavsitl.sensors.atmosphere import isa_pressure_Pa, pressure_altitude_m

        if baro is None or any(s.kind == "dropout" for s in faults):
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
        if gps is None or any(s.kind == "dropout" for s in faults):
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
            elif s.kind == "jamming":
                since_s = max(0.0, out.t_us * 1e-6 - s.start_s)  # on the fix's own clock
                sats = max(0, out.satellites_visible - int(since_s // JAMMING_SATELLITE_LOSS_S))
                fix = out.fix_type if sats >= MIN_FIX_SATELLITES else 1
                out = dataclasses.replace(out, eph_m=out.eph_m + s.value * since_s,
                                          epv_m=out.epv_m + s.value * since_s,
                                          satellites_visible=sats, fix_type=fix)
        return out

    def _gps_moved(self, gps: Any, offset_ned_m: Any) -> Any:
        from mavsitl.geodesy import LocalFrame

        frame = LocalFrame(self.engine.home)
        n, e, d = frame.to_ned(gps.lat_deg, gps.lon_deg, gps.alt_msl_m)
        lat, lon, alt = frame.to_geodetic(n + offset_ned_m[0], e + offset_ned_m[1], d + offset_ned_m[2])
        return dataclasses.replace(gps, lat_deg=lat, lon_deg=lon, alt_msl_m=alt)

    def _delay(self, name: str, sample: Any, faults: list[FaultSpec], t_us: int) -> Any:
        delay = next((s.value for s in faults if s.kind == "delay"), None)
        if delay is None:
            return sample
        q = self._delayed.setdefault(name, collections.deque())
        if sample is not None:
            q.append((t_us + round(delay * 1e6), sample))  # on top of the sensor's own latency
        out = None
        while q and q[0][0] <= t_us:
            out = q.popleft()[1]  # the newest that is due (at most one per block, as live)
        return out
