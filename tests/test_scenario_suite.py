"""Scenario suites (#17): paths, seeds, dispersions, the process pool, merged JUnit, statistics,
expected failures, and what a user trips over in a scenario file."""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mavsitl import cli
from mavsitl.config import ConfigError
from mavsitl.scenario import dispersions as D
from mavsitl.scenario.spec import load_scenario, parse_seeds, safe_name
from mavsitl.scenario.suite import _percentile, expand_paths, statistics, wilson_interval

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

# A short flight (17 s simulated): up to 3 m on the iris, down again.
HOP = """
description = "hop to 3 m and land"
airframe = "iris"
duration_s = 60.0
{extra}
[[actions]]
on = "prearm_ok"
do = "arm"
[[actions]]
on = "armed"
do = "takeoff"
alt_m = 3.0
[[actions]]
on = "takeoff_complete"
do = "land"
[[assert]]
check = "max_altitude_m"
limit = {alt_limit}
[[assert]]
check = "no_crash"
"""


def hop(path: Path, extra: str = "", alt_limit: float = 4.0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(HOP.format(extra=extra, alt_limit=alt_limit)))
    return path


# Paths and seeds -------------------------------------------------------------------------------------


def test_paths_expand_files_directories_and_globs_sorted_and_skip_what_is_not_a_scenario(tmp_path):
    a = hop(tmp_path / "d" / "b.toml")
    b = hop(tmp_path / "d" / "sub" / "a.toml")
    (tmp_path / "d" / "airframe.toml").write_text('name = "x"\nmass_kg = 1.0\n')
    (tmp_path / "d" / ".hidden").mkdir()
    hop(tmp_path / "d" / ".hidden" / "c.toml")
    c = hop(tmp_path / "e.toml")
    files, problems, notes = expand_paths([str(tmp_path / "d"), str(tmp_path / "*.toml"), str(a)])
    # The directory's scenarios sorted by path (b.toml before sub/a.toml), then the glob; a repeat once.
    assert files == [a, b, c] and problems == []
    assert notes == [
        f"{tmp_path / 'd' / 'airframe.toml'}: skipped (not a scenario file: no duration_s, actions, assert "
        "or mission)"
    ]
    # A scenario that forgot its duration_s is kept, to fail loading with the field named.
    (tmp_path / "d" / "forgot.toml").write_text('[[actions]]\non = "prearm_ok"\ndo = "arm"\n')
    assert tmp_path / "d" / "forgot.toml" in expand_paths([str(tmp_path / "d")])[0]
    got, problems, _ = expand_paths(
        [str(tmp_path / "nothing*.toml"), str(tmp_path / "missing.toml"), str(tmp_path / "d" / ".hidden")]
    )
    # A hidden directory named on the command line is searched (only those met below one are not).
    assert got == [tmp_path / "d" / ".hidden" / "c.toml"]
    assert problems == [
        f"{tmp_path}/nothing*.toml: matches no file",
        f"{tmp_path}/missing.toml: file not found",
    ]
    (tmp_path / "empty").mkdir()
    assert expand_paths([str(tmp_path / "empty")])[1] == [
        f"{tmp_path}/empty: a directory with no scenario file (*.toml with duration_s) below it"
    ]


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("1..4", (1, 2, 3, 4)),
        ("7", (7,)),
        ("3, 1,2", (3, 1, 2)),
        ([5, 6], (5, 6)),
        (9, (9,)),
    ],
)
def test_seed_lists(text, want):
    assert parse_seeds(text, "--seeds") == want


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("4..1", "ends before it starts"),
        ("1..x", "'A..B' or 'A,B,C'"),
        ("1,1", "listed twice"),
        ([], "non-empty"),
        ([-1], "integer from 0"),
        ("0..100000", "more than 100000"),
        (True, "expected seeds"),
    ],
)
def test_bad_seed_lists_name_what_is_wrong(text, why):
    with pytest.raises(ConfigError, match="--seeds: .*" + why.replace("(", r"\(").replace(".", r"\.")):
        parse_seeds(text, "--seeds")


# Statistics -----------------------------------------------------------------------------------------


def test_wilson_interval_is_where_the_score_statistic_equals_z():
    # A second implementation: the Wilson bounds are the rates p at which |k/n − p| / sqrt(p(1 − p)/n)
    # equals z = Φ⁻¹(0.975); found here by root bracketing on each side of k/n.
    from scipy.optimize import brentq
    from scipy.stats import norm

    z = norm.ppf(0.975)
    for k, n in ((8, 10), (0, 10), (50, 50), (1, 3), (37, 100)):
        f = lambda p, k=k, n=n: (k / n - p) ** 2 - z * z * p * (1 - p) / n  # noqa: E731
        # f is 0 at p = k/n itself: each bracket starts just off it.
        lo = 0.0 if k == 0 else brentq(f, 1e-15, min(k / n, 1 - 1e-9), xtol=1e-14)
        hi = 1.0 if k == n else brentq(f, max(k / n, 1e-9), 1 - 1e-15, xtol=1e-14)
        got = wilson_interval(k, n)
        assert got == pytest.approx((lo, hi), abs=1e-12), (k, n)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_percentiles_match_numpy():
    rng = np.random.default_rng(4)
    for n in (1, 2, 7, 50):
        v = sorted(rng.normal(size=n).tolist())
        for q in (0.0, 0.5, 0.95, 1.0):
            assert _percentile(v, q) == pytest.approx(float(np.percentile(v, q * 100)), rel=1e-12, abs=1e-15)


# Dispersions ----------------------------------------------------------------------------------------


def test_draws_come_from_the_seed_alone_and_stay_in_their_distribution():
    disp = D.parse(
        {
            "mass": {"sigma_pct": 5},
            "inertia": {"uniform_pct": 10},
            "wind_speed_m_s": {"uniform": [2, 6]},
            "home_alt_msl_m": {"normal": [400, 50]},
        },
        "f",
    )
    assert D.draw(disp, 3) == D.draw(disp, 3) and D.draw(disp, 3) != D.draw(disp, 4)
    draws = [D.draw(disp, s) for s in range(4000)]
    mass = np.array([d["mass"] for d in draws])
    inertia = np.array([d["inertia"] for d in draws])
    wind = np.array([d["wind_speed_m_s"] for d in draws])
    alt = np.array([d["home_alt_msl_m"] for d in draws])
    # Truncated at 3 σ: the σ of the draws is 0.9866 σ (1 − 6φ(3)/(2Φ(3) − 1))^½, within 4 % at n = 4000.
    assert abs(mass.mean() - 1.0) < 4 * 0.05 / math.sqrt(4000) and mass.std() == pytest.approx(
        0.05 * 0.9866, rel=0.04
    )
    assert mass.min() >= 1 - 0.15 and mass.max() <= 1 + 0.15
    assert (
        inertia.min() >= 0.9
        and inertia.max() <= 1.1
        and inertia.std() == pytest.approx(0.2 / math.sqrt(12), rel=0.04)
    )
    assert wind.min() >= 2 and wind.max() <= 6 and wind.mean() == pytest.approx(4.0, abs=0.06)
    assert alt.min() >= 250 and alt.max() <= 550


@pytest.mark.parametrize(
    ("table", "why"),
    [
        ({"mas": {"sigma_pct": 5}}, "unknown quantity"),
        ({"mass": {"uniform": [0, 1]}}, "sigma_pct, uniform_pct"),
        ({"wind_speed_m_s": {"sigma_pct": 5}}, "normal, uniform"),
        ({"mass": {"sigma_pct": 40}}, "σ < 33.3 %"),
        ({"mass": {"sigma_pct": "5"}}, "a finite number"),
        ({"wind_speed_m_s": {"uniform": [5, 1]}}, "lo <= hi"),
        ({"wind_speed_m_s": {"normal": [1, 1]}}, "wind_speed_m_s must stay in"),
        ({"home_lat_deg": {"uniform": [80, 95]}}, "home_lat_deg must stay in"),
    ],
)
def test_bad_dispersions_name_the_entry(table, why):
    with pytest.raises(ConfigError, match=f"field 'dispersions.{next(iter(table))}.*{why}"):
        D.parse(table, "f")


def test_a_draw_changes_exactly_what_it_names(tmp_path):
    p = hop(
        tmp_path / "s.toml",
        extra=textwrap.dedent("""
        [[mission.items]]
        command = "waypoint"
        north_m = 30.0
        east_m = -20.0
        alt_m = 5.0
        [dispersions]
        mass = { sigma_pct = 5 }
        thrust_coefficient = { uniform_pct = 5 }
        gps_noise = { uniform_pct = 50 }
        wind_from_deg = { uniform = [0, 360] }
        home_lat_deg = { uniform = [-50, 50] }
        home_alt_msl_m = { uniform = [0, 2000] }
    """),
    )
    scn = load_scenario(p)
    drawn = D.draw(scn.dispersions, 11)
    got = D.apply(scn, drawn)
    assert got.airframe.mass_kg == scn.airframe.mass_kg * drawn["mass"]
    assert got.airframe.thrust_coeff_N_s2 == scn.airframe.thrust_coeff_N_s2 * drawn["thrust_coefficient"]
    assert got.airframe.inertia_kg_m2 == scn.airframe.inertia_kg_m2
    assert (
        got.sensors.gps.horizontal_noise_sigma_m
        == scn.sensors.gps.horizontal_noise_sigma_m * drawn["gps_noise"]
    )
    assert (
        got.sensors.gps.horizontal_drift_sigma_m
        == scn.sensors.gps.horizontal_drift_sigma_m * drawn["gps_noise"]
    )
    assert got.sensors.imu == scn.sensors.imu
    assert (
        got.spec.wind.from_deg == drawn["wind_from_deg"]
        and got.spec.wind.speed_m_s == scn.spec.wind.speed_m_s
    )
    assert (got.home.lat_deg, got.home.alt_msl_m) == (drawn["home_lat_deg"], drawn["home_alt_msl_m"])
    assert got.home.lon_deg == scn.home.lon_deg
    # The mission moved with home: the waypoint is 30 m north, 20 m west of the new home, to the
    # rounding of degE7 (1.1 cm), by pymap3d's geodesy (a second implementation).
    import pymap3d

    it = got.mission[0]
    n, e, _ = pymap3d.geodetic2ned(
        it.x * 1e-7, it.y * 1e-7, got.home.alt_msl_m, got.home.lat_deg, got.home.lon_deg, got.home.alt_msl_m
    )
    assert n == pytest.approx(30.0, abs=0.012) and e == pytest.approx(-20.0, abs=0.012)
    assert it.z == scn.mission[0].z  # above home, as before
    assert scn.airframe.mass_kg == load_scenario(p).airframe.mass_kg  # the loaded scenario is unchanged
    # The autopilot is built for the file's vehicle and flies the drawn one.
    assert got.nominal_airframe == scn.airframe and D.apply(got, drawn).nominal_airframe == scn.airframe
    from mavsitl.engine.simulator import Simulator

    sim = Simulator.from_options(
        airframe=got.airframe, autopilot_airframe=got.nominal_airframe, log_rate_hz=0
    )
    with sim:
        assert sim.autopilot.airframe.mass_kg == scn.airframe.mass_kg != sim.vehicle.airframe.mass_kg
        assert sim.vehicle.airframe.mass_kg == got.airframe.mass_kg


# What a user trips over -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("item", "field", "why"),
    [
        ('command = "takeoff"\nalt_m = "ten"', "mission.items[0].alt_m", "expected a number, got 'ten'"),
        ('command = "Takeoff"\nalt_m = 10', "mission.items[0].command", "(did you mean 'takeoff'?)"),
        ("alt_m = 10", "mission.items[0].command", "missing"),
        ('command = "waypoint"\nnorth_m = 5.0\neast_m = 0.0\nalt_m = -2.0', "mission.items[0]", "below home"),
    ],
)
def test_a_bad_mission_item_names_its_index_and_field(tmp_path, item, field, why):
    p = tmp_path / "s.toml"
    p.write_text(f"duration_s = 10\n[[mission.items]]\n{item}\n")
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    assert f"field '{field}'" in str(e.value) and why in str(e.value)


def test_a_name_that_is_not_a_file_name_is_cleaned_and_said(tmp_path):
    p = hop(tmp_path / "s.toml", extra='name = "../../etc/x y"')
    scn = load_scenario(p)
    assert scn.name == "etc_x_y" == safe_name("../../etc/x y")
    assert scn.notes == ("name '../../etc/x y' is not a file name: its reports are named 'etc_x_y'",)


def test_a_speed_above_the_limit_is_flown_at_the_limit_and_said(tmp_path):
    p = hop(
        tmp_path / "s.toml",
        extra=textwrap.dedent("""
        [params]
        MPC_XY_VEL_MAX = 8.0
        [[mission.items]]
        command = "change_speed"
        speed_m_s = 15.0
        [[mission.items]]
        command = "waypoint"
        north_m = 5.0
        east_m = 0.0
        alt_m = 3.0
    """),
    )
    assert load_scenario(p).notes == (
        "mission item 0: change_speed 15 m/s is above MPC_XY_VEL_MAX = 8 m/s; flown at 8 m/s",
    )


def test_a_wpl_file_row_0_is_home_unless_the_scenario_says_otherwise(tmp_path):
    (tmp_path / "m.waypoints").write_text(
        "QGC WPL 110\n"
        "0\t1\t0\t16\t0\t0\t0\t0\t47.3980000\t8.5460000\t500.0\t1\n"
        "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t5.0\t1\n"
        "2\t0\t3\t16\t0\t0\t0\t0\t47.3982000\t8.5460000\t5.0\t1\n"
        "3\t0\t3\t177\t1\t1\t0\t0\t0\t0\t0\t1\n"
    )
    p = tmp_path / "s.toml"
    p.write_text('duration_s = 10\nmission_file = "m.waypoints"\n')
    scn = load_scenario(p)
    # Row 0 is home (as QGroundControl and MAVProxy read it): three items, the jump to "1" is now item 0.
    assert (scn.home.lat_deg, scn.home.lon_deg, scn.home.alt_msl_m) == (47.398, 8.546, 500.0)
    assert [it.command for it in scn.mission] == [22, 16, 177] and scn.mission[2].param1 == 0
    assert scn.notes[0].startswith("home from row 0 of m.waypoints")
    p.write_text('duration_s = 10\nmission_file = "m.waypoints"\nwpl_home_row = false\n')
    assert [it.command for it in load_scenario(p).mission] == [16, 22, 16, 177]


# Suites, end to end ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """Three generated scenarios (one with seeds and dispersions, one expected to fail, one malformed)
    run as a suite with --jobs 2 --seeds 1..4, and the hexa example once."""
    d = tmp_path_factory.mktemp("suite")
    hop(
        d / "s" / "hop.toml",
        extra="[dispersions]\nmass = { sigma_pct = 4 }\nwind_speed_m_s = { uniform = [0, 2] }",
    )
    hop(d / "s" / "neg" / "tight.toml", extra='name = "tight"\nexpect = "fail"', alt_limit=2.0)
    (d / "s" / "neg" / "broken.toml").write_text('duration_s = 10\n[[mission.items]]\ncommand = "Takeoff"\n')
    out = d / "out"
    rc = cli.main(
        [
            "mission",
            str(d / "s"),
            "--jobs",
            "2",
            "--seeds",
            "1..4",
            "--junit",
            str(out / "j" / "suite.xml"),
            "--report-dir",
            str(out / "rep"),
            "--quiet",
        ]
    )
    return {"rc": rc, "dir": d, "out": out}


def test_suite_exit_code_says_a_file_was_bad_after_running_the_others(suite):
    assert suite["rc"] == 2
    reports = sorted(p.name for p in (suite["out"] / "rep").glob("*.report.json"))
    assert reports == [f"hop.seed{s}.report.json" for s in range(1, 5)] + [
        f"tight.seed{s}.report.json" for s in range(1, 5)
    ]


def test_suite_junit_reads_back_with_a_junit_parser(suite):
    from junitparser import Error, Failure, JUnitXml, Skipped

    xml = JUnitXml.fromfile(str(suite["out"] / "j" / "suite.xml"))
    suites = {s.name: s for s in xml}
    assert sorted(suites) == ["mavsitl.mission.broken"] + [
        f"mavsitl.mission.hop.seed{s}" for s in range(1, 5)
    ] + [f"mavsitl.mission.tight.seed{s}" for s in range(1, 5)]
    broken = list(suites["mavsitl.mission.broken"])
    assert len(broken) == 1 and isinstance(broken[0].result[0], Error)
    assert "field 'mission.items[0].command'" in broken[0].result[0].message
    for s in range(1, 5):
        hop_cases = {c.name: c for c in suites[f"mavsitl.mission.hop.seed{s}"]}
        assert list(hop_cases) == ["run", "max_altitude_m", "no_crash"] and all(
            c.is_passed for c in hop_cases.values()
        )
        props = {p.name: p.value for p in suites[f"mavsitl.mission.hop.seed{s}"].properties()}
        rep = json.loads((suite["out"] / "rep" / f"hop.seed{s}.report.json").read_text())
        drawn = {d["quantity"]: d["drawn"] for d in rep["dispersions"]}
        assert props["seed"] == str(s) and float(props["draw.mass"]) == drawn["mass"]
        # The draw is the seed's, reproducible from the seed alone.
        from mavsitl.scenario import load_scenario as load

        assert drawn == D.draw(load(suite["dir"] / "s" / "hop.toml").dispersions, s)
        tight = {c.name: c for c in suites[f"mavsitl.mission.tight.seed{s}"]}
        # expect = "fail": the failed check is an expected failure (skipped), not a failure.
        assert isinstance(tight["max_altitude_m"].result[0], Skipped) and not any(
            isinstance(r, Failure) for c in tight.values() for r in c.result
        )
    assert (xml.tests, xml.failures, xml.errors) == (1 + 8 * 3, 0, 1)


def test_suite_reports_hold_the_measured_values_and_the_verdicts(suite):
    for s in range(1, 5):
        rep = json.loads((suite["out"] / "rep" / f"tight.seed{s}.report.json").read_text())
        alt = next(c for c in rep["checks"] if c["check"] == "max_altitude_m")
        assert rep["passed"] and not alt["passed"] and alt["measured"] > 2.0
        assert rep["verdict"].startswith("failed as expected: max_altitude_m")
    summary = json.loads((suite["out"] / "rep" / "suite.json").read_text())
    hop_stats = summary["statistics"]["hop"]
    alts = [
        json.loads((suite["out"] / "rep" / f"hop.seed{s}.report.json").read_text())["checks"][0]["measured"]
        for s in range(1, 5)
    ]
    assert hop_stats["runs"] == 4 and hop_stats["checks"]["max_altitude_m"]["max"] == max(alts)
    assert hop_stats["checks"]["max_altitude_m"]["p50"] == pytest.approx(float(np.median(alts)), rel=1e-12)
    assert [e["file"] for e in summary["load_errors"]] == [str(suite["dir"] / "s" / "neg" / "broken.toml")]
    rep = json.loads((suite["out"] / "rep" / "tight.seed2.report.json").read_text())
    assert rep["rerun"] == f"mavsitl mission {suite['dir'] / 's' / 'neg' / 'tight.toml'} --seed 2"
    page = (suite["out"] / "rep" / "index.html").read_text()
    assert page.count('<tr class="pass">') >= 8 and "hop.seed3" in page


def test_the_same_seed_flies_the_same_run_in_a_pool_and_in_this_process(suite, tmp_path):
    from mavsitl.scenario import api

    res = api.run(suite["dir"] / "s" / "hop.toml", seed=3)
    rep = json.loads((suite["out"] / "rep" / "hop.seed3.report.json").read_text())
    assert [c["measured"] for c in rep["checks"]] == [c.measured for c in res.checks]
    assert res.draw == {d["quantity"]: d["drawn"] for d in rep["dispersions"]}


def test_suite_summary_statistics_and_rerun_lines(tmp_path, capsys):
    hop(tmp_path / "a.toml", extra="seeds = [2, 5]", alt_limit=3.02)
    rc = cli.main(["mission", str(tmp_path / "a.toml"), "--jobs", "2"])
    out = capsys.readouterr().out
    reports = {}
    for s in (2, 5):
        from mavsitl.scenario import api

        reports[s] = api.run(tmp_path / "a.toml", seed=s)
    passed = [s for s, r in reports.items() if r.passed]
    assert rc == (0 if len(passed) == 2 else 1)
    alts = sorted(r.check("max_altitude_m").measured for r in reports.values())
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("max_altitude_m"))
    assert [float(x) for x in line.split()[1:]] == pytest.approx(
        [alts[0], (alts[0] + alts[1]) / 2, alts[0] + 0.95 * (alts[1] - alts[0]), alts[1]], rel=1e-3
    )
    lo, hi = wilson_interval(len(passed), 2)
    assert (
        f"a: {len(passed)} of 2 passed" in out and f"Wilson 95 %: {lo * 100:.1f} to {hi * 100:.1f} %" in out
    )
    for s, r in reports.items():
        assert (f"mavsitl mission {tmp_path / 'a.toml'} --seed {s}" in out) == (not r.passed)


def test_statistics_by_scenario():
    from mavsitl.scenario.suite import Outcome

    runs = [Outcome(i, "f", f"a.seed{i}", "a", i, i % 3 != 0, measured={"tilt": float(i)}) for i in range(10)]
    st = statistics(runs)["a"]
    assert (st["runs"], st["passed"]) == (10, 6) and st["pass_rate_wilson95"] == list(wilson_interval(6, 10))
    assert st["checks"]["tilt"] == {"n": 10, "min": 0.0, "p50": 4.5, "p95": pytest.approx(8.55), "max": 9.0}


def test_one_log_for_many_runs_is_refused_before_any_flight(tmp_path, capsys):
    hop(tmp_path / "a.toml", extra='seeds = "1..3"')
    assert cli.main(["mission", str(tmp_path / "a.toml"), "--log", str(tmp_path / "x.npz")]) == 2
    assert "--log: one log file for 3 runs" in capsys.readouterr().err


def test_do_jump_report_keeps_every_time_an_item_was_reached(tmp_path):
    from mavsitl.scenario import api

    p = tmp_path / "j.toml"
    p.write_text(
        textwrap.dedent("""
        airframe = "iris"
        duration_s = 120.0
        [params]
        NAV_ACC_RAD = 1.0
        [[mission.items]]
        command = "takeoff"
        alt_m = 3.0
        [[mission.items]]
        command = "waypoint"
        north_m = 6.0
        east_m = 0.0
        alt_m = 3.0
        [[mission.items]]
        command = "waypoint"
        north_m = 0.0
        east_m = 0.0
        alt_m = 3.0
        [[mission.items]]
        command = "jump"
        target = 1
        repeat = 2
        [[mission.items]]
        command = "land"
        [[actions]]
        on = "prearm_ok"
        do = "arm"
        [[actions]]
        on = "armed"
        delay_s = 0.5
        do = "start_mission"
    """)
    )
    res = api.run(p)
    rep = res.report()
    times = rep["mission"]["reached_all"]
    # The jump repeats items 1 and 2 twice: three passes each, in order, legs taking seconds.
    assert len(times["1"]) == 3 and len(times["2"]) == 3, times
    seq = sorted([(t, 1) for t in times["1"]] + [(t, 2) for t in times["2"]])
    assert [k for _, k in seq] == [1, 2, 1, 2, 1, 2]
    assert all(b - a > 1.0 for (a, _), (b, _) in zip(seq, seq[1:], strict=False))
    assert rep["mission"]["reached"]["1"] == times["1"][0]


# What goes wrong in a suite -------------------------------------------------------------------------

_CRASH_FLAG = "MAVSITL_TEST_CRASH_FLAG"


def _crash_once_then_answer(job):
    """A pool job (run in a forked worker): the job with index 1 kills its worker once, as an OOM kill
    would; every other job answers at once without flying."""
    import os

    from mavsitl.scenario.suite import Outcome

    flag = Path(os.environ[_CRASH_FLAG])
    if job.index == 1 and not flag.exists():
        flag.write_text("crashed")
        os._exit(9)
    return Outcome(job.index, str(job.scenario.path), f"x.seed{job.seed}", "x", job.seed, True, sim_s=1.0)


def test_a_worker_that_dies_costs_a_new_pool_not_the_suite(tmp_path, monkeypatch):
    from mavsitl.scenario import suite as S

    scn = load_scenario(hop(tmp_path / "a.toml"))
    jobs = [S.Job(i, scn, i) for i in range(6)]
    monkeypatch.setenv(_CRASH_FLAG, str(tmp_path / "crashed"))
    monkeypatch.setattr(S, "run_job", _crash_once_then_answer)  # the forked workers inherit it
    got = sorted(S.execute(jobs, workers=2), key=lambda o: o.index)
    assert (tmp_path / "crashed").read_text() == "crashed"
    assert [o.index for o in got] == list(range(6)) and all(o.passed and not o.error for o in got)


def _always_crash(job):
    import os

    os._exit(9)


def test_a_worker_that_always_dies_is_reported_lost_after_three_new_pools(tmp_path, monkeypatch):
    from mavsitl.scenario import suite as S

    scn = load_scenario(hop(tmp_path / "a.toml"))
    monkeypatch.setattr(S, "run_job", _always_crash)
    got = list(S.execute([S.Job(i, scn, i) for i in range(3)], workers=2))
    assert sorted(o.index for o in got) == [0, 1, 2]
    assert all(
        not o.passed and o.error.startswith("the run was lost: worker processes died 4 times") for o in got
    )


def test_a_stopped_suite_keeps_its_unfinished_runs_in_the_junit_as_errors(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from junitparser import Error, JUnitXml

    hop(tmp_path / "a.toml", extra='seeds = "1..6"')
    junit = tmp_path / "j.xml"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mavsitl.cli",
            "mission",
            str(tmp_path / "a.toml"),
            "--jobs",
            "1",
            "--junit",
            str(junit),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = ""
        deadline = time.monotonic() + 300
        while not line.startswith("PASS") and time.monotonic() < deadline:
            line = p.stdout.readline()
        assert line.startswith("PASS  a.seed1"), line
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    assert p.returncode == 1 and "runs did not run" in err
    suites = list(JUnitXml.fromfile(str(junit)))
    names = sorted(s.name for s in suites)
    assert names == [f"mavsitl.mission.a.seed{k}" for k in range(1, 7)]
    not_run = [s for s in suites if any(isinstance(r, Error) for c in s for r in c.result)]
    assert 1 <= len(not_run) <= 5 and "mavsitl.mission.a.seed1" not in {s.name for s in not_run}
    assert all("not run: the suite was stopped" in next(iter(s)).result[0].message for s in not_run)


def test_a_px4_scenario_anywhere_in_a_suite_is_refused_before_any_flight(tmp_path, capsys):
    hop(tmp_path / "a.toml")
    hop(tmp_path / "b.toml", extra='autopilot = "px4"')
    assert cli.main(["mission", str(tmp_path / "a.toml"), str(tmp_path / "b.toml")]) == 2
    assert "--autopilot px4: one run at a time on one HIL port" in capsys.readouterr().err


def test_an_expected_failure_is_a_failed_check_not_a_run_that_timed_out(tmp_path):
    from mavsitl.scenario import api

    # Too short to land: the run times out, which is not the failure the negative test is about.
    p = hop(tmp_path / "t.toml", extra='expect = "fail"\nend = "disarmed"', alt_limit=2.0)
    p.write_text(p.read_text().replace("duration_s = 60.0", "duration_s = 8.0"))
    r = api.run(p)
    assert r.check("max_altitude_m").passed is False and not r.passed
    assert r.report()["verdict"].startswith(
        'expected a failed check (expect = "fail"), but the run itself failed'
    )


def _hang_job_0(job):
    import time

    from mavsitl.scenario.suite import Outcome

    if job.index == 0:
        time.sleep(3600)  # a hung run (the test's pool ends it)
    return Outcome(job.index, str(job.scenario.path), f"x.seed{job.seed}", "x", job.seed, True, sim_s=1.0)


def test_a_hung_run_is_ended_at_its_wall_limit_and_the_others_still_run(tmp_path, monkeypatch):
    import dataclasses
    import time

    from mavsitl.scenario import suite as S

    scn = load_scenario(hop(tmp_path / "a.toml"))
    jobs = [S.Job(i, scn, i, timeout_s=2.0 if i == 0 else 60.0) for i in range(4)]
    monkeypatch.setattr(S, "run_job", _hang_job_0)
    t0 = time.monotonic()
    got = sorted(S.execute(jobs, workers=2), key=lambda o: o.index)
    assert time.monotonic() - t0 < 30
    assert [o.index for o in got] == [0, 1, 2, 3]
    assert got[0].error == "the run was lost: no result within 2 s wall (--run-timeout)"
    assert all(o.passed for o in got[1:])
    assert S.run_timeout_s(scn, None) == 300.0 + 2 * 60.0
    assert S.run_timeout_s(dataclasses.replace(scn, speed=0.5), "scenario") == 300.0 + 2 * 60.0 / 0.5
