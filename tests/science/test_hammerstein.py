"""Tests of the multi-input Hammerstein model: nonlinearities, simulation, streaming, fitting.

References used as the independent truth are named next to each assertion: hand
calculations from the formulas of the MATLAB ``sigmoidnet`` / ``pwlinear`` documentation,
``numpy.interp``, ``scipy.signal.ss2tf``, a plain difference-equation loop, and a known
system that the fit must recover.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.signal import ss2tf

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hammerstein import (
    HammersteinModel,
    LinearBlock,
    PiecewiseLinear,
    SigmoidNet,
)
from cardiopace.science.hammerstein_fit import HammersteinStructure, fit_hammerstein
from cardiopace.science.metrics import quality_of_fit
from cardiopace.science.vo2_presets import vo2_preset

# ---- a known 3-input system (one sigmoid, two pwlinear; linear orders as the VO2 presets:
# nb = (3, 3, 1), nf = (4, 3, 3), nk = (2, 1, 3)) -----------------------------------------

TRUE = HammersteinModel(
    nonlinearities=(
        SigmoidNet(0.75, 0.1, (12.0, 8.0), (-2.0, 3.0), (0.3, 0.2), 0.05),
        PiecewiseLinear((2.0, 8.0, 14.0), (0.0, 0.3, 0.4)),
        PiecewiseLinear((0.1, 0.25, 0.45), (0.0, 0.05, 0.25)),
    ),
    blocks=(
        LinearBlock(
            (0.0, 0.0, 1.0, -0.5, 0.2), tuple(np.poly([0.8, 0.5 + 0.3j, 0.5 - 0.3j, 0.2]).real)
        ),
        LinearBlock((0.0, 1.0, 0.3, -0.2), tuple(np.poly([0.7, 0.4 + 0.2j, 0.4 - 0.2j]).real)),
        LinearBlock((0.0, 0.0, 0.0, 1.0), tuple(np.poly([0.5, 0.3, -0.2]).real)),
    ),
    input_names=("er_hz", "d_resp", "d_pct_hrmax"),
)
STRUCTURE = HammersteinStructure(
    kinds=("sigmoid", "pwlinear", "pwlinear"),
    units=(2, 3, 3),
    nb=(3, 3, 1),
    nf=(4, 3, 3),
    nk=(2, 1, 3),
)
RANGES = ((0.3, 1.2), (0.0, 16.0), (0.0, 0.55))


def _aprbs(rng: np.random.Generator, n: int, lo: float, hi: float) -> NDArray[np.float64]:
    """PRBS-like input: a random binary switching sequence (hold 4-19 samples) whose two
    levels are redrawn in [lo, hi] at every switch (an amplitude-modulated PRBS), so the
    nonlinearity is excited over its whole range."""
    out = np.empty(n)
    k = 0
    while k < n:
        d = int(rng.integers(4, 20))
        out[k : k + d] = rng.uniform(lo, hi)
        k += d
    return out


def _experiments(
    rng: np.random.Generator, model: HammersteinModel, n_exp: int, n: int, noise: float
) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Experiments that start at rest in steady state; white output noise of SD
    ``noise * SD(y)``."""
    exps = []
    for _ in range(n_exp):
        u = np.column_stack([_aprbs(rng, n, lo, hi) for lo, hi in RANGES])
        y = model.simulate(u, initial=u[0])
        exps.append((u, y + rng.normal(0.0, noise * float(np.std(y)), n)))
    return exps


def _random_model(rng: np.random.Generator) -> HammersteinModel:
    def poly(n: int) -> tuple[float, ...]:
        r = rng.uniform(0.1, 0.9, n) * np.exp(1j * rng.uniform(0, np.pi, n))
        return tuple(np.real(np.poly(np.concatenate([r, np.conj(r)]))).tolist())

    return HammersteinModel(
        (
            SigmoidNet(0.5, 0.3, (5.0, -3.0, 9.0), (0.1, 1.0, -2.0), (0.4, -0.2, 0.1), 0.2),
            PiecewiseLinear((-1.0, 0.0, 2.0, 3.0), (0.5, 0.0, 1.0, -1.0)),
            PiecewiseLinear((0.0, 1.0), (1.0, 3.0)),
        ),
        (
            LinearBlock((0.0, *rng.normal(size=3)), poly(2)),
            LinearBlock(tuple(rng.normal(size=2)), poly(1)),
            LinearBlock((0.0, 0.0, 1.5), poly(3)),
        ),
        ("a", "b", "c"),
    )


# ---- nonlinearities ----------------------------------------------------------------------


def test_sigmoidnet_matches_hand_formula() -> None:
    f = SigmoidNet(0.5, 2.0, (3.0, -1.0), (0.5, 0.2), (1.5, -0.7), 0.1)
    x = 1.25
    # expected: MATLAB sigmoidnet formula written out by hand
    dx = x - 0.5
    hand = (
        dx * 2.0
        + 1.5 / (1 + math.exp(-(dx * 3.0 + 0.5)))
        - 0.7 / (1 + math.exp(-(dx * -1.0 + 0.2)))
        + 0.1
    )
    assert float(f(x)) == pytest.approx(hand, abs=1e-14)
    assert f(np.zeros((2, 3))).shape == (2, 3)


def test_pwlinear_interpolates_and_extrapolates_with_end_segments() -> None:
    f = PiecewiseLinear((0.0, 1.0, 3.0), (1.0, 2.0, 0.0))
    inside = np.linspace(0.0, 3.0, 31)
    # expected: numpy.interp inside the breakpoints
    np.testing.assert_allclose(f(inside), np.interp(inside, f.x, f.y), atol=1e-14)
    # expected by hand: slopes 1 (left segment) and -1 (right segment)
    assert float(f(-2.0)) == pytest.approx(-1.0)
    assert float(f(5.0)) == pytest.approx(-2.0)


@pytest.mark.parametrize(
    "f",
    [
        SigmoidNet(0.5, 2.0, (3.0, -1.0, 20.0), (0.5, 0.2, -3.0), (1.5, -0.7, 0.2), 0.1),
        PiecewiseLinear((0.0, 1.0, 3.0), (1.0, 2.0, 0.0)),
    ],
)
def test_derivative_matches_central_difference(f: SigmoidNet | PiecewiseLinear) -> None:
    x = np.array([-1.3, 0.37, 0.61, 1.9, 2.45, 4.2])  # no breakpoint within h of these
    h = 1e-6
    # expected: central finite difference of the function itself
    fd = (f(x + h) - f(x - h)) / (2 * h)
    np.testing.assert_allclose(f.derivative(x), fd, rtol=1e-6, atol=1e-7)


# ---- linear blocks -----------------------------------------------------------------------


def test_dc_gain_and_state_space_transfer_function() -> None:
    blk = LinearBlock((0.0, 0.5, -0.2, 0.1), (1.0, -0.9, 0.2))
    # expected by hand: B(1)/F(1) = 0.4 / 0.3
    assert blk.dc_gain() == pytest.approx(0.4 / 0.3, rel=1e-14)
    assert blk.nk == 1
    a, b, c, d = blk.state_space()
    num, den = ss2tf(a, b[:, None], c[None, :], np.array([[d]]))
    # expected: scipy's ss2tf gives back B and F (padded to the state dimension)
    np.testing.assert_allclose(num[0], [0.0, 0.5, -0.2, 0.1], atol=1e-12)
    np.testing.assert_allclose(den, [1.0, -0.9, 0.2, 0.0], atol=1e-12)


def test_simulate_matches_difference_equation_loop() -> None:
    rng = np.random.default_rng(3)
    m = _random_model(rng)
    u = rng.normal(size=(60, 3))
    w = m.nonlinear_outputs(u)
    ref = np.zeros(60)
    # expected: F(q) y_i = B(q) w_i evaluated by a plain loop, zero initial conditions
    for i, blk in enumerate(m.blocks):
        yi = np.zeros(60)
        for t in range(60):
            acc = sum(bk * w[t - k, i] for k, bk in enumerate(blk.b) if t - k >= 0)
            acc -= sum(fk * yi[t - k] for k, fk in enumerate(blk.f) if k and t - k >= 0)
            yi[t] = acc
        ref += yi
    np.testing.assert_allclose(m.simulate(u), ref, rtol=1e-10, atol=1e-12)


def test_steady_initial_state_holds_under_constant_input() -> None:
    m = TRUE
    u0 = np.array([0.9, 7.0, 0.3])
    y = m.simulate(np.tile(u0, (40, 1)), initial=u0)
    # expected by hand: sum_i G_i(1) f_i(u0_i)
    hand = sum(
        blk.dc_gain() * float(f(u0[i]))
        for i, (f, blk) in enumerate(zip(m.nonlinearities, m.blocks, strict=True))
    )
    np.testing.assert_allclose(y, hand, rtol=1e-12)
    assert m.steady_state(u0) == pytest.approx(hand, rel=1e-12)
    np.testing.assert_allclose(m.steady_state(np.tile(u0, (3, 1))), hand, rtol=1e-12)


# ---- streaming ---------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["random", "cycling", "rowing"])
@pytest.mark.parametrize("start", ["zero", "steady"])
def test_stream_equals_batch(which: str, start: str) -> None:
    rng = np.random.default_rng(7)
    if which == "random":
        m = _random_model(rng)
        u = rng.normal(size=(300, 3))
    else:
        m = vo2_preset(which)
        u = np.column_stack(
            [rng.uniform(0.3, 1.2, 300), rng.uniform(0, 20, 300), rng.uniform(0, 0.5, 300)]
        )
    u0 = None if start == "zero" else u[0] * 0.8
    y = m.simulate(u, initial=u0)
    s = m.stream(initial=u0)
    ys = np.array([s.step(row) for row in u])
    # expected: the batch simulation (lfilter / lfiltic), to 1e-9 absolute and relative
    np.testing.assert_allclose(ys, y, rtol=1e-9, atol=1e-9)
    assert s.n_steps == 300


def test_stream_state_restore_continues_identically() -> None:
    m = vo2_preset("cycling")
    rng = np.random.default_rng(2)
    u = np.column_stack([rng.uniform(0.5, 1, 50), rng.uniform(0, 9, 50), rng.uniform(0, 0.4, 50)])
    s1 = m.stream()
    for row in u[:20]:
        s1.step(row)
    s2 = m.stream()
    s2.set_states(s1.states)
    # expected: two streams in the same state give the same outputs
    assert [s1.step(r) for r in u[20:]] == [s2.step(r) for r in u[20:]]


# ---- bad input ---------------------------------------------------------------------------


def test_bad_input_raises_clear_errors() -> None:
    m = TRUE
    with pytest.raises(InvalidInputError, match=r"shape \(N, 3\)"):
        m.simulate(np.zeros((10, 2)))
    with pytest.raises(InvalidInputError, match="finite"):
        m.simulate(np.array([[0.5, 1.0, np.nan]] * 5))
    with pytest.raises(InvalidInputError, match=r"shape \(3,\)"):
        m.stream().step([1.0, 2.0])
    with pytest.raises(InvalidInputError, match="monic"):
        LinearBlock((0.0, 1.0), (2.0, -0.5))
    with pytest.raises(InvalidInputError, match="strictly increasing"):
        PiecewiseLinear((0.0, 2.0, 1.0), (0.0, 1.0, 2.0))
    with pytest.raises(InvalidInputError, match="one value per unit"):
        SigmoidNet(0.0, 1.0, (1.0, 2.0), (0.0,), (1.0, 1.0), 0.0)
    with pytest.raises(InvalidInputError, match="one entry per input"):
        HammersteinModel(m.nonlinearities, m.blocks[:2], m.input_names)
    u = np.zeros((50, 3))
    with pytest.raises(InvalidInputError, match="same length"):
        fit_hammerstein([(u, np.zeros(49))], STRUCTURE)
    with pytest.raises(InvalidInputError, match=r"\(u, y\)"):
        fit_hammerstein([(np.zeros(50), u)], STRUCTURE)
    with pytest.raises(InvalidInputError, match="finite"):
        fit_hammerstein([(u, np.full(50, np.inf))], STRUCTURE)
    with pytest.raises(InvalidInputError, match="'sigmoid' or 'pwlinear'"):
        HammersteinStructure(("tree",), (3,), (1,), (1,), (1,))
    with pytest.raises(InvalidInputError, match=r"units\[0\] of a pwlinear"):
        HammersteinStructure(("pwlinear",), (1,), (1,), (1,), (1,))


# ---- fitting -----------------------------------------------------------------------------


def test_fit_recovers_known_system_noise_free() -> None:
    rng = np.random.default_rng(1)
    fit_data = _experiments(rng, TRUE, 4, 750, 0.0)
    fresh = _experiments(rng, TRUE, 2, 750, 0.0)
    fit = fit_hammerstein(fit_data, STRUCTURE, input_names=TRUE.input_names)
    assert fit.success, fit.message
    assert fit.model.is_stable()
    # normalisation: the first free coefficient of every B_i is 1
    assert [blk.b[blk.nk] for blk in fit.model.blocks] == [1.0, 1.0, 1.0]
    # expected: the acceptance, >= 95 % simulation fit on fresh validation data
    val = [quality_of_fit(y, fit.model.simulate(u, initial=u[0])) for u, y in fresh]
    print("noise-free: fit data", fit.fit_pct, "validation", val)
    assert min(val) >= 95.0


def test_fit_recovers_known_system_with_output_noise() -> None:
    rng = np.random.default_rng(11)
    fit_data = _experiments(rng, TRUE, 4, 750, 0.10)
    fresh = _experiments(rng, TRUE, 2, 750, 0.10)
    fit = fit_hammerstein(fit_data, STRUCTURE, input_names=TRUE.input_names)
    assert fit.model.is_stable()
    # expected: the acceptance, >= 85 % on fresh noisy validation data (white output
    # noise at 10 % of the signal's SD; the noise alone caps the measure near 90 %)
    val = [quality_of_fit(y, fit.model.simulate(u, initial=u[0])) for u, y in fresh]
    print("10 % noise: fit data", fit.fit_pct, "validation", val)
    assert min(val) >= 85.0


@pytest.mark.parametrize("exercise", ["cycling", "rowing"])
def test_fit_started_at_the_truth_stays_there(exercise: str) -> None:
    """The rowing preset's B1 does not start with 1: the renormalisation must keep the
    input-output map, so a start at the data-generating model is already optimal."""
    m = vo2_preset(exercise)
    rng = np.random.default_rng(5)
    ranges = ((0.3, 1.2), (0.0, 20.0), (0.0, 0.5))
    exps = []
    for _ in range(2):
        u = np.column_stack([_aprbs(rng, 300, lo, hi) for lo, hi in ranges])
        exps.append((u, m.simulate(u, initial=u[0])))
    s = HammersteinStructure(
        ("sigmoid", "pwlinear", "pwlinear"), (4, 3, 3), (3, 3, 1), (4, 3, 3), (2, 1, 3)
    )
    fit = fit_hammerstein(exps, s, init=m, max_nfev=20)
    # expected: the generating model itself (zero residual): fit ~100 % from the start
    assert min(fit.init_fit_pct) > 100.0 - 1e-6
    assert min(fit.fit_pct) > 100.0 - 1e-6


def test_fit_is_deterministic() -> None:
    rng = np.random.default_rng(4)
    exps = _experiments(rng, TRUE, 2, 200, 0.05)
    a = fit_hammerstein(exps, STRUCTURE, max_nfev=15, n_starts=2, seed=3)
    b = fit_hammerstein(exps, STRUCTURE, max_nfev=15, n_starts=2, seed=3)
    assert a.model == b.model
    assert a.cost == b.cost


def test_the_stall_rule_stops_a_start_that_no_longer_improves() -> None:
    # 20 % output noise: a flat valley, where the solver's own ftol comes late
    rng = np.random.default_rng(4)
    exps = _experiments(rng, TRUE, 3, 200, 0.2)
    full = fit_hammerstein(exps, STRUCTURE, max_nfev=400, stall_iters=0)
    early = fit_hammerstein(exps, STRUCTURE, max_nfev=400)
    # the rule stops before the solver's budget, as converged, at a cost within 1 % of
    # where the solver alone goes on to (the rule's 0.1 % per 25 iterations, compounded)
    assert early.nfev < full.nfev
    assert early.success and "stall rule" in early.message
    assert early.cost <= full.cost * 1.01
    assert early.cost < 0.5 * sum(float(np.sum(y**2)) for _, y in exps)  # it did fit


def test_the_time_budget_returns_the_best_iterate_so_far() -> None:
    rng = np.random.default_rng(4)
    exps = _experiments(rng, TRUE, 2, 200, 0.05)
    fit = fit_hammerstein(exps, STRUCTURE, n_starts=3, should_stop=lambda: True)
    assert not fit.success and "time budget" in fit.message
    assert fit.nfev <= 10  # stopped at its first iteration (a few trial steps)
    assert min(fit.fit_pct) >= min(fit.init_fit_pct) - 1e-9  # never worse than the start
    with pytest.raises(InvalidInputError, match="should_stop"):
        fit_hammerstein(exps, STRUCTURE, should_stop=1.0)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="stall_iters"):
        fit_hammerstein(exps, STRUCTURE, stall_iters=-1)
