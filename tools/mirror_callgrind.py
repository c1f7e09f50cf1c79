"""What the Zenoh mirror costs the simulator loop, in instructions and cache misses: deterministic.

`mavsitl bench`'s zenoh_overhead_pct is wall time, and on a noisy 2-core VM two runs of the same code
differ by ±1.5 points, which hides most changes to the mirror. This tool runs the loop under
valgrind's callgrind instead: two twin simulators (same airframe, seed and flight) run the same
simulated seconds, one with the mirror attached, one without, alternating in one process with the
garbage collector frozen; callgrind counts
each phase's instructions (and, with ``--cache-sim``, its L1 and last-level misses). The difference
per simulated second is the mirror's cost on the loop; the same run twice gives the same figures
within ~1 %.

    python tools/mirror_callgrind.py                 # instructions only (~30 s)
    python tools/mirror_callgrind.py --cache-sim     # and simulated cache misses (~60 s)
    python tools/mirror_callgrind.py --phases 3 --seconds 2

Needs valgrind with its headers (``apt-get install valgrind``) and a C compiler: a 3-function helper
library (``CALLGRIND_ZERO_STATS`` / ``CALLGRIND_DUMP_STATS_AT`` around each phase) is compiled into a
temporary directory. Under valgrind the loop runs ~50× slower, so the mirror's wall-clock burst timer
would release at every batch; the tool shows it emulated wall time instead (simulated time divided by
``--rtf``, the real-time factor of a run at full speed, 60 by default), so releases come as often as in
a real run. Each phase attaches and detaches the mirror, as each run of the bench does. Zenoh's own
threads run in the same process and are counted too (callgrind counts every thread); a subscriber is
not started, so Zenoh drops every message at once and what is counted is the loop's share.
"""

from __future__ import annotations

import argparse
import ctypes
import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile

HELPER_C = r"""
#include <valgrind/callgrind.h>
void vg_start(void) { CALLGRIND_START_INSTRUMENTATION; }
void vg_zero(void) { CALLGRIND_ZERO_STATS; }
void vg_dump(const char *s) { CALLGRIND_DUMP_STATS_AT(s); }
"""


def _build_helper(workdir: str) -> str:
    src, lib = os.path.join(workdir, "vgctl.c"), os.path.join(workdir, "libvgctl.so")
    with open(src, "w") as fh:
        fh.write(HELPER_C)
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise SystemExit("mirror_callgrind: no C compiler (cc/gcc) to build the callgrind helper")
    out = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", lib, src], capture_output=True, text=True,
                         timeout=60)
    if out.returncode != 0:
        raise SystemExit("mirror_callgrind: cannot build the helper (valgrind headers missing?):\n"
                         f"{out.stderr}")
    return lib


def _measure(helper: str, phases: int, seconds: float, rtf: float) -> None:
    """The part that runs under valgrind."""
    import gc
    import time

    import mavsitl.link.zenoh_mirror as M
    from mavsitl.bench import hovering_simulator
    from mavsitl.engine.simulator import BLOCK_US

    vg = ctypes.CDLL(helper)
    # Twins (the bench's loop): the workload drifts with the flight by ~2 % from phase to phase, so
    # each phase pair runs the same simulated seconds, one twin always off, the other always on.
    sim_off, sim_on = hovering_simulator(), hovering_simulator()

    class EmulatedWall:
        def __getattr__(self, name: str):
            return getattr(time, name)

        def perf_counter(self) -> float:
            return sim_on.t_us * 1e-6 / rtf

    M.time = EmulatedWall()  # the mirror's burst timer only
    port = M.free_loopback_port()
    mirror = M.ZenohMirror.open(M.ZenohOptions(vehicle="callgrind", listen=(f"tcp/127.0.0.1:{port}",)),
                                {"airframe": "pelican", "airframe_params": {}, "run": {}}, home=sim_on.home)
    if mirror is None:
        raise SystemExit("mirror_callgrind: the mirror did not open")
    ticks = int(seconds * 1e6) // BLOCK_US

    def run(on: bool) -> None:
        sim = sim_on if on else sim_off
        detach = M.attach_simulator(mirror, sim) if on else None
        for _ in range(ticks):
            sim.tick()
        if detach is not None:
            detach()

    try:
        run(False)
        run(True)
        mirror.flush()
        gc.collect()
        gc.freeze()
        gc.disable()
        vg.vg_start()
        vg.vg_zero()
        for i in range(phases):
            for on in (False, True):
                run(on)
                vg.vg_dump(f"{'on' if on else 'off'}-{i}".encode())
                vg.vg_zero()
    finally:
        mirror.close()
        sim_off.close()
        sim_on.close()


def _summarize(prefix: str, seconds: float) -> str:
    # phase → dump number → thread → summary counts; thread 1 is the loop's (Python's main thread), the
    # others are Zenoh's, which work on the other core while the loop goes on.
    dumps: dict[str, dict[str, dict[int, list[int]]]] = {"off": {}, "on": {}}
    events: list[str] = []
    for path in sorted(glob.glob(prefix + ".*")):
        with open(path) as fh:
            text = fh.read()
        m = re.search(r"Client Request: (on|off)-(\d+)", text)
        if not m:
            continue
        events = re.search(r"^events: (.*)$", text, re.M).group(1).split()
        summary = re.search(r"^summary: (.*)$", text, re.M).group(1)
        thread = re.search(r"^thread: (\d+)", text, re.M)
        dumps[m.group(1)].setdefault(m.group(2), {})[int(thread.group(1)) if thread else 1] = \
            [int(x) for x in summary.split()]
    if not dumps["off"] or len(dumps["off"]) != len(dumps["on"]):
        raise SystemExit(f"mirror_callgrind: no complete phase pairs in {prefix}.*")
    n = len(dumps["off"])
    lines = [f"{n} phase pairs of {seconds:g} simulated s; the mirror's cost per simulated second:"]
    for who, pick in (("loop thread", lambda t: t == 1), ("Zenoh's threads", lambda t: t != 1)):
        phases = {ph: [[sum(c[j] for t, c in threads.items() if pick(t)) for j in range(len(events))]
                       for _, threads in sorted(d.items())] for ph, d in dumps.items()}
        for j, event in enumerate(events):
            off = sum(p[j] for p in phases["off"]) / n
            on = sum(p[j] for p in phases["on"]) / n
            per_pair = ", ".join(f"{(b[j] - a[j]) / seconds / 1e3:.0f}k"
                                 for a, b in zip(phases["off"], phases["on"], strict=True))
            share = f"{100 * (on - off) / off:5.2f} % of their {off / seconds / 1e6:.1f} M/s" if off else "-"
            lines.append(f"  {who:15s} {event:5s} {(on - off) / seconds / 1e3:8.0f}k/s  ({share}; "
                         f"per pair {per_pair})")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--phases", type=int, default=3, help="off/on phase pairs (default 3)")
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per phase (default 2)")
    ap.add_argument("--rtf", type=float, default=60.0,
                    help="real-time factor the burst timer sees (default 60)")
    ap.add_argument("--cache-sim", action="store_true", help="also count simulated cache misses (2× slower)")
    ap.add_argument("--measure", metavar="HELPER", help=argparse.SUPPRESS)  # the run under valgrind
    args = ap.parse_args()
    if args.phases < 1 or args.seconds <= 0 or args.rtf <= 0:
        ap.error("--phases, --seconds and --rtf must be positive")
    if args.measure:
        _measure(args.measure, args.phases, args.seconds, args.rtf)
        return 0
    if shutil.which("valgrind") is None:
        raise SystemExit("mirror_callgrind: valgrind is not installed (apt-get install valgrind)")
    with tempfile.TemporaryDirectory(prefix="mirror-callgrind-") as tmp:
        helper = _build_helper(tmp)
        prefix = os.path.join(tmp, "cg")
        cmd = ["valgrind", "--tool=callgrind", "--instr-atstart=no", "--separate-threads=yes",
               f"--cache-sim={'yes' if args.cache_sim else 'no'}", f"--callgrind-out-file={prefix}",
               sys.executable, os.path.abspath(__file__), "--measure", helper,
               "--phases", str(args.phases), "--seconds", str(args.seconds), "--rtf", str(args.rtf)]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
        if out.returncode != 0:
            sys.stderr.write(out.stderr[-4000:])
            raise SystemExit(f"mirror_callgrind: the run under valgrind failed (exit {out.returncode})")
        print(_summarize(prefix, args.seconds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
