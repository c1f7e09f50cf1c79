"""The HTML report of `mavsitl mission --report-dir`: one self-contained page for the runs sent to a
directory, rendered in headless Chromium (Debian's `chromium`, installed by .ci/run; the rendering
test is skipped, saying so, where it is not installed)."""

from __future__ import annotations

import html.parser
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SQUARE = ROOT / "examples" / "square.toml"


class _Page(html.parser.HTMLParser):
    """The rows of the summary table, every <img> source and every external reference."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self.row_classes: list[str] = []
        self.imgs: list[str] = []
        self.external: list[str] = []
        self._in_summary = False
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table" and a.get("id") == "summary":
            self._in_summary = True
        elif self._in_summary and tag == "tr":
            self.rows.append([])
            self.row_classes.append(a.get("class", ""))
        elif self._in_summary and tag == "td":
            self._cell = []
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        for k in ("src", "href"):
            v = a.get(k) or ""
            if v and not v.startswith(("data:", "#")):
                self.external.append(v)

    def handle_endtag(self, tag):
        if tag == "table" and self._in_summary:
            self._in_summary = False
        elif tag == "td" and self._cell is not None:
            self.rows[-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """Two runs into one directory: the square (passes) and a copy whose tilt limit it must break."""
    d = tmp_path_factory.mktemp("report")
    failing = d / "tilted.toml"
    text = SQUARE.read_text().replace('name = "square"', 'name = "tilted"')
    text = re.sub(r'(check = "max_tilt_deg"\nlimit = )[0-9.]+', r"\g<1>5.0", text)
    assert 'limit = 5.0' in text
    failing.write_text(text)
    rep = d / "rep"
    rcs = {}
    for scn in (SQUARE, failing):
        p = subprocess.run([sys.executable, "-m", "mavsitl.cli", "mission", str(scn), "--report-dir",
                            str(rep), "--plot"], capture_output=True, text=True, timeout=300, cwd=d)
        rcs[scn.stem] = p.returncode
        assert p.returncode in (0, 1), p.stderr
    return {"dir": rep, "rcs": rcs}


def _want_rows(report_dir: Path) -> dict[str, list[str]]:
    """The summary row each run's report JSON asks for."""
    want = {}
    for name in ("square", "tilted"):
        rep = json.loads(next(report_dir.glob(f"{name}.seed*.report.json")).read_text())
        want[name] = ["PASSED" if rep["passed"] else "FAILED", name, rep["run"]["outcome"],
                      f"{rep['checks_passed']} / {rep['checks_total']}", f"{rep['run']['sim_time_s']:.1f}",
                      rep["run"]["airframe"], str(rep["run"]["seed"])]
    return want


def test_page_is_self_contained_and_its_summary_matches_the_runs(report):
    page = (report["dir"] / "index.html").read_text()
    parser = _Page()
    parser.feed(page)
    assert parser.external == []  # no network, nothing beside the page
    assert len(parser.imgs) == 2 and all(s.startswith("data:image/png;base64,") for s in parser.imgs)
    rows = [r for r in parser.rows if r]
    want = _want_rows(report["dir"])
    assert sorted(rows) == sorted(want.values())
    assert want["square"][0] == "PASSED" and report["rcs"]["square"] == 0
    assert want["tilted"][0] == "FAILED" and report["rcs"]["tilted"] == 1
    # The failed check is red in its run's table, with where its worst value was.
    assert re.search(r'<tr class="fail"><td class="result">FAIL</td><td>max_tilt_deg</td>.*?t = \d+\.\d{3} s',
                     page)


def test_failed_check_is_red_on_its_panel(report):
    import base64
    import io

    import matplotlib.image

    page = (report["dir"] / "index.html").read_text()
    parser = _Page()
    parser.feed(page)
    pngs = [matplotlib.image.imread(io.BytesIO(base64.b64decode(s.split(",", 1)[1]))) for s in parser.imgs]

    def red(img) -> int:
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        return int(np.sum((r > 0.9) & (g < 0.15) & (b < 0.15)))

    # Pure red is only drawn for a failure: none in the passing run's panels, plenty in the failing one's.
    counts = sorted(red(p) for p in pngs)
    assert counts[0] == 0 and counts[1] > 300, counts
    png = matplotlib.image.imread(next(report["dir"].glob("tilted.seed*.png")))  # --plot: the same panels
    assert red(png) > 300


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="Debian's chromium is not installed (.ci/run installs it: "
                    "apt-get install chromium)")
def test_page_renders_in_headless_chromium(report, tmp_path):
    import matplotlib.image

    shot = tmp_path / "shot.png"
    cmd = [_chromium(), "--headless", "--disable-gpu", "--no-sandbox", "--hide-scrollbars",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,2400",
           (report["dir"] / "index.html").as_uri()]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)  # chromium's own children too: its session is its own
            p.wait(10)
    assert shot.is_file(), f"chromium wrote no screenshot (rc {p.returncode})"
    # The page as Chromium built it (its DOM after parsing, not our text): the summary's rows are the
    # runs'.
    dom = subprocess.Popen([_chromium(), "--headless", "--disable-gpu", "--no-sandbox",
                            f"--user-data-dir={tmp_path / 'profile-dom'}", "--dump-dom",
                            (report["dir"] / "index.html").as_uri()],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, text=True)
    try:
        out, _ = dom.communicate(timeout=120)
    finally:
        if dom.poll() is None:
            os.killpg(dom.pid, signal.SIGKILL)
            dom.wait(10)
    parser = _Page()
    parser.feed(out)
    assert sorted(r for r in parser.rows if r) == sorted(_want_rows(report["dir"]).values()), out[:2000]
    assert len(parser.imgs) == 2
    img = matplotlib.image.imread(shot)
    assert img.shape[:2] == (2400, 1280)
    gray = img[..., :3].mean(axis=2)
    assert gray.std() > 0.05  # not a blank page
    # The page's pass/fail colours are there: the summary's green and red cells.
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    assert np.sum((g > 0.8) & (r < 0.95) & (b < 0.95) & (g - r > 0.05)) > 100
    assert np.sum((r > 0.95) & (g < 0.9) & (b < 0.9) & (r - g > 0.05)) > 100


def _synthetic_run(failed: bool):
    """A 20 s hover log whose tilt peaks at 8 deg at t = 12 s, and a max_tilt_deg check of 5 deg whose
    worst value is there."""
    import types

    from mavsitl.scenario import CheckResult

    n = 1001
    t = np.linspace(0.0, 20.0, n)
    tilt = np.radians(8.0) * np.exp(-((t - 12.0) / 0.5) ** 2)
    q = np.column_stack([np.cos(tilt / 2), np.sin(tilt / 2), np.zeros(n), np.zeros(n)])
    p = np.column_stack([np.zeros(n), np.zeros(n), -np.minimum(t, 5.0) * 2.0])
    lg = types.SimpleNamespace(
        n=n, t_s=t, p_ned_m=p, est_p_ned_m=p + 0.05, sp_p_ned_m=p, v_ned_m_s=np.zeros((n, 3)), q_nb_wxyz=q,
        est_q_nb_wxyz=q, u=np.full((n, 4), 0.5), battery_V=np.full(n, np.nan),
        battery_remaining=np.full(n, np.nan), wind_ned_m_s=np.zeros((n, 3)))
    check = CheckResult(name="max tilt", check="max_tilt_deg", measured=8.0, limit=5.0, unit="deg",
                        passed=not failed, worst_t_s=12.0)
    return {"name": "synthetic", "title": "synthetic", "passed": not failed, "log": lg, "plan": None,
            "waypoints_ne_m": None, "checks": [check], "marks": []}


def _red_column(fig, ax, t_s: float) -> float:
    """Of the pixels of the panel ``ax`` in the column of time ``t_s`` (3 px wide), the red share."""
    import io

    import matplotlib.image

    buf = io.BytesIO()
    fig.savefig(buf, format="png")  # as figure_png does
    img = matplotlib.image.imread(io.BytesIO(buf.getvalue()))
    h = img.shape[0]
    x = int(round(ax.transData.transform((t_s, 0.0))[0]))
    box = ax.get_window_extent()
    rows = slice(int(h - box.y1) + 3, int(h - box.y0) - 3)  # the panel's inside, frame left out
    col = img[rows, x - 1: x + 2, :3]
    red = (col[..., 0] > 0.85) & (col[..., 1] < 0.25) & (col[..., 2] < 0.25)
    return float(red.any(axis=1).mean())


def test_a_failed_check_is_a_red_line_at_its_worst_time_on_its_own_panel():
    """Sampled in the PNG's pixels: the tilt panel's column at t = 12 s is red from top to bottom (a
    legend may cover a little), the same column of another panel is not, and nothing is red there when
    the check passed."""
    from mavsitl.report import figure

    fig, ax = figure(_synthetic_run(failed=True))
    assert _red_column(fig, ax["tilt"], 12.0) > 0.8
    assert _red_column(fig, ax["tilt"], 4.0) < 0.1  # not a red panel: the mark is at the worst time
    assert _red_column(fig, ax["u"], 12.0) < 0.1  # not on every panel
    reds = [ln for ln in ax["tilt"].get_lines() if ln.get_color() == "red"]
    assert any(list(ln.get_xdata()) == [12.0, 12.0] for ln in reds)  # the vertical line at worst_t_s
    ring = [ln for ln in reds if ln.get_marker() == "o"]
    assert ring and ring[0].get_ydata()[0] == pytest.approx(8.0, abs=0.05)  # on the curve, at the peak
    fig_ok, ax_ok = figure(_synthetic_run(failed=False))
    assert _red_column(fig_ok, ax_ok["tilt"], 12.0) < 0.1
