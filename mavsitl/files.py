"""Files written whole: the log, the report, the JUnit XML, the parameter file."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO


def write_atomically(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> None:
    """The whole file or nothing: ``write(fh)`` into a temporary file beside ``path``, then rename, so a
    reader (or a run killed mid-write) never sees half a file."""
    target = Path(path)
    # os.open with 0o666 rather than mkstemp (0o600), so the file gets the user's umask like any other.
    tmp = target.parent / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
