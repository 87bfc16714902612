"""Tests of cardiopace.sim.personal and cardiopace.bench.personal (the personal-model start).

References: each virtual subject's true ARX parameters (``ArxSubject.theta``) are the
independent reference of the identified static gain; the thesis mean model's gain is
53.5 bpm/Hz (``docs/thesis.md``).
"""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.bench.personal import run_personal_bench, summarise_personal
from cardiopace.science.controllers import ControlContext
from cardiopace.science.prbs import prbs_signal
from cardiopace.science.presets import MEAN_MODEL
from cardiopace.sim.cohort import sample_cohort, static_gain
from cardiopace.sim.personal import StartFromTheta, identification_record


def test_identification_record_layout() -> None:
    subj = sample_cohort(1, seed=3, noise=True)[0]
    er, hr, hr_rest = identification_record(subj, "cycling", seed=1)
    n = 30 + prbs_signal("cycling").size + 1  # rest ticks, PRBS ticks, the initial sample
    assert er.shape == hr.shape == (n,)
    assert np.all(er[:31] == 0.0)  # resting
    # ER_est over the PRBS follows the two levels (0.8, 1.0 Hz) within the human's wander
    assert float(np.min(er[40:])) > 0.7 and float(np.max(er[40:])) < 1.1
    assert abs(hr_rest - subj.hr_rest) < 1.0  # the rest mean of a 1-bpm-noise measurement


def test_start_from_theta_sets_the_rls_start() -> None:
    theta = (-0.9, 0.1, 10.0, 0.5)
    ctrl = StartFromTheta(theta)
    ctrl.reset(ControlContext((0.36, 1.4), 70.0))
    assert ctrl.theta == pytest.approx(theta)
    assert ctrl.design is not None and tuple(ctrl.design.theta) == pytest.approx(theta)
    with pytest.raises(ValueError, match="theta0"):
        StartFromTheta((1.0, 2.0))


def test_personal_bench_structure_and_gain_property() -> None:
    rows = run_personal_bench(n_subjects=3, seed=0, exercise="cycling")
    assert len(rows) == 3
    mean_gain = static_gain(MEAN_MODEL)
    for r in rows:
        assert r["identified"], r["error"]
        for start in ("mean", "personal"):
            assert set(r[start]) == {"rmse_first_bpm", "rmse_bpm", "rejected_designs"}
            assert 0.0 < r[start]["rmse_bpm"] < 30.0
            assert r[start]["rmse_first_bpm"] > 0.0
        true_gain = static_gain(tuple(r["true_theta"]))
        assert r["true_gain"] == pytest.approx(true_gain)
        assert r["mean_gain"] == pytest.approx(mean_gain)
        # the real property: the identified gain is closer to the subject's true gain
        # than the mean model's, and within 5 % of it
        assert abs(r["personal_gain"] - true_gain) < abs(mean_gain - true_gain)
        assert r["personal_gain"] == pytest.approx(true_gain, rel=0.05)
    s = summarise_personal(rows)
    assert s["n"] == 3 and s["identified"] == 3
    assert s["gain_abs_err_personal"] < s["gain_abs_err_mean"]
    assert set(s["mean_start"]) == {"rmse_first_bpm", "rmse_bpm"}
    assert 0 <= s["personal_better_first"] <= 3


def test_bench_argument_checks() -> None:
    with pytest.raises(ValueError, match="n_subjects"):
        run_personal_bench(n_subjects=0)
    with pytest.raises(ValueError, match="exercise"):
        run_personal_bench(n_subjects=1, exercise="swimming")
    with pytest.raises(ValueError, match="rows"):
        summarise_personal([])
