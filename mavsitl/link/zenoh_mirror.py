"""The Zenoh mirror: every vehicle's truth, sensor samples, actuator commands, status and clock on Zenoh.

Wire contract
    The high-rate keys ``mavsitl/<vehicle>/{state, actuators, sensor/imu, sensor/mag, sensor/baro,
    sensor/gps}`` carry *rows* (encoding ``application/octet-stream;mavsitl-rows-1``): a 16-byte header,
    then one row of little-endian float64 numbers per sample, every sample since the previous message
    of the key, oldest first, ``t_us`` (simulated time, µs) in column 0. ``mavsitl/<vehicle>/{status,
    clock}`` carry one JSON object per sample, ``t_us`` first; the queryable ``mavsitl/<vehicle>/info``
    answers the airframe, its parameters and the run's configuration. Fields, columns, units, types and
    default rates: :mod:`mavsitl.link.zenoh_schema` (rendered in docs/zenoh.md). ``<vehicle>`` defaults
    to the instance number. The sensor samples are exactly the ones the autopilot received.

Rates
    Rate limits run on *simulated* time, on a fixed grid: at 50 Hz the state is sampled at the first
    step with ``t_us >= k·20000``, so a run faster or slower than real time keeps its per-sim-second
    rate. Rate 0 takes every sample (the sensors' default: they sample at their own rates).

What it costs the loop
    The mirror runs as a simulator timer (:func:`attach_simulator`) on the grid of its rates (20 ms of
    simulated time by default) or from the HIL server's per-block :meth:`ZenohMirror.on_step`. At a due
    step it copies raw numbers only: the arrays behind the vehicle's truth properties (one ``tobytes()``
    each, :class:`_TruthReader`), the commands, and the status and clock dicts when due; the sensor
    samples stay in the simulator's kept readings. In bursts, at most every ``burst_interval_s`` of wall
    time or every MAX_RECORDS due steps, each rows key becomes one message built with numpy from all its
    rows at once, and status and clock one JSON message per sample. Per message Zenoh costs the loop
    far more than the encoding (its I/O thread and every subscriber wake up), so a run at full speed
    puts a few dozen messages per simulated second instead of one per sample; at real time a message
    holds the few samples of the last ``burst_interval_s``. No thread, no process, no shared memory:
    the same on every platform.

Session defaults (``ZenohOptions``)
    A peer that listens on ``tcp/127.0.0.1:<7447 + instance>`` only, with multicast scouting, gossip
    and Zenoh's shared-memory transport off: nothing leaves the machine, nothing is discovered unless
    the user says so, nothing is left in /dev/shm. Runs that span machines point ``--zenoh-connect`` at
    a Zenoh router or pass a full Zenoh configuration with ``--zenoh-config`` (TLS, access control).

Never blocking
    Publishers use ``CongestionControl.DROP`` and the transmit queue's ``wait_before_drop`` is 0: a
    congested or stopped subscriber makes Zenoh drop samples instead of stalling ``put``. A Zenoh failure
    at start (a busy port, a bad endpoint or configuration) is an error of ``mavsitl run`` naming the
    option; with ``--zenoh-optional`` it prints one warning and the simulation goes on without a mirror
    (``ZenohMirror.open`` returns None).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import operator
import socket
import statistics
import subprocess
import sys
import threading
import time
import types
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from mavsitl.config import ConfigError
from mavsitl.link import zenoh_schema as S

BASE_PORT = 7447
# Due steps captured before a release even inside burst_interval_s: 50 is 1 s of simulated time on the
# default 20 ms grid, so a rows message stays far below Zenoh's 64 KB batch (a quad's state row is 304
# bytes, an IMU row 56) and a release fits the transmit queue, which drops rather than waits.
MAX_RECORDS = 50
RECONNECT_FIRST_S = 0.1  # first retry of an endpoint that is not up yet, doubling up to
RECONNECT_MAX_S = 1.0    # this (zenoh.open here, Zenoh's own connect retry in session_config)
RECONNECT_RETRY_JSON5 = (f"{{period_init_ms: {int(RECONNECT_FIRST_S * 1000)}, "
                         f"period_max_ms: {int(RECONNECT_MAX_S * 1000)}, period_increase_factor: 2}}")
SENSOR_KINDS = ("imu", "mag", "baro", "gps")  # SensorReadings' fields
_GRID_KEYS = ("state", "actuators", "status", "clock")  # the keys sampled on the timer's grid
NEVER_US = 2**62


def default_rates_hz() -> Mapping[str, float]:
    return types.MappingProxyType({k.name: k.rate_hz for k in S.KEYS if not k.queryable})


def default_listen(instance: int) -> tuple[str, ...]:
    return (f"tcp/127.0.0.1:{BASE_PORT + instance}",)


def _check_endpoint(ep: str, what: str) -> None:
    proto, sep, addr = ep.partition("/")
    if not sep or not proto or not addr:
        raise ValueError(f"{what} {ep!r}: expected a Zenoh endpoint PROTOCOL/ADDRESS, "
                         "e.g. tcp/127.0.0.1:7447")


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ZenohOptions:
    """How the mirror joins Zenoh. ``listen``/``vehicle`` None mean: derived from ``instance``."""

    enabled: bool = True
    instance: int = 0
    vehicle: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    rates_hz: Mapping[str, float] = dataclasses.field(default_factory=default_rates_hz)
    # Wall-clock seconds between two releases of captured samples to Zenoh: at real time a message
    # holds the samples of this long (state 2-3 rows); a run at full speed releases every MAX_RECORDS
    # due steps instead. Each release costs the loop the wake-ups of Zenoh's I/O and of every
    # subscriber whatever it holds, so releases every few ms would cost a run at full speed points of
    # its speed.
    burst_interval_s: float = 0.05

    def __post_init__(self) -> None:
        if self.instance < 0:
            raise ValueError(f"instance: expected >= 0, got {self.instance}")
        S.check_vehicle_name(self.vehicle_name)
        for ep in self.listen or ():
            _check_endpoint(ep, "--zenoh-listen")
        for ep in self.connect:
            _check_endpoint(ep, "--zenoh-connect")
        known = set(S.rate_names())
        rates = dict(default_rates_hz())
        for name, hz in self.rates_hz.items():
            if name not in known:
                raise ValueError(f"zenoh rate (--zenoh-rate): unknown key {name!r} "
                                 f"(expected one of {', '.join(sorted(known))})")
            if not (isinstance(hz, int | float) and math.isfinite(hz) and hz >= 0):
                raise ValueError(f"zenoh rate (--zenoh-rate) {name}={hz!r}: "
                                 "expected a rate >= 0 Hz (0 = every sample)")
            rates[name] = float(hz)
        object.__setattr__(self, "rates_hz", types.MappingProxyType(rates))
        if not (isinstance(self.burst_interval_s, int | float) and 0 <= self.burst_interval_s <= 1):
            raise ValueError(f"burst_interval_s: expected 0..1 s, got {self.burst_interval_s!r}")

    @property
    def vehicle_name(self) -> str:
        return self.vehicle if self.vehicle is not None else str(self.instance)

    @property
    def listen_endpoints(self) -> tuple[str, ...] | None:
        """The endpoints to listen on; None: the config file's own."""
        if self.listen is not None:
            return self.listen
        return None if self.config_file else default_listen(self.instance)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The mirror's options of ``mavsitl run`` (``--instance`` is the run's own option)."""
    g = parser.add_argument_group("Zenoh mirror")
    g.add_argument("--no-zenoh", action="store_true", help="do not mirror the vehicle on Zenoh")
    g.add_argument("--vehicle", default=None, metavar="NAME",
                   help="vehicle name in the keys mavsitl/NAME/... (default: the instance number)")
    add_session_arguments(g)
    g.add_argument("--zenoh-optional", action="store_true",
                   help="if the mirror cannot start (a busy port, a bad --zenoh-listen or --zenoh-config), "
                        "warn and run without it (default: an error, exit code 2)")
    g.add_argument("--zenoh-rate", action="append", default=[], metavar="KEY=HZ",
                   help="publication rate on simulated time, 0 = every sample; "
                        f"KEY in {', '.join(S.rate_names())} "
                        "(repeatable; defaults: state 50, actuators 50, status 10, clock 1, sensors 0)")


def add_session_arguments(g: Any) -> None:
    g.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="connect to a Zenoh router or peer, e.g. tcp/10.0.0.5:7447 (repeatable)")
    g.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="listen on ENDPOINT instead of tcp/127.0.0.1:<7447+instance> (repeatable)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a full Zenoh JSON5 configuration (TLS, access control); "
                        "--zenoh-listen/--zenoh-connect override its endpoints")


def _parse_rates(items: Sequence[str]) -> dict[str, float]:
    rates: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            rates[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--zenoh-rate {item!r}: expected KEY=HZ, e.g. state=100") from None
    return rates


def options_from_args(args: argparse.Namespace, instance: int | None = None) -> ZenohOptions:
    """ZenohOptions from parsed arguments; bad values raise ConfigError naming the option."""
    inst = instance if instance is not None else getattr(args, "instance", 0) or 0
    config_file = getattr(args, "zenoh_config", None)
    if config_file is not None:
        from mavsitl.config import file_problem

        problem = file_problem(config_file)
        if problem is not None:
            raise ConfigError(f"--zenoh-config {config_file}: {problem}" if config_file
                              else f"--zenoh-config: {problem}")
    try:
        return ZenohOptions(
            enabled=not getattr(args, "no_zenoh", False),
            instance=inst,
            vehicle=getattr(args, "vehicle", None),
            listen=tuple(args.zenoh_listen) or None,
            connect=tuple(args.zenoh_connect),
            config_file=config_file,
            rates_hz=_parse_rates(getattr(args, "zenoh_rate", [])),
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def session_config(zenoh: Any, *, listen: tuple[str, ...] | None, connect: Sequence[str],
                   config_file: str | None, mode: str = "peer") -> Any:
    """A zenoh.Config: the file's (if any), endpoints overridden, multicast/gossip off unless it says,
    Zenoh's shared-memory transport off."""
    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if not config_file:
        cfg.insert_json5("mode", json.dumps(mode))
    for path in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        if not config_file or cfg.get_json(path) == "null":
            cfg.insert_json5(path, "false")
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect or not config_file:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if not config_file or cfg.get_json("connect/retry") == "null":
        # Zenoh retries a connect endpoint that is not up yet (a simulator started after its viewer, or
        # restarted under it) every 1 s doubling to 4 s: a run of a few seconds ends unseen. Retry every
        # 0.1 s doubling to 1 s, so a restarted peer is found within a second.
        cfg.insert_json5("connect/retry", RECONNECT_RETRY_JSON5)
    # Zenoh (1.0 to at least 1.10) enables its shared-memory transport by default: every session then
    # creates /dev/shm/<id>.zenoh and never removes it, also not on a clean close. The mirror's messages
    # are small and go over loopback TCP as fast; a configuration file cannot turn it back on, since a
    # file that does not mention it reads the same as one that enables it.
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    # DROP publishers otherwise wait up to 1 ms for queue space before dropping; the loop never waits.
    cfg.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", "0")
    # Room for a release (a few rows messages, ≲ 64 KB) while the previous batch is still being
    # written (Zenoh's default is 2 batches); allocated lazily, so an idle link costs nothing.
    cfg.insert_json5("transport/link/tx/queue/size/data", "4")
    return cfg


def unreachable(exc: BaseException) -> bool:
    """Whether zenoh.open failed only because no endpoint answered yet (a client's connect)."""
    return "Unable to connect" in str(exc)


def open_session(zenoh: Any, cfg: Any, *, wait_s: float | None, endpoints: Sequence[str] = (),
                 on_wait: Callable[[str], None] | None = None) -> Any:
    """``zenoh.open(cfg)``, retried while its connect endpoints are not up yet, for at most ``wait_s``
    seconds (None: until one is). A Zenoh client refuses to open without a peer; a viewer started before
    its simulator must wait for it instead. ``on_wait`` gets one line when the first attempt fails;
    any other error, or the last refusal at the deadline, raises."""
    deadline = None if wait_s is None else time.monotonic() + wait_s
    delay_s = RECONNECT_FIRST_S
    said = False
    while True:
        try:
            return zenoh.open(cfg)
        except Exception as exc:
            if not unreachable(exc) or (deadline is not None and time.monotonic() >= deadline):
                raise
            if on_wait is not None and not said:
                on_wait(f"waiting for {', '.join(endpoints) or 'a Zenoh peer'} ...")
                said = True
        pause = delay_s if deadline is None else min(delay_s, max(deadline - time.monotonic(), 0.0))
        time.sleep(pause)
        delay_s = min(delay_s * 2, RECONNECT_MAX_S)


def _json_encoder() -> Callable[[Any], bytes]:
    """The low-rate keys' JSON: orjson when installed (≈4× cheaper), else the standard library; both
    write the shortest repr that round-trips a float64."""
    try:
        import orjson
    except ModuleNotFoundError:
        enc = json.JSONEncoder(separators=(",", ":"), default=_to_builtin, check_circular=False)
        return lambda obj: enc.encode(obj).encode()
    dumps, opt = orjson.dumps, orjson.OPT_SERIALIZE_NUMPY
    return lambda obj: dumps(obj, default=_to_builtin, option=opt)


def _to_builtin(obj: Any) -> Any:
    tolist = getattr(obj, "tolist", None)  # numpy arrays and scalars (also non-contiguous views)
    if tolist is not None:
        return tolist()
    raise TypeError(f"cannot serialize {type(obj).__name__} for the Zenoh mirror")


def _warn(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# The Vehicle properties of the state that are views of the model's arrays (the rest are called).
_TRUTH_VIEWS = ("p_ned_m", "v_ned_m_s", "a_ned_m_s2", "q_nb_wxyz", "w_frd_rad_s", "omega_rad_s", "current_A")
_TRUTH_SCALARS = operator.attrgetter("power_W", "on_ground", "crashed")


def _plain(a: Any) -> bool:
    import numpy as np

    return isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1 and a.flags.c_contiguous


class _TruthReader:
    """A vehicle's truth copied on the loop with one ``tobytes()`` per array behind its properties.

    Calling the truth properties and copying each view costs ~10 µs per state on the loop (numpy's
    per-call overhead on cold caches); copying the arrays they view (a Vehicle's ``x`` and ``aux``)
    costs ~1 µs, and the release cuts the fields out of all rows at once. Which attribute and offset
    each property views is read from the property's own view when the reader is built, so the mirror
    follows the model without the model knowing of it; a property that is not such a view is called
    and copied at every capture instead, and an attribute that was replaced makes :meth:`capture`
    return None (the caller builds a new reader).
    """

    def __init__(self, vehicle: Any) -> None:
        import numpy as np

        self.vehicle = vehicle
        self.n = n = int(vehicle.n)
        owners = {id(val): k for k, val in vars(vehicle).items() if _plain(val)}
        self.attrs: list[str] = []   # vehicle attributes copied whole, in capture order
        self.arrays: list[Any] = []  # what they held when the reader was built
        self.calls: list[str] = []   # properties called and copied at every capture
        self.where: dict[str, int] = {}  # field → its first float in a captured blob
        views: list[tuple[str, int, int]] = []
        for name in _TRUTH_VIEWS:
            a = getattr(vehicle, name)
            attr = owners.get(id(a.base)) if isinstance(a, np.ndarray) and a.base is not None else None
            offset = a.ctypes.data - a.base.ctypes.data if attr is not None and _plain(a) else -1
            if offset < 0 or offset % 8:
                self.calls.append(name)
                continue
            if attr not in self.attrs:
                self.attrs.append(attr)
                self.arrays.append(a.base)
            views.append((name, self.attrs.index(attr), offset // 8))
        # MavFull's voltages are its input clamped to [0, v_max] (Vehicle.voltage_V, np.clip: ~4 µs);
        # the release applies the same clamp to the copied input (checked against the property here
        # and in the tests). Other levels have none: null.
        self.vmax: float | None = None
        self.has_voltage = getattr(vehicle, "voltage_V", None) is not None
        inp = getattr(vehicle, "inp", None)
        if self.has_voltage:
            vmax = float(vehicle.airframe.motor.max_voltage_V)
            if _plain(inp) and id(inp) in owners and np.array_equal(
                    np.clip(inp[:n], 0.0, vmax), vehicle.voltage_V):
                self.vmax = vmax
                self.attrs.append(owners[id(inp)])
                self.arrays.append(inp)
                views.append(("voltage_V", len(self.attrs) - 1, 0))
            else:
                self.calls.append("voltage_V")
        starts = [0]
        for a in self.arrays:
            starts.append(starts[-1] + a.size)
        for name, block, first in views:
            self.where[name] = starts[block] + first
        at = starts[-1]
        for name in self.calls:
            self.where[name] = at
            at += n if name in ("omega_rad_s", "current_A", "voltage_V") else len(getattr(vehicle, name))
        self.width = at  # floats per captured blob
        get = operator.attrgetter(*self.attrs) if self.attrs else (lambda v: ())
        self._get = get if len(self.attrs) != 1 else (lambda v: (get(v),))

    def capture(self) -> tuple[bytes, tuple] | None:
        """The truth now: the copied arrays as one blob, and power, on-ground and crashed; None if an
        array the reader copies was replaced."""
        v = self.vehicle
        got = self._get(v)
        if not all(map(operator.is_, got, self.arrays)):
            return None
        blob = b"".join(map(_tobytes, got))
        if self.calls:
            import numpy as np

            blob += b"".join(np.asarray(getattr(v, name), dtype=np.float64).tobytes() for name in self.calls)
        return blob, _TRUTH_SCALARS(v)


def _tobytes(a: Any) -> bytes:
    return a.tobytes()


class _Geodetic:
    """WGS-84 latitude, longitude, altitude of many NED points at once: the formulas of
    :class:`mavsitl.geodesy.LocalFrame` on numpy columns (per row they cost ~3 µs, for a whole
    release's rows ~30 µs)."""

    def __init__(self, home: Any) -> None:
        from mavsitl import geodesy as G

        self.g = G
        self.origin = G.geodetic_to_ecef(home.lat_deg, home.lon_deg, home.alt_msl_m)
        lat, lon = math.radians(home.lat_deg), math.radians(home.lon_deg)
        sp, cp, sl, cl = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        self.r = ((-sp * cl, -sp * sl, cp), (-sl, cl, 0.0), (-cp * cl, -cp * sl, -sp))  # N, E, D in ECEF

    def __call__(self, n: Any, e: Any, d: Any) -> tuple[Any, Any, Any]:
        import numpy as np

        g, (r00, r01, r02), (r10, r11, _), (r20, r21, r22) = self.g, *self.r
        x = self.origin[0] + r00 * n + r10 * e + r20 * d
        y = self.origin[1] + r01 * n + r11 * e + r21 * d
        z = self.origin[2] + r02 * n + r22 * d
        a, b, e2, ep2, f = g.WGS84_A_M, g.WGS84_B_M, g.WGS84_E2, g.WGS84_EP2, g.WGS84_F
        p = np.hypot(x, y)
        beta = np.arctan2(z, (1.0 - f) * p)
        for _ in range(6):  # Bowring's iteration, as geodesy.ecef_to_geodetic: converged after 2 or 3
            sb, cb = np.sin(beta), np.cos(beta)
            lat = np.arctan2(z + ep2 * b * sb * sb * sb, p - e2 * a * cb * cb * cb)
            beta_new = np.arctan2((1.0 - f) * np.sin(lat), np.cos(lat))
            done = bool(np.all(np.abs(beta_new - beta) < 1e-15))
            beta = beta_new
            if done:
                break
        sl, cl = np.sin(lat), np.cos(lat)
        nn = a / np.sqrt(1.0 - e2 * sl * sl)
        return np.degrees(lat), np.degrees(np.arctan2(y, x)), p * cl + (z + e2 * nn * sl) * sl - nn


def make_info(airframe: Any, run: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The caller's part of the info answer: airframe name, every airframe parameter, the run config."""
    from mavsitl import config

    return {
        "airframe": airframe.name,
        "airframe_params": config.to_dict(airframe),
        "run": dict(run or {}),
    }


def full_info(options: ZenohOptions, info: Mapping[str, Any]) -> dict[str, Any]:
    """The info answer without its ``t_us`` (the caller's part plus keys, rates, encodings, version)."""
    from mavsitl import __version__

    vehicle = options.vehicle_name
    published = [k for k in S.KEYS if not k.queryable]
    return {
        "vehicle": vehicle,
        "airframe": info["airframe"],
        "airframe_params": info["airframe_params"],
        "run": info["run"],
        "keys": {S.key_expr(vehicle, k.suffix): options.rates_hz[k.name] for k in published},
        "encoding": {S.key_expr(vehicle, k.suffix): k.encoding for k in S.KEYS},
        "mavsitl_version": __version__,
    }


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 now (the kernel's pick for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ZenohMirror:
    """One vehicle's publications on one Zenoh session. Build it with :meth:`open`."""

    def __init__(self, *, session: Any, zenoh: Any, options: ZenohOptions, info: Mapping[str, Any],
                 home: Any, log: Callable[[str], None]) -> None:
        import numpy as np

        self._np = np
        self.options = options
        self.vehicle = options.vehicle_name
        self._session = session
        self._log = log
        self._json = _json_encoder()
        self._geodetic = _Geodetic(home) if home is not None else None
        self._warned: set[str] = set()
        self._closed = False
        self.published = 0
        self.dropped = 0
        self.last_t_us = 0
        self._pubs: dict[str, Any] = {}
        for k in S.KEYS:
            if not k.queryable:
                self._pubs[k.name] = session.declare_publisher(
                    S.key_expr(self.vehicle, k.suffix), encoding=zenoh.Encoding(k.encoding),
                    congestion_control=zenoh.CongestionControl.DROP)
        # Rates on the simulated-time grid: each grid key's period and next due time (µs; period 0:
        # every call), and the sensors' per-sample limits.
        period = {k: round(1e6 / hz) if hz > 0 else 0 for k, hz in options.rates_hz.items()}
        self._period_us = period
        self._next_us = dict.fromkeys(period, -1)
        grid = [period[k] for k in _GRID_KEYS]
        self._grid_us = 0 if 0 in grid else math.gcd(*grid)  # the timer's grid: every due step lies on it
        self._next_due_us = -1
        # Captured since the last release (raw copies, turned into messages there).
        self._truth: _TruthReader | None = None
        self._states: list[tuple] = []     # (t_us, blob, (power_W, on_ground, crashed))
        self._commands: list[tuple] = []   # (t_us, commands as float64 bytes)
        self._statuses: list[tuple] = []   # (t_us, dict)
        self._clocks: list[tuple] = []     # (t_us, dict)
        self._pending: dict[str, list] = {k: [] for k in SENSOR_KINDS}  # sensor samples, in order
        self._kept: list | None = None     # an attached simulator's kept readings (drained at releases)
        self._last_samples: list[Any] = [None] * len(SENSOR_KINDS)  # newest sample of each, handed over
        self._sample_columns: dict[tuple[str, type], list] = {}
        self._records = 0
        self._burst_s = options.burst_interval_s
        self._released_at = -math.inf
        self._info_key = S.key_expr(self.vehicle, "info")
        self._info = full_info(options, info)
        self._info_encoding = zenoh.Encoding(S.JSON_ENCODING)
        self._queryable = session.declare_queryable(self._info_key, self._answer_info)

    # Construction ----------------------------------------------------------------------------------

    @classmethod
    def open(cls, options: ZenohOptions, info: Mapping[str, Any], *, log: Callable[[str], None] = _warn,
             home: Any = None, required: bool = False) -> ZenohMirror | None:
        """Open the session and declare everything. If Zenoh fails: with ``required``, a ConfigError
        naming the option at fault (``mavsitl run`` without ``--zenoh-optional``); otherwise one
        warning line and None, and the caller runs without a mirror.

        ``info`` holds at least ``airframe``, ``airframe_params`` and ``run`` (see :func:`make_info`).
        ``home`` (a :class:`mavsitl.geodesy.Home`) gives the state's geodetic position; without it those
        fields are null.
        """
        if not options.enabled:
            return None
        missing = {"airframe", "airframe_params", "run"} - set(info)
        if missing:
            raise ValueError(f"Zenoh info: missing {', '.join(sorted(missing))} (build it with make_info())")
        where = ", ".join(options.listen_endpoints or ("the config file's endpoints",))

        def failed(what: str, exc: BaseException) -> None:
            if required:
                raise ConfigError(f"Zenoh mirror: {what}: {_zenoh_reason(exc)} (--zenoh-optional runs "
                                  "without the mirror, --no-zenoh turns it off)") from None
            log(f"warning: Zenoh mirror off ({what}: {_zenoh_reason(exc)}); pass --zenoh-listen ENDPOINT, "
                "--zenoh-connect ENDPOINT or --no-zenoh")

        try:
            import zenoh

            cfg = session_config(zenoh, listen=options.listen_endpoints, connect=options.connect,
                                 config_file=options.config_file)
        except Exception as exc:  # noqa: BLE001 — a configuration Zenoh refuses is the user's to fix
            failed(f"--zenoh-config {options.config_file}: not a Zenoh configuration Zenoh accepts"
                   if options.config_file else "cannot build the Zenoh configuration", exc)
            return None
        try:
            session = zenoh.open(cfg)
        except Exception as exc:  # noqa: BLE001 — a busy port, an endpoint Zenoh cannot parse or reach
            failed(f"could not open a session listening on {where} ({_blame(options)})", exc)
            return None
        try:
            return cls(session=session, zenoh=zenoh, options=options, info=info, home=home, log=log)
        except Exception as exc:  # noqa: BLE001
            close_session(session, 2.0)
            failed(f"declaring mavsitl/{options.vehicle_name}/... failed", exc)
            return None

    def describe(self) -> str:
        """One line for a run's start-up block."""
        where = ", ".join(self.options.listen_endpoints or ("the config file's endpoints",))
        return f"mavsitl/{self.vehicle}/... on {where} (mavsitl echo --list to see it)"

    def _answer_info(self, query: Any) -> None:
        # Runs on a Zenoh thread; the answer carries the latest simulated time the loop handed in.
        payload = self._json({"t_us": self.last_t_us, **self._info})
        try:
            query.reply(self._info_key, payload, encoding=self._info_encoding)
        except Exception as exc:  # noqa: BLE001
            self._warn_once("info", f"warning: Zenoh info reply failed: {first_line(exc)}")

    # Capture (on the loop) -------------------------------------------------------------------------

    def _take(self, name: str, t_us: int) -> bool:
        """Whether a sample of ``name`` at ``t_us`` is due on its grid (and consume the slot)."""
        if t_us < self._next_us[name]:
            return False
        p = self._period_us[name]
        self._next_us[name] = (t_us // p + 1) * p if p else t_us + 1
        return True

    def publish_sensor(self, kind: str, sample: Any) -> bool:
        """Queue a sensor sample as the autopilot received it (an object with ``t_us`` and the schema's
        fields, e.g. the sensor suite's frozen dataclasses) for the next ``kind`` message; False when its
        rate limit skips it. The object is kept until the release, so it must not change afterwards."""
        if not self._take(kind, sample.t_us):
            return False
        self._pending[kind].append(sample)
        return True

    def on_step(self, t_us: int, vehicle: Any, u_channels: Any = None,
                status: Callable[[], Mapping[str, Any]] | None = None,
                clock: Callable[[], Mapping[str, Any]] | None = None) -> None:
        """The loop's call per step: state, commands, status and clock, each when due; a step where
        nothing is due costs one comparison. ``status``/``clock`` return the payload dicts and are
        called only when due. Hand in the step's sensor samples (:meth:`publish_sensor`) first."""
        if t_us >= self._next_due_us:
            self.capture(t_us, vehicle, u_channels, status, clock)

    def capture(self, t_us: int, vehicle: Any, u_channels: Any = None,
                status: Callable[[], Mapping[str, Any]] | None = None,
                clock: Callable[[], Mapping[str, Any]] | None = None) -> int:
        """Copy what is due at ``t_us`` (raw numbers; status and clock read their live objects now);
        the next due time on the grid. Releases when a burst is due."""
        if self._closed:
            if self._kept:
                self._kept.clear()  # a mirror closed before its detach keeps no readings
            self._next_due_us = NEVER_US
            return t_us + (self._grid_us or 1)
        self.last_t_us = t_us
        if self._take("state", t_us):
            reader = self._truth
            captured = reader.capture() if reader is not None and reader.vehicle is vehicle else None
            if captured is None:
                if self._states:
                    self._release()  # the rows so far were copied with the old layout
                reader = self._truth = _TruthReader(vehicle)
                captured = reader.capture()
            self._states.append((t_us, *captured))
        if u_channels is not None and self._take("actuators", t_us):
            self._commands.append((t_us, self._np.asarray(u_channels, dtype=self._np.float64).tobytes()))
        if status is not None and self._take("status", t_us):
            self._statuses.append((t_us, status()))
        if clock is not None and self._take("clock", t_us):
            self._clocks.append((t_us, clock()))
        g = self._grid_us
        self._next_due_us = nxt = (t_us // g + 1) * g if g else t_us + 1
        self._records += 1
        if self._records >= MAX_RECORDS or time.perf_counter() - self._released_at >= self._burst_s:
            self._release()
        return nxt

    def simulator_timer(self, vehicle: Any, u_channels: Any, kept: list,
                        status: Callable[[], Mapping[str, Any]] | None = None,
                        clock: Callable[[], Mapping[str, Any]] | None = None) -> Callable[[Any], int]:
        """attach_simulator's timer: :meth:`capture` at ``vehicle.t_us``; ``kept`` holds the readings of
        the ticks since the last release (``Simulator.keep_readings``), drained at each release."""
        self._kept = kept
        capture = self.capture

        def due(_sim: Any) -> int:
            return capture(vehicle.t_us, vehicle, u_channels, status, clock)

        return due

    # Release: the messages, in bursts ----------------------------------------------------------------

    def flush(self) -> int:
        """Hand everything captured (and the kept readings' samples) to Zenoh now; how many messages."""
        return self._release()

    def _release(self) -> int:
        self._records = 0
        self._released_at = time.perf_counter()
        kept = self._kept
        if kept:
            rates = self.options.rates_hz
            for kind, samples in zip(SENSOR_KINDS, new_samples(kept, self._last_samples), strict=True):
                if rates[kind] > 0:
                    samples = [x for x in samples if self._take(kind, x.t_us)]
                self._pending[kind].extend(samples)
            kept.clear()
        n = 0
        if self._states:
            states, self._states = self._states, []
            n += self._put("state", self._encode(self._state_rows, states, "state"))
        for kind, samples in self._pending.items():
            if samples:
                self._pending[kind] = []
                n += self._put(kind, self._encode(self._sample_rows, (kind, samples), kind))
        if self._commands:
            commands, self._commands = self._commands, []
            n += self._put("actuators", self._encode(self._command_rows, commands, "actuators"))
        statuses, self._statuses = self._statuses, []
        for t_us, st in statuses:
            if "status" not in self._warned:
                self._check_fields("status", ("t_us", *st))
            n += self._put("status", self._encode(self._json, {"t_us": t_us, **st}, "status"))
        clocks, self._clocks = self._clocks, []
        for t_us, ck in clocks:
            # The counters as of this message (the messages before it in this release are counted).
            counters = {"zenoh_published": self.published, "zenoh_dropped": self.dropped}
            if "clock" not in self._warned:
                self._check_fields("clock", ("t_us", *ck, *counters))
            n += self._put("clock", self._encode(self._json, {"t_us": t_us, **ck, **counters}, "clock"))
        return n

    def _encode(self, fn: Callable[[Any], bytes], arg: Any, name: str) -> bytes | None:
        try:
            return fn(arg)
        except Exception as exc:  # noqa: BLE001 — a sample the mirror cannot encode must not stop the loop
            self.dropped += 1
            self._warn_once(f"encode:{name}", f"warning: Zenoh mirror: cannot encode a {name} message "
                                              f"({first_line(exc)}); dropped")
            return None

    def _put(self, name: str, payload: bytes | None) -> int:
        if payload is None:
            return 0
        try:
            self._pubs[name].put(payload)
        except Exception:  # noqa: BLE001 — a closed session or transport error must not stop the loop
            self.dropped += 1
            return 0
        self.published += 1
        return 1

    def _state_rows(self, states: list[tuple]) -> bytes:
        """The state rows of the captured truth: fields cut from the copied arrays, Euler angles, the
        geodetic position and the voltages' clamp computed on whole columns."""
        np, reader = self._np, self._truth
        t_us, blobs, scalars = zip(*states, strict=True)
        raw = np.frombuffer(b"".join(blobs), dtype=np.float64).reshape(len(states), reader.width)
        n = reader.n
        spec = S.key_spec("state")
        out = np.empty((len(states), S.row_width(spec, n)))
        col = {f.name: (a, w) for f, a, w in S.row_columns(spec, n)}
        out[:, 0] = t_us
        for name, at in reader.where.items():
            a, w = col[name]
            out[:, a:a + w] = raw[:, at:at + w]
        a, w = col["voltage_V"]
        if reader.vmax is not None:
            np.clip(out[:, a:a + w], 0.0, reader.vmax, out=out[:, a:a + w])
        elif not reader.has_voltage:
            out[:, a:a + w] = np.nan
        qw, qx, qy, qz = (out[:, col["q_nb_wxyz"][0] + i] for i in range(4))
        a = col["rpy_rad"][0]
        # The ZYX formulas of mavsitl.frames.euler_from_quat, on columns.
        out[:, a] = np.arctan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
        out[:, a + 1] = np.arcsin(np.clip(2.0 * (qw * qy - qz * qx), -1.0, 1.0))
        out[:, a + 2] = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        a = col["lat_deg"][0]  # lat, lon, alt are neighbours
        if self._geodetic is None:
            out[:, a:a + 3] = np.nan
        else:
            p = col["p_ned_m"][0]
            out[:, a], out[:, a + 1], out[:, a + 2] = self._geodetic(out[:, p], out[:, p + 1], out[:, p + 2])
        a = col["power_W"][0]  # power, on_ground, crashed are neighbours
        out[:, a:a + 3] = scalars
        return S.encode_rows(out, n)

    def _command_rows(self, commands: list[tuple]) -> bytes:
        np = self._np
        t_us, blobs = zip(*commands, strict=True)
        u = np.frombuffer(b"".join(blobs), dtype=np.float64).reshape(len(commands), -1)
        return S.encode_rows(np.column_stack((np.array(t_us, dtype=np.float64), u)), u.shape[1])

    def _sample_rows(self, arg: tuple[str, list]) -> bytes:
        """One sensor's rows: each documented field of every sample, one column (or three) at a time."""
        np = self._np
        kind, samples = arg
        columns = self._columns(kind, samples[0])
        out = np.empty((len(samples), columns[-1][1] + columns[-1][2]))
        for get, a, w in columns:
            values = list(map(get, samples))
            # One C-level pass per field: numpy's conversion of a list of small arrays costs 3× more.
            if w == 1:
                out[:, a] = values
            else:
                out[:, a:a + w] = np.concatenate(values).reshape(-1, w)
        return S.encode_rows(out, 0)

    def _columns(self, kind: str, sample: Any) -> list[tuple[Callable[[Any], Any], int, int]]:
        """(getter, first column, width) per documented field of ``kind``; a sample class's fields are
        checked against the schema the first time it is seen."""
        cols = self._sample_columns.get((kind, type(sample)))
        if cols is None:
            if dataclasses.is_dataclass(sample):
                self._check_fields(kind, [f.name for f in dataclasses.fields(sample)])
            cols = self._sample_columns[kind, type(sample)] = [
                (operator.attrgetter(f.name), a, w) for f, a, w in S.row_columns(S.key_spec(kind), 0)]
        return cols

    def _check_fields(self, name: str, got: Sequence[str]) -> None:
        want = [f.name for f in S.key_spec(name).fields]
        if list(got) != want and set(got) != set(want):
            missing = sorted(set(want) - set(got))
            extra = sorted(set(got) - set(want))
            self._warn_once(name, f"warning: Zenoh mirror: {name} sample fields differ from the documented "
                                  f"schema (missing {missing}, undocumented {extra})")

    def _warn_once(self, what: str, msg: str) -> None:
        if what not in self._warned:
            self._warned.add(what)
            self._log(msg)

    # Housekeeping ----------------------------------------------------------------------------------

    def wait_for_subscribers(self, timeout_s: float, name: str = "state") -> bool:
        """Block (outside the loop) until a subscriber matches ``name``'s key, or the timeout."""
        deadline = time.monotonic() + timeout_s
        pub = self._pubs[name]
        while time.monotonic() < deadline:
            if pub.matching_status.matching:
                return True
            time.sleep(0.01)
        return False

    def close(self, timeout_s: float = 2.0) -> None:
        """Flush everything captured and close the session, giving up after ``timeout_s``."""
        if self._closed:
            return
        self.flush()
        self._closed = True
        close_session(self._session, timeout_s)

    def __enter__(self) -> ZenohMirror:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def new_samples(readings: Sequence[Any], last: list) -> list[list]:
    """Per sensor (SENSOR_KINDS order), the samples of ``readings`` (SensorReadings of consecutive
    ticks) that differ from the previous one, in order; ``last`` holds the newest sample of each sensor
    seen so far and is updated. A slower IMU's sample repeated across ticks is the same object."""
    out = []
    for k, kind in enumerate(SENSOR_KINDS):
        prev, got = last[k], []
        for x in map(operator.attrgetter(kind), readings):  # one pass per sensor: C-level reads
            if x is not prev and x is not None:
                prev = x
                got.append(x)
        last[k] = prev
        out.append(got)
    return out


def attach_simulator(mirror: ZenohMirror, sim: Any, *, battery: Any = None,
                     links: Callable[[], Mapping[str, Any]] | None = None,
                     status: Callable[[], dict] | None = None) -> Callable[[], None]:
    """Feed ``mirror`` from ``sim``; returns the function that detaches it.

    ``sim`` provides ``vehicle``, ``u`` (the commands, updated in place every tick), ``add_timer``,
    ``keep_readings`` and ``release_readings`` (a :class:`mavsitl.engine.simulator.Simulator` does).
    The mirror runs as a simulator timer, only at the steps where something is due on its simulated-time
    grid (50 Hz by default): the simulator keeps every tick's readings and each release hands over the
    sensor samples the autopilot got since the last one (each once, also when a slower IMU repeats its
    previous one). ``status()`` returns the status fields (armed, mode, mission_item and the battery
    fields); by default they come from ``sim.autopilot`` and ``battery`` (a
    :class:`mavsitl.physics.battery.Battery`). ``links()`` returns the clock's per-link counters.

    Call the returned function before closing the mirror: it removes the timer and hands the samples
    of the ticks since the last release to Zenoh (the mirror's own ``flush`` and ``close`` take them
    too).
    """
    vehicle = sim.vehicle
    u = sim.u
    if status is None:
        ap = sim.autopilot

        def status() -> dict:
            # The autopilot's own fields, not its Status snapshot (~20 µs: estimate, pre-arm checks, ...).
            return {
                "armed": bool(ap.armed),
                "mode": str(ap.mode.px4_name),
                "mission_item": int(ap.mission_current) if len(ap.mission) else None,
                "battery_voltage_V": None if battery is None else float(battery.voltage_V),
                "battery_current_A": None if battery is None else float(battery.current_A),
                "battery_remaining_pct": None if battery is None else float(battery.remaining) * 100.0,
            }

    wall0 = time.monotonic()
    clock_prev = [wall0, vehicle.t_us]

    def clock() -> dict:
        now, t_us = time.monotonic(), vehicle.t_us
        wall_prev, t_prev = clock_prev
        clock_prev[:] = [now, t_us]
        rtf = (t_us - t_prev) * 1e-6 / (now - wall_prev) if now > wall_prev else 0.0
        return {"wall_time_s": now - wall0, "real_time_factor": rtf, "steps": t_us // vehicle.dt_us,
                "links": dict(links()) if links is not None else {}}

    kept = sim.keep_readings()
    remove = sim.add_timer(mirror.simulator_timer(vehicle, u, kept, status, clock))

    def detach() -> None:
        remove()
        mirror.flush()  # with the samples of the ticks since the last release
        if mirror._kept is kept:
            mirror._kept = None
        sim.release_readings()

    return detach


def _blame(options: ZenohOptions) -> str:
    """The option that chose the endpoints a session failed to open on."""
    if options.listen is not None:
        return "--zenoh-listen"
    if options.config_file:
        return f"--zenoh-config {options.config_file}"
    return f"the default port {BASE_PORT} + --instance {options.instance}; --zenoh-listen picks another"


def _zenoh_reason(exc: BaseException) -> str:
    """Zenoh's error in one line, without the Rust source location it appends ('... at /root/.cargo/
    .../lib.rs:62.'), which tells a user nothing."""
    import re

    text = re.sub(r"\s+at \S+?\.rs:\d+\.?", "", str(exc).strip())
    lines = text.splitlines()
    where = re.match(r"\s*-->\s*(\d+):(\d+)", lines[0]) if lines else None
    if where:
        # A JSON5 syntax error: a caret drawing over several lines; its position and its last line say it.
        said = next((ln.split("=", 1)[1].strip() for ln in reversed(lines) if ln.strip().startswith("=")), "")
        return f"{type(exc).__name__}: line {where[1]}, column {where[2]}: {said or 'syntax error'}"
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def close_session(session: Any, timeout_s: float) -> None:
    t = threading.Thread(target=session.close, name="zenoh-close", daemon=True)
    t.start()
    t.join(timeout_s)


# Benchmark -----------------------------------------------------------------------------------------

def _iris_loop() -> Callable[[ZenohMirror | None, int], None]:
    import numpy as np

    from mavsitl.physics.airframe import load_airframe
    from mavsitl.physics.model import Vehicle

    af = load_airframe("iris")
    v = Vehicle(af, level="full")
    u = np.full(4, af.hover_command() * 1.02)
    v.set_motor_commands(u)
    t0 = time.perf_counter()

    def run(mirror: ZenohMirror | None, steps: int) -> None:
        step = v.step
        if mirror is None:
            for _ in range(steps):
                step(1)
            return
        on_step = mirror.on_step

        def status() -> dict:
            return {"armed": True, "mode": "OFFBOARD", "mission_item": None, "battery_voltage_V": 12.4,
                    "battery_current_A": 10.0, "battery_remaining_pct": 90.0}

        def clock() -> dict:
            return {"wall_time_s": time.perf_counter() - t0, "real_time_factor": 1.0, "steps": v.t_us // 1000,
                    "links": {}}

        for _ in range(steps):
            step(1)
            on_step(v.t_us, v, u, status, clock)
    return run


def bench_zenoh(quick: bool = False, *, run_loop: Callable[[ZenohMirror | None, int], None] | None = None,
                steps: int | None = None, repeats: int | None = None, subscriber: bool = True,
                options: ZenohOptions | None = None) -> dict:
    """zenoh_overhead_pct: a loop's throughput with the mirror on at default rates vs off.

    ``run_loop(mirror_or_None, steps)`` runs ``steps`` 1 ms loop steps calling the mirror as the
    simulator does (default: an iris at 1 kHz publishing state, actuators, status and clock, no
    sensors). Off and on runs alternate, short (0.1–0.2 s), and the figure compares the fastest of
    each: this kind of shared VM stalls the process for 20–100 ms about once a second, which a short
    run mostly misses and a long one never does. Each on-run ends with everything captured handed to
    Zenoh (timed: the encoding and the puts are the loop's own work), then an untimed 20 ms pause, so
    the Zenoh I/O and the subscriber's work for one run's last release do not fall into the next run.
    With ``subscriber`` a `mavsitl echo --json` process decodes every key, so Zenoh really transmits.
    """
    steps = steps or (4_000 if quick else 10_000)
    repeats = repeats or (9 if quick else 31)
    loop = run_loop or _iris_loop()
    port = free_loopback_port()
    opts = options or ZenohOptions(vehicle="bench", listen=(f"tcp/127.0.0.1:{port}",))
    info = {"airframe": "bench", "airframe_params": {}, "run": {"bench": True}}
    messages: list[str] = []
    mirror = ZenohMirror.open(opts, info, log=messages.append)
    if mirror is None:
        return {"zenoh_overhead_pct": None, "zenoh_skipped": "; ".join(messages)}
    sub = None
    try:
        if subscriber and opts.listen:
            sub = subprocess.Popen(
                [sys.executable, "-m", "mavsitl.link.zenoh_echo", "--json", "--zenoh-connect", opts.listen[0],
                 f"mavsitl/{opts.vehicle_name}/**"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            mirror.wait_for_subscribers(10.0)
        loop(None, steps // 10)
        loop(mirror, steps // 10)  # warm-up: compile caches, first-publish checks
        mirror.flush()
        off, on = [], []
        published0, dropped0 = mirror.published, mirror.dropped
        for i in range(repeats):
            # Alternate which runs first, so a pair's second run's warmer caches favour neither.
            for with_mirror in ((False, True) if i % 2 == 0 else (True, False)):
                t0 = time.perf_counter()
                loop(mirror if with_mirror else None, steps)
                if with_mirror:
                    mirror.flush()
                (on if with_mirror else off).append(time.perf_counter() - t0)
                time.sleep(0.02)
        per_run = (mirror.published - published0) / repeats
        dropped = mirror.dropped - dropped0
        t_off, t_on = min(off), min(on)
    finally:
        mirror.close()
        if sub is not None:
            sub.kill()
            sub.wait(5)
    return {
        "zenoh_overhead_pct": round((1.0 - t_off / t_on) * 100.0, 2),
        "zenoh_loop_step_us_off": round(t_off / steps * 1e6, 3),
        "zenoh_loop_step_us_on": round(t_on / steps * 1e6, 3),
        "zenoh_publishes_per_sim_s": round(per_run / (steps * 1e-3), 1),
        # What the mirror costs per simulated second, to set against any loop's own cost per second.
        "zenoh_cost_us_per_sim_s": round((t_on - t_off) / (steps * 1e-3) * 1e6, 1),
        "zenoh_off_runs_median_ms": round(statistics.median(off) * 1e3, 2),
        "zenoh_on_runs_median_ms": round(statistics.median(on) * 1e3, 2),
        "zenoh_dropped": dropped,
        "zenoh_subscriber": sub is not None,
    }
