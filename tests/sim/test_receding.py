"""Tests of the receding-horizon references that know the plant (cardiopace.sim.receding)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cardiopace.bench.closed_loop import run_bench
from cardiopace.science.controllers import ControlContext
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import exercise_spec
from cardiopace.science.profile import HrProfile, Segment
from cardiopace.sim.cohort import ArxSubject
from cardiopace.sim.floor_problem import floor_problem
from cardiopace.sim.floor_search import window_search
from cardiopace.sim.loop import run_closed_loop
from cardiopace.sim.receding import KnownPlantRecedingController
from cardiopace.sim.registry import make_plant
from cardiopace.sim.subjects import switch_model

# expected: docs/thesis.md, "The switch-model benchmark": the noise-free floor and the
# causal reference (receding horizon, 30 samples, plant known, future targets not), bpm
THESIS_FLOOR = {("S1", "cycling"): 3.237, ("S2", "walking"): 2.707}
THESIS_CAUSAL_REF = {("S2", "walking"): 3.215}

# identical up to t = 450 s; B's target rises to 125 bpm from there
PROFILE_A = HrProfile((Segment("a", 300.0, 100.0), Segment("b", 300.0, 115.0)))
PROFILE_B = HrProfile(
    (Segment("a", 300.0, 100.0), Segment("b", 150.0, 115.0), Segment("c", 150.0, 125.0))
)


def test_with_the_plant_and_ten_ticks_of_preview_the_loop_reaches_the_floor() -> None:
    # A receding horizon that knows the switch model and 100 s of the profile: its
    # closed-loop RMSE, scored by the loop, within 2 % of the floor of docs/thesis.md (which our
    # oracle improves on by 1.2 % here). The loop and the floor search then agree on
    # which HR is scored against which target: were they a tick apart, a controller
    # optimising the floor's cost would score far worse in the loop.
    case = ("S1", "cycling")
    ctl = KnownPlantRecedingController(switch_model(*case), horizon=10)
    r = run_closed_loop(switch_model(*case), ctl, band=exercise_spec("cycling").band)
    assert r.rmse_bpm <= THESIS_FLOOR[case] * 1.02
    # reference: the floor problem scores the same sequence to the same RMSE
    problem = floor_problem(*case)
    assert problem.rmse(r.er_target[:-1]) == pytest.approx(r.rmse_bpm, rel=1e-9)
    assert np.all((r.er_target >= 0.36) & (r.er_target <= 1.4))


def test_the_causal_form_does_not_read_the_future_and_the_preview_form_does() -> None:
    def run(profile: HrProfile, preview: bool) -> np.ndarray:
        ctl = KnownPlantRecedingController(
            switch_model("S2", "walking"), horizon=10, preview=preview
        )
        r = run_closed_loop(switch_model("S2", "walking"), ctl, profile, band=(0.36, 1.4))
        return r.er_target

    t_change = 45  # tick of t = 450 s, where the profiles part
    causal_a, causal_b = run(PROFILE_A, False), run(PROFILE_B, False)
    np.testing.assert_array_equal(causal_a[:t_change], causal_b[:t_change])
    assert not np.array_equal(causal_a, causal_b)
    preview_a, preview_b = run(PROFILE_A, True), run(PROFILE_B, True)
    assert not np.array_equal(preview_a[:t_change], preview_b[:t_change])


def test_the_causal_reference_reproduces_the_table_or_improves_on_it() -> None:
    # The oracle's rule for the floor (within 2 % or better), applied to the causal
    # reference; and a causal controller cannot get below the floor by more than an
    # optimiser's tolerance (our floor improves on the table's by 0.3 % on this case).
    case = ("S2", "walking")
    ctl = KnownPlantRecedingController(switch_model(*case), horizon=30, preview=False)
    r = run_closed_loop(switch_model(*case), ctl, band=exercise_spec("walking").band)
    assert r.rmse_bpm <= THESIS_CAUSAL_REF[case] * 1.02
    assert r.rmse_bpm >= THESIS_FLOOR[case] * 0.98


def test_under_a_rate_limit_every_cue_keeps_to_it_from_the_last_cue() -> None:
    # with a human who does not perform the cues exactly (the limit is on ER_T, not on
    # the cadence performed, which the controller does not read)
    band = exercise_spec("rowing").band
    ctl = KnownPlantRecedingController(switch_model("S1", "rowing"), horizon=5)
    plant = make_plant("S1", "rowing", human=True, seed=0)
    r = run_closed_loop(plant, ctl, PROFILE_A, band=band, max_step_hz=0.05)
    assert np.max(np.abs(np.diff(r.er_target))) <= 0.05 + 1e-9
    assert r.er_target[0] > 0.05  # the first cue after rest (ER = 0) is free
    assert np.max(r.er_target) > 0.42  # it reaches the upper rows, limit and all
    assert not np.allclose(r.er_applied, r.er_target)  # the human did not follow exactly


def test_a_cue_the_safety_rules_changed_is_the_one_the_next_plan_starts_from() -> None:
    ctl = KnownPlantRecedingController(switch_model("S1", "cycling"), horizon=5)
    ctx = ControlContext(band=(0.36, 1.4), hr_rest=70.0, target=PROFILE_A.target, max_step_hz=0.01)
    ctl.reset(ctx)
    assert ctl.update(70.0, 0.0, 0.0) == pytest.approx(1.4)  # the climb starts at the top
    ctl.applied(0.5)  # the supervisor cued 0.5 Hz instead
    assert abs(ctl.update(75.0, 0.5, 10.0) - 0.5) <= 0.01 + 1e-12


def test_bench_adds_the_references_on_the_clean_variant() -> None:
    seen: list[tuple[int, int]] = []
    rows = run_bench(
        controllers=["pi"],
        variants=["clean", "noisy"],
        cases=[("S2", "walking")],
        oracle=False,
        references=True,
        reference_horizon=5,
        progress=lambda d, t, label: seen.append((d, t)),
    )
    names = [(r.variant, r.controller) for r in rows]
    assert names == [
        ("clean", "pi"),
        ("noisy", "pi"),
        ("clean", "oracle-rh"),
        ("clean", "oracle-rh-causal"),
    ]
    assert seen[-1] == (4, 4)


class _FirstInputs:
    """A controller that records what it is told before its first cue, then cues one ER."""

    name = "spy"

    def __init__(self, er: float) -> None:
        self.er = er
        self.seen: list[object] = []

    def reset(self, ctx: ControlContext) -> None:
        assert ctx.target is not None
        targets = [ctx.target(10.0 * k) for k in range(180)]
        self.seen.append((ctx.band, ctx.hr_rest, ctx.ts, ctx.theta0, ctx.max_step_hz, targets))

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        if t == 0.0:
            self.seen.append((hr_meas, er_est))
        return self.er


def test_no_first_cue_brings_both_rowing_subjects_within_a_tenth_of_the_floor() -> None:
    # The "blocked" of docs/measured.md for the preview target (<= 1.10 x the floor on every clean
    # case). (1) Before its first cue a controller is told the same on S1 and S2 rowing:
    # the band, the profile and a rest phase at ER = 0 whose HR is 70 bpm on both, noise
    # and all. Any controller then cues the same first ER on both. (2) On S1 rowing every
    # sequence that starts at or below the row-2/row-3 threshold (0.42 Hz) ends more than
    # 10 % above the floor, and on S2 rowing every one that starts above it does. The
    # sequences are searched with the floor's own search, the first ER fixed, from the
    # same starts that find the floor without it (so the ratio is not the search's
    # shortfall), on a grid of first ERs over each side.
    band = exercise_spec("rowing").band
    threshold = switch_model("S1", "rowing").switch_hi
    assert threshold == switch_model("S2", "rowing").switch_hi == 0.42
    for noise in (False, True):
        told = []
        for subject in ("S1", "S2"):
            spy = _FirstInputs(band[1])
            run_closed_loop(make_plant(subject, "rowing", noise=noise), spy, band=band)
            told.append(spy.seen)
        assert told[0] == told[1]

    starts = (0.3, 0.38, 0.5, 0.6, 0.666)

    def best(subject: str, first: float | None) -> float:
        problem = floor_problem(subject, "rowing")
        n = problem.n
        found = math.inf
        for s in starts:
            u = np.full(n, s)
            if first is not None:
                u[0] = first
            _, cost = window_search(problem, u, (0 if first is None else 1, n), max_rounds=200)
            found = min(found, problem.rmse_of(cost))
        return found

    # reference: the floor of docs/thesis.md for S1 rowing (2.382 bpm); on S2 rowing our oracle
    # improves on the table's 4.127 bpm by 24 % (docs/measured.md), so its floor is the one to beat
    floor_s1, floor_s2 = best("S1", None), best("S2", None)
    assert floor_s1 == pytest.approx(2.382, rel=0.02)
    assert floor_s2 < 4.127 * 0.8
    for first in np.linspace(band[0], threshold, 6):
        assert best("S1", float(first)) > 1.10 * floor_s1, first
    for first in np.linspace(threshold + 1e-6, band[1], 6):
        assert best("S2", float(first)) > 1.10 * floor_s2, first


def test_bad_input_raises() -> None:
    plant = switch_model("S1", "walking")
    with pytest.raises(InvalidInputError, match="SwitchModelPlant"):
        KnownPlantRecedingController(ArxSubject((-0.9, 0.1, 9.0, -1.0)))  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="horizon"):
        KnownPlantRecedingController(plant, horizon=0)
    with pytest.raises(InvalidInputError, match="first_er"):
        KnownPlantRecedingController(plant, first_er=float("nan"))
    outside = KnownPlantRecedingController(plant, first_er=2.0)
    with pytest.raises(InvalidInputError, match="outside the band"):
        outside.reset(ControlContext(band=(0.36, 1.4), hr_rest=70.0, target=PROFILE_A.target))
    with pytest.raises(InvalidInputError, match="Ts = 10"):
        KnownPlantRecedingController(plant).reset(
            ControlContext(band=(0.36, 1.4), hr_rest=70.0, ts=5.0, target=PROFILE_A.target)
        )
    ctl = KnownPlantRecedingController(plant, horizon=3)
    with pytest.raises(InvalidInputError, match="reset"):
        ctl.update(70.0, 0.0, 0.0)
    with pytest.raises(InvalidInputError, match="profile"):
        ctl.reset(ControlContext(band=(0.36, 1.4), hr_rest=70.0))
    ctl.reset(ControlContext(band=(0.36, 1.4), hr_rest=70.0, target=PROFILE_A.target))
    ctl.update(70.0, 0.0, 0.0)
    with pytest.raises(InvalidInputError, match="in order"):
        ctl.update(75.0, 1.0, 20.0)


def test_on_s1_walking_the_first_cue_alone_decides_more_than_a_tenth_of_the_floor() -> None:
    # The claim behind the "not met" of docs/measured.md for the preview target (<= 1.10 x the
    # floor): a controller that knows the plant exactly from its second cue on, but
    # starts at the band's top (as a learned linear model, whose gain is positive,
    # does), ends more than 10 % above the same controller free to plan its first cue.
    # The free one starts just below the row-3 threshold, where b1 is largest.
    band = exercise_spec("walking").band
    free = KnownPlantRecedingController(switch_model("S1", "walking"), horizon=10)
    top = KnownPlantRecedingController(switch_model("S1", "walking"), horizon=10, first_er=band[1])
    r_free = run_closed_loop(switch_model("S1", "walking"), free, band=band)
    r_top = run_closed_loop(switch_model("S1", "walking"), top, band=band)
    assert r_top.er_target[0] == band[1]
    assert r_free.er_target[0] < band[1]
    assert r_top.rmse_bpm > 1.10 * r_free.rmse_bpm
    # reference: an open-loop search over the whole profile with the first ER fixed at the
    # top finds no better sequence from other starts (so the 10 % is not the receding
    # search's shortfall)
    problem = floor_problem("S1", "walking")
    n = problem.n
    best = math.inf
    for start in (r_top.er_target[:n], np.full(n, 0.9), np.full(n, 1.2)):
        start = np.r_[band[1], start[1:]]
        _, cost = window_search(problem, start, (1, n), max_rounds=200)
        best = min(best, problem.rmse_of(cost))
    assert best > 1.10 * r_free.rmse_bpm
    assert best == pytest.approx(r_top.rmse_bpm, rel=0.01)
