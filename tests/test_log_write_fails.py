"""A log write that fails in the run (a full disk, a quota, a file-size limit): the user reads which
file and why once, as the command's one line, and what was written before stays readable.

The failure is real: the run's process gets a file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored), so
the kernel refuses the write that would pass it (EFBIG), as it refuses one on a full disk (ENOSPC).
"""

from __future__ import annotations

import resource
import signal
import subprocess
import sys

import pytest

from mavsitl.engine.logformats.read import read_log

FORMATS = ("npz", "csv", "mcap", "tlog")
LIMIT = 300_000  # bytes: past the first chunks of every format, long before 60 s of flight


def _limited() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT, resource.RLIM_INFINITY))


@pytest.mark.parametrize("ext", FORMATS)
def test_mavsitl_run_names_the_file_and_why_once_and_keeps_what_it_wrote(tmp_path, ext):
    log = tmp_path / f"run.{ext}"
    p = subprocess.run([sys.executable, "-m", "mavsitl.cli", "run", "--no-zenoh", "--no-gcs", "--demo",
                        "--speed", "max", "--duration", "60", "--log", str(log)],
                       capture_output=True, text=True, timeout=300, preexec_fn=_limited, cwd=tmp_path)
    assert p.returncode == 2, (p.stdout[-2000:], p.stderr)
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in p.stderr, p.stderr
    assert f"log file '{log}': cannot write '{tmp_path}/run." in err[0] and "File too large" in err[0]
    assert "log written" not in p.stdout  # it was not
    assert p.stderr.count("cannot write") == 1
    # What reached the disk before the failure reads back, said to be incomplete.
    d = read_log(log.with_name(log.name + ".partial.npy") if ext == "npz" else log)
    assert not d.complete and d.n >= 50
    kept = int(err[0].split("first ")[1].split()[0])
    assert d.n >= kept  # at least the rows the message promised (a .tlog's later frames may be whole)
