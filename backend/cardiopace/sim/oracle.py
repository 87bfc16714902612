"""The benchmark's floor: the best open-loop ER sequence for a known switch model and profile.

The switch-model benchmark (``docs/thesis.md``, "The switch-model benchmark") scores a
controller by the RMSE between HR_T and the true HR over the 180 ticks of the 30-min
profile. Its *floor* is the best open-loop ER sequence found with full knowledge of the
plant and of the whole profile: no causal controller can be expected to beat it by more
than an optimiser's tolerance. This module finds it and replays it: the problem is
:mod:`cardiopace.sim.floor_problem`, the moves of the search
:mod:`cardiopace.sim.floor_search`.

Starts: constant ERs over the band, a one-step greedy sequence (each ``u[k]``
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
"HR model"; thesis, section "Simulation Study" (the switch models)."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_positive
from cardiopace.science.controllers import ControlContext
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import TS
from cardiopace.science.profile import THESIS_PROFILE, HrProfile
from cardiopace.sim.floor_problem import RATE_TOL, FloorProblem, check_er, floor_problem
from cardiopace.sim.floor_search import REL_TOL, refine

__all__ = ["FloorResult", "OracleController", "optimise_floor"]

_MARGIN_BEFORE = 8
_MARGIN_AFTER = 24
"""Ticks around a perturbed window that the iterated local search re-optimises."""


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
            lo_k, hi_k = up - step + RATE_TOL, up + step - RATE_TOL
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


def _given_starts(problem: FloorProblem, starts: Sequence[ArrayLike]) -> list[NDArray[np.float64]]:
    """The caller's starts, checked and projected into the rate limit (without the last ER)."""
    n_ticks = problem.n + 1
    user = []
    for i, s in enumerate(starts):
        arr = check_er(s, f"starts[{i}]", problem.band)
        if arr.size != n_ticks:
            raise InvalidInputError(f"starts[{i}] must have {n_ticks} samples, got {arr.size}")
        user.append(problem.project(arr[:-1]))  # the last ER changes no scored HR
    return user


def _labelled_starts(
    problem: FloorProblem,
    user: Sequence[NDArray[np.float64]],
    rng: np.random.Generator,
    n_random: int,
) -> list[tuple[str, NDArray[np.float64]]]:
    """Every start with its label: the given ones, greedy, constants, then random ones."""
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
    return [(label, problem.project(u0)) for label, u0 in labelled]


@dataclass(slots=True)
class _Best:
    """The best refined start: its sequence, cost and label, and every start's report."""

    u: NDArray[np.float64]
    cost: float
    label: str
    report: list[tuple[str, float, float]]


def _refine_starts(
    problem: FloorProblem, labelled: Sequence[tuple[str, NDArray[np.float64]]], deadline: float
) -> _Best:
    """Refine every start by a local search; keep the best one."""
    best = _Best(labelled[0][1], math.inf, labelled[0][0], [])
    for label, u0 in labelled:
        c0 = problem._cost(u0)
        # at least one round per start, even past the deadline
        u, c = refine(problem, u0, c0, 100, max(deadline, time.perf_counter()))
        best.report.append((label, problem.rmse_of(c0), problem.rmse_of(c)))
        if c < best.cost:
            best.u, best.cost, best.label = u, c, label
    return best


def _iterate(
    problem: FloorProblem, best: _Best, rng: np.random.Generator, n_perturb: int, deadline: float
) -> tuple[int, int, bool]:
    """Iterated local search from ``best`` (improved in place); steps, improvements, stopped."""
    done = improved = 0
    stopped = False
    for _ in range(n_perturb):
        if time.perf_counter() > deadline:
            stopped = True
            break
        v0, window = _perturb(problem, best.u, rng)
        v, cv = refine(problem, v0, problem._cost(v0), 100, deadline, window)
        done += 1
        if cv < best.cost * (1.0 - REL_TOL):
            # polish over the whole sequence before accepting
            best.u, best.cost = refine(problem, v, cv, 100, deadline)
            improved += 1
    return done, improved, stopped or time.perf_counter() > deadline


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
    user = _given_starts(problem, starts or ())
    deadline = started + time_budget_s
    rng = np.random.default_rng(seed)
    labelled = _labelled_starts(problem, user, rng, n_random)
    best = _refine_starts(problem, labelled, deadline)
    starts_s = time.perf_counter() - started
    counts = _iterate(problem, best, rng, n_perturb, deadline)
    details = {"starts_s": starts_s, "n_starts": len(labelled), "n_perturb": n_perturb}
    return _result(problem, best, profile, counts, seed=seed, started=started, details=details)


def _result(
    problem: FloorProblem,
    best: _Best,
    profile: HrProfile,
    counts: tuple[int, int, bool],
    *,
    seed: int,
    started: float,
    details: dict[str, Any],
) -> FloorResult:
    """The floor's result from the best sequence and the search's counts."""
    done, improved, stopped = counts
    max_step_hz = problem.max_step
    return FloorResult(
        rmse_bpm=problem.rmse_of(best.cost),
        er=np.append(best.u, best.u[-1]),
        hr=np.concatenate([[problem.hr_rest], problem.hr(best.u)]),
        hr_target=np.array([profile.target(k * TS) for k in range(problem.n + 1)]),
        case=problem.name,
        method=(
            "multi-start local search (exact coordinate sweeps + mode-fixed box QPs) "
            "and iterated local search"
            + ("" if max_step_hz is None else f", rate limit {max_step_hz:g} Hz per tick")
        ),
        best_start=best.label,
        starts=tuple(best.report),
        perturbations=done,
        improvements=improved,
        seed=seed,
        wall_s=time.perf_counter() - started,
        stopped_by_time=stopped,
        details=details,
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
        check_er(self.er, "er", context.band)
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
