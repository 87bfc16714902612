"""Tests of the closed-loop benchmark harness (cardiopace.bench.closed_loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cardiopace.bench.closed_loop import (
    bench_cohorts,
    law_stable_on,
    run_bench,
    run_cohort,
    summarise_cohort,
    tail_stable,
)
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import BENCHMARK_FLOOR_BPM
from cardiopace.science.registry import CONTROLLERS
from cardiopace.sim.human import HumanActuation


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
        # the floor of docs/thesis.md for S1 rowing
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
    over = [r["overshoot_pct"] for r in runs]
    assert all(math.isfinite(v) and v >= 0 for v in over)
    # the overshoot is the largest segment excursion, or 0; each run names its subject
    for r in runs:
        assert len(r["segment_overshoot_pct"]) == 3  # climb, step up, step down
        assert r["overshoot_pct"] == pytest.approx(max(0.0, *r["segment_overshoot_pct"]))
    cohorts = bench_cohorts(2, seed=1)
    assert [tuple(r["theta"]) for r in runs if r["exercise"] == "rowing"] == [
        s.theta for s in cohorts["rowing"]
    ]
    assert s[0]["overshoot_median_pct"] == pytest.approx(float(np.median(over)))
    assert s[0]["overshoot_p95_pct"] == pytest.approx(float(np.percentile(over, 95)))


def test_the_cohort_bench_draws_different_subjects_for_each_exercise() -> None:
    # walking and cycling share a band: drawn from one seed they were the same subjects
    cohorts = bench_cohorts(5, seed=0)
    thetas = {ex: [s.theta for s in subs] for ex, subs in cohorts.items()}
    assert set(thetas) == {"walking", "cycling", "rowing"}
    assert not set(thetas["walking"]) & set(thetas["cycling"])
    assert not set(thetas["walking"]) & set(thetas["rowing"])
    assert not set(thetas["cycling"]) & set(thetas["rowing"])
    again = bench_cohorts(5, seed=0)  # and it is seeded
    assert [s.theta for s in again["rowing"]] == thetas["rowing"]
    assert [s.theta for s in bench_cohorts(5, seed=1)["walking"]] != thetas["walking"]


def _trace(tail_before: np.ndarray, tail_last: np.ndarray) -> np.ndarray:
    # 120 settled ticks, then the two 5-minute windows the verdict compares
    return np.concatenate([np.zeros(120), tail_before, tail_last])


def test_tail_stable_tells_growth_and_divergence_from_a_noisy_wander() -> None:
    t = np.arange(30) * 10.0
    rng = np.random.default_rng(7)

    # the noisy variant's disturbance in both windows (docs/thesis.md: a 1-bpm sinusoid of
    # period 120 s plus Gaussian noise of SD 1 bpm), and in the last a slow wander of 3 bpm
    # on top, as cadence noise gives (cohort rowing #55 ended like this)
    def noise() -> np.ndarray:
        return np.sin(2 * np.pi * t / 120.0) + rng.normal(0.0, 1.0, 30)

    assert tail_stable(_trace(noise(), noise() + 3.0 * np.sin(2 * np.pi * t / 100.0)))
    # the same wander after a calm window is a swing that grew
    assert not tail_stable(_trace(0.2 * noise(), noise() + 3.0 * np.sin(2 * np.pi * t / 100.0)))
    # an oscillation whose amplitude doubles every 100 s: its last window swings far more
    growing = np.exp(np.log(2.0) * np.arange(60) * 10.0 / 100.0) * 0.2
    osc = growing * np.sin(2 * np.pi * np.arange(60) * 10.0 / 80.0)
    assert np.max(np.abs(osc[-30:])) < 15.0  # it is the growth, not the bound, that counts
    assert not tail_stable(_trace(osc[:30], osc[30:]))
    # a run that ends 20 bpm off the target is not stable, however steady
    assert not tail_stable(_trace(np.full(30, 20.0), np.full(30, 20.0)))
    # NaN (a diverged simulation) is not stable
    bad = np.zeros(30)
    bad[-1] = np.nan
    assert not tail_stable(_trace(np.zeros(30), bad))
    with pytest.raises(InvalidInputError, match="ticks"):
        tail_stable(np.zeros(59))


def test_law_stable_on_agrees_with_the_closed_loop_poles_by_hand() -> None:
    # first-order-like plant y[k] = 0.5 y[k-1] + u[k-1] (a1 = -0.5, a2 = 0, b1 = 1, b2 = 0)
    # under a proportional law u = kp e: closed-loop pole 0.5 - kp (Åström and Wittenmark,
    # Computer-Controlled Systems, 3rd ed., section 3.2), stable iff |0.5 - kp| < 1
    theta = (-0.5, 0.0, 1.0, 0.0)
    assert law_stable_on([1.0], [1.0], theta)  # pole -0.5
    assert not law_stable_on([1.6], [1.0], theta)  # pole -1.1
    assert not law_stable_on([-0.6], [1.0], theta)  # pole 1.1
    # a discrete integrator u[k] = u[k-1] + ki e[k] on the same plant: the characteristic
    # polynomial (z - 0.5)(z - 1) + ki z = z^2 + (ki - 1.5) z + 0.5, stable for 0 < ki < 3
    assert law_stable_on([0.5, 0.0], [1.0, -1.0], theta)
    assert not law_stable_on([3.2, 0.0], [1.0, -1.0], theta)


def test_cohort_rows_carry_the_final_law_verdict() -> None:
    runs = run_cohort(1, controllers=["adaptive-hinf", "mpc"], seed=2)
    by = {r["controller"]: r for r in runs if r["exercise"] == "cycling"}
    # the H∞ law is linear: it gets a verdict; the MPC has no fixed law
    assert isinstance(by["adaptive-hinf"]["final_law_stable"], bool)
    assert by["mpc"]["final_law_stable"] is None
    s = {c["controller"]: c for c in summarise_cohort(runs)}
    assert s["mpc"]["final_law_unstable"] is None  # not 0: there is no law to judge
    assert s["adaptive-hinf"]["final_law_unstable"] in (0, 1)


def test_a_rate_limit_reaches_every_controller_and_bad_limits_are_refused() -> None:
    # reference: the closed-loop runner itself, given the same rate limit
    from cardiopace.science.presets import exercise_spec
    from cardiopace.science.registry import make_controller
    from cardiopace.sim.loop import run_closed_loop
    from cardiopace.sim.subjects import switch_model

    case = ("S1", "cycling")
    limited = run_bench(
        controllers=["mpc"], variants=["clean"], cases=[case], oracle=False, max_step_hz=0.1
    )
    free = run_bench(controllers=["mpc"], variants=["clean"], cases=[case], oracle=False)
    ref = run_closed_loop(
        switch_model(*case),
        make_controller("mpc"),
        band=exercise_spec("cycling").band,
        max_step_hz=0.1,
        seed=0,
    )
    assert np.max(np.abs(np.diff(ref.er_target))) <= 0.1 + 1e-9
    assert limited[0].rmse_bpm == pytest.approx(ref.rmse_bpm, abs=1e-12)
    assert limited[0].rmse_bpm != pytest.approx(free[0].rmse_bpm, abs=1e-6)
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(InvalidInputError, match="max_step_hz"):
            run_bench(controllers=["pi"], cases=[case], oracle=False, max_step_hz=bad)


def test_a_rate_limit_reaches_the_cohort_runs_too() -> None:
    # `cardiopace bench --max-step-hz X --cohort N` printed and stored X for the whole
    # output, but the cohort's runs ignored it. Reference: the closed-loop runner itself,
    # on the same subject, human and seed as the cohort's first rowing run.
    from cardiopace.science.presets import exercise_spec
    from cardiopace.science.registry import make_controller
    from cardiopace.sim.loop import run_closed_loop

    limited = run_cohort(1, controllers=["pi"], seed=4, max_step_hz=0.05)
    free = run_cohort(1, controllers=["pi"], seed=4)
    assert all(r["largest_step_hz"] <= 0.05 + 1e-9 for r in limited)
    assert any(r["largest_step_hz"] > 0.05 for r in free)
    subj = bench_cohorts(1, seed=4)["rowing"][0]
    ref = run_closed_loop(
        HumanActuation.for_exercise(subj, "rowing", seed=4),
        make_controller("pi"),
        band=exercise_spec("rowing").band,
        seed=4,
        max_step_hz=0.05,
    )
    (row,) = [r for r in limited if r["exercise"] == "rowing"]
    assert row["rmse_bpm"] == pytest.approx(ref.rmse_bpm, abs=1e-12)
    moves = np.diff(ref.er_target)
    assert row["largest_step_hz"] == pytest.approx(float(np.max(moves)))
    assert row["largest_fall_hz"] == pytest.approx(float(np.max(-moves)))
    with pytest.raises(InvalidInputError, match="max_step_hz"):
        run_cohort(1, controllers=["pi"], max_step_hz=-0.1)


@pytest.mark.slow
def test_every_controller_is_stable_on_every_thesis_case_with_a_human() -> None:
    # the human variant's target, as a closed-loop property: whatever the RMSE, no
    # controller may end a thesis case diverging or with a growing swing (tail_stable)
    rows = run_bench(variants=["human"], oracle=False)
    assert len(rows) == 6 * len(CONTROLLERS)
    unstable = [(r.subject, r.exercise, r.controller) for r in rows if not r.stable]
    assert unstable == []
    assert all(r.rejected_designs == 0 for r in rows)
