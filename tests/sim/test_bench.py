"""Tests of the closed-loop benchmark harness (cardiopace.sim.bench)."""

from __future__ import annotations

import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import BENCHMARK_FLOOR_BPM
from cardiopace.sim.bench import run_bench, run_cohort, summarise_cohort


def test_rows_carry_the_case_references_and_stay_in_band() -> None:
    seen: list[tuple[int, int]] = []
    rows = run_bench(
        controllers=["pi", "mpc"],
        variants=["clean", "noisy"],
        cases=[("S1", "rowing")],
        oracle=False,
        progress=lambda d, t, label: seen.append((d, t)),
    )
    assert len(rows) == 4
    assert seen[-1] == (4, 4)
    for r in rows:
        # thesis-facts.md's floor for S1 rowing
        assert r.floor_bpm == BENCHMARK_FLOOR_BPM[("S1", "rowing")] == 2.382
        assert r.ratio_floor == pytest.approx(r.rmse_bpm / 2.382)
        assert 0.27 <= r.er_min_hz <= r.er_max_hz <= 0.666
    with pytest.raises(InvalidInputError, match="variant"):
        run_bench(variants=["windy"], oracle=False)


def test_cohort_summary() -> None:
    runs = run_cohort(2, controllers=["pi"], seed=1)
    assert len(runs) == 6  # 2 subjects x 3 exercises x 1 controller
    s = summarise_cohort(runs)
    assert s[0]["controller"] == "pi" and s[0]["runs"] == 6
    assert s[0]["out_of_band"] == 0
