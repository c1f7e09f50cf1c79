"""The Zenoh mirror: every vehicle's truth, sensor samples, actuator commands, status and clock on Zenoh.

Wire contract
    Keys ``mavsitl/<vehicle>/{state, actuators, status, clock}`` carry one JSON object per sample
    (encoding ``application/json``), ``t_us`` (simulated time, integer µs) first. The sensor keys
    ``mavsitl/<vehicle>/sensor/{imu, mag, baro, gps}`` carry *batches*: ``{"t_us": <newest sample>,
    "samples": [<sample>, ...]}``, every sample the autopilot received since the previous batch, oldest
    first, each with its own ``t_us``. The queryable ``mavsitl/<vehicle>/info`` answers the airframe,
    its parameters and the run's configuration. Fields, units, types and default rates:
    :mod:`mavsitl.link.zenoh_schema` (rendered in docs/zenoh.md). ``<vehicle>`` defaults to the
    instance number.

Rates
    Rate limits run on *simulated* time, on a fixed grid: at 50 Hz the state is published at the first
    step with ``t_us >= k·20000``, so a run faster or slower than real time keeps its per-sim-second
    rate. Rate 0 takes every sample handed in (the sensors' default: they sample at their own rates).
    Sensor batches go out on the same kind of grid (``batch_hz``, default 10 Hz), in the same burst as
    the state: per message Zenoh costs its I/O threads and every subscriber far more than the encoding
    costs the loop (bench_zenoh), so 40 sensor batches replace ~410 sensor messages per simulated
    second (at 50 Hz batches the mirror cost the loop 2–4 points more), and no sample is lost or altered.

Session defaults (``ZenohOptions``)
    A peer that listens on ``tcp/127.0.0.1:<7447 + instance>`` only, with multicast scouting and gossip
    off: nothing leaves the machine and nothing is discovered unless the user says so. Runs that span
    machines point ``--zenoh-connect`` at a Zenoh router (``tcp/<router>:7447``) or pass a full Zenoh
    configuration with ``--zenoh-config`` (TLS, access control); scaling is a configuration change.

Never blocking
    Publishers use ``CongestionControl.DROP`` and the transmit queue's ``wait_before_drop`` is set to 0:
    a congested or stopped subscriber makes Zenoh drop samples instead of stalling ``put``. When nothing is
    due, a per-step call costs one sim-time comparison; a sensor sample costs one list append (samples
    are immutable, so the loop hands over the object and encoding waits for the batch). Messages are
    captured on the loop (copies of the truth) and encoded and put in bursts, at most every
    ``burst_interval_s`` of wall time or MAX_BURST messages. A Zenoh failure at start prints one warning
    and the simulation goes on without a mirror (``ZenohMirror.open`` returns None). Serialization uses
    orjson when it is installed (≈4× cheaper than the standard library for arrays of floats); both write
    the shortest repr that round-trips a float64 exactly.

Two modes (``ZenohOptions.process``)
    ``process=False`` (the library default; ``--zenoh-in-process``) runs everything on the loop's
    thread (this module's :class:`ZenohMirror`). ``process=True`` (x86-64 only; what ``mavsitl run``
    uses there unless told otherwise, see :func:`options_from_args`) returns a
    :class:`mavsitl.link.zenoh_process.ProcessMirror`: the loop copies raw numbers into shared-memory
    rings and a child process owns the session, encodes the same JSON and puts it; it costs the loop
    about a third less (docs/zenoh.md), at the price of a process and ~9 MB of shared memory, and its
    lock-free rings rely on x86-64 store ordering. Both take the same calls and publish the same bytes.
"""

from __future__ import annotations

import argparse
import collections
import platform
import dataclasses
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
# Captured messages that force a release even inside burst_interval_s: a burst must fit Zenoh's
# transmit queue (DROP, no wait) or its tail is dropped; 64 messages ≈ 12 grid points ≈ 30 KB.
MAX_BURST = 64
RECONNECT_FIRST_S = 0.1  # first retry of an endpoint that is not up yet, doubling up to
RECONNECT_MAX_S = 1.0    # this (zenoh.open here, Zenoh's own connect retry in session_config)
RECONNECT_RETRY_JSON5 = (f"{{period_init_ms: {int(RECONNECT_FIRST_S * 1000)}, "
                         f"period_max_ms: {int(RECONNECT_MAX_S * 1000)}, period_increase_factor: 2}}")
SENSOR_KINDS = ("imu", "mag", "baro", "gps")  # SensorReadings' fields, in last[] order
GeodeticFn = Callable[[Sequence[float]], tuple[float, float, float]]


def default_rates_hz() -> Mapping[str, float]:
    return types.MappingProxyType({k.name: k.rate_hz for k in S.KEYS if not k.queryable})


def process_mode_supported() -> bool:
    """Whether the publisher process can run here: its lock-free rings rely on x86-64 store ordering."""
    return platform.machine().lower() in ("x86_64", "amd64")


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
    encoding: str = "json"
    # Sensor batches per simulated second; 0: a batch at every step that has new samples (lowest latency).
    batch_hz: float = 10.0
    # Wall-clock seconds between two releases of captured messages to Zenoh. At real time or slower
    # every message goes out at its step; a loop that outruns real time publishes in bursts (each
    # wake-up of Zenoh's I/O and of every subscriber costs the loop ~30 µs, whatever the burst holds;
    # in the publisher process a release costs the loop ~40 µs plus ~3 µs per batch: 50 ms measured
    # ~1 point of zenoh_overhead_pct below 10 ms there, and the same in process).
    burst_interval_s: float = 0.05
    # Hand payloads to a background thread instead of calling Zenoh from the loop. Measured worse on a
    # busy loop: the thread needs the GIL back after every put, gets it once per switch interval (5 ms),
    # falls behind and drops; kept for loops that must never enter native code.
    publish_thread: bool = False
    queue_size: int = 4096
    # Encode and publish in a child process fed through shared-memory rings (mavsitl.link.zenoh_process):
    # the loop only copies raw numbers. False: everything on the loop's own thread. `mavsitl run` picks
    # True where process_mode_supported(); the library keeps False, so a caller opts in explicitly.
    process: bool = False
    # Process mode: how long the child may take to open its session and report; its poll period; the
    # rows of each key's ring (a stalled child loses the oldest rows, counted in zenoh_dropped).
    start_timeout_s: float = 30.0
    poll_interval_s: float = 0.004
    ring_rows: int = 4096

    def __post_init__(self) -> None:
        if self.process and not process_mode_supported():
            raise ValueError(
                f"--zenoh-process: the publisher process's lock-free rings need x86-64 store ordering; "
                f"this machine is {platform.machine()}: use the default in-process mirror"
            )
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
        if self.encoding != "json":
            raise ValueError(f"zenoh encoding {self.encoding!r}: only 'json' is supported")
        hz = self.batch_hz
        if not (isinstance(hz, int | float) and math.isfinite(hz) and hz >= 0):
            raise ValueError(f"zenoh sensor batch rate (--zenoh-batch-hz) {self.batch_hz!r}: "
                             "expected a rate >= 0 Hz (0 = a batch at every step)")
        if not (isinstance(self.burst_interval_s, int | float) and 0 <= self.burst_interval_s <= 1):
            raise ValueError(f"burst_interval_s: expected 0..1 s, got {self.burst_interval_s!r}")
        if self.queue_size < 1:
            raise ValueError(f"queue_size: expected >= 1, got {self.queue_size}")
        if not (isinstance(self.start_timeout_s, int | float) and self.start_timeout_s > 0):
            raise ValueError(f"start_timeout_s: expected > 0 s, got {self.start_timeout_s!r}")
        if not (isinstance(self.poll_interval_s, int | float) and 0 < self.poll_interval_s <= 1):
            raise ValueError(f"poll_interval_s: expected 0..1 s, got {self.poll_interval_s!r}")
        if not (isinstance(self.ring_rows, int) and self.ring_rows >= 2):
            raise ValueError(f"ring_rows: expected an integer >= 2, got {self.ring_rows!r}")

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
    g.add_argument("--zenoh-rate", action="append", default=[], metavar="KEY=HZ",
                   help="publication rate on simulated time, 0 = every sample; "
                        f"KEY in {', '.join(S.rate_names())} "
                        "(repeatable; defaults: state 50, actuators 50, status 10, clock 1, sensors 0)")
    g.add_argument("--zenoh-batch-hz", type=float, default=None, metavar="HZ",
                   help="sensor batches per simulated second (default 10; 0 = a batch at every step)")
    g.add_argument("--zenoh-process", dest="zenoh_process", action="store_true", default=None,
                   help="encode and publish in a child process fed through shared memory (the default "
                        "on x86-64; costs the loop about a third less)")
    g.add_argument("--zenoh-in-process", dest="zenoh_process", action="store_false",
                   help="encode and publish on the loop's own thread (the default elsewhere)")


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
        import os

        if not os.path.isfile(config_file):
            raise ConfigError(f"--zenoh-config {config_file}: file not found")
    try:
        return ZenohOptions(
            enabled=not getattr(args, "no_zenoh", False),
            instance=inst,
            vehicle=getattr(args, "vehicle", None),
            listen=tuple(args.zenoh_listen) or None,
            connect=tuple(args.zenoh_connect),
            config_file=config_file,
            rates_hz=_parse_rates(getattr(args, "zenoh_rate", [])),
            process=(process_mode_supported() if getattr(args, "zenoh_process", None) is None
                     else bool(args.zenoh_process)),
            **({} if getattr(args, "zenoh_batch_hz", None) is None else {"batch_hz": args.zenoh_batch_hz}),
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def session_config(zenoh: Any, *, listen: tuple[str, ...] | None, connect: Sequence[str],
                   config_file: str | None, mode: str = "peer", tx_batches: int = 4,
                   wait_before_drop_us: int = 0) -> Any:
    """A zenoh.Config: the file's (if any), endpoints overridden, multicast/gossip off unless it says.

    ``tx_batches`` and ``wait_before_drop_us`` size the transmit queue of a DROP publisher: the loop's
    own session never waits; the publisher process, which is not the loop, can."""
    import json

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
    # DROP publishers otherwise wait up to 1 ms for queue space before dropping; the loop never waits.
    cfg.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                     str(int(wait_before_drop_us)))
    # Room for a burst (MAX_BURST messages, ≲ 64 KB) while the previous batch is still being written
    # (Zenoh's default is 2 batches); allocated lazily, so an idle link costs nothing.
    cfg.insert_json5("transport/link/tx/queue/size/data", str(int(tx_batches)))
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


def _encoder() -> Callable[[Any], bytes]:
    try:
        import orjson
    except ModuleNotFoundError:
        import json

        enc = json.JSONEncoder(separators=(",", ":"), default=_to_builtin, check_circular=False)
        return lambda obj: enc.encode(obj).encode()
    opt = orjson.OPT_SERIALIZE_NUMPY
    dumps = orjson.dumps
    return lambda obj: dumps(obj, default=_to_builtin, option=opt)


def _to_builtin(obj: Any) -> Any:
    tolist = getattr(obj, "tolist", None)  # numpy arrays and scalars (also non-contiguous views)
    if tolist is not None:
        return tolist()
    if dataclasses.is_dataclass(obj):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    raise TypeError(f"cannot serialize {type(obj).__name__} for the Zenoh mirror")


def _warn(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class _DirectSink:
    """Calls the publisher from the loop: with DROP congestion control a put never waits (~1 µs)."""

    def __init__(self) -> None:
        self.published = 0
        self.dropped = 0

    def put(self, pub: Any, payload: bytes) -> None:
        try:
            pub.put(payload)
        except Exception:  # noqa: BLE001 — a closed session or transport error must not stop the loop
            self.dropped += 1
            return
        self.published += 1

    def close(self, timeout_s: float) -> None:
        pass


class _ThreadSink:
    """A bounded queue drained by a thread; when full the oldest payload is dropped and counted."""

    def __init__(self, size: int, period_s: float = 0.002) -> None:
        self._q: collections.deque = collections.deque(maxlen=size)
        self._size = size
        self._period_s = period_s
        self._stop = threading.Event()
        self.published = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="zenoh-mirror", daemon=True)
        self._thread.start()

    def put(self, pub: Any, payload: bytes) -> None:
        if len(self._q) == self._size:
            self.dropped += 1
        self._q.append((pub, payload))

    def _drain(self) -> None:
        q = self._q
        while True:
            try:
                pub, payload = q.popleft()
            except IndexError:
                return
            try:
                pub.put(payload)
                self.published += 1
            except Exception:  # noqa: BLE001
                self.dropped += 1

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            self._drain()
        self._drain()

    def close(self, timeout_s: float) -> None:
        self._stop.set()
        self._thread.join(timeout_s)


# The Vehicle properties the state carries that are views into the model's flat state arrays.
_TRUTH_VIEWS = ("p_ned_m", "v_ned_m_s", "a_ned_m_s2", "q_nb_wxyz", "w_frd_rad_s", "omega_rad_s", "current_A")


class _TruthReader:
    """A vehicle's truth as Python lists with one ``tolist()`` per underlying array.

    Nine property calls and nine numpy views cost ~6 µs per state sample on the loop (numpy's per-call
    overhead with cold caches); one ``tolist()`` per flat array and list slices cost ~1 µs. The layout
    is read from the properties' own views (owner array, offset, the vehicle attribute holding the
    owner) when the reader is built, so it follows the model; a property that is not a plain view of a
    float64 array is called instead, and an owner array that was replaced makes :meth:`read` return
    None (the caller builds a new reader).
    """

    def __init__(self, vehicle: Any) -> None:
        import numpy as np

        self.vehicle = vehicle
        self.bases: list[Any] = []
        self.owners: list[str] = []  # per owner array, the vehicle attribute that holds it
        self.slices: list[tuple[str, int, int, int]] = []
        self.calls: list[str] = []
        for name in _TRUTH_VIEWS:
            a = getattr(vehicle, name)
            base = a.base if isinstance(a, np.ndarray) else None
            ok = (base is not None and isinstance(base, np.ndarray) and a.dtype == np.float64
                  and base.dtype == np.float64 and a.ndim == 1 and base.ndim == 1
                  and a.flags.c_contiguous and base.flags.c_contiguous)
            if ok:
                offset = a.ctypes.data - base.ctypes.data
                start, stop = offset // 8, offset // 8 + a.size
                ok = offset % 8 == 0 and 0 <= start and stop <= base.size and \
                    base.tolist()[start:stop] == a.tolist()
            if not ok:
                self.calls.append(name)
                continue
            for i, b in enumerate(self.bases):  # noqa: B007 — i is the index of the owner found
                if b is base:
                    break
            else:
                attr = next((k for k, val in vars(vehicle).items() if val is base), None)
                if attr is None:  # not held by the vehicle itself: cannot tell when it is replaced
                    self.calls.append(name)
                    continue
                i = len(self.bases)
                self.bases.append(base)
                self.owners.append(attr)
            self.slices.append((name, i, start, stop))
        # The vehicle's other arrays that are views of an owner (Vehicle's x, aux and inp of its one
        # state buffer): a model that replaces one of them no longer writes the owner.
        self.views = [(k, val) for k, val in vars(vehicle).items()
                      if isinstance(val, np.ndarray) and any(val.base is b for b in self.bases)]
        # MavFull's voltages are its input clamped to [0, v_max] (Vehicle.voltage_V, np.clip: ~4 µs);
        # the same clamp on floats, checked against the property here and in the tests.
        self.vmax: float | None = None
        n = getattr(vehicle, "n", 0)
        full = getattr(vehicle, "level", None) == "full"
        if full and isinstance(getattr(vehicle, "inp", None), np.ndarray):
            vmax = float(vehicle.airframe.motor.max_voltage_V)
            volt = getattr(vehicle, "voltage_V", None)
            clamp = [min(max(u, 0.0), vmax) for u in vehicle.inp.tolist()[:n]]
            if volt is not None and clamp == volt.tolist():
                self.vmax = vmax
        self.n = n
        self._build = truth_builder(self.slices, n, self.vmax)

    def read(self) -> dict[str, Any] | None:
        raw = self.raw()
        return None if raw is None else self.build(raw)

    def raw(self) -> tuple | None:
        """The truth now as copies of the owner arrays (one ``tolist()`` each) and the values of the
        other properties: cheap on the loop; :meth:`build` makes the fields from it later."""
        v = self.vehicle
        lists = []
        for attr, view in self.views:
            if getattr(v, attr) is not view:
                return None
        for base, attr in zip(self.bases, self.owners, strict=True):
            if getattr(v, attr) is not base:
                return None
            lists.append(base.tolist())
        called = {name: _copy(getattr(v, name)) for name in self.calls} if self.calls else None
        if self.vmax is not None:
            return lists, v.inp.tolist(), called, None
        volt = getattr(v, "voltage_V", None)
        if volt is None and getattr(v, "level", None) == "full":
            volt = v.inp[: v.n]  # MavFull's input is the armature voltage
        return lists, None, called, _copy(volt)

    def build(self, raw: tuple) -> dict[str, Any]:
        lists, inp, called, volt = raw
        out = self._build(lists, inp)
        if called:
            out.update(called)
        if self.vmax is None:
            out["voltage_V"] = volt
        return out


def truth_builder(slices: Sequence[tuple[str, int, int, int]], n: int,
                  vmax: float | None) -> Callable[[list, list | None], dict[str, Any]]:
    """``(owner lists, input list) -> {field: list}`` for a :class:`_TruthReader`'s layout (also used by
    the publisher process on its ring rows, so both modes build the same lists)."""
    # One generated dict display: a comprehension over the slices costs ~2 µs with cold caches.
    items = [f"{name!r}: L[{int(i)}][{int(a)}:{int(b)}]" for name, i, a, b in slices]
    if vmax is not None:
        vm = repr(float(vmax))
        items.append("'voltage_V': [" + ", ".join(
            f"(0.0 if u[{k}] < 0.0 else {vm} if u[{k}] > {vm} else u[{k}])" for k in range(int(n))) + "]")
    for name, *_ in slices:
        if not name.isidentifier():
            raise ValueError(f"truth field {name!r} is not an identifier")
    return eval(f"lambda L, u: {{{', '.join(items)}}}", {})  # noqa: S307 — identifiers and ints, checked


def state_fields(t_us: int, truth: Mapping[str, Any], lat: float | None, lon: float | None,
                 alt: float | None) -> dict[str, Any]:
    """The state payload (schema order) from captured truth lists; Euler angles computed here."""
    p = truth["p_ned_m"]
    q = truth["q_nb_wxyz"]
    w, x, y, z = q
    # Same ZYX formulas as mavsitl.frames.euler_from_quat, on floats (numpy scalars cost ~10× more).
    rpy = [
        math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
        math.asin(min(1.0, max(-1.0, 2.0 * (w * y - z * x)))),
        math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
    ]
    return {
        "t_us": t_us,
        "p_ned_m": p,
        "lat_deg": lat, "lon_deg": lon, "alt_msl_m": alt,
        "v_ned_m_s": truth["v_ned_m_s"],
        "a_ned_m_s2": truth["a_ned_m_s2"],
        "q_nb_wxyz": q,
        "rpy_rad": rpy,
        "w_frd_rad_s": truth["w_frd_rad_s"],
        "omega_rad_s": truth["omega_rad_s"],
        "voltage_V": truth["voltage_V"],
        "current_A": truth["current_A"],
        "power_W": truth["power_W"],
        "on_ground": truth["on_ground"],
        "crashed": truth["crashed"],
    }


def geodetic_of(home: Any) -> GeodeticFn:
    from mavsitl.geodesy import LocalFrame

    frame = LocalFrame(home)
    return lambda p: frame.to_geodetic(p[0], p[1], p[2])


def _copy(value: Any) -> Any:
    """A value that later steps cannot change (numpy arrays and views become lists)."""
    tolist = getattr(value, "tolist", None)
    return tolist() if tolist is not None else value


def make_info(airframe: Any, run: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The caller's part of the info answer: airframe name, every airframe parameter, the run config."""
    from mavsitl import config

    return {
        "airframe": airframe.name,
        "airframe_params": config.to_dict(airframe),
        "run": dict(run or {}),
    }


def full_info(options: ZenohOptions, info: Mapping[str, Any]) -> dict[str, Any]:
    """The info answer without its ``t_us`` (the caller's part plus keys, rates, encoding, version)."""
    from mavsitl import __version__

    vehicle = options.vehicle_name
    keys = {S.key_expr(vehicle, k.suffix): options.rates_hz[k.name] for k in S.KEYS if not k.queryable}
    return {
        "vehicle": vehicle,
        "airframe": info["airframe"],
        "airframe_params": info["airframe_params"],
        "run": info["run"],
        "keys": keys,
        "encoding": options.encoding,
        "mavsitl_version": __version__,
    }


def options_to_kwargs(options: ZenohOptions) -> dict[str, Any]:
    """Plain keyword arguments that rebuild ``options`` (it holds a mappingproxy, which cannot be pickled)."""
    out = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}
    out["rates_hz"] = dict(options.rates_hz)
    return out


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 now (the kernel's pick for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _RateGrid:
    """Rate limits on the simulated-time grid and the loop's one call per step (shared by both modes)."""

    options: ZenohOptions

    def _init_rates(self, options: ZenohOptions) -> None:
        self._period_us: dict[str, int] = {}
        self._next_us: dict[str, int] = {}
        for k in S.KEYS:
            if k.queryable:
                continue
            hz = options.rates_hz[k.name]
            self._period_us[k.name] = round(1e6 / hz) if hz > 0 else 0
            self._next_us[k.name] = -1
        self._state_period_us = self._period_us["state"]
        self._state_next_us = -1
        self._next_any_us = -1
        self._batch_period_us = round(1e6 / options.batch_hz) if options.batch_hz > 0 else 0
        self._batch_next_us = -1
        # The grid every rate's grid lies on (capture_tick's calls); 0: every step.
        periods = [self._period_us[k] for k in ("state", "actuators", "status", "clock")]
        periods.append(self._batch_period_us)
        self._grid_us = 0 if 0 in periods else math.gcd(*periods)
        # The newest sample of each sensor already handed to a batch (a slower IMU's repeats are skipped).
        self._last_samples: list[Any] = [None, None, None, None]
        self._kept: list | None = None  # the attached simulator's kept readings (simulator_timer)

    def _maybe_release(self) -> None:
        pass

    # Rate limiting ---------------------------------------------------------------------------------

    def due(self, name: str, t_us: int) -> bool:
        """Whether a sample of ``name`` at ``t_us`` would be published (lets a loop skip building it)."""
        return t_us >= self._next_us[name]

    def _take(self, name: str, t_us: int) -> bool:
        if t_us < self._next_us[name]:
            return False
        p = self._period_us[name]
        if p:
            self._next_us[name] = (t_us // p + 1) * p
        return True

    # Sensor samples (both modes keep them in ``_pending`` until their batch closes) ------------------

    def _new_samples(self, readings: Sequence[Any]) -> dict[str, list]:
        """Per sensor, the samples of ``readings`` not handed over before, each once, in order, within
        the sensor's rate limit (applied here, once per sample)."""
        out = new_samples(readings, self._last_samples)
        for kind, samples in out.items():
            if samples and self.options.rates_hz[kind] > 0:
                out[kind] = [x for x in samples if self._take(kind, x.t_us)]
        return out

    _pending: dict[str, list]

    def publish_sensor(self, kind: str, sample: Any) -> bool:
        """Queue a sensor sample (an immutable dataclass with ``t_us`` first and SI fields) as the
        autopilot received it, for the next batch of ``kind``; False when its rate limit skips it.

        The sample object itself is kept until its batch is encoded (in process) or copied into the
        ring (publisher process), so it must not change afterwards (the sensors' samples are frozen
        dataclasses; pass copies of arrays that are reused).
        """
        if not self._take(kind, sample.t_us):
            return False
        self._pending[kind].append(sample)
        return True

    # Publications (called by the loop) -------------------------------------------------------------

    def on_step(self, t_us: int, vehicle: Any, u_channels: Any = None,
                status: Callable[[], Mapping[str, Any]] | None = None,
                clock: Callable[[], Mapping[str, Any]] | None = None) -> None:
        """The loop's one call per step: state, sensor batches, actuators, status and clock, each when due.

        ``status``/``clock`` are callables returning the payload dicts, called only when due, so a step
        where nothing is due costs one comparison (~60 ns). Call it after handing in the step's sensor
        samples (:meth:`publish_sensor`), so a batch due now carries them.
        """
        if t_us < self._next_any_us:
            return
        self.maybe_publish_state(t_us, vehicle)
        if t_us >= self._batch_next_us:
            self._batch(t_us)
        nxt = self._next_us
        nearest = min(self._state_next_us, self._batch_next_us)
        if u_channels is not None:
            self.publish_actuators(t_us, u_channels)
            nearest = min(nearest, nxt["actuators"])
        if status is not None:
            if t_us >= nxt["status"]:
                self.publish_status(t_us, status())
            nearest = min(nearest, nxt["status"])
        if clock is not None:
            if t_us >= nxt["clock"]:
                self.publish_clock(t_us, clock())
            nearest = min(nearest, nxt["clock"])
        self._next_any_us = nearest
        self._maybe_release()  # the sensor batches



class ZenohMirror(_RateGrid):
    """One vehicle's publications on one Zenoh session. Build it with :meth:`open`."""

    def __init__(self, *, session: Any, zenoh: Any, options: ZenohOptions, info: Mapping[str, Any],
                 geodetic: GeodeticFn | None, log: Callable[[str], None]) -> None:
        self.options = options
        self.vehicle = options.vehicle_name
        self._session = session
        self._log = log
        self._encode = _encoder()
        self._geodetic = geodetic
        self._sink = _ThreadSink(options.queue_size) if options.publish_thread else _DirectSink()
        self._warned: set[str] = set()
        self._sample_fields: dict[type, tuple[str, ...]] = {}
        self._closed = False
        self.last_t_us = 0
        enc = zenoh.Encoding.APPLICATION_JSON
        self._enc = enc
        self._pubs: dict[str, Any] = {}
        for k in S.KEYS:
            if k.queryable:
                continue
            self._pubs[k.name] = session.declare_publisher(
                S.key_expr(self.vehicle, k.suffix), encoding=enc,
                congestion_control=zenoh.CongestionControl.DROP)
        self._init_rates(options)
        self._state_pub = self._pubs["state"]
        # Sensor samples waiting for their batch; the lists are never replaced, so a loop may keep
        # their bound ``append`` (see attach_simulator).
        self._pending: dict[str, list] = {k.name: [] for k in S.KEYS if k.batched}
        self._batches = tuple((self._pending[name], self._pubs[name], name) for name in self._pending)
        self._row_of: dict[type, Callable[[Any], dict]] = {}
        self._truth: _TruthReader | None = None
        # Messages captured on the sim-time grid, encoded and handed to Zenoh at the next release.
        self._out: list[tuple[Any, Callable[[Any], bytes], Any]] = []
        self._out_messages = 0  # messages in _out: a tick record (pub None) expands to several
        self._burst_s = options.burst_interval_s
        self._released_at = -math.inf
        self._info_key = S.key_expr(self.vehicle, "info")
        self._info = self._full_info(info)
        self._queryable = session.declare_queryable(self._info_key, self._answer_info)

    # Construction ----------------------------------------------------------------------------------

    @classmethod
    def open(cls, options: ZenohOptions, info: Mapping[str, Any], *, log: Callable[[str], None] = _warn,
             geodetic: GeodeticFn | None = None, home: Any = None) -> ZenohMirror | None:
        """Open the session and declare everything; None (after one warning line) if Zenoh fails.

        ``info`` holds at least ``airframe``, ``airframe_params`` and ``run`` (see :func:`make_info`).
        Geodetic state comes from ``geodetic(p_ned_m) -> (lat_deg, lon_deg, alt_msl_m)`` or, given a
        ``mavsitl.geodesy.Home``, from its local tangent plane; without either those fields are null.
        """
        if not options.enabled:
            return None
        missing = {"airframe", "airframe_params", "run"} - set(info)
        if missing:
            raise ValueError(f"Zenoh info: missing {', '.join(sorted(missing))} (build it with make_info())")
        if options.process:
            from mavsitl.link.zenoh_process import ProcessMirror

            in_process = dataclasses.replace(options, process=False)
            return ProcessMirror.open(options, info, log=log, geodetic=geodetic, home=home,
                                      fallback=lambda: cls.open(in_process, info, log=log,
                                                                geodetic=geodetic, home=home))
        if geodetic is None and home is not None:
            geodetic = geodetic_of(home)
        where = ", ".join(options.listen_endpoints or ("the config file's endpoints",))
        try:
            import zenoh

            cfg = session_config(zenoh, listen=options.listen_endpoints, connect=options.connect,
                                 config_file=options.config_file)
            session = zenoh.open(cfg)
        except Exception as exc:  # noqa: BLE001 — any Zenoh failure at start is one warning, not an exit
            log(f"warning: Zenoh mirror off (could not open a session listening on {where}: "
                f"{first_line(exc)}); pass --zenoh-listen ENDPOINT, --zenoh-connect ENDPOINT or --no-zenoh")
            return None
        try:
            return cls(session=session, zenoh=zenoh, options=options, info=info, geodetic=geodetic, log=log)
        except Exception as exc:  # noqa: BLE001
            close_session(session, 2.0)
            log(f"warning: Zenoh mirror off (declaring mavsitl/{options.vehicle_name}/... failed: "
                f"{first_line(exc)})")
            return None

    def _full_info(self, info: Mapping[str, Any]) -> dict[str, Any]:
        return full_info(self.options, info)

    def _answer_info(self, query: Any) -> None:
        # Runs on a Zenoh thread; the answer carries the latest simulated time the loop handed in.
        payload = self._encode({"t_us": self.last_t_us, **self._info})
        try:
            query.reply(self._info_key, payload, encoding=self._enc)
        except Exception as exc:  # noqa: BLE001
            self._warn_once("info", f"warning: Zenoh info reply failed: {first_line(exc)}")

    # Capture (on the loop, on the sim-time grid) -----------------------------------------------------

    def maybe_publish_state(self, t_us: int, vehicle: Any) -> bool:
        """Capture the vehicle's truth if the state rate says so; ~0.1 µs when nothing is due."""
        if t_us < self._state_next_us:
            return False
        p = self._state_period_us
        if p:
            self._state_next_us = (t_us // p + 1) * p
        self.last_t_us = t_us
        self._out.append((self._state_pub, self._state_bytes, (t_us, self._capture_raw(vehicle))))
        self._maybe_release()
        return True

    def _capture_raw(self, vehicle: Any) -> tuple:
        """The vehicle's truth now as copies (the model's arrays change every step), unprocessed: the
        fields are built at the release, where a burst's samples run through warm code one after the
        other (cold, on the loop, building them cost ~3× more; see docs/zenoh.md)."""
        reader = self._truth
        raw = reader.raw() if reader is not None and reader.vehicle is vehicle else None
        if raw is None:
            reader = self._truth = _TruthReader(vehicle)
            raw = reader.raw()
        return reader, raw, vehicle.power_W, vehicle.on_ground, vehicle.crashed

    @staticmethod
    def _truth_of(captured: tuple) -> dict[str, Any]:
        reader, raw, power_W, on_ground, crashed = captured
        truth = reader.build(raw)
        truth["power_W"] = power_W
        truth["on_ground"] = on_ground
        truth["crashed"] = crashed
        return truth

    def _capture(self, vehicle: Any) -> dict[str, Any]:
        """The vehicle's truth now, as Python values."""
        return self._truth_of(self._capture_raw(vehicle))

    def state_payload(self, t_us: int, vehicle: Any) -> dict[str, Any]:
        """The state sample of a :class:`mavsitl.physics.model.Vehicle` (the schema's ``state`` fields)."""
        return self._state_dict(t_us, self._capture(vehicle))

    def _state_dict(self, t_us: int, truth: Mapping[str, Any]) -> dict[str, Any]:
        lat = lon = alt = None
        if self._geodetic is not None:
            try:
                lat, lon, alt = self._geodetic(truth["p_ned_m"])
            except Exception as exc:  # noqa: BLE001
                self._warn_once("geodetic",
                                f"warning: Zenoh mirror: geodetic position off ({first_line(exc)})")
                self._geodetic = None
        return state_fields(t_us, truth, lat, lon, alt)

    def _state_bytes(self, arg: tuple[int, tuple]) -> bytes:
        t_us, captured = arg
        return self._encode(self._state_dict(t_us, self._truth_of(captured)))

    def _batch(self, t_us: int) -> None:
        """Close every non-empty sensor batch (on the batch grid); they go out at the next release."""
        self.last_t_us = max(self.last_t_us, t_us)
        p = self._batch_period_us
        if p:
            self._batch_next_us = (t_us // p + 1) * p
        for pending, pub, kind in self._batches:
            if pending:
                self._out.append((pub, self._batch_bytes, (kind, pending[:])))
                pending.clear()

    def _batch_bytes(self, arg: tuple[str, list]) -> bytes:
        kind, samples = arg
        rows = self._row_of
        try:
            out = [rows[type(sample)](sample) for sample in samples]
        except KeyError:  # a sample class seen for the first time
            for sample in samples:
                if type(sample) not in rows:
                    self._row_function(kind, type(sample))
            out = [rows[type(sample)](sample) for sample in samples]
        return self._encode({"t_us": samples[-1].t_us, "samples": out})

    def _row_function(self, kind: str, cls: type) -> Callable[[Any], dict]:
        """A compiled ``sample -> {field: value}`` for one sample class (checked against the schema).

        A generated dict display costs ~0.15 µs per sample, a third of a loop over the fields or of
        orjson's own dataclass path (measured on the Simulator loop, see docs/zenoh.md).
        """
        names = tuple(f.name for f in dataclasses.fields(cls))
        if not names or not all(n.isidentifier() for n in names):
            raise TypeError(f"{kind} sample {cls.__name__} has no serializable fields")
        self._check_fields(kind, names, S.key_spec(kind).sample_fields)
        body = ", ".join(f"{n!r}: s.{n}" for n in names)
        row = eval(f"lambda s: {{{body}}}", {})  # noqa: S307 — identifiers of a dataclass, checked above
        self._row_of[cls] = row
        return row

    def publish_actuators(self, t_us: int, u_channels: Any) -> bool:
        if not self._take("actuators", t_us):
            return False
        u = u_channels.tolist() if hasattr(u_channels, "tolist") else list(u_channels)
        self._out.append((self._pubs["actuators"], self._encode, {"t_us": t_us, "u_channels": u}))
        self._maybe_release()
        return True

    def publish_status(self, t_us: int, status: Mapping[str, Any]) -> bool:
        """armed, mode, mission_item, battery_voltage_V, battery_current_A, battery_remaining_pct."""
        if not self._take("status", t_us):
            return False
        if "status" not in self._warned:
            self._check_fields("status", ("t_us", *status))
        self._out.append((self._pubs["status"], self._encode, {"t_us": t_us, **status}))
        self._maybe_release()
        return True

    def publish_clock(self, t_us: int, clock: Mapping[str, Any]) -> bool:
        """wall_time_s, real_time_factor, steps, links; the mirror adds its own counters."""
        if not self._take("clock", t_us):
            return False
        self.last_t_us = t_us
        counters = {"zenoh_published": self._sink.published, "zenoh_dropped": self._sink.dropped}
        if "clock" not in self._warned:
            self._check_fields("clock", ("t_us", *clock, *counters))
        self._out.append((self._pubs["clock"], self._encode, {"t_us": t_us, **clock, **counters}))
        self._maybe_release()
        return True

    # The simulator's timer (attach_simulator) ------------------------------------------------------

    def capture_tick(self, t_us: int, vehicle: Any, u_channels: Any, kept: list,
                     status: Callable[[], Mapping[str, Any]] | None = None,
                     clock: Callable[[], Mapping[str, Any]] | None = None) -> int:
        """What :meth:`on_step` publishes, captured as one record of raw copies; the next due time.

        Called on the common grid of every rate (the state's 20 ms by default; every step when a rate
        is 0). ``kept`` holds the readings of the ticks since the previous call
        (``Simulator.keep_readings``); it is emptied when a sensor batch is due. The status and clock
        callables run here, when due, since they read live objects; the state and commands are copied
        raw at every call and the release decides from ``t_us`` which of them the rates publish.
        Everything else (Euler angles, geodetic position, sample dicts, field checks, JSON) waits for
        the release, where a burst's records run through warm code: on the loop, between two 4 ms
        ticks of physics and autopilot, every cache is cold and each call of the per-message path cost
        ~4 µs (measured, docs/zenoh.md).
        """
        readings = st = ck = None
        self._kept = kept
        if t_us >= self._batch_next_us:
            p = self._batch_period_us
            if p:
                self._batch_next_us = (t_us // p + 1) * p
            if kept:
                readings = kept[:]
                kept.clear()
        if status is not None and self._take("status", t_us):
            st = status()
        if clock is not None and self._take("clock", t_us):
            ck = clock()
        self.last_t_us = t_us
        self._out.append((None, None, (t_us, self._capture_raw(vehicle), u_channels.tolist(), readings, st, ck)))
        # Messages beyond the record's one: actuators (with the state), 4 sensor batches, status, clock.
        self._out_messages += 1 + (4 if readings is not None else 0) + (st is not None) + (ck is not None)
        g = self._grid_us
        self._next_any_us = nearest = (t_us // g + 1) * g if g else t_us + 1
        self._maybe_release()
        return nearest

    def simulator_timer(self, vehicle: Any, u_channels: Any, kept: list,
                        status: Callable[[], Mapping[str, Any]] | None = None,
                        clock: Callable[[], Mapping[str, Any]] | None = None) -> Callable[[Any], int]:
        """attach_simulator's timer: :meth:`capture_tick` at ``vehicle.t_us``."""
        self._kept = kept  # a flush before the first call closes these readings' batches too
        capture = self.capture_tick

        def due(_sim: Any) -> int:
            return capture(vehicle.t_us, vehicle, u_channels, kept, status, clock)

        return due

    def _expanded(self, out: list) -> Any:
        """The messages of ``out``, tick records expanded (in the order on_step would capture them)."""
        pubs, encode = self._pubs, self._encode
        for item in out:
            if item[0] is not None:
                yield item
                continue
            t_us, state, act, readings, st, ck = item[2]
            if self._take("state", t_us):
                yield self._state_pub, self._state_bytes, (t_us, state)
            if readings is not None:
                for kind, samples in self._new_samples(readings).items():
                    if samples:
                        yield pubs[kind], self._batch_bytes, (kind, samples)
            if self._take("actuators", t_us):
                yield pubs["actuators"], encode, {"t_us": t_us, "u_channels": act}
            if st is not None:
                if "status" not in self._warned:
                    self._check_fields("status", ("t_us", *st))
                yield pubs["status"], encode, {"t_us": t_us, **st}
            if ck is not None:
                # The counters as of this release (the messages before it in the burst not yet put).
                counters = {"zenoh_published": self._sink.published, "zenoh_dropped": self._sink.dropped}
                if "clock" not in self._warned:
                    self._check_fields("clock", ("t_us", *ck, *counters))
                yield pubs["clock"], encode, {"t_us": t_us, **ck, **counters}

    # Release (encoding and the Zenoh puts, in bursts) ------------------------------------------------

    def _maybe_release(self) -> None:
        out = self._out
        if out and (len(out) + self._out_messages >= MAX_BURST
                    or time.perf_counter() - self._released_at >= self._burst_s):
            self._release()

    def flush(self, *, wait: bool = True) -> int:
        """Close the sensor batches and hand every captured message to Zenoh now; how many went out.

        The readings kept since the last capture_tick (an attached simulator's) go into the final
        batches, after the records, so a sample repeated across the boundary is still recognised.
        ``wait`` is for the publisher process's flush; here the encoding and the puts are the loop's
        own work, done before returning either way."""
        n = self._release()
        kept = self._kept
        if kept:
            for kind, samples in self._new_samples(kept).items():
                self._pending[kind].extend(samples)
            kept.clear()
        self._batch(self.last_t_us)
        return n + self._release()

    def _release(self) -> int:
        out, self._out = self._out, []
        self._out_messages = 0
        self._released_at = time.perf_counter()
        put = self._sink.put
        n = 0
        for pub, encode, arg in self._expanded(out):
            try:
                payload = encode(arg)
            except Exception as exc:  # noqa: BLE001 — a sample the mirror cannot encode must not stop the loop
                self._sink.dropped += 1
                self._warn_once(f"encode:{pub.key_expr}",
                                f"warning: Zenoh mirror: cannot encode a {pub.key_expr} message "
                                f"({first_line(exc)}); dropped")
                continue
            put(pub, payload)
            n += 1
        return n

    def _check_fields(self, name: str, got: Sequence[str], fields: Sequence[S.Field] | None = None) -> None:
        want = [f.name for f in (S.key_spec(name).fields if fields is None else fields)]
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

    @property
    def published(self) -> int:
        return self._sink.published

    @property
    def dropped(self) -> int:
        return self._sink.dropped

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
        """Flush queued samples and close the session, giving up after ``timeout_s``."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        self._sink.close(timeout_s)
        close_session(self._session, timeout_s)

    def __enter__(self) -> ZenohMirror:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def new_samples(readings: Sequence[Any], last: list) -> dict[str, list]:
    """Per sensor, the samples of ``readings`` (SensorReadings of consecutive ticks) that differ from
    the previous one, in order; ``last`` holds the newest sample of each sensor seen so far (imu, mag,
    baro, gps) and is updated. A slower IMU's sample repeated across ticks is the same object."""
    out: dict[str, list] = {}
    for k, kind in enumerate(SENSOR_KINDS):
        prev, got = last[k], []
        for x in map(operator.attrgetter(kind), readings):  # one pass per sensor: C-level reads
            if x is not prev and x is not None:
                prev = x
                got.append(x)
        last[k] = prev
        out[kind] = got
    return out


def attach_simulator(mirror: ZenohMirror, sim: Any, *, battery: Any = None,
                     links: Callable[[], Mapping[str, Any]] | None = None) -> Callable[[], None]:
    """Feed ``mirror`` from ``sim`` (a :class:`mavsitl.sim.Simulator`); returns the function that detaches it.

    The mirror runs as a simulator timer, only at the steps where something is due on its simulated
    time grid (50 Hz by default), never between: the simulator keeps every tick's readings
    (``Simulator.keep_readings``) and the timer hands over the sensor samples the autopilot got since
    its last call (each sample once, also when a slower IMU repeats its previous one), then the state
    of ``sim.vehicle``, the commands ``sim.u``, the autopilot's status (armed, mode, mission item;
    ``battery``, a :class:`mavsitl.battery.Battery`, adds its voltage, current and remaining charge)
    and the clock (``links()`` returns its per-link counters). A tick with nothing due costs the loop
    one list append and one time comparison (~60 ns) instead of a Python call (~0.2 µs cold).

    Call the returned function before closing the mirror: it removes the timer, hands the samples of
    the ticks since the last call to the final batches and flushes (the mirror's own ``flush`` and
    ``close`` take those samples too); ``detach(wait=False)`` does not wait for a publisher process
    to publish them (see ``flush``).
    """
    vehicle = sim.vehicle
    ap = sim.autopilot
    u = sim.u  # updated in place every tick; encoded at once when due
    # The publisher process takes every sensor's numbers from the suite's tapes (one buffer copy per
    # burst) when they are exactly what the autopilot gets and no sensor key is rate-limited; else the
    # readings of every tick are kept and their samples read at the batches.
    use_tapes = getattr(mirror, "use_tapes", None)
    tapes = None
    if use_tapes is not None and not any(mirror.options.rates_hz[k] for k in SENSOR_KINDS):
        from mavsitl.sim import BLOCK_US

        tapes = sim.sensors.start_tape(1e6 / BLOCK_US)
    if tapes is not None:
        use_tapes(tapes)
    kept = sim.keep_readings() if tapes is None else None
    wall0 = time.monotonic()
    clock_prev = [wall0, vehicle.t_us]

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

    def clock() -> dict:
        now, t_us = time.monotonic(), vehicle.t_us
        wall_prev, t_prev = clock_prev
        clock_prev[:] = [now, t_us]
        rtf = (t_us - t_prev) * 1e-6 / (now - wall_prev) if now > wall_prev else 0.0
        return {"wall_time_s": now - wall0, "real_time_factor": rtf, "steps": t_us // vehicle.dt_us,
                "links": dict(links()) if links is not None else {}}

    remove = sim.add_timer(mirror.simulator_timer(vehicle, u, kept, status, clock))

    def detach(wait: bool = True) -> None:
        remove()
        mirror.flush(wait=wait)  # with the samples of the ticks since the last call
        if tapes is not None:
            use_tapes(None)
            sim.sensors.stop_tape()
        else:
            sim.release_readings()

    return detach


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
    u_list = u.tolist()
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
            on_step(v.t_us, v, u_list, status, clock)
    return run


def bench_zenoh(quick: bool = False, *, run_loop: Callable[[ZenohMirror | None, int], None] | None = None,
                steps: int | None = None, repeats: int | None = None, subscriber: bool = True,
                options: ZenohOptions | None = None, process: bool | None = None) -> dict:
    """zenoh_overhead_pct: a loop's throughput with the mirror on at default rates vs off.

    ``run_loop(mirror_or_None, steps)`` runs ``steps`` loop steps calling the mirror as the simulator
    does (default: an iris at 1 kHz publishing state, actuators, status and clock, no sensors). Off and
    on runs alternate, short (0.1–0.2 s), and the figure compares the fastest of each: this kind of
    shared VM stalls the process for 20–100 ms about once a second, which a short run mostly misses
    and a long one never does (best of 7 runs of 0.6 s gave 11–23 % for the same code; best of 31
    runs of 0.15 s repeats within about ±1.5 points). Each run ends with the mirror's batches closed
    and handed over (timed: in process that is the encoding and the puts, the loop's own work), then,
    untimed, a wait until a publisher process has published them and a 20 ms pause, so the Zenoh I/O
    and the subscriber's work for one run's last burst do not fall into the next run. The publisher
    process works on its own core while the loop runs on: its wait is no loop time
    (``zenoh_publisher_wait_ms``, the median per run), and ``zenoh_dropped`` (rows or messages lost
    during the runs) shows that it kept up.
    With ``subscriber`` a `mavsitl echo --json` process reads every key, so Zenoh really transmits.
    """
    steps = steps or (4_000 if quick else 10_000)
    repeats = repeats or (9 if quick else 31)
    loop = run_loop or _iris_loop()
    port = free_loopback_port()
    opts = options or ZenohOptions(vehicle="bench", listen=(f"tcp/127.0.0.1:{port}",),
                                   process=process_mode_supported() if process is None else process)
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
        off, on, waits = [], [], []
        published0, dropped0 = mirror.published, mirror.dropped
        for i in range(repeats):
            # Alternate which runs first, so a pair's second run's warmer caches favour neither.
            for with_mirror in ((False, True) if i % 2 == 0 else (True, False)):
                t0 = time.perf_counter()
                loop(mirror if with_mirror else None, steps)
                if with_mirror:
                    mirror.flush(wait=False)
                t1 = time.perf_counter()
                (on if with_mirror else off).append(t1 - t0)
                if with_mirror:
                    mirror.flush()
                    waits.append(time.perf_counter() - t1)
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
        "zenoh_cost_per_publish_us": round((t_on - t_off) / max(per_run, 1) * 1e6, 2),
        "zenoh_publishes_per_sim_s": round(per_run / (steps * 1e-3), 1),
        # What the mirror costs per simulated second, to set against any loop's own cost per second.
        "zenoh_cost_us_per_sim_s": round((t_on - t_off) / (steps * 1e-3) * 1e6, 1),
        "zenoh_publisher_wait_ms": round(statistics.median(waits) * 1e3, 2),
        "zenoh_dropped": dropped,
        "zenoh_subscriber": sub is not None,
        "zenoh_process_mode": opts.process,
    }
