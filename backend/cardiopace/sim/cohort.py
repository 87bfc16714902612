"""A cohort of virtual subjects drawn from the thesis's ARX parameter statistics.

The thesis identifies 18 ARX(2,2) models (2 subjects x 3 exercises x 3 intensities, Table
"2nd-order LTI model") and summarises them by their mean and SD (Table "Statistical
properties of the parameters", :data:`~cardiopace.science.presets.MEAN_MODEL` and
:data:`~cardiopace.science.presets.SD_MODEL`). :func:`sample_cohort` draws new subjects
from that population.

Parameter distribution
----------------------
``θ = [a1, a2, b1, b2] ~ N(mean, Σ)`` with ``mean`` the table's mean and ``Σ`` the sample
covariance (``ddof = 1``) of the 18 rows, whose diagonal is exactly ``SD_MODEL²``. The
rows are strongly correlated: corr(a1, a2) = −0.90 and corr(b1, b2) = −0.89 (a fit
trades the two lags against each other and keeps the sum, which sets the pole and the
gain, better determined than either). Independent normals with the table's SDs would
ignore that: ``1 + a1 + a2`` (mean 0.142) would get an SD of 0.29 instead of about 0.08,
so half the draws would be unstable, and the static gain would be spread far wider than
in any of the 18 fits. The multivariate normal keeps the table's mean and SDs *and* the
dependence the fits show.

Acceptance (rejection sampling)
-------------------------------
A draw is kept only if the subject can follow the protocol inside the exercise band:

- **stable**: both roots of ``z² + a1 z + a2`` inside the unit circle (Jury:
  ``|a2| < 1``, ``1 + a1 + a2 > 0``, ``1 − a1 + a2 > 0``);
- **positive static gain** ``K = (b1 + b2) / (1 + a1 + a2) > 0`` (bpm/Hz): faster
  exercise raises HR;
- **reachable profile**: the lowest target (100 bpm) must be reachable at or above the
  band's bottom, ``K · lo <= min(HR_T) − HR_rest``, and the highest (115 bpm) at or below
  its top, ``K · hi >= max(HR_T) − HR_rest``. With HR_rest = 70 bpm that is
  ``K · lo <= 30`` and ``K · hi >= 45``; a subject outside would saturate the controller
  for a whole segment, which tests the band, not the controller.

HR_rest ~ N(70, 8) bpm truncated to [50, 90] (redrawn, not clipped, so there is no pile-up
at the limits); it is drawn with θ and the draw is kept or rejected as a whole, since the
reachability rule depends on both. The accepted population is therefore a conditional
one: its statistics are not the table's (for walking and cycling the accepted mean is
about a1 = −0.906, a2 = 0.093, b1 = 8.99, b2 = 0.39, gains 33-82 bpm/Hz from the 5th to the
95th percentile; for rowing 54-117 bpm/Hz), and :func:`draw_parameters` gives the
unconditional draws.

Rejection rates with the thesis profile (measured on 200 000 joint draws of θ and
HR_rest): walking and cycling (band 0.36-1.4 Hz) 47 %, rowing (0.27-0.666 Hz) 84 % (at
HR_rest = 70 bpm its narrow band needs a gain of 68-111 bpm/Hz).

Cardiovascular drift (optional)
-------------------------------
During prolonged constant-rate exercise HR rises slowly while stroke volume falls
(Coyle & González-Alonso 2001: HR about 10-15 % higher at 60 min than at 10 min of moderate
exercise). :class:`ArxSubject` models it as a gain that grows with the time spent at high
intensity: ``b1`` and ``b2`` are scaled by ``1 + rate · T_high`` where ``T_high`` (min) is
the time so far with ER above ``lo + threshold_frac · (hi − lo)`` of the band. Defaults
``rate = 0.005 /min``, ``threshold_frac = 0.5``: after 30 min above the band's middle the
gain is 15 % higher (at ΔHR = 45 bpm, +6.8 bpm, about 5 % of HR), which is at the low end
of the reported drift, as befits exercise of moderate intensity in a cool laboratory.
``T_high`` does not decrease within a session (drift recovers over far longer times than
a session's cool-down); ``reset`` clears it.

References
----------
Thesis, Tables "2nd-order LTI model" and "Statistical properties of the parameters",
section "Simulation Study".
E. F. Coyle and J. González-Alonso, "Cardiovascular drift during prolonged exercise: new
perspectives", Exercise and Sport Sciences Reviews 29 (2001) 88-92,
doi:10.1097/00003677-200104000-00009.
E. I. Jury, *Theory and Application of the z-Transform Method*, Wiley, 1964 (stability
conditions of a second-order polynomial).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cardiopace.science._checks import check_band, check_positive, check_range
from cardiopace.science.errors import InvalidInputError, ScienceError
from cardiopace.science.presets import (
    MEAN_MODEL,
    TS,
    Exercise,
    ExerciseSpec,
    exercise_spec,
    thesis_models_array,
)
from cardiopace.science.profile import THESIS_PROFILE, HrProfile
from cardiopace.sim.subjects import MeasurementNoise, SampledHrPlant

__all__ = [
    "HR_REST_LIMITS",
    "HR_REST_MEAN",
    "HR_REST_SD",
    "ArxSubject",
    "CohortError",
    "DriftParams",
    "accept",
    "draw_parameters",
    "parameter_distribution",
    "sample_cohort",
    "static_gain",
]

HR_REST_MEAN: float = 70.0
"""Mean of the resting-HR distribution, bpm (the benchmark's HR_rest)."""
HR_REST_SD: float = 8.0
"""SD of the resting-HR distribution before truncation, bpm."""
HR_REST_LIMITS: tuple[float, float] = (50.0, 90.0)
"""Truncation of the resting-HR distribution, bpm."""

_BATCH = 256  # draws per batch: fixed, so a cohort of n is a prefix of a cohort of n + m
_MAX_DRAWS_PER_SUBJECT = 10_000


class CohortError(ScienceError, RuntimeError):
    """The acceptance rule rejected (almost) every draw: no cohort could be formed."""


@dataclass(frozen=True, slots=True)
class DriftParams:
    """Cardiovascular drift of an :class:`ArxSubject` (see the module docstring).

    Attributes
    ----------
    rate_per_min : float, 1/min
        Relative growth of the gain per minute at high intensity, in ``[0, 0.1]``
        (default 0.005).
    threshold_frac : float
        High intensity: ER above ``lo + threshold_frac (hi − lo)``, in ``[0, 1]``
        (default 0.5).
    """

    rate_per_min: float = 0.005
    threshold_frac: float = 0.5

    def __post_init__(self) -> None:
        check_range(self.rate_per_min, "rate_per_min", 0.0, 0.1, unit="1/min")
        check_range(self.threshold_frac, "threshold_frac", 0.0, 1.0)


def static_gain(theta: tuple[float, float, float, float] | NDArray[np.float64]) -> float:
    """Static gain ``(b1 + b2) / (1 + a1 + a2)`` of an ARX(2,2) model, bpm/Hz (inf if 0/0)."""
    a1, a2, b1, b2 = (float(v) for v in theta)
    den = 1.0 + a1 + a2
    return (b1 + b2) / den if den != 0 else math.copysign(math.inf, b1 + b2)


@dataclass(slots=True)
class ArxSubject(SampledHrPlant):
    """An LTI ARX(2,2) virtual subject at Ts = 10 s, with optional drift and noise.

    ``y[t] = −a1 y[t−1] − a2 y[t−2] + s (b1 u[t−1] + b2 u[t−2])``, y = ΔHR (bpm),
    u = ER (Hz), ``s = 1 + rate · T_high`` with drift (else 1). ``step(er, dt)``
    accepts any ``dt``, advancing the model once per whole sample time with the mean ER
    over that sample, exactly as :class:`~cardiopace.sim.subjects.SwitchModelPlant`.

    Parameters
    ----------
    theta : tuple of 4 float
        ``(a1, a2, b1, b2)``.
    hr_rest : float, bpm
    band : tuple of float, Hz
        Exercise band (used by the drift's intensity threshold).
    noise : MeasurementNoise or None
        Measurement noise of the returned HR (``true_hr`` is always noise-free).
    drift : DriftParams or None
    ts : float, s
    name : str
    """

    theta: tuple[float, float, float, float]
    hr_rest: float = 70.0
    band: tuple[float, float] = (0.36, 1.4)
    noise: MeasurementNoise | None = None
    drift: DriftParams | None = None
    ts: float = TS
    name: str = "arx"
    t: float = 0.0
    high_s: float = 0.0
    _y: list[float] = field(default_factory=lambda: [0.0, 0.0])
    _u: list[float] = field(default_factory=lambda: [0.0, 0.0])
    _acc_er: float = 0.0
    _acc_dt: float = 0.0

    def __post_init__(self) -> None:
        th = tuple(float(v) for v in self.theta)
        if len(th) != 4 or not all(math.isfinite(v) for v in th):
            raise InvalidInputError(f"theta must be 4 finite numbers, got {self.theta!r}")
        self.theta = (th[0], th[1], th[2], th[3])
        check_positive(self.hr_rest, "hr_rest", unit="bpm")
        self.band = check_band(self.band, "band")
        check_positive(self.ts, "ts", unit="s")

    @property
    def gain(self) -> float:
        """Static gain without drift, bpm/Hz."""
        return static_gain(self.theta)

    @property
    def poles(self) -> NDArray[np.complex128]:
        """Roots of ``z² + a1 z + a2``."""
        return np.roots([1.0, self.theta[0], self.theta[1]]).astype(np.complex128)

    @property
    def drift_scale(self) -> float:
        """Current factor on ``b1, b2`` (1 without drift)."""
        if self.drift is None:
            return 1.0
        return 1.0 + self.drift.rate_per_min * self.high_s / 60.0

    def reset(self, seed: int | None = None) -> float:
        """Back to rest (ΔHR = 0, ER = 0, no drift); returns the measured initial HR."""
        self.high_s = 0.0
        return self._rest(seed)

    def _advance(self, er: float) -> None:
        a1, a2, b1, b2 = self.theta
        if self.drift is not None:
            lo, hi = self.band
            if er > lo + self.drift.threshold_frac * (hi - lo):
                self.high_s += self.ts
        s = self.drift_scale
        u1, u2 = er, self._u[0]
        y = -a1 * self._y[0] - a2 * self._y[1] + s * (b1 * u1 + b2 * u2)
        self._y = [float(y), self._y[0]]
        self._u = [u1, u2]


def parameter_distribution() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mean (4,) and covariance (4, 4) of ``θ`` (see the module docstring).

    The mean is :data:`~cardiopace.science.presets.MEAN_MODEL`; the covariance is the
    sample covariance of the 18 rows of Table "2nd-order LTI model".
    """
    rows = thesis_models_array()
    return np.array(MEAN_MODEL, dtype=np.float64), np.cov(rows, rowvar=False, ddof=1)


def draw_parameters(n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """``n`` unconditional draws of ``θ = [a1, a2, b1, b2]`` (before rejection), ``(n, 4)``."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise InvalidInputError(f"n must be an integer >= 0, got {n!r}")
    mean, cov = parameter_distribution()
    out: NDArray[np.float64] = rng.multivariate_normal(mean, cov, size=int(n), method="cholesky")
    return out


def _draw_hr_rest(n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    lo, hi = HR_REST_LIMITS
    out = np.empty(0)
    while out.size < n:
        x = rng.normal(HR_REST_MEAN, HR_REST_SD, size=2 * (n - out.size) + 8)
        out = np.concatenate([out, x[(x >= lo) & (x <= hi)]])
    return out[:n]


def accept(
    theta: NDArray[np.float64],
    hr_rest: NDArray[np.float64] | float,
    band: tuple[float, float],
    profile: HrProfile = THESIS_PROFILE,
) -> NDArray[np.bool_]:
    """The acceptance rule of the module docstring, vectorised over rows of ``theta``.

    Parameters
    ----------
    theta : array_like, shape (n, 4)
    hr_rest : float or array_like (n,), bpm
    band : tuple of float, Hz
    profile : HrProfile
        Its lowest and highest targets set the reachability rule.
    """
    th = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    if th.shape[1] != 4:
        raise InvalidInputError(f"theta must have 4 columns, got shape {th.shape}")
    lo, hi = check_band(band, "band")
    a1, a2, b1, b2 = th.T
    den = 1.0 + a1 + a2
    stable = (np.abs(a2) < 1.0) & (den > 0.0) & (1.0 - a1 + a2 > 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.where(stable, (b1 + b2) / np.where(stable, den, 1.0), np.nan)
    targets = [s.hr_target for s in profile.segments]
    need_lo = min(targets) - np.asarray(hr_rest, dtype=np.float64)
    need_hi = max(targets) - np.asarray(hr_rest, dtype=np.float64)
    ok: NDArray[np.bool_] = stable & (gain > 0.0) & (gain * lo <= need_lo) & (gain * hi >= need_hi)
    return ok


def _accepted_draws(
    n_subjects: int, rng: np.random.Generator, spec: ExerciseSpec, profile: HrProfile
) -> tuple[list[NDArray[np.float64]], list[float]]:
    """Draw batches until ``n_subjects`` are accepted; every accepted theta and HR_rest."""
    thetas: list[NDArray[np.float64]] = []
    rests: list[float] = []
    drawn = 0
    while len(thetas) < n_subjects:
        if drawn >= _MAX_DRAWS_PER_SUBJECT * n_subjects:
            raise CohortError(
                f"only {len(thetas)} of {n_subjects} subjects accepted in {drawn} draws for "
                f"{spec.exercise.value} (band {spec.band} Hz)"
            )
        th = draw_parameters(_BATCH, rng)
        hr = _draw_hr_rest(_BATCH, rng)
        drawn += _BATCH
        ok = accept(th, hr, spec.band, profile)
        for j in np.flatnonzero(ok):
            thetas.append(th[j])
            rests.append(float(hr[j]))
    return thetas, rests


def sample_cohort(
    n: int,
    *,
    seed: int = 0,
    exercise: str | Exercise = Exercise.CYCLING,
    drift: bool | DriftParams = False,
    noise: bool = False,
    profile: HrProfile = THESIS_PROFILE,
) -> list[ArxSubject]:
    """Draw ``n`` virtual subjects that can follow ``profile`` inside the exercise band.

    Parameters
    ----------
    n : int
        Number of subjects, >= 0.
    seed : int
        Seed; the same seed gives the same cohort, and a cohort of ``n`` is the first
        ``n`` subjects of a larger one with the same seed.
    exercise : str or Exercise
        Sets the band of the reachability rule and of the drift threshold.
    drift : bool or DriftParams
        Cardiovascular drift (True: the default :class:`DriftParams`).
    noise : bool
        Give each subject the benchmark's :class:`~cardiopace.sim.subjects.MeasurementNoise`
        (seeded per subject).
    profile : HrProfile
        Target profile of the reachability rule (default: the thesis's 100/115/100 bpm).

    Returns
    -------
    list of ArxSubject
        Named ``cohort-<exercise>-<i>``.

    Raises
    ------
    CohortError
        If fewer than ``n`` draws were accepted in ``10 000 n`` draws.

    References
    ----------
    Thesis, Table "Statistical properties of the parameters"; see the module docstring.

    Examples
    --------
    >>> subjects = sample_cohort(3, seed=1)
    >>> [s.name for s in subjects]
    ['cohort-cycling-0', 'cohort-cycling-1', 'cohort-cycling-2']
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise InvalidInputError(f"n must be an integer >= 0, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InvalidInputError(f"seed must be an integer >= 0, got {seed!r}")
    n_subjects, seed = int(n), int(seed)
    spec = exercise_spec(exercise)
    drift_p = DriftParams() if drift is True else (drift or None)
    thetas, rests = _accepted_draws(n_subjects, np.random.default_rng(seed), spec, profile)
    out: list[ArxSubject] = []
    for i in range(n_subjects):
        a1, a2, b1, b2 = (float(v) for v in thetas[i])
        out.append(
            ArxSubject(
                (a1, a2, b1, b2),
                hr_rest=rests[i],
                band=spec.band,
                noise=MeasurementNoise(seed=seed * 100_003 + i) if noise else None,
                drift=drift_p,
                name=f"cohort-{spec.exercise.value}-{i}",
            )
        )
    return out
