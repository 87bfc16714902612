"""The floor search's moves: mode-fixed box QPs, exact coordinate sweeps, local search.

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
improve.

The starts and the iterated local search around these moves are in
:mod:`cardiopace.sim.oracle`; the problem is :class:`~cardiopace.sim.floor_problem.FloorProblem`.

References
----------
``docs/thesis.md``, "The switch-model benchmark (this project's fixed scenario)" and
"HR model"; thesis, section "Simulation Study" (the switch models)."""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from cardiopace.science.errors import InvalidInputError
from cardiopace.sim.floor_problem import RATE_TOL, FloorProblem, switch_response

__all__ = ["REL_TOL", "coordinate_sweep", "local_search", "mode_qp", "refine", "window_search"]

REL_TOL = 1e-10
"""Relative decrease of the cost below which a local search stops."""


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
    if problem.max_step is not None and np.any(np.abs(np.diff(v)) > problem.max_step + RATE_TOL):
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
    s = max_step - RATE_TOL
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
    step = None if problem.max_step is None else problem.max_step - RATE_TOL
    u = u0.copy()
    modes = problem._modes(u)
    y = switch_response(rows, problem.switch_lo, problem.switch_hi, u)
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
    return refine(problem, arr, problem._cost(arr), max_rounds, math.inf)[0]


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
    :func:`cardiopace.sim.oracle.optimise_floor` uses the same windows. Returns the sequence and its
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
    return refine(problem, arr, problem._cost(arr), max_rounds, math.inf, (a, b))


def refine(
    problem: FloorProblem,
    u: NDArray[np.float64],
    cost: float,
    max_rounds: int,
    deadline: float,
    window: tuple[int, int] | None = None,
) -> tuple[NDArray[np.float64], float]:
    """Local search from a checked ``u`` of cost ``cost``, until ``deadline`` (perf_counter s)."""
    for _ in range(max_rounds):
        v, cv = _sweep(problem, u, window)
        v, cv = _mode_qp(problem, v, cv, window)
        if not cv < cost:
            break
        done = cost - cv <= REL_TOL * cost
        u, cost = v, cv
        if done or time.perf_counter() > deadline:
            break
    return u, cost
