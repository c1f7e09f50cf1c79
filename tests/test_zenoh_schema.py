"""docs/zenoh.md ↔ mavsitl.link.zenoh_schema: the documented tables are the schema module's, field for
field and column for column, and the rows encoder and decoder agree with them.

The payload side (what a running mirror publishes, cut at the documented columns) is
tests/test_zenoh.py::test_rows_decoded_with_the_documented_columns_equal_the_simulators_numbers.
"""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from mavsitl.link import zenoh_schema as S

DOC = Path(__file__).resolve().parents[1] / "docs" / "zenoh.md"

# A unit suffix per unit, so the field *name* says what the unit column says.
_NAME_SUFFIX = {"m": "_m", "m/s": "_m_s", "m/s^2": "_m_s2", "rad": "_rad", "rad/s": "_rad_s", "deg": "_deg",
                "V": "_V", "A": "_A", "W": "_W", "hPa": "_hPa", "degC": "_degC", "gauss": "_gauss",
                "µs": "_us",
                "s": "_s", "%": "_pct"}


def test_docs_tables_are_the_generated_ones():
    text = DOC.read_text()
    block = text.split(S.BEGIN_MARK, 1)[1].split(S.END_MARK, 1)[0]
    assert block.strip() == S.markdown_tables().strip(), (
        "docs/zenoh.md is out of date: paste mavsitl.link.zenoh_schema.markdown_tables() between the markers")


def test_parsed_docs_equal_the_schema_module():
    documented = S.parse_markdown(DOC.read_text())
    assert list(documented) == [k.suffix for k in S.KEYS]
    for k in S.KEYS:
        doc = documented[k.suffix]
        assert doc.payload == k.payload, k.suffix
        assert [(f, t, u) for f, t, u, _c in doc.fields] == [(f.name, f.type, f.unit) for f in k.fields]
        for n in (4, 6, 8):  # the documented columns are where the module puts each field
            cells = [c for _f, _t, _u, c in doc.fields]
            if k.rows:
                assert [S.parse_column_cell(c, n) for c in cells] == \
                    [(a, a + w) for _f, a, w in S.row_columns(k, n)], (k.suffix, n)
            else:
                assert cells == [""] * len(cells)


def test_the_documented_header_is_the_encoders():
    text = DOC.read_text().split(S.BEGIN_MARK, 1)[1]
    rows = re.findall(r"^\| (\d+) \| (\w+(?:\[\d\])?) \| `(\w+)` \|", text, re.M)
    assert rows == [(str(o), t, n) for o, t, n, _d in S.HEADER_FIELDS]
    sizes = {"char[4]": 4, "uint32": 4}
    assert [int(o) for o, _t, _n in rows] == [0, 4, 8, 12] and sum(sizes[t] for _o, t, _n in rows) == 16
    assert S.ROWS_HEADER.size == 16 and S.ROWS_HEADER.format == "<4sIII"


def test_rows_round_trip_exactly_and_are_little_endian_float64():
    spec = S.key_spec("state")
    n = 6
    rng = np.random.default_rng(1)
    rows = rng.standard_normal((3, S.row_width(spec, n)))
    rows[:, 0] = [0, 20_000, 2**52]  # t_us, exact below 2^53
    (a, w), = [(a, w) for f, a, w in S.row_columns(spec, n) if f.name == "voltage_V"]
    rows[1, a:a + w] = np.nan  # null
    payload = S.encode_rows(rows, n)
    assert payload[:16] == struct.pack("<4sIII", b"MVR1", 3, S.row_width(spec, n), n)
    assert np.frombuffer(payload, "<f8", offset=16).tobytes() == rows.astype("<f8").tobytes()
    decoded, n_back = S.decode_rows(payload)
    assert n_back == n and np.array(decoded).tobytes() == rows.tobytes()  # bit for bit, NaN included
    samples = S.decode("mavsitl/v/state", payload)
    assert [s["t_us"] for s in samples] == [0, 20_000, 2**52] and all(type(s["t_us"]) is int for s in samples)
    assert samples[1]["voltage_V"] is None and len(samples[0]["voltage_V"]) == n
    assert samples[0]["p_ned_m"] == rows[0, 1:4].tolist()
    for s in samples:
        assert type(s["on_ground"]) is bool and list(s) == [f.name for f in spec.fields]
    with pytest.raises(ValueError, match="magic"):
        S.decode_rows(b"XXXX" + payload[4:])
    with pytest.raises(ValueError, match="bytes for 3 rows"):
        S.decode_rows(payload + b"\0" * 8)
    with pytest.raises(ValueError, match="columns, expected"):
        S.row_dicts(spec, [[0.0] * 5], n)


def test_column_cells():
    assert S.column_cell((23, 1), (0, 1)) == "23+n to 22+2n"
    assert S.column_cell((1, 0), (3, 0)) == "1 to 3" and S.column_cell((23, 3), (1, 0)) == "23+3n"
    assert S.parse_column_cell("23+n to 22+2n", 4) == (27, 31)
    assert S.parse_column_cell("1 to n", 8) == (1, 9) and S.parse_column_cell("7", 4) == (7, 8)
    with pytest.raises(ValueError, match="column cell"):
        S.parse_column_cell("7-n", 4)


def test_every_key_starts_with_t_us_and_names_carry_units():
    for k in S.KEYS:
        assert k.fields[0].name == "t_us" and k.fields[0].unit == "µs"
        names = [f.name for f in k.fields]
        assert len(set(names)) == len(names), f"{k.suffix}: duplicate field"
        for f in k.fields:
            if f.unit in _NAME_SUFFIX:
                assert f.name.endswith(_NAME_SUFFIX[f.unit]), \
                    f"{k.suffix}.{f.name}: unit {f.unit} not in the name"
            else:
                assert f.unit == "1", f"{k.suffix}.{f.name}: unit {f.unit!r} has no name suffix rule"
        # Only numbers go into rows; the JSON keys are the low-rate ones.
        assert k.rows == (k.name in ("state", "actuators", "imu", "mag", "baro", "gps")), k.suffix
        if k.rows:
            numeric = r"(int|float|bool|float\[(\d+|n)\])( or null)?"
            assert all(re.fullmatch(numeric, f.type) for f in k.fields), k.suffix


def test_parser_rejects_a_broken_table():
    good = DOC.read_text()
    with pytest.raises(ValueError, match="markers not found"):
        S.parse_markdown(good.replace(S.BEGIN_MARK, ""))
    broken = re.sub(r"\| `p_ned_m` \| float\[3\] \| m \|", "| `p_ned_m` | float[3] |", good, count=1)
    with pytest.raises(ValueError, match="expected 8 cells"):
        S.parse_markdown(broken)


def test_a_renamed_field_in_the_docs_is_detected():
    renamed = DOC.read_text().replace("`v_ned_m_s`", "`vel_ned_m_s`", 1)
    documented = S.parse_markdown(renamed)
    assert [f for f, _t, _u, _c in documented["state"].fields] != [f.name for f in S.key_spec("state").fields]


@pytest.mark.parametrize(("type_", "value", "ok"), [
    ("float[3]", [1.0, 2, -3.5], True), ("float[3]", [1.0, 2.0], False),
    ("float[3]", [1.0, True, 2.0], False),
    ("float[n]", [0.0] * 6, True), ("float[n]", [0.0] * 4, False), ("float[n] or null", None, True),
    ("float", None, False), ("float or null", 1.5, True), ("int", 3, True), ("int", 3.0, False),
    ("int", True, False), ("bool", False, True), ("str", "POSCTL", True), ("object", {"a": 1}, True),
    ("float", float("nan"), False), ("float", math.inf, False),
])
def test_value_matches(type_, value, ok):
    assert S.value_matches(type_, value, 6) is ok


def test_vehicle_names_are_one_key_chunk():
    for good in ("0", "iris-1", "uav_7.a"):
        assert S.check_vehicle_name(good) == good
    for bad in ("", "a/b", "a*", "**", "a b", "x$y", "q?"):
        with pytest.raises(ValueError, match="one Zenoh key chunk"):
            S.check_vehicle_name(bad)
    assert S.spec_of_key("mavsitl/a.b/sensor/gps").name == "gps"
    assert S.spec_of_key("mavsitl/a/other") is None and S.spec_of_key("other/a/state") is None
