"""Logs cut short and files that are not logs: `mavsitl log` says which, in one line.

The logs are real: a pelican's take-off logged by the engine in .csv, .tlog and .mcap, then cut at a
byte inside a record (a SIGKILL mid-write), or left unclosed (a SIGKILL between two writes). What
should be read back is counted from the bytes with a parser of the format's framing written here
(newlines for .csv; timestamp + MAVLink 2 frame lengths for .tlog), not with mavsitl's readers.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from mavsitl.engine.logformats.read import read_log
from mavsitl.engine.logformats.summary import format_summary, summarize

HIL_STATE_QUATERNION = 115


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavsitl.cli", "log", *args], capture_output=True,
                          text=True, timeout=120)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Closed logs of a 4 s flight, and the same run's logs left unclosed as a SIGKILL leaves them."""
    from mavsitl.engine.runlog import open_run_log
    from mavsitl.engine.simulator import Simulator

    d = tmp_path_factory.mktemp("cut")
    sim = Simulator.from_options(airframe="pelican", seed=5, log_rate_hz=50)
    closed = {ext: open_run_log(sim, d / f"run.{ext}") for ext in ("csv", "tlog", "mcap")}
    killed = {ext: open_run_log(sim, d / f"killed.{ext}") for ext in ("csv", "tlog", "mcap")}
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=60_000_000)
    assert ap.takeoff(3.0).accepted and ap.arm().accepted
    sim.run_for(4.13)  # not a whole number of 1 s chunks: the unclosed logs lack the last rows
    n_rows = len(sim.log.t_s)
    # A SIGKILL: the writers never close; what they flushed (every 50 rows) is all there is.
    for w in killed.values():
        sim._recorders.remove(w)
    sim.on_step.clear()
    sim.close()
    for w in killed.values():
        fh = getattr(w, "_fh", None)
        for f in [fh, *(x.fh for x in getattr(w, "files", ()))]:
            if f is not None:
                f.close()
    assert all(w.closed for w in closed.values())
    return {"dir": d, "rows": n_rows}


def _tlog_records(data: bytes) -> list[tuple[int, int, int]]:
    """(start, end, msgid) of each record: an 8-byte timestamp, then a MAVLink 2 frame (0xFD, payload
    length, incompat flags, ..., 24-bit message id, payload, CRC, a signature when flag 1 is set)."""
    out, i = [], 0
    while i + 8 + 10 <= len(data):
        frame = i + 8
        assert data[frame] == 0xFD, f"not a MAVLink 2 frame at {frame}"
        plen, flags = data[frame + 1], data[frame + 2]
        msgid = data[frame + 7] | data[frame + 8] << 8 | data[frame + 9] << 16
        end = frame + 10 + plen + 2 + (13 if flags & 1 else 0)
        out.append((i, end, msgid))
        i = end
    return out


def test_closed_logs_read_as_complete(logs):
    for ext in ("csv", "tlog", "mcap"):
        d = read_log(logs["dir"] / f"run.{ext}")
        assert d.complete and d.truncation is None, (ext, d.truncation)
        assert d.n == logs["rows"], ext
        assert "TRUNCATED" not in format_summary(summarize(d))


def test_a_csv_cut_inside_a_number_is_truncated_and_drops_that_line(logs, tmp_path):
    src = logs["dir"] / "run.csv"
    data = src.read_bytes()
    lines = data.split(b"\n")
    # Inside the 41st row's last number: the cut line keeps its count of values ("...,0.2" for
    # "...,0.25"), which a field count alone takes for a whole row.
    keep = len(b"\n".join(lines[:41])) + 1 + len(lines[41]) - 2
    for sib in src.parent.glob("run.*"):
        shutil.copy(sib, tmp_path / sib.name)
    (tmp_path / "run.csv").write_bytes(data[:keep])
    d = read_log(tmp_path / "run.csv")
    assert not d.complete and d.n == 40
    assert "run.csv: last line cut short" in d.truncation
    head = format_summary(summarize(d)).splitlines()[0]
    assert "TRUNCATED" in head and "read 40 rows to t = " in head
    assert d.rows["t_s"][-1] == pytest.approx(float(lines[40].split(b",")[0]), abs=0)


def test_an_unclosed_csv_is_truncated_even_cut_on_a_line_boundary(logs):
    p = logs["dir"] / "killed.csv"
    assert p.read_bytes().endswith(b"\n")
    whole_lines = p.read_bytes().count(b"\n") - 1
    d = read_log(p)
    assert not d.complete and "not closed by its run" in d.truncation
    assert d.n == whole_lines == 50 * (logs["rows"] // 50) < logs["rows"]


def test_a_tlog_cut_mid_frame_reads_every_whole_frame_and_says_so(logs, tmp_path):
    data = (logs["dir"] / "run.tlog").read_bytes()
    recs = _tlog_records(data)
    assert recs[-1][1] == len(data)
    states = [r for r in recs if r[2] == HIL_STATE_QUATERNION]
    start, end, _ = states[len(states) // 2]
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: start + 8 + 20])  # inside that HIL_STATE_QUATERNION's payload
    d = read_log(cut)
    assert not d.complete and d.n == len(states) // 2
    assert "no end record" in d.truncation and "part of a frame" in d.truncation
    p = _cli(str(cut))
    assert p.returncode == 0, p.stderr
    head = p.stdout.splitlines()[0]
    assert "TRUNCATED" in head and f"read {len(states) // 2} rows" in head


def test_an_unclosed_tlog_is_truncated(logs):
    p = logs["dir"] / "killed.tlog"
    data = p.read_bytes()
    recs = _tlog_records(data)
    assert recs[-1][1] == len(data)  # flushed whole frames only
    d = read_log(p)
    assert not d.complete and "no end record" in d.truncation
    assert d.n == sum(1 for r in recs if r[2] == HIL_STATE_QUATERNION)


def test_an_mcap_cut_mid_chunk_reads_the_chunks_before(logs, tmp_path):
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    src = logs["dir"] / "run.mcap"
    with open(src, "rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    data = src.read_bytes()
    # Inside the third chunk: its record starts after two chunks and their indexes.
    third = _nth_chunk_offset(data, 3)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: third + 100])
    d = read_log(cut)
    assert not d.complete and "not closed by its run" in d.truncation
    assert len(chunks) > 3 and d.n == 100  # two chunks of 50 rows (1 s at 50 Hz) each
    assert d.rows["t_s"].tolist() == read_log(src).rows["t_s"][:100].tolist()


def _nth_chunk_offset(data: bytes, k: int) -> int:
    """Byte offset of the k-th Chunk record (opcode 0x06), walking the records (opcode, u64 length)."""
    i, seen = 8, 0
    while i < len(data) - 8:
        op, length = data[i], int.from_bytes(data[i + 1: i + 9], "little")
        if op == 0x06:
            seen += 1
            if seen == k:
                return i
        i += 9 + length
    raise AssertionError(f"fewer than {k} chunks")


def test_an_unclosed_mcap_is_truncated(logs):
    d = read_log(logs["dir"] / "killed.mcap")
    assert not d.complete and "not closed by its run" in d.truncation
    assert d.n == 50 * (logs["rows"] // 50) < logs["rows"]


@pytest.mark.parametrize("name", ["garbage.tlog", "garbage.mcap", "text.tlog", "text.mcap", "empty.tlog",
                                  "empty.mcap", "garbage.csv"])
def test_a_file_that_is_not_a_log_is_one_line_and_exit_2(tmp_path, name):
    rng = np.random.default_rng(7)
    p = tmp_path / name
    kind = name.split(".")[0]
    p.write_bytes(rng.bytes(20_000) if kind == "garbage" else b"hello, world\n" * 100 if kind == "text"
                  else b"")
    r = _cli(str(p))
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(p) in lines[0]
    assert ("not a" in lines[0] or "empty" in lines[0]), lines[0]


def test_an_mcap_of_another_program_is_not_a_mavsitl_log(tmp_path):
    from mcap.writer import Writer

    p = tmp_path / "other.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/camera", "json", sid)
        for k in range(10):
            w.add_message(cid, k, json.dumps({"k": k}).encode(), k)
        w.finish()
    with pytest.raises(ValueError, match="an MCAP file, but not a mavsitl log"):
        read_log(p)


@pytest.mark.parametrize("pad", range(50))
def test_a_tlog_header_of_any_length_reads_back(tmp_path, pad):
    """A header of a multiple of 50 bytes ends with an empty chunk (MAVLink's STATUSTEXT rule), so the
    reader gets its metadata whatever the airframe's name; one pad in 50 is such a length."""
    from mavsitl.engine.core import log_schema
    from mavsitl.engine.logformats.read import read_log
    from mavsitl.engine.logformats.tlog import TlogWriter, header_text

    meta = {"airframe": "a" * (1 + pad), "seed": 7, "mavsitl_version": "0.1.0", "start_unix_us": 1_000_000}
    schema = log_schema(4)
    path = tmp_path / "h.tlog"
    w = TlogWriter(path, schema, meta)
    w.close()
    got = read_log(path)
    assert got.metadata.get("airframe") == "a" * (1 + pad) and str(got.metadata.get("seed")) == "7", (
        len(header_text(meta, 4)), got.metadata)
