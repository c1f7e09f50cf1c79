"""The Zenoh mirror's process mode: the loop copies raw numbers into shared memory, a child publishes.

Why
    In process (:class:`mavsitl.link.zenoh_mirror.ZenohMirror`) the loop pays for encoding (~1.6 ms per
    simulated second) and for every Zenoh ``put``, which wakes Zenoh's threads on the loop's core. Here
    the loop's share is a copy of numbers into a ring; a child process (started with the ``spawn``
    context: the parent has threads) owns the Zenoh session, polls the rings every
    ``poll_interval_s``, encodes exactly the payloads the in-process mirror writes and puts them.

Rings (one ``multiprocessing.shared_memory`` block)
    An int64 header, then per key a float64 ring of ``ring_rows`` rows: ``[layout id, t_us, values...]``.
    The parent (the only writer) fills a row, then stores the key's write count in the header; the child
    reads rows between its own read count and the write count, then re-reads the write count and treats
    every row the parent may have overwritten meanwhile as lost. A parent that laps the child overwrites
    the oldest rows: nothing blocks, the loss is counted in ``zenoh_dropped`` (clock key). Row order
    relies on stores becoming visible in program order (x86-64 TSO; each store here is a separate C
    call, so the compiler cannot reorder them).
    Sensor batches: on the batch grid the parent writes a *mark* (``t_us`` and the four sensor write
    counts); the child publishes each sensor's rows up to the mark's count as one batch, as the in-process
    mirror closes its pending lists at the same steps. Attached to a simulator, the parent copies the
    sensor rows from the sensor suite's tapes (``SensorSuite.start_tape``; one buffer copy per sensor
    and burst) or, where they do not apply, from the kept readings (bulk copies per field).

Layouts and strings
    What a row's columns mean (a sample class's fields, the vehicle's truth arrays, a status/clock
    record's flattened fields) is sent once over a pipe as a small tuple *before* the first row using it is
    committed; strings (flight modes) likewise get an id. The hot path never pickles, locks or calls the
    kernel.

Lifetime
    The child reports its start (``ready`` or the one warning) within ``start_timeout_s``; ``close()``
    asks it to drain and exit, joins it, then terminates and kills it by PID. The child exits by itself
    when the pipe closes or its parent's PID goes away, so a killed simulator leaves no orphan.
"""

from __future__ import annotations

import array
import math
import operator
import os
import sys
import time
import types
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from mavsitl.link import zenoh_mirror as M
from mavsitl.link import zenoh_schema as S

SENSORS = ("imu", "mag", "baro", "gps")
# Ring order in the block; "marks" carries the sensor batch boundaries.
RINGS = ("state", *SENSORS, "actuators", "status", "clock", "marks")
# Columns per row (layout id and t_us included). State: power, on_ground, crashed, the model's flat
# arrays and its inputs (an octocopter at MavFull needs 61); a record: one column per flattened field.
WIDTH = {"state": 128, "imu": 24, "mag": 24, "baro": 24, "gps": 24, "actuators": 40, "status": 32,
         "clock": 128, "marks": 2 + len(SENSORS)}
# Rows per ring: ring_rows, fewer for the slow keys (status 10 Hz, clock 1 Hz by default).
ROWS_DIV = {"status": 4, "clock": 16}
# int64 header: parent-written slots (write counts, last_t_us) and child-written counters live on
# different cache lines, so the child's updates never invalidate the line the loop writes.
H_COUNT0 = 0                      # write count of RINGS[k] at slot k
H_LAST_T = len(RINGS)             # the loop's latest simulated time (the info answer's t_us)
H_PARENT_DROPPED = len(RINGS) + 1  # samples the loop could not copy (reported in the clock key)
H_PUBLISHED = 16                  # child: messages handed to Zenoh
H_DROPPED = 17                    # child: rows lost to a full ring, puts that failed, encode errors
HEADER_SLOTS = 24
# Sensor batch marks held back before a release copies their samples (≈ 1.3 simulated seconds at 50 Hz).
MAX_MARKS = 64
# The child puts a whole release at once: up to MAX_MARKS batches of each sensor, ~300 KB at the
# default rates. Zenoh's transmit queue (4 batches of 64 KB, no wait: the loop's own session) dropped
# the tail of such bursts silently (600 of 10 000 IMU samples lost at 0.2 s releases, 2 runs in 3);
# 16 batches and Zenoh's default 1 ms wait lost none. The child is not the loop: it may wait.
CHILD_TX_BATCHES = 16
CHILD_WAIT_BEFORE_DROP_US = 1000
# Record leaf kinds (status, clock): how a column's float becomes a JSON value again.
K_NULL, K_BOOL, K_INT, K_FLOAT, K_STR, K_EMPTY = range(6)
# The value types of a flat record's fast path and their leaf kinds (bool before int: exact types).
_FLAT_KINDS = {type(None): K_NULL, bool: K_BOOL, int: K_INT, float: K_FLOAT, str: K_STR}


def ring_rows(name: str, rows: int) -> int:
    return max(2, rows // ROWS_DIV.get(name, 1))


def _ring_offsets(rows: int) -> tuple[dict[str, int], int]:
    """Float64 offset of each ring after the header, and the block's size in bytes."""
    off, pos = {}, 0
    for name in RINGS:
        off[name] = pos
        pos += ring_rows(name, rows) * WIDTH[name]
    return off, HEADER_SLOTS * 8 + pos * 8


def _views(buf: Any) -> tuple[memoryview, memoryview]:
    raw = memoryview(buf)
    return raw[: HEADER_SLOTS * 8].cast("q"), raw[HEADER_SLOTS * 8:].cast("d")


def _ring_arrays(buf: Any, rows: int) -> dict[str, Any]:
    """Each ring as a (rows, width) float64 array over the block (both sides)."""
    import numpy as np

    offsets, _ = _ring_offsets(rows)
    out = {}
    for name in RINGS:
        cap = ring_rows(name, rows)
        out[name] = np.frombuffer(buf, dtype=np.float64, count=cap * WIDTH[name],
                                  offset=HEADER_SLOTS * 8 + offsets[name] * 8).reshape(cap, WIDTH[name])
    return out


# Parent side --------------------------------------------------------------------------------------


class ProcessMirror(M._RateGrid):
    """One vehicle's mirror whose encoding and Zenoh session live in a child process (see module doc).

    Same calls as :class:`mavsitl.link.zenoh_mirror.ZenohMirror`; build it with
    ``ZenohMirror.open(ZenohOptions(process=True), ...)``.
    """

    def __init__(self, *, options: M.ZenohOptions, info: Mapping[str, Any], geodetic: M.GeodeticFn | None,
                 home: Any, log: Callable[[str], None]) -> None:
        import multiprocessing as mp
        from multiprocessing import shared_memory

        self.options = options
        self.vehicle = options.vehicle_name
        self._log = log
        self._warned: set[str] = set()
        self._encode = M._encoder()
        # The child gets ``home`` and builds its own (a LocalFrame closure cannot be pickled).
        self._geodetic = geodetic if geodetic is not None or home is None else M.geodetic_of(home)
        self._closed = False
        self.last_t_us = 0
        self._init_rates(options)
        self._rows = options.ring_rows
        self._ring_rows = {name: ring_rows(name, self._rows) for name in RINGS}
        self._offsets, size = _ring_offsets(self._rows)
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._hdr, self._mv = _views(self._shm.buf)
        # Touch every page now: a first write to a fresh shared page faults (~1 µs) on the loop.
        self._shm.buf[:] = bytes(size)
        self._rings = _ring_arrays(self._shm.buf, self._rows)  # the sensor rings, for the bulk copy
        self._layouts: dict[Any, int] = {}   # layout key -> id (ids are shared by every ring)
        self._strings: dict[str, int] = {}
        self._own_dropped = 0                # rows the parent could not write (bad samples, too wide)
        self._final: tuple[int, int] | None = None
        self._truth: M._TruthReader | None = None
        self._state_writer: Callable[[memoryview, int, int, Any], bool] | None = None
        self._plan: tuple | None = None  # simulator_timer's row writer and row views
        self._state_rows: dict[int, list[memoryview]] = {}  # per row width, a view of each state ring slot
        self._last_plan: tuple | None = None  # (the vehicle, commands and arrays, their plan)
        self._status_keys: tuple | None = None
        self._clock_keys: tuple | None = None
        self._flat_records: dict[tuple, Callable | None] = {}  # _record's row writer per keys and value types
        # Sensor samples waiting for their batch (the lists are never replaced: attach_simulator keeps
        # their bound append), and per kind the generated row writer of each sample class.
        self._pending: dict[str, list] = {k: [] for k in SENSORS}
        self._marks: list[tuple[int, ...]] = []  # (t_us, pending length per sensor) not yet released
        # simulator_timer's closed batches, (t_us, the readings kept since the previous one), not yet released.
        self._kept_batches: list[tuple[int, list]] = []
        # use_tapes: (ring index, kind, SensorTape) per enabled sensor, their row layouts, and the marks
        # (t_us, released rows per sensor) not yet released.
        self._tapes: list[tuple[int, str, Any]] | None = None
        self._tape_layouts: dict[str, tuple[float, int]] = {}
        self._tape_marks: list[tuple[int, ...]] = []
        # Per kind and sample class: (layout id, fields, columns used) for the bulk copy.
        self._layouts_of: dict[str, dict[type, tuple[int, tuple, int]]] = {k: {} for k in SENSORS}
        self._burst_s = options.burst_interval_s
        self._released_at = -math.inf
        self._writers: dict[str, dict[type, Callable]] = {k: {} for k in SENSORS}
        self._k = {name: k for k, name in enumerate(RINGS)}
        ctx = mp.get_context("spawn")
        self._conn, child_conn = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=child_main, name=f"mavsitl-zenoh-{self.vehicle}", daemon=True,
            args=(child_conn, self._shm.name, size, self._rows, M.options_to_kwargs(options), dict(info),
                  home, geodetic, os.getpid()))
        # spawn re-runs the parent's __main__ script in the child unless it is hidden: the child needs
        # nothing from it, and an unguarded script would run its whole simulation there.
        main = sys.modules.get("__main__")
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            self._proc.start()
        except BaseException:
            self._conn.close()
            self._release_shm()
            raise
        finally:
            if main is not None:
                sys.modules["__main__"] = main
            child_conn.close()  # the child's end lives in the child only: its exit closes the pipe

    @classmethod
    def open(cls, options: M.ZenohOptions, info: Mapping[str, Any], *, log: Callable[[str], None] = M._warn,
             geodetic: M.GeodeticFn | None = None, home: Any = None,
             fallback: Callable[[], Any] | None = None) -> Any:
        """Start the publisher process; None (after one warning line) if it or Zenoh fails to start.

        When the process itself cannot start or report (no shared memory, a spawn that fails or hangs)
        and ``fallback`` is given, the warning says so and ``fallback()`` (the in-process mirror) is
        returned instead; a Zenoh session that cannot open fails the same way in process, so not then.
        """
        where = ", ".join(options.listen_endpoints or ("the config file's endpoints",))
        try:
            m = cls(options=options, info=info, geodetic=geodetic, home=home, log=log)
        except Exception as exc:  # noqa: BLE001 — no shared memory, no process: one warning, no mirror
            return _not_started(log, f"could not start its publisher process: {M.first_line(exc)}", fallback)
        reply = m._recv(options.start_timeout_s)
        if reply is not None and reply[0] == "ready":
            return m
        exited = not m._proc.is_alive()
        m._stop(2.0)
        if reply is None and exited:
            return _not_started(log, f"its publisher process exited at start, code {m._proc.exitcode}", fallback)
        if reply is None:
            return _not_started(log, f"its publisher process did not report within {options.start_timeout_s:g} s",
                                fallback)
        if reply[0] == "failed" and reply[1] == "session":
            log(f"warning: Zenoh mirror off (could not open a session listening on {where}: {reply[2]}); "
                "pass --zenoh-listen ENDPOINT, --zenoh-connect ENDPOINT or --no-zenoh")
            return None
        if reply[0] == "failed" and reply[1] == "shm":
            return _not_started(log, str(reply[2]), fallback)
        log(f"warning: Zenoh mirror off ({reply[2] if len(reply) > 2 else reply!r})")
        return None

    @property
    def child_pid(self) -> int | None:
        return self._proc.pid

    def describe(self) -> str:
        where = ", ".join(self.options.listen_endpoints or ("the config file's endpoints",))
        return (f"mavsitl/{self.vehicle}/... on {where}, published by process {self._proc.pid} "
                "(mavsitl echo --list to see it)")

    # Pipe --------------------------------------------------------------------------------------------

    def _send(self, msg: tuple) -> bool:
        try:
            self._conn.send(msg)
            return True
        except (OSError, ValueError):
            return False

    def _recv(self, timeout_s: float, want: str | None = None) -> tuple | None:
        """The child's next reply (of kind ``want``), or None after timeout_s or when it is gone."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                if left <= 0 or not self._conn.poll(min(left, 0.1)):
                    if left <= 0 or not self._proc.is_alive():
                        return None
                    continue
                msg = self._conn.recv()
            except (EOFError, OSError, ValueError):
                return None
            if want is None or msg[0] == want:
                return msg

    def _layout_id(self, key: Any, ring: str, spec: tuple) -> int:
        """The id of a row layout, registering it with the child before its first row is committed."""
        lid = self._layouts.get(key)
        if lid is None:
            lid = self._layouts[key] = len(self._layouts) + 1
            self._send(("layout", lid, ring, spec))
        return lid

    def _string_id(self, text: str) -> int:
        sid = self._strings.get(text)
        if sid is None:
            sid = self._strings[text] = len(self._strings) + 1
            self._send(("string", sid, text))
        return sid

    def _slot(self, ring: str) -> int:
        """The float offset of the ring's next row (commit with ``_commit``)."""
        return self._offsets[ring] + (self._hdr[self._k[ring]] % self._ring_rows[ring]) * WIDTH[ring]

    def _commit(self, ring: str) -> None:
        self._hdr[self._k[ring]] += 1

    def _drop(self, what: str, msg: str) -> None:
        self._own_dropped += 1
        self._hdr[H_PARENT_DROPPED] = self._own_dropped
        if not self._closed:
            self._warn_once(what, msg)

    def _warn_once(self, what: str, msg: str) -> None:
        if what not in self._warned:
            self._warned.add(what)
            self._log(msg)

    _check_fields = M.ZenohMirror._check_fields

    # Capture (the loop) ------------------------------------------------------------------------------

    def _set_last_t(self, t_us: int) -> None:
        self.last_t_us = t_us
        if not self._closed:
            self._hdr[H_LAST_T] = t_us

    def _state_due(self, t_us: int) -> bool:
        """Whether the state rate publishes at t_us; if so, its next time is set and t_us is the latest."""
        if t_us < self._state_next_us:
            return False
        p = self._state_period_us
        if p:
            self._state_next_us = (t_us // p + 1) * p
        self._set_last_t(t_us)
        return True

    def maybe_publish_state(self, t_us: int, vehicle: Any) -> bool:
        """Copy the vehicle's truth into the state ring if the state rate says so (~1 µs)."""
        if not self._state_due(t_us):
            return False
        if not self._closed:
            self._write_state(t_us, vehicle)
        return True

    def _truth_plan(self, vehicle: Any, u_channels: Any) -> tuple | None:
        """(``write(row, t_us, bits)``, a float64 memoryview of each state ring slot's row) for
        :meth:`simulator_timer`, with the layout sent to the child; None when it does not apply.

        ``write`` fills a row with the layout id, t_us, the due bits (1 state, 2 actuators) and the
        vehicle's flat arrays and the commands, each by one memoryview slice copy, neighbours in one
        buffer by one copy together (:func:`_joined`; 0.3 µs in a warm loop, against 0.95 µs for
        numpy.concatenate of the same arrays and the head). The arrays are
        only ever written in place (Vehicle, Simulator.u), so their views stay current."""
        layout_of = getattr(vehicle, "truth_layout", None)
        arrays = [getattr(vehicle, a, None) for a in ("x", "aux", "inp")]
        if layout_of is None or not all(_plain(a) for a in (*arrays, u_channels)):
            return None
        inputs = (vehicle, u_channels, *arrays)
        last = self._last_plan  # a re-attach (the bench's every run) reuses it: no exec, no layout
        if last is not None and all(a is b for a, b in zip(last[0], inputs, strict=True)):
            return last[1]
        layout = layout_of()
        col, j = {}, 3  # head: layout id, t_us, due bits
        for name, a in zip(("x", "aux", "inp"), arrays, strict=True):
            col[name] = j
            j += a.size
        u_cols = (j, j + u_channels.size)
        j += u_channels.size
        if j > WIDTH["state"] or any(attr not in col for attr, _, _ in layout.values()):
            return None
        fields = tuple(sorted((name, col[attr] + a, col[attr] + b) for name, (attr, a, b) in layout.items()))
        vmax = float(vehicle.airframe.motor.max_voltage_V) if "voltage_V" in layout else None
        spec = ("truth", fields, vmax, u_cols)
        lid = self._layout_id(("truth", spec, j), "state", spec)
        env, lines, at = {}, [f"    r[0] = {float(lid)!r}; r[1] = t; r[2] = bits"], 3
        for i, a in enumerate(_joined((*arrays, u_channels))):
            env[f"A{i}"] = memoryview(a)
            lines.append(f"    r[{at}:{at + a.size}] = A{i}")
            at += a.size
        exec("def write(r, t, bits):\n" + "\n".join(lines), env)  # noqa: S102 — fixed templates, int offsets
        rows = self._state_rows.get(j)
        if rows is None:  # ~1 ms for 4096 slots: once per mirror, not at every attach
            off, width = self._offsets["state"], WIDTH["state"]
            rows = self._state_rows[j] = [self._mv[off + i * width:off + i * width + j]
                                          for i in range(self._ring_rows["state"])]
        plan = env["write"], rows
        self._last_plan = inputs, plan
        return plan

    def _write_state(self, t_us: int, vehicle: Any) -> None:
        w = self._state_writer
        if w is None or self._truth is None or self._truth.vehicle is not vehicle or \
                not w(self._mv, self._slot("state"), t_us, vehicle):
            w = self._state_writer = self._new_state_writer(vehicle)
            if w is None or not w(self._mv, self._slot("state"), t_us, vehicle):
                self._drop("state-layout", "warning: Zenoh mirror: this vehicle's state does not fit the "
                                           "process mode's ring; state dropped")
                return
        self._commit("state")

    def _new_state_writer(self, vehicle: Any) -> Callable[[memoryview, int, int, Any], bool] | None:
        """A generated ``(mv, row, t_us, vehicle) -> bool`` copying the model's flat arrays whole (one
        buffer copy each, ~0.1 µs) and a spec telling the child where each state field sits."""
        import numpy as np

        r = self._truth = M._TruthReader(vehicle)
        n = r.n

        def plain(a: Any) -> bool:
            return (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1
                    and a.flags.c_contiguous)

        lines, env = [], {"_put": _put_floats, "_volt": _voltage_values}
        for i, (_, view) in enumerate(r.views):
            env[f"V{i}"] = view
        checks = " or ".join([*(f"v.{attr} is not B{i}" for i, attr in enumerate(r.owners)),
                              *(f"v.{attr} is not V{i}" for i, (attr, _) in enumerate(r.views))]) or "False"
        lines.append(f"    if {checks}: return False")
        lines.append("    mv[i] = LID; mv[i + 1] = t; mv[i + 2] = v.power_W; mv[i + 3] = v.on_ground; "
                     "mv[i + 4] = v.crashed")
        j = 5
        bases = []
        for i, b in enumerate(r.bases):
            if not plain(b):
                return None
            env[f"B{i}"] = b
            lines.append(f"    mv[i + {j}:i + {j + b.size}] = B{i}")
            bases.append((j, b.size))
            j += b.size
        inp = None
        if r.vmax is not None:
            if not plain(vehicle.inp):
                return None
            lines.append(f"    mv[i + {j}:i + {j + vehicle.inp.size}] = v.inp")
            inp = (j, n)
            j += vehicle.inp.size
        calls = []
        for name in r.calls:
            width = len(M._copy(getattr(vehicle, name)))
            lines.append(f"    _put(mv, i + {j}, v.{name}, {width})")
            calls.append((name, j, width))
            j += width
        volt = None
        if r.vmax is None:  # the slow path of _TruthReader.read: a flag, then n values
            lines.append(f"    _volt(mv, i + {j}, v, {n})")
            volt = j
            j += 1 + n
        if j > WIDTH["state"]:
            return None
        spec = ("state", tuple(r.slices), bases, inp, n, r.vmax, tuple(calls), volt)
        env["LID"] = float(self._layout_id(("state", id(vehicle), tuple(map(id, r.bases)), j), "state", spec))
        src = "def w(mv, i, t, v):\n" + "\n".join(lines) + "\n    return True\n"
        exec(src, env)  # noqa: S102 — attribute names and integers from the reader, no user text
        return env["w"]

    def state_payload(self, t_us: int, vehicle: Any) -> dict[str, Any]:
        """The state sample the child will publish for ``vehicle`` now (computed here, for tests)."""
        reader = self._truth if self._truth is not None and self._truth.vehicle is vehicle else None
        truth = reader.read() if reader is not None else None
        if truth is None:
            reader = self._truth = M._TruthReader(vehicle)
            self._state_writer = None
            truth = reader.read()
        truth["power_W"] = vehicle.power_W
        truth["on_ground"] = vehicle.on_ground
        truth["crashed"] = vehicle.crashed
        lat = lon = alt = None
        if self._geodetic is not None:
            lat, lon, alt = self._geodetic(truth["p_ned_m"])
        return M.state_fields(t_us, truth, lat, lon, alt)

    def _copy_pending(self, kind: str, pending: list, idx: int, end: int) -> None:
        """Copy a closed batch's samples into the kind's ring: one generated loop per sample class
        writes a run of samples of its class (a call per sample would cost as much as its copy)."""
        writers = self._writers[kind]
        mv, hdr, k = self._mv, self._hdr, self._k[kind]
        base, rows, width = self._offsets[kind], self._ring_rows[kind], WIDTH[kind]
        errors: list[BaseException] = []
        while idx < end:
            sample = pending[idx]
            w = writers.get(type(sample))
            if w is None:
                try:
                    w = writers[type(sample)] = self._sample_writer(kind, sample)
                except Exception as exc:  # noqa: BLE001 — a sample the ring cannot hold must not stop the loop
                    errors.append(exc)
                    w = None
            r = w(mv, hdr, k, base, rows, width, pending, idx, end, errors) if w is not None else ~idx
            if r < 0:  # the sample at ~r could not be copied
                exc = errors.pop()
                self._drop(f"sample:{kind}:{type(pending[~r]).__name__}",
                           f"warning: Zenoh mirror: cannot copy a {kind} sample ({M.first_line(exc)}); "
                           "dropped")
                idx = ~r + 1
            else:
                idx = r

    def _sample_writer(self, kind: str, sample: Any) -> Callable[..., int]:
        """A generated loop copying the run of ``sample``'s class from a pending list into the ring (rows
        committed at the end), checked against the schema once; returns the index after the run, or
        ``~index`` of a sample it could not copy (its exception appended to ``errors``)."""
        lid, fields, lines = self._sample_layout(kind, sample)
        env: dict[str, Any] = {"_put": _put_floats, "CLS": type(sample)}
        body = "\n".join("            " + line.strip() for line in lines)
        src = (
            "def w(mv, hdr, k, base, rows, width, ss, idx, end, errors):\n"
            "    n = hdr[k]\n"
            "    try:\n"
            "        while idx < end:\n"
            "            s = ss[idx]\n"
            "            if s.__class__ is not CLS:\n"
            "                break\n"
            "            i = base + (n % rows) * width\n"
            f"            mv[i] = {float(lid)!r}\n"
            f"{body}\n"
            "            n += 1\n"
            "            idx += 1\n"
            "    except Exception as exc:\n"
            "        errors.append(exc)\n"
            "        idx = ~idx\n"
            "    hdr[k] = n\n"
            "    return idx\n"
        )
        exec(src, env)  # noqa: S102 — dataclass field identifiers (checked) and integers
        return env["w"]

    def _sample_layout(self, kind: str, sample: Any) -> tuple[int, tuple, list[str]]:
        """The layout id of ``sample``'s class in the kind's ring, its fields ``(name, tag, column,
        width)`` (checked against the schema once) and the per-sample writer's statements."""
        import dataclasses

        import numpy as np

        cls = type(sample)
        names = tuple(f.name for f in dataclasses.fields(cls))
        if not names or not all(n.isidentifier() for n in names):
            raise TypeError(f"{kind} sample {cls.__name__} has no serializable fields")
        self._check_fields(kind, names, S.key_spec(kind).sample_fields)
        lines, fields, j = [], [], 1
        for name in names:
            value = getattr(sample, name)
            if isinstance(value, bool | np.bool_):
                tag, width = "b", 1
            elif isinstance(value, int | np.integer):
                tag, width = "i", 1
            elif isinstance(value, float | np.floating):
                tag, width = "f", 1
            else:
                arr = np.asarray(value)
                if arr.ndim != 1 or arr.dtype.kind not in "fiu":
                    raise TypeError(f"field {name} of {cls.__name__} is not a number or a 1-D numeric array")
                tag, width = ("I" if arr.dtype.kind in "iu" else "F"), arr.size
            if width == 1:
                lines.append(f"    mv[i + {j}] = s.{name}")
            elif isinstance(value, np.ndarray) and value.dtype == np.float64 and value.flags.c_contiguous:
                lines.append(f"    mv[i + {j}:i + {j + width}] = s.{name}")  # one buffer copy
            else:
                lines.append(f"    _put(mv, i + {j}, s.{name}, {width})")
            fields.append((name, tag, j, width))
            j += width
        if j > WIDTH[kind]:
            raise TypeError(f"{cls.__name__} needs {j} columns, the ring has {WIDTH[kind]}")
        lid = self._layout_id(("sample", kind, cls, tuple(fields)), kind, ("sample", tuple(fields)))
        return lid, tuple(fields), lines

    def _copy_bulk(self, kind: str, samples: list) -> bool:
        """Copy ``samples`` (one class) into the kind's ring, a few C-level passes per field and one block
        write, then commit them; False, with nothing committed, when a field does not convert (the
        per-sample writers then copy them and name the bad one). ~0.3 µs per IMU sample, against ~1 µs
        for the generated per-sample copy."""
        import numpy as np

        cls = type(samples[0])
        spec = self._layouts_of[kind].get(cls)
        if spec is None:
            try:
                lid, fields, _ = self._sample_layout(kind, samples[0])
            except Exception:  # noqa: BLE001 — the per-sample path reports it
                return False
            used = max((j + width for _, _, j, width in fields), default=1)
            spec = self._layouts_of[kind][cls] = (lid, fields, used)
        lid, fields, used = spec
        m = len(samples)
        block = np.empty((m, used))
        block[:, 0] = lid
        try:
            for name, _tag, j, width in fields:
                values = list(map(operator.attrgetter(name), samples))
                if width == 1:
                    block[:, j] = values  # numbers: bool, int, float
                elif set(map(len, values)) == {width}:
                    block[:, j:j + width] = np.concatenate(values).reshape(m, width)
                else:
                    return False
        except Exception:  # noqa: BLE001
            return False
        self._write_rows(kind, block)
        return True

    def _write_rows(self, kind: str, block: Any, lid: float | None = None) -> None:
        """Rows into the kind's ring after its last one, wrapping around, then commit them. The block's
        rows start with their layout id, or, given ``lid``, they are the columns after it."""
        ring = self._rings[kind]
        cap = len(ring)
        k = self._k[kind]
        hdr = self._hdr
        n = hdr[k]
        m = len(block)
        if m > cap:  # the child reads at most a ring's rows; the older ones count as lost there
            block = block[m - cap:]
        first = (n + m - len(block)) % cap
        end = first + len(block)
        parts = ((first, block),) if end <= cap else ((first, block[:cap - first]), (0, block[cap - first:]))
        j = 0 if lid is None else 1
        for at, part in parts:
            if lid is not None:
                ring[at:at + len(part), 0] = lid
            ring[at:at + len(part), j:j + part.shape[1]] = part
        hdr[k] = n + m

    # Sensor tapes (attach_simulator, when the suite keeps them) --------------------------------------

    def use_tapes(self, tapes: Mapping[str, Any] | None) -> None:
        """Take the sensor samples from ``tapes`` (``SensorSuite.start_tape``: each sample's numbers as
        its model took it) instead of the kept readings: at a batch boundary the timer notes how many
        rows each sensor has released, and the release copies them with one buffer copy per sensor
        (the readings path reads every sample object, ~1 µs each on the loop). None: stop; flush first,
        or the rows released since the last batch are not published (attach_simulator's detach does)."""
        if tapes is None:
            self._tapes = None
            return
        layouts = {}
        for kind, tape in tapes.items():
            fields, j = [], 1
            for name, tag, width in tape.fields:
                fields.append((name, tag, j, width))
                j += width
            self._check_fields(kind, [f[0] for f in fields], S.key_spec(kind).sample_fields)
            lid = self._layout_id(("sample", kind, tape.sample_class, tuple(fields)), kind,
                                  ("sample", tuple(fields)))
            layouts[kind] = (float(lid), j)
        self._tape_layouts = layouts
        self._tapes = [(SENSORS.index(kind), kind, tape) for kind, tape in tapes.items()]

    def _tape_mark(self, t_us: int) -> None:
        counts = [0] * len(SENSORS)
        for c, _, tape in self._tapes:
            counts[c] = tape.released()
        self._tape_marks.append((t_us, *counts))

    def _release_tapes(self) -> None:
        """Each sensor's rows up to the last tape mark into its ring, then the marks with the counts."""
        import numpy as np

        marks, self._tape_marks = self._tape_marks, []
        if not marks:
            return
        hdr, k = self._hdr, self._k
        counts = [[hdr[k[kind]]] * len(marks) for kind in SENSORS]  # a disabled sensor's stay put
        for c, kind, tape in self._tapes:
            start, n0 = tape.taken, int(hdr[k[kind]])
            upto = marks[-1][1 + c]
            if upto > start:
                lid, used = self._tape_layouts[kind]
                rows = np.frombuffer(tape.take(upto), dtype=np.float64).reshape(upto - start, used - 1)
                self._write_rows(kind, rows, lid)
            counts[c] = [n0 + mark[1 + c] - start for mark in marks]
        self._write_marks(marks, counts)

    def _write_marks(self, marks: Sequence[tuple[int, ...]], counts: Sequence[Sequence[int]]) -> None:
        """One row per mark (t_us, each sensor ring's write count there), all in one block."""
        import numpy as np

        rows = [(mark[0], *at) for mark, at in zip(marks, zip(*counts, strict=True), strict=True)]
        self._write_rows("marks", np.array(rows, dtype=np.float64), 0.0)

    def _batch(self, t_us: int) -> None:
        """A mark on the batch grid: the child closes each sensor's batch there. The samples are copied
        into the rings at the next release (every ``burst_interval_s`` of wall time or MAX_MARKS marks):
        one warm loop over many samples costs half of a copy per batch on caches the loop has evicted."""
        self._set_last_t(max(self.last_t_us, t_us))
        p = self._batch_period_us
        if p:
            self._batch_next_us = (t_us // p + 1) * p
        if self._closed:
            return
        pending = self._pending
        self._marks.append((t_us, len(pending["imu"]), len(pending["mag"]), len(pending["baro"]),
                            len(pending["gps"])))
        if len(self._marks) >= MAX_MARKS or time.perf_counter() - self._released_at >= self._burst_s:
            self._release()

    def _release(self) -> None:
        """Copy the marked samples into their rings, then commit each mark with the rings' write counts.

        A sensor's samples of the whole burst go in one bulk copy when they are of one class (the
        mark's counts follow from the lengths); otherwise, or when the bulk copy refuses them, per mark
        with the per-sample writers, which drop and name a bad sample."""
        self._released_at = time.perf_counter()
        if self._tape_marks:
            self._release_tapes()
        pending = self._pending
        for t_us, readings in self._kept_batches:
            for kind, samples in self._new_samples(readings).items():
                if samples:
                    pending[kind].extend(samples)
            self._marks.append((t_us, *(len(pending[kind]) for kind in SENSORS)))
        self._kept_batches = []
        marks, self._marks = self._marks, []
        if not marks:
            return
        hdr, k = self._hdr, self._k
        counts: list[list[int]] = []  # per sensor, its ring's write count at each mark
        for c, kind in enumerate(SENSORS):
            todo = pending[kind]
            end = marks[-1][1 + c]
            n0 = int(hdr[k[kind]])
            if end and len(set(map(type, todo[:end]))) == 1 and self._copy_bulk(kind, todo[:end]):
                counts.append([n0 + mark[1 + c] for mark in marks])
                continue
            at, start = [], 0
            for mark in marks:
                if mark[1 + c] > start:
                    self._copy_pending(kind, todo, start, mark[1 + c])
                    start = mark[1 + c]
                at.append(int(hdr[k[kind]]))
            counts.append(at)
        self._write_marks(marks, counts)
        for c, kind in enumerate(SENSORS):
            if marks[-1][1 + c]:
                del pending[kind][:marks[-1][1 + c]]

    def simulator_timer(self, vehicle: Any, u_channels: Any, kept: list | None,
                        status: Callable[[], Mapping[str, Any]] | None = None,
                        clock: Callable[[], Mapping[str, Any]] | None = None) -> Callable[[Any], int]:
        """attach_simulator's timer (called with the simulator, at ``vehicle.t_us`` on the common grid of
        every rate); it returns the next due time.

        The state and commands go into their ring when due as one row: the vehicle's flat arrays and
        the commands, by memoryview slice copies (:meth:`_truth_plan`; vehicles without
        ``truth_layout`` take the per-field writers); status and clock records likewise. At a batch
        boundary it notes the tapes' released row counts (:meth:`use_tapes`), or else keeps the
        readings ``kept`` since the last one as they are (references: the samples are immutable). Copying the samples into the rings waits
        for the release, where a whole burst's go in one copy per sensor (tapes) or a few per field
        (readings): on the loop, one call per sample cost ~1 µs each, about 0.4 ms per simulated second.

        Everything the common due step needs is bound here once: between two ticks of physics and
        autopilot every cache is cold, and each method call and dict lookup on the way cost the loop
        ~3× its price in a warm loop (the timer took 9.4 µs per call as methods, 50 times a second).
        """
        g = self._grid_us
        self._kept = kept  # a flush before the first call closes these readings' batches too
        # The shared block's views are read from self at each call: close() must be able to drop them.
        self._plan = None if self._closed else self._truth_plan(vehicle, u_channels)
        nxt = self._next_us
        state_p, act_p = self._state_period_us, self._period_us["actuators"]
        k_state = self._k["state"]
        other_next = -1  # the batch, status or clock, whichever is due first (self._timer_other)

        def due(_sim: Any) -> int:
            nonlocal other_next
            t_us = vehicle.t_us
            if t_us >= self._state_next_us or t_us >= nxt["actuators"]:
                self._timer_truth(t_us, vehicle, u_channels, k_state)
            if t_us >= other_next:
                other_next = self._timer_other(t_us, kept, status, clock)
            return (t_us // g + 1) * g if g else t_us + 1

        if self._plan is None or state_p != act_p or not state_p or not g:
            return due
        # The default rates (state and commands both at 50 Hz, each row holding both): the due step
        # inlined, 40 of its 50 calls a second have nothing else to do (~1.5 µs less per call than
        # through _timer_truth). A closed mirror has no plan.
        rows_of = len(self._plan[1])

        def due_same_rate(_sim: Any) -> int:
            nonlocal other_next
            t_us = vehicle.t_us
            if t_us >= self._state_next_us:
                self._state_next_us = nxt["actuators"] = (t_us // state_p + 1) * state_p
                self.last_t_us = t_us
                plan = self._plan
                if plan is not None:
                    hdr = self._hdr
                    hdr[H_LAST_T] = t_us
                    n = hdr[k_state]
                    plan[0](plan[1][n % rows_of], t_us, 3)
                    hdr[k_state] = n + 1
            if t_us >= other_next:
                other_next = self._timer_other(t_us, kept, status, clock)
            return (t_us // g + 1) * g

        return due_same_rate

    def _timer_truth(self, t_us: int, vehicle: Any, u_channels: Any, k_state: int) -> None:
        """The state and/or commands due at t_us: one row of the vehicle's flat arrays and the commands."""
        bits = (1 if self._state_due(t_us) else 0) | (2 if self._take("actuators", t_us) else 0)
        if not bits or self._closed:
            return
        hdr = self._hdr
        plan = self._plan
        if plan is None:  # not a Vehicle, or commands that are not one float64 array
            if bits & 1:
                self._write_state(t_us, vehicle)
            if bits & 2:
                self._write_actuators(t_us, u_channels)
            return
        write, rows = plan
        n = hdr[k_state]
        write(rows[n % len(rows)], t_us, bits)
        hdr[k_state] = n + 1

    def _timer_other(self, t_us: int, kept: list | None, status: Callable[[], Mapping[str, Any]] | None,
                     clock: Callable[[], Mapping[str, Any]] | None) -> int:
        """The sensor batch, status and clock due at t_us, a release if one is due; when the first of
        them is due next."""
        nxt = self._next_us
        if self._closed:  # closed while still attached: nothing more goes out, nothing piles up
            if kept:
                kept.clear()
        else:
            self._kept = kept
            if t_us >= self._batch_next_us:
                p = self._batch_period_us
                self._batch_next_us = (t_us // p + 1) * p if p else t_us + 1
                if t_us > self.last_t_us:
                    self._set_last_t(t_us)
                if self._tapes is not None:
                    self._tape_mark(t_us)
                elif kept:
                    self._kept_batches.append((t_us, kept[:]))
                    kept.clear()
            if status is not None and t_us >= nxt["status"]:
                self.publish_status(t_us, status())
            if clock is not None and t_us >= nxt["clock"]:
                self.publish_clock(t_us, clock())
            waiting = len(self._kept_batches) + len(self._tape_marks)
            if waiting and (waiting >= MAX_MARKS or time.perf_counter() - self._released_at >= self._burst_s):
                self._release()
        due = [self._batch_next_us]
        if status is not None:
            due.append(nxt["status"])
        if clock is not None:
            due.append(nxt["clock"])
        return min(due)

    def _close_batches(self) -> None:
        """The readings kept since the timer's last call (or the tapes' rows since) and the samples
        handed in go into final batches."""
        kept = self._kept
        if self._tapes is not None:
            self._tape_mark(self.last_t_us)
        elif kept:
            self._kept_batches.append((self.last_t_us, kept[:]))
            kept.clear()
        self._release()
        self._batch(self.last_t_us)
        self._release()

    def publish_actuators(self, t_us: int, u_channels: Any) -> bool:
        if not self._take("actuators", t_us):
            return False
        if not self._closed:
            self._write_actuators(t_us, u_channels)
        return True

    def _write_actuators(self, t_us: int, u_channels: Any) -> None:
        n = len(u_channels)
        if 2 + n > WIDTH["actuators"]:
            self._drop("actuators",
                       f"warning: Zenoh mirror: {n} actuator channels do not fit the ring; dropped")
            return
        i = self._slot("actuators")
        mv = self._mv
        mv[i] = float(self._layout_id(("actuators", n), "actuators", ("floats", "u_channels", n)))
        mv[i + 1] = t_us
        try:
            mv[i + 2:i + 2 + n] = u_channels  # a float64 array: one buffer copy
        except (TypeError, ValueError, BufferError):
            _put_floats(mv, i + 2, u_channels, n)
        self._commit("actuators")

    def publish_status(self, t_us: int, status: Mapping[str, Any]) -> bool:
        """armed, mode, mission_item, battery_voltage_V, battery_current_A, battery_remaining_pct."""
        if not self._take("status", t_us):
            return False
        keys = tuple(status)
        if keys != self._status_keys:  # checked once per set of keys, not at every message
            self._status_keys = keys
            self._check_fields("status", ("t_us", *keys))
        self._record("status", t_us, status)
        return True

    def publish_clock(self, t_us: int, clock: Mapping[str, Any]) -> bool:
        """wall_time_s, real_time_factor, steps, links; the child adds its counters when it encodes."""
        if not self._take("clock", t_us):
            return False
        self._set_last_t(t_us)
        keys = tuple(clock)
        if keys != self._clock_keys:  # checked once per set of keys, as the status's
            self._clock_keys = keys
            self._check_fields("clock", ("t_us", *keys, "zenoh_published", "zenoh_dropped"))
        self._record("clock", t_us, clock)
        return True

    def _record(self, ring: str, t_us: int, record: Mapping[str, Any]) -> None:
        """A status/clock dict flattened to (path, kind) leaves; strings become ids (10 Hz, ~5 µs)."""
        if self._closed:
            return
        # A flat record of plain values (the status at 10 Hz): its layout is known from the keys and
        # the value types, and one generated call converts it (~2 µs on the loop against ~10 µs).
        sig = (ring, tuple(record), tuple(map(type, record.values())))
        flat = self._flat_records.get(sig)
        if flat is None and all(t in _FLAT_KINDS for t in sig[2]):
            flat = self._flat_records[sig] = self._flat_converter(ring, sig[1], sig[2])
        if flat is not None:
            k = self._k[ring]
            n = self._hdr[k]
            flat(self._mv[self._offsets[ring] + (n % self._ring_rows[ring]) * WIDTH[ring]:], record,
                 self._string_id, t_us)
            self._hdr[k] = n + 1
            return
        paths: list[tuple[tuple[str, ...], int]] = []
        values: list[float] = []
        try:
            self._flatten(record, (), paths, values)
        except TypeError as exc:
            self._drop(f"record:{ring}",
                       f"warning: Zenoh mirror: cannot copy a {ring} message ({exc}); dropped")
            return
        if 2 + len(values) > WIDTH[ring]:
            self._drop(f"record:{ring}", f"warning: Zenoh mirror: a {ring} message has {len(values)} fields, "
                                         f"the ring {WIDTH[ring] - 2}; dropped")
            return
        key = (ring, tuple(paths))
        lid = self._layout_id(key, ring, ("record", tuple(paths)))
        self._write_record(ring, float(lid), t_us, values)

    def _write_record(self, ring: str, lid: float, t_us: int, values: Sequence[float]) -> None:
        i = self._slot(ring)
        mv = self._mv
        mv[i] = lid
        mv[i + 1] = t_us
        mv[i + 2:i + 2 + len(values)] = array.array("d", values)
        self._commit(ring)

    def _flat_converter(self, ring: str, keys: tuple[str, ...],
                        types_: tuple[type, ...]) -> Callable[..., None] | None:
        """``(row, record, string_id, t_us)`` writing a flat record of these keys and value types into a
        float64 memoryview (layout id, t_us, the values; ~0.3 µs against ~1.5 µs through a list and a
        numpy row), with the same layout as :meth:`_flatten` gives it; None if it does not fit the ring."""
        if 2 + len(keys) > WIDTH[ring] or not all(isinstance(k, str) for k in keys):
            return None
        paths = tuple(((k,), _FLAT_KINDS[t]) for k, t in zip(keys, types_, strict=True))
        lid = float(self._layout_id((ring, paths), ring, ("record", paths)))
        conv = {K_NULL: "0.0", K_BOOL: "d[{k}]", K_INT: "d[{k}]", K_FLOAT: "d[{k}]", K_STR: "sid(d[{k}])"}
        lines = [f"    r[0] = {lid!r}; r[1] = t"]
        lines += [f"    r[{2 + i}] = " + conv[kind].format(k=repr(path[0]))
                  for i, (path, kind) in enumerate(paths)]
        env: dict[str, Any] = {}
        # The source holds only the keys' reprs and fixed templates.
        exec("def write(r, d, sid, t):\n" + "\n".join(lines), env)  # noqa: S102
        return env["write"]

    def _flatten(self, d: Mapping[str, Any], prefix: tuple[str, ...], paths: list, values: list) -> None:
        for name, v in d.items():
            path = (*prefix, str(name))
            if type(v) is dict or isinstance(v, Mapping):  # the type test first: an ABC check is ~1 µs
                if v:
                    self._flatten(v, path, paths, values)
                    continue
                kind, x = K_EMPTY, 0.0
            elif v is None:
                kind, x = K_NULL, 0.0
            elif isinstance(v, bool):
                kind, x = K_BOOL, float(v)
            elif isinstance(v, int):
                kind, x = K_INT, float(v)
            elif isinstance(v, float):
                kind, x = K_FLOAT, v
            elif isinstance(v, str):
                kind, x = K_STR, float(self._string_id(v))
            elif hasattr(v, "item") and getattr(v, "ndim", 1) == 0:  # numpy scalars
                self._flatten({name: v.item()}, prefix, paths, values)
                continue
            else:
                raise TypeError(f"{'.'.join(path)} is a {type(v).__name__}")
            paths.append((path, kind))
            values.append(x)

    # Housekeeping ------------------------------------------------------------------------------------

    @property
    def published(self) -> int:
        return self._final[0] if self._final is not None else int(self._hdr[H_PUBLISHED])

    @property
    def dropped(self) -> int:
        child = self._final[1] if self._final is not None else int(self._hdr[H_DROPPED])
        return child + self._own_dropped

    def flush(self, timeout_s: float = 10.0, *, wait: bool = True) -> int:
        """Close the sensor batches and wait until the child has published every row; how many went out.

        ``wait=False`` only hands the rows over (the loop's share of a flush) and returns 0: the child
        publishes them on its own core, as it does the rows of every burst."""
        if self._closed:
            return 0
        self._close_batches()
        if not wait:
            return 0
        before = self.published
        if self._send(("flush",)):
            self._recv(timeout_s, "flushed")
        return self.published - before

    def wait_for_subscribers(self, timeout_s: float, name: str = "state") -> bool:
        """Block (outside the loop) until a subscriber matches ``name``'s key, or the timeout."""
        if self._closed or not self._send(("wait", name, float(timeout_s))):
            return False
        reply = self._recv(timeout_s + 5.0, "waited")
        return bool(reply and reply[1])

    def close(self, timeout_s: float = 2.0) -> None:
        """Flush, let the child close its session and exit; terminate, then kill it by PID if it hangs."""
        if self._closed:
            return
        self._close_batches()
        self._closed = True
        self._stop(timeout_s)

    def _stop(self, timeout_s: float) -> None:
        self._closed = True
        deadline = time.monotonic() + timeout_s
        if self._send(("close",)):
            reply = self._recv(timeout_s, "closed")
            if reply is not None:
                self._final = (int(reply[1]), int(reply[2]))
        if self._final is None:
            self._final = (int(self._hdr[H_PUBLISHED]), int(self._hdr[H_DROPPED]))
        self._proc.join(max(0.1, deadline - time.monotonic()))
        if self._proc.is_alive():
            self._proc.terminate()  # SIGTERM to this PID
            self._proc.join(1.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        self._conn.close()
        self._release_shm()

    def _release_shm(self) -> None:
        hdr, mv = self._hdr, self._mv
        self._rings = {}  # numpy views of the block: the mapping cannot close while they exist
        self._plan = None
        self._state_rows = {}
        self._last_plan = None
        # Keep counters readable after close (closures may still hold the views): small plain copies.
        self._hdr = memoryview(bytearray(HEADER_SLOTS * 8)).cast("q")
        self._mv = memoryview(bytearray(8 * WIDTH["state"])).cast("d")
        for view in (hdr, mv):
            view.release()
        try:
            self._shm.close()
        except BufferError:  # a generated writer still references a view: the mapping goes with it
            pass
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> ProcessMirror:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _not_started(log: Callable[[str], None], why: str, fallback: Callable[[], Any] | None) -> Any:
    if fallback is None:
        log(f"warning: Zenoh mirror off ({why})")
        return None
    log(f"warning: Zenoh mirror: {why}; publishing from the simulation loop instead")
    return fallback()


def _joined(arrays: Sequence[Any]) -> list[Any]:
    """``arrays`` (plain float64, in row order) with each run of neighbours in one buffer (views of one
    base array, each ending where the next begins: Vehicle's x, aux, inp) as one view: one slice copy
    moves them (~0.25 µs on the loop per copy saved)."""
    out = [arrays[0]]
    for a in arrays[1:]:
        last = out[-1]
        base = last.base if last.base is not None else last
        if a.base is base and _plain(base) and last.ctypes.data + last.nbytes == a.ctypes.data:
            start = (last.ctypes.data - base.ctypes.data) // 8
            out[-1] = base[start:start + last.size + a.size]
        else:
            out.append(a)
    return out


def _plain(a: Any) -> bool:
    """A 1-D C-contiguous float64 numpy array (one buffer copy moves it)."""
    import numpy as np

    return isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1 and a.flags.c_contiguous


def _put_floats(mv: memoryview, j: int, value: Any, width: int) -> None:
    vals = M._copy(value)
    if len(vals) != width:
        raise ValueError(f"expected {width} values, got {len(vals)}")
    for k, x in enumerate(vals):
        mv[j + k] = x


def _voltage_values(mv: memoryview, j: int, v: Any, n: int) -> None:
    """_TruthReader.read's voltage fallback: a flag (0: null) then n values."""
    volt = getattr(v, "voltage_V", None)
    if volt is None and getattr(v, "level", None) == "full":
        volt = v.inp[: v.n]
    if volt is None:
        mv[j] = 0.0
        return
    mv[j] = 1.0
    _put_floats(mv, j + 1, volt, n)


# Child side -----------------------------------------------------------------------------------------


def _attach(name: str, size: int) -> Any:
    """Map the parent's block without registering it with the resource tracker (the parent owns it)."""
    import _posixshmem
    import mmap

    fd = _posixshmem.shm_open("/" + name, os.O_RDWR, mode=0o600)
    try:
        return mmap.mmap(fd, size)
    finally:
        os.close(fd)


def child_main(conn: Any, shm_name: str, size: int, rows: int, options_kw: dict, info: dict,
               home: Any, geodetic: M.GeodeticFn | None, parent_pid: int) -> None:
    """The publisher process: open the session, report, then poll the rings until told to stop."""
    import signal

    # Ctrl-C reaches the whole process group: the simulator handles it and closes the mirror, which
    # drains this process first; dying here at once would lose the last messages.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        options = M.ZenohOptions(**options_kw)
        buf = _attach(shm_name, size)
    except Exception as exc:  # noqa: BLE001
        conn.send(("failed", "shm", f"could not map the shared rings: {M.first_line(exc)}"))
        return
    try:
        import zenoh

        cfg = M.session_config(zenoh, listen=options.listen_endpoints, connect=options.connect,
                               config_file=options.config_file,
                               tx_batches=CHILD_TX_BATCHES, wait_before_drop_us=CHILD_WAIT_BEFORE_DROP_US)
        session = zenoh.open(cfg)
    except Exception as exc:  # noqa: BLE001 — reported to the parent, which prints the one warning
        conn.send(("failed", "session", M.first_line(exc)))
        return
    try:
        pub = _Publisher(conn, buf, rows, session, zenoh, options, info, home, geodetic)
    except Exception as exc:  # noqa: BLE001
        M.close_session(session, 2.0)
        conn.send(("failed", "declare",
                   f"declaring mavsitl/{options.vehicle_name}/... failed: {M.first_line(exc)}"))
        return
    conn.send(("ready",))
    try:
        pub.run(parent_pid)
    finally:
        pub.shutdown()


class _Publisher:
    """The child's state: layouts, pending sensor rows, the Zenoh publishers."""

    def __init__(self, conn: Any, buf: Any, rows: int, session: Any, zenoh: Any, options: M.ZenohOptions,
                 info: dict, home: Any, geodetic: M.GeodeticFn | None) -> None:
        import numpy as np

        self.np = np
        self.conn = conn
        self.buf = buf
        self.rows = rows
        self.session = session
        self.options = options
        self.vehicle = options.vehicle_name
        self.hdr, self.mv = _views(buf)
        offsets, _ = _ring_offsets(rows)
        self.caps = {name: ring_rows(name, rows) for name in RINGS}
        self.rings = _ring_arrays(buf, rows)
        self.read = dict.fromkeys(RINGS, 0)
        self.encode = M._encoder()
        self.geodetic = geodetic if geodetic is not None or home is None else M.geodetic_of(home)
        self.layouts: dict[int, tuple[str, Any]] = {}
        self.strings: dict[int, str] = {}
        self.pending: dict[str, list[tuple[int, dict]]] = {k: [] for k in SENSORS}
        self.published = 0
        self.dropped = 0
        self.warned: set[str] = set()
        self.requests: list[tuple] = []
        self.stop = False
        self.closing = False
        enc = zenoh.Encoding.APPLICATION_JSON
        self.enc = enc
        self.pubs = {k.name: session.declare_publisher(S.key_expr(self.vehicle, k.suffix), encoding=enc,
                                                       congestion_control=zenoh.CongestionControl.DROP)
                     for k in S.KEYS if not k.queryable}
        self.info_key = S.key_expr(self.vehicle, "info")
        self.info = M.full_info(options, info)
        self.queryable = session.declare_queryable(self.info_key, self._answer_info)

    def warn_once(self, what: str, msg: str) -> None:
        if what not in self.warned:
            self.warned.add(what)
            print(msg, file=sys.stderr, flush=True)

    def _answer_info(self, query: Any) -> None:
        payload = self.encode({"t_us": int(self.hdr[H_LAST_T]), **self.info})
        try:
            query.reply(self.info_key, payload, encoding=self.enc)
        except Exception as exc:  # noqa: BLE001
            self.warn_once("info", f"warning: Zenoh info reply failed: {M.first_line(exc)}")

    # Control ------------------------------------------------------------------------------------------

    def handle(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "layout":
            _, lid, ring, spec = msg
            self.layouts[lid] = (ring, self._decoder(spec))
        elif kind == "string":
            self.strings[msg[1]] = msg[2]
        else:
            self.requests.append(msg)

    def drain_pipe(self, timeout_s: float = 0.0) -> None:
        """Handle every control message waiting (EOF: the parent is gone)."""
        try:
            if not self.conn.poll(timeout_s):
                return
            while True:
                self.handle(self.conn.recv())
                if not self.conn.poll(0):
                    return
        except (EOFError, OSError):
            self.stop = True

    def layout(self, lid: int) -> tuple[str, Any] | None:
        got = self.layouts.get(lid)
        if got is None:  # sent before the row was committed: it is in the pipe now
            self.drain_pipe(1.0)
            got = self.layouts.get(lid)
        return got

    def run(self, parent_pid: int) -> None:
        poll_s = self.options.poll_interval_s
        while not self.stop:
            self.drain_pipe(poll_s)
            self.poll()
            for req in self._take_requests():
                self.poll()  # everything the parent wrote before asking
                self.answer(req)
            if os.getppid() != parent_pid:
                self.stop = True

    def _take_requests(self) -> list[tuple]:
        reqs, self.requests = self.requests, []
        return reqs

    def answer(self, req: tuple) -> None:
        kind = req[0]
        if kind == "flush":
            self.conn.send(("flushed", self.published))
        elif kind == "wait":
            _, name, timeout_s = req
            deadline = time.monotonic() + timeout_s
            ok = False
            while time.monotonic() < deadline:
                if self.pubs[name].matching_status.matching:
                    ok = True
                    break
                time.sleep(0.01)
            self.conn.send(("waited", ok))
        elif kind == "close":
            self.stop = True
            self.closing = True

    def shutdown(self) -> None:
        with_reply = self.closing
        self.poll()
        M.close_session(self.session, 2.0)
        self.counters()
        if with_reply:
            try:
                self.conn.send(("closed", self.published, self.dropped))
            except (OSError, ValueError):
                pass

    def counters(self) -> None:
        self.hdr[H_PUBLISHED] = self.published
        self.hdr[H_DROPPED] = self.dropped

    # Rings --------------------------------------------------------------------------------------------

    def take(self, ring: str) -> tuple[int, list[list[float]]]:
        """The rows of ``ring`` committed since the last call (index of the first, rows as lists)."""
        k = RINGS.index(ring)
        w = int(self.hdr[k])
        r = self.read[ring]
        cap = self.caps[ring]
        if w - r > cap:
            self.dropped += w - r - cap
            r = w - cap
        if w == r:
            return r, []
        a = self.rings[ring]
        i, m = r % cap, w - r
        block = a[i:i + m].tolist() if i + m <= cap else a[i:].tolist() + a[:i + m - cap].tolist()
        w2 = int(self.hdr[k])  # rows below w2 - cap may have been overwritten while being copied
        lost = min(w, w2 - cap) - r
        if lost > 0:
            self.dropped += lost
            block = block[lost:]
            r += lost
        self.read[ring] = w
        return r, block

    def poll(self) -> None:
        self.drain_pipe()
        marks = self.take("marks")[1]  # first: a mark never refers to rows not yet committed
        for kind in SENSORS:
            first, block = self.take(kind)
            pend = self.pending[kind]
            for n, row in enumerate(block, first):
                d = self.decode(kind, row)
                if d is not None:
                    pend.append((n, d))
        for mark in marks:
            for c, kind in enumerate(SENSORS):
                upto = int(mark[2 + c])
                pend = self.pending[kind]
                k = 0
                while k < len(pend) and pend[k][0] < upto:
                    k += 1
                if k:
                    samples = [d for _, d in pend[:k]]
                    del pend[:k]
                    self.put(kind, {"t_us": samples[-1]["t_us"], "samples": samples})
        for name in ("state", "actuators", "status", "clock"):
            for row in self.take(name)[1]:
                d = self.decode(name, row)
                if d is None:
                    continue
                if isinstance(d, list):  # a truth row: its state and/or actuators message
                    for key, payload in d:
                        self.put(key, payload)
                    continue
                if name == "clock":  # this process's counters, as of now
                    d["zenoh_published"] = self.published
                    d["zenoh_dropped"] = self.dropped + int(self.hdr[H_PARENT_DROPPED])
                self.put(name, d)
        self.counters()

    def put(self, name: str, payload: dict) -> None:
        try:
            data = self.encode(payload)
        except Exception as exc:  # noqa: BLE001
            self.dropped += 1
            self.warn_once(f"encode:{name}", f"warning: Zenoh mirror: cannot encode a {name} message "
                                             f"({M.first_line(exc)}); dropped")
            return
        try:
            self.pubs[name].put(data)
        except Exception:  # noqa: BLE001 — a closed session or transport error must not stop the child
            self.dropped += 1
            return
        self.published += 1

    def decode(self, ring: str, row: list[float]) -> dict | None:
        got = self.layout(int(row[0]))
        if got is None or got[0] != ring:
            self.dropped += 1
            self.warn_once(f"layout:{ring}",
                           f"warning: Zenoh mirror: a {ring} row of unknown layout; dropped")
            return None
        for attempt in (0, 1):
            try:
                return got[1](row)
            except KeyError:  # a string id sent just before the row: it is in the pipe now
                if attempt == 0:
                    self.drain_pipe(1.0)
                    continue
                exc_text = "unknown string id"
            except Exception as exc:  # noqa: BLE001 — one bad row must not end the publisher
                exc_text = M.first_line(exc)
            self.dropped += 1
            self.warn_once(f"decode:{ring}",
                           f"warning: Zenoh mirror: cannot decode a {ring} row ({exc_text}); dropped")
            return None
        return None

    def _decoder(self, spec: tuple) -> Callable[[list[float]], dict]:
        kind = spec[0]
        if kind == "sample":
            return self._sample_decoder(spec[1])
        if kind == "floats":
            _, name, n = spec
            return lambda r: {"t_us": int(r[1]), name: r[2:2 + n]}
        if kind == "record":
            return self._record_decoder(spec[1])
        if kind == "state":
            return self._state_decoder(*spec[1:])
        if kind == "truth":
            return self._truth_decoder(*spec[1:])
        raise ValueError(f"unknown layout {kind!r}")

    @staticmethod
    def _sample_decoder(fields: tuple) -> Callable[[list[float]], dict]:
        items = []
        for name, tag, j, width in fields:
            if tag == "i":
                items.append(f"{name!r}: int(r[{j}])")
            elif tag == "b":
                items.append(f"{name!r}: r[{j}] != 0.0")
            elif tag == "f":
                items.append(f"{name!r}: r[{j}]")
            elif tag == "I":
                items.append(f"{name!r}: [int(x) for x in r[{j}:{j + width}]]")
            else:
                items.append(f"{name!r}: r[{j}:{j + width}]")
        return eval(f"lambda r: {{{', '.join(items)}}}", {})  # noqa: S307 — identifiers and ints

    def _record_decoder(self, paths: tuple) -> Callable[[list[float]], dict]:
        strings = self.strings
        conv = {K_NULL: lambda x: None, K_BOOL: lambda x: x != 0.0, K_INT: int, K_FLOAT: float,
                K_STR: lambda x: strings[int(x)], K_EMPTY: lambda x: {}}
        leaves = [(path, conv[kind]) for path, kind in paths]

        def decode(r: list[float]) -> dict:
            out: dict[str, Any] = {"t_us": int(r[1])}
            for c, (path, f) in enumerate(leaves, 2):
                d = out
                for p in path[:-1]:
                    d = d.setdefault(p, {})
                d[path[-1]] = f(r[c])
            return out

        return decode

    def _geodetic(self, p_ned_m: Sequence[float]) -> tuple[Any, Any, Any]:
        if self.geodetic is not None:
            try:
                return self.geodetic(p_ned_m)
            except Exception as exc:  # noqa: BLE001
                self.warn_once("geodetic", f"warning: Zenoh mirror: geodetic position off "
                                           f"({M.first_line(exc)})")
                self.geodetic = None
        return None, None, None

    def _truth_decoder(self, fields: tuple, vmax: float | None,
                       u_cols: tuple[int, int]) -> Callable[[list[float]], list[tuple[str, dict]]]:
        """A truth row (ProcessMirror._capture_truth) → its state and/or actuators message."""
        items = []
        for name, a, b in fields:
            if not name.isidentifier():
                raise ValueError(f"truth field {name!r} is not an identifier")
            a, b = int(a), int(b)
            if name in ("on_ground", "crashed"):
                items.append(f"{name!r}: r[{a}] > 0.5")
            elif name == "power_W":
                items.append(f"{name!r}: r[{a}]")
            elif name == "voltage_V" and vmax is not None:
                vm = repr(float(vmax))  # the kernel's clamp, as _TruthReader applies it
                items.append(f"{name!r}: [(0.0 if u < 0.0 else {vm} if u > {vm} else u) for u in r[{a}:{b}]]")
            else:
                items.append(f"{name!r}: r[{a}:{b}]")
        if vmax is None:
            items.append("'voltage_V': None")
        build = eval(f"lambda r: {{{', '.join(items)}}}", {})  # noqa: S307 — identifiers and numbers
        u0, u1 = int(u_cols[0]), int(u_cols[1])

        def decode(r: list[float]) -> list[tuple[str, dict]]:
            t_us, bits, out = int(r[1]), int(r[2]), []
            if bits & 1:
                truth = build(r)
                out.append(("state", M.state_fields(t_us, truth, *self._geodetic(truth["p_ned_m"]))))
            if bits & 2:
                out.append(("actuators", {"t_us": t_us, "u_channels": r[u0:u1]}))
            return out

        return decode

    def _state_decoder(self, slices: tuple, bases: list, inp: tuple | None, n: int, vmax: float | None,
                       calls: tuple, volt: int | None) -> Callable[[list[float]], dict]:
        build = M.truth_builder(slices, n, vmax)

        def decode(r: list[float]) -> dict:
            truth = build([r[j:j + size] for j, size in bases], r[inp[0]:inp[0] + n] if inp else None)
            for name, j, width in calls:
                truth[name] = r[j:j + width]
            if volt is not None:
                truth["voltage_V"] = r[volt + 1:volt + 1 + n] if r[volt] else None
            truth["power_W"] = r[2]
            truth["on_ground"] = r[3] != 0.0
            truth["crashed"] = r[4] != 0.0
            return M.state_fields(int(r[1]), truth, *self._geodetic(truth["p_ned_m"]))

        return decode
