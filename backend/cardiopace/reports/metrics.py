"""The report's metrics: per phase and for the whole session, pure functions on arrays.

Definitions (the control log has one row per 10-s tick; the row at ``t`` holds the mean HR,
ER_est and RespR of the period ``(t - 10, t]`` and the ER_T chosen at ``t``):

- **phase rows**: the rows with ``t0 < t <= t1`` for a phase from ``t0`` to ``t1`` (s of
  session time), so that a row's period lies inside the phase; the whole session takes the
  rows of every control phase (the rest phase excluded);
- **e_rms**: ``sqrt(mean((target - y)^2))`` over the rows where both are logged; ``y`` is HR
  against HR_T in an HR protocol (bpm) and VO2_est against VO2_T in a VO2 protocol
  (ml/min/kg); NaN without a target (rest, PRBS);
- **ΔER_T,rms** and **R(ER_T, ER_est)**: the thesis's cue smoothness and cue following
  (:func:`cardiopace.science.metrics.d_er_rms`, :func:`~cardiopace.science.metrics.er_correlation`)
  on the rows where ER_T (and ER_est) are logged; NaN with fewer than 2 rows or a constant
  series;
- **overshoot**: the largest excursion of ``y`` past the phase's target in the direction of
  the step from ``y0`` (the last logged ``y`` at or before the phase's start), in % of the
  step (:func:`~cardiopace.science.metrics.overshoot_pct`); NaN when the step is inside the
  target zone (nothing to overshoot);
- **time to reach the target**: ``t - t0`` of the first phase row with ``|y - target| <=
  tol`` (``tol`` = 5 bpm in an HR protocol, 5 % of the target in a VO2 protocol, the
  self-biofeedback rule's dead band); ``inf`` when never reached;
- **time in the target zone**: (number of phase rows within ``tol``) × 10 s, and that count
  over the number of rows with ``y`` and a target;
- **ER_T range** and **fraction at the band's limits**: min and max of ER_T, and the
  fraction of rows whose ER_T lies within ``atol`` = 0.001 Hz of either band edge;
- **data completeness**: received samples over expected, expected = duration × nominal
  rate (:data:`NOMINAL_RATE_HZ`: HR 1 Hz, the runtime's 1-Hz series; ER_est 5 Hz, one per
  0.2-s hop of the estimator; accelerometer 50 Hz; respiratory belt 25 Hz, the rate of the
  simulator and of the thesis's belt), and for R-R intervals duration × mean HR / 60 (one
  interval per beat). A ratio above 1 means the device sent faster than nominal;
- **VO2 RMSE and quality of fit**: measured (10-s averages of the breaths) against
  VO2_est on the ticks where both exist; fit is ``(1 - NRMSE) × 100 %``
  (:func:`~cardiopace.science.metrics.quality_of_fit`).

References
----------
Thesis, section "Performance Measure" (e_rms, ΔER_T,rms, R) of chapter "Modelling and
Control of Heart Rate During Rhythmic Exercises"; quality of fit and the ±5 % SBF band of
chapter "Estimation and Control of Oxygen Consumption" (``docs/thesis.md`` corrections).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.metrics import d_er_rms, e_rms, er_correlation, overshoot_pct
from cardiopace.science.metrics import quality_of_fit as _quality_of_fit
from cardiopace.science.presets import TS

__all__ = [
    "AT_LIMIT_ATOL_HZ",
    "HR_TOL_BPM",
    "NOMINAL_RATE_HZ",
    "VO2_TOL_FRACTION",
    "BlockMetrics",
    "Completeness",
    "at_limits_fraction",
    "block_metrics",
    "completeness",
    "expected_samples",
    "phase_mask",
    "time_in_zone",
    "time_to_reach",
    "vo2_fit",
]

HR_TOL_BPM = 5.0
"""Target zone of an HR protocol, ± bpm: the report's "time to target" and "time in zone"."""
VO2_TOL_FRACTION = 0.05
"""Target zone of a VO2 protocol, ± fraction of the target (the SBF rule's dead band)."""
AT_LIMIT_ATOL_HZ = 1e-3
"""ER_T within this of a band edge counts as at the limit, Hz."""
NOMINAL_RATE_HZ: dict[str, float] = {"hr": 1.0, "er": 5.0, "acc": 50.0, "resp": 25.0}
"""Nominal sample rates of the stored streams, Hz (R-R intervals follow the HR)."""


def bpm_text(bpm: float) -> str:
    """A heart rate as the pages write it: whole, or to 0.1 bpm when it is not (a ceiling
    of 85 % of 210 is 178.5, neither 178 nor 179).

    Examples
    --------
    >>> bpm_text(150.0), bpm_text(178.5), bpm_text(178.46)
    ('150', '178.5', '178.5')
    """
    tenths = round(bpm * 10)
    return f"{tenths // 10}" if tenths % 10 == 0 else f"{tenths / 10:.1f}"


def _arr(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise InvalidInputError(f"{name} must be one-dimensional, got shape {a.shape}")
    return a


def phase_mask(t: ArrayLike, t0: float, t1: float) -> NDArray[np.bool_]:
    """Rows of a phase: ``t0 < t <= t1``.

    Parameters
    ----------
    t : array_like, s
        Tick times.
    t0, t1 : float, s
        Start and end of the phase, ``t0 < t1``.

    Returns
    -------
    ndarray of bool
    """
    tt = _arr(t, "t")
    if not (math.isfinite(t0) and math.isfinite(t1) and t0 < t1):
        raise InvalidInputError(f"phase bounds must satisfy t0 < t1, got ({t0}, {t1})")
    return (tt > t0) & (tt <= t1)


def time_to_reach(
    t: ArrayLike, y: ArrayLike, target: ArrayLike, t0: float, tol: ArrayLike
) -> float:
    """Seconds from ``t0`` to the first row with ``|y - target| <= tol``.

    Parameters
    ----------
    t : array_like, s
        Tick times of the phase's rows, increasing.
    y, target : array_like
        Tracked value and its target per row (NaN where not logged).
    t0 : float, s
        Phase start.
    tol : array_like
        Half-width of the target zone, per row or one value, same unit as ``y``.

    Returns
    -------
    float, s
        ``inf`` if no row is inside the zone.

    References
    ----------
    The report's "time to reach each phase's target (±5 bpm)".
    """
    tt, yy, rr = _arr(t, "t"), _arr(y, "y"), _arr(target, "target")
    if not tt.shape == yy.shape == rr.shape:
        raise InvalidInputError("t, y and target must have the same length")
    tl = np.broadcast_to(np.asarray(tol, dtype=np.float64), tt.shape)
    with np.errstate(invalid="ignore"):
        inside = np.abs(yy - rr) <= tl
    idx = np.flatnonzero(inside)
    return math.inf if idx.size == 0 else float(tt[idx[0]] - t0)


def time_in_zone(
    y: ArrayLike, target: ArrayLike, tol: ArrayLike, ts: float = TS
) -> tuple[float, float]:
    """Time in the target zone and its fraction of the rows with a value and a target.

    Parameters
    ----------
    y, target : array_like
        Tracked value and target per row (NaN where not logged).
    tol : array_like
        Half-width of the zone, per row or one value.
    ts : float, s
        Time one row stands for (10 s).

    Returns
    -------
    seconds : float, s
    fraction : float
        In [0, 1]; NaN when no row has both values.
    """
    yy, rr = _arr(y, "y"), _arr(target, "target")
    if yy.shape != rr.shape:
        raise InvalidInputError("y and target must have the same length")
    tl = np.broadcast_to(np.asarray(tol, dtype=np.float64), yy.shape)
    both = np.isfinite(yy) & np.isfinite(rr)
    inside = both & (np.abs(np.where(both, yy - rr, 0.0)) <= tl)
    n = int(both.sum())
    k = int(inside.sum())
    return k * ts, (k / n if n else math.nan)


def at_limits_fraction(
    er_target: ArrayLike, band: tuple[float, float], atol: float = AT_LIMIT_ATOL_HZ
) -> float:
    """Fraction of the logged ER_T values within ``atol`` of either band edge.

    Parameters
    ----------
    er_target : array_like, Hz
        ER_T per row (NaN where not logged).
    band : tuple of float, Hz
        ``(lo, hi)`` with ``0 < lo < hi``.
    atol : float, Hz

    Returns
    -------
    float
        NaN when no ER_T is logged.
    """
    lo, hi = band
    if not 0 < lo < hi:
        raise InvalidInputError(f"band must satisfy 0 < lo < hi, got ({lo}, {hi})")
    u = _arr(er_target, "er_target")
    u = u[np.isfinite(u)]
    if u.size == 0:
        return math.nan
    at = (np.abs(u - lo) <= atol) | (np.abs(u - hi) <= atol)
    return float(at.mean())


def vo2_fit(measured: ArrayLike, estimated: ArrayLike) -> tuple[float, float, int]:
    """RMSE and quality of fit of VO2_est against measured VO2 where both exist.

    Parameters
    ----------
    measured, estimated : array_like, ml/min/kg
        Per tick; NaN where missing.

    Returns
    -------
    rmse : float, ml/min/kg
        NaN with fewer than 2 pairs.
    fit_pct : float, %
        NaN with fewer than 2 pairs or a constant measured series.
    n : int
        Pairs used.

    References
    ----------
    Thesis, chapter "Estimation and Control of Oxygen Consumption" (quality of fit).
    """
    y, yh = _arr(measured, "measured"), _arr(estimated, "estimated")
    if y.shape != yh.shape:
        raise InvalidInputError("measured and estimated must have the same length")
    both = np.isfinite(y) & np.isfinite(yh)
    n = int(both.sum())
    if n < 2:
        return math.nan, math.nan, n
    a, b = y[both], yh[both]
    rmse = float(np.sqrt(np.mean((a - b) ** 2)))
    fit = _quality_of_fit(a, b) if float(np.ptp(a)) > 0.0 else math.nan
    return rmse, fit, n


@dataclass(frozen=True, slots=True)
class Completeness:
    """Received against expected samples of one stream.

    Attributes
    ----------
    stream : str
        ``hr``, ``rr``, ``acc``, ``resp`` or ``er``.
    received : int
    expected : float or None
        None when the stream has no nominal rate here (R-R from a device that sends HR).
    ratio : float
        ``received / expected``; NaN when ``expected`` is None or 0.
    basis : str
        How ``expected`` was computed, for the report.
    """

    stream: str
    received: int
    expected: float | None
    ratio: float
    basis: str


def expected_samples(stream: str, duration_s: float, mean_hr_bpm: float = math.nan) -> float:
    """Expected number of samples of ``stream`` over ``duration_s``.

    Parameters
    ----------
    stream : str
        A key of :data:`NOMINAL_RATE_HZ` or ``rr``.
    duration_s : float, s
        >= 0.
    mean_hr_bpm : float, bpm
        Mean HR over the duration (for ``rr``: one interval per beat).

    Returns
    -------
    float
        NaN for ``rr`` without a finite mean HR.
    """
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise InvalidInputError(f"duration_s must be finite and >= 0, got {duration_s}")
    if stream == "rr":
        return duration_s * mean_hr_bpm / 60.0 if math.isfinite(mean_hr_bpm) else math.nan
    try:
        return duration_s * NOMINAL_RATE_HZ[stream]
    except KeyError:
        names = ", ".join([*NOMINAL_RATE_HZ, "rr"])
        raise InvalidInputError(f"stream must be one of {names}, got {stream!r}") from None


def completeness(
    received: dict[str, int], duration_s: float, mean_hr_bpm: float
) -> tuple[Completeness, ...]:
    """:class:`Completeness` of every stream in ``received`` (see the module docstring).

    Parameters
    ----------
    received : dict of str to int
        Stored samples per stream.
    duration_s : float, s
    mean_hr_bpm : float, bpm
    """
    out = []
    for stream, n in received.items():
        if stream == "rr":
            exp = expected_samples("rr", duration_s, mean_hr_bpm)
            basis = "duration × mean HR / 60"
            if n == 0 and received.get("hr", 0) > 0:
                out.append(Completeness(stream, 0, None, math.nan, "device sends HR, not R-R"))
                continue
        else:
            exp = expected_samples(stream, duration_s)
            basis = f"duration × {NOMINAL_RATE_HZ[stream]:g} Hz"
        ok = math.isfinite(exp) and exp > 0
        out.append(
            Completeness(stream, int(n), exp if ok else None, n / exp if ok else math.nan, basis)
        )
    return tuple(out)


@dataclass(frozen=True, slots=True)
class BlockMetrics:
    """The metrics of one phase, or of the whole session (see the module docstring).

    Attributes
    ----------
    label : str
        Phase name, or ``whole session``.
    t0, t1 : float, s
    target : float or None
        The phase's target (bpm or ml/min/kg); None for the whole session.
    n_rows : int
        Control-log rows in the block.
    e_rms : float
        bpm (HR protocol) or ml/min/kg (VO2 protocol).
    d_er_rms : float, Hz
    r_er : float
    overshoot_pct : float, %
    time_to_target_s : float, s
        ``inf`` if never reached, NaN without a target.
    time_in_zone_s : float, s
    zone_fraction : float
    er_t_min, er_t_max : float, Hz
    at_limits_fraction : float
    vo2_rmse : float, ml/min/kg
    vo2_fit_pct : float, %
    vo2_n : int
    """

    label: str
    t0: float
    t1: float
    target: float | None
    n_rows: int
    e_rms: float
    d_er_rms: float
    r_er: float
    overshoot_pct: float
    time_to_target_s: float
    time_in_zone_s: float
    zone_fraction: float
    er_t_min: float
    er_t_max: float
    at_limits_fraction: float
    vo2_rmse: float
    vo2_fit_pct: float
    vo2_n: int


def _finite(*xs: NDArray[np.float64]) -> NDArray[np.bool_]:
    ok = np.ones(xs[0].shape, dtype=bool)
    for x in xs:
        ok &= np.isfinite(x)
    return ok


def _rows(
    t: ArrayLike, y: ArrayLike, target: ArrayLike, er_target: ArrayLike, er_est: ArrayLike
) -> tuple[NDArray[np.float64], ...]:
    """The block's columns as float arrays, each of the length of ``t``."""
    tt = _arr(t, "t")
    yy, rr = _arr(y, "y"), _arr(target, "target")
    u, v = _arr(er_target, "er_target"), _arr(er_est, "er_est")
    for name, a in (("y", yy), ("target", rr), ("er_target", u), ("er_est", v)):
        if a.shape != tt.shape:
            raise InvalidInputError(f"{name} must have the length of t ({tt.size}), got {a.size}")
    return tt, yy, rr, u, v


def _block_overshoot(
    yy: NDArray[np.float64],
    phase_target: float | None,
    y0: float,
    tol_abs: float,
    tol_rel: float,
) -> float:
    """The phase's overshoot, %: NaN without a target, a start, or a step out of the zone."""
    if phase_target is None or not math.isfinite(y0):
        return math.nan
    step_tol = tol_abs + tol_rel * abs(phase_target)
    yv = yy[np.isfinite(yy)]
    if abs(phase_target - y0) > step_tol and yv.size:
        return overshoot_pct(yv, phase_target, y0)
    return math.nan


def _er_stats(
    u: NDArray[np.float64], v: NDArray[np.float64]
) -> tuple[NDArray[np.float64], float, float]:
    """ER_T's logged values, its RMS change per tick and its correlation with ER_est."""
    uu = u[np.isfinite(u)]
    d_er = d_er_rms(uu) if uu.size >= 2 else math.nan
    pair = _finite(u, v)
    r_er = er_correlation(u[pair], v[pair]) if pair.sum() >= 2 else math.nan
    return uu, d_er, r_er


def _block_vo2_fit(
    vo2_est: ArrayLike | None, vo2_measured: ArrayLike | None
) -> tuple[float, float, int]:
    """:func:`vo2_fit` of the block's rows; NaN, NaN, 0 without both series."""
    if vo2_est is None or vo2_measured is None:
        return math.nan, math.nan, 0
    return vo2_fit(_arr(vo2_measured, "vo2_measured"), _arr(vo2_est, "vo2_est"))


def block_metrics(
    label: str,
    t: ArrayLike,
    y: ArrayLike,
    target: ArrayLike,
    er_target: ArrayLike,
    er_est: ArrayLike,
    *,
    t0: float,
    t1: float,
    band: tuple[float, float],
    phase_target: float | None = None,
    y0: float = math.nan,
    tol_abs: float = HR_TOL_BPM,
    tol_rel: float = 0.0,
    vo2_est: ArrayLike | None = None,
    vo2_measured: ArrayLike | None = None,
    ts: float = TS,
) -> BlockMetrics:
    """The metrics of the rows of one block (phase or whole session).

    Parameters
    ----------
    label : str
    t : array_like, s
        Tick times of the block's rows (already selected, e.g. by :func:`phase_mask`).
    y, target : array_like
        Tracked value and its target per row (HR and HR_T, bpm; or VO2_est and VO2_T,
        ml/min/kg); NaN where not logged.
    er_target, er_est : array_like, Hz
    t0, t1 : float, s
        The block's bounds.
    band : tuple of float, Hz
    phase_target : float, optional
        The phase's target, for the overshoot and the report.
    y0 : float
        ``y`` before the phase (the overshoot's step start); NaN: no overshoot.
    tol_abs, tol_rel : float
        Target zone ``tol_abs + tol_rel * |target|`` (5 bpm, or 0 + 5 %).
    vo2_est, vo2_measured : array_like, optional, ml/min/kg
        Per row, for the VO2 fit.
    ts : float, s
        Time a row stands for.

    Returns
    -------
    BlockMetrics
    """
    tt, yy, rr, u, v = _rows(t, y, target, er_target, er_est)
    tol = tol_abs + tol_rel * np.abs(rr)
    both = _finite(yy, rr)
    e = e_rms(rr[both], yy[both]) if both.any() else math.nan
    uu, d_er, r_er = _er_stats(u, v)
    over = _block_overshoot(yy, phase_target, y0, tol_abs, tol_rel)
    reach = time_to_reach(tt, yy, rr, t0, tol) if both.any() else math.nan
    zone_s, zone_frac = time_in_zone(yy, rr, tol, ts)
    vr, vf, vn = _block_vo2_fit(vo2_est, vo2_measured)
    return BlockMetrics(
        label=label,
        t0=float(t0),
        t1=float(t1),
        target=phase_target,
        n_rows=int(tt.size),
        e_rms=e,
        d_er_rms=d_er,
        r_er=r_er,
        overshoot_pct=over,
        time_to_target_s=reach,
        time_in_zone_s=zone_s,
        zone_fraction=zone_frac,
        er_t_min=float(uu.min()) if uu.size else math.nan,
        er_t_max=float(uu.max()) if uu.size else math.nan,
        at_limits_fraction=at_limits_fraction(u, band),
        vo2_rmse=vr,
        vo2_fit_pct=vf,
        vo2_n=vn,
    )
