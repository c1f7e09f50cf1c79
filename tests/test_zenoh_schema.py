"""docs/zenoh.md ↔ mavsitl.link.zenoh_schema: the documented table is the schema module's, field for field.

The payload side (what a running mirror publishes against the documented table) is
tests/test_zenoh.py::test_payloads_match_the_documented_schema.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mavsitl.link import zenoh_schema as S

DOC = Path(__file__).resolve().parents[1] / "docs" / "zenoh.md"

# A unit suffix per unit, so the field *name* says what the unit column says.
_NAME_SUFFIX = {"m": "_m", "m/s": "_m_s", "m/s^2": "_m_s2", "rad": "_rad", "rad/s": "_rad_s", "deg": "_deg",
                "V": "_V", "A": "_A", "W": "_W", "hPa": "_hPa", "degC": "_degC", "gauss": "_gauss",
                "µs": "_us",
                "s": "_s", "%": "_pct"}


def test_docs_table_is_the_generated_one():
    text = DOC.read_text()
    block = text.split(S.BEGIN_MARK, 1)[1].split(S.END_MARK, 1)[0]
    assert block.strip() == S.markdown_table().strip(), (
        "docs/zenoh.md is out of date: paste mavsitl.link.zenoh_schema.markdown_table() between the markers")


def test_parsed_docs_equal_the_schema_module():
    documented = S.parse_markdown(DOC.read_text())
    assert list(documented) == [k.suffix for k in S.KEYS]
    for k in S.KEYS:
        rows = [(f.name, f.type, f.unit) for f in k.fields]
        rows += [(S.SAMPLE_PREFIX + f.name, f.type, f.unit) for f in k.sample_fields]
        assert documented[k.suffix] == rows, k.suffix


def test_sensor_keys_are_batches_of_documented_samples():
    for k in S.KEYS:
        assert k.batched == k.suffix.startswith("sensor/"), k.suffix
        if k.batched:
            assert [f.name for f in k.fields] == ["t_us", S.SAMPLES] and k.fields[1].type == "object[]"
            assert k.sample_fields[0].name == "t_us"
    documented = S.parse_markdown(DOC.read_text())
    top, sample = S.split_batch_fields(documented["sensor/imu"])
    assert top == [("t_us", "int", "µs"), ("samples", "object[]", "1")]
    assert sample == [("t_us", "int", "µs"), ("accel_frd_m_s2", "float[3]", "m/s^2"),
                      ("gyro_frd_rad_s", "float[3]", "rad/s")]
    assert S.value_matches("object[]", [{"t_us": 1}], 4) and not S.value_matches("object[]", [1], 4)


def test_every_key_starts_with_t_us_and_names_carry_units():
    for k in S.KEYS:
        for fields in (k.fields, k.sample_fields) if k.batched else (k.fields,):
            assert fields[0].name == "t_us" and fields[0].unit == "µs"
        names = [f.name for f in k.fields] + [S.SAMPLE_PREFIX + f.name for f in k.sample_fields]
        assert len(set(names)) == len(names), f"{k.suffix}: duplicate field"
        for f in (*k.fields, *k.sample_fields):
            if f.unit in _NAME_SUFFIX:
                assert f.name.endswith(_NAME_SUFFIX[f.unit]), \
                    f"{k.suffix}.{f.name}: unit {f.unit} not in the name"
            else:
                assert f.unit == "1", f"{k.suffix}.{f.name}: unit {f.unit!r} has no name suffix rule"


def test_parser_rejects_a_broken_table():
    good = DOC.read_text()
    with pytest.raises(ValueError, match="markers not found"):
        S.parse_markdown(good.replace(S.BEGIN_MARK, ""))
    broken = re.sub(r"\| `p_ned_m` \| float\[3\] \| m \|", "| `p_ned_m` | float[3] |", good, count=1)
    with pytest.raises(ValueError, match="expected 6 cells"):
        S.parse_markdown(broken)


def test_a_renamed_field_in_the_docs_is_detected():
    renamed = DOC.read_text().replace("`v_ned_m_s`", "`vel_ned_m_s`", 1)
    documented = S.parse_markdown(renamed)
    assert [f for f, _t, _u in documented["state"]] != [f.name for f in S.key_spec("state").fields]


@pytest.mark.parametrize(("type_", "value", "ok"), [
    ("float[3]", [1.0, 2, -3.5], True), ("float[3]", [1.0, 2.0], False),
    ("float[3]", [1.0, True, 2.0], False),
    ("float[n]", [0.0] * 6, True), ("float[n]", [0.0] * 4, False), ("float[n] or null", None, True),
    ("float", None, False), ("float or null", 1.5, True), ("int", 3, True), ("int", 3.0, False),
    ("int", True, False), ("bool", False, True), ("str", "POSCTL", True), ("object", {"a": 1}, True),
    ("float", float("nan"), False),
])
def test_value_matches(type_, value, ok):
    assert S.value_matches(type_, value, 6) is ok


def test_vehicle_names_are_one_key_chunk():
    for good in ("0", "iris-1", "uav_7.a"):
        assert S.check_vehicle_name(good) == good
    for bad in ("", "a/b", "a*", "**", "a b", "x$y", "q?"):
        with pytest.raises(ValueError, match="one Zenoh key chunk"):
            S.check_vehicle_name(bad)
