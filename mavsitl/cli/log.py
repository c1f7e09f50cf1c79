"""`mavsitl log FILE`: summarize a log of any format, or convert it (``--to OUT``) to another.

The summary: duration, airframe, model, seed, autopilot, the maxima of altitude, speed and tilt with
their times, touchdowns and crashes, sensors and their rates, and the events (arming, modes, the
autopilot's texts). ``--json`` prints it as JSON. A conversion shows progress on a terminal.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from mavsitl.cli import UserError, check_log_output


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE",
                   help="a log: .npz (or a killed run's .npz.partial.npy), .csv, .mcap or .tlog")
    p.add_argument("--to", default=None, metavar="OUT",
                   help="convert to OUT (the extension picks the format: .npz, .csv, .mcap, .tlog)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--events", type=int, default=20, metavar="N", help="events to list (default 20)")


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def main(args: argparse.Namespace) -> int:
    from mavsitl.engine.logformats.read import read_log
    from mavsitl.engine.logformats.summary import convert, format_summary, summarize

    if not args.file:
        raise UserError("FILE: expected a log file, got ''")
    src = Path(args.file)
    if not src.exists():
        raise UserError(f"FILE: {args.file}: no such file")
    if args.to is not None:
        check_log_output(args.to, "--to")
        if Path(args.to).resolve() == src.resolve():
            raise UserError(f"--to: {args.to} is the file being read")
    if args.events < 0:
        raise UserError(f"--events: expected a count >= 0, got {args.events}")
    import zipfile

    try:
        data = read_log(src)
    except (ValueError, OSError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        text = str(exc)
        # The readers' own messages name the file already ("'x.tlog': not a MAVLink telemetry log").
        if str(src) in text:
            raise UserError(f"FILE: {text}") from None
        raise UserError(f"FILE: {args.file}: cannot read it as a log ({text})") from None
    if args.to is None:
        s = summarize(data)
        print(json.dumps(_clean(s), indent=2, allow_nan=False) if args.json
              else format_summary(s, args.events))
        return 0
    from mavsitl.cli.progress import Progress

    bar: list[Progress] = []

    def progress(done: int, total: int) -> None:
        if not bar:
            bar.append(Progress(total, f"converting to {args.to}", "records"))
        bar[0].update(done)

    try:
        w = convert(data, args.to, progress=progress)
    except (ValueError, OSError) as exc:
        raise UserError(f"--to: {exc}") from None
    finally:
        if bar:
            bar[0].close()
    streams = getattr(w, "sample_counts", None) or {}
    print(f"mavsitl log: {args.file} -> {args.to}: {w.n} rows"
          + (", " + ", ".join(f"{k} {v}" for k, v in streams.items()) if streams else ""))
    return 0
