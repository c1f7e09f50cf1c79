"""What a review of the log formats found: a SIGKILL costs every stream the same last second, the MCAP
schema is one Foxglove reads, and `mavsitl log` on a broken file is one line."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from mavsitl.engine.logformats.mcaplog import json_schema
from mavsitl.engine.recorder import Column, LogSchema, NpzLogWriter


def _schemas() -> tuple[LogSchema, dict[str, LogSchema]]:
    rows = LogSchema([Column("t_s", unit="s"), Column("p_ned_m", 3, "m")])
    gps = LogSchema([Column("t_us", unit="us", dtype=np.dtype(np.int64)), Column("lat_deg", unit="deg")])
    return rows, {"gps": gps}


def test_the_npz_streams_reach_the_disk_with_every_row_chunk(tmp_path):
    """50 rows (1 s at 50 Hz) flush the row spool; the 10 GPS samples of that second go with them,
    where before they waited for 250 samples (25 s of a 10 Hz GPS) and a SIGKILL lost them all."""
    rows, streams = _schemas()
    w = NpzLogWriter(tmp_path / "run.npz", rows, streams=streams)
    try:
        for k in range(50):
            if k % 5 == 0:
                w.add_sample("gps", (k * 20_000, 47.0 + k * 1e-6))
            w.add((k * 0.02, (0.0, 0.0, -1.0)))
        # Read the spools as a killed run leaves them: the header's count is what is on disk.
        on_disk = np.load(tmp_path / "run.npz.partial.gps.npy")
        assert on_disk.shape == (10,) and on_disk["t_us"].tolist() == [k * 20_000 for k in range(0, 50, 5)]
        assert np.load(tmp_path / "run.npz.partial.npy").shape == (50,)
    finally:
        w.close()


def test_the_mcap_schema_gives_every_field_one_type_name():
    """Foxglove's and Lichtblick's JSON Schema readers take one type name per field, not a list."""
    rows, _ = _schemas()
    schema = json_schema("rows", rows)
    for name, prop in schema["properties"].items():
        t = prop["items"]["type"] if prop["type"] == "array" else prop["type"]
        assert isinstance(t, str), (name, t)
    assert schema["properties"]["p_ned_m"]["items"]["type"] == "number"
    json.dumps(schema)  # plain JSON


def test_mavsitl_log_on_a_broken_npz_is_one_line_and_exit_2(tmp_path):
    for name, data in (("empty.npz", b""), ("zip.npz", b"PK\x03\x04garbage")):
        p = tmp_path / name
        p.write_bytes(data)
        r = subprocess.run([sys.executable, "-m", "mavsitl.cli", "log", str(p)], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(p) in lines[0] and "Traceback" not in r.stderr
