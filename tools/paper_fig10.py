"""Repeat the paper's Section 4 experiment (Fig. 10) and write a PNG plus the metrics.

    python tools/paper_fig10.py --out fig10.png [--text fig10.txt]

Same as ``mavsitl fig10``; see :mod:`mavsitl.cli.fig10` for the experiment and the metrics.
"""

from __future__ import annotations

import argparse
import sys

from mavsitl.cli import fig10

if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fig10.add_arguments(p)
    sys.exit(fig10.main(p.parse_args()))
