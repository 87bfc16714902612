"""Tests of cardiopace.science.arx.

References: data simulated from known models (the true parameters and order are the
reference); python-control's forced_response as an independent simulator; numpy
least squares on hand-built regressors for the multi-bout fit.
"""

from __future__ import annotations

import control as ct
import numpy as np
import pytest

from cardiopace.science.arx import ArxModel, fit_arx, fit_orders, predict, simulate
from cardiopace.science.errors import IdentificationError, InvalidInputError
from cardiopace.science.presets import MEAN_MODEL

MEAN = ArxModel(MEAN_MODEL[:2], MEAN_MODEL[2:])


def _prbs(n: int, rng: np.random.Generator, lo: float = 0.8, hi: float = 1.2) -> np.ndarray:
    # a random binary sequence held for 1-4 samples: persistently exciting of any order
    out = np.empty(n)
    i = 0
    while i < n:
        k = int(rng.integers(1, 5))
        out[i : i + k] = hi if rng.random() < 0.5 else lo
        i += k
    return out


def _noisy(model: ArxModel, u: np.ndarray, sd: float, rng: np.random.Generator) -> np.ndarray:
    # ARX noise model: A y = B u + e, so y = simulate(B u + e)/A; add e through the
    # equation error by simulating with an extra input channel
    e = rng.normal(0, sd, u.size)
    y = np.zeros(u.size)
    for t in range(u.size):
        acc = e[t]
        for i, ai in enumerate(model.a, 1):
            acc -= ai * (y[t - i] if t - i >= 0 else 0.0)
        for j, bj in enumerate(model.b):
            k = t - model.nk - j
            acc += bj * (u[k] if k >= 0 else 0.0)
        y[t] = acc
    return y


def test_simulate_matches_python_control() -> None:
    # independent reference: control.forced_response of G(z) = (b1 z + b2)/(z^2 + a1 z + a2)
    rng = np.random.default_rng(0)
    u = _prbs(120, rng)
    g = ct.tf([MEAN.b[0], MEAN.b[1]], [1.0, *MEAN.a], 10.0)
    ref = ct.forced_response(g, T=np.arange(u.size) * 10.0, U=u).outputs
    np.testing.assert_allclose(simulate(MEAN, u), ref, rtol=1e-10, atol=1e-10)


def test_simulate_with_initial_outputs_continues_the_recursion() -> None:
    rng = np.random.default_rng(1)
    u = _prbs(60, rng)
    full = simulate(MEAN, u)
    np.testing.assert_allclose(simulate(MEAN, u, y_init=full[:5]), full, atol=1e-10)


def test_recovers_known_parameters_noise_free_and_noisy() -> None:
    rng = np.random.default_rng(2)
    u = _prbs(400, rng)
    exact = fit_arx(simulate(MEAN, u), u, 2, 2)
    np.testing.assert_allclose(exact.model.theta, MEAN.theta, atol=1e-8)
    assert exact.fit_pct == pytest.approx(100.0, abs=1e-6)
    noisy = fit_arx(_noisy(MEAN, u, 1.0, rng), u, 2, 2)
    # within 4 standard errors of the truth (LS is unbiased for ARX noise)
    z = np.abs(noisy.model.theta - MEAN.theta) / noisy.param_sd
    assert np.all(z < 4), z


def test_aic_and_mdl_pick_the_true_order_on_long_noisy_records() -> None:
    rng = np.random.default_rng(3)
    third = ArxModel((-1.5, 0.7, -0.1), (2.0, 1.0, 0.5))
    for true, p in ((MEAN, 2), (third, 3)):
        wins_aic = wins_mdl = 0
        for _ in range(10):
            u = _prbs(2000, rng)
            y = _noisy(true, u, 0.5, rng)
            fits = fit_orders(y, u, orders=(1, 2, 3, 4, 5))
            wins_aic += min(fits, key=lambda f: f.aic).model.na == p
            wins_mdl += min(fits, key=lambda f: f.mdl).model.na == p
        # AIC over-fits now and then (it is not consistent); MDL is consistent
        assert wins_aic >= 7, (p, wins_aic)
        assert wins_mdl >= 9, (p, wins_mdl)


def test_several_bouts_use_only_rows_inside_each_bout() -> None:
    rng = np.random.default_rng(4)
    bouts_u = [_prbs(90, rng), _prbs(70, rng), _prbs(110, rng)]
    bouts_y = [_noisy(MEAN, u, 0.5, rng) for u in bouts_u]
    fit = fit_arx(bouts_y, bouts_u, 2, 2)
    # independent reference: regressors built by hand per bout, stacked, numpy lstsq
    rows, target = [], []
    for y, u in zip(bouts_y, bouts_u, strict=True):
        for t in range(2, y.size):
            rows.append([-y[t - 1], -y[t - 2], u[t - 1], u[t - 2]])
            target.append(y[t])
    ref = np.linalg.lstsq(np.array(rows), np.array(target), rcond=None)[0]
    np.testing.assert_allclose(fit.model.theta, ref, rtol=1e-10)
    assert fit.n == sum(y.size - 2 for y in bouts_y)


def test_r2_is_eq_req_and_mse_is_eq_mseeq() -> None:
    rng = np.random.default_rng(5)
    u = _prbs(200, rng)
    y = _noisy(MEAN, u, 1.0, rng)
    fit = fit_arx(y, u, 2, 2)
    yhat = predict(fit.model, y, u)[2:]
    resid = y[2:] - yhat
    n = resid.size
    # thesis Eq. "MSEeq": J_N = 1/(N-1) sum e^2; Eq. "Req": R^2 = 1 - J_N / (1/N sum y^2)
    assert fit.mse == pytest.approx(float(resid @ resid) / (n - 1))
    assert fit.r2 == pytest.approx(1 - fit.mse / float(np.mean(y[2:] ** 2)))


def test_predict_is_exact_on_noise_free_data() -> None:
    rng = np.random.default_rng(6)
    u = _prbs(50, rng)
    y = simulate(MEAN, u)
    np.testing.assert_allclose(predict(MEAN, y, u), y, atol=1e-10)


def test_model_properties() -> None:
    # expected: docs/thesis.md, mean model gain 53.5 bpm/Hz, poles 0.836 and 0.134
    assert MEAN.static_gain() == pytest.approx(53.52, abs=0.01)
    np.testing.assert_allclose(np.sort(MEAN.poles().real), [0.1339, 0.8359], atol=1e-4)


def test_errors() -> None:
    with pytest.raises(InvalidInputError, match="same length"):
        fit_arx([1.0, 2.0, 3.0], [1.0, 2.0], 1, 1)
    with pytest.raises(InvalidInputError, match="na must be"):
        fit_arx(np.zeros(20), np.zeros(20), -1, 1)
    with pytest.raises(InvalidInputError, match="finite"):
        fit_arx([1.0, float("nan"), 3.0, 4.0], [1.0, 2.0, 3.0, 4.0], 1, 1)
    with pytest.raises(IdentificationError, match="rows"):
        fit_arx([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], 2, 2)
    with pytest.raises(IdentificationError, match="exciting"):
        fit_arx(np.arange(50.0), np.ones(50), 2, 2)
