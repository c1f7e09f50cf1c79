"""`mavsitl mission`: scenario files, the run, the checks and the reports.

The checks are recomputed here from the written .npz log with independent code (scipy rotations, the
closed-form distance to a rectangle), so a report value is what anyone reading the log would get.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from mavsitl import cli
from mavsitl import scenario as S

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

# A short flight: take off to 3 m, hold 1 s, land (about 12 s simulated, 0.2 s wall).
SHORT = """
duration_s = 30.0
seed = 3
[[actions]]
on = "prearm_ok"
do = "arm"
[[actions]]
on = "armed"
do = "takeoff"
alt_m = 3.0
[[actions]]
on = "takeoff_complete"
delay_s = 1.0
do = "land"
"""


def _write(tmp_path: Path, text: str, name: str = "scn.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def _mission(path: Path, *extra: str) -> int:
    return cli.main(["mission", str(path), *extra])


def _junit(path: Path) -> tuple[ET.Element, dict[str, ET.Element]]:
    root = ET.parse(path).getroot()
    suite = root.find("testsuite")
    return suite, {c.get("name"): c for c in suite.findall("testcase")}


# The square example ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def square(tmp_path_factory):
    out = tmp_path_factory.mktemp("square")
    rc = _mission(EXAMPLES / "square.toml", "--report-dir", str(out / "rep"),
                  "--junit", str(out / "junit.xml"), "--log", str(out / "log.npz"), "--plot")
    report = json.loads((out / "rep" / "square.seed1.report.json").read_text())
    log = dict(np.load(out / "log.npz"))
    return {"rc": rc, "out": out, "report": report, "log": log,
            "checks": {c["name"]: c for c in report["checks"]}}


def test_square_example_passes_every_check(square):
    r = square["report"]
    assert square["rc"] == 0
    assert r["passed"] is True and r["run"]["outcome"] == "completed" and r["run"]["problems"] == []
    assert r["checks_total"] == 10 and r["checks_passed"] == 10
    assert all(c["passed"] for c in r["checks"])
    # Four items: three waypoints and the RTL (reached = landed while it was current), in order.
    reached = r["mission"]["reached"]
    assert list(reached) == ["0", "1", "2", "3"]
    assert list(reached.values()) == sorted(reached.values())
    assert square["checks"]["all_items_reached"]["measured"] == 4


def test_square_report_values_are_the_logs(square):
    lg, c = square["log"], square["checks"]
    p, q = lg["p_ned_m"], lg["q_nb_wxyz"]
    # Landed distance: the log's last position, horizontally from home (the NED origin).
    d_end = math.hypot(p[-1, 0], p[-1, 1])
    assert c["landed_within_m_of_home"]["measured"] == pytest.approx(d_end, rel=1e-12)
    assert lg["landed_state"][-1] == 1 and lg["armed"][-1] == 0  # MAV_LANDED_STATE_ON_GROUND, disarmed
    assert c["max_altitude_m"]["measured"] == pytest.approx(float(np.max(-p[:, 2])), rel=1e-12)
    # Tilt through scipy's rotation matrices: the angle between body z and NED z.
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    tilt_deg = np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))
    assert c["max_tilt_deg"]["measured"] == pytest.approx(float(tilt_deg.max()), abs=1e-9)
    # Planned path = the 50 m square's perimeter: distance to a rectangle's boundary in closed form.
    n, e = p[:, 0], p[:, 1]
    inside = (n >= 0) & (n <= 50) & (e >= 0) & (e <= 50)
    d_in = np.minimum.reduce([n, 50 - n, e, 50 - e])
    d_out = np.hypot(np.maximum.reduce([-n, n - 50, 0 * n]), np.maximum.reduce([-e, e - 50, 0 * e]))
    d = np.where(inside, d_in, d_out)
    # The corners are degE7 in the mission (≤ 6 mm from the nominal square).
    assert c["max_horizontal_error_m"]["measured"] == pytest.approx(float(d.max()), abs=6e-3)
    # Estimator RMS from the first armed row on.
    k = int(np.nonzero(lg["armed"])[0][0])
    err = lg["est_p_ned_m"][k:] - p[k:]
    assert c["estimator_position_rms_m"]["measured"] == pytest.approx(
        float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), rel=1e-12)


def test_square_numbers_match_the_flight_plan(square):
    r, c = square["report"], square["checks"]
    # Take off to 10 m: the peak is the target plus a small overshoot.
    assert 10.0 <= c["max_altitude_m"]["measured"] < 10.5
    # Below MPC_LAND_ALT2 the descent is MPC_LAND_SPEED = 0.7 m/s; the ground cushion under the rotors
    # slows the last half metre (tests/test_ground_contact.py compares the landing with it on and off).
    assert 0.55 < c["max_touchdown_speed_m_s"]["measured"] <= 0.7 + 0.05
    # The feet settle flat over a few tens of ms; the thrust, upright again, can lift it once more by
    # a hop: any later contact is a settling one, far below the landing's speed.
    first, *settling = r["touchdowns"]
    assert not first["crashed"] and all(td["speed_m_s"] < 0.1 for td in settling)
    # The run ends at the first logged tick (50 Hz) at or after the disarm on the ground.
    disarm = next(e["t_s"] for e in r["events"] if e["text"] == "Disarmed by landing")
    assert c["finished_before_s"]["measured"] == pytest.approx(disarm, abs=1e-9)
    assert r["run"]["sim_time_s"] == pytest.approx(square["log"]["t_s"][-1], abs=1e-9)
    assert 0 <= r["run"]["sim_time_s"] - disarm < 0.02
    assert r["run"]["log_rows"] == square["log"]["t_s"].shape[0]
    np.testing.assert_allclose(np.diff(square["log"]["t_s"]), 0.02, atol=1e-9)
    assert r["run"]["real_time_factor"] == pytest.approx(r["run"]["sim_time_s"] / r["run"]["wall_time_s"])
    # At each waypoint's "reached" instant the estimate is within its 2 m acceptance radius.
    lg = square["log"]
    for seq, (wn, we) in zip(("0", "1", "2"), ((50, 0), (50, 50), (0, 50)), strict=True):
        i = int(np.argmin(np.abs(lg["t_s"] - r["mission"]["reached"][seq])))
        assert math.hypot(lg["est_p_ned_m"][i, 0] - wn, lg["est_p_ned_m"][i, 1] - we) < 2.0


def test_square_actions_fire_on_their_events(square):
    r = square["report"]
    m, acts = r["milestones"], r["actions"]
    assert [a["do"] for a in acts] == ["arm", "takeoff", "start_mission"]
    assert all(a["accepted"] and a["as_expected"] for a in acts)
    assert acts[0]["fired_s"] == pytest.approx(m["prearm_ok"], abs=1e-9)
    # arm → armed in the same tick, so the takeoff waiting on "armed" goes in that tick too.
    assert m["armed"] == pytest.approx(acts[0]["fired_s"], abs=1e-9)
    assert acts[1]["fired_s"] == pytest.approx(m["armed"], abs=1e-9)
    assert acts[2]["fired_s"] == pytest.approx(m["takeoff_complete"] + 2.0, abs=1e-9)
    assert m["airborne"] > m["armed"] and m["landed"] > m["mission_started"] > m["takeoff_complete"]


def test_square_junit_and_files(square):
    out, r = square["out"], square["report"]
    suite, cases = _junit(out / "junit.xml")
    assert suite.get("tests") == "11" and suite.get("failures") == "0" and suite.get("errors") == "0"
    assert list(cases) == ["run", *(c["name"] for c in r["checks"])]
    assert not any(c.find("failure") is not None for c in cases.values())
    # Each file whole, no temporaries left beside them.
    assert sorted(x.name for x in out.iterdir()) == ["junit.xml", "log.npz", "rep"]
    assert sorted(x.name for x in (out / "rep").iterdir()) == ["index.html", "square.seed1.png",
                                                              "square.seed1.report.json",
                                                              "square.seed1.section.html"]
    import dataclasses

    from mavsitl.engine.simulator import SimLog

    log = square["log"]
    rows = {k for k in log if "." not in k}
    assert rows == {f.name for f in dataclasses.fields(SimLog)} | {"metadata_json"}
    # Streamed while it flew, the mission's log holds the raw sensor samples at their own rates too.
    assert {k.split(".")[0] for k in log if "." in k} == {"imu", "mag", "baro", "gps"}
    for unit, hz in (("imu", 250.0), ("mag", 100.0), ("baro", 50.0), ("gps", 10.0)):
        dt = np.diff(log[f"{unit}.t_s"])
        assert np.allclose(dt, 1.0 / hz, atol=1e-9), unit
        assert 0.0 <= log["t_s"][-1] - log[f"{unit}.t_s"][-1] <= 1.0 / hz + 1e-9, unit  # to the last period
    png = (out / "rep" / "square.seed1.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    # the report's panels
    assert matplotlib.image.imread(out / "rep" / "square.seed1.png").shape == (1170, 1260, 4)


# Failing runs -----------------------------------------------------------------------------------------


def test_impossible_limit_exits_1_with_exactly_that_failure(tmp_path, capsys):
    p = _write(tmp_path, SHORT + """
        [[assert]]
        check = "no_crash"
        [[assert]]
        check = "max_altitude_m"
        limit = 1.0
        [[assert]]
        check = "disarmed_at_end"
        """)
    rc = _mission(p, "--junit", str(tmp_path / "j.xml"), "--report-dir", str(tmp_path))
    out = capsys.readouterr().out
    assert rc == 1
    suite, cases = _junit(tmp_path / "j.xml")
    assert suite.get("tests") == "4" and suite.get("failures") == "1"
    failed = [n for n, c in cases.items() if c.find("failure") is not None]
    assert failed == ["max_altitude_m"]
    rep = json.loads(next(tmp_path.glob("scn.seed*.report.json")).read_text())
    alt = next(c for c in rep["checks"] if c["name"] == "max_altitude_m")
    assert alt["limit"] == 1.0 and alt["passed"] is False
    assert alt["measured"] == pytest.approx(3.0, abs=0.2)  # the takeoff altitude
    assert f"measured {alt['measured']:.3f}" in cases["max_altitude_m"].find("failure").get("message")
    assert "FAIL  max_altitude_m" in out and "result: FAILED (2 of 3 checks passed)" in out


def test_terminate_in_flight_is_a_crash(tmp_path):
    p = _write(tmp_path, """
        duration_s = 30.0
        end = "disarmed"
        [[actions]]
        on = "prearm_ok"
        do = "arm"
        [[actions]]
        on = "armed"
        do = "takeoff"
        alt_m = 5.0
        [[actions]]
        on = "takeoff_complete"
        delay_s = 1.0
        do = "terminate"
        [[assert]]
        check = "no_crash"
        [[assert]]
        check = "max_touchdown_speed_m_s"
        limit = 3.0
        """)
    rc = _mission(p, "--junit", str(tmp_path / "j.xml"), "--report-dir", str(tmp_path), "--log",
                  str(tmp_path / "l.npz"))
    assert rc == 1
    rep = json.loads(next(tmp_path.glob("scn.seed*.report.json")).read_text())
    assert rep["run"]["outcome"] == "crashed"
    td = rep["touchdowns"]
    assert len(td) == 1 and td[0]["crashed"]
    # The fall from the terminate instant with the body's quadratic drag and no thrust is the fastest
    # it can be: v² = v_t² + (v0² − v_t²)·exp(−2gh/v_t²), v_t² = m·g/c_z; the rotors spinning down
    # still lift a little, so the touchdown is a few per cent slower.
    lg = np.load(tmp_path / "l.npz")
    t_kill = rep["actions"][2]["fired_s"]
    i = int(np.argmin(np.abs(lg["t_s"] - t_kill)))
    h, vz0 = -lg["p_ned_m"][i, 2], lg["v_ned_m_s"][i, 2]
    af = S.load_scenario(p).airframe
    g = af.gravity_m_s2  # the pelican's 9.81
    assert af.drag.linear_N_per_m_s[2] == 0.0  # the closed form is for quadratic drag alone
    vt2 = af.mass_kg * g / af.drag.quadratic_N_per_m2_s2[2]

    def v_fall(height_m: float) -> float:
        return math.sqrt(vt2 + (vz0**2 - vt2) * math.exp(-2 * g * height_m / vt2))

    # Contact is resolved at the end of the 1 ms physics step that crossed z = 0, up to one step's
    # travel (v·dt ≈ 1 cm) below the ground: that much more fall height at most.
    v_max = v_fall(h + v_fall(h) * 1e-3)
    assert 0.97 * v_max < td[0]["speed_m_s"] <= v_max
    # The run stopped at the first logged tick after the crash: the vehicle lies on the ground.
    assert 0 <= rep["run"]["sim_time_s"] - td[0]["t_s"] < 0.02 and lg["p_ned_m"][-1, 2] == 0.0
    _, cases = _junit(tmp_path / "j.xml")
    failed = sorted(n for n, c in cases.items() if c.find("failure") is not None)
    assert failed == ["max_touchdown_speed_m_s", "no_crash", "run"]


def test_time_limit_fails_the_run(tmp_path):
    scn = S.load_scenario(_write(tmp_path, SHORT.replace("duration_s = 30.0", "duration_s = 5.0") + """
        [[assert]]
        check = "finished_before_s"
        limit = 100.0
        """))
    run = S.run_scenario(scn)
    (chk,) = S.evaluate_checks(scn, run)
    assert run.outcome is S.RunEnd.TIME_LIMIT and run.t_end_s == pytest.approx(5.0, abs=1e-9)
    assert run.log.t_s[-1] == pytest.approx(5.0, abs=1e-9)
    assert chk.measured is None and not chk.passed
    assert run.run_problems() == ["time limit reached before the end condition: duration_s = 5 s"]


def test_action_answers_are_checked(tmp_path):
    # At t = 0 no sensor sample has arrived: arming must be refused, and the file says so.
    p = _write(tmp_path, SHORT + """
        [[actions]]
        at_s = 0.0
        do = "arm"
        expect = "rejected"
        [[actions]]
        on = "item_reached"
        item = 0
        do = "rtl"
        [[mission.items]]
        command = "waypoint"
        north_m = 500.0
        east_m = 0.0
        alt_m = 5.0
        """)
    scn = S.load_scenario(p)
    run = S.run_scenario(scn)
    early, never = run.actions[3], run.actions[4]
    assert early.fired_s == pytest.approx(0.004, abs=1e-9) and early.accepted is False and early.as_expected
    assert "Arming denied" in early.reason
    assert never.fired_s is None
    assert run.run_problems() == ["action 4 (rtl on item_reached 0) never fired"]
    report = S.build_report(scn, run, S.evaluate_checks(scn, run))
    assert report["passed"] is False and report["run"]["outcome"] == "completed"


def test_item_reached_triggers_at_the_reach_time(tmp_path):
    scn = S.load_scenario(_write(tmp_path, """
        duration_s = 120.0
        [params]
        NAV_ACC_RAD = 1.0
        [[mission.items]]
        command = "takeoff"
        alt_m = 5.0
        [[mission.items]]
        command = "waypoint"
        north_m = 20.0
        east_m = 0.0
        alt_m = 5.0
        [[mission.items]]
        command = "waypoint"
        north_m = 20.0
        east_m = 20.0
        alt_m = 5.0
        [[actions]]
        on = "prearm_ok"
        do = "arm"
        [[actions]]
        on = "armed"
        do = "start_mission"
        [[actions]]
        on = "item_reached"
        item = 1
        do = "rtl"
        [[assert]]
        check = "all_items_reached"
        [[assert]]
        check = "landed_within_m_of_home"
        limit = 1.5
        """))
    run = S.run_scenario(scn)
    ap_rtl = run.actions[2]
    assert ap_rtl.fired_s == pytest.approx(run.items_reached[1], abs=1e-9) and ap_rtl.accepted
    items, landed = S.evaluate_checks(scn, run)
    # Turned home at item 1: item 2 is never reached and the check names it.
    assert sorted(run.items_reached) == [0, 1]
    assert items.measured == 2.0 and not items.passed and items.detail == "2 of 3 reached; missing [2]"
    assert landed.passed and run.completed


def test_same_seed_same_report_other_seed_other_noise(tmp_path):
    p = _write(tmp_path, SHORT + """
        [[assert]]
        check = "estimator_position_rms_m"
        limit = 1.0
        [[assert]]
        check = "max_tilt_deg"
        limit = 10.0
        [[assert]]
        check = "landed_within_m_of_home"
        limit = 1.0
        """)
    scn = S.load_scenario(p)

    def values(seed):
        run = S.run_scenario(scn, seed=seed)
        rep = S.build_report(scn, run, S.evaluate_checks(scn, run))
        for k in ("wall_time_s", "real_time_factor"):
            rep["run"].pop(k)
        return rep, run.log

    (a, la), (b, lb), (c, _) = values(None), values(None), values(11)
    assert a == b
    np.testing.assert_array_equal(la.p_ned_m, lb.p_ned_m)
    assert a["run"]["seed"] == 3 and c["run"]["seed"] == 11
    assert a["checks"][0]["measured"] != c["checks"][0]["measured"]


def test_end_duration_runs_to_the_limit(tmp_path):
    scn = S.load_scenario(_write(tmp_path, """
        duration_s = 2.5
        end = "duration"
        log_rate_hz = 25
        """))
    run = S.run_scenario(scn)
    assert run.completed and run.finished_s == pytest.approx(2.52, abs=1e-9)  # the 40 ms log grid
    assert run.log.n == 63 and run.log.t_s[-1] == pytest.approx(2.52, abs=1e-9)


@pytest.mark.realtime
def test_speed_option_paces_the_run(tmp_path, capsys):
    # 2 s simulated at 2x: 1 s of wall time. The tolerance covers the stalls of a shared 2-core VM
    # (the pacer re-anchors after one instead of bursting), not a wrong speed (0.5 s or 2 s).
    p = _write(tmp_path, "duration_s = 2.0\nend = 'duration'\n")
    assert _mission(p, "--speed", "2", "--report-dir", str(tmp_path)) == 0
    rep = json.loads(next(tmp_path.glob("scn.seed*.report.json")).read_text())
    assert rep["run"]["speed"] == 2.0 and rep["run"]["sim_time_s"] == pytest.approx(2.0, abs=1e-9)
    assert rep["run"]["wall_time_s"] == pytest.approx(1.0, abs=0.15)
    assert "2x real time" in capsys.readouterr().out


# The survey example (a QGC .plan) -------------------------------------------------------------------


def test_survey_plan_is_a_qgc_plan_and_the_example_passes():
    from mavsitl.mission import load_plan

    doc = json.loads((EXAMPLES / "survey.plan").read_text())
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and doc["groundStation"] == "QGroundControl"
    m = doc["mission"]
    assert m["version"] == 2 and m["firmwareType"] == 12 and m["vehicleType"] == 2  # PX4, quadrotor
    assert all(it["type"] == "SimpleItem" and len(it["params"]) == 7 for it in m["items"])
    assert [it["doJumpId"] for it in m["items"]] == list(range(1, len(m["items"]) + 1))
    scn = S.load_scenario(EXAMPLES / "survey.toml")
    assert m["plannedHomePosition"] == [scn.home.lat_deg, scn.home.lon_deg, scn.home.alt_msl_m]
    items = load_plan(EXAMPLES / "survey.plan")
    assert len(items) == 11 and scn.mission == tuple(items)
    run = S.run_scenario(scn)
    checks = {c.name: c for c in S.evaluate_checks(scn, run)}
    assert run.completed
    assert all(c.passed for c in checks.values()), [S.check_line(c) for c in checks.values()]
    assert sorted(run.items_reached) == list(range(11))
    # DO_CHANGE_SPEED 8 m/s: the legs are flown at 8 m/s (the peak a little above).
    assert 8.0 <= checks["max_horizontal_speed_m_s"].measured < 9.0


def test_planned_path_and_distances():
    from mavsitl.geodesy import Home, LocalFrame
    from mavsitl.mission import MissionItem

    home = Home()
    f = LocalFrame(home)

    def wp(seq, n, e):
        lat, lon, _ = f.to_geodetic(n, e, 0.0)
        return MissionItem.waypoint(seq, lat, lon, 10.0)

    items = [MissionItem.takeoff(0, 10.0), wp(1, 100.0, 0.0), wp(2, 100.0, 40.0),
             MissionItem.jump(3, 1, 2), MissionItem.return_to_launch(4)]
    segs = S.planned_path_ne_m(items, home)
    # Mission coordinates are degE7: 1e-7 deg is 1.1 cm of latitude here, so vertices move ≤ 6 mm.
    q_m = 6e-3
    # home, home → wp1, wp1 → wp2, the jump wp2 → wp1, RTL wp2 → home
    expect = [[(0, 0), (0, 0)], [(0, 0), (100, 0)], [(100, 0), (100, 40)], [(100, 40), (100, 0)],
              [(100, 40), (0, 0)]]
    np.testing.assert_allclose(segs, expect, atol=q_m)
    pts = np.array([[50.0, -3.0], [110.0, 20.0], [100.0, 50.0], [-4.0, -3.0]])
    # To the leg N: 3 m; beyond wp1-wp2: 10 m; past wp2: 10 m; before home: 5 m (3-4-5).
    np.testing.assert_allclose(S.distance_to_path_m(pts, segs), [3.0, 10.0, 10.0, 5.0], atol=q_m)
    # Diagonal RTL leg (100, 40) → (0, 0): the point (50, 20) + 5 m along its normal.
    nrm = np.array([-40.0, 100.0]) / math.hypot(40.0, 100.0)
    assert S.distance_to_path_m(np.array([[50.0, 20.0]]) + 5 * nrm, segs)[0] == pytest.approx(5.0, abs=q_m)
    # No mission: the distance from home.
    no_mission = S.planned_path_ne_m([], home)
    assert S.distance_to_path_m(np.array([[3.0, 4.0]]), no_mission)[0] == pytest.approx(5.0, abs=1e-12)


def test_tilt_of_known_attitudes():
    from mavsitl.frames import quat_from_euler

    q = np.array([quat_from_euler(math.radians(r), math.radians(p), math.radians(y))
                  for r, p, y in ((0, 0, 0), (30, 0, 90), (0, -20, 10), (90, 0, 0))])
    np.testing.assert_allclose(np.degrees(S.tilt_rad(q)), [0.0, 30.0, 20.0, 90.0], atol=1e-9)


# Bad files and options ------------------------------------------------------------------------------

D = "duration_s = 10\n"
BAD = [
    (D + "foo = 1\n", "field 'foo': unknown key"),
    ("seed = 1\n", "field 'duration_s': missing"),
    ("duration_s = 'long'\n", "field 'duration_s': expected a number"),
    ("duration_s = -1.0\n", "field 'duration_s': expected a finite number > 0"),
    (D + "speed = 'fast'\n", "field 'speed': expected a positive number or 'max'"),
    (D + "airframe = 'nonesuch'\n", "field 'airframe': unknown airframe"),
    (D + "end = 'soon'\n", "field 'end': expected one of"),
    (D + "log_rate_hz = 60\n", "field 'log_rate_hz': expected one of 250.0"),
    (D + "[params]\nMPC_FOO = 1\n", "field 'params.MPC_FOO': unknown parameter 'MPC_FOO'"),
    (D + "[params]\nMPC_XY_CRUISE = 99\n", "field 'params.MPC_XY_CRUISE': parameter MPC_XY_CRUISE"),
    (D + "[sensors.gps]\nrate_hz = -1\n", "field 'sensors.gps.rate_hz'"),
    (D + "[home]\nlat_deg = 95.0\n", "field 'home.lat_deg'"),
    (D + "[[assert]]\ncheck = 'max_tilt_deg'\n", "field 'assert[0].limit': missing"),
    (D + "[[assert]]\ncheck = 'no_crash'\nlimit = 1\n", "field 'assert[0].limit': 'no_crash' takes no"),
    (D + "[[assert]]\ncheck = 'max_bananas'\n", "field 'assert[0].check': unknown check"),
    (D + "[[assert]]\ncheck = 'no_crash'\n[[assert]]\ncheck = 'no_crash'\n",
     "field 'assert[1].name': test name 'no_crash' is already used by assert[0]"),
    (D + "[[assert]]\ncheck = 'no_crash'\nfrom_s = 1\n", "field 'assert[0].from_s'"),
    (D + "[[assert]]\ncheck = 'all_items_reached'\n", "field 'assert[0].check': all_items_reached"),
    (D + "[[actions]]\ndo = 'arm'\nat_s = 1\non = 'armed'\n", "field 'actions[0].at_s': give exactly"),
    (D + "[[actions]]\ndo = 'arm'\nat_s = 20\n", "field 'actions[0].at_s': 20.0 s is not before"),
    (D + "[[actions]]\ndo = 'fly'\nat_s = 1\n", "field 'actions[0].do': expected one of"),
    (D + "[[actions]]\ndo = 'set_mode'\nat_s = 1\n", "field 'actions[0].mode': missing"),
    (D + "[[actions]]\ndo = 'set_mode'\nmode = 'BANANA'\nat_s = 1\n",
     "field 'actions[0].mode': unknown flight mode 'BANANA'"),
    (D + "[[actions]]\ndo = 'arm'\nalt_m = 3\nat_s = 1\n", "field 'actions[0].alt_m': not used by 'arm'"),
    (D + "[[actions]]\ndo = 'set_param'\nparam = 'MPC_XY_CRUISE'\nvalue = 100\nat_s = 1\n",
     "field 'actions[0].param': parameter MPC_XY_CRUISE: 100.0 is out of range"),
    (D + "[[actions]]\ndo = 'start_mission'\nat_s = 1\n", "field 'actions[0].do': start_mission"),
    (D + "[[actions]]\ndo = 'rtl'\non = 'item_reached'\n", "field 'actions[0].item': missing"),
    (D + "[[mission.items]]\ncommand = 'waypoint'\nnorth_m = 5\nalt_m = 3\n",
     "field 'mission.items[0].east_m': missing"),
    (D + "[[mission.items]]\ncommand = 'waypoint'\nalt_m = 3\n",
     "field 'mission.items[0].north_m': missing: a 'waypoint' item needs"),
    (D + "[[mission.items]]\ncommand = 'rtl'\nalt_m = 3\n",
     "field 'mission.items[0].alt_m': not used by a 'rtl' item"),
    (D + "[[mission.items]]\ncommand = 'takeoff'\nalt_m = -3\n",
     "field 'mission.items[0].alt_m': a takeoff altitude must be above home"),
    (D + "[[mission.items]]\ncommand = 'jump'\ntarget = 5\nrepeat = 1\n",
     "field 'mission.items[0]': DO_JUMP: target item 5 does not exist"),
    (D + "mission_file = 'nothere.plan'\n", ("field 'mission_file': ", "nothere.plan: file not found")),
    ("duration_s = 10 [\n", "invalid TOML"),
]


@pytest.mark.parametrize(("text", "expected"), BAD, ids=[str(b[1]).split(":")[0][:40] for b in BAD])
def test_bad_file_exits_2_naming_the_field(tmp_path, capsys, text, expected):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    rc = _mission(p)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith(f"mavsitl mission: error: {p}: ")
    for part in (expected,) if isinstance(expected, str) else expected:
        assert part in err


def test_bad_plan_file_is_named(tmp_path, capsys):
    (tmp_path / "m.plan").write_text('{"fileType": "Plan", "mission": {"items": [{"type": "ComplexItem"}]}}')
    rc = _mission(_write(tmp_path, "duration_s = 10\nmission_file = 'm.plan'\n"))
    err = capsys.readouterr().err
    assert rc == 2 and "field 'mission_file'" in err and "m.plan" in err and "only SimpleItem" in err


def test_bad_options_exit_2(tmp_path, capsys):
    p = _write(tmp_path, "duration_s = 1\n")
    assert _mission(p, "--speed", "fast") == 2
    assert "--speed: expected a positive number or 'max'" in capsys.readouterr().err
    # A results file's missing directory is made, as --report-dir's always was (and for --log too).
    # (1: the 1 s run ends at its time limit before it disarms; the files are written all the same.)
    assert _mission(p, "--junit", str(tmp_path / "no" / "j.xml"), "--log", str(tmp_path / "l" / "x.npz")) == 1
    assert (tmp_path / "no" / "j.xml").is_file() and (tmp_path / "l" / "x.npz").is_file()
    capsys.readouterr()
    (tmp_path / "plain").write_text("")
    assert _mission(p, "--junit", str(tmp_path / "plain" / "j.xml")) == 2
    err = capsys.readouterr().err
    assert f"--junit: {tmp_path / 'plain'} is a file, expected a directory" in err
    assert _mission(tmp_path / "missing.toml") == 2
    assert "missing.toml: file not found" in capsys.readouterr().err


def test_cli_process_prints_one_line_no_traceback(tmp_path):
    p = _write(tmp_path, "duration_s = 10\n[[assert]]\ncheck = 'max_tilt_deg'\n")
    res = subprocess.run([sys.executable, "-m", "mavsitl.cli", "mission", str(p)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [f"mavsitl mission: error: {p}: field 'assert[0].limit': missing: "
                                       "'max_tilt_deg' needs a limit in deg"]


# Plot without matplotlib -----------------------------------------------------------------------------


def test_plot_without_matplotlib_says_so_and_goes_on(tmp_path, capsys, monkeypatch):
    for mod in ("matplotlib", "matplotlib.figure", "matplotlib.backends", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, mod, None)  # import raises ImportError
    p = _write(tmp_path, SHORT + "\n[[assert]]\ncheck = 'no_crash'\n")
    rc = _mission(p, "--plot", "--report-dir", str(tmp_path / "r"))
    cap = capsys.readouterr()
    assert rc == 0
    assert "--plot: matplotlib is not installed" in cap.err
    assert "result: PASSED (1 of 1 checks passed)" in cap.out
    # The page is still written, saying why it has no panels.
    assert sorted(x.name for x in (tmp_path / "r").iterdir()) == ["index.html", "scn.seed3.report.json",
                                                                  "scn.seed3.section.html"]
    assert "No panels: matplotlib is not installed" in (tmp_path / "r" / "index.html").read_text()
