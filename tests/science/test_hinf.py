"""Tests of the mixed-sensitivity H∞ design (cardiopace.science.hinf, hinf_loop)."""

from __future__ import annotations

import math
import warnings
from typing import Any

import control
import numpy as np
import pytest

from cardiopace.science import hinf
from cardiopace.science.errors import DesignError, InvalidInputError
from cardiopace.science.hinf import HinfWeights, design_hinf, design_model_problem
from cardiopace.science.hinf_loop import (
    POLE_RADIUS_LIMIT,
    THESIS_EQ18,
    HinfDesign,
    closed_loop_poles,
    is_stable_on,
    loop_checks,
)
from cardiopace.science.presets import MEAN_MODEL, THESIS_MODELS, TS

NYQUIST = math.pi / TS  # rad/s


@pytest.fixture(scope="module")
def mean_design() -> HinfDesign:
    return design_hinf(MEAN_MODEL)


def _tf(num: Any, den: Any) -> Any:
    return control.tf(list(num), list(den), TS)


def _fr(sys: Any, w: np.ndarray) -> np.ndarray:
    """Complex frequency response of a SISO system at w (rad/s)."""
    return np.asarray(control.frequency_response(sys, w).complex).ravel()


def _plant(theta: Any) -> Any:
    a1, a2, b1, b2 = theta
    return _tf([b1, b2], [1.0, a1, a2])


def _weighted_blocks(theta: Any, num: Any, den: Any) -> list[Any]:
    """[W1 S, W2 K S, W3 T] in discrete time, weights Tustin-sampled (H∞-norm preserving)."""
    g, k = _plant(theta), _tf(num, den)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w1, w2, w3 = (
            control.sample_system(w, TS, "tustin") for w in HinfWeights().transfer_functions()
        )
        s = control.feedback(_tf([1.0], [1.0]), g * k)
        t = control.feedback(g * k, 1)
        return [w1 * s, w2 * k * s, w3 * t]


def _sweep_norm(blocks: list[Any], w: np.ndarray) -> float:
    mags = np.array([np.abs(_fr(b, w)) for b in blocks])
    return float(np.max(np.sqrt(np.sum(mags**2, axis=0))))


def _freq_grid(lo: float = 1e-8, n: int = 6000) -> np.ndarray:
    return np.unique(
        np.concatenate(
            [
                np.logspace(math.log10(lo), math.log10(NYQUIST * (1 - 1e-9)), n),
                np.linspace(1e-6, NYQUIST * (1 - 1e-9), n),
            ]
        )
    )


def _step(theta: Any, num: Any, den: Any, n: int = 361) -> np.ndarray:
    cl = control.feedback(_plant(theta) * _tf(num, den), 1)
    _, y = control.step_response(cl, np.arange(n) * TS)
    return np.asarray(y, dtype=float).ravel()


# ------------------------------------------------------------------------------------
# Acceptance on the thesis models
# ------------------------------------------------------------------------------------


def test_mean_model_meets_thesis_specification(mean_design: HinfDesign) -> None:
    # expected: thesis section "Adaptive H∞ Control Design for Unknown Type of Exercise":
    # zero steady-state error, zero overshoot, settling <= 200 s; the brief's tolerances:
    # overshoot <= 1 %, 2 % settling <= 200 s, |e_ss| < 1e-3 of the step (W1 has a
    # near-integrator, pole -1.5e-6 rad/s, so e_ss is small but not exactly 0).
    c = mean_design.checks
    assert c.stable
    assert c.max_pole_radius < POLE_RADIUS_LIMIT
    assert c.overshoot_pct <= 1.0
    assert c.settling_s <= 200.0
    assert abs(c.steady_state_error) < 1e-3
    assert math.isfinite(mean_design.gamma) and mean_design.gamma > 0
    assert mean_design.gamma_opt <= mean_design.gamma
    print(
        f"\nmean model: gamma_opt={mean_design.gamma_opt:.6f} gamma={mean_design.gamma:.6f} "
        f"order={mean_design.order}\n num={mean_design.num}\n den={mean_design.den}\n {c}"
    )


@pytest.mark.parametrize(
    "model", THESIS_MODELS, ids=[f"{m.subject}-{m.exercise}-{m.level}" for m in THESIS_MODELS]
)
def test_each_table_model_designs_a_stable_tracking_loop(model: Any) -> None:
    # expected: thesis Table "2nd-order LTI model" (18 rows): each row designed for gives a
    # stable loop (pole radius < POLE_RADIUS_LIMIT), |e_ss| < 1e-3 of the step (W1's
    # near-integrator), and a finite 2 % settling time.
    d = design_hinf(model.theta)
    c = d.checks
    assert c.stable
    assert abs(c.steady_state_error) < 1e-3
    assert math.isfinite(c.settling_s)
    assert math.isfinite(d.gamma) and d.gamma > 0


def test_worst_case_over_table_models_reported() -> None:
    # expected: thesis Table "2nd-order LTI model" (the 18 models) and its specification
    # (zero overshoot, settling <= 200 s). docs/measured.md quotes worst overshoot 0.028 % and
    # worst settling 50 s; these bounds are a regression guard on those figures, whose
    # independent reference is the step response simulated by loop_checks (scipy lfilter
    # on the closed loop 1 + G K) and scored by metrics.overshoot_pct/settling_time.
    rows = [(m, design_hinf(m.theta).checks) for m in THESIS_MODELS]
    worst_os = max(rows, key=lambda r: r[1].overshoot_pct)
    worst_st = max(rows, key=lambda r: r[1].settling_s)
    print(
        f"\nworst overshoot {worst_os[1].overshoot_pct:.4f} % "
        f"({worst_os[0].subject} {worst_os[0].exercise} {worst_os[0].level}); "
        f"worst settling {worst_st[1].settling_s} s "
        f"({worst_st[0].subject} {worst_st[0].exercise} {worst_st[0].level})"
    )
    assert all(c.stable for _, c in rows)
    assert worst_os[1].overshoot_pct <= 0.05  # %; docs/measured.md: 0.028 %
    assert worst_st[1].settling_s <= 50.0 + TS  # s, one sample of slack; docs/measured.md: 50 s


# ------------------------------------------------------------------------------------
# γ: cross-check and independent evaluation
# ------------------------------------------------------------------------------------


def test_gamma_opt_equals_control_mixsyn(mean_design: HinfDesign) -> None:
    # expected: control.mixsyn (hinfsyn's SB10AD bisection from 1e100) on the
    # Tustin-mapped mean model gives the same optimal γ as the shortened bisection.
    ac, bc, cc, dc = hinf._inverse_tustin(*hinf._plant_ss(tuple(MEAN_MODEL)), TS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, _, info = control.mixsyn(control.ss(ac, bc, cc, dc), *HinfWeights().transfer_functions())
    assert mean_design.gamma_opt == pytest.approx(float(info[0]), rel=1e-6)


def test_inverse_tustin_round_trips_the_plant() -> None:
    # expected: the inverse bilinear map is exact: Tustin of it gives G(z) back.
    a, b, c, d = hinf._plant_ss(tuple(MEAN_MODEL))
    ac, bc, cc, dc = hinf._inverse_tustin(a, b, c, d, TS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        back = control.sample_system(control.ss(ac, bc, cc, dc), TS, "tustin")
    w = np.linspace(1e-4, NYQUIST * 0.999, 50)
    g0 = _fr(_plant(MEAN_MODEL), w)
    g1 = _fr(back, w)
    np.testing.assert_allclose(g1, g0, rtol=1e-9)
    # and the static gain of the mean model: docs/thesis.md, "HR model", 53.5 bpm/Hz
    assert control.dcgain(control.ss(ac, bc, cc, dc)) == pytest.approx(53.5, abs=0.05)


@pytest.mark.parametrize("backoff", [hinf.DEFAULT_GAMMA_BACKOFF, 0.0])
def test_weighted_closed_loop_norm_is_bounded_by_gamma(backoff: float) -> None:
    # expected: independent evaluation of the design's claim ||[W1 S; W2 K S; W3 T]||∞ <= γ
    # on the final discrete controller and the discrete model (weights Tustin-sampled),
    # by control.linfnorm and by a dense frequency sweep up to Nyquist; tol 1e-6 relative
    # (fast-mode residualisation changes the loop only next to Nyquist).
    d = design_hinf(MEAN_MODEL, gamma_backoff=backoff)
    blocks = _weighted_blocks(MEAN_MODEL, d.num, d.den)
    sweep = _sweep_norm(blocks, _freq_grid())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stacked = control.tf([[b.num[0][0]] for b in blocks], [[b.den[0][0]] for b in blocks], TS)
        linf = float(control.linfnorm(control.minreal(control.ss(stacked), verbose=False))[0])
    print(f"\nbackoff={backoff}: gamma={d.gamma:.9f} linfnorm={linf:.9f} sweep={sweep:.9f}")
    assert sweep <= d.gamma * (1 + 1e-6)
    assert linf <= d.gamma * (1 + 1e-6)
    assert linf == pytest.approx(sweep, rel=1e-3)


def test_gamma_optimal_variant_has_its_fast_pole_removed() -> None:
    # expected: docs/thesis.md, "Indirect adaptive mixed-sensitivity H∞ controller": the
    # γ-optimal solution has a very fast controller pole (seen near -8e5 rad/s); it is
    # residualised (modes faster than 100/Ts rad/s), keeping the loop stable.
    d0 = design_hinf(MEAN_MODEL, gamma_backoff=0.0)
    d1 = design_hinf(MEAN_MODEL)
    assert len(d0.removed_poles) == 1
    assert abs(d0.removed_poles[0]) > 1e5
    assert d0.removed_poles[0].real < 0
    assert d0.order == d1.order - 1
    assert d1.removed_poles == ()
    assert d0.checks.stable
    assert abs(d0.checks.steady_state_error) < 1e-3
    # no controller pole is left next to z = -1
    assert np.min(np.abs(np.roots(d0.den) + 1.0)) > 0.1
    print(f"\ngamma-optimal variant: removed {d0.removed_poles}; {d0.checks}")


def test_residualisation_keeps_dc_gain() -> None:
    # expected: Skogestad & Postlethwaite §11.3: residualisation preserves the DC gain.
    rng = np.random.default_rng(1)
    a = np.diag([-0.1, -0.5, -2e5])
    a[0, 2] = 3.0
    b = rng.normal(size=(3, 1))
    c = rng.normal(size=(1, 3))
    d = np.zeros((1, 1))
    ar, br, cr, dr, removed = hinf._residualise_fast(a, b, c, d, 10.0)
    dc_full = (d - c @ np.linalg.solve(a, b)).item()
    dc_red = (dr - cr @ np.linalg.solve(ar, br)).item()
    assert ar.shape == (2, 2)
    assert removed == (complex(-2e5),)
    assert dc_red == pytest.approx(dc_full, rel=1e-12)


# ------------------------------------------------------------------------------------
# The thesis's printed controller (Eq. "Eq18")
# ------------------------------------------------------------------------------------


def test_thesis_eq18_controller_compared(mean_design: HinfDesign) -> None:
    # expected: thesis Eq. "Eq18" as printed. docs/thesis.md: its denominator at z = 1 is
    # -0.0002 (rounded coefficients); computed here: a real pole at z = 1.00068 (just
    # outside the unit circle: as printed the controller itself is unstable), yet the loop
    # on the mean model (Eq. "Eq17", convention of docs/thesis.md) is stable.
    num, den = THESIS_EQ18
    assert np.polyval(den, 1.0) == pytest.approx(-0.0002, abs=1e-9)
    k_poles = np.roots(den)
    r = np.abs(k_poles)
    assert 1.0 < r.max() < 1.001
    th = loop_checks(MEAN_MODEL, THESIS_EQ18)
    ours = mean_design.checks
    assert th.stable and ours.stable
    # final value of the printed controller's loop: 1/(1 + G(1) K(1)), K(1) = -5.27
    g1 = (MEAN_MODEL[2] + MEAN_MODEL[3]) / (1 + MEAN_MODEL[0] + MEAN_MODEL[1])
    k1 = np.polyval(num, 1.0) / np.polyval(den, 1.0)
    assert th.steady_state_error == pytest.approx(1 / (1 + g1 * k1), rel=1e-9)

    w_all = np.logspace(-4, math.log10(NYQUIST * 0.999), 400)
    w_band = w_all[w_all >= 1e-3]  # exclude the near-integrator region (periods > 1.7 h)
    kc_th = _fr(_tf(num, den), w_all)
    kc_us = _fr(_tf(mean_design.num, mean_design.den), w_all)
    k_th, k_us = np.abs(kc_th), np.abs(kc_us)
    rel = np.abs(k_us / k_th - 1.0)
    ph_th, ph_us = np.angle(kc_th, deg=True), np.angle(kc_us, deg=True)
    dph = np.abs((ph_us - ph_th + 180.0) % 360.0 - 180.0)
    y_th = _step(MEAN_MODEL, num, den)
    y_us = _step(MEAN_MODEL, mean_design.num, mean_design.den)
    rms = float(np.sqrt(np.mean((y_th - y_us) ** 2)))
    rms_first_600s = float(np.sqrt(np.mean((y_th[:61] - y_us[:61]) ** 2)))
    wn_th = _sweep_norm(_weighted_blocks(MEAN_MODEL, num, den), _freq_grid())
    wn_th_band = _sweep_norm(_weighted_blocks(MEAN_MODEL, num, den), w_band)
    print(
        f"\nEq18 poles {k_poles}, |p| {r}; zeros {np.roots(num)}\n"
        f"Eq18 loop on mean model: {th}\nours: {ours}\n"
        f"|K| max rel diff 1e-4..Nyquist: {rel.max():.4g}; 1e-3..Nyquist: "
        f"{rel[w_all >= 1e-3].max():.4g}; at w=[1e-3, 1e-2, 0.1, 0.3] rad/s ours/thesis = "
        f"{np.interp([1e-3, 1e-2, 0.1, 0.3], w_all, k_us / k_th)}\n"
        f"max phase diff 1e-3..Nyquist: {dph[w_all >= 1e-3].max():.1f} deg\n"
        f"step RMS diff over 3600 s: {rms:.4g}; over 600 s: {rms_first_600s:.4g}\n"
        f"weighted-CL norm with Eq18: full band {wn_th:.4g}, w >= 1e-3 rad/s {wn_th_band:.4g}"
    )
    assert np.isfinite(rel).all() and np.isfinite(rms)
    # Regression guards on the figures docs/measured.md quotes (and bench-core prints). Their
    # independent references: the thesis's printed Eq18 (THESIS_EQ18, as printed) and
    # python-control's frequency_response / step_response / feedback, computed above.
    ratio_at = np.interp([1e-3, 1e-2, 0.1], w_all, k_us / k_th)
    np.testing.assert_allclose(ratio_at, [2.50, 2.49, 5.57], rtol=0.02)  # |K|/|K_Eq18|
    assert dph[w_all >= 1e-3].max() == pytest.approx(80.7, abs=1.0)  # degrees
    assert rms == pytest.approx(0.0637, rel=0.05)  # unit-step RMS difference, 3600 s
    assert wn_th_band == pytest.approx(0.566, rel=0.02)  # Eq18's weighted norm, w >= 1e-3
    # Ours meets the |e_ss| < 1e-3 target; the printed (rounded) Eq18 does not (-3.6e-3).
    assert abs(ours.steady_state_error) < 1e-3 < abs(th.steady_state_error)


# ------------------------------------------------------------------------------------
# Representation and loop checks API
# ------------------------------------------------------------------------------------


def test_state_space_equals_transfer_function(mean_design: HinfDesign) -> None:
    # expected: (A, B, C, D) and num/den describe the same K(z) (den monic).
    d = mean_design
    assert d.den[0] == 1.0
    assert len(d.num) == len(d.den) == d.order + 1
    w = np.linspace(1e-4, NYQUIST * 0.999, 60)
    k_tf = _fr(_tf(d.num, d.den), w)
    k_ss = _fr(control.ss(d.A, d.B, d.C, d.D, TS), w)
    np.testing.assert_allclose(k_ss, k_tf, rtol=1e-8)
    with pytest.raises(ValueError):
        d.A[0, 0] = 1.0


def test_loop_checks_accepts_design_or_pair(mean_design: HinfDesign) -> None:
    a = loop_checks(MEAN_MODEL, mean_design)
    b = loop_checks(MEAN_MODEL, (list(mean_design.num), list(mean_design.den)))
    assert a == mean_design.checks
    assert b.max_pole_radius == pytest.approx(a.max_pole_radius, rel=1e-12)
    assert math.isfinite(a.gain_margin_db) and a.phase_margin_deg > 30.0


def test_is_stable_on_other_models(mean_design: HinfDesign) -> None:
    # expected: thesis Table "2nd-order LTI model": the mean-model design is not stable on
    # every row; computed: it destabilises S1 rowing 20 /min (b1 < 0, zero at z = 31.9).
    assert is_stable_on(mean_design, MEAN_MODEL)
    unstable = [m for m in THESIS_MODELS if not is_stable_on(mean_design, m.theta)]
    print(f"\nmean design unstable on: {[(m.subject, str(m.exercise), m.level) for m in unstable]}")
    assert [(m.subject, m.exercise, m.level) for m in unstable] == [("S1", "rowing", 1)]
    assert not is_stable_on(mean_design, (math.nan, 0.0, 1.0, 1.0))


def test_is_stable_on_agrees_with_the_full_loop_checks(mean_design: HinfDesign) -> None:
    # reference: loop_checks(...).stable, the full analysis (python-control's margins
    # included); is_stable_on computes the closed-loop poles only
    rng = np.random.default_rng(5)
    verdicts = []
    for _ in range(200):
        theta = np.asarray(MEAN_MODEL) * rng.uniform(0.2, 1.8, 4)
        ref = loop_checks(tuple(theta), mean_design).stable
        assert is_stable_on(mean_design, theta) == ref, theta
        verdicts.append(ref)
    assert any(verdicts) and not all(verdicts)  # both kinds of model were drawn


def test_loop_checks_on_unstable_loop_reports_inf() -> None:
    c = loop_checks(MEAN_MODEL, ([50.0], [1.0]))  # far too much gain
    assert not c.stable
    assert c.max_pole_radius > 1
    assert math.isinf(c.settling_s) and math.isinf(c.overshoot_pct)
    assert math.isnan(c.steady_state_error)


# ------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "theta",
    [
        (-0.9698, 0.1119, 0.0, 0.0),  # b1 = b2 = 0: no gain
        (-0.9698, 0.1119, math.nan, -1.4981),  # NaN
        (-3.0, 5.0, 9.1, -1.5),  # unstable nonsense (poles of radius sqrt(5))
        (-0.9698, 0.1119, -9.1032, 1.4981),  # negative static gain
        (-1.5, 0.5, 9.1, -1.5),  # pole at z = 1: infinite static gain
        (2.0, 1.0, 9.1, -1.5),  # double pole at z = -1
    ],
)
def test_bad_model_raises_design_error(theta: tuple[float, ...]) -> None:
    with pytest.raises(DesignError) as info:
        design_hinf(theta)
    # the pre-check says the same, without attempting a design
    assert design_model_problem(theta) == str(info.value)


def test_design_model_problem_passes_every_table_model() -> None:
    assert design_model_problem(MEAN_MODEL) is None
    for m in THESIS_MODELS:
        assert design_model_problem((m.a1, m.a2, m.b1, m.b2)) is None, m
    assert "shape (4,)" in str(design_model_problem((1.0, 2.0)))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"ts": 0.0},
        {"ts": -10.0},
        {"ts": math.nan},
        {"theta": (1.0, 2.0, 3.0)},
        {"theta": "abcd"},
        {"gamma_backoff": -0.1},
        {"gamma_backoff": 2.0},
        {"deadline_s": 0.0},
        {"weights": "thesis"},
    ],
)
def test_bad_arguments_raise_invalid_input(kwargs: dict[str, Any]) -> None:
    args: dict[str, Any] = {"theta": MEAN_MODEL, **kwargs}
    with pytest.raises(InvalidInputError):
        design_hinf(**args)


def test_bad_weights_raise_invalid_input() -> None:
    with pytest.raises(InvalidInputError, match="stable"):
        HinfWeights(w1_den=(1.0, -0.1))
    with pytest.raises(InvalidInputError, match="proper"):
        HinfWeights(w2_num=(1.0, 0.0, 1.0))
    with pytest.raises(InvalidInputError):
        HinfWeights(w3_num=(0.0,))


def test_constant_weight_is_built_as_a_system() -> None:
    # expected: docs/thesis.md, "Library facts": scalar weights as plain floats raise TypeError
    # in control 0.10.2; a constant weight given as (c,)/(1,) is built as a system.
    w = HinfWeights(w3_num=(0.5,), w3_den=(1.0,))
    d = design_hinf(MEAN_MODEL, weights=w)
    assert d.checks.stable


def test_loop_checks_bad_arguments() -> None:
    with pytest.raises(InvalidInputError):
        loop_checks((1.0, 2.0), THESIS_EQ18)
    with pytest.raises(InvalidInputError):
        loop_checks((math.nan, 0.0, 1.0, 1.0), THESIS_EQ18)
    with pytest.raises(InvalidInputError, match="proper"):
        loop_checks(MEAN_MODEL, ([1.0, 2.0, 3.0], [1.0, 0.5]))
    with pytest.raises(InvalidInputError):
        loop_checks(MEAN_MODEL, THESIS_EQ18, ts=0.0)


def test_closed_loop_poles_by_hand_and_against_python_control() -> None:
    # by hand: y[k] = 0.5 y[k-1] + u[k-1] under u = 0.3 e has the pole 0.5 - 0.3; written
    # as an ARX(2,2) model (a2 = b2 = 0) the loop keeps a second pole at z = 0
    np.testing.assert_allclose(
        closed_loop_poles((-0.5, 0.0, 1.0, 0.0), [0.3], [1.0]), [0.2, 0.0], atol=1e-12
    )
    # reference: python-control's feedback of the mean model and the thesis's Eq18 law
    import control

    a1, a2, b1, b2 = MEAN_MODEL
    g = control.tf([b1, b2], [1.0, a1, a2], TS)
    k = control.tf(THESIS_EQ18[0], THESIS_EQ18[1], TS)
    ref = np.sort_complex(control.poles(control.feedback(g * k, 1)))
    ours = np.sort_complex(closed_loop_poles(MEAN_MODEL, THESIS_EQ18[0], THESIS_EQ18[1]))
    np.testing.assert_allclose(ours, ref, atol=1e-8)
