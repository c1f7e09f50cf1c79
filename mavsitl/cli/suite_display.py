"""What a person sees of a suite: a live progress line on a terminal, one plain line per finished run
elsewhere (a CI log), and at the end the summary table and the statistics of each sweep.

The standard library is enough for one line rewritten in place (as :mod:`mavsitl.cli.progress`);
rich would be a dependency for it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any, TextIO

_MIN_WALL_S = 0.2  # redraw at most 5 times a second
_TABLE_ROWS_MAX = 50  # above this many runs the table lists the failed ones only


class SuiteProgress:
    """``finished(outcome)`` as each run ends; ``close()`` at the end. ``running`` is the pool's width
    (None: unknown, on a cluster)."""

    def __init__(self, total: int, running: int | None, *, quiet: bool = False,
                 stream: TextIO | None = None) -> None:
        self.stream = sys.stdout if stream is None else stream
        self.quiet = quiet
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) and not quiet
        self.total, self.width = total, running
        self.done = self.failed = 0
        self.sim_s = 0.0
        self._t0 = time.monotonic()
        self._last = 0.0
        self._drawn = False

    def finished(self, o: Any) -> None:
        self.done += 1
        self.failed += not o.passed
        self.sim_s += o.sim_s
        if self.quiet:
            return
        self._clear()
        self.stream.write(run_line(o) + "\n")
        self._draw(force=True)
        self.stream.flush()

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write("\r\033[K")
            self._drawn = False

    def _draw(self, force: bool = False) -> None:
        if not self.tty:
            return
        now = time.monotonic()
        if not force and now - self._last < _MIN_WALL_S:
            return
        self._last = now
        wall = now - self._t0
        rate = self.sim_s / wall if wall > 0 else 0.0
        left = self.total - self.done
        eta = wall / self.done * left if self.done else float("nan")
        running = "" if self.width is None else f", {min(self.width, left)} running"
        self.stream.write(f"\r{self.done}/{self.total} done, {self.failed} failed{running}, "
                          f"{rate:.0f} sim s/s, eta {eta:.0f} s")
        self._drawn = True

    def close(self) -> None:
        self._clear()
        self.stream.flush()


def run_line(o: Any) -> str:
    """One finished run: verdict, name, simulated and wall time, and what failed."""
    head = (f"{'PASS' if o.passed else 'FAIL'}  {o.name:<36} {o.sim_s:8.1f} s sim {o.wall_s:7.2f} s wall"
            f"  RTF {o.real_time_factor:6.1f}")
    if o.passed:
        return head + (f"  [{o.verdict}]" if o.verdict else "")
    more = f"; +{len(o.failed) - 3} more" if len(o.failed) > 3 else ""
    return head + "  [" + "; ".join(o.failed[:3]) + more + "]"


def print_summary(outcomes: Sequence[Any], load_errors: Sequence[Any], stream: TextIO | None = None) -> None:
    """The table of every run (of the failed ones only, above 50 runs)."""
    out = sys.stdout if stream is None else stream
    rows = sorted(outcomes, key=lambda o: o.index)
    shown = rows if len(rows) <= _TABLE_ROWS_MAX else [o for o in rows if not o.passed]
    out.write(f"\n{'scenario':<28} {'seed':>6}  {'result':<6} {'wall s':>7} {'RTF':>7}  failing checks "
              "(measured vs limit)\n")
    for o in shown:
        what = "; ".join(o.failed) if not o.passed else (o.verdict or "")
        out.write(f"{o.scenario:<28} {o.seed:>6}  {'PASS' if o.passed else 'FAIL':<6} {o.wall_s:7.2f} "
                  f"{o.real_time_factor:7.1f}  {what}\n")
    for e in load_errors:
        out.write(f"{e.name:<28} {'-':>6}  {'ERROR':<6} {'':>7} {'':>7}  {e.message}\n")
    if len(shown) < len(rows):
        out.write(f"... {len(rows) - len(shown)} passed runs not listed (see the JUnit file and the "
                  "reports)\n")


def print_statistics(stats: Mapping[str, Mapping[str, Any]], stream: TextIO | None = None) -> None:
    """For each scenario flown with more than one seed: its pass rate with the Wilson 95 % interval,
    and min / p50 / p95 / max of each numeric check."""
    out = sys.stdout if stream is None else stream
    for name, st in stats.items():
        if st["runs"] < 2:
            continue
        lo, hi = st["pass_rate_wilson95"]
        out.write(f"\n{name}: {st['passed']} of {st['runs']} passed, pass rate {st['pass_rate'] * 100:.1f} % "
                  f"(Wilson 95 %: {lo * 100:.1f} to {hi * 100:.1f} %)\n")
        if st["checks"]:
            out.write(f"  {'check':<30} {'min':>10} {'p50':>10} {'p95':>10} {'max':>10}\n")
        for c, q in st["checks"].items():
            out.write(f"  {c:<30} {q['min']:10.4g} {q['p50']:10.4g} {q['p95']:10.4g} {q['max']:10.4g}\n")
