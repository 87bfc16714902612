"""Performance measures of the thesis: tracking error, cue smoothness, cue following.

References
----------
Thesis, section "Performance Measure" (chapter "Modelling and Control of Heart Rate"),
with the corrections of ``docs/thesis.md``: the correlation R has no square root in
its numerator (a slip of Eq. "Eq21"). Quality of fit is the System Identification
Toolbox's ``(1 - NRMSE) * 100 %`` used for the VO2 fits (chapter "Estimation and Control
of Oxygen Consumption").
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_positive
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "d_er_rms",
    "e_rms",
    "er_correlation",
    "overshoot_pct",
    "quality_of_fit",
    "settling_time",
]


def _pair(
    a: ArrayLike, b: ArrayLike, na: str, nb: str, min_len: int = 1
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    x = as_1d_finite(a, na, min_len=min_len)
    y = as_1d_finite(b, nb, min_len=min_len)
    if x.shape != y.shape:
        raise InvalidInputError(
            f"{na} and {nb} must have the same length, got {x.size} and {y.size}"
        )
    return x, y


def e_rms(hr_target: ArrayLike, hr: ArrayLike) -> float:
    """Root-mean-square tracking error ``sqrt(mean((HR_T - HR)^2))``.

    Parameters
    ----------
    hr_target : array_like, bpm
        Target heart rate HR_T per sample.
    hr : array_like, bpm
        Heart rate per sample (the true one, in simulation).

    Returns
    -------
    float, bpm

    References
    ----------
    Thesis, section "Performance Measure", e_rms.
    """
    r, y = _pair(hr_target, hr, "hr_target", "hr")
    return float(np.sqrt(np.mean((r - y) ** 2)))


def d_er_rms(er_target: ArrayLike) -> float:
    """Smoothness of the cue: ``sqrt(sum_{t>=2} (ER_T[t] - ER_T[t-1])^2 / (N - 1))``.

    Parameters
    ----------
    er_target : array_like, Hz
        Target exercise rate ER_T per control sample; at least 2 samples.

    Returns
    -------
    float, Hz

    References
    ----------
    Thesis, section "Performance Measure", ΔER_T,rms.
    """
    u = as_1d_finite(er_target, "er_target", min_len=2)
    return float(np.sqrt(np.sum(np.diff(u) ** 2) / (u.size - 1)))


def er_correlation(er_target: ArrayLike, er_est: ArrayLike) -> float:
    """Pearson correlation R of ER_T and ER_est: how well the subject followed the cue.

    Parameters
    ----------
    er_target : array_like, Hz
    er_est : array_like, Hz

    Returns
    -------
    float
        In [-1, 1]; NaN if either series is constant (R is undefined then).

    References
    ----------
    Thesis, Eq. "Eq21", without the stray square root in the numerator
    (``docs/thesis.md``).
    """
    u, v = _pair(er_target, er_est, "er_target", "er_est", min_len=2)
    du, dv = u - u.mean(), v - v.mean()
    den = math.sqrt(float(np.sum(du**2)) * float(np.sum(dv**2)))
    if den == 0.0:
        return float("nan")
    return float(np.sum(du * dv) / den)


def overshoot_pct(y: ArrayLike, target: float, y0: float = 0.0) -> float:
    """Overshoot of a step response, in percent of the step size.

    Parameters
    ----------
    y : array_like
        Response, starting near ``y0`` and heading for ``target``.
    target : float
        Final value of the step.
    y0 : float
        Value before the step.

    Returns
    -------
    float, %
        ``max(0, max over the response of (y - target) * sign(step)) / |step| * 100``;
        0 when the response never crosses the target.
    """
    v = as_1d_finite(y, "y", min_len=1)
    step = float(target) - float(y0)
    if step == 0.0 or not math.isfinite(step):
        raise InvalidInputError(f"target must differ from y0 and be finite, got {target}, {y0}")
    excess = float(np.max((v - target) * math.copysign(1.0, step)))
    return max(0.0, excess) / abs(step) * 100.0


def settling_time(
    t: ArrayLike, y: ArrayLike, target: float, y0: float = 0.0, tol: float = 0.02
) -> float:
    """Time after which ``y`` stays within ``tol * |target - y0|`` of ``target``.

    Parameters
    ----------
    t : array_like, s
        Sample times, increasing.
    y : array_like
        Response.
    target, y0 : float
        Final value and initial value of the step.
    tol : float
        Band as a fraction of the step (0.02 for the 2 % settling time).

    Returns
    -------
    float, s
        ``t[k] - t[0]`` for the first ``k`` from which every sample is inside the band;
        ``inf`` if the last sample is outside it.
    """
    tt, v = _pair(t, y, "t", "y")
    check_positive(tol, "tol")
    step = abs(float(target) - float(y0))
    if step == 0.0:
        raise InvalidInputError(f"target must differ from y0, got {target}, {y0}")
    outside = np.abs(v - target) > tol * step
    if outside[-1]:
        return math.inf
    idx = np.flatnonzero(outside)
    k = 0 if idx.size == 0 else int(idx[-1]) + 1
    return float(tt[k] - tt[0])


def quality_of_fit(measured: ArrayLike, estimated: ArrayLike) -> float:
    """Quality of fit ``(1 - NRMSE) * 100`` in percent.

    ``NRMSE = ||y - ŷ|| / ||y - mean(y)||``, as MATLAB's ``compare`` and ``goodnessOfFit``
    ('NRMSE') report it; 100 % is a perfect fit, and the value can be negative.

    Parameters
    ----------
    measured : array_like
    estimated : array_like

    Returns
    -------
    float, %
    """
    y, yh = _pair(measured, estimated, "measured", "estimated", min_len=2)
    den = float(np.linalg.norm(y - y.mean()))
    if den == 0.0:
        raise InvalidInputError("measured must not be constant (NRMSE is undefined)")
    return (1.0 - float(np.linalg.norm(y - yh)) / den) * 100.0
