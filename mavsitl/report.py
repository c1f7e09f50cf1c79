"""Reports a person reads: the panels of a scenario run (PNG), and one self-contained HTML page for a
directory of runs.

:func:`figure_png` draws the panels from plain data (:func:`mavsitl.scenario.write_plot` gathers it):
plan vs flown track with the waypoints and home, altitude with its setpoint and any altitude limit,
horizontal speed, tilt, the estimator's position and attitude error, motor commands, battery, wind,
and the time of every action, event and fault as a vertical line on each time panel. A failed check
is drawn in red on its panel at ``worst_t_s``, the time of its worst value (a check with no panel of
its own: a red line on the altitude panel).

:func:`write_html` writes ``DIR/<name>.section.html`` (the run's part of the page) and rebuilds
``DIR/index.html`` from every ``*.report.json`` and ``*.section.html`` in DIR, so several scenarios
sent to one directory make one page: a summary table with a row per run, then each run's result,
checks (measured, limit, where the worst value was) and panels. Images are inline (base64 PNG), the
style is in the page: no network, nothing beside it needed.

matplotlib is the ``plot`` extra: without it :func:`figure_png` raises ImportError and the page has
no panels but says why.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PANEL_OF_CHECK", "figure", "figure_png", "write_html"]

# Which panel shows a check (the rest: the altitude panel, as a red line at the worst time).
PANEL_OF_CHECK = {
    "max_altitude_m": "alt", "min_altitude_m": "alt", "min_airborne_s": "alt",
    "max_touchdown_speed_m_s": "alt", "max_tilt_deg": "tilt", "max_horizontal_speed_m_s": "speed",
    "reached_horizontal_speed_m_s": "speed", "max_horizontal_error_m": "track",
    "max_tracking_error_m": "track", "landed_within_m_of_home": "track", "estimator_position_rms_m": "est",
}
_ALT_LIMITS = {"max_altitude_m": "max altitude", "min_altitude_m": "min altitude"}


def _tilt_deg(q: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0)))


def figure_png(d: Mapping[str, Any], *, dpi: int = 90) -> bytes:
    """The panels of one run as PNG bytes. ``d``: name, title, ``log`` (a SimLog), ``plan`` (list of
    (k, 2) north/east arrays), ``waypoints_ne_m`` ((k, 2)), ``checks`` (CheckResult-like), ``marks``
    ([(t_s, label, kind)], kind action|event|fault)."""
    fig, _ = figure(d, dpi=dpi)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def figure(d: Mapping[str, Any], *, dpi: int = 90) -> tuple[Any, dict[str, Any]]:
    """The matplotlib Figure of :func:`figure_png`, laid out, and its axes by panel name (track, alt,
    speed, tilt, est, u, bat, wind, text)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lg = d["log"]
    t = lg.t_s
    fig = Figure(figsize=(14, 13), dpi=dpi)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(4, 3)
    ax = {"track": fig.add_subplot(gs[0:2, 0]), "alt": fig.add_subplot(gs[0, 1:]),
          "speed": fig.add_subplot(gs[1, 1]), "tilt": fig.add_subplot(gs[1, 2]),
          "est": fig.add_subplot(gs[2, 0]), "u": fig.add_subplot(gs[2, 1]), "bat": fig.add_subplot(gs[2, 2]),
          "wind": fig.add_subplot(gs[3, 0:2]), "text": fig.add_subplot(gs[3, 2])}
    tr = ax["track"]
    plan = d.get("plan")
    for k, seg in enumerate([] if plan is None else plan):
        tr.plot(seg[:, 1], seg[:, 0], "--", color="0.55", lw=1.5, label="planned" if k == 0 else None,
                zorder=3)  # over the flown track: a plan hidden under it would say nothing
    tr.plot(lg.p_ned_m[:, 1], lg.p_ned_m[:, 0], lw=1.2, color="C0", label="flown (truth)", zorder=2)
    wp = np.asarray(d.get("waypoints_ne_m") if d.get("waypoints_ne_m") is not None else np.zeros((0, 2)))
    if len(wp):
        tr.plot(wp[:, 1], wp[:, 0], "o", mfc="none", mec="C2", ms=8, label="waypoints", zorder=4)
        for i, (n, e) in enumerate(wp):
            tr.annotate(str(i + 1), (e, n), textcoords="offset points", xytext=(5, 5), fontsize=7, color="C2")
    tr.plot([0], [0], "k^", ms=9, label="home", zorder=5)
    if lg.n:
        tr.plot([lg.p_ned_m[-1, 1]], [lg.p_ned_m[-1, 0]], "x", color="C3", ms=8, label="end", zorder=5)
    tr.set(xlabel="east (m)", ylabel="north (m)", title="track")
    tr.set_aspect("equal", adjustable="datalim")
    alt = ax["alt"]
    alt.plot(t, -lg.p_ned_m[:, 2], label="truth")
    alt.plot(t, -lg.est_p_ned_m[:, 2], lw=0.8, label="estimate")
    alt.plot(t, -lg.sp_p_ned_m[:, 2], ":", lw=1.2, color="k", label="setpoint")
    for c in d.get("checks") or ():
        if c.check in _ALT_LIMITS and c.limit is not None:
            alt.axhline(c.limit, color="C3" if not c.passed else "0.4", ls="--", lw=1,
                        label=f"{_ALT_LIMITS[c.check]} limit")
    alt.set(ylabel="altitude above home (m)", title="altitude")
    v = lg.v_ned_m_s
    ax["speed"].plot(t, np.hypot(v[:, 0], v[:, 1]), label="horizontal")
    ax["speed"].plot(t, -v[:, 2], lw=0.8, label="climb")
    ax["speed"].set(ylabel="m/s", title="speed")
    ax["tilt"].plot(t, _tilt_deg(lg.q_nb_wxyz), label="tilt")
    ax["tilt"].set(ylabel="deg", title="tilt")
    est = ax["est"]
    with np.errstate(invalid="ignore"):
        est.plot(t, np.linalg.norm(lg.est_p_ned_m - lg.p_ned_m, axis=1), label="position error (m)")
        e = lg.est_q_nb_wxyz
        dot = np.abs(np.sum(e * lg.q_nb_wxyz, axis=1)).clip(0.0, 1.0)
        est.plot(t, np.degrees(2.0 * np.arccos(dot)), lw=0.8, label="attitude error (deg)")
    est.set(title="estimator error")
    for i in range(lg.u.shape[1] if lg.u.ndim == 2 else 0):
        ax["u"].plot(t, lg.u[:, i], lw=0.8, label=f"motor {i + 1}")
    ax["u"].set(ylabel="command [0, 1]", title="motor commands")
    bat = ax["bat"]
    if np.any(np.isfinite(lg.battery_V)):
        bat.plot(t, lg.battery_V, label="voltage (V)")
        b2 = bat.twinx()
        b2.plot(t, lg.battery_remaining * 100.0, color="C1", lw=0.8, label="remaining (%)")
        b2.set_ylabel("remaining (%)")
        b2.legend(fontsize=7, loc="lower right")
    bat.set(ylabel="V", title="battery")
    w = lg.wind_ned_m_s
    ax["wind"].plot(t, w[:, 0], lw=0.8, label="north")
    ax["wind"].plot(t, w[:, 1], lw=0.8, label="east")
    ax["wind"].plot(t, w[:, 2], lw=0.8, label="down")
    ax["wind"].set(xlabel="time (s)", ylabel="m/s", title="wind (air velocity at the vehicle)")
    time_axes = [ax[k] for k in ("alt", "speed", "tilt", "est", "u", "bat", "wind")]
    colors = {"action": "C2", "event": "0.6", "fault": "C1"}
    lines = []
    for t_s, label, kind in d.get("marks") or ():
        if t_s is None or not math.isfinite(t_s):
            continue
        for a in time_axes:
            a.axvline(t_s, color=colors.get(kind, "0.6"), lw=0.6, ls=":" if kind == "event" else "-")
        lines.append(f"{t_s:7.2f} s  {kind:<6} {label}"[:60])
    txt = ax["text"]
    txt.axis("off")
    txt.set_title("actions, events, faults")
    txt.text(0.0, 1.0, "\n".join(lines[:24]) + (f"\n... {len(lines) - 24} more" if len(lines) > 24 else ""),
             va="top", ha="left", family="monospace", fontsize=6.5, transform=txt.transAxes)
    # A failed check: red where it failed, on its panel: a line across the panel at the time of its
    # worst value and a ring on the curve there (the track: a ring where the vehicle was then).
    curves = {"alt": -lg.p_ned_m[:, 2], "speed": np.hypot(v[:, 0], v[:, 1]), "tilt": _tilt_deg(lg.q_nb_wxyz),
              "est": np.linalg.norm(lg.est_p_ned_m - lg.p_ned_m, axis=1)}
    for c in d.get("checks") or ():
        if c.passed:
            continue
        panel = PANEL_OF_CHECK.get(c.check, "alt")
        a = ax[panel]
        worst = c.worst_t_s if c.worst_t_s is not None and math.isfinite(c.worst_t_s) else None
        i = int(np.argmin(np.abs(t - worst))) if worst is not None and lg.n else None
        if panel == "track":
            if i is not None:
                a.plot([lg.p_ned_m[i, 1]], [lg.p_ned_m[i, 0]], "o", color="red", ms=12, mfc="none", mew=2,
                       label=f"FAILED {c.name} (t = {worst:.2f} s)", zorder=6)
            continue
        if worst is not None:
            a.axvline(worst, color="red", lw=2, label=f"FAILED {c.name} (t = {worst:.2f} s)", zorder=6)
            y = curves.get(panel)
            if i is not None and y is not None and math.isfinite(float(y[i])):
                a.plot([t[i]], [y[i]], "o", color="red", ms=10, mfc="none", mew=2, zorder=7)
        if c.limit is not None and panel in ("speed", "tilt"):
            a.axhline(c.limit, color="red", ls="--", lw=1, label=f"{c.name} limit")
    for a in (*time_axes, tr):
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7, loc="best")
    fig.suptitle(d.get("title", d.get("name", "")), fontsize=13,
                 color="red" if not d.get("passed", True) else "black")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig, ax


# HTML ---------------------------------------------------------------------------------------------

_STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; background: #fff; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em 0; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left; font-size: 0.9em; }
th { background: #eee; }
tr.fail td, td.fail { background: #fdd; color: #900; font-weight: bold; }
tr.pass td.result, td.pass { background: #dfd; color: #060; }
section { border-top: 2px solid #888; margin-top: 2em; }
img { max-width: 100%; border: 1px solid #ccc; }
.small { color: #666; font-size: 0.85em; }
"""


def _esc(x: Any) -> str:
    return html.escape("" if x is None else str(x))


def _num(v: Any, unit: str = "") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}".rstrip("0").rstrip(".") + ("" if unit in ("", "1") else f" {unit}")
    return str(v)


def section_html(report: Mapping[str, Any], png: bytes | None, png_problem: str = "") -> str:
    """One run's part of the page."""
    name = report["scenario"]["name"]
    rid = _run_id(report)
    r = report["run"]
    ok = report["passed"]
    rows = []
    for c in report["checks"]:
        cls = "pass" if c["passed"] else "fail"
        where = "" if c.get("worst_t_s") is None else f"t = {c['worst_t_s']:.3f} s"
        rows.append(f'<tr class="{cls}"><td class="result">{"PASS" if c["passed"] else "FAIL"}</td>'
                    f"<td>{_esc(c['name'])}</td><td>{_esc(_num(c['measured'], c['unit']))}</td>"
                    f"<td>{_esc(_num(c['limit'], c['unit']))}</td><td>{_esc(where)}</td>"
                    f"<td>{_esc(c.get('detail', ''))}</td></tr>")
    problems = "".join(f"<li>{_esc(p)}</li>" for p in r["problems"])
    img = (f'<img alt="panels of {_esc(name)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'
           if png else f'<p class="small">No panels: {_esc(png_problem or "not drawn")}</p>')
    return f"""<section id="run-{_esc(rid)}">
<h2>{_esc(rid)}: <span class="{'pass' if ok else 'fail'}">{'PASSED' if ok else 'FAILED'}</span></h2>
<p>{_esc(report['scenario'].get('description', ''))}</p>
<p class="small">{_esc(report['scenario']['file'])} &middot; outcome {_esc(r['outcome_text'])} at t =
{r['sim_time_s']:.3f} s simulated, {r['wall_time_s']:.2f} s wall &middot; airframe {_esc(r['airframe'])}
({_esc(r['model'])}) &middot; seed {_esc(r['seed'])} &middot; speed {_esc(r['speed'])}</p>
{f'<ul class="fail">{problems}</ul>' if problems else ''}
<table class="checks"><tr><th>result</th><th>check</th><th>measured</th><th>limit</th><th>worst at</th>
<th>detail</th></tr>
{''.join(rows)}
</table>
{img}
</section>
"""


def _run_id(report: Mapping[str, Any]) -> str:
    """``<name>.seed<N>``: one scenario's runs with several seeds are several sections."""
    return report.get("run_id") or report["scenario"]["name"]


def write_html(report_dir: str | Path, report: Mapping[str, Any], png: bytes | None,
               png_problem: str = "", *, rebuild: bool = True) -> Path:
    """Write the run's section and (``rebuild``) rebuild ``index.html`` of ``report_dir``; returns
    the page's path. A suite writes every section with ``rebuild=False`` and the page once, by
    :func:`rebuild_index`: the page is built from every report in the directory."""
    from mavsitl.files import write_atomically

    d = Path(report_dir)
    text = section_html(report, png, png_problem)
    write_atomically(d / f"{_run_id(report)}.section.html", lambda fh: fh.write(text.encode()))
    return rebuild_index(d) if rebuild else d / "index.html"


def rebuild_index(report_dir: str | Path, run_ids: Sequence[str] | None = None) -> Path:
    """``index.html`` of every ``*.report.json`` in ``report_dir`` (``run_ids``: of those runs only),
    each with its section, if written."""
    from mavsitl.files import write_atomically

    d = Path(report_dir)
    runs = []
    paths = (sorted(d.glob("*.report.json")) if run_ids is None
             else [d / f"{r}.report.json" for r in sorted(run_ids)])
    for rp in paths:
        try:
            rep = json.loads(rp.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        sec = d / f"{_run_id(rep)}.section.html"
        runs.append((rep, sec.read_text(encoding="utf-8") if sec.is_file() else ""))
    page = _page(runs)
    out = d / "index.html"
    write_atomically(out, lambda fh: fh.write(page.encode()))
    return out


def _page(runs: Sequence[tuple[Mapping[str, Any], str]]) -> str:
    rows = []
    for rep, _ in runs:
        r = rep["run"]
        ok = rep["passed"]
        name = _esc(rep["scenario"]["name"])
        verdict = "PASSED" if ok else "FAILED"
        rows.append(f'<tr class="{"pass" if ok else "fail"}"><td class="result">{verdict}'
                    f'</td><td><a href="#run-{_esc(_run_id(rep))}">{name}</a></td>'
                    f"<td>{_esc(r['outcome'])}</td><td>{rep['checks_passed']} / {rep['checks_total']}</td>"
                    f"<td>{r['sim_time_s']:.1f}</td><td>{_esc(r['airframe'])}</td><td>{_esc(r['seed'])}</td></tr>")
    n_fail = sum(not rep["passed"] for rep, _ in runs)
    version = runs[0][0].get("mavsitl_version", "") if runs else ""
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>mavsitl report: {len(runs)} runs, {n_fail} failed</title>
<style>{_STYLE}</style></head><body>
<h1>mavsitl report</h1>
<p class="small">{len(runs)} runs, {n_fail} failed &middot; mavsitl {_esc(version)}</p>
<table id="summary"><tr><th>result</th><th>scenario</th><th>outcome</th><th>checks passed</th>
<th>simulated s</th><th>airframe</th><th>seed</th></tr>
{''.join(rows)}
</table>
{''.join(sec for _, sec in runs)}
</body></html>
"""
