"""The run log's recorder: rows in memory or streamed to a .npz, bit for bit, with flat memory."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavsitl.engine.recorder import (
    SPOOL_SUFFIX,
    Column,
    LogSchema,
    MemoryLog,
    NpzLogWriter,
    load_log,
    load_log_metadata,
    open_log_writer,
)

REPO = Path(__file__).resolve().parents[1]

VECTORS = {"p_ned_m": 3, "v_ned_m_s": 3, "q_nb_wxyz": 4, "w_frd_rad_s": 3, "omega_rad_s": 4,
           "est_p_ned_m": 3, "est_v_ned_m_s": 3, "est_q_nb_wxyz": 4, "sp_p_ned_m": 3, "sp_v_ned_m_s": 3,
           "u": 4}
NAMES = ("t_s", "p_ned_m", "v_ned_m_s", "q_nb_wxyz", "w_frd_rad_s", "omega_rad_s", "est_p_ned_m",
         "est_v_ned_m_s", "est_q_nb_wxyz", "sp_p_ned_m", "sp_v_ned_m_s", "u", "thrust_N", "armed",
         "custom_mode", "landed_state", "battery_V")
DTYPES = {"armed": np.bool_, "custom_mode": np.int64, "landed_state": np.int64}


def simlog_like_schema() -> LogSchema:
    """The 17 columns of SimLog with 4 rotors (vectors, floats, a bool and two ints)."""
    return LogSchema(Column(n, VECTORS.get(n, 0), unit=f"unit of {n}", doc=f"doc of {n} (N×…)",
                            dtype=DTYPES.get(n, np.float64)) for n in NAMES)


def random_columns(schema: LogSchema, n: int, seed: int) -> dict[str, np.ndarray]:
    """Seeded columns, floats with the values a text round trip would change: NaN (with a payload),
    ±inf, -0.0 and a subnormal."""
    rng = np.random.default_rng(seed)
    special = np.array([0x7FF8000000000123, 0x7FF0000000000000, 0xFFF0000000000000,
                        0x8000000000000000, 0x0000000000000001], dtype=np.uint64).view(np.float64)
    out = {}
    for c in schema.columns:
        shape = (n, *c.shape)
        if c.dtype.kind == "f":
            a = rng.standard_normal(shape) * 10.0 ** rng.integers(-300, 300, shape)
            flat = a.reshape(-1)
            m = min(flat.size, 5 * len(special))
            flat[rng.choice(flat.size, size=m, replace=False)] = np.resize(special, m)
        elif c.dtype.kind == "b":
            a = rng.random(shape) < 0.5
        else:
            a = rng.integers(-(2**62), 2**62, shape, dtype=c.dtype)
        out[c.name] = a.astype(c.dtype)
    return out


def rows_of(cols: dict[str, np.ndarray], names: tuple[str, ...]):
    """Row tuples as the engine hands them over: arrays for vectors, scalars otherwise; every other
    row with Python scalars (float, bool, int) instead of numpy ones."""
    n = len(cols[names[0]])
    for i in range(n):
        vals = tuple(cols[k][i] for k in names)
        yield vals if i % 2 else tuple(v if isinstance(v, np.ndarray) else v.item() for v in vals)


def same_bytes(got: dict[str, np.ndarray], want: dict[str, np.ndarray], n: int | None = None) -> list[str]:
    """Column names whose dtype, shape or bytes differ (the first ``n`` rows of ``want``)."""
    bad = []
    for k, w in want.items():
        w = w if n is None else w[:n]
        g = got[k]
        if g.dtype != w.dtype or g.shape != w.shape or g.tobytes() != w.tobytes():
            bad.append(k)
    return bad


def spool_of(path: Path) -> Path:
    return path.with_name(path.name + SPOOL_SUFFIX)


# Schema -------------------------------------------------------------------------------------------


def test_row_dtype_has_one_field_per_column_with_its_shape_and_dtype():
    s = simlog_like_schema()
    dt = s.row_dtype
    assert dt.names == NAMES
    assert dt["p_ned_m"].shape == (3,) and dt["omega_rad_s"].shape == (4,) and dt["t_s"].shape == ()
    assert dt["armed"].base == np.bool_ and dt["custom_mode"].base == np.int64
    # 14 float64 columns (40 values), one bool, two int64
    assert dt.itemsize == 40 * 8 + 1 + 2 * 8 == 337


@pytest.mark.parametrize("kwargs, match", [
    ({"name": "not an identifier"}, "identifier"),
    ({"name": "metadata_json"}, "identifier"),
    ({"name": "x", "width": -1}, "width"),
    ({"name": "x", "width": 1.5}, "width"),
    ({"name": "x", "dtype": "U8"}, "dtype"),
    ({"name": "x", "dtype": object}, "dtype"),
])
def test_column_rejects_what_no_log_file_can_hold(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Column(**kwargs)


def test_schema_rejects_duplicate_and_no_columns():
    with pytest.raises(ValueError, match=r"duplicate column names \['a'\]"):
        LogSchema([Column("a"), Column("b"), Column("a", 3)])
    with pytest.raises(ValueError, match="at least one"):
        LogSchema([])


def test_schema_from_dataclass_fields_takes_units_docs_widths_and_dtypes():
    @dataclasses.dataclass
    class Log:
        t_s: np.ndarray = dataclasses.field(metadata={"unit": "s", "doc": "simulated time"})
        p_ned_m: np.ndarray = dataclasses.field(metadata={"unit": "m", "doc": "position"})
        armed: np.ndarray = dataclasses.field(metadata={"unit": "1", "doc": "armed flag"})

    s = LogSchema.from_fields(Log, {"p_ned_m": 3}, {"armed": bool})
    assert s.columns == (Column("t_s", 0, "s", "simulated time"), Column("p_ned_m", 3, "m", "position"),
                         Column("armed", 0, "1", "armed flag", np.dtype(bool)))
    with pytest.raises(ValueError, match=r"no fields \['q'\]"):
        LogSchema.from_fields(Log, {"q": 4})


# MemoryLog ----------------------------------------------------------------------------------------


def test_memory_log_round_trip_is_bit_for_bit_across_chunks():
    s = simlog_like_schema()
    n = 2 * 1024 + 517  # two full chunks and a partial one
    cols = random_columns(s, n, seed=1)
    log = MemoryLog(s, chunk_rows=1024)
    for row in rows_of(cols, s.names):
        log.add(row)
    assert log.n == n
    got = log.arrays()
    assert list(got) == list(NAMES)
    assert same_bytes(got, cols) == []
    assert all(a.flags.c_contiguous for a in got.values())


def test_memory_log_empty_has_zero_rows_of_each_shape_and_dtype():
    s = simlog_like_schema()
    got = MemoryLog(s).arrays()
    assert {k: (a.shape, a.dtype) for k, a in got.items()} == {
        c.name: ((0, *c.shape), c.dtype) for c in s.columns}


def test_a_row_that_does_not_fit_is_refused_and_not_counted():
    s = LogSchema([Column("t_s"), Column("p", 3)])
    for log in (MemoryLog(s, chunk_rows=2), MemoryLog(s, chunk_rows=1)):
        log.add((0.0, np.zeros(3)))
        with pytest.raises(ValueError):
            log.add((1.0, np.zeros(4)))
        with pytest.raises(ValueError):
            log.add((1.0,))
        log.add((2.0, np.ones(3)))
        assert log.n == 2
        assert log.arrays()["t_s"].tolist() == [0.0, 2.0]


# NpzLogWriter -------------------------------------------------------------------------------------


def test_npz_round_trip_is_bit_for_bit_and_leaves_only_the_npz(tmp_path):
    s = simlog_like_schema()
    n = 7 * 300 + 123
    cols = random_columns(s, n, seed=2)
    path = tmp_path / "run.npz"
    with NpzLogWriter(path, s, {"seed": 2}, chunk_rows=300) as w:
        for row in rows_of(cols, s.names):
            w.add(row)
        assert w.n == n
    assert sorted(os.listdir(tmp_path)) == ["run.npz"]
    with np.load(path) as z:  # plain numpy reads it as it read SimLog's .npz
        assert z.files == [*NAMES, "metadata_json"]
        assert z["p_ned_m"].shape == (n, 3) and z["t_s"].shape == (n,)
        assert same_bytes({k: z[k] for k in NAMES}, cols) == []
    assert same_bytes(load_log(path), cols) == []
    assert list(load_log(path)) == list(NAMES)


def test_metadata_units_and_docs_round_trip(tmp_path):
    s = simlog_like_schema()
    meta = {"airframe": "x500", "seed": np.int64(7), "home": {"lat_deg": 47.397742, "alt_m": 488.0},
            "speed_factor": None, "note": "µs, ° and → survive"}
    path = tmp_path / "run.npz"
    w = open_log_writer(path, s, meta)
    during = load_log_metadata(spool_of(path))
    w.add(tuple(a[0] for a in random_columns(s, 1, seed=3).values()))
    w.close()
    want_meta = {**meta, "seed": 7}
    want_cols = {c.name: {"unit": c.unit, "doc": c.doc, "width": c.width, "dtype": c.dtype.str}
                 for c in s.columns}
    for doc in (load_log_metadata(path), during):
        assert doc["metadata"] == want_meta
        assert doc["columns"] == want_cols
        assert list(doc["columns"]) == list(NAMES)
    with np.load(path) as z:
        raw = z["metadata_json"]
        assert raw.shape == () and raw.dtype.kind == "U"
        assert json.loads(str(raw))["columns"]["p_ned_m"]["unit"] == "unit of p_ned_m"


def test_metadata_that_is_not_json_is_refused_before_any_file(tmp_path):
    with pytest.raises(TypeError, match="object"):
        NpzLogWriter(tmp_path / "run.npz", simlog_like_schema(), {"x": object()})
    with pytest.raises(ValueError):
        NpzLogWriter(tmp_path / "run.npz", simlog_like_schema(), {"x": float("nan")})
    assert os.listdir(tmp_path) == []


def test_spool_holds_exactly_the_completed_chunks_and_its_data_never_moves(tmp_path):
    s = simlog_like_schema()
    chunk, k = 100, 3
    cols = random_columns(s, (k + 1) * chunk + 1, seed=4)
    rows = list(rows_of(cols, s.names))
    path = tmp_path / "run.npz"
    w = NpzLogWriter(path, s, chunk_rows=chunk)
    spool = spool_of(path)
    header = spool.read_bytes()
    assert np.load(spool).shape == (0,)
    for row in rows[: k * chunk + 37]:
        w.add(row)
    got = np.load(spool)
    assert got.dtype == s.row_dtype and got.shape == (k * chunk,)
    assert same_bytes({n: got[n] for n in NAMES}, cols, k * chunk) == []
    # The count is rewritten in place: same header length, data right after it, nothing else.
    assert spool.stat().st_size == len(header) + k * chunk * s.row_dtype.itemsize
    assert spool.read_bytes()[:10] == header[:10]
    for row in rows[k * chunk + 37: (k + 1) * chunk]:
        w.add(row)
    assert np.load(spool).shape == ((k + 1) * chunk,)
    assert same_bytes(load_log(spool), cols, (k + 1) * chunk) == []
    w.close()
    assert not spool.exists()


CHILD = r"""
import sys
import numpy as np
from mavsitl.engine.recorder import Column, LogSchema, NpzLogWriter

schema = LogSchema([Column("t_s", unit="s"), Column("p", 3, "m"), Column("armed", dtype=bool),
                    Column("k", dtype=np.int64)])
w = NpzLogWriter(sys.argv[1], schema, {"child": True}, chunk_rows=int(sys.argv[2]))
i = 0
while True:
    w.add((i * 0.02, np.array([i, 2.0 * i, -0.5 * i]), i % 3 == 0, i * 7))
    i += 1
    print(i, flush=True)
"""


def test_a_sigkilled_run_leaves_a_spool_missing_at_most_its_last_chunk(tmp_path):
    chunk = 64
    path = tmp_path / "killed.npz"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(chunk)], stdout=subprocess.PIPE,
                            text=True, env=env)
    try:
        target = 20 * chunk + chunk // 2  # mid-chunk; the child keeps writing until the kill
        last = 0
        for line in proc.stdout:
            last = int(line)
            if last >= target:
                break
        assert last >= target, f"the child stopped at {last} rows (rc {proc.poll()})"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        for line in proc.stdout:  # rows it added between our read and the kill
            last = int(line)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert not path.exists()
    got = load_log(spool_of(path))
    n = len(got["t_s"])
    # The child printed `last` after its last finished add; it may have finished one more (and the
    # chunk write inside it) before printing.
    assert n % chunk == 0 and last - chunk < n <= last + 2, (n, last)
    i = np.arange(n)
    assert np.array_equal(got["t_s"], i * 0.02)
    assert np.array_equal(got["p"], np.stack([i, 2.0 * i, -0.5 * i], axis=1))
    assert np.array_equal(got["armed"], i % 3 == 0) and np.array_equal(got["k"], i * 7)
    assert load_log_metadata(spool_of(path))["metadata"] == {"child": True}
    with pytest.raises(FileNotFoundError, match="partial.npy"):
        load_log(path)


RSS_CHILD = r"""
import json, sys
import numpy as np
from mavsitl.engine.recorder import Column, LogSchema, MemoryLog, NpzLogWriter

def status(key):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024

names = ("t_s", "p_ned_m", "v_ned_m_s", "q_nb_wxyz", "w_frd_rad_s", "omega_rad_s", "est_p_ned_m",
         "est_v_ned_m_s", "est_q_nb_wxyz", "sp_p_ned_m", "sp_v_ned_m_s", "u", "thrust_N", "armed",
         "custom_mode", "landed_state", "battery_V")
widths = dict(p_ned_m=3, v_ned_m_s=3, q_nb_wxyz=4, w_frd_rad_s=3, omega_rad_s=4, est_p_ned_m=3,
              est_v_ned_m_s=3, est_q_nb_wxyz=4, sp_p_ned_m=3, sp_v_ned_m_s=3, u=4)
dtypes = dict(armed=bool, custom_mode=np.int64, landed_state=np.int64)
schema = LogSchema(Column(n, widths.get(n, 0), dtype=dtypes.get(n, float)) for n in names)
rows = int(sys.argv[2])
sink = MemoryLog(schema) if sys.argv[1] == "memory" else NpzLogWriter(sys.argv[3], schema)
vals = [np.arange(widths[n], dtype=float) if n in widths else 1.0 for n in names]
vals[13], vals[14], vals[15] = True, 65536, 2
before = status("VmRSS")
for i in range(rows):
    vals[0] = i * 0.02
    sink.add(tuple(vals))
after = status("VmRSS")
sink.close()
print(json.dumps({"before": before, "after": after, "closed": status("VmRSS"),
                  "peak": status("VmHWM"), "itemsize": schema.row_dtype.itemsize}))
"""


def _rss_runs(runs: list[tuple[str, int, Path]]) -> list[dict]:
    """RSS figures of fresh interpreters (nothing from earlier tests in them), run side by side."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    procs = [subprocess.Popen([sys.executable, "-c", RSS_CHILD, mode, str(rows), str(path)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for mode, rows, path in runs]
    out = []
    try:
        for p in procs:
            stdout, stderr = p.communicate(timeout=120)
            assert p.returncode == 0, stderr
            out.append(json.loads(stdout))
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
    return out


def test_memory_stays_flat_when_streaming_and_grows_by_the_rows_in_memory(tmp_path):
    rows = 500_000
    mib = 1 << 20
    npz, mem = _rss_runs([("npz", rows, tmp_path / "big.npz"), ("memory", rows, tmp_path / "unused.npz")])
    expected = rows * mem["itemsize"]  # 337 B/row: 160.7 MiB
    # Measured: +0.2 MiB streaming, a peak of +4.1 MiB while writing the .npz; +162.3 MiB in memory.
    # Streaming: one 250-row chunk (84 KiB) lives in memory; 4 MiB leaves room for allocator noise.
    assert npz["after"] - npz["before"] < 4 * mib, npz
    # Writing the .npz reads the spool back in ~2 MiB blocks: the peak stays within 16 MiB too.
    assert npz["peak"] - npz["before"] < 16 * mib, npz
    assert abs((mem["after"] - mem["before"]) - expected) < 0.2 * expected, (mem, expected)
    with np.load(tmp_path / "big.npz") as z:
        assert z["t_s"].shape == (rows,)
        assert z["t_s"][-1] == (rows - 1) * 0.02 and z["custom_mode"][-1] == 65536


# Paths, close, errors -----------------------------------------------------------------------------


@pytest.mark.parametrize("make, what", [
    (lambda d: d / "missing" / "run.npz", "does not exist"),
    (lambda d: (d / "dir.npz").mkdir() or d / "dir.npz", "is a directory"),
    (lambda d: (d / "file").write_text("") or d / "file" / "run.npz", "is not a directory"),
    (lambda d: d / "run.csv", "ending in .npz"),
    (lambda d: d / "run", "ending in .npz"),
])
def test_a_bad_path_is_a_value_error_naming_it(tmp_path, make, what):
    path = make(tmp_path)
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(ValueError, match=what) as e:
        NpzLogWriter(path, simlog_like_schema())
    assert str(path) in str(e.value)
    assert sorted(os.listdir(tmp_path)) == before


@pytest.mark.parametrize("name", ["run.txt", "run.npy", "run"])
def test_open_log_writer_names_the_supported_extensions(tmp_path, name):
    with pytest.raises(ValueError, match=r"supported: \.npz, \.csv, \.mcap, \.tlog") as e:
        open_log_writer(tmp_path / name, simlog_like_schema(), {})
    assert str(tmp_path / name) in str(e.value)
    assert os.listdir(tmp_path) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only directory")
def test_an_unwritable_directory_is_a_value_error(tmp_path):
    d = tmp_path / "ro"
    d.mkdir(mode=0o555)
    try:
        with pytest.raises(ValueError, match="not writable"):
            NpzLogWriter(d / "run.npz", simlog_like_schema())
    finally:
        d.chmod(0o755)


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="needs Linux sysfs")
def test_a_directory_that_refuses_files_even_to_root_is_a_value_error():
    # sysfs creates no regular files for anyone, so this covers a failed create under root too.
    with pytest.raises(ValueError, match="not writable|cannot create") as e:
        NpzLogWriter("/sys/run.npz", simlog_like_schema())
    assert "/sys/run.npz" in str(e.value)


def test_a_leftover_spool_is_kept_and_named(tmp_path):
    path = tmp_path / "run.npz"
    spool_of(path).write_bytes(b"rows of a killed run")
    with pytest.raises(ValueError, match="partial.npy") as e:
        NpzLogWriter(path, simlog_like_schema())
    assert str(path) in str(e.value)
    assert spool_of(path).read_bytes() == b"rows of a killed run"


def test_close_twice_is_one_close_and_add_after_close_is_refused(tmp_path):
    s = simlog_like_schema()
    path = tmp_path / "run.npz"
    w = NpzLogWriter(path, s, chunk_rows=8)
    for row in rows_of(random_columns(s, 20, seed=5), s.names):
        w.add(row)
    w.close()
    data, mtime = path.read_bytes(), path.stat().st_mtime_ns
    w.close()
    assert w.closed and w.n == 20
    assert path.read_bytes() == data and path.stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="after close"):
        w.add(tuple(a[0] for a in random_columns(s, 1, seed=6).values()))
    assert len(load_log(path)["t_s"]) == 20


def test_an_exception_inside_the_writer_still_leaves_a_complete_npz(tmp_path):
    s = simlog_like_schema()
    n = 3 * 250 + 27
    cols = random_columns(s, n, seed=7)
    path = tmp_path / "run.npz"
    with pytest.raises(RuntimeError, match="boom"), open_log_writer(path, s, {"seed": 7}) as w:
        for row in rows_of(cols, s.names):
            w.add(row)
        raise RuntimeError("boom")
    assert sorted(os.listdir(tmp_path)) == ["run.npz"]
    assert same_bytes(load_log(path), cols) == []
    assert load_log_metadata(path)["metadata"] == {"seed": 7}


def test_an_empty_run_writes_zero_rows_of_each_shape(tmp_path):
    s = simlog_like_schema()
    path = tmp_path / "run.npz"
    NpzLogWriter(path, s).close()
    got = load_log(path)
    assert {k: (a.shape, a.dtype) for k, a in got.items()} == {
        c.name: ((0, *c.shape), c.dtype) for c in s.columns}


def test_load_log_reads_the_npz_mavsitl_wrote_before_the_recorder(tmp_path):
    path = tmp_path / "old.npz"
    old = {"t_s": np.arange(5) * 0.02, "p_ned_m": np.ones((5, 3))}
    np.savez(path, **old)
    assert same_bytes(load_log(path), old) == []
    with pytest.raises(ValueError, match="no metadata_json"):
        load_log_metadata(path)
    with pytest.raises(ValueError, match=r"\.npz log or a \.partial\.npy spool"):
        load_log(tmp_path / "old.csv")
