"""Tests of the VO2 virtual subject and benchmark (cardiopace.sim.vo2, cardiopace.bench.vo2).

References: the subject's own definition (true VO2 = the preset on the true inputs, checked
against HammersteinModel.simulate), and the comparison the issue asks for: model-based
control against SBF on the same seeded subjects.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cardiopace.bench.vo2 import run_vo2_bench, summarise_vo2_bench
from cardiopace.science.vo2 import vo2_from_fraction, vo2_inputs
from cardiopace.science.vo2_presets import vo2_preset
from cardiopace.sim.vo2 import Vo2Subject, draw_vo2_subject, run_vo2, settle_time


def test_true_vo2_is_the_preset_on_true_inputs() -> None:
    params, hr_sub = draw_vo2_subject("cycling", 2)
    params = type(params)(
        **{
            **{f: getattr(params, f) for f in params.__slots__},
            "vo2_noise_sd": 0.0,
            "offset_frac": 0.0,
        }
    )
    subj = Vo2Subject(hr_sub, params, vo2_preset("cycling"), seed=2)
    subj.reset(2)
    rows, vo2 = [], []
    for k in range(40):
        er = 0.0 if k < 5 else 0.9
        for _ in range(10):
            subj.step(er, 1.0)
        rows.append((subj.true_hr, er, subj.true_resp))
        vo2.append(subj.true_vo2)
    b = subj.true_baseline
    u = vo2_inputs(
        b, hr=[r[0] for r in rows], er_hz=[r[1] for r in rows], resp=[r[2] for r in rows]
    )
    ref = vo2_from_fraction(b, vo2_preset("cycling").simulate(u, initial=[0, 0, 0]))
    np.testing.assert_allclose(vo2, ref, atol=1e-9)
    # RespR rises towards rest + gain * ER (first order)
    assert subj.true_resp == pytest.approx(params.resp_rest + params.resp_gain * 0.9, rel=0.01)


def test_settle_time_definition() -> None:
    t = np.arange(1, 31) * 10.0
    y = np.full(30, 20.0)
    y[:5] = 10.0
    y[8] = 25.0  # one excursion resets the 60-s hold
    assert settle_time(t, y, 20.0) == 100.0
    assert math.isinf(settle_time(t, np.full(30, 10.0), 20.0))


def test_run_vo2_structure_and_band() -> None:
    r = run_vo2("vo2-control", "rowing", 1)
    assert r.t.size == 120
    assert 0.27 <= r.er_min_hz <= r.er_max_hz <= 0.666
    s = r.summary()
    for key in ("rmse_high", "rmse_low", "rmse_true_high", "rmse_true_low", "ts_s", "thl_s"):
        assert key in s
    # the estimator sees only measurements: its estimate differs from the true VO2
    assert not np.allclose(r.vo2_est, r.vo2_true)


@pytest.mark.slow
def test_model_based_beats_sbf_on_the_same_subjects() -> None:
    rows = run_vo2_bench(seeds=(0, 1, 2, 3, 4))
    summary = {(s["exercise"], s["protocol"]): s for s in summarise_vo2_bench(rows)}

    def mean_ts(ex: str, proto: str) -> float:
        # a steady state never reached counts as the whole phase (600 s)
        v = [
            r.ts_s if math.isfinite(r.ts_s) else 600.0
            for r in rows
            if r.exercise == ex and r.protocol == proto
        ]
        return float(np.mean(v))

    for ex in ("cycling", "rowing"):
        mb, sbf = summary[(ex, "vo2-control")], summary[(ex, "vo2-sbf")]
        assert mb["rmse_high"] < sbf["rmse_high"]
        assert mb["rmse_low"] < sbf["rmse_low"]
        assert mb["rmse_true_high"] < sbf["rmse_true_high"]
    assert mean_ts("cycling", "vo2-control") < mean_ts("cycling", "vo2-sbf")
