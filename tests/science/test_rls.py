"""Tests of cardiopace.science.rls.

References: batch least squares (numpy lstsq) for the R1 = 0 limit; the known
parameters of simulated data for tracking.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cardiopace.science.arx import ArxModel, simulate
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import MEAN_MODEL, SD_MODEL
from cardiopace.science.rls import RlsConfig, rls_init, rls_run, rls_update

MEAN = ArxModel(MEAN_MODEL[:2], MEAN_MODEL[2:])


def _prbs(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.repeat(rng.choice([0.8, 1.2], n // 3 + 1), 3)[:n]


def test_default_initialisation_is_the_thesis_table() -> None:
    # expected: thesis Table "KF Initialisation": theta(0) = mean model; P(0) from the SDs
    s = rls_init()
    np.testing.assert_array_equal(s.theta, MEAN_MODEL)
    np.testing.assert_allclose(np.diag(s.p), np.square(SD_MODEL))
    np.testing.assert_allclose(np.diag(rls_init(p0="as_printed").p), SD_MODEL)
    cfg = RlsConfig()
    np.testing.assert_array_equal(np.diag(cfg.r1), [2e-6] * 4)
    assert cfg.r2 == 1.0


def test_equals_batch_ls_when_r1_is_zero_and_p0_is_large() -> None:
    # reference: numpy least squares on the same regressors; with P(0) = 1e8 I the prior
    # weighs ~1e-8 against the data, so the two agree to ~1e-6
    rng = np.random.default_rng(0)
    u = _prbs(300, rng)
    y = simulate(MEAN, u) + rng.normal(0, 1.0, u.size)
    cfg = RlsConfig(r1=np.zeros((4, 4)), r2=1.0, min_phi_norm=0.0)
    st0 = rls_init(theta0=np.zeros(4), p0=np.full(4, 1e8))
    final, _ = rls_run(y, u, st0, cfg)
    phi = np.column_stack(
        [-np.r_[0, y[:-1]], -np.r_[0, 0, y[:-2]], np.r_[0, u[:-1]], np.r_[0, 0, u[:-2]]]
    )
    ref = np.linalg.lstsq(phi, y, rcond=None)[0]
    np.testing.assert_allclose(final.theta, ref, rtol=1e-5, atol=1e-5)


def test_tracks_a_parameter_step() -> None:
    # the gain changes half-way (b1: 9.1 -> 15); the random-walk filter follows it
    rng = np.random.default_rng(1)
    n = 600
    u = _prbs(n, rng)
    second = ArxModel(MEAN.a, (15.0, -1.5))
    y1 = simulate(MEAN, u[: n // 2])
    y2 = simulate(second, u, y_init=y1)[n // 2 :]
    y = np.concatenate([y1, y2]) + rng.normal(0, 0.3, n)
    cfg = RlsConfig(r1=np.diag([1e-5, 1e-5, 1e-2, 1e-2]), r2=0.09)
    _, thetas = rls_run(y, u, rls_init(), cfg)
    before = thetas[n // 2 - 1]
    after = thetas[-1]
    assert before[2] == pytest.approx(9.1032, abs=1.0)
    assert after[2] == pytest.approx(15.0, abs=1.0)
    # steady-state gain, which the controller cares about, within 5 %
    g_after = (after[2] + after[3]) / (1 + after[0] + after[1])
    assert g_after == pytest.approx(13.5 / (1 - 0.9698 + 0.1119), rel=0.05)


def test_forgetting_variant_tracks_and_bounds_p() -> None:
    rng = np.random.default_rng(2)
    n = 600
    u = _prbs(n, rng)
    second = ArxModel(MEAN.a, (15.0, -1.5))
    y1 = simulate(MEAN, u[: n // 2])
    y = np.concatenate([y1, simulate(second, u, y_init=y1)[n // 2 :]])
    cfg = RlsConfig(forgetting=0.95, p_trace_max=500.0)
    final, _ = rls_run(y, u, rls_init(), cfg)
    assert final.theta[2] == pytest.approx(15.0, abs=0.5)
    assert np.trace(final.p) <= 500.0 + 1e-9


def test_excitation_guard_holds_theta_at_rest() -> None:
    cfg = RlsConfig(forgetting=0.9)
    s = rls_init()
    for _ in range(100):
        step = rls_update(s, np.zeros(4), 0.3, cfg)  # at rest: no ER, no ΔHR
        assert not step.updated
        s = step.state
    np.testing.assert_array_equal(s.theta, MEAN_MODEL)
    # no covariance wind-up: P unchanged under forgetting while nothing is learnt
    np.testing.assert_array_equal(s.p, rls_init().p)
    assert s.n_held == 100


def test_excitation_guard_holds_theta_on_noisy_rest() -> None:
    # At rest (ER = 0) with 1 bpm of HR noise the regressor is not small (|φ| ~ 1.4), but
    # it carries no information on the HR response to ER: the guard on the input part of
    # φ must hold θ, so the static gain stays at the mean model's 53.5 bpm/Hz.
    rng = np.random.default_rng(3)
    y = rng.normal(0.0, 1.0, 30)
    final, _ = rls_run(y, np.zeros(30), rls_init())
    np.testing.assert_array_equal(final.theta, MEAN_MODEL)
    assert final.n_held == 30
    # without the input guard the same data drag the gain far off (what the guard prevents)
    loose = RlsConfig(min_input_norm=0.0)
    drifted, _ = rls_run(y, np.zeros(30), rls_init(), loose)
    gain = (drifted.theta[2] + drifted.theta[3]) / (1 + drifted.theta[0] + drifted.theta[1])
    assert abs(gain - 53.5) > 5.0


def test_states_and_configs_are_immutable_values() -> None:
    cfg = RlsConfig()
    with pytest.raises(ValueError, match="read-only"):
        cfg.r1[0, 0] = 1.0
    s0 = rls_init()
    s1 = rls_update(s0, np.zeros(4), 0.0).state  # held: must still be a separate array
    with pytest.raises(ValueError, match="read-only"):
        s1.theta[0] = 0.0
    np.testing.assert_array_equal(s0.theta, MEAN_MODEL)


@settings(max_examples=200, deadline=None)
@given(
    phis=st.lists(
        st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=4, max_size=4),
        min_size=1,
        max_size=40,
    ),
    ys=st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=40, max_size=40),
)
def test_never_nan_and_p_stays_symmetric_psd(phis: list[list[float]], ys: list[float]) -> None:
    s = rls_init()
    for phi, y in zip(phis, ys, strict=False):
        s = rls_update(s, phi, y).state
        assert np.all(np.isfinite(s.theta)) and np.all(np.isfinite(s.p))
        np.testing.assert_array_equal(s.p, s.p.T)
        assert np.min(np.linalg.eigvalsh(s.p)) > -1e-9 * max(1.0, np.trace(s.p))


def test_errors() -> None:
    with pytest.raises(InvalidInputError, match="phi must have 4"):
        rls_update(rls_init(), [1.0, 2.0], 0.0)
    with pytest.raises(InvalidInputError, match="y must be finite"):
        rls_update(rls_init(), [1.0, 2.0, 3.0, 4.0], float("nan"))
    with pytest.raises(InvalidInputError, match="forgetting"):
        RlsConfig(forgetting=1.5)
    with pytest.raises(InvalidInputError, match="r2"):
        RlsConfig(r2=0.0)
    with pytest.raises(InvalidInputError, match="positive definite"):
        rls_init(p0=[1.0, -1.0, 1.0, 1.0])
