"""Shared fixtures. Presets are frozen dataclasses, so no test can leak a modified preset into another."""

from __future__ import annotations

import pytest

from mavsitl.physics.airframe import load_airframe, preset_names

# pytest's own fixture for running pytest in a subprocess: the plugin's tests run it as a project would.
pytest_plugins = ["pytester"]


@pytest.fixture(params=preset_names())
def preset(request):
    return load_airframe(request.param)


@pytest.fixture
def rig():
    """A vehicle ground-station link to a fake vehicle, with a pymavlink ground station on loopback."""
    from test_gcs_helpers import FakeVehicle, GroundStation, make_link

    gs = GroundStation()
    veh = FakeVehicle()
    link = make_link(veh, gs)
    try:
        yield veh, link, gs
    finally:
        link.close()
        gs.close()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """The versions this run tested, also under -q (a fresh install takes the newest: README "Tested
    with"), so that a CI log says what it ran with."""
    from importlib.metadata import PackageNotFoundError, version

    names = ("numpy", "scipy", "numba", "pymavlink", "eclipse-zenoh", "pygeomag", "pymap3d", "orjson",
             "mavsdk", "mavsdk-grpc", "MAVProxy", "matplotlib")
    found = []
    for name in names:
        try:
            found.append(f"{name} {version(name)}")
        except PackageNotFoundError:
            found.append(f"{name} (not installed)")
    terminalreporter.write_line("mavsitl dependencies: " + ", ".join(found))
