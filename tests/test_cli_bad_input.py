"""Hostile command-line input: every bad option value or input file is one line on stderr naming the
option or the file, exit code 2, never a traceback (issue 15, item 6).

Most cases fail before any simulator exists, so they run in process through ``main([...])`` (the same
code path as the console script, minus the interpreter start). The cases that need the real entry point
or get further (the Zenoh mirror, the thrust-to-weight warning of a run that goes on) run as
subprocesses, all at once in one batch.
"""

from __future__ import annotations

import concurrent.futures
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mavsitl.cli import main
from mavsitl.physics.airframe import airframe_path, load_airframe

ROOT = Path(__file__).resolve().parents[1]
HEAVY_MASS_KG = 5.0  # the pelican's 1.32 kg rotors cannot lift this


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# A UDP port nobody listens on: the HIL link of a px4 run sends there and runs on alone, so a case that
# wrongly got past its check would still end after its 0.1 s.
HIL_PORT = _free_port(socket.SOCK_DGRAM)
RUN = ["run", "--speed", "max", "--duration", "0.1", "--no-zenoh", "--no-gcs"]
PX4 = ["run", "--autopilot", "px4", "--speed", "max", "--duration", "0.1", "--no-zenoh",
       "--hil", f"udpout:127.0.0.1:{HIL_PORT}"]
AP = ["autopilot", "--hil", f"udpout:127.0.0.1:{HIL_PORT}", "--no-gcs", "--timeout", "1"]
SQUARE = str(ROOT / "examples" / "square.toml")
SQUARE_PX4 = str(ROOT / "examples" / "square_px4.toml")


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    """Hostile input files, by the name the cases use in braces."""
    d = tmp_path_factory.mktemp("bad")
    (d / "bin.toml").write_bytes(b"\x00\x01\xff\xfe\x00binary")
    (d / "latin1.toml").write_bytes('name = "été"\n'.encode("latin-1"))
    (d / "dir.toml").mkdir()
    (d / "dir.npz").mkdir()
    (d / "plain").mkdir()
    (d / "afile").write_text("x")
    (d / "bad.json5").write_text('{ mode: "peer", listen: { endpoints: [\n')
    (d / "badtypes.plan").write_text('{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", '
                                     '"command": "x", "params": [0, 0, 0, 0, 0, 0, 0]}]}}')
    pelican = airframe_path("pelican").read_text()
    heavy = re.sub(r"^mass_kg = 1\.32", f"mass_kg = {HEAVY_MASS_KG}", pelican, flags=re.M)
    assert heavy != pelican
    (d / "heavy.toml").write_text(heavy.replace('name = "pelican"', 'name = "heavy"'))
    square = Path(SQUARE).read_text()
    (d / "heavy_scn.toml").write_text(square.replace('airframe = "pelican"', 'airframe = "heavy.toml"'))
    (d / "bad_seed.toml").write_text(square.replace("seed = 1", "seed = -1"))
    (d / "bad_alt.toml").write_text(square.replace('end = "disarmed"',
                                                   'end = "disarmed"\n[home]\nalt_msl_m = 1e300'))
    (d / "bin_mission.toml").write_text(
        'airframe = "pelican"\nduration_s = 10.0\nmission_file = "bin.toml"\n')
    (d / "dir_mission.toml").write_text(
        'airframe = "pelican"\nduration_s = 10.0\nmission_file = "plain"\n')
    (d / "types_mission.toml").write_text(
        'airframe = "pelican"\nduration_s = 10.0\nmission_file = "badtypes.plan"\n')
    (d / "bin_airframe.toml").write_text('airframe = "bin.toml"\nduration_s = 10.0\n')
    (d / "tiny_speed.toml").write_text('duration_s = 10.0\nspeed = 1e-300\n')
    return {p.name: str(p) for p in d.iterdir()} | {"dir": str(d)}


def _fill(argv: list[str], files: dict[str, str]) -> list[str]:
    return [re.sub(r"\{([^}]+)\}", lambda m: files[m[1]], a) for a in argv]


# (id, argv, what the one line must name). Every one fails before a simulator is built.
IN_PROCESS = [
    # --duration, --seed, --instance: run (both autopilots), mission, autopilot --hil
    ("run-duration-nan", [*RUN, "--duration", "nan"], "--duration"),
    ("run-duration-inf", [*RUN, "--duration", "inf"], "--duration"),
    ("run-duration-negative", [*RUN, "--duration", "-5"], "--duration"),
    ("run-duration-empty", [*RUN, "--duration", ""], "--duration"),
    ("px4-duration-nan", [*PX4, "--duration", "nan"], "--duration"),
    ("px4-duration-inf", [*PX4, "--duration", "inf"], "--duration"),
    ("px4-duration-negative", [*PX4, "--duration", "-5"], "--duration"),
    ("run-seed-negative", [*RUN, "--seed", "-1"], "--seed"),
    ("run-seed-huge", [*RUN, "--seed", str(2**63)], "--seed"),
    ("run-seed-text", [*RUN, "--seed", "abc"], "--seed"),
    ("px4-seed-negative", [*PX4, "--seed", "-1"], "--seed"),
    ("mission-seed-negative", ["mission", SQUARE, "--seed", "-1"], "--seed"),
    ("scenario-seed-negative", ["mission", "{bad_seed.toml}"], "seed"),
    ("autopilot-seed-negative", [*AP, "--seed", "-1"], "--seed"),
    ("run-instance-255", [*RUN, "--instance", "255"], "--instance"),
    ("run-instance-negative", [*RUN, "--instance", "-1"], "--instance"),
    ("run-instance-70000", [*RUN, "--instance", "70000"], "--instance"),
    ("px4-instance-255", [*PX4, "--instance", "255"], "--instance"),
    ("px4-instance-70000", [*PX4, "--instance", "70000"], "--instance"),
    ("px4-instance-negative", [*PX4, "--instance", "-1"], "--instance"),
    ("mission-instance-255", ["mission", SQUARE_PX4, "--instance", "255"], "--instance"),
    ("autopilot-instance-255", [*AP, "--instance", "255"], "--instance"),
    ("autopilot-instance-negative", [*AP, "--instance", "-1"], "--instance"),
    # binary, non-UTF-8, directory or empty-named input files
    ("run-airframe-binary", [*RUN, "--airframe", "{bin.toml}"], "bin.toml"),
    ("run-airframe-latin1", [*RUN, "--airframe", "{latin1.toml}"], "latin1.toml"),
    ("run-airframe-dir-toml", [*RUN, "--airframe", "{dir.toml}"], "dir.toml"),
    ("run-airframe-dir", [*RUN, "--airframe", "{plain}"], "plain"),
    ("run-airframe-empty", [*RUN, "--airframe", ""], "airframe"),
    ("px4-airframe-binary", [*PX4, "--airframe", "{bin.toml}"], "bin.toml"),
    ("px4-airframe-dir", [*PX4, "--airframe", "{dir.toml}"], "dir.toml"),
    ("autopilot-airframe-binary", [*AP, "--airframe", "{bin.toml}"], "bin.toml"),
    ("autopilot-airframe-dir", [*AP, "--airframe", "{dir.toml}"], "dir.toml"),
    ("airframes-binary", ["airframes", "{bin.toml}"], "bin.toml"),
    ("airframes-dir", ["airframes", "{plain}"], "plain"),
    ("fig10-airframe-latin1", ["fig10", "--airframe", "{latin1.toml}"], "latin1.toml"),
    ("scenario-binary", ["mission", "{bin.toml}"], "bin.toml"),
    ("scenario-latin1", ["mission", "{latin1.toml}"], "latin1.toml"),
    ("scenario-dir-toml", ["mission", "{dir.toml}"], "dir.toml"),
    ("scenario-dir", ["mission", "{plain}"], "plain"),
    ("scenario-empty", ["mission", ""], "PATH ''"),
    ("scenario-airframe-binary", ["mission", "{bin_airframe.toml}"], "bin.toml"),
    ("scenario-mission-binary", ["mission", "{bin_mission.toml}"], "mission_file"),
    ("scenario-mission-dir", ["mission", "{dir_mission.toml}"], "mission_file"),
    ("scenario-mission-types", ["mission", "{types_mission.toml}"], "mission_file"),
    ("scenario-home-altitude", ["mission", "{bad_alt.toml}"], "alt_msl_m"),
    ("scenario-speed-tiny", ["mission", "{tiny_speed.toml}"], "speed"),
    ("run-sensors-binary", [*RUN, "--sensors", "{bin.toml}"], "--sensors"),
    ("run-sensors-dir", [*RUN, "--sensors", "{plain}"], "--sensors"),
    ("run-sensors-empty", [*RUN, "--sensors", ""], "--sensors"),
    ("px4-sensors-binary", [*PX4, "--sensors", "{bin.toml}"], "--sensors"),
    ("run-params-binary", [*RUN, "--params-file", "{bin.toml}"], "--params-file"),
    ("run-params-dir", [*RUN, "--params-file", "{plain}"], "--params-file"),
    ("run-params-missing-dir", [*RUN, "--params-file", "/nonexistent/p.params"], "--params-file"),
    ("autopilot-params-binary", [*AP, "--params-file", "{bin.toml}"], "--params-file"),
    ("run-mission-binary", [*RUN, "--mission", "{bin.toml}"], "--mission"),
    ("run-mission-dir", [*RUN, "--mission", "{plain}"], "--mission"),
    ("run-mission-empty", [*RUN, "--mission", ""], "--mission"),
    ("run-mission-types", [*RUN, "--mission", "{badtypes.plan}"], "--mission"),
    ("autopilot-mission-binary", [*AP, "--mission", "{bin.toml}"], "--mission"),
    ("run-zenoh-config-dir", [*RUN[:-2], "--no-gcs", "--zenoh-config", "{plain}"], "--zenoh-config"),
    # the files a run writes: checked before the first tick
    ("run-log-missing-dir", [*RUN, "--log", "/nonexistent/run.npz"], "--log"),
    ("run-log-onto-dir", [*RUN, "--log", "{dir.npz}"], "--log"),
    ("run-log-onto-plain-dir", [*RUN, "--log", "{plain}"], "--log"),
    ("run-log-empty", [*RUN, "--log", ""], "--log"),
    ("px4-log-onto-dir", [*PX4, "--log", "{dir.npz}"], "--log"),
    ("px4-log-missing-dir", [*PX4, "--log", "/nonexistent/run.npz"], "--log"),
    ("mission-log-onto-dir", ["mission", SQUARE, "--log", "{dir.npz}"], "--log"),
    # A missing directory is made for mission's results (as --report-dir's); under a file it cannot be.
    ("mission-log-under-a-file", ["mission", SQUARE, "--log", "{afile}/run.npz"], "--log"),
    ("mission-junit-onto-dir", ["mission", SQUARE, "--junit", "{plain}"], "--junit"),
    ("mission-report-dir-file", ["mission", SQUARE, "--report-dir", "{afile}"], "--report-dir"),
    ("mission-report-dir-empty", ["mission", SQUARE, "--report-dir", ""], "--report-dir"),
    ("autopilot-report-onto-dir", [*AP, "--report", "{plain}"], "--report"),
    ("autopilot-report-missing-dir", [*AP, "--report", "/nonexistent/r.json"], "--report"),
    ("fig10-out-missing-dir", ["fig10", "--out", "/nonexistent/f.png"], "--out"),
    ("fig10-text-onto-dir", ["fig10", "--text", "{plain}"], "--text"),
    # numbers
    ("run-speed-tiny", [*RUN, "--speed", "1e-300"], "--speed"),
    ("mission-speed-tiny", ["mission", SQUARE, "--speed", "1e-300"], "--speed"),
    ("run-home-altitude", [*RUN, "--home", "47.4,8.5,1e300"], "--home"),
    ("autopilot-home-altitude", [*AP, "--home", "47.4,8.5,20000"], "--home"),
    ("px4-lockstep-timeout-inf", [*PX4, "--lockstep-timeout", "inf"], "--lockstep-timeout"),
    ("px4-status-interval-nan", [*PX4, "--status-interval", "nan"], "--status-interval"),
    ("px4-status-interval-negative", [*PX4, "--status-interval", "-1"], "--status-interval"),
    ("px4-truth-interval-huge", [*PX4, "--truth-interval", str(10**14)], "--truth-interval"),
    ("autopilot-timeout-nan", [*AP, "--timeout", "nan"], "--timeout"),
    ("autopilot-timeout-negative", [*AP, "--timeout", "-1"], "--timeout"),
    ("autopilot-max-time-nan", [*AP, "--max-time", "nan"], "--max-time"),
    ("autopilot-max-time-inf", [*AP, "--max-time", "inf"], "--max-time"),
    ("autopilot-takeoff-alt-nan", [*AP, "--fly", "--takeoff-alt", "nan"], "--takeoff-alt"),
    ("autopilot-takeoff-alt-negative", [*AP, "--fly", "--takeoff-alt", "-5"], "--takeoff-alt"),
    ("autopilot-hold-nan", [*AP, "--fly", "--hold", "nan"], "--hold"),
    # the rest
    ("run-gcs-udp-unresolvable", [*RUN[:-1], "--gcs-udp", "nosuchhost.invalid:14550"], "--gcs-udp"),
    ("bench-only-unknown", ["bench", "--only", "bogus"], "--only"),
    ("run-unknown-option", [*RUN, "--bogus"], "--bogus"),
    ("fig10-airframe-heavy", ["fig10", "--airframe", "{heavy.toml}"], "--airframe"),
]


def _in_process(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize(("argv", "names"), [pytest.param(a, n, id=i) for i, a, n in IN_PROCESS])
def test_bad_input_is_one_line_exit_2(argv, names, files, capsys):
    argv = _fill(argv, files)
    rc, out, err = _in_process(argv, capsys)
    lines = err.strip().splitlines()
    assert rc == 2, (out, err)
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"mavsitl {argv[0]}: error: "), lines[0]
    assert _fill([names], files)[0] in lines[0], lines[0]


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads every file whatever its mode")
def test_unreadable_airframe_is_one_line(tmp_path, capsys):
    f = tmp_path / "secret.toml"
    f.write_text(airframe_path("pelican").read_text())
    f.chmod(0)
    rc, _, err = _in_process([*RUN, "--airframe", str(f)], capsys)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and str(f) in lines[0] and "permission denied" in lines[0]


def _check_ratio(line: str, kind: str, heavy_file: str) -> None:
    """The line is a ``kind`` naming the heavy airframe's thrust-to-weight ratio as its model computes it."""
    ratio = load_airframe(heavy_file).thrust_to_weight
    # The file differs from pelican in its mass alone, so its ratio is pelican's scaled by the masses.
    pelican = load_airframe("pelican")
    assert ratio == pytest.approx(pelican.thrust_to_weight * pelican.mass_kg / HEAVY_MASS_KG, rel=1e-12)
    assert ratio < 1
    printed = re.search(r"thrust-to-weight ratio (\d+\.\d+) <= 1", line)
    assert printed is not None, line
    assert printed[1] == f"{ratio:.3f}"
    assert f": {kind}: " in line


def test_px4_run_warns_of_the_ratio_and_goes_on(files, capsys):
    rc, out, err = _in_process(_fill([*PX4, "--airframe", "{heavy.toml}"], files), capsys)
    lines = err.strip().splitlines()
    assert rc == 0, err
    assert len(lines) == 1 and lines[0].startswith("mavsitl run: warning: ") and "Traceback" not in err
    _check_ratio(lines[0], "warning", files["heavy.toml"])
    assert "final: t=0.100s" in out  # the run went on to its --duration


def test_zenoh_optional_warns_and_runs_without_the_mirror(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        rc, out, err = _in_process([*PX4[:-3], "--hil", PX4[-1], "--zenoh-listen", f"tcp/127.0.0.1:{port}",
                                    "--zenoh-optional"], capsys)
    lines = err.strip().splitlines()
    assert rc == 0, err
    assert len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith("warning: Zenoh mirror off") and f"tcp/127.0.0.1:{port}" in lines[0]
    assert "Zenoh mirror: off" in out and "final: t=0.100s" in out


# The real entry point, as subprocesses: a few of the cases above, and those that get further (the
# mirror opens, the heavy airframe's run goes on). (id, argv, exit code, what the one line names).
SUBPROCESS = [
    ("run-duration-nan", [*RUN, "--duration", "nan"], 2, "--duration"),
    ("run-seed-text", [*RUN, "--seed", "abc"], 2, "--seed"),
    ("scenario-binary", ["mission", "{bin.toml}"], 2, "bin.toml"),
    ("run-zenoh-busy-port", [*RUN[:-2], "--no-gcs", "--zenoh-listen", "tcp/127.0.0.1:{busy}"], 2,
     "--zenoh-listen"),
    ("px4-zenoh-bad-endpoint", [*PX4[:-3], "--hil", PX4[-1], "--zenoh-listen", "tcp/notanaddress"], 2,
     "--zenoh-listen"),
    ("px4-zenoh-bad-config", [*PX4[:-3], "--hil", PX4[-1], "--zenoh-config", "{bad.json5}"], 2,
     "--zenoh-config"),
    ("run-heavy", [*RUN, "--airframe", "{heavy.toml}"], 0, "thrust-to-weight"),
    ("mission-heavy", ["mission", "{heavy_scn.toml}"], 2, "thrust-to-weight"),
]


@pytest.fixture(scope="module")
def batch(files) -> dict[str, subprocess.CompletedProcess]:
    """Every SUBPROCESS case, two at a time, while a listener holds the 'busy' Zenoh port."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        names = files | {"busy": str(busy.getsockname()[1])}

        def one(argv: list[str]) -> subprocess.CompletedProcess:
            # subprocess.run kills the child on its timeout (and on any exception while waiting).
            return subprocess.run([sys.executable, "-m", "mavsitl.cli", *_fill(argv, names)],
                                  capture_output=True, text=True, timeout=120, cwd=files["dir"])

        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            futures = {i: pool.submit(one, a) for i, a, _, _ in SUBPROCESS}
            results = {i: f.result() for i, f in futures.items()}
    return {"names": names, **results}


@pytest.mark.parametrize(("case", "argv", "code", "names"),
                         [pytest.param(i, a, c, n, id=i) for i, a, c, n in SUBPROCESS])
def test_real_cli_gives_one_line(batch, case, argv, code, names):
    proc = batch[case]
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == code, (proc.stdout[-2000:], proc.stderr)
    assert "Traceback" not in proc.stderr
    assert len(lines) == 1, proc.stderr
    assert _fill([names], batch["names"])[0] in lines[0], lines[0]
    assert lines[0].startswith(f"mavsitl {argv[0]}: {'warning' if code == 0 else 'error'}: "), lines[0]


@pytest.mark.parametrize(("case", "kind"), [("run-heavy", "warning"), ("mission-heavy", "error")])
def test_thrust_problem_names_the_airframes_ratio(batch, files, case, kind):
    _check_ratio(batch[case].stderr.strip(), kind, files["heavy.toml"])


def test_heavy_run_still_runs_to_its_duration(batch):
    stopped = [x for x in batch["run-heavy"].stdout.splitlines() if x.startswith("mavsitl: stopped at t = ")]
    assert len(stopped) == 1 and float(stopped[0].split("t = ")[1].split()[0]) == pytest.approx(0.1, abs=0.01)


def test_zenoh_optional_is_documented(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "--zenoh-optional" in capsys.readouterr().out
    assert "--zenoh-optional" in (ROOT / "README.md").read_text()
