"""Tests of cardiopace.science.controllers.

References: scipy.signal.lfilter for the unsaturated polynomial law; the SIMC formulas
(Skogestad 2003) by hand; closed-loop properties on the thesis's mean model.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import lfilter

from cardiopace.science.controllers import (
    ControlContext,
    PiController,
    PolyLaw,
    ReferenceFilter,
    clamp_to_band,
    simc_pi_gains,
)
from cardiopace.science.errors import DesignError, InvalidInputError
from cardiopace.science.hinf import design_hinf
from cardiopace.science.hinf_control import AdaptiveHinfController, FixedHinfController
from cardiopace.science.hinf_loop import HinfDesign
from cardiopace.science.presets import MEAN_MODEL

BAND = (0.36, 1.4)


def _ctx(target: float = 100.0, **kw: object) -> ControlContext:
    return ControlContext(BAND, 70.0, 10.0, target=lambda t: target, **kw)  # type: ignore[arg-type]


def test_poly_law_equals_lfilter_when_unsaturated() -> None:
    # reference: scipy.signal.lfilter(num, den, e) is the same difference equation
    rng = np.random.default_rng(0)
    num = np.array([0.03, 0.01, -0.02])
    den = np.array([1.0, -1.2, 0.3])
    e = rng.normal(size=50)
    law = PolyLaw(num, den)
    out = []
    for ek in e:
        u = law.propose(float(ek))
        law.commit(float(ek), u)
        out.append(u)
    np.testing.assert_allclose(out, lfilter(num, den, e), rtol=1e-12, atol=1e-15)


def test_clamp_never_leaves_band_even_with_rate_limit() -> None:
    assert clamp_to_band(2.0, BAND, None, None) == 1.4
    assert clamp_to_band(0.1, BAND, None, None) == 0.36
    # rate limit from a previous value: at most 0.05 per tick, and still inside the band
    assert clamp_to_band(1.4, BAND, 1.0, 0.05) == pytest.approx(1.05)
    assert clamp_to_band(0.0, BAND, 0.37, 0.05) == 0.36
    # a non-finite command never leaves the band: it holds the previous value
    assert clamp_to_band(math.nan, BAND, 0.9, 0.05) == 0.9
    assert clamp_to_band(math.inf, BAND, None, None) == 0.36


def test_a_fall_may_have_its_own_limit() -> None:
    # a rise is limited to max_step, a fall to max_fall (None: max_step)
    assert clamp_to_band(1.4, BAND, 1.0, 0.05, 1.04) == pytest.approx(1.05)
    assert clamp_to_band(0.36, BAND, 1.4, 0.05, 1.04) == 0.36  # across the band at once
    assert clamp_to_band(0.36, BAND, 1.4, 0.05, 0.3) == pytest.approx(1.1)
    assert clamp_to_band(0.36, BAND, 1.4, 0.05) == pytest.approx(1.35)
    with pytest.raises(InvalidInputError, match="max_fall_hz"):
        ControlContext(BAND, 70.0, max_step_hz=0.1, max_fall_hz=0.0)
    with pytest.raises(InvalidInputError, match="needs max_step_hz"):
        ControlContext(BAND, 70.0, max_fall_hz=0.5)


# --- a session that continues (resumed, or taken over): ControlContext.er_start ---------


def _continuing(er0: float) -> tuple[ControlContext, float]:
    """A context that starts from the cue er0, and the HR at which the mean model is in
    steady state under it (HR_rest + K er0, K = (b1 + b2) / (1 + a1 + a2))."""
    a1, a2, b1, b2 = MEAN_MODEL
    hr = 70.0 + (b1 + b2) / (1.0 + a1 + a2) * er0
    ctx = ControlContext(
        BAND, 70.0, target=lambda t: hr, max_step_hz=0.1, max_fall_hz=0.5, er_start=er0
    )
    return ctx, hr


@pytest.mark.parametrize("make", [PiController, FixedHinfController, AdaptiveHinfController])
def test_a_law_that_continues_starts_from_the_cue_in_force(make: Callable[[], object]) -> None:
    # bumpless: with HR on its target, each law goes on giving the cue in force. With its
    # past outputs all er0 and its past errors 0, den(z) u = num(z) e gives
    # u = (1 - den(1)) er0 for a monic den: den(1) = 0 for PI's integrator; the H∞ law's
    # W1 pole sits just inside z = 1, so its den(1) is small but not 0, and the cue creeps
    ctx, hr = _continuing(0.9)
    c = make()
    c.reset(ctx)  # type: ignore[attr-defined]
    den1 = float(np.sum(c.law.den))  # type: ignore[attr-defined]
    assert abs(den1) < 1e-3
    assert c.update(hr, 0.9, 0.0) == pytest.approx((1.0 - den1) * 0.9, rel=1e-12)  # type: ignore[attr-defined]
    for k in (1, 2):
        assert c.update(hr, 0.9, 10.0 * k) == pytest.approx(0.9, abs=1e-3)  # type: ignore[attr-defined]
    # from rest the same law's first answer to no error is no cadence: the band's edge
    c.reset(replace(ctx, er_start=None))  # type: ignore[attr-defined]
    assert c.update(hr, 0.9, 0.0) == pytest.approx(BAND[0])  # type: ignore[attr-defined]


def test_a_law_that_continues_is_rate_limited_from_the_cue_in_force() -> None:
    ctx, hr = _continuing(0.9)
    c = PiController()
    c.reset(ctx)
    assert c.update(hr + 100.0, 0.9, 0.0) == pytest.approx(0.9 - 0.5)  # the fall limit
    c.reset(ctx)
    assert c.update(hr - 100.0, 0.9, 0.0) == pytest.approx(0.9 + 0.1)  # the rise limit
    with pytest.raises(InvalidInputError, match="er_start"):
        replace(ctx, er_start=1.5)  # outside the band
    with pytest.raises(InvalidInputError, match="er_start"):
        replace(ctx, er_start=math.nan)


@pytest.mark.parametrize("make", [PiController, AdaptiveHinfController])
def test_continue_from_after_reset_is_a_start_from_the_cue(make: Callable[[], object]) -> None:
    # the runtime's late first design: reset from rest, then told the cue held meanwhile
    ctx, hr = _continuing(0.9)
    a, b = make(), make()
    a.reset(ctx)  # type: ignore[attr-defined]
    b.reset(replace(ctx, er_start=None))  # type: ignore[attr-defined]
    b.continue_from(0.9)  # type: ignore[attr-defined]
    for k in range(5):
        ua = a.update(hr + 3.0 * k, 0.9, 10.0 * k)  # type: ignore[attr-defined]
        assert b.update(hr + 3.0 * k, 0.9, 10.0 * k) == ua  # type: ignore[attr-defined]
    with pytest.raises(InvalidInputError, match="er_target"):
        b.continue_from(2.0)  # type: ignore[attr-defined]
    with pytest.raises(InvalidInputError, match="reset"):
        make().continue_from(0.9)  # type: ignore[attr-defined]


def test_a_prefilter_first_called_late_is_replayed_from_the_profile_start() -> None:
    # a resumed 2-DOF law: its prefilter, first called at t = 200 s, is where an
    # uninterrupted one called at every tick from t = 0 would be, after a step at 180 s
    ctx = _ctx()
    ctx = replace(ctx, target=lambda t: 100.0 if t < 180.0 else 115.0)
    whole, late = ReferenceFilter(40.0), ReferenceFilter(40.0)
    for k in range(20):
        whole(ctx, 10.0 * k)
    # by hand: 100 bpm until the step, then the lag's three ticks at 180, 190 and 200 s
    # (each advance holds the target of its own time), e^(-10/40) each
    want = 115.0 - 15.0 * math.exp(-10.0 / 40.0) ** 3
    assert whole(ctx, 200.0) == pytest.approx(want, rel=1e-12)
    assert late(ctx, 200.0) == pytest.approx(want, rel=1e-12)


def test_the_adaptive_model_waits_for_a_past_it_knows() -> None:
    # y[k] = -a1 y[k-1] - a2 y[k-2] + b1 u[k-1] + b2 u[k-2]: a session that continues does
    # not know y and u before its first tick, so RLS waits for two of its own samples; from
    # rest they are known (0), and the first sample updates the model at once
    ctx, hr = _continuing(0.9)
    c = AdaptiveHinfController(first=50)  # no redesign in this test
    c.reset(ctx)
    for k in range(2):
        c.update(hr + 5.0, 0.9, 10.0 * k)  # HR off the model: an update would move θ
        assert c.theta == MEAN_MODEL  # exactly: not updated
    c.update(hr + 5.0, 0.9, 20.0)
    assert c.theta != pytest.approx(MEAN_MODEL, abs=1e-6)
    c.reset(replace(ctx, er_start=None))
    c.update(hr + 5.0, 0.9, 0.0)
    assert c.theta != pytest.approx(MEAN_MODEL, abs=1e-6)


def test_simc_gains_by_hand() -> None:
    # mean model poles 0.83594, 0.13386: tau = -10/ln(0.83594) = 55.80 s,
    # tau2 = -10/ln(0.13386) = 4.973 s, delay = 5 + 4.973 = 9.973 s, K = 53.52 bpm/Hz,
    # Kc = 55.80 / (53.52 (40 + 9.973)) = 0.020865, tau_I = min(55.80, 199.9) = 55.80,
    # ki = Kc 10 / 55.80 = 0.0037390
    kp, ki = simc_pi_gains(MEAN_MODEL)
    assert kp == pytest.approx(0.020865, rel=1e-3)
    assert ki == pytest.approx(0.0037390, rel=1e-3)
    with pytest.raises(DesignError, match="positive static gain"):
        simc_pi_gains((-0.9, 0.1, -5.0, 1.0))


def _run_on_mean_model(ctrl: object, n: int, target: float) -> tuple[np.ndarray, np.ndarray]:
    a1, a2, b1, b2 = MEAN_MODEL
    c = ctrl
    c.reset(_ctx(target))  # type: ignore[attr-defined]
    y = [0.0, 0.0]
    u_hist = [0.0, 0.0]
    hr, us = [], []
    for k in range(n):
        u = c.update(70.0 + y[0], u_hist[0], k * 10.0)  # type: ignore[attr-defined]
        y_new = -a1 * y[0] - a2 * y[1] + b1 * u + b2 * u_hist[0]
        y = [y_new, y[0]]
        u_hist = [u, u_hist[0]]
        hr.append(70.0 + y_new)
        us.append(u)
    return np.array(hr), np.array(us)


@pytest.mark.parametrize("make", [PiController, FixedHinfController, AdaptiveHinfController])
def test_tracks_a_step_on_the_mean_model_without_offset(make: type) -> None:
    # a 20-bpm step (70 -> 90) within reach without saturation: 20/53.5 = 0.37 Hz + band
    hr, us = _run_on_mean_model(make(), 90, 90.0)
    assert abs(hr[-1] - 90.0) < 0.1
    assert np.all((us >= BAND[0]) & (us <= BAND[1]))


def _mean_model_run(ctrl: object, targets: list[float]) -> tuple[np.ndarray, np.ndarray]:
    a1, a2, b1, b2 = MEAN_MODEL
    n = len(targets)
    ctrl.reset(  # type: ignore[attr-defined]
        ControlContext(BAND, 70.0, 10.0, target=lambda t: targets[min(int(t // 10), n - 1)])
    )
    y, up = [0.0, 0.0], 0.0
    hr, us = [], []
    for k in range(n):
        u = ctrl.update(70.0 + y[0], up, k * 10.0)  # type: ignore[attr-defined]
        yn = -a1 * y[0] - a2 * y[1] + b1 * u + b2 * up
        y, up = [yn, y[0]], u
        hr.append(70 + yn)
        us.append(u)
    return np.array(hr), np.array(us)


@pytest.mark.parametrize("make", [PiController, FixedHinfController])
def test_anti_windup_recovers_like_the_unsaturated_loop(make: type) -> None:
    # A target beyond reach (the band top gives 70 + 53.5 x 1.4 = 145 bpm) saturates ER_T
    # at the top for 10 minutes; then the target drops to 120 bpm. Reference: the same
    # controller's linear response to a 20-bpm drop from an equilibrium it can hold
    # (140 -> 120 bpm, never saturated), scaled to the 25-bpm drop. A wound-up integrator
    # would keep ER_T at the top long after the drop and undershoot far more.
    hr_lin, us_lin = _mean_model_run(make(), [140.0] * 60 + [120.0] * 60)
    assert np.all(us_lin[30:] < 1.4)  # the reference never saturates
    ref_undershoot = (120.0 - hr_lin[60:].min()) * 25.0 / 20.0
    hr, us = _mean_model_run(make(), [180.0] * 60 + [120.0] * 60)
    assert us[59] == 1.4  # saturated while out of reach
    assert us[62] < 1.4  # leaves the top within two ticks of the drop
    assert 120.0 - hr[60:].min() <= 1.2 * ref_undershoot + 0.3
    assert abs(hr[-1] - 120.0) < 0.5


def test_missing_hr_never_speeds_up() -> None:
    c = PiController()
    c.reset(_ctx(130.0))
    u1 = c.update(80.0, 1.0, 0.0)
    u2 = c.update(math.nan, 1.0, 10.0)
    assert u2 <= u1 and u2 <= 0.5 * (BAND[0] + BAND[1])


def test_adaptive_rejects_failing_and_unstable_designs_and_goes_on() -> None:
    good = design_hinf(MEAN_MODEL)
    calls = {"n": 0}

    def flaky(theta: tuple[float, float, float, float], ts: float, dl: float) -> HinfDesign:
        calls["n"] += 1
        if calls["n"] == 1:
            return good  # the initial mean-model design
        if calls["n"] == 2:
            raise DesignError("H-infinity synthesis timed out after 2 s")
        return good

    c = AdaptiveHinfController(design_fn=flaky)
    c.reset(_ctx(100.0))
    for k in range(40):
        u = c.update(70.0 + min(k, 30), 1.0, k * 10.0)
        assert BAND[0] <= u <= BAND[1]
    assert c.rejected_designs == 1
    assert c.events[0].tick == 3 and not c.events[0].accepted
    assert "timed out" in c.events[0].reason
    assert c.events[1].tick == 15 and c.events[1].accepted


def test_adaptive_rejects_a_design_that_fails_unforeseen_and_goes_on() -> None:
    # a design function that raises something else than a DesignError (a bug, a library
    # surprise) is a rejected design too: the tick still gets its cue, the law stays
    good = design_hinf(MEAN_MODEL)
    calls = {"n": 0}

    def buggy(theta: tuple[float, float, float, float], ts: float, dl: float) -> HinfDesign:
        calls["n"] += 1
        if calls["n"] == 2:
            raise ValueError("array must not contain infs or NaNs")
        return good

    c = AdaptiveHinfController(design_fn=buggy)
    c.reset(_ctx(100.0))
    for k in range(20):
        u = c.update(70.0 + min(k, 30), 1.0, k * 10.0)
        assert BAND[0] <= u <= BAND[1]
    assert c.rejected_designs == 1 and not c.events[0].accepted
    assert c.events[0].reason == "ValueError: array must not contain infs or NaNs"
    assert c.events[0].t == 30.0  # the first redesign: N = 3, t = 30 s
    assert c.events[1].accepted and c.events[1].t == 150.0


def test_adaptive_rejects_a_design_unstable_on_the_estimate() -> None:
    # a controller for a 10x larger gain is not what the estimate needs; here we hand it
    # a design made for a model whose loop with the current estimate is unstable
    aggressive = design_hinf((-0.9698, 0.1119, 0.5, 0.0))
    first = design_hinf(MEAN_MODEL)
    seq = iter([first, aggressive, aggressive, aggressive])
    c = AdaptiveHinfController(design_fn=lambda th, ts, dl: next(seq))
    c.reset(_ctx(100.0))
    for k in range(16):
        c.update(80.0, 1.0, k * 10.0)
    from cardiopace.science.hinf_loop import is_stable_on

    stable = is_stable_on(aggressive, c.theta)
    assert c.events, "a redesign was due at tick 3"
    assert all(ev.accepted == stable for ev in c.events)


def test_context_validation() -> None:
    with pytest.raises(InvalidInputError, match="band"):
        ControlContext((1.4, 0.36), 70.0)
    c = PiController()
    with pytest.raises(InvalidInputError, match="reset"):
        c.update(80.0, 1.0, 0.0)


def _switch_run() -> tuple[list[float], list[float], float | None, int]:
    """Two adaptive controllers on the same measurements: one gets a very different design
    at its tick-3 redesign (made for a third of the mean model's gain), the other never
    redesigns. Returns both cue sequences and the new law's own proposal at the tick
    after the switch."""
    mean = design_hinf(MEAN_MODEL)
    a1, a2, b1, b2 = MEAN_MODEL
    hot = design_hinf((a1, a2, b1 / 3, b2 / 3))
    seq = iter([mean, hot])
    switching = AdaptiveHinfController(design_fn=lambda th, ts, dl: next(seq, hot))
    switching._try_redesign = _accept_any(switching)  # type: ignore[method-assign]
    steady = AdaptiveHinfController(first=10**6, design_fn=lambda th, ts, dl: mean)
    for c in (switching, steady):
        c.reset(_ctx(100.0))
    # 15 ticks: the switch at tick 3, the old law's weight below 1e-3 after 10 more, and
    # the next redesign (tick 15) not yet due
    hr = [70.0, 76.0, 81.0, 85.0, 88.0, 90.0, 92.0, 93.0, 94.0, 95.0, 96.0, 97.0, 97.5]
    hr += [98.0, 98.5]
    out_s, out_f = [], []
    new_alone = None
    for k, h in enumerate(hr):
        out_s.append(switching.update(h, 1.0, k * 10.0))
        out_f.append(steady.update(h, 1.0, k * 10.0))
        if k == 3:  # the update that redesigned (tick 3, t = 30 s)
            assert switching.events and switching.events[0].tick == 3
            assert switching.law is not None
            new_alone = switching.law.propose(100.0 - hr[k + 1])
    return out_s, out_f, new_alone, len(switching._fading)


def test_a_new_design_takes_over_without_a_jump_at_the_switch() -> None:
    out_s, out_f, new_alone, _ = _switch_run()
    # before and at the switch the cues are identical: the old law carries the switch
    # tick's cue with weight 1 (module docstring)
    np.testing.assert_allclose(out_s[:4], out_f[:4], rtol=0, atol=1e-12)
    # the transfer had a difference to hide: the new law alone would cue otherwise
    assert new_alone is not None and abs(new_alone - out_f[4]) > 0.02


def _backtrack(cues: list[float]) -> float:
    """How far a cue sequence goes back on itself (Hz): half of its total variation less
    its net change; 0 for a monotone sequence, the swing's size for a down-and-up."""
    x = np.asarray(cues, dtype=np.float64)
    return 0.5 * (float(np.sum(np.abs(np.diff(x)))) - abs(float(x[-1] - x[0])))


def test_the_cue_does_not_swing_after_a_switch() -> None:
    # the new law's transient from a history it did not make is faded in, not cued: from
    # the switch tick on, the cue goes back on itself no more than the steady controller's
    # does, plus 0.05 Hz (below the HAS dead band, 5 % of ER_T: no change of command).
    # With the old offset transfer it went down 0.49 Hz and back up (0.54 Hz).
    out_s, out_f, _, fading = _switch_run()
    assert _backtrack(out_s[3:]) <= _backtrack(out_f[3:]) + 0.05, (out_s, out_f)
    # and it does move to the new law: the old one has faded out of the blend
    assert fading == 0, out_s


def _accept_any(c: AdaptiveHinfController) -> Callable[[float, float], None]:
    """The redesign without the stability check on the estimate (the test's design is
    made for another model on purpose)."""
    from cardiopace.science.hinf_control import DesignEvent, _law_from_design

    def redesign(hr_meas: float, t: float) -> None:
        d = c._design_fn(c.theta, c.context.ts, c.deadline_s)
        c.events.append(DesignEvent(c._tick, t, c.theta, True, "", float(d.gamma)))
        c.design = d
        c._switch_law(_law_from_design(d), hr_meas, t)

    return redesign


# -- the cue the safety rules gave instead (applied) --------------------------------------


def _hanus_pi(kp: float, ki: float, errors: list[float], cued: list[float | None]) -> list[float]:
    """The PI's outputs by hand: velocity form with Hanus's realisable error (Hanus,
    Kinnaert and Henrotte, Automatica 23 (1987) 729-739), the cue applied being the band's
    clamp of the output, or ``cued[k]`` where the safety rules gave that instead."""
    out: list[float] = []
    u_prev, e_prev = 0.0, 0.0
    for k, (e, given) in enumerate(zip(errors, cued, strict=True)):
        raw = u_prev + (kp + ki) * e - kp * e_prev if k else (kp + ki) * e
        out.append(min(max(raw, BAND[0]), BAND[1]))
        applied = out[-1] if given is None else given
        e_prev = e + (applied - raw) / (kp + ki)
        u_prev = applied
    return out


def test_a_pi_held_by_the_safety_rules_does_not_wind_up() -> None:
    # HR 10 bpm below the target for 20 ticks while the rules hold ER_T at the lower edge
    # (the HR ceiling, say), then the hold ends: told what was cued, the PI resumes from
    # the lower edge, at most one whole PI step ((kp + ki) e = 0.25 Hz) up; not told, its
    # memory is its own output, which has risen by ki e every tick of the hold
    kp, ki = simc_pi_gains()
    hr = [90.0] * 25
    held = [BAND[0]] * 20 + [None] * 5
    told, untold = PiController(kp, ki), PiController(kp, ki)
    for c in (told, untold):
        c.reset(_ctx(100.0))
    out_told, out_untold = [], []
    for k, h in enumerate(hr):
        out_told.append(told.update(h, 0.5, k * 10.0))
        out_untold.append(untold.update(h, 0.5, k * 10.0))
        if held[k] is not None:
            told.applied(held[k])
    ref = _hanus_pi(kp, ki, [100.0 - h for h in hr], held)
    np.testing.assert_allclose(out_told, ref, rtol=0, atol=1e-12)
    assert out_told[20] <= BAND[0] + (kp + ki) * 10.0 + 1e-9
    assert out_untold[20] > out_told[20] + 0.4, out_untold  # wound up meanwhile


def test_applied_replaces_every_law_memory_and_leaves_a_frozen_one() -> None:
    mean = design_hinf(MEAN_MODEL)
    c = AdaptiveHinfController(design_fn=lambda th, ts, dl: mean)
    c._try_redesign = _accept_any(c)  # type: ignore[method-assign]
    c.reset(_ctx(100.0))
    for k in range(5):  # through the first redesign: two laws in the blend
        c.update(80.0 + k, 1.0, k * 10.0)
    assert c._fading
    c.applied(0.5)
    assert c.law is not None and c.law.history()[1][0] == 0.5
    assert all(f.history()[1][0] == 0.5 for f, _ in c._fading)
    # a hold on missing HR froze the memory: what the rules then cue changes nothing in it
    before = c.law.history()
    c.update(math.nan, 1.0, 50.0)
    c.applied(0.4)
    assert c.law.history() == before


# ---- the two-degree-of-freedom form's reference prefilter ------------------------------


def _step_context(step_t: float = 100.0) -> ControlContext:
    return ControlContext(
        band=(0.36, 1.4), hr_rest=70.0, target=lambda t: 100.0 if t < step_t else 115.0
    )


def test_the_reference_filter_is_a_first_order_lag_of_the_target_steps() -> None:
    ctx = _step_context()
    f = ReferenceFilter(40.0)
    ts = np.arange(0.0, 400.0, 10.0)
    r = np.array([f(ctx, float(t)) for t in ts])
    # it starts at the first target (the climb from rest is not slowed) and holds it
    assert np.all(r[ts < 100.0] == 100.0)
    # after the step, the closed form of a first-order lag driven by a step held over
    # each interval: r(t) = 115 - 15 exp(-(t - t0) / tau), t0 the first tick that sees
    # the step (the target at a tick is held over the interval that ends there)
    after = ts >= 100.0
    expected = 115.0 - 15.0 * np.exp(-(ts[after] - 90.0) / 40.0)
    np.testing.assert_allclose(r[after], expected, rtol=0, atol=1e-12)


def test_the_reference_filter_does_not_stall_over_a_skipped_tick() -> None:
    ctx = _step_context(step_t=0.0)
    a, b = ReferenceFilter(40.0), ReferenceFilter(40.0)
    a(ctx, -10.0)
    b(ctx, -10.0)
    for t in (0.0, 10.0, 20.0):
        a(ctx, t)
    assert b(ctx, 20.0) == pytest.approx(a(ctx, 20.0), abs=1e-12)  # 20 s at once
    assert b(ctx, 20.0) == b(ctx, 15.0)  # a call for an earlier time does not rewind it


def test_the_reference_filter_with_lead_reads_the_protocol_ahead() -> None:
    ctx = _step_context()
    f = ReferenceFilter(40.0, lead_ticks=1)
    assert f(ctx, 0.0) == 100.0
    assert f(ctx, 80.0) == 100.0
    assert f(ctx, 90.0) > 100.0  # the step at t = 100 s, seen one tick (10 s) early
    with pytest.raises(InvalidInputError, match="tau_s"):
        ReferenceFilter(0.0)
    with pytest.raises(InvalidInputError, match="lead_ticks"):
        ReferenceFilter(40.0, lead_ticks=-1)


def test_a_controller_behind_the_prefilter_sees_the_filtered_error() -> None:
    ctx = _step_context(step_t=0.0)
    plain = FixedHinfController()
    smooth = FixedHinfController(reference=ReferenceFilter(40.0))
    plain.reset(ctx)
    smooth.reset(ctx)
    smooth.update(100.0, 0.0, -10.0)  # the filter starts at 100 bpm
    plain.update(100.0, 0.0, -10.0)
    # at the step the thesis form sees e = 15 bpm, the 2-DOF form 15 (1 - exp(-1/4))
    u_plain = plain.update(100.0, 0.0, 0.0)
    u_smooth = smooth.update(100.0, 0.0, 0.0)
    law = FixedHinfController()
    law.reset(ctx)
    law.update(100.0, 0.0, -10.0)
    assert u_plain > u_smooth
    e = 15.0 * (1.0 - np.exp(-10.0 / 40.0))
    assert u_smooth == pytest.approx(law.update(115.0 - e, 0.0, 0.0), abs=1e-12)
