"""Tests of cardiopace.science.identify.

References: data simulated from known models (the true parameters, order and static gain
are the reference); scipy.signal.lfilter as the independent simulator of the ARX
subject (equation-error noise, so ARX is the true structure and least squares is
consistent); the thesis preset as the Hammerstein reference.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from cardiopace.science.errors import IdentificationError, InvalidInputError
from cardiopace.science.hammerstein import HammersteinModel, LinearBlock
from cardiopace.science.identify import (
    PersonalHrModel,
    PersonalModelError,
    PersonalVo2Model,
    identify_hr,
    identify_vo2,
    split_bouts,
)
from cardiopace.science.prbs import prbs_signal
from cardiopace.science.vo2_presets import vo2_preset

# A subject with a clearly non-zero a2 (thesis Table "2nd-order LTI model", S2 cycling
# 48 /min, rounded): poles 0.87 and 0.23.
TRUE = (-1.1084, 0.1821, 0.7262, 2.1152)
TRUE_GAIN = (TRUE[2] + TRUE[3]) / (1 + TRUE[0] + TRUE[1])  # 38.95 bpm/Hz
HR_REST = 70.0


def _session(seed: int, sd: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Applied ER u (rest then cycling PRBS) and ΔHR from A y = B u + e."""
    u = np.concatenate([np.zeros(30), prbs_signal("cycling")])
    e = np.random.default_rng(seed).normal(0.0, sd, u.size)
    a = [1.0, TRUE[0], TRUE[1]]
    y = lfilter([0.0, TRUE[2], TRUE[3]], a, u) + lfilter([1.0], a, e)
    return u, y


def test_recovers_a_known_arx22_subject() -> None:
    u, y = _session(seed=0)
    m = identify_hr(u, y + HR_REST, HR_REST, er_timing="period_starting")
    sd = np.array(m.param_sd)
    # tolerance: 4 standard errors of the LS fit (its own reported uncertainty)
    assert np.all(np.abs(np.array(m.theta) - TRUE) < 4 * sd), (m.theta, sd)
    # the static gain is far better determined than the single coefficients: 3 %
    assert m.static_gain == pytest.approx(TRUE_GAIN, rel=0.03)
    assert m.n_bouts == 1
    assert m.fit_pct > 80.0
    assert len(m.aic_table) == 16  # na, nb in 1..4


def test_aic_picks_22_or_a_justified_neighbour() -> None:
    # Over 12 noise realisations: (2,2) is the most frequent pick, and the true order is
    # not strongly rejected (its AIC within 6 of the best; Burnham and Anderson 2002:
    # a difference under 4-7 is not strong evidence against a model) in at least 10.
    # With white equation error and 15 alternative orders, a strong rejection of the
    # true order is a rare event (LR statistic > 8-10 for 1-2 extra parameters).
    picks = []
    close = 0
    for seed in range(12):
        u, y = _session(seed)
        m = identify_hr(u, y + HR_REST, HR_REST, er_timing="period_starting")
        aic = {(na, nb): a for na, nb, a in m.aic_table}
        assert m.order_aic == min(aic.values())
        assert aic[m.order] == m.order_aic
        close += int(aic[(2, 2)] - m.order_aic < 6.0)
        picks.append(m.order)
    assert max(set(picks), key=picks.count) == (2, 2), picks
    assert close >= 10, picks


def test_period_ending_log_equals_period_starting_cues() -> None:
    u, y = _session(seed=1)
    # the session log: er[k] = cadence over the period ending at tick k = u[k-1]
    er_log = np.concatenate([[0.0], u[:-1]])
    a = identify_hr(er_log, y + HR_REST, HR_REST)
    # the same samples in the model's timing, minus the last (whose u is unknown there)
    b = identify_hr(u[:-1], y[:-1] + HR_REST, HR_REST, er_timing="period_starting")
    np.testing.assert_allclose(a.theta, b.theta, rtol=1e-10)


def test_nan_splits_into_bouts_instead_of_interpolating() -> None:
    u, y = _session(seed=2)
    hr = y + HR_REST
    hr_gap = hr.copy()
    hr_gap[100:104] = np.nan
    m = identify_hr(u, hr_gap, HR_REST, er_timing="period_starting")
    assert m.n_bouts == 2
    # reference: the two finite runs given to identify_hr as separate records cannot be
    # combined by it, so rebuild the joint LS by hand: rows of both runs, no row across
    # the gap
    rows, targets = [], []
    for lo, hi in ((0, 100), (104, u.size)):
        yy, uu = y[lo:hi], u[lo:hi]
        for t in range(2, yy.size):
            rows.append([-yy[t - 1], -yy[t - 2], uu[t - 1], uu[t - 2]])
            targets.append(yy[t])
    theta = np.linalg.lstsq(np.array(rows), np.array(targets), rcond=None)[0]
    np.testing.assert_allclose(m.theta, theta, rtol=1e-9, atol=1e-9)
    assert m.n_samples == len(targets)
    # a gap in ER splits as well; a run shorter than 3 samples is dropped
    er_gap = u.copy()
    er_gap[[50, 52]] = np.nan
    assert identify_hr(er_gap, hr, HR_REST, er_timing="period_starting").n_bouts == 2
    assert len(split_bouts(np.array([1.0, np.nan, 1.0, 2.0, 3.0]))) == 1


def test_rejects_unstable_and_negative_gain_fits() -> None:
    rng = np.random.default_rng(3)
    u = np.concatenate([np.zeros(30), prbs_signal("cycling")])
    # negative gain: HR falls when ER rises
    y_neg = lfilter([0.0, -5.0, -2.0], [1.0, -0.8, 0.1], u) + rng.normal(0, 0.5, u.size)
    with pytest.raises(PersonalModelError, match="non-positive static gain"):
        identify_hr(u, y_neg + 120.0, 120.0, er_timing="period_starting")
    # unstable: a pole at 1.05 (ΔHR grows without bound)
    y_unst = lfilter([0.0, 1.0, 0.0], [1.0, -1.15, 0.105], u) + rng.normal(0, 0.1, u.size)
    hr = y_unst + 70.0
    with pytest.raises(PersonalModelError, match="unstable"):
        identify_hr(u, hr, 70.0, er_timing="period_starting")
    # PersonalModelError is an IdentificationError
    assert issubclass(PersonalModelError, IdentificationError)


def test_input_errors() -> None:
    u, y = _session(seed=4)
    with pytest.raises(InvalidInputError, match="same length"):
        identify_hr(u[:-1], y + HR_REST, HR_REST)
    with pytest.raises(InvalidInputError, match="hr_rest"):
        identify_hr(u, y + HR_REST, 0.0)
    with pytest.raises(InvalidInputError, match="max_order"):
        identify_hr(u, y + HR_REST, HR_REST, max_order=9)
    with pytest.raises(InvalidInputError, match="er must be >= 0"):
        identify_hr(-u - 0.1, y + HR_REST, HR_REST)
    with pytest.raises(InvalidInputError, match="er_timing"):
        identify_hr(u, y + HR_REST, HR_REST, er_timing="late")  # type: ignore[arg-type]
    with pytest.raises(PersonalModelError, match="no run"):
        identify_hr([1.0, np.nan, 1.0], [80.0, 81.0, np.nan], HR_REST)
    with pytest.raises(PersonalModelError, match="could not be fitted"):
        identify_hr(np.full(50, 1.0), np.full(50, 100.0), HR_REST)  # constant ER


def test_hr_model_round_trips_through_json() -> None:
    u, y = _session(seed=5)
    m = identify_hr(u, y + HR_REST, HR_REST, er_timing="period_starting")
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    back = PersonalHrModel.from_dict(d)
    assert back == m
    assert d["static_gain"] == pytest.approx(m.static_gain)
    assert back.arx_model().theta.tolist() == list(m.theta)
    with pytest.raises(InvalidInputError, match="kind"):
        PersonalHrModel.from_dict({**d, "kind": "other"})
    with pytest.raises(InvalidInputError, match="not a valid"):
        PersonalHrModel.from_dict({k: v for k, v in d.items() if k != "theta"})


def _vo2_data(seed: int) -> tuple[np.ndarray, HammersteinModel]:
    pre = vo2_preset("cycling")
    b0 = pre.blocks[0]
    # the "subject": the preset with its ER path 30 % stronger
    truth = HammersteinModel(
        pre.nonlinearities,
        (LinearBlock(tuple(1.3 * v for v in b0.b), b0.f), *pre.blocks[1:]),
        pre.input_names,
        pre.ts,
    )
    rng = np.random.default_rng(seed)
    er = np.concatenate([np.full(30, 0.8), prbs_signal("cycling")])
    resp = lfilter([0.2], [1.0, -0.8], (er - 0.8) * 40.0) + 8.0 + rng.normal(0, 0.5, er.size)
    hrp = lfilter([0.15], [1.0, -0.85], er - 0.8) + 0.2 + rng.normal(0, 0.005, er.size)
    return np.column_stack([er, resp, hrp]), truth


def test_identify_vo2_improves_on_the_preset() -> None:
    u, truth = _vo2_data(seed=0)
    rng = np.random.default_rng(1)
    y = truth.simulate(u, initial=u[0]) + rng.normal(0.0, 0.003, u.shape[0])
    m = identify_vo2(u, y, exercise="cycling", max_nfev=200)
    # reference: the true model's own fit on the noisy data bounds what a fit can reach
    assert m.fit_pct[0] > 90.0
    assert m.fit_pct[0] > m.init_fit_pct[0] + 50.0
    assert m.model.input_names == ("er_hz", "d_resp", "d_pct_hrmax")
    # the preset's structure is kept
    pre = vo2_preset("cycling")
    assert [len(b.f) for b in m.model.blocks] == [len(b.f) for b in pre.blocks]
    assert [b.nk for b in m.model.blocks] == [b.nk for b in pre.blocks]
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    back = PersonalVo2Model.from_dict(d)
    np.testing.assert_allclose(back.model.simulate(u), m.model.simulate(u), atol=1e-12)
    assert back.fit_pct == m.fit_pct


def test_identify_vo2_errors_and_bouts() -> None:
    u, truth = _vo2_data(seed=2)
    y = truth.simulate(u, initial=u[0])
    with pytest.raises(InvalidInputError, match="cycling"):
        identify_vo2(u, y, exercise="walking")
    with pytest.raises(InvalidInputError, match="shape"):
        identify_vo2(u[:, :2], y, exercise="cycling")
    with pytest.raises(InvalidInputError, match="one value per row"):
        identify_vo2(u, y[:-1], exercise="cycling")
    with pytest.raises(PersonalModelError, match="no run"):
        identify_vo2(u[:5], y[:5], exercise="cycling")
    y_gap = y.copy()
    y_gap[60] = np.nan
    m = identify_vo2(u, y_gap, exercise="cycling", max_nfev=50)
    assert m.n_bouts == 2
    assert m.n_samples == u.shape[0] - 1
    assert len(m.fit_pct) == 2
    assert all(math.isfinite(v) for v in m.fit_pct)
