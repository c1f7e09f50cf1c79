"""Log file formats beside the recorder's .npz: .csv, .mcap, .tlog (one module each, imported only
when a file of that kind is opened), the readers of every format (:mod:`.read`) and the summary and
conversion of ``mavsitl log`` (:mod:`.summary`).

Every writer takes the calls of :class:`mavsitl.engine.recorder.LogWriter` and streams: what it has
is in the file (in the kernel, no fsync) every ``flush_rows`` rows, 50 by default, 1 s of the
engine's 50 Hz log, so a SIGKILL loses at most about the last second; ``close()`` (also after Ctrl-C
or SIGTERM, when the engine closes) writes the rest and whatever ends the format.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mavsitl.engine.recorder import (
    LogSchema,
    LogWriter,
    _check_streams,
    _metadata_text,
    check_log_path,
)

__all__ = ["StreamingWriter"]


class StreamingWriter(LogWriter):
    """The common part of the text and message formats: path and metadata checks, counters, the
    flush every ``flush_rows`` rows, and close-once."""

    def __init__(self, path: str | os.PathLike[str], schema: LogSchema,
                 metadata: Mapping[str, Any] | None = None, *,
                 streams: Mapping[str, LogSchema] | None = None, flush_rows: int = 50) -> None:
        if int(flush_rows) < 1:
            raise ValueError(f"flush_rows: expected an int >= 1, got {flush_rows!r}")
        self.path = check_log_path(path, self.suffix)
        self.schema = schema
        self.streams = _check_streams(path, schema, streams)
        self.metadata = dict(metadata or {})
        _metadata_text(schema, self.metadata, self.streams)  # not JSON: refused before any file
        self._flush_rows = int(flush_rows)
        self._n = 0
        self._since_flush = 0
        self._on_disk = 0  # rows flushed
        self._closed = False
        self.sample_counts = dict.fromkeys(self.streams, 0)

    @property
    def n(self) -> int:
        return self._n

    @property
    def closed(self) -> bool:
        return self._closed

    def metadata_text(self) -> str:
        return _metadata_text(self.schema, self.metadata, self.streams)

    def _check_open(self, what: str) -> None:
        if self._closed or self.error is not None:
            raise ValueError(f"log file {str(self.path)!r}: {what}() after close()")

    def _row_added(self) -> None:
        self._n += 1
        self._since_flush += 1
        if self._since_flush >= self._flush_rows:
            self._since_flush = 0
            try:
                self._pull()
                self.flush()
            except OSError as exc:
                raise self._failed(exc) from None
            self._on_disk = self._n

    def _failed(self, exc: OSError) -> Any:
        """The LogWriteError of a failed write; the files are released, the writer does nothing more."""
        err = self._write_failed(exc, kept=f"it holds its first {self._on_disk} rows (mavsitl log reads "
                                 "them)")
        self._release()
        return err

    def _release(self) -> None:
        """Close the files without writing (after a failed write)."""
        fh = getattr(self, "_fh", None)  # .mcap, .tlog: one file
        for f in [fh, *(x.fh for x in getattr(self, "files", ()))]:  # .csv: one per stream
            if f is not None:
                f.close()

    def flush(self) -> None:
        """Hand everything buffered to the kernel (a SIGKILL after this loses nothing before it)."""

    def close(self) -> None:
        if self._closed or self.error is not None:
            return
        try:
            try:
                self._pull()
            finally:
                self._finish()
        except OSError as exc:
            if self.error is None:
                raise self._failed(exc) from None
            return
        self._closed = True

    def _finish(self) -> None:
        raise NotImplementedError


def sibling(path: Path, stream: str, suffix: str) -> Path:
    """``run.csv`` -> ``run.imu.csv``: where a format of one file per stream puts ``stream``."""
    return path.with_name(f"{path.stem}.{stream}{suffix}")
