"""Progress of long work on a terminal: one line on stderr, rewritten in place, nothing when stderr is
not a TTY (a CI log or a pipe gets no carriage returns and no extra lines).

The standard library is enough for one line (rich or tqdm would be a dependency for it), and the
engine's timers give the simulated time without a hook per block.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

_MIN_WALL_S = 0.2  # redraw at most 5 times a second


class Progress:
    """``update(done)`` of ``total`` (units named by ``unit``); ``close()`` ends the line."""

    def __init__(self, total: float, label: str, unit: str = "s", stream: TextIO | None = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)()) and total > 0
        self.total, self.label, self.unit = float(total), label, unit
        self._t0 = time.monotonic()
        self._last = 0.0
        self._drawn = False

    def update(self, done: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < _MIN_WALL_S and done < self.total:
            return
        self._last = now
        frac = min(max(done / self.total, 0.0), 1.0)
        width = 30
        bar = "#" * int(frac * width)
        rate = done / (now - self._t0) if now > self._t0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("nan")
        unit = "" if self.unit == "" else f" {self.unit}"
        self.stream.write(f"\r{self.label} [{bar:<{width}}] {frac * 100:5.1f} %  {done:.0f}/{self.total:.0f}"
                          f"{unit}  eta {eta:4.0f} s ")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False


def engine_progress(engine: Any, until_us: int, label: str,
                    stream: TextIO | None = None) -> Callable[[], None]:
    """Show the simulated time of ``engine`` against ``until_us`` (a timer every simulated second);
    returns the function that removes it and ends the line. Nothing at all when not on a TTY."""
    bar = Progress((until_us - engine.t_us) * 1e-6, label, "s simulated", stream)
    if not bar.enabled:
        return lambda: None
    t0 = engine.t_us

    def tick(e: Any) -> int:
        bar.update((e.t_us - t0) * 1e-6)
        return e.t_us + 1_000_000

    remove = engine.add_timer(tick, t0 + 1_000_000)

    def done() -> None:
        remove()
        bar.update((engine.t_us - t0) * 1e-6)
        bar.close()

    return done
