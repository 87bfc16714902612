"""Tests of cardiopace.science.vo2: baseline, estimator, SBF and model-based controllers.

References: hand calculations of the thesis formulas (section "Estimating Rest and Maximum
VO2"), HammersteinModel.simulate (scipy lfilter) as the estimator's independent
reference, and the thesis's SBF rule U(n).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from cardiopace.science.cues import Cue, has_cue
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.vo2 import (
    Vo2Baseline,
    Vo2Estimator,
    vo2_baseline,
    vo2_from_fraction,
    vo2_inputs,
    vo2_to_fraction,
)
from cardiopace.science.vo2_control import (
    SbfController,
    Vo2ControlContext,
    Vo2ModelController,
    er_path_tuning,
    invert_er,
)
from cardiopace.science.vo2_presets import vo2_preset

BASE = Vo2Baseline(hr_rest=70.0, resp_rest=12.0, hr_max=190.0, vo2_rest=3.5, vo2_max=40.0)


def test_baseline_formulas_hand_calculation() -> None:
    b = vo2_baseline(age=30, sex="male", mass_kg=80, height_cm=180, hr_rest=65, resp_rest=14)
    # hand: HRmax = 190; VO2max = 15.33 * 190 / 65; BEE = 66.5 + 13.75*80 + 5.003*180 - 6.755*30
    bee = 66.5 + 13.75 * 80 + 5.003 * 180 - 6.755 * 30
    assert b.hr_max == 190.0
    assert b.vo2_max == pytest.approx(15.33 * 190 / 65, rel=1e-12)
    assert b.vo2_rest == pytest.approx(bee / 1440 / 4.825 * 1000 / 80, rel=1e-12)
    assert (b.vo2_max_source, b.vo2_rest_source) == ("formula", "formula")


def test_measured_values_replace_formulas_and_are_checked() -> None:
    kw = {
        "age": 30,
        "sex": "female",
        "mass_kg": 60,
        "height_cm": 165,
        "hr_rest": 70,
        "resp_rest": 12,
    }
    b = vo2_baseline(**kw, vo2max_measured=52.0, vo2rest_measured=3.9)  # type: ignore[arg-type]
    assert (b.vo2_max, b.vo2_rest) == (52.0, 3.9)
    assert (b.vo2_max_source, b.vo2_rest_source) == ("measured", "measured")
    with pytest.raises(InvalidInputError, match="vo2max_measured"):
        vo2_baseline(**kw, vo2max_measured=200.0)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="vo2rest_measured"):
        vo2_baseline(**kw, vo2rest_measured=0.1)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="resp_rest"):
        vo2_baseline(**{**kw, "resp_rest": 100})  # type: ignore[arg-type]


def test_inputs_and_fraction_round_trip() -> None:
    # hand: [1.0, 20 - 12, (108 - 70) / 190]
    assert vo2_inputs(BASE, hr=108, er_hz=1.0, resp=20).tolist() == pytest.approx([1.0, 8.0, 0.2])
    assert float(vo2_from_fraction(BASE, 0.4)) == pytest.approx(3.5 + 40 * 0.4)
    assert float(vo2_to_fraction(BASE, vo2_from_fraction(BASE, 0.123))) == pytest.approx(0.123)


@pytest.mark.parametrize("exercise", ["cycling", "rowing"])
def test_estimator_equals_batch_simulation(exercise: str) -> None:
    model = vo2_preset(exercise)
    rng = np.random.default_rng(3)
    n = 80
    hr = 70 + 40 * rng.random(n)
    er = 0.3 + 0.4 * rng.random(n)
    resp = 12 + 15 * rng.random(n)
    est = Vo2Estimator(model, BASE)
    got = np.array(
        [est.update(hr=h, er_hz=e, resp=r) for h, e, r in zip(hr, er, resp, strict=True)]
    )
    # independent reference: the model's lfilter simulation from the rest steady state
    u = vo2_inputs(BASE, hr=hr, er_hz=er, resp=resp)
    ref = vo2_from_fraction(BASE, model.simulate(u, initial=[0.0, 0.0, 0.0]))
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


def test_estimator_holds_missing_inputs_and_snapshots() -> None:
    model = vo2_preset("cycling")
    a, b = Vo2Estimator(model, BASE), Vo2Estimator(model, BASE)
    for _ in range(5):
        a.update(hr=120, er_hz=1.0, resp=25)
        b.update(hr=120, er_hz=1.0, resp=25)
    snap = a.state
    # NaN / None / inf hold the last good value: same as feeding that value
    va = a.update(hr=math.nan, er_hz=None, resp=math.inf)
    vb = b.update(hr=120, er_hz=1.0, resp=25)
    assert va == pytest.approx(vb, abs=1e-12)
    a.restore(snap)
    assert a.update(hr=120, er_hz=1.0, resp=25) == pytest.approx(vb, abs=1e-12)


def _ctx(exercise: str = "cycling", max_step: float | None = 0.1) -> Vo2ControlContext:
    band = (0.36, 1.4) if exercise == "cycling" else (0.27, 0.666)
    return Vo2ControlContext(band, BASE, vo2_preset(exercise), lambda t: 20.0, 10.0, max_step)


@pytest.mark.parametrize(
    ("vo2", "cue"),
    [(18.99, Cue.SPEED_UP), (19.0, Cue.MAINTAIN), (21.0, Cue.MAINTAIN), (21.01, Cue.SLOW_DOWN)],
)
def test_sbf_thresholds_at_exactly_095_105(vo2: float, cue: Cue) -> None:
    c = SbfController()
    c.reset(_ctx())
    u = c.update(vo2, 0.8, 0.0)
    assert c.cue is cue
    factor = {Cue.SPEED_UP: 1.1, Cue.MAINTAIN: 1.0, Cue.SLOW_DOWN: 0.9}[cue]
    assert u == pytest.approx(0.8 * factor)
    # the HAS cue of (ER_T, ER_est) says the same word
    assert has_cue(u, 0.8) is cue


def test_sbf_holds_without_er_est() -> None:
    c = SbfController()
    c.reset(_ctx())
    assert c.update(15.0, math.nan, 0.0) == pytest.approx((0.36 + 1.4) / 2)
    u = c.update(15.0, 1.0, 10.0)
    assert c.update(15.0, math.nan, 20.0) == u


def test_a_vo2_controller_goes_on_from_the_cue_in_force() -> None:
    # a resumed session's last cue (er_start): the model-based controller is rate limited
    # from it at once, as the supervisor would limit its cue; the SBF rule holds it, not
    # the band's middle, while the cadence is unknown
    ctx = replace(_ctx(), er_start=0.5)
    free, cont = Vo2ModelController(), Vo2ModelController()
    free.reset(_ctx())
    cont.reset(ctx)
    # VO2 far below its target of 20: the inversion asks for much more than 0.5 Hz
    assert free.update(8.0, 0.5, 0.0) > 0.5 + 0.1 + 1e-6  # from rest: free
    assert cont.update(8.0, 0.5, 0.0) == pytest.approx(0.6)
    assert cont.snapshot_integrator() == pytest.approx(0.6 - cont.u_ff)  # tracks it
    sbf = SbfController()
    sbf.reset(ctx)
    assert sbf.update(8.0, math.nan, 0.0) == 0.5
    for bad in (math.nan, 0.1, 2.0, "0.5"):
        with pytest.raises(InvalidInputError, match="er_start"):
            replace(_ctx(), er_start=bad)


def test_a_vo2_controller_remembers_the_cue_applied() -> None:
    # the supervisor held the cue at 0.5 Hz for 20 ticks (the HR ceiling, say) while VO2
    # stayed below target: the controller is told (applied), its integrator tracks the
    # cue given, and when the hold ends it climbs from 0.5 Hz by the rate limit, not from
    # the band's top it would have wound up to
    c = Vo2ModelController()
    c.reset(_ctx())
    u = c.update(8.0, 0.5, 0.0)
    for k in range(1, 21):
        c.applied(0.5)
        assert c.snapshot_integrator() == pytest.approx(0.5 - c.u_ff)
        u = c.update(8.0, 0.5, 10.0 * k)
        assert u == pytest.approx(0.6)  # asked for one step above the cue given
    c.applied(0.5)
    # the hold ends as VO2 reaches its target: told, the controller asks for no more
    # than one step above the cue given; a controller never told has wound its own
    # output up to the band's top meanwhile, and comes down from it one step at a time
    untold = Vo2ModelController()
    untold.reset(_ctx())
    for k in range(21):
        untold.update(8.0, 0.5, 10.0 * k)
    at_target_told = c.update(20.0, 0.5, 210.0)
    at_target_untold = untold.update(20.0, 0.5, 210.0)
    assert at_target_told <= 0.6 + 1e-9
    assert at_target_untold >= 1.4 - 0.1 - 1e-9  # a step below the band's top (cycling)
    sbf = SbfController()
    sbf.reset(_ctx())
    sbf.update(15.0, 1.0, 0.0)
    sbf.applied(0.7)
    assert sbf.update(15.0, math.nan, 10.0) == 0.7  # the hold is of the cue given
    for ctl in (c, sbf):
        ctl.applied(math.nan)  # ignored
        ctl.applied(5.0)  # outside the band: ignored
    assert sbf.update(15.0, math.nan, 20.0) == 0.7


@pytest.mark.parametrize("controller", [SbfController, Vo2ModelController])
@pytest.mark.parametrize("exercise", ["cycling", "rowing"])
def test_output_always_inside_band(controller: type, exercise: str) -> None:
    ctx = _ctx(exercise)
    c = controller()
    c.reset(ctx)
    rng = np.random.default_rng(0)
    specials = [math.nan, math.inf, -math.inf, -5.0, 0.0, 1e9]
    for k in range(300):
        v = float(rng.choice(specials)) if rng.random() < 0.3 else float(rng.normal(15, 10))
        e = float(rng.choice(specials)) if rng.random() < 0.3 else float(rng.uniform(0, 2))
        inp = rng.normal([0.8, 10, 0.2], [0.5, 10, 0.2])
        if rng.random() < 0.2:
            inp[rng.integers(3)] = math.nan
        u = c.update(v, e, 10.0 * k, inputs=inp)
        assert ctx.band[0] <= u <= ctx.band[1]


@pytest.mark.parametrize("exercise", ["cycling", "rowing"])
def test_inversion_solves_the_static_map(exercise: str) -> None:
    model = vo2_preset(exercise)
    band = (0.36, 1.4) if exercise == "cycling" else (0.27, 0.666)
    d_resp, d_hr = 10.0, 0.2
    lo_v = float(model.steady_state([band[0], d_resp, d_hr]))
    hi_v = float(model.steady_state([band[1], d_resp, d_hr]))
    target = 0.5 * (lo_v + hi_v)
    er, reached = invert_er(model, target, d_resp, d_hr, band)
    assert reached
    # check by evaluating the map at the result
    assert float(model.steady_state([er, d_resp, d_hr])) == pytest.approx(target, abs=1e-8)
    # out of reach: saturates at the closest edge
    er_hi, ok = invert_er(model, 10.0, d_resp, d_hr, band)
    assert not ok and band[0] <= er_hi <= band[1]


def test_er_path_tuning_lambda_rule() -> None:
    model = vo2_preset("cycling")
    tun = er_path_tuning(model, BASE, 0.8)
    # hand: K = G1(1) f1'(0.8) VO2max; Kc = tau / (K (lambda + theta)), lambda = tau
    k = model.blocks[0].dc_gain() * float(model.nonlinearities[0].derivative(0.8)) * 40.0
    assert tun.gain == pytest.approx(k)
    assert tun.delay_s == pytest.approx((2 + 0.5) * 10.0)
    assert tun.kc == pytest.approx(tun.tau_s / (k * (tun.tau_s + tun.delay_s)))
