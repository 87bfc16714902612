"""The benchmark's floor: the best open-loop ER sequence for a known switch model and profile.

The switch-model benchmark (``docs/thesis.md``, "The switch-model benchmark") scores a
controller by the RMSE between HR_T and the true HR over the 180 ticks of the 30-min
profile. Its *floor* is the best open-loop ER sequence found with full knowledge of the
plant and of the whole profile: no causal controller can be expected to beat it by more
than an optimiser's tolerance. This module finds it and replays it.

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

The method
----------
The cost ``J(u) = sum_k (y[k] - r[k])^2`` is discontinuous (the rows switch) and piecewise
quadratic. Two facts make it tractable:

1. For a fixed *mode sequence* ``m`` the recursion is linear time-varying and starts
   from rest, so ``y = M(m) u`` with ``M`` lower triangular, and on the box
   ``u_k in I(m_k)`` (the ER interval of row ``m_k`` inside the band) ``J`` is a convex
   quadratic. Its exact minimiser is found by a primal active-set method for
   bound-constrained least squares (Nocedal and Wright, *Numerical Optimization*, 2nd ed.,
   2006, section 16.5; the same problem as Stark and Parker's BVLS), warm-started from the
   current sequence. The intervals are closed 1e-9 Hz clear of the thresholds (see
   :meth:`FloorProblem.intervals`), so that every point of the box has the mode it was
   solved for, in this module and in the plant object.
2. As a function of one ``u_k`` with all the others fixed, ``J`` is piecewise quadratic
   with (at most) three pieces, one per row: the tail after ``k`` responds affinely to
   the new ``y[k]`` and ``u[k]`` through the fixed rows of the later ticks. Each piece
   is minimised exactly on its interval, so a *coordinate sweep* (``k = 0 .. N-1``,
   accepting only decreases) lets modes change and never increases ``J``.

A *local search* alternates sweeps and mode-fixed QPs until neither improves ``J`` by more
than a relative 1e-10: the result is a point that (to that tolerance) no single-coordinate
change (including a change of row) and no continuous move within its mode sequence can
improve. Starts: constant ERs over the band, a one-step greedy sequence (each ``u[k]``
minimising ``(y[k] - r[k])^2`` exactly given the past), random sequences, and any
sequences the caller passes (e.g. the ER_T of closed-loop runs, so the floor is never
worse than them). The best point is then improved by an *iterated local search*
(Lourenço, Martin and Stützle, "Iterated local search", in *Handbook of Metaheuristics*,
2003): a random window of up to 16 ticks is re-drawn (uniformly in the band, or moved
into one row's interval), the local search runs again over that window widened by 8 ticks
before and 24 after (the plants' slow pole, about 0.8 per tick, makes a change felt for
~20 ticks), and a result that is better is polished by a local search over the whole
sequence and kept.
Everything is seeded: the result is a deterministic function of the inputs and ``seed``
unless the wall-clock budget stops the search first (``FloorResult.stopped_by_time`` says
so).

The optimum is global for its mode sequence but the search over the 3^180 mode sequences
is heuristic: the floor is an upper bound on the true optimum.

References
----------
``docs/thesis.md``, "The switch-model benchmark (this project's fixed scenario)" and
"HR model"; thesis, section "Simulation Study" (the switch models).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from cardiopace.science._checks import as_1d_finite, check_band, check_positive
from cardiopace.science.controllers import ControlContext
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import TS, exercise_spec
from cardiopace.science.profile import THESIS_PROFILE, HrProfile
from cardiopace.sim.subjects import switch_model

__all__ = [
    "FloorProblem",
    "FloorResult",
    "OracleController",
    "coordinate_sweep",
    "floor_problem",
    "local_search",
    "mode_qp",
    "mode_sequence",
    "optimise_floor",
    "simulate_switch",
    "window_search",
]

_OPEN_EPS = 1e-9
"""Hz: how far from the thresholds the rows' intervals are closed (see ``intervals``)."""

_REL_TOL = 1e-10
"""Relative decrease of the cost below which a local search stops."""

_RATE_TOL = 1e-9
"""Hz: slack of the rate-limit check (the QP solver's sequences are held 1e-9 inside)."""

_MARGIN_BEFORE = 8
_MARGIN_AFTER = 24
"""Ticks around a perturbed window that the iterated local search re-optimises."""


# --------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------


def _check_rows(theta_rows: ArrayLike) -> NDArray[np.float64]:
    rows = np.asarray(theta_rows, dtype=np.float64)
    if rows.shape != (3, 4) or not np.all(np.isfinite(rows)):
        raise InvalidInputError(f"theta_rows must be a finite 3 x 4 array, got shape {rows.shape}")
    return rows


def _check_thresholds(lo: float, hi: float) -> tuple[float, float]:
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise InvalidInputError(f"switch thresholds must satisfy 0 < lo < hi, got ({lo}, {hi})")
    return float(lo), float(hi)


def _check_er(u: ArrayLike, name: str, band: tuple[float, float] | None) -> NDArray[np.float64]:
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
    arr = _check_er(u, "u", None if band is None else check_band(band, "band"))
    return _simulate(rows, lo, hi, arr)


def _simulate(
    rows: NDArray[np.float64], lo: float, hi: float, u: NDArray[np.float64]
) -> NDArray[np.float64]:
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
        arr = _check_er(u, name, self.band)
        if arr.size != self.n:
            raise InvalidInputError(f"{name} must have {self.n} samples, got {arr.size}")
        if self.max_step is not None and arr.size > 1:
            steps = np.abs(np.diff(arr))
            k = int(np.argmax(steps))
            if steps[k] > self.max_step + _RATE_TOL:
                raise InvalidInputError(
                    f"{name} must change by at most {self.max_step} Hz per tick, got "
                    f"{steps[k]:.6g} Hz from index {k} to {k + 1}"
                )
        return arr

    def hr(self, u: ArrayLike) -> NDArray[np.float64]:
        """True HR (bpm) after each ER of ``u`` (Hz)."""
        arr = self.check_sequence(u)
        return self.hr_rest + _simulate(self.theta_rows, self.switch_lo, self.switch_hi, arr)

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
        e = _simulate(self.theta_rows, self.switch_lo, self.switch_hi, u) - self.target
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


# --------------------------------------------------------------------------------------
# Linear algebra (small, single-threaded on purpose)
# --------------------------------------------------------------------------------------


def _response_matrices(
    rows: NDArray[np.float64], modes: NDArray[np.int_]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Responses ``G`` and ``H`` (N x N) of the mode-fixed recursion.

    ``G[t, k]``: y[t] after a unit y[k] (nothing else), so ``G[k, k] = 1``.
    ``H[t, k]``: y[t] after a unit u[k] entering through ``b2`` of tick ``k + 1`` only.
    Both depend only on the modes of ticks ``> k``; ``M = G diag(b1(m)) + H`` maps ``u``
    to ``y``.
    """
    n = modes.size
    p = rows[modes]
    g = np.zeros((n, n))
    h = np.zeros((n, n))
    for t in range(n):
        a1, a2, _, b2 = p[t]
        if t >= 1:
            g[t, :t] = -a1 * g[t - 1, :t]
            h[t, :t] = -a1 * h[t - 1, :t]
            h[t, t - 1] += b2
        if t >= 2:
            g[t, : t - 1] -= a2 * g[t - 2, : t - 1]
            h[t, : t - 1] -= a2 * h[t - 2, : t - 1]
        g[t, t] = 1.0
    return g, h


def _gram(m: NDArray[np.float64]) -> NDArray[np.float64]:
    # Products in blocks of 8 columns: OpenBLAS threads a whole 180^3 product, and its
    # threads were seen to make these tiny products 15-400x slower on the loaded 2-core
    # machine (as noted for SB10AD in cardiopace.science.hinf).
    n = m.shape[1]
    q = np.empty((n, n))
    for i in range(0, n, 8):
        q[i : i + 8] = m[:, i : i + 8].T @ m
    return 0.5 * (q + q.T)


def _cholesky(a: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Lower Cholesky factor by columns (matrix-vector products only), None if not PD.

    LAPACK's threaded ``potrf`` is faster on an idle machine but has the same
    thread-contention tail as the products above.
    """
    n = a.shape[0]
    low = np.zeros_like(a)
    for j in range(n):
        c = a[j:, j] - low[j:, :j] @ low[j, :j]
        d = float(c[0])
        if not d > 0.0:
            return None
        low[j:, j] = c / math.sqrt(d)
    return low


def _solve_spd(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    low = _cholesky(a)
    if low is None:
        return np.asarray(np.linalg.lstsq(a, b, rcond=None)[0], dtype=np.float64)
    z = solve_triangular(low, b, lower=True, check_finite=False)
    return np.asarray(solve_triangular(low.T, z, lower=False, check_finite=False))


def _box_lsq(
    q: NDArray[np.float64],
    c: NDArray[np.float64],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    x0: NDArray[np.float64],
    max_iter: int,
) -> NDArray[np.float64]:
    """Minimise ``x'Qx/2 - c'x`` on ``lower <= x <= upper`` by a primal active set.

    Warm-started at ``x0`` (clipped); each iteration minimises over the free variables
    with the others at their bounds, steps to the first blocking bound, or releases the
    bound with the most negative multiplier (Nocedal and Wright 2006, algorithm 16.3).
    The objective never increases.
    """
    x = np.clip(x0, lower, upper)
    g = q @ x - c
    at_lo = (x <= lower) & (g > 0)
    at_up = (x >= upper) & (g < 0)
    fixed = at_lo | at_up
    x[at_lo] = lower[at_lo]
    x[at_up] = upper[at_up]
    scale = 1.0 + float(np.max(np.abs(c)))
    for _ in range(max_iter):
        free = np.flatnonzero(~fixed)
        if free.size:
            fx = np.flatnonzero(fixed)
            rhs = c[free] - q[np.ix_(free, fx)] @ x[fx]
            xf = _solve_spd(q[np.ix_(free, free)], rhs)
            p = xf - x[free]
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(
                    p < 0,
                    (lower[free] - x[free]) / p,
                    np.where(p > 0, (upper[free] - x[free]) / p, 1.0),
                )
            alpha = float(np.min(ratio)) if ratio.size else 1.0
            if alpha < 1.0:
                alpha = max(alpha, 0.0)
                x[free] += alpha * p
                blocking = free[ratio <= alpha]
                for b in blocking.tolist():
                    x[b] = lower[b] if x[b] - lower[b] <= upper[b] - x[b] else upper[b]
                    fixed[b] = True
                continue
            x[free] = xf
        g = q @ x - c
        lam = np.where(x <= lower, g, -g)
        lam[~fixed] = np.inf
        i = int(np.argmin(lam))
        if not lam[i] < -1e-10 * scale:
            break
        fixed[i] = False
    return x


# --------------------------------------------------------------------------------------
# The two moves
# --------------------------------------------------------------------------------------


def mode_qp(problem: FloorProblem, u: ArrayLike) -> NDArray[np.float64]:
    """Best sequence with the same rows as ``u``: the exact mode-fixed QP.

    For the mode sequence ``m`` of ``u``, minimises ``||M(m) v - r||^2`` over
    ``v_k in I(m_k)`` (see the module docstring). Returns the better of ``u`` and the
    solution by evaluated cost, so the cost never increases.

    Parameters
    ----------
    problem : FloorProblem
    u : array_like, Hz
        Inside the band, ``problem.n`` samples.

    Returns
    -------
    ndarray, Hz
    """
    arr = problem.check_sequence(u)
    return _mode_qp(problem, arr, problem._cost(arr))[0]


def _mode_qp(
    problem: FloorProblem,
    u: NDArray[np.float64],
    cost: float,
    window: tuple[int, int] | None = None,
) -> tuple[NDArray[np.float64], float]:
    """The mode-fixed QP over all ticks, or over ``window = (a, b)`` with the rest fixed."""
    modes = problem._modes(u)
    rows = problem.theta_rows
    g, h = _response_matrices(rows, modes)
    m = g * rows[modes, 2][None, :] + h
    iv = problem.intervals()
    lower, upper = iv[modes, 0], iv[modes, 1]
    a, b = (0, u.size) if window is None else window
    mw = m[:, a:b]
    # the response to the ERs outside the window is fixed: y = M_w u_w + (y - M_w u_w)
    rhs = problem.target - (m @ u - mw @ u[a:b])
    if problem.max_step is None:
        vw = _box_lsq(_gram(mw), mw.T @ rhs, lower[a:b], upper[a:b], u[a:b], max_iter=4 * (b - a))
    else:
        sol = _rate_lsq(_gram(mw), mw.T @ rhs, lower, upper, u, (a, b), problem.max_step)
        if sol is None:
            return u, cost
        vw = sol
    v = u.copy()
    v[a:b] = np.clip(vw, lower[a:b], upper[a:b])
    if problem.max_step is not None and np.any(np.abs(np.diff(v)) > problem.max_step + _RATE_TOL):
        return u, cost
    cv = problem._cost(v)
    if cv < cost and np.array_equal(problem._modes(v), modes):
        return v, cv
    return u, cost


def _rate_lsq(
    q: NDArray[np.float64],
    c: NDArray[np.float64],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    u: NDArray[np.float64],
    window: tuple[int, int],
    max_step: float,
) -> NDArray[np.float64] | None:
    """Minimise ``x'Qx/2 - c'x`` over ``u[a:b]`` within the rows' intervals and the rate
    limit (also against the fixed neighbours ``u[a-1]`` and ``u[b]``), by OSQP.

    The rate limit is imposed 1e-9 Hz tighter than ``max_step`` so that the solver's
    tolerance cannot break it; None if OSQP does not solve the problem.
    """
    import osqp
    import scipy.sparse as sp

    a, b = window
    n = b - a
    s = max_step - _RATE_TOL
    lo_x, hi_x = lower[a:b].copy(), upper[a:b].copy()
    if a >= 1:  # the fixed ER before the window
        lo_x[0] = max(lo_x[0], u[a - 1] - s)
        hi_x[0] = min(hi_x[0], u[a - 1] + s)
    if b < u.size:  # the fixed ER after it
        lo_x[-1] = max(lo_x[-1], u[b] - s)
        hi_x[-1] = min(hi_x[-1], u[b] + s)
    if np.any(lo_x > hi_x):
        return None
    diff = np.eye(n - 1, n, k=1) - np.eye(n - 1, n)  # (D x)[k] = x[k+1] - x[k]
    big_a = sp.csc_matrix(np.vstack([np.eye(n), diff]))
    lo_c = np.concatenate([lo_x, np.full(n - 1, -s)])
    hi_c = np.concatenate([hi_x, np.full(n - 1, s)])
    prob = osqp.OSQP()
    prob.setup(
        sp.csc_matrix(np.triu(q)),
        -c,
        big_a,
        lo_c,
        hi_c,
        verbose=False,
        eps_abs=1e-10,
        eps_rel=1e-10,
        max_iter=50_000,
        # no polishing: at 1e-10 the ADMM solution needs none, OSQP 1.x prints "Polishing
        # not needed" on every solve with no active set whatever `verbose` says
        # (osqp/osqp#785), and a polished solution can be accepted far outside the
        # tolerances (osqp/osqp#790)
        polishing=False,
    )
    prob.warm_start(x=np.clip(u[a:b], lo_x, hi_x))
    res = prob.solve(raise_error=False)
    x = np.asarray(res.x, dtype=np.float64)
    if res.info.status_val not in (1, 2) or not np.all(np.isfinite(x)):
        return None
    return x


def coordinate_sweep(problem: FloorProblem, u: ArrayLike) -> NDArray[np.float64]:
    """One forward sweep of exact single-coordinate minimisations (rows may change).

    For ``k = 0 .. N-1`` in turn, ``u[k]`` is replaced by the minimiser of the cost over
    the band with all the other ERs fixed. That cost is piecewise quadratic in ``u[k]``
    with one piece per row; each piece is minimised exactly on its interval and the
    best is taken if it decreases the cost. The cost never increases.

    Parameters
    ----------
    problem : FloorProblem
    u : array_like, Hz
        Inside the band, ``problem.n`` samples.

    Returns
    -------
    ndarray, Hz
    """
    arr = problem.check_sequence(u)
    return _sweep(problem, arr)[0]


def _sweep(
    problem: FloorProblem, u0: NDArray[np.float64], window: tuple[int, int] | None = None
) -> tuple[NDArray[np.float64], float]:
    rows = problem.theta_rows
    r = problem.target
    iv = problem.intervals().tolist()
    p = rows.tolist()
    step = None if problem.max_step is None else problem.max_step - _RATE_TOL
    u = u0.copy()
    modes = problem._modes(u)
    y = _simulate(rows, problem.switch_lo, problem.switch_hi, u)
    g_mat, h_mat = _response_matrices(rows, modes)
    n = u.size
    e = y - r
    cost = float(e @ e)
    for k in range(*((0, n) if window is None else window)):
        # G and H columns of tick k depend only on the modes after k: accepted changes
        # at earlier ticks leave them valid.
        gk = g_mat[k + 1 :, k]
        hk = h_mat[k + 1 :, k]
        yk, uk = float(y[k]), float(u[k])
        w = e[k + 1 :] - gk * yk - hk * uk  # tail residual with y[k] = u[k] = 0
        ww, wg, wh = float(w @ w), float(w @ gk), float(w @ hk)
        gg, gh, hh = float(gk @ gk), float(gk @ hk), float(hk @ hk)
        y1 = float(y[k - 1]) if k >= 1 else 0.0
        y2 = float(y[k - 2]) if k >= 2 else 0.0
        up = float(u[k - 1]) if k >= 1 else 0.0
        best_val, best_u, best_y = cost, uk, yk
        head = cost - float(e[k:] @ e[k:])  # cost of the ticks before k
        lo_k, hi_k = -math.inf, math.inf
        if step is not None:  # the rate limit against both neighbours
            if k >= 1:
                lo_k, hi_k = up - step, up + step
            if k + 1 < n:
                lo_k = max(lo_k, float(u[k + 1]) - step)
                hi_k = min(hi_k, float(u[k + 1]) + step)
        for j in range(3):
            lo_j, hi_j = max(iv[j][0], lo_k), min(iv[j][1], hi_k)
            if lo_j > hi_j:
                continue
            a1, a2, b1, b2 = p[j]
            al = -a1 * y1 - a2 * y2 + b2 * up  # y[k] = al + b1 u[k]
            c0 = al - r[k]
            # cost of ticks >= k:  A + 2 B v + C v^2
            big_a = c0 * c0 + ww + 2.0 * al * wg + al * al * gg
            big_b = c0 * b1 + wg * b1 + wh + al * (gg * b1 + gh)
            big_c = b1 * b1 * (1.0 + gg) + 2.0 * b1 * gh + hh
            if big_c > 0.0:
                v = min(max(-big_b / big_c, lo_j), hi_j)
            else:
                v = lo_j if big_b > 0.0 else hi_j
            val = head + big_a + 2.0 * big_b * v + big_c * v * v
            if val < best_val - 1e-12 * (1.0 + best_val):
                best_val, best_u, best_y = val, v, al + b1 * v
        if best_u != uk:
            y[k] = best_y
            y[k + 1 :] += gk * (best_y - yk) + hk * (best_u - uk)
            u[k] = best_u
            e = y - r
            cost = float(e @ e)
    # re-evaluate from scratch: the incremental updates accumulate rounding
    final = problem._cost(u)
    if final > problem._cost(u0):
        return u0.copy(), problem._cost(u0)
    return u, final


def local_search(
    problem: FloorProblem, u: ArrayLike, *, max_rounds: int = 100
) -> NDArray[np.float64]:
    """Alternate :func:`coordinate_sweep` and :func:`mode_qp` to a local optimum.

    Stops when a round (one sweep and one QP) decreases the cost by less than a relative
    1e-10, or after ``max_rounds``. The cost never increases.
    """
    arr = problem.check_sequence(u)
    return _local(problem, arr, problem._cost(arr), max_rounds, math.inf)[0]


def window_search(
    problem: FloorProblem,
    u: ArrayLike,
    window: tuple[int, int],
    *,
    max_rounds: int = 50,
) -> tuple[NDArray[np.float64], float]:
    """:func:`local_search` over ``u[a:b]`` only, the ERs outside ``window = (a, b)`` fixed.

    The receding-horizon references (:mod:`cardiopace.sim.receding`) re-plan the ticks
    ahead with the ones already performed fixed; the iterated local search of
    :func:`optimise_floor` uses the same windows. Returns the sequence and its
    :meth:`FloorProblem.cost`; the cost never increases.

    Raises
    ------
    InvalidInputError
        ``u`` of the wrong length, outside the band or the rate limit, or a window that
        is empty or not inside ``0 .. problem.n``.
    """
    arr = problem.check_sequence(u)
    a, b = window
    if not (isinstance(a, int) and isinstance(b, int) and 0 <= a < b <= problem.n):
        raise InvalidInputError(f"window must satisfy 0 <= a < b <= {problem.n}, got {window}")
    return _local(problem, arr, problem._cost(arr), max_rounds, math.inf, (a, b))


def _local(
    problem: FloorProblem,
    u: NDArray[np.float64],
    cost: float,
    max_rounds: int,
    deadline: float,
    window: tuple[int, int] | None = None,
) -> tuple[NDArray[np.float64], float]:
    for _ in range(max_rounds):
        v, cv = _sweep(problem, u, window)
        v, cv = _mode_qp(problem, v, cv, window)
        if not cv < cost:
            break
        done = cost - cv <= _REL_TOL * cost
        u, cost = v, cv
        if done or time.perf_counter() > deadline:
            break
    return u, cost


# --------------------------------------------------------------------------------------
# The floor
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FloorResult:
    """The best open-loop sequence found for one case.

    Attributes
    ----------
    rmse_bpm : float, bpm
        RMSE HR_T vs HR over the scored ticks.
    er : ndarray, Hz
        ER of each tick (inside the band); the last one, which changes no scored HR,
        holds the one before.
    hr : ndarray, bpm
        True HR at each tick (``hr[0]`` the resting HR), as
        :func:`cardiopace.sim.loop.run_closed_loop` records it.
    hr_target : ndarray, bpm
        HR_T of each tick.
    case : str
        ``"<subject>-<exercise>"``.
    method : str
        A one-line description of the search.
    best_start : str
        Label of the start whose descendant won.
    starts : tuple of (str, float, float)
        Each start's label, RMSE before and after its local search (bpm).
    perturbations : int
        Iterated-local-search steps run.
    improvements : int
        Of those, how many improved the best.
    seed : int
    wall_s : float, s
    stopped_by_time : bool
        True if ``time_budget_s`` ended the search (the result then depends on speed).
    details : dict
        ``starts_s`` (s spent refining the starts), ``n_starts``, ``n_perturb``.
    """

    rmse_bpm: float
    er: NDArray[np.float64]
    hr: NDArray[np.float64]
    hr_target: NDArray[np.float64]
    case: str
    method: str
    best_start: str
    starts: tuple[tuple[str, float, float], ...]
    perturbations: int
    improvements: int
    seed: int
    wall_s: float
    stopped_by_time: bool
    details: dict[str, Any] = field(default_factory=dict)


def _greedy(problem: FloorProblem) -> NDArray[np.float64]:
    """Each ER minimising the next tick's squared error exactly, given the past."""
    p = problem.theta_rows.tolist()
    iv = problem.intervals().tolist()
    u = np.empty(problem.n)
    y1 = y2 = up = 0.0
    step = problem.max_step
    for k, rk in enumerate(problem.target.tolist()):
        best = (math.inf, 0.0, 0.0)
        lo_k, hi_k = -math.inf, math.inf
        if step is not None and k >= 1:
            lo_k, hi_k = up - step + _RATE_TOL, up + step - _RATE_TOL
        for j in range(3):
            lo_j, hi_j = max(iv[j][0], lo_k), min(iv[j][1], hi_k)
            if lo_j > hi_j:
                continue
            a1, a2, b1, b2 = p[j]
            al = -a1 * y1 - a2 * y2 + b2 * up
            v = min(max((rk - al) / b1, lo_j), hi_j) if b1 != 0.0 else lo_j
            yk = al + b1 * v
            if (yk - rk) ** 2 < best[0]:
                best = ((yk - rk) ** 2, v, yk)
        u[k] = best[1]
        y2, y1, up = y1, best[2], best[1]
    return u


def _perturb(
    problem: FloorProblem, u: NDArray[np.float64], rng: np.random.Generator
) -> tuple[NDArray[np.float64], tuple[int, int]]:
    """Re-draw a random window of ticks; return the sequence and the window to re-optimise.

    The window to re-optimise reaches ``_MARGIN_BEFORE`` ticks before and
    ``_MARGIN_AFTER`` after the re-drawn ticks: the plants' slow pole (about 0.8 per
    tick) makes a change felt over ~20 ticks after it.
    """
    v = u.copy()
    n = v.size
    length = int(rng.integers(1, min(16, n) + 1))
    k0 = int(rng.integers(0, n - length + 1))
    lo_b, hi_b = problem.band
    if rng.random() < 0.5:
        v[k0 : k0 + length] = rng.uniform(lo_b, hi_b, length)
    else:
        iv = problem.intervals()
        ok = np.flatnonzero(iv[:, 0] <= iv[:, 1])
        j = int(rng.choice(ok))
        v[k0 : k0 + length] = np.clip(v[k0 : k0 + length], iv[j, 0], iv[j, 1])
    if problem.max_step is not None:
        # back inside the rate limit; the projection can drag the ticks after the window
        # until they catch up, so the re-optimised window reaches as far as it changed
        w = problem.project(v)
        changed = np.flatnonzero(np.abs(w - u) > 0.0)
        end = int(changed[-1]) + 1 if changed.size else k0 + length
        return w, (max(0, k0 - _MARGIN_BEFORE), min(n, max(end, k0 + length) + _MARGIN_AFTER))
    return v, (max(0, k0 - _MARGIN_BEFORE), min(n, k0 + length + _MARGIN_AFTER))


def optimise_floor(
    subject: str,
    exercise: str,
    *,
    starts: Sequence[ArrayLike] | None = None,
    seed: int = 0,
    time_budget_s: float = 20.0,
    n_random: int = 4,
    n_perturb: int = 800,
    hr_rest: float = 70.0,
    profile: HrProfile = THESIS_PROFILE,
    max_step_hz: float | None = None,
) -> FloorResult:
    """The best open-loop ER sequence of a benchmark case (the floor).

    Parameters
    ----------
    subject : str
        'S1' or 'S2'.
    exercise : str
        'walking', 'cycling' or 'rowing'.
    starts : sequence of array_like, Hz, optional
        Extra starting sequences (``N`` samples inside the band), e.g. the ER_T of
        closed-loop runs: the floor is then never worse than any of them.
    seed : int
        Seeds the random starts and perturbations.
    time_budget_s : float, s
        Wall-clock cap on the whole search (> 0). The starts are always refined at least
        by one local-search round each; the iterated local search stops at the cap.
    n_random : int
        Random starts (uniform in the band), >= 0.
    n_perturb : int
        Iterated-local-search steps, >= 0.
    hr_rest : float, bpm
    profile : HrProfile
    max_step_hz : float, optional, Hz
        A rate limit on the sequence (``|u[k] - u[k-1]| <= max_step_hz`` from the second
        tick on, as the safety supervisor limits every cue after the first): the floor
        of the controllers that run under it. Starts are projected into it
        (:meth:`FloorProblem.project`). None: the benchmark's floor, without a limit.

    Returns
    -------
    FloorResult

    Raises
    ------
    InvalidInputError
        Unknown subject or exercise, a start of the wrong length or outside the band,
        or a non-positive budget.

    References
    ----------
    ``docs/thesis.md``, "The switch-model benchmark"; the method is in the module
    docstring.
    """
    started = time.perf_counter()
    check_positive(time_budget_s, "time_budget_s", unit="s")
    if n_random < 0 or n_perturb < 0:
        raise InvalidInputError(f"n_random and n_perturb must be >= 0, got {n_random}, {n_perturb}")
    problem = floor_problem(
        subject, exercise, hr_rest=hr_rest, profile=profile, max_step_hz=max_step_hz
    )
    n_ticks = problem.n + 1
    user = []
    for i, s in enumerate(starts or ()):
        arr = _check_er(s, f"starts[{i}]", problem.band)
        if arr.size != n_ticks:
            raise InvalidInputError(f"starts[{i}] must have {n_ticks} samples, got {arr.size}")
        user.append(problem.project(arr[:-1]))  # the last ER changes no scored HR
    deadline = started + time_budget_s
    rng = np.random.default_rng(seed)

    lo_b, hi_b = problem.band
    iv = problem.intervals()
    labelled: list[tuple[str, NDArray[np.float64]]] = [
        (f"given[{i}]", s) for i, s in enumerate(user)
    ]
    labelled.append(("greedy", _greedy(problem)))
    constants = sorted(
        {lo_b, hi_b, *(0.5 * (a + b) for a, b in iv if a <= b), *np.linspace(lo_b, hi_b, 5)}
    )
    labelled += [(f"constant {c:.4g} Hz", np.full(problem.n, c)) for c in constants]
    labelled += [(f"random[{i}]", rng.uniform(lo_b, hi_b, problem.n)) for i in range(n_random)]
    labelled = [(label, problem.project(u0)) for label, u0 in labelled]

    best_u = labelled[0][1]
    best_c = math.inf
    best_label = labelled[0][0]
    report: list[tuple[str, float, float]] = []
    for label, u0 in labelled:
        c0 = problem._cost(u0)
        # at least one round per start, even past the deadline
        u, c = _local(problem, u0, c0, 100, max(deadline, time.perf_counter()))
        report.append((label, problem.rmse_of(c0), problem.rmse_of(c)))
        if c < best_c:
            best_u, best_c, best_label = u, c, label

    starts_s = time.perf_counter() - started
    done = improved = 0
    stopped = False
    for _ in range(n_perturb):
        if time.perf_counter() > deadline:
            stopped = True
            break
        v0, window = _perturb(problem, best_u, rng)
        v, cv = _local(problem, v0, problem._cost(v0), 100, deadline, window)
        done += 1
        if cv < best_c * (1.0 - _REL_TOL):
            # polish over the whole sequence before accepting
            best_u, best_c = _local(problem, v, cv, 100, deadline)
            improved += 1
    stopped = stopped or time.perf_counter() > deadline

    return FloorResult(
        rmse_bpm=problem.rmse_of(best_c),
        er=np.append(best_u, best_u[-1]),
        hr=np.concatenate([[problem.hr_rest], problem.hr(best_u)]),
        hr_target=np.array([profile.target(k * TS) for k in range(n_ticks)]),
        case=problem.name,
        method=(
            "multi-start local search (exact coordinate sweeps + mode-fixed box QPs) "
            "and iterated local search"
            + ("" if max_step_hz is None else f", rate limit {max_step_hz:g} Hz per tick")
        ),
        best_start=best_label,
        starts=tuple(report),
        perturbations=done,
        improvements=improved,
        seed=seed,
        wall_s=time.perf_counter() - started,
        stopped_by_time=stopped,
        details={"starts_s": starts_s, "n_starts": len(labelled), "n_perturb": n_perturb},
    )


# --------------------------------------------------------------------------------------
# Replay
# --------------------------------------------------------------------------------------


class OracleController:
    """Replays a precomputed ER sequence by tick: open loop, for the benchmark only.

    It ignores the HR and the cadence it is given; at ``t`` it returns ``er[t / ts]``. It
    is the floor's sequence in the form of a :class:`cardiopace.science.controllers.Controller`
    so that :func:`cardiopace.sim.loop.run_closed_loop` scores it like any controller. It
    knows the plant and the profile in advance and must never drive a person.

    Parameters
    ----------
    er : array_like, Hz
        One ER per tick (e.g. ``FloorResult.er``), > 0.
    """

    name = "oracle"

    def __init__(self, er: ArrayLike) -> None:
        arr = as_1d_finite(er, "er", min_len=1)
        if np.any(arr <= 0):
            raise InvalidInputError("er must be > 0 Hz")
        self.er = arr
        self._ctx: ControlContext | None = None

    def reset(self, context: ControlContext) -> None:
        """Start the replay; every ER must lie inside ``context.band``."""
        _check_er(self.er, "er", context.band)
        self._ctx = context

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        """ER of the tick ``t / ts`` (Hz); ``t`` must be a tick of the sequence."""
        if self._ctx is None:
            raise InvalidInputError(f"{self.name}: call reset(context) before update()")
        x = t / self._ctx.ts
        k = round(x)
        if not (math.isfinite(x) and abs(x - k) <= 1e-6 and 0 <= k < self.er.size):
            raise InvalidInputError(
                f"t must be a tick k ts with 0 <= k < {self.er.size}, got t = {t} s"
            )
        return float(self.er[k])
