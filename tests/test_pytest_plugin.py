"""The pytest plugin (mavsitl/pytest_plugin.py): collected scenario items, and the fixture."""

from __future__ import annotations

import textwrap
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from test_scenario_suite import hop

HOP_TABLE = {
    "airframe": "iris",
    "duration_s": 60.0,
    "actions": [
        {"on": "prearm_ok", "do": "arm"},
        {"on": "armed", "do": "takeoff", "alt_m": 3.0},
        {"on": "takeoff_complete", "do": "land"},
    ],
    "assert": [{"check": "max_altitude_m", "limit": 4.0}, {"check": "no_crash"}],
}


def test_the_fixture_flies_an_inline_table_as_the_file_would(mavsitl_scenario, tmp_path):
    r = mavsitl_scenario(HOP_TABLE, seed=2)
    assert r.passed, r.summary()
    # The check is the log's own maximum altitude above home (truth, −p_D), recomputed here.
    assert r.check("max_altitude_m").measured == pytest.approx(
        float(np.max(-r.run.log.p_ned_m[:, 2])), abs=1e-12
    )
    assert 2.8 < r.check("max_altitude_m").measured < 3.5 and r.name == "inline.seed2"
    # The same table as a file flies the same run.
    f = hop(tmp_path / "hop.toml")
    assert [c.measured for c in mavsitl_scenario(f, seed=2).checks] == [c.measured for c in r.checks]


def test_pytest_collects_every_scenario_below_a_directory_as_items(pytester):
    d = pytester.path / "flights"
    hop(d / "good.toml")
    hop(d / "deep" / "low.toml", alt_limit=2.0)
    (d / "deep" / "broken.toml").write_text('duration_s = 10\n[[mission.items]]\ncommand = "Takeoff"\n')
    (d / "airframe.toml").write_text('name = "a"\nmass_kg = 1.0\n')
    pytester.makepyfile(test_unit="def test_plain():\n    assert 1 + 1 == 2\n")
    junit = pytester.path / "j.xml"
    res = pytester.runpytest_subprocess(
        "--mavsitl-scenarios",
        str(d),
        "--mavsitl-seeds",
        "1,2",
        "-p",
        "no:cacheprovider",
        f"--junitxml={junit}",
        "-rf",
        timeout=600,
    )
    # good ×2 and the plain unit test pass; low ×2 and the broken file fail; the airframe is no item.
    res.assert_outcomes(passed=3, failed=3)
    out = res.stdout.str()
    assert (
        "FAIL  max_altitude_m" in out and f"re-run: mavsitl mission {d / 'deep' / 'low.toml'} --seed 2" in out
    )
    assert "field 'mission.items[0].command'" in out
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    assert sorted(cases) == ["broken", "good.seed1", "good.seed2", "low.seed1", "low.seed2", "test_plain"]
    props = {p.get("name"): p.get("value") for p in cases["good.seed1"].iter("property")}
    assert 2.8 < float(props["max_altitude_m"]) < 3.5
    # -k selects among them as among any items.
    res = pytester.runpytest_subprocess(
        "--mavsitl-scenarios", str(d), "-k", "good", "-p", "no:cacheprovider", timeout=600
    )
    res.assert_outcomes(passed=1, deselected=3)
    # The items are marked: -m "not mavsitl" leaves the flights out and runs the unit tests.
    res = pytester.runpytest_subprocess(
        f"--mavsitl-scenarios={d}",
        "-m",
        "not mavsitl",
        "-p",
        "no:cacheprovider",
        "--strict-markers",
        timeout=600,
    )
    res.assert_outcomes(passed=1, deselected=3)  # good, low, broken (one seed each)


def test_a_missing_scenario_directory_is_a_usage_error(pytester):
    res = pytester.runpytest_subprocess("--mavsitl-scenarios", "nope", timeout=120)
    assert res.ret == pytest.ExitCode.USAGE_ERROR
    assert "--mavsitl-scenarios: nope is not a directory" in res.stderr.str()


def test_loading_the_plugin_imports_no_simulator():
    import subprocess
    import sys

    code = textwrap.dedent("""
        import sys
        import mavsitl.pytest_plugin
        heavy = [m for m in ("numpy", "mavsitl.scenario", "mavsitl.engine") if m in sys.modules]
        print(heavy)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stderr
