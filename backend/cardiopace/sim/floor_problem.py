"""The floor's problem: one switch-model benchmark case as the floor search sees it.

A :class:`FloorProblem` holds the switch model's three ARX rows, its thresholds, the band,
the rate limit and the targets; :func:`floor_problem` builds it for a benchmark case, and
:func:`simulate_switch` runs the switch model open loop. The search over it is
:mod:`cardiopace.sim.floor_search`, the floor itself :mod:`cardiopace.sim.oracle`.

Timing (as in :func:`cardiopace.sim.loop.run_closed_loop`): after the rest phase at
ER = 0 (ΔHR = 0, previous ER = 0), at tick ``k = 0 .. N-1`` the ER ``u[k]`` is applied for
one sample time, and the ΔHR at the end of that period is ``y[k]``::

    y[k] = -a1(m_k) y[k-1] - a2(m_k) y[k-2] + b1(m_k) u[k] + b2(m_k) u[k-1]

with the row ``m_k`` of the switch model chosen by ``u[k]``, the most recently applied ER
(row 0 if ``u <= lo``, row 1 if ``lo < u <= hi``, row 2 if ``u > hi``). The HR at tick
``k`` is scored against ``HR_T(k Ts)``: at ``k = 0`` it is the resting HR (ΔHR = 0), an
error no sequence can change, and for ``k >= 1`` it is ``y[k-1]``. So the search is over
``u[0 .. N-2]`` with the targets ``ΔHR_T((k + 1) Ts)`` (the :class:`FloorProblem`), and the
first tick's error is added as a constant; ``u[N-1]`` changes no scored HR (the floor's
sequence holds ``u[N-2]`` there).

References
----------
``docs/thesis.md``, "The switch-model benchmark (this project's fixed scenario)" and
"HR model"; thesis, section "Simulation Study" (the switch models)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_band, check_positive
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import TS, exercise_spec
from cardiopace.science.profile import THESIS_PROFILE, HrProfile
from cardiopace.sim.subjects import switch_model

__all__ = [
    "RATE_TOL",
    "FloorProblem",
    "check_er",
    "floor_problem",
    "mode_sequence",
    "simulate_switch",
    "switch_response",
]

_OPEN_EPS = 1e-9
"""Hz: how far from the thresholds the rows' intervals are closed (see ``intervals``)."""

RATE_TOL = 1e-9
"""Hz: slack of the rate-limit check (the QP solver's sequences are held 1e-9 inside)."""


def _check_rows(theta_rows: ArrayLike) -> NDArray[np.float64]:
    rows = np.asarray(theta_rows, dtype=np.float64)
    if rows.shape != (3, 4) or not np.all(np.isfinite(rows)):
        raise InvalidInputError(f"theta_rows must be a finite 3 x 4 array, got shape {rows.shape}")
    return rows


def _check_thresholds(lo: float, hi: float) -> tuple[float, float]:
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise InvalidInputError(f"switch thresholds must satisfy 0 < lo < hi, got ({lo}, {hi})")
    return float(lo), float(hi)


def check_er(u: ArrayLike, name: str, band: tuple[float, float] | None) -> NDArray[np.float64]:
    """``u`` as a finite 1-d array of ERs, >= 0 Hz or inside ``band``; raises otherwise."""
    arr = as_1d_finite(u, name, min_len=1)
    if band is None:
        if np.any(arr < 0):
            k = int(np.flatnonzero(arr < 0)[0])
            raise InvalidInputError(f"{name} must be >= 0 Hz, got {arr[k]} at index {k}")
    else:
        lo, hi = band
        bad = np.flatnonzero((arr < lo) | (arr > hi))
        if bad.size:
            k = int(bad[0])
            raise InvalidInputError(
                f"{name} must satisfy {lo} <= ER <= {hi} Hz (the band), got {arr[k]} at index {k}"
            )
    return arr


def mode_sequence(u: ArrayLike, lo: float, hi: float) -> NDArray[np.int_]:
    """Row index (0, 1 or 2) of the switch model selected by each ER.

    Parameters
    ----------
    u : array_like, Hz
    lo, hi : float, Hz
        Thresholds: row 0 if ``u <= lo``, row 1 if ``lo < u <= hi``, row 2 if ``u > hi``.

    Returns
    -------
    ndarray of int
    """
    lo, hi = _check_thresholds(lo, hi)
    arr = np.asarray(u, dtype=np.float64)
    return np.where(arr <= lo, 0, np.where(arr <= hi, 1, 2))


def simulate_switch(
    theta_rows: ArrayLike,
    lo: float,
    hi: float,
    u: ArrayLike,
    *,
    band: tuple[float, float] | None = None,
) -> NDArray[np.float64]:
    """ΔHR after each ER of ``u``, from rest, of a switch model.

    Parameters
    ----------
    theta_rows : array_like, shape (3, 4)
        ``[a1, a2, b1, b2]`` of the three rows (convention of ``docs/thesis.md``:
        ``y[t] = -a1 y[t-1] - a2 y[t-2] + b1 u[t-1] + b2 u[t-2]``).
    lo, hi : float, Hz
        Row thresholds.
    u : array_like, Hz
        ER applied in each sample period, >= 0 (inside ``band`` if given).
    band : tuple of float, Hz, optional
        If given, every ER must lie inside it.

    Returns
    -------
    ndarray, bpm
        ``y[k]``, the ΔHR at the end of the period in which ``u[k]`` was applied, starting
        from ΔHR = 0 and ER = 0 (as :class:`cardiopace.sim.subjects.SwitchModelPlant`
        after its rest phase).

    References
    ----------
    ``docs/thesis.md``, "HR model" and "The switch-model benchmark".
    """
    rows = _check_rows(theta_rows)
    lo, hi = _check_thresholds(lo, hi)
    arr = check_er(u, "u", None if band is None else check_band(band, "band"))
    return switch_response(rows, lo, hi, arr)


def switch_response(
    rows: NDArray[np.float64], lo: float, hi: float, u: NDArray[np.float64]
) -> NDArray[np.float64]:
    """ΔHR ``y`` of the switch model from rest, for checked rows, thresholds and ERs."""
    # The recursion is inherently sequential; plain floats make the 180 steps ~50 µs.
    p = rows.tolist()
    out = [0.0] * u.size
    y1 = y2 = up = 0.0
    for k, uk in enumerate(u.tolist()):
        a1, a2, b1, b2 = p[0 if uk <= lo else (1 if uk <= hi else 2)]
        yk = -a1 * y1 - a2 * y2 + b1 * uk + b2 * up
        out[k] = yk
        y2, y1, up = y1, yk, uk
    return np.array(out)


@dataclass(frozen=True, slots=True)
class FloorProblem:
    """One benchmark case as the optimiser sees it.

    Attributes
    ----------
    theta_rows : ndarray, shape (3, 4)
    switch_lo, switch_hi : float, Hz
    band : tuple of float, Hz
        ER band; the sequence must stay inside.
    target : ndarray, bpm
        ΔHR target of each ``y[k]``, the HR at the end of tick ``k``'s period:
        ``HR_T((k + 1) Ts) - hr_rest`` in the benchmark (:func:`floor_problem`).
    hr_rest : float, bpm
    name : str
    max_step : float or None, Hz
        Rate limit: ``|u[k] - u[k-1]| <= max_step`` for ``k >= 1`` (the first ER, after
        rest, is free, as the safety supervisor treats the first cue). None: no limit.
    fixed_cost : float, bpm²
        Squared errors of scored samples no ER changes (the benchmark's first tick), added
        by :meth:`rmse`.
    n_scored : int or None
        Number of scored samples for :meth:`rmse` (None: ``n``).
    """

    theta_rows: NDArray[np.float64]
    switch_lo: float
    switch_hi: float
    band: tuple[float, float]
    target: NDArray[np.float64]
    hr_rest: float
    name: str = "switch"
    max_step: float | None = None
    fixed_cost: float = 0.0
    n_scored: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta_rows", _check_rows(self.theta_rows))
        _check_thresholds(self.switch_lo, self.switch_hi)
        check_band(self.band, "band")
        object.__setattr__(self, "target", as_1d_finite(self.target, "target", min_len=1))
        check_positive(self.hr_rest, "hr_rest", unit="bpm")
        if self.max_step is not None:
            check_positive(self.max_step, "max_step", unit="Hz")
            object.__setattr__(self, "max_step", float(self.max_step))
        if not (math.isfinite(self.fixed_cost) and self.fixed_cost >= 0):
            raise InvalidInputError(f"fixed_cost must be finite and >= 0, got {self.fixed_cost}")
        if self.n_scored is not None and self.n_scored < self.target.size:
            raise InvalidInputError(
                f"n_scored must be >= the {self.target.size} targets, got {self.n_scored}"
            )

    def project(self, u: ArrayLike) -> NDArray[np.float64]:
        """``u`` clipped into the band and then, tick by tick, into the rate limit.

        A forward pass: each ER is moved to the nearest value within ``max_step`` of the
        (already projected) previous one. The result is feasible; a feasible ``u`` is
        returned unchanged.
        """
        lo_b, hi_b = self.band
        arr = np.clip(as_1d_finite(u, "u", min_len=1), lo_b, hi_b)
        s = self.max_step
        if s is None:
            return arr
        out = arr.tolist()
        for k in range(1, len(out)):
            out[k] = min(max(out[k], out[k - 1] - s), out[k - 1] + s)
        return np.array(out)

    @property
    def n(self) -> int:
        """Number of scored ticks."""
        return int(self.target.size)

    def intervals(self) -> NDArray[np.float64]:
        """``(3, 2)`` array of each row's closed ER interval inside the band (Hz).

        Each interval stays ``1e-9`` Hz clear of the thresholds on both sides: clear of
        the open left ends so that every point has the row it was solved for, and clear
        of the right ends because the plant applies the *mean* ER over a period, and
        ``(0.42 * 10) / 10 = 0.42000000000000004 > 0.42`` would switch rowing's row at
        ``u = hi`` exactly. A row the band does not reach has ``lower > upper``.
        """
        b0, b1 = self.band
        lo, hi = self.switch_lo, self.switch_hi
        return np.array(
            [
                [b0, min(lo - _OPEN_EPS, b1)],
                [max(lo + _OPEN_EPS, b0), min(hi - _OPEN_EPS, b1)],
                [max(hi + _OPEN_EPS, b0), b1],
            ]
        )

    def check_sequence(self, u: ArrayLike, name: str = "u") -> NDArray[np.float64]:
        """``u`` as an array, or :class:`InvalidInputError` if its length, band or rate is
        wrong."""
        arr = check_er(u, name, self.band)
        if arr.size != self.n:
            raise InvalidInputError(f"{name} must have {self.n} samples, got {arr.size}")
        if self.max_step is not None and arr.size > 1:
            steps = np.abs(np.diff(arr))
            k = int(np.argmax(steps))
            if steps[k] > self.max_step + RATE_TOL:
                raise InvalidInputError(
                    f"{name} must change by at most {self.max_step} Hz per tick, got "
                    f"{steps[k]:.6g} Hz from index {k} to {k + 1}"
                )
        return arr

    def hr(self, u: ArrayLike) -> NDArray[np.float64]:
        """True HR (bpm) after each ER of ``u`` (Hz)."""
        arr = self.check_sequence(u)
        return self.hr_rest + switch_response(self.theta_rows, self.switch_lo, self.switch_hi, arr)

    def cost(self, u: ArrayLike) -> float:
        """Sum of squared tracking errors (bpm²) of ``u``."""
        arr = self.check_sequence(u)
        return self._cost(arr)

    def rmse(self, u: ArrayLike) -> float:
        """RMSE HR_T vs HR (bpm) of ``u`` over all scored samples, as
        :func:`cardiopace.science.metrics.e_rms`."""
        return self.rmse_of(self.cost(u))

    def rmse_of(self, cost: float) -> float:
        """RMSE (bpm) of a sequence whose :meth:`cost` is ``cost`` (bpm²)."""
        n = self.n if self.n_scored is None else self.n_scored
        return math.sqrt((cost + self.fixed_cost) / n)

    def _cost(self, u: NDArray[np.float64]) -> float:
        e = switch_response(self.theta_rows, self.switch_lo, self.switch_hi, u) - self.target
        return float(e @ e)

    def _modes(self, u: NDArray[np.float64]) -> NDArray[np.int_]:
        return np.where(u <= self.switch_lo, 0, np.where(u <= self.switch_hi, 1, 2))


def floor_problem(
    subject: str,
    exercise: str,
    *,
    hr_rest: float = 70.0,
    profile: HrProfile = THESIS_PROFILE,
    ts: float = TS,
    max_step_hz: float | None = None,
) -> FloorProblem:
    """The benchmark case of a thesis subject ('S1', 'S2') and exercise.

    Parameters
    ----------
    subject : str
    exercise : str
        'walking', 'cycling' or 'rowing'.
    hr_rest : float, bpm
        The benchmark uses 70 (noise-free, so the measured HR_rest equals it).
    profile : HrProfile
    ts : float, s
    max_step_hz : float, optional, Hz
        Rate limit of the ER per tick (see :class:`FloorProblem`); None: none.

    Raises
    ------
    InvalidInputError
        Unknown subject or exercise.
    """
    spec = exercise_spec(exercise)
    plant = switch_model(subject, spec.exercise, hr_rest=hr_rest)
    check_positive(ts, "ts", unit="s")
    n = round(profile.duration_s / ts)
    if n < 2:
        raise InvalidInputError(f"the profile must last at least 2 ticks, got {n}")
    target = np.array([profile.target(k * ts) for k in range(n)]) - hr_rest
    # the HR at tick 0 is the resting HR (ΔHR = 0): its error is fixed; y[k] is the HR at
    # tick k + 1 (module docstring)
    return FloorProblem(
        plant.theta_rows.copy(),
        spec.switch_lo,
        spec.switch_hi,
        spec.band,
        target[1:],
        hr_rest,
        name=plant.name,
        max_step=max_step_hz,
        fixed_cost=float(target[0]) ** 2,
        n_scored=n,
    )
