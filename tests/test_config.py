"""Airframe files: every bad input is an error naming the file, the field and what was expected."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

from mavsitl.config import ConfigError
from mavsitl.physics.airframe import Airframe, load_airframe, preset_names

PELICAN = (resources.files("mavsitl.airframes") / "pelican.toml").read_text()


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


CASES = [
    # (description, edit of the pelican file, field named, expectation named)
    ("missing field", lambda s: re.sub(r"^mass_kg = .*$", "", s, flags=re.M), "mass_kg", "missing"),
    ("wrong type", lambda s: s.replace("mass_kg = 1.32", 'mass_kg = "heavy"'),
     "mass_kg", "expected a number"),
    ("non-positive mass", lambda s: s.replace("mass_kg = 1.32", "mass_kg = -1.0"), "mass_kg", "> 0"),
    ("singular J", lambda s: s.replace("[0.0, 0.0, 0.0239]", "[0.0, 0.0, 0.0]"),
     "inertia_kg_m2", "positive-definite"),
    ("rank-deficient A", lambda s: s.replace("[0.0, 0.211, 0.0]", "[0.0, -0.211, 0.0]").replace(
        'position_frd_m = [-0.211, 0.0, 0.0]', 'position_frd_m = [0.211, 0.0, 0.0]'),
     "actuation_matrix", "rank"),
    ("unknown key", lambda s: s.replace("mass_kg = 1.32", "mass_kg = 1.32\nmas_kg = 1.3"),
     "mas_kg", "unknown key"),
    ("unknown nested key", lambda s: s.replace("max_voltage_V = 11.1", "max_voltage_V = 11.1\nvmax = 3"),
     "motor.vmax", "unknown key"),
    ("bad spin", lambda s: s.replace('spin = "cw"', 'spin = "clockwise"', 1),
     "rotors[1].spin", "'ccw', 'cw'"),
    ("negative resistance", lambda s: s.replace("resistance_ohm = 0.1107", "resistance_ohm = -0.1"),
     "motor.resistance_ohm", "> 0"),
    ("bad channel map",
     lambda s: s.replace("channel_to_rotor = [2, 0, 1, 3]", "channel_to_rotor = [0, 0, 1, 3]"),
     "channel_to_rotor", "permutation"),
    ("wrong vector length", lambda s: s.replace("[0.0, -0.211, 0.0]", "[0.0, -0.211]"),
     "rotors[0].position_frd_m", "3 values"),
]


@pytest.mark.parametrize("desc,edit,field,expected", CASES, ids=[c[0] for c in CASES])
def test_bad_airframe_names_file_field_and_expectation(tmp_path, desc, edit, field, expected):
    path = _write(tmp_path, edit(PELICAN))
    with pytest.raises(ConfigError) as info:
        load_airframe(path)
    msg = str(info.value)
    assert str(path) in msg
    assert field in msg
    assert expected in msg


def test_bad_airframe_exits_2_without_traceback(tmp_path):
    path = _write(tmp_path, PELICAN.replace("mass_kg = 1.32", "mass_kg = 0"))
    proc = subprocess.run([sys.executable, "-m", "mavsitl.cli", "airframes", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "mass_kg" in lines[0] and str(path) in lines[0]


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_airframe(_write(tmp_path, "mass_kg = = 1"))
    with pytest.raises(ConfigError, match="file not found"):
        load_airframe(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not a preset"):
        load_airframe("no_such_airframe")


def test_every_config_field_has_unit_and_doc():
    def walk(cls):
        for f in dataclasses.fields(cls):
            assert f.metadata.get("unit"), f"{cls.__name__}.{f.name} has no unit"
            assert f.metadata.get("doc"), f"{cls.__name__}.{f.name} has no doc"
            if dataclasses.is_dataclass(f.type if not isinstance(f.type, str) else None):
                walk(f.type)

    walk(Airframe)
    from mavsitl.physics.airframe import BodyDrag, GroundSpec, MotorSpec, RotorSpec

    for cls in (BodyDrag, GroundSpec, MotorSpec, RotorSpec):
        walk(cls)


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_line_has_a_source_comment(name):
    text = (resources.files("mavsitl.airframes") / f"{name}.toml").read_text()
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("["):
            continue
        assert "#" in s, f"{name}.toml: no source comment on: {s}"


def test_presets_are_frozen():
    af = load_airframe("iris")
    with pytest.raises(dataclasses.FrozenInstanceError):
        af.mass_kg = 2.0  # type: ignore[misc]
