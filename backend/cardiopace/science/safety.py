"""The safety supervisor: pure rules between the controller and the exerciser.

The runtime holds a :class:`SafetyState` and feeds it three streams, all stamped with
the same clock (the runtime's receive time, seconds):

- every HR sample (1 Hz or per beat) through :func:`on_hr_sample`;
- a watchdog call :func:`check` at least every ``alarm_latency_s`` (1 s);
- the controller's ER_T at each control tick (10 s) through :func:`supervise`, which
  returns the :class:`SupervisedCue` that may go to the subject;

and the clinician's or the subject's actions through :func:`stop`, :func:`loop_on` and
:func:`loop_off`. Every function is ``f(state, t, ...) -> (state, outputs)``: no clock,
no I/O; alarms are raised and cleared as :class:`SafetyEvent` values for the runtime to
store and publish.

The rules (each with its test in ``docs/safety.md``):

1. **Band and rate limit.** ER_T never leaves the exercise band; it rises by at most
   ``max_step_hz`` per tick, and falls by at most ``max_fall_hz`` (by default
   ``max_step_hz``) unless a rule below asks for a slower cadence at once. The first cue of
   a session that starts from rest is free (the subject starts from no cadence at all); a
   session that continues (resumed, or taken over) is limited from its last cue
   (``safety_init(..., last_er_target=...)``). Below, "the last ER_T" is that cue before
   the first tick of a session that continues, and the band's lower edge before the first
   tick of one that starts from rest. A non-finite or missing ER_T from the controller
   holds the last ER_T and raises the technical alarm ``er_target_invalid``. Default 0.1 Hz
   per 10-s tick: 6 steps, pedal revolutions or strokes per minute, which on the thesis's
   mean model (static gain 53.5 bpm/Hz) moves the steady-state HR by about 5 bpm per tick,
   so climbing the walking / cycling band (1.04 Hz) takes at least 11 ticks (110 s) and the
   rowing band (0.40 Hz) 4 ticks; a metronome change of 6 /min is one a person follows
   within a few beats. In HR protocols the service sets ``max_fall_hz`` to 0.5 Hz: a slower
   cadence is the safe direction, and on the benchmark's cohort a fall limited like a rise held
   the cadence up while HR overshot its target (docs/measured.md, "The service's rate limit, made
   one-sided"); but not to the band's width, so that one tick never cues the subject from
   the top nearly to a halt.
2. **HR ceiling.** HR strictly above the ceiling on every plausible sample for
   ``ceiling_hold_s`` (10 s) raises the high-priority alarm ``hr_ceiling``; while it is
   active every cue is SLOW DOWN and ER_T falls by at least ``max_step_hz`` per tick
   (more if the controller asks for it and ``max_fall_hz`` allows; to the band's lower
   edge at most). The alarm clears once every plausible sample for
   ``ceiling_clear_s`` (10 s, one control tick) was at or below the ceiling: the same hold
   as on the way up, so that HR hovering at the ceiling does not hand the cues back to
   the controller after one sample, only to raise the alarm again 10 s later (alarm
   chatter, a source of alarm fatigue).
   Default ceiling 85 % of HRmax (``220 - age``): the top of the thesis's
   aerobic zone, 35-85 % HRmax (chapter "Modelling and Control of Heart Rate During
   Rhythmic Exercises", Introduction), and inside the "vigorous" class of the ACSM
   intensity table (77-95 % HRmax; ACSM's Guidelines for Exercise Testing and
   Prescription; Garber et al., Med Sci Sports Exerc 43 (2011) 1334-1359). A clinician
   may set another ceiling within guard rails of 50-95 % HRmax: above 95 % is the ACSM
   "near-maximal" class, which no unsupervised loop should chase; below 50 % HRmax the
   ceiling sits near resting HR and would stop every session.
3. **Missing HR.** HR is *missing* when no plausible sample arrived for
   ``no_hr_timeout_s`` (5 s, alarm ``no_hr``), the last sample was outside
   ``hr_valid_range`` (30-230 bpm, or not a number; alarm ``hr_implausible``), HR is
   flat-lined (alarm ``flatline``: every plausible sample of the last ``flatline_s`` = 30 s
   lies within a spread below ``flatline_spread_bpm`` = 0.5 bpm, which for devices that
   report whole bpm means identical values), or the runtime says so (``hr_ok=False``,
   alarm ``hr_unavailable``). Each is a medium-priority technical alarm, raised by the
   call that sees the condition (so within ``alarm_latency_s`` when :func:`check` runs
   at 1 Hz) and cleared when it ends. While HR is missing no SPEED UP is ever cued: the
   cue is MAINTAIN and ER_T is :func:`~cardiopace.science.controllers.hold_on_missing`
   of the last ER_T (never faster than before, at most the band's midpoint), reached at
   once (a slower cadence is the safe direction).
   With HR usable but the cadence unknown (``er_est`` None, NaN or negative: the
   accelerometer stopped), the cue is MAINTAIN and ER_T never rises: the controller's ER_T
   is taken only where it is at or below the last one, since a cadence the subject may
   not be following is no basis for a faster metronome. It falls by at most
   ``max_step_hz`` per tick, not ``max_fall_hz``: under the word MAINTAIN the beat may
   only drift. The runtime raises ``er_missing`` for it.
   With no controller in charge (``control_ok=False``: its first design failed or has not
   answered yet), the cue is MAINTAIN at the last ER_T; the runtime raises the alarm,
   with the reason.
4. **Expiry.** Every cue carries ``issued_at`` and ``expires_at = issued_at +
   cue_ttl_s``; :func:`is_stale` tells the subject screen to drop it. Default 15 s: one
   10-s tick plus 5 s for transport and a late tick, so a fresh cue never expires before
   its successor, and a screen that lost its link drops the cue 5 s after the next one
   was due instead of pacing the subject for another whole tick. ``cue_ttl_s`` must
   exceed ``tick_s``.
5. **Stop.** :func:`stop` (clinician or subject) returns a STOP cue in the same call
   (no ER_T, beep off), logs who and when, and every later cue is STOP.
6. **Advisory mode.** A session starts with ``deliver_to_subject=False`` (cues shown to
   the clinician only) until :func:`loop_on`, unless the protocol says otherwise
   (``SafetyConfig(start_in_advisory=False)``). A STOP cue is always delivered.

The supervisor's data (:class:`SafetyConfig`, :class:`SafetyState`, the alarms, events
and cues) are defined in :mod:`cardiopace.science.safety_types` and importable from here.

Not here: the "last good controller" rule for failed redesigns lives in
:mod:`cardiopace.science.controllers`, which keeps the old law and transfers bumplessly.

Examples
--------
>>> cfg = SafetyConfig(band=(0.36, 1.4), age=40)
>>> cfg.ceiling_bpm
153.0
>>> s = safety_init(cfg, t=0.0)
>>> s, _ = on_hr_sample(s, 9.5, 100.0)
>>> s, cue = supervise(s, 10.0, er_target=2.0, er_est=1.4)
>>> cue.cue.value, cue.er_target, cue.expires_at, cue.deliver_to_subject
('maintain', 1.4, 25.0, False)
"""

from __future__ import annotations

import math
from dataclasses import replace

from cardiopace.science.controllers import clamp_to_band, hold_on_missing
from cardiopace.science.cues import Cue, beep_period_s, has_cue
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.safety_types import (
    CEILING_FRACTION,
    CEILING_GUARD_RAILS,
    HR_VALID_RANGE,
    MISSING_KINDS,
    PRIORITY,
    Alarm,
    CueReason,
    EventAction,
    EventKind,
    Priority,
    SafetyConfig,
    SafetyEvent,
    SafetyState,
    SupervisedCue,
)

__all__ = [
    "CEILING_FRACTION",
    "CEILING_GUARD_RAILS",
    "HR_VALID_RANGE",
    "Alarm",
    "CueReason",
    "EventAction",
    "EventKind",
    "Priority",
    "SafetyConfig",
    "SafetyEvent",
    "SafetyState",
    "SupervisedCue",
    "check",
    "hr_is_usable",
    "is_stale",
    "loop_off",
    "loop_on",
    "on_hr_sample",
    "safety_init",
    "stop",
    "supervise",
]


def _time(t: object, name: str = "t") -> float:
    try:
        v = float(t)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number of seconds, got {t!r}") from exc
    if not math.isfinite(v):
        raise InvalidInputError(f"{name} must be finite, got {v}")
    return v


def _not_before(t: float, last: float | None, what: str) -> None:
    if last is not None and t < last:
        raise InvalidInputError(
            f"t must not go back in time for {what}: got {t:g} s after {last:g} s"
        )


def _float_or_nan(x: object) -> float:
    """Device and controller values as float; anything unusable becomes NaN."""
    if x is None:
        return math.nan
    try:
        return float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        return math.nan


def _who(who: object) -> str:
    if not isinstance(who, str) or not who.strip():
        raise InvalidInputError(f"who must be a non-empty string, got {who!r}")
    return who.strip()


def _raise_alarm(
    state: SafetyState, kind: EventKind, t: float, message: str, events: list[SafetyEvent]
) -> SafetyState:
    if state.has_alarm(kind):
        return state
    alarm = Alarm(kind, PRIORITY[kind], t, message)
    events.append(SafetyEvent(kind, alarm.priority, t, message, EventAction.RAISED))
    return replace(state, alarms=(*state.alarms, alarm))


def _clear_alarm(
    state: SafetyState, kind: EventKind, t: float, message: str, events: list[SafetyEvent]
) -> SafetyState:
    current = state.alarm(kind)
    if current is None:
        return state
    events.append(SafetyEvent(kind, current.priority, t, message, EventAction.CLEARED))
    return replace(state, alarms=tuple(a for a in state.alarms if a.kind is not kind))


def _trim_history(
    history: tuple[tuple[float, float], ...], t: float, window: float
) -> tuple[tuple[float, float], ...]:
    # keep the window plus the newest sample before it, which proves the window is covered
    cut = t - window
    i = 0
    while i < len(history) and history[i][0] < cut:
        i += 1
    return history[max(i - 1, 0) :]


def _flat_duration(history: tuple[tuple[float, float], ...], spread: float) -> float:
    """Span (s) of the longest recent run of samples whose spread is below ``spread``."""
    if not history:
        return 0.0
    t_new, v = history[-1]
    lo = hi = v
    t_start = t_new
    for ti, vi in reversed(history[:-1]):
        lo, hi = min(lo, vi), max(hi, vi)
        if hi - lo >= spread:
            break
        t_start = ti
    return t_new - t_start


def safety_init(
    config: SafetyConfig, t: float, *, last_er_target: float | None = None
) -> SafetyState:
    """A fresh supervisor for a session that starts at ``t``.

    Parameters
    ----------
    config : SafetyConfig
    t : float, s
        Session start: the no-HR watchdog counts from here until the first sample.
    last_er_target : float or None, Hz
        The ER_T last cued before ``t``, for a session that continues (resumed, or taken
        over by another process): the first cue is then rate limited against it (rule
        1), and a hold before a controller answers is at it (rule 3), as if the
        supervisor had never stopped. None (a session that starts from rest): the first
        cue is free. A value outside the band is taken at the band's nearer edge.

    Returns
    -------
    SafetyState
        In advisory mode unless ``config.start_in_advisory`` is False.
    """
    if not isinstance(config, SafetyConfig):
        raise InvalidInputError(f"config must be a SafetyConfig, got {type(config).__name__}")
    last: float | None = None
    if last_er_target is not None:
        v = _float_or_nan(last_er_target)
        if not math.isfinite(v) or v < 0:
            raise InvalidInputError(
                f"last_er_target must be a cadence >= 0 Hz or None, got {last_er_target!r}"
            )
        last = min(max(v, config.band[0]), config.band[1])
    return SafetyState(
        config=config,
        started_at=_time(t),
        loop_on=not config.start_in_advisory,
        last_er_target=last,
    )


def on_hr_sample(
    state: SafetyState, t: float, bpm: float | None
) -> tuple[SafetyState, tuple[SafetyEvent, ...]]:
    """Take one HR sample (1 Hz or per beat).

    A value outside ``hr_valid_range`` (or NaN, inf, None, not a number) is treated as
    missing: it raises ``hr_implausible`` and does not feed the watchdog, the flatline
    rule or the ceiling rule. A plausible value clears ``hr_implausible`` and ``no_hr``,
    then updates the flatline rule (raise or clear ``flatline``) and the ceiling rule
    (raise ``hr_ceiling`` after ``ceiling_hold_s`` above the ceiling; clear after
    ``ceiling_clear_s`` at or below it). A flat-lined value still counts for the ceiling:
    a reading above it is never ignored.

    Parameters
    ----------
    state : SafetyState
    t : float, s
        Sample time, not before the previous sample's.
    bpm : float or None, bpm

    Returns
    -------
    state : SafetyState
    events : tuple of SafetyEvent
    """
    t = _time(t)
    _not_before(t, state.last_sample_t, "HR samples")
    cfg = state.config
    events: list[SafetyEvent] = []
    v = _float_or_nan(bpm)
    lo, hi = cfg.hr_valid_range
    state = replace(state, last_sample_t=t)
    if not (math.isfinite(v) and lo <= v <= hi):
        msg = f"HR sample {v:g} bpm is outside {lo:g}-{hi:g} bpm: treated as missing"
        state = _raise_alarm(state, EventKind.HR_IMPLAUSIBLE, t, msg, events)
        return state, tuple(events)

    state = _clear_alarm(state, EventKind.HR_IMPLAUSIBLE, t, f"HR plausible ({v:g} bpm)", events)
    state = _clear_alarm(state, EventKind.NO_HR, t, f"HR received ({v:g} bpm)", events)

    history = _trim_history((*state.hr_history, (t, v)), t, cfg.flatline_s)
    state = replace(state, last_hr_t=t, last_hr_bpm=v, hr_history=history)
    flat_for = _flat_duration(history, cfg.flatline_spread_bpm)
    if flat_for >= cfg.flatline_s:
        msg = (
            f"HR flat-lined: within {cfg.flatline_spread_bpm:g} bpm for {flat_for:.0f} s "
            f"(limit {cfg.flatline_s:g} s): treated as missing"
        )
        state = _raise_alarm(state, EventKind.FLATLINE, t, msg, events)
    else:
        state = _clear_alarm(state, EventKind.FLATLINE, t, "HR varies again", events)

    ceiling = cfg.ceiling_bpm
    if v > ceiling:
        since = state.above_ceiling_since if state.above_ceiling_since is not None else t
        state = replace(state, above_ceiling_since=since, below_ceiling_since=None)
        if t - since >= cfg.ceiling_hold_s:
            msg = (
                f"HR {v:g} bpm above the ceiling {ceiling:.1f} bpm for {t - since:.0f} s: slow down"
            )
            state = _raise_alarm(state, EventKind.HR_CEILING, t, msg, events)
    else:
        below = state.below_ceiling_since if state.below_ceiling_since is not None else t
        state = replace(state, above_ceiling_since=None, below_ceiling_since=below)
        if t - below >= cfg.ceiling_clear_s:
            msg = f"HR {v:g} bpm at or below the ceiling {ceiling:.1f} bpm for {t - below:.0f} s"
            state = _clear_alarm(state, EventKind.HR_CEILING, t, msg, events)
    return state, tuple(events)


def check(state: SafetyState, t: float) -> tuple[SafetyState, tuple[SafetyEvent, ...]]:
    """The watchdog: raise ``no_hr`` when no plausible HR came for ``no_hr_timeout_s``.

    Call it at least every ``alarm_latency_s`` (1 s): the alarm is then raised at most
    that long after the timeout. It clears on the next plausible sample
    (:func:`on_hr_sample`).

    Parameters
    ----------
    state : SafetyState
    t : float, s

    Returns
    -------
    state : SafetyState
    events : tuple of SafetyEvent
    """
    t = _time(t)
    cfg = state.config
    events: list[SafetyEvent] = []
    ref = state.last_hr_t if state.last_hr_t is not None else state.started_at
    gap = t - ref
    if gap >= cfg.no_hr_timeout_s:
        msg = f"no valid HR for {gap:.1f} s (limit {cfg.no_hr_timeout_s:g} s): check the HR sensor"
        state = _raise_alarm(state, EventKind.NO_HR, t, msg, events)
    return state, tuple(events)


def hr_is_usable(state: SafetyState, t: float) -> bool:
    """True if HR at ``t`` is recent, plausible and not flat-lined (the runtime's ``hr_ok``).

    Parameters
    ----------
    state : SafetyState
    t : float, s
    """
    t = _time(t)
    if any(state.has_alarm(k) for k in MISSING_KINDS if k is not EventKind.HR_UNAVAILABLE):
        return False
    return state.last_hr_t is not None and t - state.last_hr_t < state.config.no_hr_timeout_s


def _stop_cue(state: SafetyState, t: float, events: tuple[SafetyEvent, ...]) -> SupervisedCue:
    return SupervisedCue(
        cue=Cue.STOP,
        er_target=None,
        beep_period_s=None,
        issued_at=t,
        expires_at=t + state.config.cue_ttl_s,
        deliver_to_subject=True,
        reason=CueReason.STOPPED,
        alarms=state.alarms,
        events=events,
    )


def supervise(
    state: SafetyState,
    t: float,
    er_target: float | None,
    er_est: float | None = None,
    hr_ok: bool = True,
    *,
    control_ok: bool = True,
    hr_why: str | None = None,
) -> tuple[SafetyState, SupervisedCue]:
    """Apply the rules to the controller's ER_T at a control tick.

    Runs :func:`check` first. Then, in order of precedence: after :func:`stop`, STOP;
    with ``hr_ceiling`` active, SLOW DOWN with ER_T at least one ``max_step_hz`` below the last
    (and no higher than the missing-HR fallback if HR is also missing); with HR missing,
    MAINTAIN at :func:`~cardiopace.science.controllers.hold_on_missing` of the last ER_T
    (at most the band's midpoint); with no controller in charge, MAINTAIN at the last
    ER_T; with the cadence unknown, MAINTAIN with ER_T never above the last; otherwise the
    controller's ER_T, saturated to the band and rate-limited
    (:func:`~cardiopace.science.controllers.clamp_to_band`), with the HAS cue
    (:func:`~cardiopace.science.cues.has_cue`). No input, NaN and inf included, takes
    ER_T out of the band. Before the first tick "the last ER_T" is the band's lower edge,
    or the cue a session that continues was seeded with (:func:`safety_init`).

    Parameters
    ----------
    state : SafetyState
    t : float, s
        Tick time, not before the previous tick's.
    er_target : float or None, Hz
        The controller's ER_T; NaN, inf or None hold the last ER_T and raise
        ``er_target_invalid``.
    er_est : float or None, Hz
        Estimated cadence; NaN, None or negative: unknown (then ER_T does not rise).
    hr_ok : bool
        False when the runtime itself judges HR unusable (raises ``hr_unavailable``).
    control_ok : bool
        False when no controller is in charge; ``er_target`` is then ignored.
    hr_why : str, optional
        Why the runtime judges HR unusable, for the ``hr_unavailable`` message.

    Returns
    -------
    state : SafetyState
    cue : SupervisedCue
        With the events of this call.
    """
    t = _time(t)
    _not_before(t, state.last_tick_t, "control ticks")
    if state.stopped:
        state = replace(state, last_tick_t=t)
        return state, _stop_cue(state, t, ())
    state, ev = check(state, t)
    events = list(ev)
    state = _hr_unavailable_alarm(state, t, hr_ok, hr_why, events)
    held = state.last_er_target if state.last_er_target is not None else state.config.band[0]
    state, base = _controller_output(state, t, er_target, control_ok, held, events)
    est = _float_or_nan(er_est)
    est_known = est if math.isfinite(est) and est >= 0 else None
    missing = any(state.has_alarm(k) for k in MISSING_KINDS)
    u = _limited_er_target(state, base, held, missing, est_known, control_ok)
    u, cue, reason = _cue_rule(state, u, missing, control_ok, est_known)
    last_cue = cue if reason is CueReason.CONTROL else None
    state = replace(state, last_tick_t=t, last_er_target=u, last_cue=last_cue)
    out = SupervisedCue(
        cue=cue,
        er_target=u,
        beep_period_s=beep_period_s(u),
        issued_at=t,
        expires_at=t + state.config.cue_ttl_s,
        deliver_to_subject=state.loop_on,
        reason=reason,
        alarms=state.alarms,
        events=tuple(events),
    )
    return state, out


def _hr_unavailable_alarm(
    state: SafetyState, t: float, hr_ok: bool, hr_why: str | None, events: list[SafetyEvent]
) -> SafetyState:
    """Raise or clear ``hr_unavailable`` as the runtime judges HR (rule 3)."""
    if hr_ok:
        return _clear_alarm(state, EventKind.HR_UNAVAILABLE, t, "HR usable again", events)
    why = hr_why or "reported unusable by the runtime"
    return _raise_alarm(state, EventKind.HR_UNAVAILABLE, t, f"HR {why}: treated as missing", events)


def _controller_output(
    state: SafetyState,
    t: float,
    er_target: float | None,
    control_ok: bool,
    held: float,
    events: list[SafetyEvent],
) -> tuple[SafetyState, float]:
    """The ER_T to start from: the controller's if finite, else ``held`` (rule 1)."""
    if not control_ok:
        return state, held  # nobody steers: there is no controller output to find invalid
    target = _float_or_nan(er_target)
    if math.isfinite(target):
        msg = "controller output finite again"
        return _clear_alarm(state, EventKind.ER_TARGET_INVALID, t, msg, events), target
    msg = f"controller gave ER_T = {target}: holding the last ER_T"
    return _raise_alarm(state, EventKind.ER_TARGET_INVALID, t, msg, events), held


def _limited_er_target(
    state: SafetyState,
    base: float,
    held: float,
    missing: bool,
    est_known: float | None,
    control_ok: bool,
) -> float:
    """ER_T inside the band and the rate limit, or the missing-HR hold (rules 1 and 3)."""
    cfg, prev = state.config, state.last_er_target
    if missing:
        u = hold_on_missing(prev, cfg.band)
    else:
        # with the cadence unknown the cue is MAINTAIN: its metronome then falls no faster
        # than a rise's step, as a slower beat under that word should (rule 3)
        fall = cfg.max_fall_hz if est_known is not None else None
        u = clamp_to_band(base, cfg.band, prev, cfg.max_step_hz, fall)
    if est_known is None or not control_ok:
        # the metronome must not run ahead of a cadence nobody measures, nor of a
        # controller that is not there: at most the last ER_T
        u = min(u, held)
    return u


def _cue_rule(
    state: SafetyState, u: float, missing: bool, control_ok: bool, est_known: float | None
) -> tuple[float, Cue, CueReason]:
    """The rule table, in order of precedence: ``(ER_T, cue, the rule that chose it)``."""
    cfg, prev = state.config, state.last_er_target
    if state.has_alarm(EventKind.HR_CEILING):
        u = cfg.band[0] if prev is None else min(u, prev - cfg.max_step_hz)
        return clamp_to_band(u, cfg.band, None, None), Cue.SLOW_DOWN, CueReason.HR_CEILING
    if missing:
        return u, Cue.MAINTAIN, CueReason.HR_MISSING
    if not control_ok:
        return u, Cue.MAINTAIN, CueReason.NO_CONTROLLER
    if est_known is None:
        return u, Cue.MAINTAIN, CueReason.ER_MISSING
    return u, has_cue(u, est_known, state.last_cue), CueReason.CONTROL


def is_stale(cue: SupervisedCue, now: float) -> bool:
    """True if the subject screen must drop ``cue`` at ``now`` (s); NaN ``now`` is stale."""
    return not now < cue.expires_at


def stop(state: SafetyState, t: float, who: str) -> tuple[SafetyState, SupervisedCue]:
    """End cues now: return a STOP cue and log who stopped, and when.

    Every later :func:`supervise` returns STOP (no ER_T, beep off). A second stop
    returns STOP again and keeps the first who and when. To resume, start a new state.

    Parameters
    ----------
    state : SafetyState
    t : float, s
    who : str
        Who stopped (e.g. ``"clinician:7"`` or ``"subject"``).

    Returns
    -------
    state : SafetyState
    cue : SupervisedCue
        The STOP cue, issued at ``t``, with the ``stopped`` event.
    """
    t = _time(t)
    name = _who(who)
    if state.stopped:
        return state, _stop_cue(state, t, ())
    event = SafetyEvent(
        EventKind.STOPPED,
        PRIORITY[EventKind.STOPPED],
        t,
        f"stopped by {name} at t = {t:g} s",
        EventAction.LOGGED,
        who=name,
    )
    state = replace(state, stopped_at=t, stopped_by=name, last_er_target=None, last_cue=None)
    return state, _stop_cue(state, t, (event,))


def _set_loop(
    state: SafetyState, t: float, who: str, on: bool
) -> tuple[SafetyState, tuple[SafetyEvent, ...]]:
    t = _time(t)
    name = _who(who)
    if state.loop_on is on:
        return state, ()
    kind = EventKind.LOOP_ON if on else EventKind.LOOP_OFF
    what = "cues go to the subject" if on else "advisory mode: cues to the clinician only"
    event = SafetyEvent(
        kind, PRIORITY[kind], t, f"{kind.value} by {name}: {what}", EventAction.LOGGED, who=name
    )
    return replace(state, loop_on=on), (event,)


def loop_on(state: SafetyState, t: float, who: str) -> tuple[SafetyState, tuple[SafetyEvent, ...]]:
    """Leave advisory mode: later cues have ``deliver_to_subject=True``.

    Parameters
    ----------
    state : SafetyState
    t : float, s
    who : str

    Returns
    -------
    state : SafetyState
    events : tuple of SafetyEvent
        One ``loop_on`` event, or none if the loop was already on.
    """
    return _set_loop(state, t, who, True)


def loop_off(state: SafetyState, t: float, who: str) -> tuple[SafetyState, tuple[SafetyEvent, ...]]:
    """Back to advisory mode (STOP still goes out); arguments and result as :func:`loop_on`."""
    return _set_loop(state, t, who, False)
