"""The run log as rows of a fixed schema: kept in memory in numpy chunks, or streamed to a file.

A :class:`LogSchema` names the columns (a scalar or a fixed-width vector each, with unit and doc) and
gives the numpy structured dtype of one row. Rows go in with ``add(values)``, the values in column
order (arrays or scalars; each is copied into the row, so the caller may reuse its arrays).

- :class:`MemoryLog` keeps the rows for a consumer that reads arrays at the end (a scenario's checks, a
  test): preallocated structured chunks, ``itemsize`` bytes per row and nothing per value.
- :class:`LogWriter` is what a file format implements: rows, the sample streams of other rates (the
  sensors; ``streams``), and MAVLink frames for the formats that keep them. :func:`open_log_writer`
  picks one by the file's extension (:data:`WRITERS`: ``.npz`` here, ``.csv``, ``.mcap`` and
  ``.tlog`` in :mod:`mavsitl.engine.logformats`). :class:`NpzLogWriter` (``.npz``) streams the rows to
  a spool ``<path>.partial.npy`` one chunk at a time, so memory stays flat however long the run, and
  writes the ``.npz`` at ``close()``.
- :func:`load_log` reads a ``.npz`` log, or the spool a killed run left behind; :func:`load_log_streams`
  its sample streams, :func:`load_log_metadata` its metadata.

Cost per row (17 columns as in SimLog with 4 rotors, 337 bytes; timeit with process_time, best of
15 x 20000, on a shared 2-core VM at load 5): ``MemoryLog.add`` 5.7 µs, ``NpzLogWriter.add`` 5.5 µs
(its chunk writes included), a bare ``chunk[i] = values`` 4.7 µs; medians 7-8 µs. Filling a record
view field by field (what a ``row()`` API would ask of the caller) measured 15.5 µs, so there is
none: ``chunk[i] = values`` converts the whole tuple in one C loop over the fields.
"""

from __future__ import annotations

import abc
import dataclasses
import glob
import json
import os
import struct
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any, ClassVar

import numpy as np

from mavsitl.config import ConfigError
from mavsitl.files import write_atomically

__all__ = [
    "WRITERS",
    "Column",
    "LogSchema",
    "Spool",
    "LogWriter",
    "MemoryLog",
    "NpzLogWriter",
    "check_log_path",
    "load_log",
    "load_log_metadata",
    "load_log_streams",
    "log_format",
    "check_log_file",
    "open_log_writer",
    "write_atomically",
]

METADATA_KEY = "metadata_json"
SPOOL_SUFFIX = ".partial.npy"
SPOOL_METADATA_SUFFIX = ".partial.json"
_FORMAT = "mavsitl-log"
_FORMAT_VERSION = 1
# A row count of up to 19 digits fits the spool's header, so rewriting the count never moves the data.
_MAX_ROWS = 2**63 - 1
# np.load refuses longer headers unless told (a guard against hostile files); ours are our own.
_MAX_HEADER_SIZE = 1 << 24
# The spool is read back in blocks of about this many bytes when the .npz is written: bounded memory.
_READ_BLOCK_BYTES = 1 << 21


class LogWriteError(OSError, ConfigError):
    """A log file could not be written (disk full, a quota, a file-size limit): names the log, the
    file that failed, why, and what the disk keeps. An OSError (errno kept) and a ConfigError, so the
    command line prints it as its one line wherever it surfaces, the engine's close included."""

    def __init__(self, message: str, exc: OSError) -> None:
        super().__init__(exc.errno, exc.strerror)
        self.message = message

    def __str__(self) -> str:
        return self.message


def _ignore(*_args: Any, **_kw: Any) -> None:
    return None


@dataclasses.dataclass(frozen=True, slots=True)
class Column:
    """One log column: a scalar per row (``width`` 0) or ``width`` values per row."""

    name: str
    width: int = 0
    unit: str = ""
    doc: str = ""
    dtype: np.dtype = np.dtype(np.float64)

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name.isidentifier()) or self.name == METADATA_KEY:
            raise ValueError(f"log column name: expected an identifier other than {METADATA_KEY!r}, "
                             f"got {self.name!r}")
        if isinstance(self.width, bool) or not isinstance(self.width, int | np.integer) or self.width < 0:
            raise ValueError(f"log column {self.name}: width: expected an int >= 0, got {self.width!r}")
        dt = np.dtype(self.dtype)
        # bool, int and float only: each has a .npy and a text form (the later .csv / .mcap writers).
        if dt.kind not in "biuf" or dt.shape or dt.names is not None:
            raise ValueError(f"log column {self.name}: dtype: expected bool, int or float, got {dt}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "dtype", dt)

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of one row's value: () or (width,)."""
        return (self.width,) if self.width else ()


@dataclasses.dataclass(frozen=True, slots=True, init=False)
class LogSchema:
    """Ordered columns; ``row_dtype`` is the structured dtype of one row (one field per column)."""

    columns: tuple[Column, ...]
    row_dtype: np.dtype = dataclasses.field(compare=False, repr=False)

    def __init__(self, columns: Iterable[Column]) -> None:
        cols = tuple(columns)
        if not cols:
            raise ValueError("log schema: expected at least one column")
        names = [c.name for c in cols]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"log schema: duplicate column names {dup}")
        object.__setattr__(self, "columns", cols)
        object.__setattr__(self, "row_dtype", np.dtype(
            [(c.name, c.dtype, c.shape) if c.width else (c.name, c.dtype) for c in cols]))

    @classmethod
    def from_fields(
        cls,
        datacls: Any,
        widths: Mapping[str, int],
        dtypes: Mapping[str, Any] | None = None,
    ) -> LogSchema:
        """A schema from a dataclass whose fields carry ``metadata={"unit": ..., "doc": ...}`` (SimLog):
        one column per field in field order, widths from ``widths`` (absent: 0), dtypes float64 unless
        ``dtypes`` says otherwise."""
        dtypes = dtypes or {}
        fields = dataclasses.fields(datacls)
        unknown = sorted((set(widths) | set(dtypes)) - {f.name for f in fields})
        if unknown:
            raise ValueError(f"log schema: {datacls.__name__} has no fields {unknown}")
        return cls(Column(f.name, int(widths.get(f.name, 0)), f.metadata.get("unit", ""),
                          f.metadata.get("doc", ""), np.dtype(dtypes.get(f.name, np.float64)))
                   for f in fields)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    def describe(self) -> dict[str, dict[str, Any]]:
        """Per column: unit, doc, width and dtype (the JSON a log file carries)."""
        return {c.name: {"unit": c.unit, "doc": c.doc, "width": c.width, "dtype": c.dtype.str}
                for c in self.columns}


def _empty_arrays(schema: LogSchema) -> dict[str, np.ndarray]:
    return {c.name: np.zeros((0, *c.shape), c.dtype) for c in schema.columns}


class MemoryLog:
    """The rows of a run in memory, for a consumer that reads arrays (``arrays()``) at the end.

    Rows live in preallocated structured chunks of ``chunk_rows`` rows, allocated as they are needed
    (the first at the first ``add``), so the log holds ``row_dtype.itemsize`` bytes per row plus less
    than one chunk, and nothing when no row was added.
    """

    def __init__(self, schema: LogSchema, chunk_rows: int = 1024) -> None:
        if int(chunk_rows) < 1:
            raise ValueError(f"chunk_rows: expected an int >= 1, got {chunk_rows!r}")
        self.schema = schema
        self._dtype = schema.row_dtype
        self._chunk_rows = int(chunk_rows)
        self._chunks: list[np.ndarray] = []
        self._buf: np.ndarray | None = None
        self._i = self._chunk_rows  # "the current chunk is full": the first add allocates one

    @property
    def n(self) -> int:
        return (len(self._chunks) - 1) * self._chunk_rows + self._i

    def add(self, values: tuple) -> None:
        """Append one row: ``values`` in column order (a tuple; arrays or scalars, copied)."""
        i = self._i
        if i == self._chunk_rows:
            # np.zeros is calloc: the kernel backs a fresh chunk's pages as rows are written, not before.
            self._buf = np.zeros(self._chunk_rows, self._dtype)
            self._chunks.append(self._buf)
            self._i = i = 0
        self._buf[i] = values  # type: ignore[index]
        self._i = i + 1

    def close(self) -> None:
        """Nothing to release; here so that a MemoryLog and a LogWriter take the same calls."""

    def arrays(self) -> dict[str, np.ndarray]:
        """Column name -> contiguous array of shape (n,) or (n, width). Each call copies the rows."""
        if not self._chunks:
            return _empty_arrays(self.schema)
        parts = [*self._chunks[:-1], self._chunks[-1][: self._i]]
        return {name: np.concatenate([p[name] for p in parts]) for name in self.schema.names}


class LogWriter(abc.ABC):
    """A log file format: rows in (``add``), sensor samples in (``add_sample``), MAVLink frames in
    (``add_frame``), a whole file out at ``close()``.

    ``streams`` (name -> LogSchema) are the sample streams besides the rows, each at its own rate
    (the sensors: ``imu``, ``mag``, ``baro``, ``gps``); every format keeps them. ``add_frame`` is for
    MAVLink frames the vehicle sent: only the formats with ``takes_frames`` keep them (.tlog), the
    others drop them (their rows hold the same state in SI units).

    The constructor validates the path, so a bad ``--log`` fails before the simulation starts (a
    ValueError naming the path). ``close()`` is idempotent; as a context manager the writer closes
    on exceptions too. ``end_metadata(**kw)`` adds what is only known at the end (touchdowns, the
    run's outcome) to the metadata the file carries, before ``close()``. Implementations are picked
    by :func:`open_log_writer` from ``suffix``.
    """

    suffix: ClassVar[str]
    takes_frames: ClassVar[bool] = False
    # True: samples may come in batches (``add_samples``) after the rows of their time, pulled from
    # the sources (``add_sample_source``) before each flush; False (.tlog, one stream in time order):
    # each sample must come by ``add_sample`` as it happens.
    batch_samples: ClassVar[bool] = False
    _sources: tuple[Callable[[], None], ...] = ()
    path: Path
    schema: LogSchema
    streams: dict[str, LogSchema]
    metadata: dict[str, Any]

    @property
    @abc.abstractmethod
    def n(self) -> int:
        """Rows added so far."""

    @property
    @abc.abstractmethod
    def closed(self) -> bool:
        """Whether close() ran."""

    @abc.abstractmethod
    def add(self, values: tuple) -> None:
        """Append one row, ``values`` in column order (arrays or scalars)."""

    def add_sample(self, stream: str, values: tuple) -> None:
        """Append one sample of ``stream`` (values in its schema's column order)."""
        raise ValueError(f"log file {str(self.path)!r}: no stream {stream!r} (declared: "
                         f"{sorted(self.streams) or 'none'})")

    def add_samples(self, stream: str, columns: tuple) -> None:
        """Append ``k`` samples of ``stream`` at once: ``columns`` in its schema's column order, each
        an array of shape (k,) or (k, width)."""
        for values in zip(*columns, strict=True):
            self.add_sample(stream, values)

    def add_sample_source(self, drain: Callable[[], None]) -> None:
        """``drain()`` hands over (``add_samples``) what its producer buffered; the writer calls it
        before every flush and at close, so buffered samples reach the disk with the rows of their
        second (for the writers with ``batch_samples``)."""
        self._sources = (*self._sources, drain)

    def _pull(self) -> None:
        for drain in self._sources:
            drain()

    # Set by the first failed write; the writer then takes every call and does nothing, and never
    # becomes ``closed`` (the file is not whole): the user hears of it once, from that first write.
    error: LogWriteError | None = None

    def _write_failed(self, exc: OSError, file: Any = None, kept: str = "") -> LogWriteError:
        """The LogWriteError of a failed write (raise it); the writer is dead from now on."""
        if isinstance(exc, LogWriteError):
            return exc
        name = str(file or exc.filename or self.path)
        why = exc.strerror or str(exc)
        err = LogWriteError(f"log file {str(self.path)!r}: cannot write {name!r}: {why}"
                            + (f"; {kept}" if kept else ""), exc)
        self.error = err
        for method in ("add", "add_sample", "add_samples", "add_frame", "end_metadata", "flush"):
            setattr(self, method, _ignore)
        self._sources = ()
        return err

    def add_frame(self, t_us: int, frame: bytes) -> None:  # noqa: B027 — a no-op by default, on purpose
        """A MAVLink frame the vehicle sent at simulated ``t_us`` (kept by the formats that hold frames)."""

    def end_metadata(self, **metadata: Any) -> None:
        """Add ``metadata`` to what the file says of its run (written at close)."""
        json.dumps(metadata, default=_json_default, allow_nan=False)  # refuse now, not at close
        self.metadata.update(metadata)

    @abc.abstractmethod
    def close(self) -> None:
        """Write the file whole; later calls do nothing."""

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_log_path(path: str | os.PathLike[str], suffix: str) -> Path:
    """``path`` as a Path, or a ValueError naming it: the extension is ``suffix``, it is not a
    directory, its directory exists and is writable."""
    p = Path(path)
    if p.suffix.lower() != suffix:
        raise ValueError(f"log file {str(path)!r}: expected a name ending in {suffix}, got "
                         f"{p.suffix or 'no extension'}")
    if p.is_dir():
        raise ValueError(f"log file {str(path)!r}: is a directory")
    parent = p.parent
    if not parent.exists():
        raise ValueError(f"log file {str(path)!r}: directory {str(parent)!r} does not exist")
    if not parent.is_dir():
        raise ValueError(f"log file {str(path)!r}: {str(parent)!r} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"log file {str(path)!r}: directory {str(parent)!r} is not writable")
    return p


def _json_default(obj: Any) -> Any:
    # numpy scalars and arrays are the usual non-JSON values in run metadata (a seed, a home position).
    if isinstance(obj, np.generic | np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"log metadata: {type(obj).__name__} is not JSON-serializable: {obj!r}")


def _metadata_text(schema: LogSchema, metadata: Mapping[str, Any] | None,
                   streams: Mapping[str, LogSchema] | None = None) -> str:
    doc: dict[str, Any] = {"format": _FORMAT, "version": _FORMAT_VERSION, "metadata": dict(metadata or {}),
                           "columns": schema.describe()}
    if streams:
        doc["streams"] = {name: s.describe() for name, s in streams.items()}
    # allow_nan=False: the text is JSON any reader takes, not Python's NaN extension.
    return json.dumps(doc, default=_json_default, allow_nan=False, ensure_ascii=False)


def _check_streams(path: Any, schema: LogSchema, streams: Mapping[str, LogSchema] | None
                   ) -> dict[str, LogSchema]:
    out = dict(streams or {})
    for name, s in out.items():
        # A stream's arrays are named "<stream>.<column>" beside the rows' columns: no clash possible
        # when the stream name is an identifier.
        if not (isinstance(name, str) and name.isidentifier()) or not isinstance(s, LogSchema):
            raise ValueError(f"log file {str(path)!r}: stream {name!r}: expected an identifier and a "
                             "LogSchema")
    return out


def _npy_header(dtype: np.dtype, shape: tuple[int, ...], room: int = 0, descr: Any = None) -> bytes:
    """A .npy version 1.0 (or 2.0, for a longer header) header, at least ``room`` bytes long and padded
    to 64 bytes (the alignment numpy writes). ``descr``: ``dtype_to_descr(dtype)`` if the caller has
    it (~80 µs for a structured dtype: a spool rewrites its header every chunk)."""
    if descr is None:
        descr = np.lib.format.dtype_to_descr(dtype)
    text = repr({"descr": descr, "fortran_order": False, "shape": shape})
    body = len(text) + 1  # the header ends in a newline
    version, fmt = ((1, 0), "<H") if body + 64 <= 0xFFFF else ((2, 0), "<I")
    prefix = len(np.lib.format.MAGIC_PREFIX) + 2 + struct.calcsize(fmt)
    total = max(room, -(-(prefix + body) // 64) * 64)
    hlen = total - prefix
    return (np.lib.format.MAGIC_PREFIX + bytes(version) + struct.pack(fmt, hlen)
            + text.encode("latin1").ljust(hlen - 1) + b"\n")


def _pwrite_all(fd: int, data: Any, offset: int) -> None:
    view = memoryview(data).cast("B")
    while view:
        k = os.pwrite(fd, view, offset)
        view, offset = view[k:], offset + k


class Spool:
    """Rows of one schema streamed to a ``.npy`` file chunk by chunk (see :class:`NpzLogWriter`).

    The file is a valid ``.npy`` of ``dtype`` at every moment: after each chunk of ``chunk_rows`` rows
    the chunk goes to the end of the data and then the row count in the header is rewritten in place
    (the header has room for any count, so the data never moves). Both are ``pwrite`` calls on an
    unbuffered file, so the bytes are in the kernel when ``add`` returns.
    """

    def __init__(self, path: Path, dtype: np.dtype, chunk_rows: int, owner: str) -> None:
        self.path = path
        self.dtype = dtype
        self.chunk_rows = int(chunk_rows)
        self._descr = np.lib.format.dtype_to_descr(dtype)
        self.header_len = len(_npy_header(dtype, (_MAX_ROWS,), descr=self._descr))
        self.flushed = 0  # rows in the file, as its header says
        self.i = 0  # rows in the buffer after those
        try:
            # Exclusive: a spool left by a killed run holds its rows, and a second run on the same path
            # would interleave its chunks with this one's.
            self.fh = open(path, "xb+", buffering=0)
        except FileExistsError:
            raise ValueError(f"log file {owner!r}: {str(path)!r} exists (a run still writing it, or one "
                             "that was killed: load_log reads it); remove it first") from None
        except OSError as e:
            raise ValueError(f"log file {owner!r}: cannot create {str(path)!r}: {e.strerror}") from None
        try:
            self._write_header()
        except BaseException:
            self.fh.close()
            path.unlink(missing_ok=True)
            raise
        self.buf = np.zeros(self.chunk_rows, dtype)

    @property
    def n(self) -> int:
        return self.flushed + self.i

    def add(self, values: tuple) -> None:
        if self.i == self.chunk_rows:  # the last flush failed (disk full?): try again first
            self.flush()
        self.buf[self.i] = values
        self.i += 1
        if self.i == self.chunk_rows:
            self.flush()

    def add_block(self, columns: Mapping[str, np.ndarray], k: int) -> None:
        """Append ``k`` rows given column by column (one numpy copy per column and chunk)."""
        done = 0
        while done < k:
            if self.i == self.chunk_rows:
                self.flush()
            m = min(k - done, self.chunk_rows - self.i)
            part = self.buf[self.i: self.i + m]
            for name, a in columns.items():
                part[name] = a[done: done + m]
            self.i += m
            done += m
        if self.i == self.chunk_rows:
            self.flush()

    def _write_header(self) -> None:
        header = _npy_header(self.dtype, (self.flushed,), self.header_len, self._descr)
        _pwrite_all(self.fh.fileno(), header, 0)

    def flush(self) -> None:
        if not self.i:
            return
        # Data before count: a kill between the two leaves uncounted bytes, never a count without data.
        offset = self.header_len + self.flushed * self.dtype.itemsize
        try:
            _pwrite_all(self.fh.fileno(), self.buf[: self.i].view(np.uint8), offset)
            self.flushed += self.i
            self.i = 0
            self._write_header()
        except OSError as exc:
            exc.filename = str(self.path)  # which spool: the rows' or a sensor's
            raise

    def blocks(self) -> Iterator[np.ndarray]:
        """The flushed rows, in blocks of about 2 MiB (one reused buffer: copy what you keep)."""
        rows = max(1, _READ_BLOCK_BYTES // self.dtype.itemsize)
        buf = np.empty(rows, self.dtype)
        raw = buf.view(np.uint8)
        fd, size = self.fh.fileno(), self.dtype.itemsize
        for start in range(0, self.flushed, rows):
            k = min(rows, self.flushed - start)
            view, offset = memoryview(raw)[: k * size], self.header_len + start * size
            while view:
                got = os.preadv(fd, [view], offset)
                if got == 0:
                    raise OSError(f"{self.path}: ends before its {self.flushed} rows")
                view, offset = view[got:], offset + got
            yield buf[:k]

    def close(self, *, remove: bool) -> None:
        self.fh.close()
        if remove:
            self.path.unlink(missing_ok=True)


class NpzLogWriter(LogWriter):
    """Streams rows to ``<path>.partial.npy`` chunk by chunk; writes ``path`` (.npz) at ``close()``.

    The spool is a valid ``.npy`` of ``schema.row_dtype`` (:class:`Spool`): ``np.load(spool)`` at any
    moment, also after a SIGKILL, gives every completed chunk (no fsync: a power cut may lose more).
    A run killed while writing a chunk leaves extra bytes after the counted rows, which readers ignore.
    Each sample stream has a spool of its own, ``<path>.partial.<stream>.npy``.

    ``<path>.partial.json`` holds the metadata from the start, for a spool that outlives its run.

    ``close()`` writes the last rows to the spools, then the ``.npz`` atomically (a temporary file in
    the same directory, then ``os.replace``): one array per column, shape (n,) or (n, width) in the
    column's dtype, one array ``<stream>.<column>`` per column of each stream, plus ``metadata_json``,
    a 0-d unicode array holding ``{"format", "version", "metadata": metadata, "columns": {name:
    {unit, doc, width, dtype}}, "streams": {stream: {column: {...}}}}``. Then it deletes the spools
    and the JSON. It reads a spool back one column at a time in blocks of about 2 MiB, so memory
    stays flat at the end too; that is one read of the spool per column (500k rows, 160 MiB: 1.5 s on
    this VM idle, 5 s at load 5). If writing the .npz fails, or the process is killed meanwhile, the
    spools stay, for :func:`load_log`.

    What a SIGKILL may lose at most: the rows of one chunk (``chunk_rows``, default 50: 1 s at the
    engine's 50 Hz) and what each stream gathered since (the streams are flushed with every row
    chunk, or at ``sample_chunk_rows`` samples, default 250, whichever comes first).
    """

    suffix = ".npz"
    batch_samples = True

    def __init__(
        self,
        path: str | os.PathLike[str],
        schema: LogSchema,
        metadata: Mapping[str, Any] | None = None,
        *,
        chunk_rows: int = 50,
        streams: Mapping[str, LogSchema] | None = None,
        sample_chunk_rows: int = 250,
    ) -> None:
        for name, v in (("chunk_rows", chunk_rows), ("sample_chunk_rows", sample_chunk_rows)):
            if int(v) < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {v!r}")
        self.path = check_log_path(path, self.suffix)
        self.schema = schema
        self.streams = _check_streams(path, schema, streams)
        self.metadata = dict(metadata or {})
        _metadata_text(schema, self.metadata, self.streams)  # not JSON: refused before any file
        self.spool_path = self.path.with_name(self.path.name + SPOOL_SUFFIX)
        self._meta_path = self.path.with_name(self.path.name + SPOOL_METADATA_SUFFIX)
        self._closed = False
        self._spool = Spool(self.spool_path, schema.row_dtype, int(chunk_rows), str(path))
        self._streams: dict[str, Spool] = {}
        try:
            for name, s in self.streams.items():
                self._streams[name] = Spool(_stream_spool(self.path, name), s.row_dtype,
                                            int(sample_chunk_rows), str(path))
            self._write_side_metadata()
        except BaseException:
            for sp in (self._spool, *self._streams.values()):
                sp.close(remove=True)
            raise

    @property
    def n(self) -> int:
        return self._spool.n

    @property
    def closed(self) -> bool:
        return self._closed

    def samples(self, stream: str) -> int:
        """Samples of ``stream`` added so far."""
        return self._streams[stream].n

    def add(self, values: tuple) -> None:
        if self._closed:
            raise ValueError(f"log file {str(self.path)!r}: add() after close()")
        spool = self._spool
        try:
            spool.add(values)
            if spool.i == 0:
                # The rows' chunk went to disk (1 s of them): the sensor streams with it, so a SIGKILL
                # costs every stream the same last second, not 25 s of a 10 Hz GPS.
                self._pull()
                for sp in self._streams.values():
                    sp.flush()
        except OSError as exc:
            raise self._npz_failed(exc) from None

    def _npz_failed(self, exc: OSError) -> LogWriteError:
        for sp in (self._spool, *self._streams.values()):
            sp.fh.close()
        return self._write_failed(exc, kept=f"its first {self._spool.flushed} rows stay in "
                                  f"{str(self.spool_path)!r} (mavsitl log reads it)")

    def add_sample(self, stream: str, values: tuple) -> None:
        sp = self._streams.get(stream)
        if sp is None or self._closed:
            if self._closed:
                raise ValueError(f"log file {str(self.path)!r}: add_sample() after close()")
            super().add_sample(stream, values)
        try:
            sp.add(values)  # type: ignore[union-attr]
        except OSError as exc:
            raise self._npz_failed(exc) from None

    def add_samples(self, stream: str, columns: tuple) -> None:
        sp = self._streams.get(stream)
        if sp is None or self._closed:
            if self._closed:
                raise ValueError(f"log file {str(self.path)!r}: add_samples() after close()")
            super().add_sample(stream, ())
        names = self.streams[stream].names
        if len(columns) != len(names):
            raise ValueError(f"log file {str(self.path)!r}: stream {stream!r}: expected {len(names)} "
                             f"columns, got {len(columns)}")
        k = len(columns[0])
        try:
            if k:
                sp.add_block(dict(zip(names, columns, strict=True)), k)  # type: ignore[union-attr]
        except OSError as exc:
            raise self._npz_failed(exc) from None

    def end_metadata(self, **metadata: Any) -> None:
        super().end_metadata(**metadata)
        if not self._closed:
            try:
                self._write_side_metadata()
            except OSError as exc:
                raise self._npz_failed(exc) from None

    def _write_side_metadata(self) -> None:
        text = _metadata_text(self.schema, self.metadata, self.streams)
        write_atomically(self._meta_path, lambda fh: fh.write(text.encode()))

    def close(self) -> None:
        if self._closed or self.error is not None:
            return
        spools = (self._spool, *self._streams.values())
        try:
            self._pull()
            for sp in spools:
                sp.flush()
            write_atomically(self.path, self._write_npz)
        except OSError as exc:
            if self.error is None:
                raise self._npz_failed(exc) from None
            return
        finally:
            for sp in spools:
                sp.fh.close()
        self._closed = True
        # Only now: until the .npz is in place the spools are the only copy of the rows.
        for sp in spools:
            sp.path.unlink(missing_ok=True)
        self._meta_path.unlink(missing_ok=True)

    def _write_npz(self, fh: IO[bytes]) -> None:
        # The layout np.savez writes (stored members "<name>.npy"), so np.load reads it as ever.
        text = _metadata_text(self.schema, self.metadata, self.streams)
        parts = [("", self.schema, self._spool)] + [
            (name + ".", self.streams[name], sp) for name, sp in self._streams.items()]
        with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for prefix, schema, sp in parts:
                for col in schema.columns:
                    with zf.open(prefix + col.name + ".npy", "w", force_zip64=True) as out:
                        out.write(_npy_header(col.dtype, (sp.flushed, *col.shape)))
                        for block in sp.blocks():
                            out.write(np.ascontiguousarray(block[col.name]))
            with zf.open(METADATA_KEY + ".npy", "w", force_zip64=True) as out:
                np.lib.format.write_array(out, np.array(text))


def _stream_spool(path: Path, stream: str) -> Path:
    return path.with_name(f"{path.name}.partial.{stream}.npy")


# Extension -> "module:class" of its writer, imported when a file of that kind is opened (the .mcap
# writer needs the mcap package; nothing is imported for a format nobody asked for).
WRITERS: dict[str, str] = {
    ".npz": "mavsitl.engine.recorder:NpzLogWriter",
    ".csv": "mavsitl.engine.logformats.csvlog:CsvLogWriter",
    ".mcap": "mavsitl.engine.logformats.mcaplog:McapLogWriter",
    ".tlog": "mavsitl.engine.logformats.tlog:TlogWriter",
}


def log_format(path: str | os.PathLike[str]) -> str:
    """``path``'s log extension (``.npz`` ...), or a ValueError naming the path and the supported ones."""
    suffix = Path(path).suffix.lower()
    if suffix not in WRITERS:
        raise ValueError(f"log file {str(path)!r}: unsupported extension {suffix or '(none)'} "
                         f"(supported: {', '.join(WRITERS)})")
    return suffix


def writer_class(suffix: str) -> type[LogWriter]:
    import importlib

    module, name = WRITERS[suffix].split(":")
    return getattr(importlib.import_module(module), name)


def check_log_file(path: str | os.PathLike[str]) -> Path:
    """``path`` as a Path if a log of its extension can be written there (see :func:`check_log_path`),
    else a ValueError naming it."""
    return check_log_path(path, log_format(path))


def open_log_writer(
    path: str | os.PathLike[str],
    schema: LogSchema,
    metadata: Mapping[str, Any] | None = None,
    **options: Any,
) -> LogWriter:
    """The writer for ``path``'s extension (``options`` go to it: ``streams`` for every format), or a
    ValueError naming the path and the supported extensions."""
    return writer_class(log_format(path))(path, schema, metadata, **options)


def _spool_of(path: Path) -> Path:
    return path.with_name(path.name + SPOOL_SUFFIX)


def _load_spool(p: Path) -> dict[str, np.ndarray]:
    rows = np.load(p, mmap_mode="r", max_header_size=_MAX_HEADER_SIZE)
    if rows.ndim != 1 or rows.dtype.names is None:
        raise ValueError(f"{str(p)!r}: not a log spool (expected a 1-d structured array, got "
                         f"shape {rows.shape} of {rows.dtype})")
    # Copies out of the mapping: contiguous columns, and the file is not held open by the result.
    out = {name: np.array(rows[name]) for name in rows.dtype.names}
    del rows
    return out


def load_log(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Column name -> array, from a ``.npz`` log (``metadata_json`` left out) or from a spool
    ``<log>.partial.npy`` (every chunk a killed run completed)."""
    p = Path(path)
    if p.name.endswith(SPOOL_SUFFIX):
        return _load_spool(p)
    if p.suffix.lower() != ".npz":
        raise ValueError(f"{str(path)!r}: expected a .npz log or a {SPOOL_SUFFIX} spool")
    if not p.exists() and _spool_of(p).exists():
        raise FileNotFoundError(f"{str(path)!r} does not exist; the run writing it did not finish: its "
                                f"rows so far are in {str(_spool_of(p))!r} (load_log reads it)")
    with np.load(p, allow_pickle=False, max_header_size=_MAX_HEADER_SIZE) as z:
        # The rows' columns only: a stream's arrays are "<stream>.<column>" (load_log_streams).
        return {k: z[k] for k in z.files if k != METADATA_KEY and "." not in k}


def load_log_streams(path: str | os.PathLike[str]) -> dict[str, dict[str, np.ndarray]]:
    """Stream name -> column name -> array, from a ``.npz`` log or from the spools a killed run left
    (``<log>.partial.<stream>.npy`` beside ``<log>.partial.npy``, given either name)."""
    p = Path(path)
    out: dict[str, dict[str, np.ndarray]] = {}
    if p.name.endswith(SPOOL_SUFFIX):
        base = p.with_name(p.name[: -len(SPOOL_SUFFIX)])
        for sp in sorted(p.parent.glob(glob.escape(base.name) + ".partial.*.npy")):
            stream = sp.name[len(base.name) + len(".partial."): -len(".npy")]
            if not stream.isidentifier():
                continue
            out[stream] = _load_spool(sp)
        return out
    with np.load(p, allow_pickle=False, max_header_size=_MAX_HEADER_SIZE) as z:
        for k in z.files:
            stream, dot, col = k.partition(".")
            if dot:
                out.setdefault(stream, {})[col] = z[k]
    return out


def load_log_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON a log carries: ``{"format", "version", "metadata", "columns": {name: {unit, doc, width,
    dtype}}}``, from a ``.npz`` or from the ``.partial.json`` beside a spool."""
    p = Path(path)
    if p.name.endswith(SPOOL_SUFFIX):
        side = p.with_name(p.name[: -len(SPOOL_SUFFIX)] + SPOOL_METADATA_SUFFIX)
        return json.loads(side.read_text(encoding="utf-8"))
    with np.load(p, allow_pickle=False, max_header_size=_MAX_HEADER_SIZE) as z:
        if METADATA_KEY not in z.files:
            raise ValueError(f"{str(path)!r}: no {METADATA_KEY} (a log written before the recorder)")
        return json.loads(str(z[METADATA_KEY][()]))

