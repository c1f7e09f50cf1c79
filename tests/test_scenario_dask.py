"""`mavsitl mission --dask`: a suite on a real distributed.LocalCluster (worker processes on 127.0.0.1, no
dashboard) gives exactly the runs this process gives for the same seeds."""

from __future__ import annotations

import json

from test_scenario_suite import hop

from mavsitl import cli
from mavsitl.scenario import api


def test_a_suite_on_a_local_dask_cluster_gives_the_runs_of_this_process(tmp_path, capsys):
    from distributed import LocalCluster

    hop(tmp_path / "s" / "a.toml", extra="[dispersions]\nmass = { sigma_pct = 3 }")
    hop(tmp_path / "s" / "b.toml", alt_limit=2.0)
    out = tmp_path / "out"
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        scheduler_port=0,
        dashboard_address=None,
    ) as cluster:
        rc = cli.main(
            [
                "mission",
                str(tmp_path / "s"),
                "--seeds",
                "1..2",
                "--dask",
                cluster.scheduler_address,
                "--report-dir",
                str(out),
                "--junit",
                str(out / "j.xml"),
                "--quiet",
            ]
        )
    text = capsys.readouterr().out
    assert rc == 1 and f"on the Dask cluster at {cluster.scheduler_address}" in text
    assert "result: FAILED (2 of 4 runs passed)" in text
    for name in ("a", "b"):
        for seed in (1, 2):
            rep = json.loads((out / f"{name}.seed{seed}.report.json").read_text())
            here = api.run(tmp_path / "s" / f"{name}.toml", seed=seed)
            assert rep["passed"] == here.passed == (name == "a")
            assert [c["measured"] for c in rep["checks"]] == [c.measured for c in here.checks]
            assert {d["quantity"]: d["drawn"] for d in rep["dispersions"]} == here.draw


def test_an_unreachable_scheduler_is_one_line_and_exit_2(tmp_path, capsys):
    import socket

    hop(tmp_path / "a.toml", extra='seeds = "1..2"')
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = cli.main(["mission", str(tmp_path / "a.toml"), "--dask", f"tcp://127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert rc == 2 and f"--dask tcp://127.0.0.1:{port}: cannot reach the scheduler" in err
    assert len(err.strip().splitlines()) == 1


def test_a_port_that_accepts_and_never_answers_is_one_line_within_the_connect_deadline(tmp_path, capsys):
    """A typo's port (the dashboard's 8787 for 8786, any TCP service) accepts and says nothing Dask
    understands: the suite says so after its 15 s deadline, instead of waiting for ever."""
    import socket
    import threading
    import time

    hop(tmp_path / "a.toml", extra='seeds = "1..2"')
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    held: list = []
    done = threading.Event()

    def accept() -> None:
        srv.settimeout(0.2)
        while not done.is_set():
            try:
                held.append(srv.accept()[0])
            except OSError:
                continue

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        t0 = time.monotonic()
        rc = cli.main(
            ["mission", str(tmp_path / "a.toml"), "--dask", f"tcp://127.0.0.1:{srv.getsockname()[1]}"]
        )
        wall = time.monotonic() - t0
    finally:
        done.set()
        t.join(5)
        for c in held:
            c.close()
        srv.close()
    err = capsys.readouterr().err
    assert rc == 2 and "cannot reach the scheduler" in err and len(err.strip().splitlines()) == 1, err
    assert wall < 40
