"""``.csv``: one row per log instant, a header with units; each sample stream in a sibling file.

``run.csv`` holds the engine's rows; ``run.imu.csv``, ``run.mag.csv``, ``run.baro.csv`` and
``run.gps.csv`` the sensors' samples at their own rates; ``run.meta.json`` the metadata (the JSON of
the .npz's ``metadata_json``: run, columns and their units and docs). The header names each value
``<column> [<unit>]``, a vector's components ``<column>.<k> [<unit>]`` (``p_ned_m.0 [m]`` is north),
so pandas, a spreadsheet or PlotJuggler read it as it is. Floats are written in Python's shortest
round-trip form (``float(text)`` gives back the very float64; NaN as ``nan``, infinities as ``inf``),
booleans as 0/1.

Rows are buffered in a structured chunk and written as one text block every ``flush_rows`` rows (1 s
at 50 Hz) — the formatting is done per chunk, not per row. A SIGKILL loses the rows of the current
chunk and may leave the last line cut short (the readers in mavsitl drop a last line with no newline).
``close()`` rewrites ``run.meta.json`` with ``"closed": true`` and the line count of every file, so a
reader tells a closed log from a killed run's, even one cut on a line boundary.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl.engine.logformats import StreamingWriter, sibling
from mavsitl.engine.recorder import LogSchema, write_atomically

__all__ = ["CsvLogWriter", "csv_header", "meta_path"]


def csv_header(schema: LogSchema) -> list[str]:
    out = []
    for c in schema.columns:
        if c.width:
            out.extend(f"{c.name}.{k} [{c.unit}]" for k in range(c.width))
        else:
            out.append(f"{c.name} [{c.unit}]")
    return out


def meta_path(path: Path) -> Path:
    return path.with_name(f"{path.stem}.meta.json")


class _CsvFile:
    def __init__(self, path: Path, schema: LogSchema, chunk: int) -> None:
        self.path = path
        self.schema = schema
        # Unbuffered: each chunk is one write() of its whole text, in the kernel when it returns.
        self.fh = open(path, "wb", buffering=0)
        self.fh.write((",".join(csv_header(schema)) + "\n").encode())
        self.buf = np.zeros(chunk, schema.row_dtype)
        self.i = 0
        self.n = 0

    def add(self, values: tuple) -> None:
        if self.i == len(self.buf):
            self.flush()
        self.buf[self.i] = values
        self.i += 1
        self.n += 1

    def add_block(self, columns: tuple, k: int) -> None:
        done = 0
        names = self.schema.names
        while done < k:
            if self.i == len(self.buf):
                self.flush()
            m = min(k - done, len(self.buf) - self.i)
            part = self.buf[self.i: self.i + m]
            for name, a in zip(names, columns, strict=True):
                part[name] = a[done: done + m]
            self.i += m
            self.n += m
            done += m

    def flush(self) -> None:
        if not self.i:
            return
        rows = self.buf[: self.i]
        k = self.i
        parts = []
        for c in self.schema.columns:
            a = rows[c.name]
            if c.dtype.kind == "b":
                a = a.astype(np.uint8)
            parts.append(a.reshape(k, -1).tolist())
        lines = []
        for i in range(k):
            vals: list = []
            for p in parts:
                vals += p[i]
            lines.append(",".join(map(str, vals)))  # str(float) is the shortest round-trip form
        data = ("\n".join(lines) + "\n").encode()
        view = memoryview(data)
        try:
            while view:
                view = view[self.fh.write(view):]
        except OSError as exc:
            exc.filename = str(self.path)  # which of the log's files (the rows', a sensor's)
            raise
        self.i = 0

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self.fh.close()


class CsvLogWriter(StreamingWriter):
    suffix = ".csv"
    batch_samples = True  # one file per stream: a batch after its rows changes no file's order

    def __init__(self, path: str | os.PathLike[str], schema: LogSchema,
                 metadata: Mapping[str, Any] | None = None, *,
                 streams: Mapping[str, LogSchema] | None = None, flush_rows: int = 50) -> None:
        super().__init__(path, schema, metadata, streams=streams, flush_rows=flush_rows)
        self.meta_path = meta_path(self.path)
        self.files: list[_CsvFile] = []
        try:
            self._rows = _CsvFile(self.path, schema, self._flush_rows)
            self.files.append(self._rows)
            self._streams = {}
            for name, s in self.streams.items():
                # A stream's chunk holds what arrives between two row flushes (IMU: 5 per row).
                f = _CsvFile(sibling(self.path, name, ".csv"), s, 8 * self._flush_rows)
                self._streams[name] = f
                self.files.append(f)
            self._write_meta()
        except OSError as exc:
            for f in self.files:
                f.fh.close()
            raise ValueError(f"log file {str(path)!r}: {exc.strerror or exc}") from None

    def _write_meta(self, closed: bool = False) -> None:
        text = self.metadata_text()
        if closed:
            # What tells a closed log from a killed run's (whose last chunk may end on a whole line):
            # the close says so, with the count of each file's lines for the reader to check.
            doc = json.loads(text)
            doc["closed"] = True
            doc["counts"] = {"rows": self._rows.n, **{k: f.n for k, f in self._streams.items()}}
            text = json.dumps(doc, ensure_ascii=False, allow_nan=False)
        write_atomically(self.meta_path, lambda fh: fh.write(text.encode()))

    def add(self, values: tuple) -> None:
        self._check_open("add")
        self._rows.add(values)
        self._row_added()

    def add_sample(self, stream: str, values: tuple) -> None:
        f = self._streams.get(stream)
        if f is None:
            super().add_sample(stream, values)
        self._check_open("add_sample")
        f.add(values)  # type: ignore[union-attr]
        self.sample_counts[stream] += 1

    def add_samples(self, stream: str, columns: tuple) -> None:
        f = self._streams.get(stream)
        if f is None:
            super().add_sample(stream, ())
        self._check_open("add_samples")
        if len(columns) != len(f.schema.columns):  # type: ignore[union-attr]
            raise ValueError(f"log file {str(self.path)!r}: stream {stream!r}: expected "
                             f"{len(f.schema.columns)} columns, got {len(columns)}")  # type: ignore[union-attr]
        k = len(columns[0])
        f.add_block(columns, k)  # type: ignore[union-attr]
        self.sample_counts[stream] += k

    def flush(self) -> None:
        for f in self.files:
            f.flush()

    def _finish(self) -> None:
        try:
            for f in self.files:
                f.flush()
        finally:
            for f in self.files:
                f.fh.close()
        # Only after every file is whole: "closed" is the reader's sign of a complete log.
        self._write_meta(closed=True)
