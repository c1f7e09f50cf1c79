"""The scenario file: its fields, and :func:`load_scenario`, which validates the whole file."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mavsitl import config
from mavsitl.config import ConfigError, in_range, non_negative, one_of, param, positive
from mavsitl.engine.faults import FaultSpec
from mavsitl.physics.wind import WindConfig
from mavsitl.scenario.checks import CHECKS, expected_items

_LOG_RATES_HZ = (250.0, 125.0, 50.0, 25.0, 10.0, 5.0, 2.0, 1.0)  # divisors of the 250 Hz tick
_END_CONDITIONS = ("disarmed", "landed", "mission_complete", "duration")
_EVENTS = (
    "prearm_ok",
    "armed",
    "airborne",
    "takeoff_complete",
    "mission_started",
    "item_reached",
    "mission_complete",
    "landed",
    "disarmed",
)
_ACTIONS = (
    "arm",
    "disarm",
    "terminate",
    "takeoff",
    "start_mission",
    "set_mode",
    "land",
    "rtl",
    "hold",
    "change_speed",
    "set_param",
)
_SEEDS_MAX = 100_000  # runs of one scenario in one suite
_ITEM_COMMANDS = ("takeoff", "waypoint", "loiter_time", "loiter_unlim", "land", "rtl", "change_speed", "jump")


# The file ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class HomeSpec:
    lat_deg: float = param(47.397742, unit="deg", doc="home latitude (WGS-84)", check=in_range(-89.9, 89.9))
    lon_deg: float = param(8.545594, unit="deg", doc="home longitude (WGS-84)", check=in_range(-180.0, 180.0))
    # The barometer's ISA troposphere: a home outside it fails at the first baro sample.
    alt_msl_m: float = param(488.0, unit="m", doc="home altitude above mean sea level",
                             check=in_range(-1000.0, 11000.0))


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ItemSpec:
    """One inline mission item; positions either local (north/east of home) or geodetic."""

    command: str = param(unit="1", doc="mission command", check=one_of(*_ITEM_COMMANDS))
    north_m: float | None = param(None, unit="m", doc="position north of home", check=config.finite())
    east_m: float | None = param(None, unit="m", doc="position east of home", check=config.finite())
    lat_deg: float | None = param(None, unit="deg", doc="latitude", check=in_range(-90.0, 90.0))
    lon_deg: float | None = param(None, unit="deg", doc="longitude", check=in_range(-180.0, 180.0))
    alt_m: float | None = param(None, unit="m", doc="altitude above home", check=config.finite())
    hold_s: float | None = param(None, unit="s", doc="waypoint hold / loiter time", check=non_negative())
    acceptance_m: float | None = param(None, unit="m", doc="waypoint acceptance radius", check=positive())
    yaw_deg: float | None = param(None, unit="deg", doc="waypoint heading (none: face the leg)",
                                  check=config.finite())
    speed_m_s: float | None = param(None, unit="m/s", doc="change_speed: horizontal speed", check=positive())
    target: int | None = param(None, unit="1", doc="jump: index of the item to jump to", check=non_negative())
    repeat: int | None = param(None, unit="1", doc="jump: repeat count (-1: forever)",
                               check=in_range(-1, 1e9))


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class MissionSpec:
    items: tuple[ItemSpec, ...] = param((), unit="1", doc="the mission items, in order")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ActionSpec:
    """One step of the timeline: ``do`` at sim time ``at_s``, or ``delay_s`` after event ``on``."""

    do: str = param(unit="1", doc="the command", check=one_of(*_ACTIONS))
    at_s: float | None = param(None, unit="s", doc="simulated time to act at", check=non_negative())
    on: str | None = param(None, unit="1", doc="scenario event to act on", check=one_of(*_EVENTS))
    item: int | None = param(None, unit="1", doc="on = item_reached: the mission item (seq)",
                             check=non_negative())
    delay_s: float = param(0.0, unit="s", doc="act this long after the event", check=non_negative())
    alt_m: float | None = param(None, unit="m", doc="takeoff: altitude above home", check=positive())
    mode: str | None = param(None, unit="1", doc="set_mode: PX4 mode name (AUTO.LOITER, POSCTL, ...)")
    speed_m_s: float | None = param(None, unit="m/s", doc="change_speed: horizontal speed", check=positive())
    value: float | None = param(None, unit="1", doc="set_param: value (in the parameter's unit)",
                                check=config.finite())
    expect: str = param("accepted", unit="1", doc="the answer the command must get",
                        check=one_of("accepted", "rejected"))
    # Last: the field's name shadows config.param inside the class body.
    param: str | None = param(None, unit="1", doc="set_param: PX4 parameter name")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class FaultTrigger:
    """A ``[[faults]]`` entry that starts on a scenario event instead of at ``start_s``."""

    on: str = param(unit="1", doc="scenario event the fault starts on", check=one_of(*_EVENTS))
    item: int | None = param(None, unit="1", doc="on = item_reached: the mission item (seq)",
                             check=non_negative())
    delay_s: float = param(0.0, unit="s", doc="start this long after the event", check=non_negative())


_TRIGGER_KEYS = ("on", "item", "delay_s")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class AssertSpec:
    """One check evaluated on the run (``[[assert]]``)."""

    check: str = param(unit="1", doc="what to check (see mavsitl.scenario.CHECKS)")
    limit: float | None = param(None, unit="the check's unit", doc="the limit the measured value is held to",
                                check=config.finite())
    name: str | None = param(None, unit="1", doc="test name in the reports (default: the check)")
    from_s: float | None = param(None, unit="s", doc="evaluate log rows from this time on",
                                 check=non_negative())
    to_s: float | None = param(None, unit="s", doc="evaluate log rows up to this time", check=non_negative())
    text: str | None = param(None, unit="1", doc="failsafe checks: a regular expression the autopilot's "
                             "message must match (default: any failsafe message)")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ScenarioSpec:
    """The top level of a scenario file (``sensors``, ``params`` and ``[[assert]]`` are read apart)."""

    name: str | None = param(None, unit="1", doc="scenario name (default: the file's stem)")
    description: str = param("", unit="1", doc="one line for the report")
    airframe: str = param("pelican", unit="1", doc="airframe preset or TOML file (relative to this file)")
    model: str | None = param(None, unit="1", doc="model level (default: the airframe's)",
                              check=one_of("base", "simple", "full"))
    seed: int = param(0, unit="1", doc="seed of every random draw", check=in_range(0, config.SEED_MAX))
    truth: bool = param(False, unit="1", doc="fly on ground truth instead of the estimator")
    home: HomeSpec = param(HomeSpec(), unit="1", doc="home: origin of NED, where the vehicle powers up")
    duration_s: float = param(unit="s", doc="time limit of the run (simulated)", check=positive())
    speed: float | str = param("max", unit="1", doc="pacing: 'max' or a factor of real time")
    end: str = param("disarmed", unit="1", doc="what ends the run", check=one_of(*_END_CONDITIONS))
    log_rate_hz: float = param(50.0, unit="Hz", doc="log rate", check=one_of(*_LOG_RATES_HZ))
    mission_file: str | None = param(None, unit="1", doc="QGC .plan or WPL 110 file (relative to this file)")
    mission: MissionSpec | None = param(None, unit="1", doc="inline mission ([[mission.items]])")
    actions: tuple[ActionSpec, ...] = param((), unit="1", doc="the timeline ([[actions]])")
    autopilot: str = param("builtin", unit="1", doc="who flies: the built-in autopilot, or an external one "
                           "over the PX4 simulator API (px4)", check=one_of("builtin", "px4"))
    wind: WindConfig = param(WindConfig(), unit="1", doc="the air: mean wind, profile, turbulence, gusts "
                             "([wind], docs/environment.md)")
    faults: tuple[FaultSpec, ...] = param((), unit="1",
                                          doc="injected faults ([[faults]], docs/environment.md)")
    seeds: tuple[int, ...] | str | None = param(None, unit="1", doc="the seeds a suite flies it with: a "
                                                "list, or 'A..B' (default: seed alone)")
    expect: str = param("pass", unit="1", doc="'fail': the run passes when a check fails (a negative "
                        "test)", check=one_of("pass", "fail"))
    wpl_home_row: bool = param(True, unit="1", doc="a QGC WPL mission_file's row 0 is the home position, "
                               "not an item (as QGroundControl and MAVProxy read it)")
    fence_file: str | None = param(None, unit="1", doc="QGC .plan whose geoFence and rallyPoints the "
                                   "autopilot gets (default: mission_file when it is a .plan)")


@dataclasses.dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario: the file's spec and everything resolved from it."""

    path: Path
    name: str
    spec: ScenarioSpec
    checks: tuple[AssertSpec, ...]
    airframe: Any  # mavsitl.physics.airframe.Airframe
    level: str
    sensors: Any  # mavsitl.sensors.config.SensorConfig
    params: Any  # mavsitl.autopilot.params.AutopilotParams
    param_overrides: tuple[tuple[str, float], ...]
    home: Any  # mavsitl.geodesy.Home
    mission: tuple[Any, ...]  # mavsitl.mission.MissionItem
    speed: float | None  # None: as fast as possible
    # Per [[faults]] entry: None (at its start_s) or the event it starts on.
    fault_triggers: tuple[FaultTrigger | None, ...] = ()
    battery: Any = None  # mavsitl.physics.battery.BatterySpec (None: the airframe voltage's default)
    # The [wind] gusts that start on an event (taken out of spec.wind), with their triggers.
    event_gusts: tuple[tuple[Any, FaultTrigger], ...] = ()
    seeds: tuple[int, ...] = ()  # a suite's seeds (empty: spec.seed alone)
    # After a dispersion draw: the file's airframe, which the autopilot is built for (None: airframe).
    nominal_airframe: Any = None
    dispersions: tuple[Any, ...] = ()  # mavsitl.scenario.dispersions.Dispersion, in file order
    # What the file asks that mavsitl changed or will not do as written (a cleaned name, a capped
    # speed): printed before the run and kept in the report.
    notes: tuple[str, ...] = ()
    # The fence and rally points of fence_file (or of a .plan mission_file): mavsitl.autopilot.geofence's
    # Geofence (None: none given) and RallyPoint s.
    geofence: Any = None
    rally: tuple[Any, ...] = ()

    def check_names(self) -> list[str]:
        return [c.name or c.check for c in self.checks]



# Loading ---------------------------------------------------------------------------------------------


def _err(file: str, where: str, what: str) -> ConfigError:
    return ConfigError(f"{file}: field '{where}': {what}")


def _rel(base: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


def parse_seeds(value: Any, where: str) -> tuple[int, ...]:
    """A seed list: ``[1, 2, 5]``, ``"1..50"`` (both ends included), ``"1,2,5"`` or one integer;
    ConfigError naming ``where`` (a field or an option) otherwise."""
    def bad(why: str) -> ConfigError:
        return ConfigError(f"{where}: {why}, got {value!r}")

    if isinstance(value, bool):
        raise bad("expected seeds (a list, 'A..B' or 'A,B,C')")
    if isinstance(value, int):
        value = [value]
    if isinstance(value, str):
        text = value.strip()
        m = re.fullmatch(r"(\d+)\s*\.\.\s*(\d+)", text)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise bad(f"the range ends before it starts ({hi} < {lo})")
            if hi - lo >= _SEEDS_MAX:
                raise bad(f"more than {_SEEDS_MAX} seeds")
            value = list(range(lo, hi + 1))
        elif re.fullmatch(r"\d+(\s*,\s*\d+)*", text):
            value = [int(x) for x in text.split(",")]
        else:
            raise bad("expected seeds as 'A..B' or 'A,B,C' (integers >= 0)")
    if not isinstance(value, list | tuple) or not value:
        raise bad("expected a non-empty list of seeds")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= config.SEED_MAX:
            raise bad(f"a seed is an integer from 0 to {config.SEED_MAX}")
    if len(set(value)) != len(value):
        raise bad("a seed is listed twice (its runs would be the same run)")
    if len(value) > _SEEDS_MAX:
        raise bad(f"more than {_SEEDS_MAX} seeds")
    return tuple(value)


def safe_name(name: str) -> str:
    """``name`` as one file name: no separators, no leading dots (reports are ``<name>.seed<N>...``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "scenario"


def load_scenario(path: str | Path | Mapping[str, Any], *, base_dir: str | Path | None = None) -> Scenario:
    """Read and validate a scenario file, or a table of its fields (``base_dir``: where the table's
    relative file names start; default the working directory); raises ConfigError naming the file and
    the field."""
    from mavsitl.autopilot.params import ParamError, ParameterStore, default_params
    from mavsitl.geodesy import Home
    from mavsitl.physics.airframe import load_airframe, preset_names
    from mavsitl.sensors.config import SensorConfig, load_sensor_config

    if isinstance(path, Mapping):
        base = Path(base_dir if base_dir is not None else ".")
        p, file, table = base / "inline.toml", "inline scenario", dict(path)
    else:
        p = Path(path)
        file = str(p)
        table = dict(config.load_toml(p))
        base = p.parent
    known = ({f.name for f in dataclasses.fields(ScenarioSpec)}
             | {"assert", "params", "sensors", "battery", "dispersions"})
    unknown = sorted(set(table) - known)
    if unknown:
        raise _err(file, unknown[0], f"unknown key (expected one of: {', '.join(sorted(known))})")
    raw_asserts = table.pop("assert", [])
    raw_params = table.pop("params", {})
    raw_sensors = table.pop("sensors", None)
    raw_battery = table.pop("battery", {})
    raw_dispersions = table.pop("dispersions", {})
    home_given = "home" in table
    triggers = _fault_triggers(table, file)
    gust_triggers = _gust_triggers(table, file)
    spec: ScenarioSpec = config.build(ScenarioSpec, table, file=file)
    # Gusts on an event join the air when the event comes (the monitor adds them), not at t = 0.
    event_gusts = tuple((g, trig) for g, trig in zip(spec.wind.gusts, gust_triggers or (None,) * len(
        spec.wind.gusts), strict=True) if trig is not None)
    if event_gusts:
        timed = tuple(g for g, trig in zip(spec.wind.gusts, gust_triggers, strict=True) if trig is None)
        spec = dataclasses.replace(spec, wind=dataclasses.replace(spec.wind, gusts=timed))

    speed = _scenario_speed(spec.speed, file)
    from mavsitl.scenario import dispersions as disp

    dispersions = disp.parse(raw_dispersions, file)
    seeds = () if spec.seeds is None else parse_seeds(spec.seeds, f"{file}: field 'seeds'")
    notes = []
    scn_name = spec.name or p.stem
    if safe_name(scn_name) != scn_name:
        notes.append(f"name {scn_name!r} is not a file name: its reports are named {safe_name(scn_name)!r}")
        scn_name = safe_name(scn_name)
    home_spec = spec.home
    if spec.mission_file is not None and spec.wpl_home_row and not home_given:
        row0 = _wpl_home(_rel(base, spec.mission_file), file)
        if row0 is not None:
            home_spec = HomeSpec(lat_deg=row0[0], lon_deg=row0[1], alt_msl_m=row0[2])
            notes.append(f"home from row 0 of {spec.mission_file}: {row0[0]:.7f}, {row0[1]:.7f}, "
                         f"{row0[2]:g} m MSL")
    try:
        home = Home(home_spec.lat_deg, home_spec.lon_deg, home_spec.alt_msl_m)
    except ValueError as exc:
        raise ConfigError(f"{file}: home: {exc}") from None

    af_name = spec.airframe
    try:
        airframe = load_airframe(af_name if af_name in preset_names() else _rel(base, af_name))
    except ConfigError as exc:
        raise _err(file, "airframe", str(exc)) from None
    if airframe.thrust_to_weight <= 1.0:
        # A scenario on such an airframe can only time out on the ground; refuse it as the bad input it is.
        raise _err(file, "airframe", f"'{af_name}': thrust-to-weight ratio {airframe.thrust_to_weight:.3f} "
                                     "<= 1: its rotors cannot lift its weight")
    level = spec.model or airframe.model
    battery = _battery_spec(raw_battery, airframe, file)

    if raw_sensors is None:
        sensors = load_sensor_config(None)
    elif isinstance(raw_sensors, str):
        sensors = load_sensor_config(_rel(base, raw_sensors))
    elif isinstance(raw_sensors, Mapping):
        sensors = config.build(SensorConfig, raw_sensors, file=file, prefix="sensors")
    else:
        raise _err(file, "sensors", f"expected a file name or a table, got {raw_sensors!r}")

    if not isinstance(raw_params, Mapping):
        raise _err(file, "params", f"expected a table of PX4 parameter names, got {raw_params!r}")
    store = ParameterStore(default_params(airframe, level))
    overrides = []
    for name, value in raw_params.items():
        try:
            overrides.append((name, store.set(name, value, check_order=False)))
        except ParamError as exc:
            raise _err(file, f"params.{name}", str(exc)) from None
    try:
        store.check_order()  # the table as a whole, in whatever order the file lists it
    except ParamError as exc:
        raise _err(file, "params", str(exc)) from None

    mission = _load_mission(spec, file, base, home)
    geofence, rally = _load_fence(spec, file, base)
    _check_mission_heights(mission, home, file, "mission_file" if spec.mission_file else "mission.items")
    _check_actions(spec, store, mission, file)
    notes += _capped_speeds(spec, mission, store)
    _check_fault_triggers(spec, triggers, mission, file)
    for k, trig in enumerate(gust_triggers):
        if trig is not None:
            _check_item_trigger(trig.on, trig.item, mission, file, f"wind.gusts[{k}]")

    checks = _load_asserts(raw_asserts, spec, mission, file)
    return Scenario(
        path=p,
        name=scn_name,
        spec=spec,
        checks=checks,
        airframe=airframe,
        level=level,
        sensors=sensors,
        params=store.values,
        param_overrides=tuple(overrides),
        home=home,
        mission=tuple(mission),
        speed=speed,
        fault_triggers=triggers,
        battery=battery,
        event_gusts=event_gusts,
        seeds=seeds,
        dispersions=dispersions,
        notes=tuple(notes),
        geofence=geofence,
        rally=rally,
    )


def _load_fence(spec: ScenarioSpec, file: str, base: Path) -> tuple[Any, tuple[Any, ...]]:
    """fence_file's geoFence and rallyPoints, else a .plan mission_file's (None, (): none given)."""
    import json

    from mavsitl.link.geofence import plan_geofence

    if spec.fence_file is not None:
        key, name = "fence_file", spec.fence_file
    elif spec.mission_file is not None and Path(spec.mission_file).suffix.lower() == ".plan":
        key, name = "mission_file", spec.mission_file
    else:
        return None, ()
    path = _rel(base, name)
    try:
        doc = json.loads(config.read_text(path))
    except ConfigError as exc:
        raise _err(file, key, str(exc)) from None
    except json.JSONDecodeError as exc:
        raise _err(file, key, f"{path}: not a QGroundControl .plan (JSON): {exc}") from None
    try:
        fence, rally = plan_geofence(doc)
    except ValueError as exc:
        raise _err(file, key, f"{path}: {exc}") from None
    if fence.empty and not rally and key == "mission_file":
        return None, ()
    return fence, rally


def _wpl_home(path: Path, file: str) -> tuple[float, float, float] | None:
    """Row 0 of a QGC WPL file, as (lat, lon, alt MSL), when it is a position (None: not a WPL file)."""
    try:
        lines = [ln.split() for ln in config.read_text(path).splitlines() if ln.strip()]
    except ConfigError:
        return None  # the mission loader says what is wrong with the file
    if not lines or lines[0][:3] != ["QGC", "WPL", "110"] or len(lines) < 2 or len(lines[1]) != 12:
        return None
    try:
        lat, lon, alt = (float(v) for v in lines[1][8:11])
    except ValueError:
        return None
    if not (-90 < lat < 90 and -180 <= lon <= 180 and math.isfinite(alt)) or (lat == 0 and lon == 0):
        raise _err(file, "mission_file", f"{path}: row 0 is the home position (wpl_home_row = true) but "
                   f"holds no position ({lat}, {lon}); set wpl_home_row = false if it is an item")
    return lat, lon, alt


def _check_mission_heights(mission: list, home: Any, file: str, where: str) -> None:
    """A position item below home flies into the ground: refuse it now, naming it."""
    from pymavlink.dialects.v20 import common as mav

    for it in mission:
        if (it.has_position and it.command != mav.MAV_CMD_NAV_LAND
                and it.altitude_relative(home.alt_msl_m) < 0.0):
            raise _err(file, f"{where}[{it.seq}]", f"altitude {it.altitude_relative(home.alt_msl_m):g} m is "
                       "below home (altitudes are above home; the vehicle would fly into the ground)")


def _capped_speeds(spec: ScenarioSpec, mission: list, store: Any) -> list[str]:
    """A horizontal speed above MPC_XY_VEL_MAX is flown at MPC_XY_VEL_MAX, as PX4 does: say so."""
    from pymavlink.dialects.v20 import common as mav

    vmax = float(store.get("MPC_XY_VEL_MAX"))
    out = []
    for it in mission:
        if (it.command == mav.MAV_CMD_DO_CHANGE_SPEED and int(it.param1) in (0, 1)
                and it.param2 > vmax):
            out.append(f"mission item {it.seq}: change_speed {it.param2:g} m/s is above MPC_XY_VEL_MAX = "
                       f"{vmax:g} m/s; flown at {vmax:g} m/s")
    for i, a in enumerate(spec.actions):
        if a.do == "change_speed" and a.speed_m_s is not None and a.speed_m_s > vmax:
            out.append(f"actions[{i}]: change_speed {a.speed_m_s:g} m/s is above MPC_XY_VEL_MAX = "
                       f"{vmax:g} m/s; flown at {vmax:g} m/s")
    return out


def _scenario_speed(value: float | str, file: str) -> float | None:
    if isinstance(value, str):
        if value.strip().lower() == "max":
            return None
    elif config.SPEED_MIN <= value <= config.SPEED_MAX:
        return float(value)
    raise _err(file, "speed", f"expected a positive number or 'max' (a factor from {config.SPEED_MIN:g} to "
                              f"{config.SPEED_MAX:g}), got {value!r}")


def _load_mission(spec: ScenarioSpec, file: str, base: Path, home: Any) -> list:
    from mavsitl.mission import MissionError, load_mission_file, validate_mission

    if spec.mission_file is not None and spec.mission is not None:
        raise _err(file, "mission", "give either mission_file or [[mission.items]], not both")
    if spec.mission_file is not None:
        path = _rel(base, spec.mission_file)
        try:
            config.read_text(path)  # a directory, a binary file: one line here, not the loader's OSError
            return load_mission_file(path, first_is_home=spec.wpl_home_row)
        except ConfigError as exc:
            raise _err(file, "mission_file", str(exc)) from None
        except MissionError as exc:
            raise _err(file, "mission_file", exc.problem if exc.index is None else str(exc)) from None
        except (ValueError, TypeError, KeyError, AttributeError, IndexError) as exc:
            # A .plan whose fields have the wrong types: the loader trusts them.
            raise _err(file, "mission_file", f"{path}: not a mission file mavsitl can read "
                                             f"({type(exc).__name__}: {exc})") from None
    if spec.mission is None:
        return []
    items = [_item(i, it, file, home) for i, it in enumerate(spec.mission.items)]
    try:
        return validate_mission(items)
    except MissionError as exc:
        where = f"mission.items[{exc.index}]" if exc.index is not None else "mission.items"
        raise _err(file, where, exc.problem) from None


def _item(i: int, it: ItemSpec, file: str, home: Any):
    from pymavlink.dialects.v20 import common as mav

    from mavsitl.geodesy import LocalFrame
    from mavsitl.mission import MissionItem

    where = f"mission.items[{i}]"
    local = (it.north_m, it.east_m)
    geo = (it.lat_deg, it.lon_deg)
    for pair, names in ((local, ("north_m", "east_m")), (geo, ("lat_deg", "lon_deg"))):
        if (pair[0] is None) != (pair[1] is None):
            given, other = (names[0], names[1]) if pair[0] is not None else (names[1], names[0])
            raise _err(file, f"{where}.{other}", f"missing (given {given}: a position needs both)")
    if all(v is not None for v in local) and all(v is not None for v in geo):
        raise _err(file, f"{where}.lat_deg", "give north_m/east_m or lat_deg/lon_deg, not both")
    has_pos = all(v is not None for v in local) or all(v is not None for v in geo)
    lat = lon = 0.0
    if all(v is not None for v in local):
        lat, lon, _ = LocalFrame(home).to_geodetic(it.north_m, it.east_m, 0.0)
    elif has_pos:
        lat, lon = it.lat_deg, it.lon_deg

    allowed = {
        "takeoff": {"alt_m", "north_m", "east_m", "lat_deg", "lon_deg"},
        "waypoint": {"alt_m", "north_m", "east_m", "lat_deg", "lon_deg", "hold_s", "acceptance_m", "yaw_deg"},
        "loiter_time": {"alt_m", "north_m", "east_m", "lat_deg", "lon_deg", "hold_s"},
        "loiter_unlim": {"alt_m", "north_m", "east_m", "lat_deg", "lon_deg"},
        "land": {"north_m", "east_m", "lat_deg", "lon_deg"},
        "rtl": set(),
        "change_speed": {"speed_m_s"},
        "jump": {"target", "repeat"},
    }[it.command]
    for f in dataclasses.fields(ItemSpec):
        if f.name != "command" and getattr(it, f.name) is not None and f.name not in allowed:
            raise _err(file, f"{where}.{f.name}", f"not used by a '{it.command}' item "
                       f"(it takes: {', '.join(sorted(allowed)) or 'nothing'})")
    required = {
        "waypoint": ("alt_m", "position"),
        "loiter_time": ("alt_m", "position", "hold_s"),
        "loiter_unlim": ("alt_m", "position"),
        "takeoff": ("alt_m",),
        "change_speed": ("speed_m_s",),
        "jump": ("target", "repeat"),
    }.get(it.command, ())
    for r in required:
        if r == "position" and not has_pos:
            raise _err(file, f"{where}.north_m", f"missing: a '{it.command}' item needs north_m/east_m "
                       "or lat_deg/lon_deg")
        if r != "position" and getattr(it, r) is None:
            raise _err(file, f"{where}.{r}", f"missing: a '{it.command}' item needs it")

    if it.command == "takeoff" and not it.alt_m > 0:
        raise _err(file, f"{where}.alt_m", f"a takeoff altitude must be above home (> 0 m), got {it.alt_m}")
    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    nan = math.nan
    e7 = (int(round(lat * 1e7)), int(round(lon * 1e7)))
    if it.command == "takeoff":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, nan, *e7, it.alt_m)
    if it.command == "waypoint":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_WAYPOINT, it.hold_s or 0.0, it.acceptance_m or 0.0, 0.0,
                           nan if it.yaw_deg is None else it.yaw_deg, *e7, it.alt_m)
    if it.command == "loiter_time":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_LOITER_TIME, it.hold_s, 0.0, 0.0, nan, *e7, it.alt_m)
    if it.command == "loiter_unlim":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_LOITER_UNLIM, 0.0, 0.0, 0.0, nan, *e7, it.alt_m)
    if it.command == "land":
        return MissionItem(i, rel, mav.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, nan, *e7, 0.0)
    if it.command == "rtl":
        return MissionItem.return_to_launch(i)
    if it.command == "change_speed":
        return MissionItem.change_speed(i, it.speed_m_s)
    return MissionItem.jump(i, it.target, it.repeat)


def _spec_fields(spec: Any) -> dict:
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}


def _battery_spec(raw: Any, airframe: Any, file: str) -> Any:
    """The ``[battery]`` table: BatterySpec fields over the airframe's own pack (its file's, else the
    cells for its voltage and the defaults)."""
    from mavsitl.physics.battery import BatterySpec, spec_for_airframe

    if not isinstance(raw, Mapping):
        raise _err(file, "battery", f"expected a table of battery fields, got {raw!r}")
    default = spec_for_airframe(airframe)
    return config.build(BatterySpec, {**_spec_fields(default), **raw}, file=file, prefix="battery")


def _fault_triggers(table: dict, file: str) -> tuple[FaultTrigger | None, ...]:
    """Take ``on`` / ``item`` / ``delay_s`` out of each ``[[faults]]`` table (the rest is a FaultSpec)."""
    return _take_triggers(table, "faults", file, "faults")


def _gust_triggers(table: dict, file: str) -> tuple[FaultTrigger | None, ...]:
    """The same for the ``[wind]`` table's gusts: a gust at a time, or on an event (start_s then 0)."""
    wind = table.get("wind")
    if not isinstance(wind, Mapping):
        return ()
    wind = dict(wind)
    triggers = _take_triggers(wind, "gusts", file, "wind.gusts", start_default=True)
    table["wind"] = wind
    return triggers


def _take_triggers(table: dict, key: str, file: str, where: str, *,
                   start_default: bool = False) -> tuple[FaultTrigger | None, ...]:
    raw = table.get(key)
    if not isinstance(raw, list):
        return ()
    out: list[FaultTrigger | None] = []
    cleaned = []
    for k, t in enumerate(raw):
        if not isinstance(t, Mapping):
            return ()  # config.build names what is wrong with it
        t = dict(t)
        trig = {name: t.pop(name) for name in _TRIGGER_KEYS if name in t}
        if trig:
            if "start_s" in t:
                raise _err(file, f"{where}[{k}].start_s", "give either start_s (a time) or on (an event: "
                           + ", ".join(_EVENTS) + "), not both")
            if start_default:
                t["start_s"] = 0.0  # replaced by the event's time + delay_s when it comes
            out.append(config.build(FaultTrigger, trig, file=file, prefix=f"{where}[{k}]"))
        else:
            out.append(None)
        cleaned.append(t)
    table[key] = cleaned
    return tuple(out)


def _check_fault_triggers(spec: ScenarioSpec, triggers: Sequence[FaultTrigger | None], mission: list,
                          file: str) -> None:
    for k, trig in enumerate(triggers):
        if trig is None:
            continue
        _check_item_trigger(trig.on, trig.item, mission, file, f"faults[{k}]")


def _check_item_trigger(on: str | None, item: int | None, mission: list, file: str, where: str) -> None:
    """``item`` goes with ``on = "item_reached"`` and names an item the mission reaches."""
    if on == "item_reached":
        if item is None:
            raise _err(file, f"{where}.item", "missing: on = 'item_reached' needs the item's seq")
        if item not in expected_items(mission):
            raise _err(file, f"{where}.item", f"the mission has no reachable item {item} "
                       f"(items: {expected_items(mission)})")
    elif item is not None:
        raise _err(file, f"{where}.item", "only with on = 'item_reached'")


def _check_actions(spec: ScenarioSpec, store: Any, mission: list, file: str) -> None:
    from mavsitl.autopilot.modes import FlightMode
    from mavsitl.autopilot.params import ParamError

    needs = {"takeoff": set(), "set_mode": {"mode"}, "change_speed": {"speed_m_s"},
             "set_param": {"param", "value"}}
    optional = {"takeoff": {"alt_m"}}
    payload = ("alt_m", "mode", "speed_m_s", "param", "value")
    for i, a in enumerate(spec.actions):
        where = f"actions[{i}]"
        if (a.at_s is None) == (a.on is None):
            raise _err(file, f"{where}.at_s", "give exactly one of at_s (a time) or on (an event: "
                       + ", ".join(_EVENTS) + ")")
        if a.at_s is not None and a.at_s >= spec.duration_s:
            raise _err(file, f"{where}.at_s", f"{a.at_s} s is not before duration_s = {spec.duration_s} s")
        if a.at_s is not None and a.delay_s:
            raise _err(file, f"{where}.delay_s", "only with on (at_s is already a time)")
        _check_item_trigger(a.on, a.item, mission, file, where)
        if a.do == "start_mission" and not mission:
            raise _err(file, f"{where}.do", "start_mission, but the scenario has no mission")
        wanted = needs.get(a.do, set())
        for name in payload:
            v = getattr(a, name)
            if name in wanted and v is None:
                raise _err(file, f"{where}.{name}", f"missing: '{a.do}' needs it")
            if v is not None and name not in wanted and name not in optional.get(a.do, set()):
                raise _err(file, f"{where}.{name}", f"not used by '{a.do}'")
        if a.do == "set_mode":
            try:
                FlightMode.from_name(a.mode)
            except ValueError as exc:
                raise _err(file, f"{where}.mode", str(exc)) from None
        if a.do == "set_param":
            try:
                store.get(a.param)
                probe = type(store)(store.values)  # check the value without changing the scenario's
                probe.set(a.param, a.value)
            except ParamError as exc:
                raise _err(file, f"{where}.param", str(exc)) from None


def _load_asserts(raw: Any, spec: ScenarioSpec, mission: list, file: str) -> tuple[AssertSpec, ...]:
    if not isinstance(raw, list) or not all(isinstance(t, Mapping) for t in raw):
        raise _err(file, "assert", "expected [[assert]] tables")
    out = []
    seen: dict[str, int] = {}
    for i, t in enumerate(raw):
        where = f"assert[{i}]"
        a: AssertSpec = config.build(AssertSpec, t, file=file, prefix=where)
        kind = CHECKS.get(a.check)
        if kind is None:
            raise _err(file, f"{where}.check", f"unknown check {a.check!r} (expected one of: "
                       + ", ".join(CHECKS) + ")")
        if kind.needs_limit and a.limit is None:
            raise _err(file, f"{where}.limit", f"missing: '{a.check}' needs a limit in {kind.unit}")
        if not kind.needs_limit and a.limit is not None:
            raise _err(file, f"{where}.limit", f"'{a.check}' takes no limit")
        if not kind.windowed and (a.from_s is not None or a.to_s is not None):
            raise _err(file, f"{where}.from_s", f"'{a.check}' is not evaluated over a time window")
        if a.from_s is not None and a.to_s is not None and a.to_s < a.from_s:
            raise _err(file, f"{where}.to_s", f"{a.to_s} s is before from_s = {a.from_s} s")
        if a.text is not None:
            if a.check not in ("failsafe_within_s", "no_failsafe"):
                raise _err(file, f"{where}.text", f"'{a.check}' takes no text (only the failsafe checks)")
            try:
                re.compile(a.text)
            except re.error as exc:
                raise _err(file, f"{where}.text", f"not a regular expression: {exc}") from None
        if a.check == "all_items_reached" and not mission:
            raise _err(file, f"{where}.check", "all_items_reached, but the scenario has no mission")
        name = a.name or a.check
        if name in seen or name == "run":
            why = (f"test name {name!r} is already used by assert[{seen[name]}]" if name in seen
                   else "'run' is the name of the run's own testcase")
            raise _err(file, f"{where}.name", why)
        seen[name] = i
        out.append(a)
    return tuple(out)


