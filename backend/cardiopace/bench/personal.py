"""Benchmark: does starting the adaptive H∞ controller from a personal model help?

For each of a few seeded virtual subjects of :func:`cardiopace.sim.cohort.sample_cohort`
(with the benchmark's HR measurement noise):

1. **identification session**: 5 min rest at ER = 0 (HR_rest = mean of the measured rest
   HR), then the thesis's 20-bit PRBS (:func:`cardiopace.science.prbs.prbs_signal`,
   60-s bits between the exercise's two levels), cued to the human model of
   :mod:`cardiopace.sim.human` (reaction delay, lag, cadence wander, estimator error;
   :func:`cardiopace.sim.personal.identification_record`);
   logged per 10-s tick as the service logs it: the measured HR and ER_est (the cadence
   over the period ending at the tick);
2. :func:`cardiopace.science.identify.identify_hr` on that record;
3. the adaptive H∞ controller on the thesis profile (5 min rest, 100/115/100 bpm), human
   and noisy, twice: started from ``MEAN_MODEL`` (the thesis) and from the personal
   ARX(2,2) ``theta`` (:class:`~cardiopace.sim.personal.StartFromTheta`);
4. RMSE (true HR against HR_T) over the first 5 minutes of control and over the whole
   profile, for both starts.

The identification session and the control session use different seeds for the human
and the measurement noise (they are different days). If identification fails
(:class:`~cardiopace.science.identify.PersonalModelError`), the personal start falls back
to the mean model and the row says so.

Run: ``python -c "from cardiopace.bench.personal import run_personal_bench,
summarise_personal; print(summarise_personal(run_personal_bench()))"``.

References
----------
Thesis, section "Indirect Adaptive H∞ Controller" (the mean model as the RLS's and first
design's starting point) and chapter "Estimation and Control of Oxygen Consumption"
(the PRBS identification session).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cardiopace.runtime.design_worker import WORKER_EXECUTOR
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hinf_control import AdaptiveHinfController
from cardiopace.science.identify import PersonalHrModel, PersonalModelError, identify_hr
from cardiopace.science.metrics import e_rms
from cardiopace.science.presets import MEAN_MODEL, TS, exercise_spec
from cardiopace.sim.cohort import sample_cohort, static_gain
from cardiopace.sim.human import HumanActuation
from cardiopace.sim.loop import run_closed_loop
from cardiopace.sim.personal import StartFromTheta, identification_record

__all__ = ["FIRST_WINDOW_S", "run_personal_bench", "summarise_personal"]

FIRST_WINDOW_S = 300.0
"""The "first minutes" of control scored separately, s."""

_ID_SEED_OFFSET = 50_000  # identification day's seeds differ from the control day's


def _rmse_windows(r: Any, ts: float) -> tuple[float, float]:
    k = round(FIRST_WINDOW_S / ts)
    return e_rms(r.hr_target[:k], r.hr_true[:k]), float(r.rmse_bpm)


def run_personal_bench(
    n_subjects: int = 5, seed: int = 0, exercise: str = "cycling"
) -> list[dict[str, Any]]:
    """Personal-model start against mean-model start of the adaptive H∞ controller.

    Parameters
    ----------
    n_subjects : int
        Cohort subjects (>= 1), the first ``n`` of :func:`sample_cohort` with ``seed``.
    seed : int
        Seed of the cohort; subject ``i``'s control session uses ``seed + i``, its
        identification session ``seed + i + 50 000``.
    exercise : str
        'walking', 'cycling' or 'rowing'.

    Returns
    -------
    list of dict
        One per subject: ``subject``, ``true_theta``, ``true_gain`` (bpm/Hz),
        ``personal_theta``, ``personal_gain``, ``mean_gain``, ``order`` (AIC),
        ``fit_pct``, ``identified`` (False: identification failed and the personal start
        fell back to the mean model; ``error`` says why), and for ``mean`` and
        ``personal`` starts ``rmse_first_bpm`` (first 5 min), ``rmse_bpm`` (whole
        profile) and ``rejected_designs``.
    """
    if isinstance(n_subjects, bool) or not isinstance(n_subjects, int) or n_subjects < 1:
        raise InvalidInputError(f"n_subjects must be an integer >= 1, got {n_subjects!r}")
    spec = exercise_spec(exercise)
    ex = spec.exercise.value
    subjects = sample_cohort(n_subjects, seed=seed, exercise=ex, noise=True)
    rows: list[dict[str, Any]] = []
    for i, subj in enumerate(subjects):
        id_seed = seed + i + _ID_SEED_OFFSET
        er, hr, hr_rest = identification_record(subj, ex, seed=id_seed)
        model: PersonalHrModel | None = None
        error = ""
        try:
            model = identify_hr(er, hr, hr_rest)
        except PersonalModelError as exc:
            error = str(exc)
        theta0 = model.theta if model is not None else MEAN_MODEL
        runs: dict[str, dict[str, Any]] = {}
        for label, ctrl in (
            ("mean", AdaptiveHinfController(executor=WORKER_EXECUTOR)),
            ("personal", StartFromTheta(theta0, executor=WORKER_EXECUTOR)),
        ):
            plant = HumanActuation.for_exercise(subj, ex, seed=seed + i)
            r = run_closed_loop(plant, ctrl, band=spec.band, seed=seed + i)
            first, whole = _rmse_windows(r, TS)
            runs[label] = {
                "rmse_first_bpm": first,
                "rmse_bpm": whole,
                "rejected_designs": r.rejected_designs,
            }
        rows.append(
            {
                "subject": subj.name,
                "exercise": ex,
                "true_theta": list(subj.theta),
                "true_gain": subj.gain,
                "hr_rest_true": subj.hr_rest,
                "hr_rest_measured": hr_rest,
                "personal_theta": list(theta0),
                "personal_gain": static_gain(theta0),
                "mean_gain": static_gain(MEAN_MODEL),
                "order": list(model.order) if model is not None else None,
                "fit_pct": model.fit_pct if model is not None else None,
                "identified": model is not None,
                "error": error,
                "mean": runs["mean"],
                "personal": runs["personal"],
            }
        )
    return rows


def summarise_personal(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Means over subjects of the RMSEs of both starts, and of the gain errors.

    Returns
    -------
    dict
        ``n``, ``identified``, ``mean_start`` / ``personal_start`` with ``rmse_first_bpm``
        and ``rmse_bpm`` (means), ``personal_better_first`` / ``personal_better_whole``
        (subjects where the personal start had the lower RMSE), and
        ``gain_abs_err_personal`` / ``gain_abs_err_mean`` (mean ``|K - K_true|``, bpm/Hz).
    """
    if not rows:
        raise InvalidInputError("rows must not be empty")

    def mean_of(key: str, field: str) -> float:
        return float(np.mean([r[key][field] for r in rows]))

    return {
        "n": len(rows),
        "identified": sum(1 for r in rows if r["identified"]),
        "mean_start": {
            "rmse_first_bpm": mean_of("mean", "rmse_first_bpm"),
            "rmse_bpm": mean_of("mean", "rmse_bpm"),
        },
        "personal_start": {
            "rmse_first_bpm": mean_of("personal", "rmse_first_bpm"),
            "rmse_bpm": mean_of("personal", "rmse_bpm"),
        },
        "personal_better_first": sum(
            1 for r in rows if r["personal"]["rmse_first_bpm"] < r["mean"]["rmse_first_bpm"]
        ),
        "personal_better_whole": sum(
            1 for r in rows if r["personal"]["rmse_bpm"] < r["mean"]["rmse_bpm"]
        ),
        "gain_abs_err_personal": float(
            np.mean([abs(r["personal_gain"] - r["true_gain"]) for r in rows])
        ),
        "gain_abs_err_mean": float(np.mean([abs(r["mean_gain"] - r["true_gain"]) for r in rows])),
    }
