"""Tests of cardiopace.science.gas_exchange.

References: every expected value is a hand calculation from the fixture text in
``tests/data/gas/`` (e.g. 256 ml/min / 64.0 kg = 4.0 ml/min/kg), written out in the
comments. The fixtures follow the COSMED layout described in the module docstring; they
are written for these tests, not exported from a device.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.gas_exchange import (
    BreathSeries,
    GasImportError,
    average_to_grid,
    compare,
    parse_breath_by_breath,
)

DATA = Path(__file__).resolve().parent.parent / "data" / "gas"

# The breaths of k4b2_block.csv / k4b2_side.csv, by hand: hh:mm:ss -> s, VO2 / 64 kg.
T_K4 = [3, 7, 10, 14, 18, 21, 25, 30, 33, 38, 62]
VO2_K4 = [4.0, 4.5, 5.0, 3.5, 4.25, 3.75, 4.0, 5.0, 4.5, 4.0, 5.0]


def _read(name: str) -> str:
    return (DATA / name).read_text(encoding="utf-8")


def test_k4b2_block_layout_converts_ml_min_with_the_weight_line() -> None:
    s = parse_breath_by_breath(_read("k4b2_block.csv"))
    # header on line 11, units row on 12; VO2 in ml/min divided by "Weight (kg),64.0"
    assert s.header_line == 11
    assert s.delimiter == "comma"
    assert s.vo2_unit == "ml/min"
    assert s.mass_kg == 64.0
    np.testing.assert_allclose(s.t_s, T_K4)
    np.testing.assert_allclose(s.vo2_ml_min_kg, VO2_K4)
    assert ("Last Name", "Doe") in s.subject
    assert s.n == 11


def test_mass_argument_wins_over_the_file() -> None:
    s = parse_breath_by_breath(_read("k4b2_block.csv"), mass_kg=80.0)
    # 256 / 80 = 3.2, 288 / 80 = 3.6
    np.testing.assert_allclose(s.vo2_ml_min_kg[:2], [3.2, 3.6])
    assert s.mass_kg == 80.0


def test_k4b2_side_by_side_layout_uses_the_per_kg_column() -> None:
    s = parse_breath_by_breath(_read("k4b2_side.csv"))
    # the VO2 column (260, 292 ...) / 64 would give 4.0625, 4.5625: the VO2/Kg column wins
    assert s.header_line == 1
    assert s.vo2_unit == "ml/min/kg"
    np.testing.assert_allclose(s.t_s, T_K4)
    np.testing.assert_allclose(s.vo2_ml_min_kg, VO2_K4)
    assert s.mass_kg == 64.0  # "Weight,64.0" in columns 0-1 beside the table
    assert ("Doe, J. (notes)", "") in s.subject  # a quoted comma stays in its cell


def test_k5_semicolon_decimal_comma() -> None:
    s = parse_breath_by_breath(_read("k5_semicolon.csv"))
    # "3,5" s, "7,25" s ...; VO2 mL/min / "Weight;72,5;kg": 290/72.5 = 4.0,
    # 326.25/72.5 = 4.5, 362.5/72.5 = 5.0, 253.75/72.5 = 3.5
    assert s.delimiter == "semicolon"
    assert s.header_line == 10
    assert s.mass_kg == 72.5
    np.testing.assert_allclose(s.t_s, [3.5, 7.25, 10.0, 14.75])
    np.testing.assert_allclose(s.vo2_ml_min_kg, [4.0, 4.5, 5.0, 3.5])


def test_plain_two_column_csv() -> None:
    s = parse_breath_by_breath(_read("plain.csv"))
    np.testing.assert_allclose(s.t_s, [1.5, 3.0, 5.1, 8.0])
    np.testing.assert_allclose(s.vo2_ml_min_kg, [4.0, 4.2, 4.1, 12.5])
    assert s.mass_kg is None


def test_tab_mm_ss_and_l_min_units() -> None:
    text = "Weight\t80\nTime\tVO2\n\tl/min\n01:00\t0.40\n01:05,\t0.48\n"
    with pytest.raises(GasImportError, match="line 5: time"):
        parse_breath_by_breath(text)  # "01:05," is not a time
    text = "Weight\t80\nTime\tVO2\n\tl/min\n01:00\t0.40\n01:05.5\t0.48\n1:10:00\t0.56\n"
    s = parse_breath_by_breath(text)
    # l/min * 1000 / 80 kg: 0.40 -> 5.0, 0.48 -> 6.0, 0.56 -> 7.0; 1:10:00 = 4200 s
    assert s.vo2_unit == "l/min"
    np.testing.assert_allclose(s.t_s, [60.0, 65.5, 4200.0])
    np.testing.assert_allclose(s.vo2_ml_min_kg, [5.0, 6.0, 7.0])


def test_weight_in_pounds() -> None:
    text = "Weight (lb),176.37\nt,VO2\n1,320\n2,330\n3,340\n"
    s = parse_breath_by_breath(text)
    # 176.37 lb * 0.45359237 = 80.0 kg (to 1e-3); 320 / 80.0 = 4.0
    assert s.mass_kg == pytest.approx(80.0, abs=1e-3)
    assert s.vo2_ml_min_kg[0] == pytest.approx(4.0, abs=1e-4)


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("bad_vo2.csv", "line 17: VO2 'abc' is not a number"),
        ("backwards.csv", "line 4: time goes backwards"),
        ("negative.csv", "line 3: VO2 -0,5 is negative"),
        ("no_header.csv", "no column header with t and VO2 found in the first 60 lines"),
        ("empty.csv", "the file is empty"),
        ("too_few.csv", "too few rows: 2 breath rows"),
        ("no_mass.csv", "VO2 is in ml/min .*mass"),
    ],
)
def test_malformed_files_name_the_fault(name: str, message: str) -> None:
    with pytest.raises(GasImportError, match=message):
        parse_breath_by_breath(_read(name))


def test_more_malformed_rows() -> None:
    with pytest.raises(GasImportError, match="line 3: VO2 is empty"):
        parse_breath_by_breath("t,VO2/Kg\n1,4\n2,\n3,4\n")
    with pytest.raises(GasImportError, match="line 2: time 'x:1' is not a time"):
        parse_breath_by_breath("t,VO2/Kg\nx:1,4\n2,4\n3,4\n")
    with pytest.raises(GasImportError, match="line 3: has 1 fields"):
        parse_breath_by_breath("t,HR,VO2/Kg\n1,90,4\n2\n3,91,4\n")
    with pytest.raises(GasImportError, match="line 1: Weight 'heavy' is not a number"):
        parse_breath_by_breath("Weight,heavy\nt,VO2\n1,4\n2,4\n3,4\n")
    with pytest.raises(GasImportError, match="mass_kg"):
        parse_breath_by_breath("t,VO2\n1,4\n2,4\n3,4\n", mass_kg=5.0)
    with pytest.raises(GasImportError, match="must be a str"):
        parse_breath_by_breath(b"t,VO2\n")  # type: ignore[arg-type]
    # a header beyond line 60 is not searched for
    with pytest.raises(GasImportError, match="first 60 lines"):
        parse_breath_by_breath("x\n" * 60 + "t,VO2/Kg\n1,4\n2,4\n3,4\n")
    # GasImportError is an InvalidInputError (and a ValueError) for callers
    assert issubclass(GasImportError, InvalidInputError)
    assert issubclass(GasImportError, ValueError)


def test_average_to_grid_by_hand() -> None:
    s = parse_breath_by_breath(_read("k4b2_block.csv"))
    t, v = average_to_grid(s)
    # bins (t-10, t]: 0: none; 10: 3,7,10 s -> (4.0+4.5+5.0)/3 = 4.5; 20: 14,18 ->
    # 3.875; 30: 21,25,30 -> (3.75+4.0+5.0)/3 = 4.25; 40: 33,38 -> 4.25; 50, 60: none;
    # 70: 62 s -> 5.0
    np.testing.assert_allclose(t, [0, 10, 20, 30, 40, 50, 60, 70])
    np.testing.assert_allclose(
        v, [np.nan, 4.5, 3.875, 4.25, 4.25, np.nan, np.nan, 5.0], equal_nan=True
    )


def test_average_to_grid_with_offset_and_end() -> None:
    s = parse_breath_by_breath(_read("k4b2_block.csv"))
    t, v = average_to_grid(s, t_offset=5.0, t_end=40.0)
    # session times -2, 2, 5, 9, 13, 16, 20, 25, 28, 33, 57: bin 0 = {-2} -> 4.0;
    # 10 = {2, 5, 9} -> (4.5+5.0+3.5)/3; 20 = {13, 16, 20} -> (4.25+3.75+4.0)/3 = 4.0;
    # 30 = {25, 28} -> 4.75; 40 = {33} -> 4.0; 57 s is after t_end and dropped
    np.testing.assert_allclose(t, [0, 10, 20, 30, 40])
    np.testing.assert_allclose(v, [4.0, 13.0 / 3.0, 4.0, 4.75, 4.0])
    t2, v2 = average_to_grid(s, ts=5.0, t_offset=0.0, t_end=10.0)
    # 5-s bins: (0,5] = {3}, (5,10] = {7, 10}
    np.testing.assert_allclose(t2, [0, 5, 10])
    np.testing.assert_allclose(v2, [np.nan, 4.0, 4.75], equal_nan=True)
    with pytest.raises(InvalidInputError, match="before the session"):
        average_to_grid(s, t_offset=1000.0)
    with pytest.raises(InvalidInputError, match="ts"):
        average_to_grid(s, ts=0.0)


def test_compare_over_finite_bins() -> None:
    measured = np.array([np.nan, 4.0, 5.0, 6.0, 5.0])
    estimated = np.array([3.0, 4.5, 5.0, np.nan, 4.5])
    out = compare(measured, estimated)
    # bins 1, 2, 4: errors -0.5, 0, 0.5 -> RMSE sqrt(0.5/3); measured 4, 5, 5 (mean 14/3):
    # ||y - mean|| = sqrt(4/9 + 1/9 + 1/9) = sqrt(6)/3, fit = (1 - sqrt(0.5)/(sqrt(6)/3)) 100
    assert out["n"] == 3
    assert out["rmse"] == pytest.approx(math.sqrt(0.5 / 3))
    assert out["fit_pct"] == pytest.approx((1 - math.sqrt(0.5) / (math.sqrt(6) / 3)) * 100)
    const = compare([4.0, 4.0, 4.0], [4.0, 4.1, 3.9])
    assert math.isnan(const["fit_pct"])
    with pytest.raises(InvalidInputError, match="at least 2 bins"):
        compare([1.0, np.nan], [np.nan, 1.0])
    with pytest.raises(InvalidInputError, match="same length"):
        compare([1.0, 2.0], [1.0])


def test_breath_series_is_frozen() -> None:
    s = parse_breath_by_breath(_read("plain.csv"))
    assert isinstance(s, BreathSeries)
    with pytest.raises(AttributeError):
        s.mass_kg = 3.0  # type: ignore[misc]
