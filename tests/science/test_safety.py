"""Tests of the safety supervisor (cardiopace.science.safety).

References: the rules of :mod:`cardiopace.science.safety` (each test below quotes one); the
default ceiling of 85 % HRmax = 0.85 (220 - age) from the thesis's aerobic zone (35-85 %
HRmax, chapter "Modelling and Control of Heart Rate During Rhythmic Exercises",
Introduction); the guard rails of 50-95 % HRmax from the ACSM intensity classes. Times
and values are exact (no tolerance) unless stated.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cardiopace.science.cues import Cue
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.safety import (
    CueReason,
    EventAction,
    EventKind,
    Priority,
    SafetyConfig,
    SafetyEvent,
    SafetyState,
    SupervisedCue,
    check,
    hr_is_usable,
    is_stale,
    loop_off,
    loop_on,
    on_hr_sample,
    safety_init,
    stop,
    supervise,
)

BAND = (0.36, 1.4)  # walking / cycling band, docs/thesis.md
MID = 0.5 * (BAND[0] + BAND[1])
AGE = 40.0  # HRmax 180 bpm, default ceiling 153 bpm


def _cfg(**kw: object) -> SafetyConfig:
    return SafetyConfig(band=BAND, age=AGE, **kw)  # type: ignore[arg-type]


def _feed(
    state: SafetyState, t0: float, t1: float, bpm: float | None = None
) -> tuple[SafetyState, tuple[SafetyEvent, ...]]:
    """1-Hz samples at t0, t0+1, ..., t1 (inclusive); HR alternates 100/101 unless given."""
    events: list[SafetyEvent] = []
    k = 0
    t = t0
    while t <= t1 + 1e-9:
        v = bpm if bpm is not None else 100.0 + (k % 2)
        state, ev = on_hr_sample(state, t, v)
        events.extend(ev)
        k += 1
        t = t0 + k
    return state, tuple(events)


def _kinds(events: tuple[SafetyEvent, ...], action: EventAction) -> set[str]:
    return {e.kind.value for e in events if e.action is action}


def _running(cfg: SafetyConfig | None = None, until: float = 30.0) -> SafetyState:
    """A session with good HR and three ticks at 10, 20, 30 s (ER_T ramps up to 1.0 Hz)."""
    s = safety_init(cfg or _cfg(), 0.0)
    u = 0.8
    for tick in range(10, int(until) + 1, 10):
        s, _ = _feed(s, tick - 9.0, float(tick))
        s, _ = supervise(s, float(tick), u, u)
        u = min(u + 0.1, 1.0)
    return s


# --- config and guard rails -------------------------------------------------------------


def test_default_ceiling_is_85_percent_of_hrmax() -> None:
    # expected: 0.85 * (220 - 40) = 153 bpm (thesis aerobic zone top; Fox 1971 HRmax)
    cfg = _cfg()
    assert cfg.hr_max_bpm == 180.0
    assert cfg.ceiling_bpm == pytest.approx(153.0, abs=1e-9)


@pytest.mark.parametrize("ceiling", [90.0, 120.0, 171.0])
def test_clinician_ceiling_inside_guard_rails_is_kept(ceiling: float) -> None:
    # rails at age 40: 50 % and 95 % of 180 bpm = 90 and 171 bpm, inclusive
    assert _cfg(hr_ceiling_bpm=ceiling).ceiling_bpm == ceiling


@pytest.mark.parametrize("ceiling", [89.9, 171.1, 250.0, math.nan, math.inf, "high"])
def test_clinician_ceiling_outside_guard_rails_is_rejected(ceiling: object) -> None:
    with pytest.raises(InvalidInputError, match=r"hr_ceiling_bpm .*(guard rails 50% to 95%|num)"):
        _cfg(hr_ceiling_bpm=ceiling)


def test_guard_rail_message_names_rails_in_bpm() -> None:
    with pytest.raises(InvalidInputError, match=r"90\.0 to 171\.0 bpm at age 40"):
        _cfg(hr_ceiling_bpm=200.0)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"max_step_hz": 0.0}, "max_step_hz must be > 0"),
        ({"cue_ttl_s": 10.0}, "cue_ttl_s must be > tick_s"),
        ({"no_hr_timeout_s": math.nan}, "no_hr_timeout_s"),
        ({"hr_valid_range": (230.0, 30.0)}, "hr_valid_range"),
        ({"band": (1.4, 0.36)}, "band must satisfy 0 < lo < hi"),
        ({"age": 5.0}, "age"),
    ],
)
def test_config_validation_names_the_argument(kw: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"band": BAND, "age": AGE, **kw}
    with pytest.raises(InvalidInputError, match=match):
        SafetyConfig(**args)  # type: ignore[arg-type]


def test_default_ttl_outlives_the_tick() -> None:
    # rule: every cue carries an expiry; default 15 s = one 10-s tick + 5 s transport margin
    cfg = _cfg()
    assert cfg.tick_s == 10.0
    assert cfg.tick_s < cfg.cue_ttl_s == 15.0


# --- rule 1: band and rate limit --------------------------------------------------------

_any_float = st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True))
_bands = st.tuples(st.floats(0.1, 2.0), st.floats(0.05, 2.0)).map(lambda p: (p[0], p[0] + p[1]))


@settings(max_examples=150, deadline=None)
@given(
    targets=st.lists(_any_float, min_size=1, max_size=40),
    band=_bands,
    max_step=st.floats(0.01, 0.5),
)
def test_er_target_stays_in_band_and_is_rate_limited(
    targets: list[float | None], band: tuple[float, float], max_step: float
) -> None:
    # rule: "ER_T never leaves the exercise band; its change per tick is limited"
    cfg = SafetyConfig(band=band, age=AGE, max_step_hz=max_step)
    s = safety_init(cfg, 0.0)
    prev: float | None = None
    for k, u in enumerate(targets):
        t = 10.0 * (k + 1)
        s, _ = on_hr_sample(s, t - 0.5, 100.0 + (k % 2))  # good HR: only rule 1 acts
        s, out = supervise(s, t, u, band[1])  # a known cadence (unknown: rule 3 acts)
        assert out.reason is CueReason.CONTROL
        assert out.er_target is not None
        assert band[0] <= out.er_target <= band[1]
        if prev is not None:
            assert abs(out.er_target - prev) <= max_step * (1 + 1e-12)
        assert out.beep_period_s == pytest.approx(1.0 / out.er_target)
        prev = out.er_target


@settings(max_examples=100, deadline=None)
@given(
    targets=st.lists(_any_float, min_size=1, max_size=40),
    band=_bands,
    max_step=st.floats(0.01, 0.5),
    max_fall=st.floats(0.01, 2.5),
)
def test_a_fall_has_its_own_limit_when_one_is_set(
    targets: list[float | None], band: tuple[float, float], max_step: float, max_fall: float
) -> None:
    # the service's HR protocols let ER_T fall across the band (max_fall_hz = its width)
    cfg = SafetyConfig(band=band, age=AGE, max_step_hz=max_step, max_fall_hz=max_fall)
    s = safety_init(cfg, 0.0)
    prev: float | None = None
    for k, u in enumerate(targets):
        t = 10.0 * (k + 1)
        s, _ = on_hr_sample(s, t - 0.5, 100.0 + (k % 2))
        s, out = supervise(s, t, u, band[1])
        assert out.er_target is not None and band[0] <= out.er_target <= band[1]
        if prev is not None:
            assert out.er_target - prev <= max_step * (1 + 1e-12)
            assert prev - out.er_target <= max_fall * (1 + 1e-12)
            if u is not None and math.isfinite(u):
                # the limit is the whole rule: the target, in the band, within the limits
                want = min(max(u, band[0]), band[1])
                want = min(max(want, prev - max_fall), prev + max_step)
                assert out.er_target == pytest.approx(min(max(want, band[0]), band[1]))
        prev = out.er_target


def test_a_fall_limit_is_checked() -> None:
    for bad in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(InvalidInputError, match="max_fall_hz"):
            SafetyConfig(band=(0.36, 1.4), age=AGE, max_fall_hz=bad)
    # a fall of 1 Hz at once with a limit of 1.04 Hz (the band's width), 0.1 Hz without
    for fall, want in ((1.04, 0.4), (None, 1.3)):
        s = safety_init(SafetyConfig(band=(0.36, 1.4), age=AGE, max_fall_hz=fall), 0.0)
        s, _ = on_hr_sample(s, 9.5, 100.0)
        s, first = supervise(s, 10.0, 1.4, 1.4)
        s, _ = on_hr_sample(s, 19.5, 101.0)
        s, out = supervise(s, 20.0, 0.4, 1.4)
        assert first.er_target == 1.4 and out.er_target == pytest.approx(want)


def test_a_session_that_continues_is_limited_from_its_last_cue() -> None:
    # rule 1: a session that starts from rest has a free first cue (0 -> the band's top is
    # the climb from rest); one resumed from a cue of 1.0 Hz rises 0.1 and falls 0.5 Hz
    for last, asked, want in ((None, 1.4, 1.4), (1.0, 1.4, 1.1), (1.0, 0.36, 0.5)):
        s = safety_init(_cfg(max_fall_hz=0.5), 0.0, last_er_target=last)
        s, _ = _feed(s, 1.0, 10.0)
        s, out = supervise(s, 10.0, asked, 1.0)
        assert out.er_target == pytest.approx(want), (last, asked)
    # rule 3, before a controller answers: MAINTAIN at the last cue, not at the lower edge
    s = safety_init(_cfg(), 0.0, last_er_target=1.0)
    s, _ = _feed(s, 1.0, 10.0)
    s, out = supervise(s, 10.0, None, 1.0, control_ok=False)
    assert out.cue is Cue.MAINTAIN and out.er_target == pytest.approx(1.0)
    # a last cue outside the band (a narrower band now) is taken at its nearer edge
    assert safety_init(_cfg(), 0.0, last_er_target=2.0).last_er_target == BAND[1]
    assert safety_init(_cfg(), 0.0, last_er_target=0.0).last_er_target == BAND[0]
    for bad in (math.nan, math.inf, -0.1, "fast"):
        with pytest.raises(InvalidInputError, match="last_er_target"):
            safety_init(_cfg(), 0.0, last_er_target=bad)  # type: ignore[arg-type]


@settings(max_examples=150, deadline=None)
@given(
    ticks=st.lists(
        st.tuples(_any_float, _any_float, st.booleans(), st.booleans()), min_size=1, max_size=30
    ),
    stop_at=st.one_of(st.none(), st.integers(0, 30)),
)
def test_no_input_takes_er_target_out_of_band_even_with_faults(
    ticks: list[tuple[float | None, float | None, bool, bool]], stop_at: int | None
) -> None:
    # rules 1, 3, 5 together: in band (or STOP); rises <= max_step; larger falls only as the
    # missing-HR fallback, which lands at or below the midpoint; never SPEED UP unless the
    # controller rules
    cfg = _cfg()
    s = safety_init(cfg, 0.0)
    prev: float | None = None
    for k, (u, est, hr_present, hr_ok) in enumerate(ticks):
        t = 10.0 * (k + 1)
        if hr_present:
            s, _ = on_hr_sample(s, t - 0.5, 100.0 + (k % 2))
        if k == stop_at:
            s, _ = stop(s, t - 0.2, "subject")
        s, out = supervise(s, t, u, est, hr_ok)
        if s.stopped:
            assert out.cue is Cue.STOP
            assert out.er_target is None
            assert out.beep_period_s is None
            continue
        assert out.er_target is not None
        assert BAND[0] <= out.er_target <= BAND[1]
        if out.cue is Cue.SPEED_UP:
            assert out.reason is CueReason.CONTROL
        if not (hr_present and hr_ok):
            assert out.reason is CueReason.HR_MISSING
            assert out.cue is Cue.MAINTAIN
        if out.reason is CueReason.HR_MISSING:
            assert out.er_target <= MID
        if prev is not None:
            assert out.er_target - prev <= cfg.max_step_hz * (1 + 1e-12)
            if prev - out.er_target > cfg.max_step_hz * (1 + 1e-12):
                assert out.reason is CueReason.HR_MISSING
        prev = out.er_target


def test_non_finite_er_target_holds_last_and_raises_technical_alarm() -> None:
    s = _running()
    last = s.last_er_target
    s, _ = _feed(s, 31.0, 40.0)
    s, out = supervise(s, 40.0, math.nan, 1.0)
    assert out.er_target == last
    assert "er_target_invalid" in _kinds(out.events, EventAction.RAISED)
    alarm = s.alarm(EventKind.ER_TARGET_INVALID)
    assert alarm is not None
    assert alarm.priority is Priority.MEDIUM
    s, _ = _feed(s, 41.0, 50.0)
    s, out = supervise(s, 50.0, 1.0, 1.0)
    assert "er_target_invalid" in _kinds(out.events, EventAction.CLEARED)


# --- rule 2: HR ceiling -----------------------------------------------------------------


def test_ceiling_breach_for_9_s_raises_nothing_and_10_s_cues_slow_down() -> None:
    # rule: "HR above the session's ceiling ... for 10 s → cue SLOW DOWN and a high-priority
    # alarm"; ceiling 153 bpm at age 40
    s = _running()
    prev = s.last_er_target
    assert prev is not None
    s, ev = _feed(s, 31.0, 40.0, bpm=160.0)  # above from 31 to 40: 9 s
    assert not s.has_alarm(EventKind.HR_CEILING)
    assert ev == ()
    s, ev = on_hr_sample(s, 41.0, 160.0)  # 10 s above
    assert [(e.kind, e.action, e.priority) for e in ev] == [
        (EventKind.HR_CEILING, EventAction.RAISED, Priority.HIGH)
    ]
    assert ev[0].t == 41.0
    s, out = supervise(s, 41.0, 1.4, 0.5)  # the controller (and HAS) would speed up
    assert out.cue is Cue.SLOW_DOWN
    assert out.reason is CueReason.HR_CEILING
    assert out.er_target == pytest.approx(prev - 0.1, abs=1e-12)
    assert any(a.kind is EventKind.HR_CEILING and a.priority is Priority.HIGH for a in out.alarms)
    # the next tick steps down again, one max_step per tick
    s, _ = _feed(s, 42.0, 51.0, bpm=158.0)
    s, out2 = supervise(s, 51.0, 1.4, 0.5)
    assert out2.cue is Cue.SLOW_DOWN
    assert out2.er_target == pytest.approx(prev - 0.2, abs=1e-12)
    # back at the ceiling: cleared after 10 s at or below it (the same hold as on the way up)
    s, ev = on_hr_sample(s, 52.0, 153.0)
    assert ev == () and s.has_alarm(EventKind.HR_CEILING)
    s, ev = _feed(s, 53.0, 61.0, bpm=150.0)  # 9 s at or below
    assert ev == () and s.has_alarm(EventKind.HR_CEILING)
    s, ev = on_hr_sample(s, 62.0, 150.0)  # 10 s
    assert _kinds(ev, EventAction.CLEARED) == {"hr_ceiling"}
    assert ev[0].t == 62.0
    assert not s.has_alarm(EventKind.HR_CEILING)
    s, _ = _feed(s, 63.0, 71.0)
    s, out3 = supervise(s, 71.0, 1.0, 1.0)
    assert out3.reason is CueReason.CONTROL


def test_hr_hovering_at_the_ceiling_keeps_the_alarm_until_it_stays_below() -> None:
    # one sample at the ceiling does not hand the cues back to the controller: a sample
    # above it restarts the 10-s count, and the cue stays SLOW DOWN meanwhile
    s = _running()
    s, _ = _feed(s, 31.0, 41.0, bpm=160.0)
    assert s.has_alarm(EventKind.HR_CEILING)
    t = 42.0
    for _ in range(3):  # 5 s at the ceiling, one sample above, over and over
        s, ev = _feed(s, t, t + 4.0, bpm=153.0)
        assert ev == ()
        s, ev = on_hr_sample(s, t + 5.0, 154.0)
        assert ev == ()
        t += 6.0
    assert s.has_alarm(EventKind.HR_CEILING)
    s, out = supervise(s, t, 1.4, 0.5)
    assert out.cue is Cue.SLOW_DOWN and out.reason is CueReason.HR_CEILING
    s, ev = _feed(s, t + 1.0, t + 10.0, bpm=153.0)  # 10 s at the ceiling (from t + 1)
    assert ev == () and s.has_alarm(EventKind.HR_CEILING)
    s, ev = on_hr_sample(s, t + 11.0, 153.0)
    assert _kinds(ev, EventAction.CLEARED) == {"hr_ceiling"}


def test_a_dip_below_the_ceiling_restarts_the_10_s_count() -> None:
    s = _running()
    s, _ = _feed(s, 31.0, 38.0, bpm=160.0)
    s, _ = on_hr_sample(s, 39.0, 150.0)
    s, _ = _feed(s, 40.0, 49.0, bpm=160.0)  # 9 s above since the dip
    assert not s.has_alarm(EventKind.HR_CEILING)
    s, _ = on_hr_sample(s, 50.0, 160.0)
    assert s.has_alarm(EventKind.HR_CEILING)


def test_ceiling_slow_down_saturates_at_band_edge() -> None:
    s = _running()
    s, _ = _feed(s, 31.0, 41.0, bpm=170.0)
    t = 41.0
    for _ in range(20):
        s, out = supervise(s, t, 1.4, 0.5)
        assert out.er_target is not None
        assert BAND[0] <= out.er_target
        s, _ = _feed(s, t + 1, t + 10, bpm=170.0 + (t % 20) / 10)
        t += 10
    assert out.er_target == BAND[0]
    assert out.cue is Cue.SLOW_DOWN


# --- rule 3: missing, implausible and flat-lined HR ------------------------------------


def test_no_hr_for_5_s_raises_alarm_within_1_s_and_never_speeds_up() -> None:
    # rule: "no HR for 5 s ... a technical alarm is raised within 1 s"; check runs at 1 Hz
    s = _running()
    last = 30.0  # last sample of _running
    raised_at = None
    t = last + 0.25
    while t <= last + 7.0:
        s, ev = check(s, t)
        if "no_hr" in _kinds(ev, EventAction.RAISED):
            raised_at = t
            break
        t += 1.0
    assert raised_at is not None
    assert last + 5.0 <= raised_at <= last + 5.0 + 1.0
    alarm = s.alarm(EventKind.NO_HR)
    assert alarm is not None
    assert alarm.priority is Priority.MEDIUM
    assert not hr_is_usable(s, raised_at)
    # at the tick: the controller wants 1.4 Hz and HAS (er_est 0.4) would say SPEED UP
    s, out = supervise(s, 40.0, 1.4, 0.4)
    assert out.cue is Cue.MAINTAIN
    assert out.reason is CueReason.HR_MISSING
    assert out.er_target is not None
    assert out.er_target <= MID
    # HR back: cleared by the first plausible sample, control resumes
    s, ev = on_hr_sample(s, 41.0, 100.0)
    assert _kinds(ev, EventAction.CLEARED) == {"no_hr"}
    assert hr_is_usable(s, 41.5)


def test_no_hr_from_the_start_is_an_alarm_after_5_s() -> None:
    s = safety_init(_cfg(), 100.0)
    s, ev = check(s, 104.9)
    assert ev == ()
    s, ev = check(s, 105.0)
    assert _kinds(ev, EventAction.RAISED) == {"no_hr"}
    s, out = supervise(s, 110.0, 1.2, 0.5)
    assert out.cue is Cue.MAINTAIN
    assert out.er_target == BAND[0]  # hold_on_missing without a previous ER_T


def test_supervise_raises_no_hr_itself_if_check_was_not_called() -> None:
    s = _running()
    s, out = supervise(s, 40.0, 1.2, 0.5)  # last HR at 30 s
    assert "no_hr" in _kinds(out.events, EventAction.RAISED)
    assert out.cue is Cue.MAINTAIN


def test_runtime_hr_not_ok_is_treated_as_missing() -> None:
    s = _running()
    s, _ = _feed(s, 31.0, 40.0)
    s, out = supervise(s, 40.0, 1.4, 0.4, hr_ok=False)
    assert out.cue is Cue.MAINTAIN
    assert out.er_target is not None
    assert out.er_target <= MID
    assert "hr_unavailable" in _kinds(out.events, EventAction.RAISED)
    s, _ = _feed(s, 41.0, 50.0)
    s, out = supervise(s, 50.0, 1.0, 1.0, hr_ok=True)
    assert "hr_unavailable" in _kinds(out.events, EventAction.CLEARED)
    assert out.reason is CueReason.CONTROL


def test_flatline_for_30_s_is_missing() -> None:
    # rule: "a flat-lined HR (unchanged for 30 s)": here identical values
    s = _running()
    s, ev = _feed(s, 31.0, 60.0, bpm=120.0)  # 29 s identical
    assert not s.has_alarm(EventKind.FLATLINE)
    s, ev = on_hr_sample(s, 61.0, 120.0)  # 30 s identical
    assert _kinds(ev, EventAction.RAISED) == {"flatline"}
    assert not hr_is_usable(s, 61.0)
    s, out = supervise(s, 61.0, 1.4, 0.4)
    assert out.cue is Cue.MAINTAIN
    assert out.reason is CueReason.HR_MISSING
    assert out.er_target is not None
    assert out.er_target <= MID
    s, ev = on_hr_sample(s, 62.0, 121.0)
    assert _kinds(ev, EventAction.CLEARED) == {"flatline"}


@pytest.mark.parametrize(("wiggle", "flat"), [(0.4, True), (0.6, False)])
def test_flatline_means_spread_below_half_a_bpm(wiggle: float, flat: bool) -> None:
    s = safety_init(_cfg(), 0.0)
    for k in range(32):
        s, _ = on_hr_sample(s, float(k), 110.0 + wiggle * (k % 2))
    assert s.has_alarm(EventKind.FLATLINE) is flat


@pytest.mark.parametrize("bpm", [29.0, 231.0, math.nan, math.inf, -70.0, None])
def test_implausible_hr_is_missing_with_alarm(bpm: float | None) -> None:
    # rule: "HR outside 30–230 bpm → the sample is treated as missing"
    s = _running()
    s, _ = _feed(s, 31.0, 39.0)
    s, ev = on_hr_sample(s, 40.0, bpm)
    assert _kinds(ev, EventAction.RAISED) == {"hr_implausible"}
    alarm = s.alarm(EventKind.HR_IMPLAUSIBLE)
    assert alarm is not None
    assert alarm.priority is Priority.MEDIUM
    assert s.last_hr_t == 39.0  # not taken as an HR
    s, out = supervise(s, 40.0, 1.4, 0.4)
    assert out.cue is Cue.MAINTAIN
    assert out.er_target is not None
    assert out.er_target <= MID
    s, ev = on_hr_sample(s, 41.0, 100.0)
    assert _kinds(ev, EventAction.CLEARED) == {"hr_implausible"}


@pytest.mark.parametrize("bpm", [30.0, 230.0])
def test_range_edges_are_plausible(bpm: float) -> None:
    s = safety_init(_cfg(), 0.0)
    s, ev = on_hr_sample(s, 1.0, bpm)
    assert ev == ()
    assert not s.has_alarm(EventKind.HR_IMPLAUSIBLE)
    assert s.last_hr_bpm == bpm


def test_implausible_hr_does_not_feed_the_watchdog() -> None:
    s = safety_init(_cfg(), 0.0)
    s, _ = on_hr_sample(s, 1.0, 100.0)
    for k in range(2, 7):
        s, _ = on_hr_sample(s, float(k), 250.0)
    s, ev = check(s, 6.0)
    assert _kinds(ev, EventAction.RAISED) == {"no_hr"}


def test_samples_must_come_in_time_order() -> None:
    s = safety_init(_cfg(), 0.0)
    s, _ = on_hr_sample(s, 5.0, 100.0)
    with pytest.raises(InvalidInputError, match="back in time"):
        on_hr_sample(s, 4.0, 100.0)
    with pytest.raises(InvalidInputError, match="t must be finite"):
        check(s, math.nan)


def test_runtime_hr_not_ok_says_why() -> None:
    s = _running()
    s, _ = _feed(s, 31.0, 40.0)
    _, out = supervise(s, 40.0, 1.4, 0.4, hr_ok=False, hr_why="too sparse for the mean")
    raised = [e for e in out.events if e.action is EventAction.RAISED]
    assert [e.message for e in raised] == ["HR too sparse for the mean: treated as missing"]


# --- rule 3, cadence: no ER estimate, no faster metronome -------------------------------


@settings(max_examples=150, deadline=None)
@given(
    targets=st.lists(st.one_of(st.none(), st.floats(-5.0, 5.0)), min_size=1, max_size=20),
    est=st.sampled_from([None, math.nan, -1.0]),
)
def test_unknown_cadence_never_raises_er_target(
    targets: list[float | None], est: float | None
) -> None:
    # the accelerometer stopped: whatever the controller asks, ER_T holds or falls, the
    # cue is MAINTAIN, and the first ER_T is the band's lower edge
    s = _running()
    prev = s.last_er_target
    assert prev == pytest.approx(1.0)
    for k, u in enumerate(targets):
        t = 40.0 + 10.0 * k
        s, _ = _feed(s, t - 9.0, t)
        s, out = supervise(s, t, u, est)
        assert out.cue is Cue.MAINTAIN
        assert out.reason is CueReason.ER_MISSING
        assert out.er_target is not None and BAND[0] <= out.er_target <= prev
        assert out.beep_period_s == pytest.approx(1.0 / out.er_target)  # the metronome too
        prev = out.er_target
    s = safety_init(_cfg(), 0.0)
    s, _ = _feed(s, 1.0, 10.0)
    _, out = supervise(s, 10.0, 1.4, None)
    assert out.er_target == BAND[0] and out.cue is Cue.MAINTAIN


def test_unknown_cadence_lets_er_target_fall_rate_limited_and_control_resume() -> None:
    s = _running()  # ER_T 1.0 Hz
    s, _ = _feed(s, 31.0, 40.0)
    s, out = supervise(s, 40.0, 0.5, None)  # the controller asks for less: granted, one step
    assert out.er_target == pytest.approx(0.9) and out.reason is CueReason.ER_MISSING
    s, _ = _feed(s, 41.0, 50.0)
    s, out = supervise(s, 50.0, 1.4, 0.9)  # cadence back: the controller again, one step
    assert out.er_target == pytest.approx(1.0) and out.reason is CueReason.CONTROL


def test_unknown_cadence_falls_no_faster_than_a_step_under_maintain() -> None:
    # the service lets a cue fall 0.5 Hz a tick; with the cadence unknown the word is
    # MAINTAIN, and under it the metronome falls by a rise's step (0.1 Hz) at most
    cfg = _cfg(max_fall_hz=0.5)
    for est, want, cue in ((None, 0.9, Cue.MAINTAIN), (1.0, 0.5, Cue.SLOW_DOWN)):
        s = _running(cfg)  # ER_T 1.0 Hz
        s, _ = _feed(s, 31.0, 40.0)
        s, out = supervise(s, 40.0, 0.36, est)
        assert out.er_target == pytest.approx(want) and out.cue is cue, est


def test_unknown_cadence_yields_to_the_hr_rules() -> None:
    s = _running()
    s, _ = _feed(s, 31.0, 40.0)
    _, out = supervise(s, 40.0, 1.4, None, hr_ok=False)
    assert out.reason is CueReason.HR_MISSING and out.er_target is not None
    assert out.er_target <= MID


# --- no controller in charge -------------------------------------------------------------


def test_no_controller_holds_the_lower_edge_and_maintains() -> None:
    # the first controller design failed: MAINTAIN at the band's lower edge, whatever
    # the cadence, and no er_target_invalid (there is no controller output to judge)
    s = safety_init(_cfg(start_in_advisory=False), 0.0)
    for k, est in enumerate([0.0, 0.2, 1.2, None]):
        t = 10.0 * (k + 1)
        s, _ = _feed(s, t - 9.0, t)
        s, out = supervise(s, t, None, est, control_ok=False)
        assert out.cue is Cue.MAINTAIN and out.reason is CueReason.NO_CONTROLLER
        assert out.er_target == BAND[0]
        assert out.events == ()
    # a controller in charge: it moves ER_T from the lower edge, one step per tick
    s, _ = _feed(s, 41.0, 50.0)
    _, out = supervise(s, 50.0, 1.4, 0.36)
    assert out.er_target == pytest.approx(BAND[0] + 0.1) and out.reason is CueReason.CONTROL


def test_no_controller_never_raises_er_target_nor_blocks_the_ceiling() -> None:
    s = _running()  # ER_T 1.0 Hz
    s, _ = _feed(s, 31.0, 40.0)
    s, out = supervise(s, 40.0, 1.4, 0.5, control_ok=False)
    assert out.er_target == pytest.approx(1.0) and out.cue is Cue.MAINTAIN
    s, _ = _feed(s, 41.0, 60.0, bpm=170.0)  # above the 153-bpm ceiling for 10 s and more
    _, out = supervise(s, 60.0, None, 0.5, control_ok=False)
    assert out.cue is Cue.SLOW_DOWN and out.er_target == pytest.approx(0.9)


# --- rule 4: expiry ---------------------------------------------------------------------


def test_every_cue_carries_an_expiry_and_goes_stale() -> None:
    s = _running()
    s, _ = _feed(s, 31.0, 40.0)
    s, out = supervise(s, 40.0, 1.0, 1.0)
    assert out.issued_at == 40.0
    assert out.expires_at == 55.0
    assert not is_stale(out, 40.0)
    assert not is_stale(out, 54.999)
    assert is_stale(out, 55.0)
    assert is_stale(out, 70.0)
    assert is_stale(out, math.nan)
    s, stopped = stop(s, 42.0, "clinician:1")
    assert stopped.expires_at == 57.0


def test_ttl_is_configurable() -> None:
    s = safety_init(_cfg(cue_ttl_s=12.0), 0.0)
    s, _ = on_hr_sample(s, 9.0, 100.0)
    _, out = supervise(s, 10.0, 1.0, 1.0)
    assert out.expires_at == 22.0


# --- rule 5: stop -----------------------------------------------------------------------


def test_stop_ends_cues_in_the_same_call_and_records_who_and_when() -> None:
    # rule: '"stop" from the clinician or the subject ends cues within 1 s and is logged
    # with who and when'
    s = _running()
    s, out = stop(s, 33.4, "clinician:7")
    assert isinstance(out, SupervisedCue)
    assert out.cue is Cue.STOP
    assert out.issued_at == 33.4  # the same call: latency 0 s
    assert out.er_target is None
    assert out.beep_period_s is None
    assert out.deliver_to_subject  # STOP always reaches the subject
    (event,) = out.events
    assert (event.kind, event.action, event.who, event.t) == (
        EventKind.STOPPED,
        EventAction.LOGGED,
        "clinician:7",
        33.4,
    )
    assert (s.stopped_at, s.stopped_by) == (33.4, "clinician:7")
    # later cues stay STOP whatever the controller says
    s, _ = _feed(s, 34.0, 40.0)
    for t in (40.0, 50.0, 60.0):
        s, later = supervise(s, t, 1.4, 0.4)
        assert later.cue is Cue.STOP
        assert later.er_target is None
    # a second stop keeps the first who and when
    s, again = stop(s, 61.0, "subject")
    assert again.cue is Cue.STOP
    assert again.events == ()
    assert (s.stopped_at, s.stopped_by) == (33.4, "clinician:7")


@pytest.mark.parametrize("who", ["", "   ", None])
def test_stop_needs_a_who(who: object) -> None:
    with pytest.raises(InvalidInputError, match="who"):
        stop(_running(), 31.0, who)  # type: ignore[arg-type]


# --- rule 6: advisory mode --------------------------------------------------------------


def test_session_starts_advisory_until_loop_on() -> None:
    # rule: "a new session starts in advisory mode (cues shown to the clinician only) until
    # the clinician switches the loop on"
    s = safety_init(_cfg(), 0.0)
    s, _ = _feed(s, 1.0, 10.0)
    s, out = supervise(s, 10.0, 1.0, 1.0)
    assert not out.deliver_to_subject
    s, ev = loop_on(s, 12.0, "clinician:7")
    assert [(e.kind, e.who, e.t) for e in ev] == [(EventKind.LOOP_ON, "clinician:7", 12.0)]
    s, _ = _feed(s, 11.0, 20.0)
    s, out = supervise(s, 20.0, 1.0, 1.0)
    assert out.deliver_to_subject
    s, ev = loop_on(s, 21.0, "clinician:7")
    assert ev == ()  # already on
    s, ev = loop_off(s, 22.0, "clinician:7")
    assert [e.kind for e in ev] == [EventKind.LOOP_OFF]
    s, _ = _feed(s, 21.0, 30.0)
    s, out = supervise(s, 30.0, 1.0, 1.0)
    assert not out.deliver_to_subject


def test_protocol_may_start_with_the_loop_on() -> None:
    s = safety_init(_cfg(start_in_advisory=False), 0.0)
    s, _ = on_hr_sample(s, 9.0, 100.0)
    _, out = supervise(s, 10.0, 1.0, 1.0)
    assert out.deliver_to_subject
