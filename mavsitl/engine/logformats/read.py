"""Read any mavsitl log back: ``read_log(path)`` -> :class:`LogData` (the rows, the sample streams,
the metadata), for ``mavsitl log`` (summary, conversion) and the report.

- ``.npz`` (or the spool a killed run left, ``<log>.partial.npy``): bit for bit.
- ``.csv``: the header's columns; dtypes from ``<stem>.meta.json``; floats exact (shortest
  round-trip text); a short last line (a SIGKILL mid-write) is dropped.
- ``.mcap``: every message, with the mcap package's stream reader, so a file without its summary (a
  SIGKILL) reads up to its last whole chunk; JSON ``null`` becomes NaN.
- ``.tlog``: what MAVLink carries, in its units turned back to SI: the truth from HIL_STATE_QUATERNION
  (position from lat/lon/alt about the home the header names: mm and degE7, so ~1 cm), the commands
  and armed flag from HIL_ACTUATOR_CONTROLS, the sensors from HIL_SENSOR / HIL_GPS; every other
  column NaN. The header STATUSTEXT gives the metadata; the autopilot's STATUSTEXTs the events.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl.engine.recorder import SPOOL_SUFFIX

__all__ = ["LogData", "read_log"]


@dataclasses.dataclass
class LogData:
    path: Path
    format: str  # ".npz", ".csv", ".mcap", ".tlog"
    rows: dict[str, np.ndarray]
    streams: dict[str, dict[str, np.ndarray]]
    metadata: dict[str, Any]
    columns: dict[str, dict[str, Any]]  # name -> {unit, doc, width, dtype}
    stream_columns: dict[str, dict[str, dict[str, Any]]]
    events: list[dict] = dataclasses.field(default_factory=list)  # {t_s, severity, text}
    complete: bool = True  # False: a killed run's file (spool, no mcap summary, ...)
    truncation: str | None = None  # what shows it incomplete ("last line cut short", ...)

    @property
    def n(self) -> int:
        t = self.rows.get("t_s")
        return 0 if t is None else int(t.shape[0])


def read_log(path: str | Path) -> LogData:
    p = Path(path)
    name = p.name.lower()
    if name.endswith(SPOOL_SUFFIX) or p.suffix.lower() == ".npz":
        return _read_npz(p)
    readers = {".csv": _read_csv, ".mcap": _read_mcap, ".tlog": _read_tlog}
    fn = readers.get(p.suffix.lower())
    if fn is None:
        raise ValueError(f"{str(path)!r}: not a log (expected .npz, .csv, .mcap or .tlog)")
    if not p.is_file():
        raise FileNotFoundError(f"{str(path)!r}: no such file")
    return fn(p)


def _doc_parts(doc: dict) -> tuple[dict, dict, dict]:
    return doc.get("metadata", {}), doc.get("columns", {}), doc.get("streams", {})


def _events_of(meta: dict) -> list[dict]:
    return list(meta.get("events") or [])


# .npz ----------------------------------------------------------------------------------------------


def _read_npz(p: Path) -> LogData:
    from mavsitl.engine.recorder import load_log, load_log_metadata, load_log_streams

    rows = load_log(p)
    streams = load_log_streams(p)
    try:
        doc = load_log_metadata(p)
    except (ValueError, OSError):
        doc = {}  # an .npz of the time before the recorder
    meta, cols, scols = _doc_parts(doc)
    spool = p.name.endswith(SPOOL_SUFFIX)
    return LogData(p, ".npz", rows, streams, meta, cols, scols, _events_of(meta), complete=not spool,
                   truncation="the spool of a run that did not close its log (killed?): every chunk "
                   "it completed" if spool else None)


# .csv ----------------------------------------------------------------------------------------------

_HEAD = re.compile(r"^(?P<name>[A-Za-z_]\w*)(?:\.(?P<k>\d+))? \[(?P<unit>[^\]]*)\]$")


def _read_csv_file(p: Path, described: dict[str, dict]) -> tuple[dict[str, np.ndarray], bool]:
    try:
        return _read_csv_text(p, described)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{str(p)!r}: not a mavsitl .csv log (not CSV text: {exc})") from None


def _read_csv_text(p: Path, described: dict[str, dict]) -> tuple[dict[str, np.ndarray], bool]:
    with open(p, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{str(p)!r}: empty (not a mavsitl .csv log: no header)")
        slots: list[tuple[str, int | None]] = []
        for h in header:
            m = _HEAD.match(h)
            if m is None:
                raise ValueError(f"{str(p)!r}: not a mavsitl .csv log (header {h[:40]!r} is not "
                                 "'<column> [<unit>]')")
            slots.append((m["name"], None if m["k"] is None else int(m["k"])))
        lines = [r for r in reader]
        fh.seek(0, 2)
        size = fh.tell()
    with open(p, "rb") as raw:
        raw.seek(max(size - 1, 0))
        ends_whole = raw.read(1) == b"\n"
    complete = True
    # A kill mid-write leaves the last line without its newline, cut anywhere: in a number too, which
    # keeps the count of fields ("...,0.25" read as "...,0").
    if lines and (not ends_whole or len(lines[-1]) != len(header)):
        lines.pop()
        complete = False
    bad = next((i for i, r in enumerate(lines) if len(r) != len(header)), None)
    if bad is not None:
        raise ValueError(f"{str(p)!r}: line {bad + 2} has {len(lines[bad])} values, the header "
                         f"{len(header)}: not a mavsitl .csv log")
    table = np.array(lines, dtype=object).reshape(len(lines), len(header)) if lines else \
        np.zeros((0, len(header)), dtype=object)
    out: dict[str, np.ndarray] = {}
    order: list[str] = []
    for name, _ in slots:
        if name not in order:
            order.append(name)
    for name in order:
        idx = [i for i, (n, _) in enumerate(slots) if n == name]
        vector = slots[idx[0]][1] is not None
        dt = np.dtype(described.get(name, {}).get("dtype", "<f8"))
        raw = table[:, idx]
        if dt.kind == "f":
            a = np.array([[float(x) for x in r] for r in raw], dtype=dt).reshape(len(raw), len(idx))
        else:
            a = np.array([[int(x) for x in r] for r in raw], dtype=np.int64).reshape(len(raw), len(idx))
            a = a.astype(dt)
        out[name] = a if vector else a[:, 0]
    return out, complete


def _read_csv(p: Path) -> LogData:
    from mavsitl.engine.logformats import sibling
    from mavsitl.engine.logformats.csvlog import meta_path

    mp = meta_path(p)
    try:
        doc = json.loads(mp.read_text(encoding="utf-8")) if mp.is_file() else {}
    except (ValueError, UnicodeDecodeError):
        raise ValueError(f"{str(mp)!r}: not JSON (the metadata of a mavsitl .csv log)") from None
    meta, cols, scols = _doc_parts(doc)
    rows, complete = _read_csv_file(p, cols)
    why = [] if complete else [f"{p.name}: last line cut short"]
    streams = {}
    for name in scols:
        sp = sibling(p, name, ".csv")
        if sp.is_file():
            streams[name], ok = _read_csv_file(sp, scols[name])
            if not ok:
                why.append(f"{sp.name}: last line cut short")
        else:
            why.append(f"{sp.name}: missing")
    counts = doc.get("counts") or {}
    if doc and not doc.get("closed"):
        why.insert(0, "not closed by its run (killed?)")
    elif counts:
        got = {"rows": len(rows.get("t_s", ())), **{k: len(v.get("t_s", ())) for k, v in streams.items()}}
        short = [f"{k} {got.get(k, 0)} of {n}" for k, n in counts.items() if got.get(k, 0) != n]
        if short:
            why.append("fewer lines than the run wrote: " + ", ".join(short))
    data = LogData(p, ".csv", rows, streams, meta, cols, scols, _events_of(meta), not why)
    data.truncation = "; ".join(why) or None
    return data


# .mcap ---------------------------------------------------------------------------------------------


def _read_mcap(p: Path) -> LogData:
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    from mavsitl.engine.logformats.mcaplog import _MAGIC as MCAP_MAGIC
    from mavsitl.engine.logformats.mcaplog import STATE_TOPIC

    topics: dict[int, str] = {}
    schemas: dict[int, dict] = {}
    channel_schema: dict[int, int] = {}
    by_topic: dict[str, list[dict]] = {}
    doc: dict = {}
    complete = False
    broken: str | None = None
    size = p.stat().st_size
    with open(p, "rb") as fh:
        magic = fh.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise ValueError(f"{str(p)!r}: not an MCAP file (it does not begin with MCAP's magic bytes)"
                             if size else f"{str(p)!r}: empty (not an MCAP file)")
        fh.seek(0)
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Message):
                    by_topic.setdefault(topics[rec.channel_id], []).append(json.loads(rec.data))
                elif isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                    channel_schema[rec.id] = rec.schema_id
                elif isinstance(rec, Schema):
                    schemas[rec.id] = json.loads(rec.data) if rec.data else {}
                elif isinstance(rec, Metadata) and rec.name.startswith("mavsitl"):
                    doc = json.loads(rec.metadata["json"])  # the last one ("mavsitl.end") wins
                elif isinstance(rec, Footer):
                    complete = True
        except (McapError, EOFError, struct_error(), ValueError, KeyError) as exc:
            complete = False  # a file cut by a kill: every record before the cut
            broken = f"unreadable after byte {fh.tell()} of {size} ({type(exc).__name__})"
    if STATE_TOPIC not in topics.values() and not doc:
        raise ValueError(f"{str(p)!r}: an MCAP file, but not a mavsitl log (no {STATE_TOPIC} channel)")
    meta, cols, scols = _doc_parts(doc)
    why = [] if complete else ["no summary and footer: not closed by its run (killed?)"]
    if broken:
        why.append(broken)

    def arrays(msgs: list[dict], described: dict) -> dict[str, np.ndarray]:
        names = list(described) or (list(msgs[0]) if msgs else [])
        out = {}
        for name in names:
            dt = np.dtype(described.get(name, {}).get("dtype", "<f8"))
            vals = [m.get(name) for m in msgs]
            if dt.kind == "f":
                a = np.array([[math.nan if x is None else x for x in v] if isinstance(v, list)
                              else (math.nan if v is None else v) for v in vals], dtype=dt)
            else:
                a = np.array(vals, dtype=dt)
            width = described.get(name, {}).get("width", 0)
            if not msgs:
                a = np.zeros((0, width) if width else (0,), dt)
            out[name] = a
        return out

    rows = arrays(by_topic.get(STATE_TOPIC, []), cols)
    streams = {name: arrays(by_topic.get(f"/mavsitl/{name}", []), scols[name]) for name in scols}
    return LogData(p, ".mcap", rows, streams, meta, cols, scols, _events_of(meta), complete,
                   "; ".join(why) or None)


def struct_error() -> type[Exception]:
    import struct

    return struct.error


# .tlog ---------------------------------------------------------------------------------------------

_HEADER = re.compile(r"^mavsitl (?P<version>\S+) log: (?P<rest>.*)$")


def parse_header(text: str) -> dict[str, Any]:
    """The metadata of a .tlog's first STATUSTEXT (see :func:`.tlog.header_text`)."""
    m = _HEADER.match(text)
    if m is None:
        return {}
    meta: dict[str, Any] = {"mavsitl_version": m["version"]}
    for key, value in re.findall(r"(\w+)=(\S+)", m["rest"]):
        meta[key] = value
    if "seed" in meta:
        meta["seed"] = int(meta["seed"]) if re.fullmatch(r"-?\d+", meta["seed"]) else None
    if "model" in meta:
        meta["model_level"] = meta.pop("model")
    try:
        if "home" in meta:
            lat, lon, alt = (float(x) for x in meta["home"].split(","))
            meta["home"] = {"lat_deg": lat, "lon_deg": lon, "alt_msl_m": alt}
        if "start_unix_us" in meta:
            meta["start_unix_us"] = int(meta["start_unix_us"])
    except ValueError:
        raise ValueError(f"the header text {text!r} is not one mavsitl writes") from None
    return meta


def _read_tlog(p: Path) -> LogData:
    from pymavlink import mavutil

    from mavsitl.engine.logformats.tlog import END_TEXT, SIM_COMPONENT
    from mavsitl.geodesy import Home, LocalFrame

    conn = mavutil.mavlink_connection(str(p), dialect="common")
    truth: list = []
    act: dict[int, tuple] = {}
    imu: list = []
    mag: list = []
    baro: list = []
    gps: list = []
    texts: dict[tuple, list] = {}  # (src comp, id) -> chunks of a text sent in pieces
    events: list[dict] = []
    meta: dict[str, Any] = {}
    touchdowns: list[dict] = []
    t0 = None
    known = bad = end_pos = 0
    ended = False
    broken: str | None = None
    try:
        while True:
            try:
                m = conn.recv_match()
            except Exception as exc:  # noqa: BLE001 — pymavlink's reader on a cut frame: what came before
                broken = f"unreadable frame near byte {conn.f.tell()}: {exc}"
                break
            if m is None:
                break
            kind = m.get_type()
            ts_us = int(round(m._timestamp * 1e6))
            if kind == "BAD_DATA":
                bad += 1
                continue
            if not kind.startswith("UNKNOWN"):
                known += 1
                end_pos = conn.f.tell()
            if kind == "HIL_STATE_QUATERNION":
                truth.append(m)
            elif kind == "HIL_ACTUATOR_CONTROLS":
                act[int(m.time_usec)] = (list(m.controls), bool(m.mode & 128))
            elif kind == "HIL_SENSOR":
                t = m.time_usec * 1e-6
                imu.append((t, (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro)))
                if m.fields_updated & 0x1C0:
                    mag.append((t, (m.xmag, m.ymag, m.zmag)))
                if m.fields_updated & 0x1A00:
                    baro.append((t, m.abs_pressure, m.temperature, m.pressure_alt))
            elif kind == "HIL_GPS":
                gps.append(m)
            elif kind == "STATUSTEXT":
                key = (m.get_srcComponent(), m.id)
                text = m.text if isinstance(m.text, str) else m.text.decode("utf-8", "replace")
                if m.id:
                    texts.setdefault(key, []).append(text)
                    if len(text) == 50:
                        continue  # more chunks follow
                    text = "".join(texts.pop(key))
                if m.get_srcComponent() == SIM_COMPONENT:
                    if text.startswith("mavsitl ") and " log: " in text and not meta:
                        meta = parse_header(text)
                        t0 = meta.get("start_unix_us")
                    elif text.startswith(END_TEXT):
                        ended = True
                    elif text.startswith("mavsitl touchdown "):
                        td = dict(re.findall(r"(\w+)=([\d.]+)", text))
                        touchdowns.append({"t_s": float(td.get("t", "nan")),
                                           "speed_m_s": float(td.get("speed", "nan")),
                                           "crashed": text.endswith("crashed")})
                else:
                    events.append({"t_us_unix": ts_us, "severity": int(m.severity), "text": text})
    finally:
        conn.close()
    size = p.stat().st_size
    if not known:
        # Random bytes parse as a few frames of unknown ids (no CRC to check them by) among BAD_DATA.
        raise ValueError(f"{str(p)!r}: not a MAVLink telemetry log (no MAVLink message in its {size} "
                         "bytes)" if size else f"{str(p)!r}: empty (not a MAVLink telemetry log)")
    why = []
    if meta and not ended:
        why.append("no end record: not closed by its run (killed?)")
    if 0 < size - end_pos <= 8 + 280:  # a timestamp and at most one MAVLink 2 frame
        why.append(f"its last {size - end_pos} bytes are part of a frame (cut mid-write)")
    elif bad:
        why.append(f"{bad} unreadable stretch{'es' if bad > 1 else ''} of bytes")
    if broken:
        why.append(broken)
    frame = LocalFrame(Home(**meta["home"]) if "home" in meta else Home())
    n = len(truth)
    rows: dict[str, np.ndarray] = {
        "t_s": np.array([m.time_usec * 1e-6 for m in truth]),
        "p_ned_m": np.array([frame.to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3) for m in truth]
                            ).reshape(n, 3),
        "v_ned_m_s": np.array([(m.vx, m.vy, m.vz) for m in truth], dtype=float).reshape(n, 3) * 0.01,
        "q_nb_wxyz": np.array([m.attitude_quaternion for m in truth], dtype=float).reshape(n, 4),
        "w_frd_rad_s": np.array([(m.rollspeed, m.pitchspeed, m.yawspeed) for m in truth]).reshape(n, 3),
    }
    n_u = int(meta.get("rotors", 0) or 0) or 4
    cmds = [act.get(int(m.time_usec)) for m in truth]
    rows["u"] = np.array([c[0][:n_u] if c else [math.nan] * n_u for c in cmds], dtype=float).reshape(n, n_u)
    rows["armed"] = np.array([bool(c[1]) if c else False for c in cmds], dtype=bool)
    for t in events:
        t["t_s"] = (t.pop("t_us_unix") - (t0 or 0)) * 1e-6
    meta["touchdowns"] = touchdowns
    streams = {
        "imu": {"t_s": np.array([s[0] for s in imu]),
                "accel_frd_m_s2": np.array([s[1] for s in imu], dtype=float).reshape(-1, 3),
                "gyro_frd_rad_s": np.array([s[2] for s in imu], dtype=float).reshape(-1, 3)},
        "mag": {"t_s": np.array([s[0] for s in mag]),
                "field_frd_gauss": np.array([s[1] for s in mag], dtype=float).reshape(-1, 3)},
        "baro": {"t_s": np.array([s[0] for s in baro]), "pressure_hPa": np.array([s[1] for s in baro]),
                 "temperature_degC": np.array([s[2] for s in baro]),
                 "pressure_alt_m": np.array([s[3] for s in baro])},
        "gps": {"t_s": np.array([((g.time_usec - (t0 or 0)) * 1e-6) for g in gps]),
                "lat_deg": np.array([g.lat * 1e-7 for g in gps]),
                "lon_deg": np.array([g.lon * 1e-7 for g in gps]),
                "alt_msl_m": np.array([g.alt * 1e-3 for g in gps]),
                "vel_ned_m_s": np.array([(g.vn, g.ve, g.vd) for g in gps], dtype=float).reshape(-1, 3) * 0.01,
                "ground_speed_m_s": np.array([g.vel * 0.01 for g in gps]),
                "course_deg": np.array([g.cog * 0.01 for g in gps]),
                "eph_m": np.array([g.eph * 0.01 for g in gps]),
                "epv_m": np.array([g.epv * 0.01 for g in gps]),
                "fix_type": np.array([g.fix_type for g in gps], dtype=np.int64),
                "satellites_visible": np.array([g.satellites_visible for g in gps], dtype=np.int64)},
    }
    return LogData(p, ".tlog", rows, streams, meta, {}, {}, events, not why, "; ".join(why) or None)
