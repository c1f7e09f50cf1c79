"""Every served parameter is read by the autopilot, PX4 names keep PX4's meaning, and a gain set at run
time is what the controller uses on the next tick (#19)."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

import mavsitl
from mavsitl.autopilot.autopilot import FlightMode
from mavsitl.autopilot.control import Controller
from mavsitl.autopilot.params import AutopilotParams, ParamError, ParameterStore, param_info
from mavsitl.engine.simulator import Simulator

PKG = Path(mavsitl.__file__).parent
PARAMS_PY = PKG / "autopilot" / "params.py"


def _reads(tree: ast.AST) -> set[str]:
    """Names read as parameters: ``x.NAME`` (a load), ``x.get("NAME")`` and ``getattr(x, "NAME")``."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Load):
            out.add(node.attr)
        elif isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Attribute) and f.attr == "get" and node.args:
                arg = node.args[0]
            elif isinstance(f, ast.Name) and f.id == "getattr" and len(node.args) >= 2:
                arg = node.args[1]
            else:
                continue
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                out.add(arg.value)
    return out


def test_every_served_parameter_is_read_outside_the_parameter_module():
    # Static: comments and docstrings do not count, only code that reads the value. params.py itself
    # (defaults, ranges, the battery order check) is not a use of the parameter.
    reads: set[str] = set()
    for path in PKG.rglob("*.py"):
        if path.resolve() != PARAMS_PY.resolve():
            reads |= _reads(ast.parse(path.read_text(encoding="utf-8"), str(path)))
    served = [f.name for f in dataclasses.fields(AutopilotParams)]
    assert len(served) > 50  # the walk found the parameter set, not an empty one
    assert [n for n in served if n not in reads] == []


def test_the_static_check_sees_an_unread_parameter():
    # The check above would fail for a parameter nothing reads: a name only in a comment or docstring
    # is not a read, an attribute load, a .get("…") or a getattr(…, "…") is.
    src = (
        '"""MSL_DOC_ONLY"""\n# MSL_COMMENT\nx = p.MSL_A + s.get("MSL_B") + getattr(p, "MSL_C")\np.MSL_D = 1\n'
    )
    got = _reads(ast.parse(src)) & {"MSL_DOC_ONLY", "MSL_COMMENT", "MSL_A", "MSL_B", "MSL_C", "MSL_D"}
    assert got == {"MSL_A", "MSL_B", "MSL_C"}


def test_the_rate_gains_are_mavsitl_s_own_and_the_unread_ones_are_gone():
    names = {i.name for i in param_info()}
    # PX4's MC_*RATE_P/I are a normalized torque (0.01-0.5): mavsitl's angular-acceleration gains
    # must not wear those names, or QGroundControl's PX4 metadata shows them out of range.
    for axis in ("ROLL", "PITCH", "YAW"):
        for k in ("P", "I"):
            assert f"MC_{axis}RATE_{k}" not in names and f"MSL_{axis}RATE_{k}" in names
    assert not names & {"MIS_YAW_TMT", "MPC_IDLE_TAKEOFF"}
    assert all(len(n) <= 16 for n in names)  # MAVLink param_id is char[16]
    store = ParameterStore(AutopilotParams())
    with pytest.raises(ParamError, match=r"unknown parameter 'MC_ROLLRATE_P' \(renamed MSL_ROLLRATE_P: "):
        store.set("MC_ROLLRATE_P", 0.15)
    with pytest.raises(ParamError, match=r"unknown parameter 'MIS_YAW_TMT' \(no longer served"):
        store.get("MIS_YAW_TMT")


@pytest.mark.parametrize(
    ("px4_name", "own_name"),
    [("EKF2_GYR_B_NOISE", "MSL_EKF_GB_NOISE"), ("EKF2_ACC_B_NOISE", "MSL_EKF_AB_NOISE"),
     ("EKF2_GPS_DRIFT", "MSL_EKF_GPS_DRFT"), ("EKF2_GPS_DRIFT_T", "MSL_EKF_GPS_TAU"),
     ("EKF2_BARO_DRIFT", "MSL_EKF_BAR_DRFT"), ("EKF2_BARO_DRFT_T", "MSL_EKF_BAR_TAU")],
)
def test_the_estimator_s_own_noises_leave_px4_s_names(px4_name, own_name):
    """PX4's EKF2_*_B_NOISE is a per-step σ/dt and it has no drift states: mavsitl's density and drift
    parameters carry its own prefix, and the old name says where it went."""
    names = {i.name for i in param_info()}
    assert px4_name not in names and own_name in names
    with pytest.raises(ParamError, match=rf"unknown parameter '{px4_name}' \(renamed {own_name}: "):
        ParameterStore(AutopilotParams()).get(px4_name)


def test_a_params_file_with_a_retired_name_says_what_became_of_it(tmp_path):
    from pymavlink.dialects.v20 import common as m2

    from mavsitl.config import ConfigError
    from mavsitl.link.params import ParamServer

    f = tmp_path / "old.params"
    f.write_text("# Vehicle-Id Component-Id Name Value Type\n1\t1\tMC_PITCHRATE_I\t10.0\t9\n")
    server = ParamServer([ParameterStore(AutopilotParams())], mav=m2.MAVLink(None), file=f)
    with pytest.raises(
        ConfigError, match=r"old.params:2: unknown parameter 'MC_PITCHRATE_I' \(renamed MSL_PITCHRATE_I"
    ):
        server.load()


@pytest.fixture(scope="module")
def loitering():
    """Iris on truth, in Hold at 10 m: each test then gives a goto to the north-east, so that every
    loop (roll and pitch, horizontal and vertical) has an error to act on."""
    sim = Simulator.from_options(
        airframe="iris", seed=5, log_rate_hz=0, truth=True, params={"MIS_TAKEOFF_ALT": 10.0}
    )
    ap = sim.autopilot
    sim.run(predicate=lambda s: ap.status.prearm_ok, max_us=30_000_000)
    assert ap.takeoff(10.0).accepted and ap.arm().accepted
    sim.run(predicate=lambda s: ap.mode == FlightMode.AUTO_LOITER, max_us=sim.t_us + 30_000_000)
    yield sim
    sim.close()


@pytest.mark.parametrize(
    ("name", "factor"),
    [
        ("MC_ROLL_P", 1.3),
        ("MC_PITCH_P", 0.8),
        ("MPC_XY_P", 1.5),
        ("MPC_XY_VEL_P_ACC", 1.4),
        ("MPC_Z_VEL_P_ACC", 1.3),
        ("MSL_ROLLRATE_P", 1.2),
    ],
)
def test_a_gain_set_at_run_time_is_the_controller_s_on_the_next_tick(loitering, name, factor):
    """The tick after a ParameterStore.set, the motor commands are those of a controller built afresh
    with the new value (same inputs, same integrator state), and not those of the old value."""
    sim = loitering
    ap = sim.autopilot
    start = sim.vehicle.p_ned_m.copy()
    lat, lon, alt = ap.frame.to_geodetic(start[0] + 30.0, start[1] + 20.0, -14.0)
    assert ap.reposition(lat, lon, alt).accepted
    sim.run_for(1.0)  # accelerating and climbing towards it
    calls = []
    ctrl = ap.controller
    orig = ctrl.update

    def recording(mode, p, v, a, q, w, sp, dt, integrate=True):
        pre = (ctrl.I.copy(), ctrl.allocator.unallocated.copy())
        args = tuple(np.array(x, dtype=float, copy=True) for x in (p, v, a, q, w, sp))
        u = orig(mode, p, v, a, q, w, sp, dt, integrate)
        calls.append((mode, args, dt, integrate, pre, u.copy()))
        return u

    old = ap.params.values
    new_value = round(getattr(old, name) * factor, 4)
    lo, hi = ap.params.range_of(name)
    assert lo <= new_value <= hi
    ctrl.update = recording
    try:
        ap.params.set(name, new_value)
        assert sim.tick()  # one autopilot tick (BLOCK_US)
    finally:
        del ctrl.update
    assert calls
    mode, args, dt, integrate, (I0, unalloc0), u = calls[0]

    def reference(params):
        ref = Controller(ctrl.airframe, params, ctrl.level)
        ref.I[:] = I0
        ref.allocator.unallocated[:] = unalloc0
        return ref.update(mode, *args, dt, integrate).copy()

    with_new = reference(dataclasses.replace(old, **{name: new_value}))
    with_old = reference(old)
    np.testing.assert_allclose(u, with_new, rtol=0, atol=1e-12)
    # The change shows in the commands (on iris the motor commands are 0..1).
    assert np.max(np.abs(with_new - with_old)) > 1e-6
    ap.params.set(name, getattr(old, name))
