"""The tree's layout and lint, as CI checks them (.ci/run): the layers contract of [tool.importlinter]
holds and `ruff check .` is clean. Each test is skipped when its tool is not installed (the test extra
installs both)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str) -> str:
    """The executable `name`: next to this interpreter (its venv's bin/, also when the venv is not
    activated), else on PATH; skips the test when it is in neither."""
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    exe = shutil.which(name, path=path)
    if exe is None:
        pytest.skip(f"{name} is not installed (pip install '.[test]' installs it)")
    return exe


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.mark.timeout(120)
def test_import_layers_contract_is_kept():
    out = _run(_tool("lint-imports"))
    report = out.stdout + out.stderr
    assert out.returncode == 0, report
    m = re.search(r"Contracts: (\d+) kept, (\d+) broken", report)
    assert m is not None, report
    assert int(m.group(1)) >= 1 and m.group(2) == "0", report


@pytest.mark.timeout(120)
def test_ruff_check_is_clean():
    out = _run(_tool("ruff"), "check", ".")
    assert out.returncode == 0, out.stdout + out.stderr
