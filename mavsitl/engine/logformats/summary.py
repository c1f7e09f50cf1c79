"""``mavsitl log``: what a log says in a dozen lines, and the conversion between the formats.

:func:`summarize` works from the rows every format has (the truth's position, velocity, attitude, the
armed flag) and whatever else the file carries (the metadata's touchdowns and events, the sensors).
:func:`convert` reads the whole source (a conversion holds the log in memory: ~30 MB per simulated
hour of rows, ~60 MB with the sensors) and streams it into the writer of the target's extension,
rows and samples interleaved by time as a run writes them; columns the source lacks (a .tlog has no
estimate or setpoints) are NaN.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl.engine.logformats.read import LogData, read_log

__all__ = ["convert", "format_summary", "summarize"]


def _tilt_rad(q: np.ndarray) -> np.ndarray:
    # The angle between body z and world z: acos of R[2, 2] = 1 - 2 (x² + y²).
    return np.arccos(np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0))


def _transitions(t: np.ndarray, x: np.ndarray) -> list[tuple[float, Any, Any]]:
    if len(x) < 2:
        return []
    idx = np.flatnonzero(x[1:] != x[:-1]) + 1
    return [(float(t[i]), x[i - 1].item(), x[i].item()) for i in idx]


def summarize(data: LogData) -> dict[str, Any]:
    """The figures of a log: duration, airframe, seed, events, max altitude, speed, tilt, crashes."""
    r, meta = data.rows, data.metadata
    t = r.get("t_s", np.zeros(0))
    out: dict[str, Any] = {
        "file": str(data.path), "format": data.format, "complete": data.complete,
        "truncation": data.truncation, "rows": data.n,
        "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        "t_start_s": float(t[0]) if len(t) else None, "t_end_s": float(t[-1]) if len(t) else None,
        "mavsitl_version": meta.get("mavsitl_version"), "airframe": meta.get("airframe"),
        "airframe_sha256": meta.get("airframe_sha256"), "model_level": meta.get("model_level"),
        "autopilot": meta.get("autopilot"), "seed": meta.get("seed"),
        "scenario": (meta.get("scenario") or {}).get("name"), "outcome": meta.get("outcome"),
    }
    if len(t):
        p, v = r["p_ned_m"], r["v_ned_m_s"]
        alt = -p[:, 2]
        hs = np.hypot(v[:, 0], v[:, 1])
        tilt = np.degrees(_tilt_rad(r["q_nb_wxyz"]))
        i_alt, i_hs, i_tilt = int(np.argmax(alt)), int(np.argmax(hs)), int(np.argmax(tilt))
        out.update({
            "max_alt_m": float(alt[i_alt]), "max_alt_t_s": float(t[i_alt]),
            "max_horizontal_speed_m_s": float(hs[i_hs]), "max_horizontal_speed_t_s": float(t[i_hs]),
            "max_climb_m_s": float(np.max(-v[:, 2])), "max_descent_m_s": float(np.max(v[:, 2])),
            "max_tilt_deg": float(tilt[i_tilt]), "max_tilt_t_s": float(t[i_tilt]),
            "distance_m": float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))),
            "max_distance_from_home_m": float(np.max(np.hypot(p[:, 0], p[:, 1]))),
        })
    events: list[dict] = []
    if "armed" in r and len(t):
        for when, _, now in _transitions(t, r["armed"].astype(bool)):
            events.append({"t_s": when, "text": "armed" if now else "disarmed"})
    if "custom_mode" in r and len(t):
        from mavsitl.autopilot.modes import px4_mode_name

        for when, _, now in _transitions(t, r["custom_mode"]):
            events.append({"t_s": when, "text": f"mode {px4_mode_name(int(now)) or int(now)}"})
    for e in data.events:
        events.append({"t_s": e.get("t_s"), "text": str(e.get("text", ""))})
    events.sort(key=lambda e: (math.inf if e["t_s"] is None else e["t_s"]))
    out["events"] = events
    tds = list(meta.get("touchdowns") or [])
    out["touchdowns"] = len(tds)
    out["crashes"] = [td for td in tds if td.get("crashed")]
    if "battery_V" in r and len(t) and np.any(np.isfinite(r["battery_V"])):
        out["battery_min_V"] = float(np.nanmin(r["battery_V"]))
        if "battery_remaining" in r and np.any(np.isfinite(r["battery_remaining"])):
            left = r["battery_remaining"][np.isfinite(r["battery_remaining"])]
            out["battery_remaining_end"] = float(left[-1])
    if "wind_ned_m_s" in r and len(t):
        w = r["wind_ned_m_s"]
        out["max_wind_m_s"] = float(np.nanmax(np.linalg.norm(w, axis=1))) if np.any(np.isfinite(w)) else None
    out["sensors"] = {}
    for name, s in data.streams.items():
        ts = s.get("t_s", np.zeros(0))
        rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else None
        out["sensors"][name] = {"samples": int(len(ts)), "rate_hz": None if rate is None else float(rate)}
    return out


def format_summary(s: dict[str, Any], max_events: int = 20) -> str:
    def f(x: Any, fmt: str = ".2f", unit: str = "") -> str:
        return "n/a" if x is None else f"{x:{fmt}}{unit}"

    head = f"{s['file']}: {s['format']} log, {s['rows']} rows"
    if not s["complete"]:
        # How much there is: the rows, to which simulated time, and the samples of each stream.
        read = f"read {s['rows']} rows"
        if s["t_end_s"] is not None:
            read += f" to t = {s['t_end_s']:.2f} s"
        samples = ", ".join(f"{k} {v['samples']}" for k, v in s["sensors"].items())
        head += (f" -- TRUNCATED ({s.get('truncation') or 'not closed by its run'}); {read}"
                 + (f", samples {samples}" if samples else ""))
    lines = [head,
             f"  duration     {f(s['duration_s'], '.3f', ' s')} simulated (t = {f(s['t_start_s'], '.3f')} "
             f"to {f(s['t_end_s'], '.3f')} s)",
             f"  airframe     {s['airframe'] or 'n/a'} (model {s['model_level'] or 'n/a'}), autopilot "
             f"{s['autopilot'] or 'n/a'}, seed {s['seed'] if s['seed'] is not None else 'n/a'}, mavsitl "
             f"{s['mavsitl_version'] or 'n/a'}"]
    if s.get("scenario"):
        lines.append(f"  scenario     {s['scenario']}: {s.get('outcome') or 'n/a'}")
    if "max_alt_m" in s:
        lines += [
            f"  altitude     max {s['max_alt_m']:.2f} m above home at t = {s['max_alt_t_s']:.2f} s",
            f"  speed        max {s['max_horizontal_speed_m_s']:.2f} m/s horizontal at t = "
            f"{s['max_horizontal_speed_t_s']:.2f} s; climb {s['max_climb_m_s']:.2f}, descent "
            f"{s['max_descent_m_s']:.2f} m/s",
            f"  tilt         max {s['max_tilt_deg']:.1f} deg at t = {s['max_tilt_t_s']:.2f} s",
            f"  distance     {s['distance_m']:.1f} m flown, {s['max_distance_from_home_m']:.1f} m from home "
            "at most"]
    if "battery_min_V" in s:
        lines.append(f"  battery      min {s['battery_min_V']:.2f} V"
                     + (f", {s['battery_remaining_end'] * 100:.0f} % left at the end"
                        if "battery_remaining_end" in s else ""))
    if s.get("max_wind_m_s"):
        lines.append(f"  wind         max {s['max_wind_m_s']:.2f} m/s")
    crashes = s["crashes"]
    lines.append(f"  touchdowns   {s['touchdowns']}, crashes {len(crashes)}"
                 + "".join(f"; crash at t = {c['t_s']:.2f} s, {c['speed_m_s']:.2f} m/s" for c in crashes))
    if s["sensors"]:
        lines.append("  sensors      " + ", ".join(
            f"{k} {v['samples']}" + ("" if v["rate_hz"] is None else f" ({v['rate_hz']:.0f} Hz)")
            for k, v in s["sensors"].items()))
    ev = s["events"]
    lines.append(f"  events       {len(ev)}")
    for e in ev[:max_events]:
        when = "    n/a  " if e["t_s"] is None else f"{e['t_s']:9.3f} s"
        lines.append(f"    {when}  {e['text']}")
    if len(ev) > max_events:
        lines.append(f"    ... {len(ev) - max_events} more")
    return "\n".join(lines)


def convert(src: str | Path | LogData, dst: str | Path,
            progress: Callable[[int, int], None] | None = None) -> Any:
    """Write the log ``src`` to ``dst`` in the format of its extension; returns the closed writer.
    ``progress(done, total)`` is called every few thousand records."""
    from mavsitl.engine.core import log_schema
    from mavsitl.engine.recorder import LogSchema, open_log_writer
    from mavsitl.engine.runlog import sensor_streams

    data = src if isinstance(src, LogData) else read_log(src)
    rows = data.rows
    n_u = rows["u"].shape[1] if "u" in rows and rows["u"].ndim == 2 else 4
    schema = log_schema(n_u)
    full = {}
    for c in schema.columns:
        a = rows.get(c.name)
        if a is None:
            fill = np.nan if c.dtype.kind == "f" else 0
            a = np.full((data.n, *c.shape), fill, dtype=c.dtype)
        full[c.name] = np.asarray(a).astype(c.dtype, copy=False)
    known = sensor_streams()
    streams: dict[str, LogSchema] = {k: known[k] for k in data.streams if k in known}
    sdata = {}
    for k in streams:
        s = data.streams[k]
        sdata[k] = [np.asarray(s[c.name]).astype(c.dtype, copy=False) for c in streams[k].columns]
    meta = dict(data.metadata)
    meta.setdefault("converted_from", str(data.path))
    # Records in time order: rows first at a tie (a run writes the row, then the block's samples).
    order = [(float(t), 0, "", i) for i, t in enumerate(full["t_s"])]
    rank = {"mag": 1, "baro": 2, "imu": 3, "gps": 4}
    for k, cols in sdata.items():
        order += [(float(t), rank.get(k, 5), k, i) for i, t in enumerate(cols[0])]
    order.sort()
    total = len(order)
    cols = [full[c.name] for c in schema.columns]
    w = open_log_writer(dst, schema, meta, streams=streams)
    try:
        for done, (_, _, k, i) in enumerate(order, start=1):
            if k:
                w.add_sample(k, tuple(c[i] for c in sdata[k]))
            else:
                w.add(tuple(c[i] for c in cols))
            if progress is not None and done % 5000 == 0:
                progress(done, total)
    finally:
        w.close()
    if progress is not None:
        progress(total, total)
    return w
