"""Closed-loop properties on the thesis cases (cardiopace.sim.loop)."""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.controllers import PiController
from cardiopace.science.hinf_control import AdaptiveHinfController
from cardiopace.science.presets import exercise_spec
from cardiopace.science.registry import make_controller
from cardiopace.sim.human import HumanActuation
from cardiopace.sim.loop import (
    LoopResult,
    profile_overshoot_pct,
    run_closed_loop,
    segment_overshoots_pct,
)
from cardiopace.sim.subjects import switch_model

CASES = [(s, e) for s in ("S1", "S2") for e in ("walking", "cycling", "rowing")]


@pytest.mark.parametrize(("subject", "exercise"), CASES)
def test_adaptive_hinf_tracks_each_profile_step(subject: str, exercise: str) -> None:
    band = exercise_spec(exercise).band
    r = run_closed_loop(switch_model(subject, exercise), AdaptiveHinfController(), band=band)
    assert r.hr_rest == 70.0
    assert np.all((r.er_target >= band[0]) & (r.er_target <= band[1]))
    # the last 2 minutes of each 10-minute segment are within 2 bpm of the target on
    # average (the switch models cannot hold 115 bpm with a constant cadence: the loop
    # rides a small limit cycle there)
    for seg in range(3):
        tail = slice(seg * 60 + 48, seg * 60 + 60)
        assert abs(np.mean(r.hr_true[tail] - r.hr_target[tail])) < 2.0
    assert r.rejected_designs == 0


def test_a_due_redesign_waits_for_an_estimate_it_can_be_made_for() -> None:
    # S1 walking: after three samples (t = 30 s, the thesis's N = 3) the RLS estimate has
    # an unstable pole (radius 1.32). The redesign is not attempted on it (that would be
    # a rejected design); it is made at the next tick, and every design's model is one
    # the design can be made for (reference: the pole radius and static gain of each
    # event's theta, computed here with numpy).
    band = exercise_spec("walking").band
    c = AdaptiveHinfController()
    run_closed_loop(switch_model("S1", "walking"), c, band=band)
    assert [tick for tick, _ in c.postponed] == [3]
    assert "stable" in c.postponed[0][1]
    assert c.events[0].tick == 4 and c.events[0].accepted
    assert [ev.tick for ev in c.events[1:4]] == [15, 27, 39]  # the schedule is kept
    for ev in c.events:
        a1, a2, b1, b2 = ev.theta
        assert np.max(np.abs(np.roots([1.0, a1, a2]))) < 1.0
        assert (b1 + b2) / (1.0 + a1 + a2) > 0.0


def test_human_variant_is_stable_and_inside_the_band() -> None:
    band = exercise_spec("rowing").band
    plant = HumanActuation.for_exercise(switch_model("S2", "rowing"), "rowing", seed=4)
    r = run_closed_loop(plant, PiController(), band=band)
    assert np.all((r.er_target >= band[0]) & (r.er_target <= band[1]))
    assert r.rmse_bpm < 15.0
    assert 0.0 < r.r_er < 1.0


def test_overshoot_is_percent_of_target() -> None:
    hr_t = np.array([100.0] * 3 + [115.0] * 3 + [100.0] * 3)
    hr = np.array([90.0, 101.0, 100.0, 110.0, 116.15, 115.0, 105.0, 97.0, 100.0])
    # rising to 100: 1 % above; rising to 115: 1.15/115 = 1 %; falling to 100: 3 % below
    assert profile_overshoot_pct(hr, hr_t) == pytest.approx(3.0)
    assert segment_overshoots_pct(hr, hr_t) == pytest.approx([1.0, 1.0, 3.0])
    # HR that never passes a target: negative excursions, and no overshoot
    below = np.array([90.0, 95.0, 99.0, 110.0, 112.0, 114.0, 105.0, 103.0, 101.0])
    assert segment_overshoots_pct(below, hr_t) == pytest.approx([-1.0, -100 / 115, -1.0])
    assert profile_overshoot_pct(below, hr_t) == 0.0


@pytest.mark.parametrize(("subject", "exercise"), CASES)
def test_the_2dof_forms_track_and_cue_the_steps_more_gently(subject: str, exercise: str) -> None:
    """The H∞ law behind the reference prefilter (causal, and fed one tick ahead): it
    tracks each segment as the thesis form does (the same tail criterion as above), and
    at the target steps its cue changes less, its ΔER_T,rms is lower: the prefilter is
    there so that a 15-bpm step is not answered at once with the band's edge."""
    band = exercise_spec(exercise).band
    plain = run_closed_loop(
        switch_model(subject, exercise), make_controller("adaptive-hinf"), band=band
    )
    for name in ("adaptive-hinf-2dof", "adaptive-hinf-preview"):
        r = run_closed_loop(switch_model(subject, exercise), make_controller(name), band=band)
        assert np.all((r.er_target >= band[0]) & (r.er_target <= band[1]))
        assert r.rejected_designs == 0
        for seg in range(3):
            tail = slice(seg * 60 + 48, seg * 60 + 60)
            assert abs(np.mean(r.hr_true[tail] - r.hr_target[tail])) < 2.0
        if name == "adaptive-hinf-2dof":

            def jump(x: LoopResult) -> float:
                return max(abs(x.er_target[k] - x.er_target[k - 1]) for k in (60, 120))

            assert jump(r) < jump(plain)
            assert r.d_er_rms < plain.d_er_rms
