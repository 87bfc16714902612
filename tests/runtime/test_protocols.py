"""Protocol modes and presets (runtime/protocols.py): HR, PRBS, VO2 SBF, VO2 control."""

from __future__ import annotations

import pytest

from cardiopace.runtime.protocols import (
    PRESET_NAMES,
    ProtocolError,
    get_protocol,
    mode_of,
    protocol_from_phases,
)
from cardiopace.science.prbs import PRBS_BITS
from cardiopace.science.presets import exercise_spec


def test_modes_follow_the_name() -> None:
    assert [mode_of(n) for n in ("hr-thesis", "constant", "custom")] == ["hr"] * 3
    assert mode_of("prbs") == "prbs"
    assert mode_of("vo2-sbf") == "vo2-sbf"
    assert mode_of("vo2-control") == "vo2-control"
    assert set(PRESET_NAMES) == {"hr-thesis", "constant", "prbs", "vo2-sbf", "vo2-control"}


@pytest.mark.parametrize(
    ("exercise", "levels_per_min"), [("cycling", (48, 60)), ("rowing", (28, 30))]
)
def test_prbs_preset_is_the_thesis_sequence(exercise: str, levels_per_min: tuple[int, int]) -> None:
    # expected: thesis VO2 chapter, "Experimental Protocols": the 20-bit code, 48/60
    # pedals/min (cycling), 28/30 strokes/min (rowing); 60 s a bit is our default
    proto = get_protocol("prbs", exercise=exercise)
    assert proto.mode == "prbs" and proto.phases[0].is_rest and proto.rest_s == 300.0
    bits = [p.bit for p in proto.phases[1:]]
    assert bits == list(PRBS_BITS) == [1, 0, 0, 1, 0, 1, 1, 1, 0, 1, 1, 0, 0, 0, 1, 1, 1, 1, 1, 0]
    lo, hi = levels_per_min
    for p in proto.phases[1:]:
        assert p.duration_s == 60.0
        assert p.er_hz == pytest.approx((hi if p.bit else lo) / 60.0)
        assert p.target_bpm is None and p.target_vo2 is None
    assert proto.duration_s == 300 + 20 * 60


def test_prbs_needs_the_exercise() -> None:
    with pytest.raises(ProtocolError, match="needs the exercise"):
        get_protocol("prbs")


@pytest.mark.parametrize("name", ["vo2-sbf", "vo2-control"])
def test_vo2_presets_are_the_thesis_targets(name: str) -> None:
    # expected: thesis section "Experimental Results" (SBF): 20 then 10 ml/min/kg
    proto = get_protocol(name)
    assert proto.mode == name
    assert [p.target_vo2 for p in proto.phases] == [None, 20.0, 10.0]
    assert proto.vo2_target(0.0) == 20.0
    assert proto.vo2_target(599.0) == 20.0
    assert proto.vo2_target(600.0) == 10.0
    assert proto.vo2_target(1e6) == 10.0  # the last holds
    assert get_protocol("hr-thesis").vo2_target(100.0) is None


def test_tables_take_the_mode_s_target() -> None:
    rows = [
        {"name": "rest", "duration_s": 60, "target_vo2": None},
        {"name": "high", "duration_s": 120, "target_vo2": 18.5},
    ]
    proto = protocol_from_phases("vo2-control", rows)
    assert proto.phases[1].target_vo2 == 18.5
    table = proto.as_table()
    assert table[1] == {
        "name": "high",
        "duration_s": 120.0,
        "target_bpm": None,
        "target_vo2": 18.5,
        "er_hz": None,
        "bit": None,
    }
    # the table round-trips
    assert protocol_from_phases("vo2-control", table) == proto


@pytest.mark.parametrize(
    ("name", "row", "message"),
    [
        ("vo2-sbf", {"target_bpm": 100}, "takes target_vo2, not target_bpm"),
        ("vo2-sbf", {"target_vo2": 2.0}, r"target_vo2 must satisfy 3 <= target_vo2 <= 80"),
        ("vo2-sbf", {"target_vo2": 81}, "target_vo2 must satisfy"),
        ("vo2-sbf", {}, "target_vo2 must be a number"),
        ("custom", {"target_vo2": 20}, "takes target_bpm, not target_vo2"),
        ("prbs", {"er_hz": 2.0}, r"er_hz must lie in the exercise's band \[0.36, 1.4\] Hz"),
        ("prbs", {"er_hz": 0.8, "bit": 2}, "bit must be 0 or 1"),
        ("prbs", {"er_hz": float("nan")}, "er_hz must be finite"),
    ],
)
def test_bad_rows_are_named(name: str, row: dict[str, object], message: str) -> None:
    rows = [{"name": "rest", "duration_s": 60}, {"name": "x", "duration_s": 60, **row}]
    with pytest.raises(ProtocolError, match=message):
        protocol_from_phases(name, rows, exercise="cycling")


def test_rest_phase_takes_no_target() -> None:
    with pytest.raises(ProtocolError, match="rest phase: its target_vo2 must be null"):
        protocol_from_phases(
            "vo2-sbf",
            [
                {"name": "rest", "duration_s": 60, "target_vo2": 5},
                {"name": "x", "duration_s": 60, "target_vo2": 9},
            ],
        )


def test_prbs_levels_checked_against_the_exercise_band() -> None:
    lo, hi = exercise_spec("rowing").band
    rows = [{"name": "rest", "duration_s": 60}, {"name": "b", "duration_s": 60, "er_hz": 0.8}]
    assert not lo <= 0.8 <= hi
    with pytest.raises(ProtocolError, match="band"):
        protocol_from_phases("prbs", rows, exercise="rowing")
    assert protocol_from_phases("prbs", rows, exercise="cycling").phases[1].er_hz == 0.8
