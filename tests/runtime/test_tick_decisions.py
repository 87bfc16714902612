"""The control tick's pure decisions (cardiopace.runtime.session.tick): the schedule, the
missed ticks, the cue's release after its row's write, the row, the rest means."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from cardiopace.runtime.protocols import get_protocol
from cardiopace.runtime.session.tick import (
    TickAction,
    TickInputs,
    TickKind,
    TickPlan,
    cue_release,
    decide_tick,
    rest_means,
    tick_done,
    tick_init,
    tick_row,
)
from cardiopace.science import safety as sf
from cardiopace.science.cues import Cue

# a rest of 60 s then 120 s of exercise: ticks 1..18, tick 18 the final one
_PROTO = get_protocol(
    "constant",
    [
        {"name": "rest", "duration_s": 60.0},
        {"name": "exercise", "duration_s": 120.0, "target_bpm": 110.0},
    ],
)
_PLAN = TickPlan(_PROTO, data_latency_s=2.0, grace_s=5.0, min_gap_s=4.0)


def test_a_session_from_the_start_runs_its_first_tick_at_10_s_plus_the_latency() -> None:
    state = tick_init(_PLAN, 0.0)
    assert (state.k, state.expected, state.due) == (1, 1, 12.0)
    assert _PLAN.k_end == 18


def test_a_session_that_continues_runs_the_first_tick_after_its_start() -> None:
    assert tick_init(_PLAN, 125.0).k == 13
    assert tick_init(_PLAN, 130.0).k == 14  # tick 13 logged already


def test_a_tick_on_time_runs_with_its_phase_and_kind() -> None:
    state = tick_init(_PLAN, 0.0)
    same, d = decide_tick(state, TickInputs(now=12.3))
    assert same == state
    assert d.action is TickAction.RUN and d.kind is TickKind.REST
    assert (d.k, d.t, d.t_prof) == (1, 10.0, -50.0)
    assert d.phase is not None and d.phase.name == "rest" and d.left == pytest.approx(50.0)
    assert not d.missed
    # tick 6 at t = 60 cues the first exercise period
    _, d = decide_tick(replace(state, k=6, expected=6), TickInputs(now=62.0))
    assert d.kind is TickKind.CONTROL and d.phase is not None and d.phase.name == "exercise"
    assert d.t_prof == 0.0


def test_a_stopped_session_ends_its_ticks() -> None:
    state = tick_init(_PLAN, 0.0)
    same, d = decide_tick(state, TickInputs(now=12.0, stopped=True))
    assert d.action is TickAction.STOP and same == state


def test_a_tick_woken_too_late_is_missed_not_replayed() -> None:
    state = replace(tick_init(_PLAN, 0.0), k=7, expected=7)  # due at 72 s
    # woken at 101 s: ticks 7, 8 and 9 are past their grace; tick 10 (due 102) is in time
    late, d = decide_tick(state, TickInputs(now=101.0))
    assert d.action is TickAction.LATE and late.k == 10 and late.expected == 7
    # woken for tick 10: it runs, and ticks 7 to 9 are logged as missed
    same, d = decide_tick(late, TickInputs(now=102.5))
    assert d.action is TickAction.RUN and d.k == 10 and list(d.missed) == [7, 8, 9]
    after = tick_done(same, 103.0)
    assert (after.k, after.expected) == (11, 11)


def test_a_late_tick_goes_on_by_one_at_least() -> None:
    state = replace(tick_init(_PLAN, 0.0), k=7, expected=7)
    late, d = decide_tick(state, TickInputs(now=77.5))  # 5.5 s late, the grace is 5
    assert d.action is TickAction.LATE and late.k == 8


def test_the_final_tick_is_never_missed() -> None:
    state = replace(tick_init(_PLAN, 0.0), k=18, expected=17)
    same, d = decide_tick(state, TickInputs(now=500.0))
    assert d.action is TickAction.RUN and d.kind is TickKind.FINAL and d.k == 18
    assert list(d.missed) == [17] and same == state
    # a late wake far past the final tick goes to it, not beyond
    late, d = decide_tick(replace(state, k=16, expected=16), TickInputs(now=900.0))
    assert d.action is TickAction.LATE and late.k == 18


def test_a_tick_that_overran_is_not_followed_at_once_by_the_next() -> None:
    state = replace(tick_init(_PLAN, 0.0), k=7, expected=7)
    # tick 7 ended at 79 s: tick 8 (due 82) would start 3 s later, under the 4-s gap
    after = tick_done(state, 79.0)
    assert (after.k, after.expected, after.last_end) == (9, 8, 79.0)
    _, d = decide_tick(after, TickInputs(now=92.0))
    assert d.action is TickAction.RUN and list(d.missed) == [8]
    # ended in time: the next one follows
    assert tick_done(state, 73.0).k == 8


def test_the_gap_rule_never_skips_the_final_tick() -> None:
    state = replace(tick_init(_PLAN, 0.0), k=17, expected=17)
    assert tick_done(state, 181.0).k == 18


def _states() -> tuple[sf.SafetyState, sf.SupervisedCue]:
    cfg = sf.SafetyConfig(band=(0.5, 1.5), age=40.0, start_in_advisory=False)
    state = sf.safety_init(cfg, 0.0)
    state, _ = sf.on_hr_sample(state, 59.0, 90.0)
    state, cue = sf.supervise(state, 60.0, 0.8, er_est=0.8, hr_ok=True, control_ok=True)
    assert cue.deliver_to_subject and cue.cue is not Cue.STOP
    return state, cue


def test_a_cue_whose_row_is_stored_goes_out() -> None:
    state, cue = _states()
    r = cue_release(cue, "stored", lease_lost=False, before=state, now=state)
    assert r.send and not r.undeliver and not r.held_back and r.in_store
    # a row still on its way: the cue goes out all the same (the wait is bounded)
    r = cue_release(cue, None, lease_lost=False, before=state, now=state)
    assert r.send and not r.undeliver


def test_a_fenced_row_holds_its_cue_back_and_marks_nothing_in_the_store() -> None:
    state, cue = _states()
    for outcome, lost in (("fenced", False), (None, True), ("failed", True)):
        r = cue_release(cue, outcome, lease_lost=lost, before=state, now=state)
        assert not r.send and r.undeliver and r.held_back and not r.in_store, outcome
    # a stored row is the new owner's no matter the fence: the cue goes out
    r = cue_release(cue, "stored", lease_lost=True, before=state, now=state)
    assert r.send and not r.undeliver


def test_a_stop_meanwhile_holds_the_cue_back() -> None:
    state, cue = _states()
    stopped, _ = sf.stop(state, 60.1, "clinician:1")
    r = cue_release(cue, "stored", lease_lost=False, before=state, now=stopped)
    assert not r.send and r.undeliver and r.held_back and r.in_store


def test_a_loop_off_meanwhile_sends_the_cue_as_advisory() -> None:
    state, cue = _states()
    off, _ = sf.loop_off(state, 60.1, "clinician:1")
    r = cue_release(cue, "stored", lease_lost=False, before=state, now=off)
    assert r.send and r.undeliver and not r.held_back and r.in_store


def test_a_cancelled_session_sends_the_cue_only_once_its_row_is_stored() -> None:
    state, cue = _states()
    r = cue_release(cue, None, lease_lost=False, before=state, now=state, only_if_stored=True)
    assert not r.send and r.undeliver and r.held_back and r.in_store
    r = cue_release(cue, "stored", lease_lost=False, before=state, now=state, only_if_stored=True)
    assert r.send and not r.undeliver


def test_an_advisory_cue_needs_no_mark() -> None:
    state, cue = _states()
    advisory = replace(cue, deliver_to_subject=False)
    off, _ = sf.loop_off(state, 60.1, "clinician:1")
    r = cue_release(advisory, "fenced", lease_lost=False, before=state, now=off)
    assert not r.send and not r.undeliver


def test_a_row_holds_the_tick_and_the_cue_with_nan_as_null() -> None:
    _, cue = _states()
    row = tick_row(
        3,
        6,
        60.0,
        "exercise",
        hr=90.0,
        resp=math.nan,
        hr_rest=70.0,
        target=110.0,
        er=0.8,
        cue=cue,
        controller={"a1": 0.5},
    )
    assert row["session_id"] == 3 and row["tick"] == 6 and row["d_hr"] == 20.0
    assert row["resp_rate"] is None and row["er_target"] == cue.er_target
    assert row["delivered"] is True and row["sent"] is True and row["a1"] == 0.5
    rest = tick_row(3, 1, 10.0, "rest", hr=math.nan, resp=12.0, hr_rest=None)
    assert rest["hr"] is None and rest["d_hr"] is None and rest["cue"] is None
    assert rest["delivered"] is None and rest["sent"] is None


def test_the_rest_means_are_those_of_the_rests_last_2_minutes() -> None:
    hr = [(float(t), 60.0 if t <= 180 else 80.0) for t in range(1, 301)]
    resp = [(float(t), 12.0) for t in range(0, 301, 5)]
    hr_rest, resp_rest = rest_means(hr, resp, 310.0, 300.0)
    assert hr_rest == 80.0 and resp_rest == 12.0
    # too few valid seconds: HR_rest not measured
    few = [(290.0 + i, 70.0) for i in range(9)] + [(299.0, math.nan)]
    assert rest_means(few, [], 300.0, 300.0) == (None, None)
