"""Identification of multi-input Hammerstein models by output-error minimisation.

:func:`fit_hammerstein` minimises the simulation error (the output-error criterion
``V_N = sum_t (y_meas[t] - y_sim[t])^2`` of the thesis's Eq. "Eq6", which is what MATLAB's
``pem`` minimises for an ``idnlhw`` model with output-error linear blocks) over the
nonlinearity parameters and the ``B_i``, ``F_i`` coefficients of a
:class:`~cardiopace.science.hammerstein.HammersteinModel`, with
:func:`scipy.optimize.least_squares`, started from an ARX fit. There is no maintained
Python equivalent of ``idnlhw``/``pem``, so this is written by hand. Only the product of
the gain of ``f_i`` and the gain of ``B_i`` is identifiable, so the first free coefficient
of every ``B_i`` is fixed to 1 (as the cycling rows of the thesis's Table "Estimated G(z)"
show). The sigmoid's regressor mean ``r`` is the mean of the input over all experiments
and is not fitted (as in the toolbox). The constant offsets of the nonlinearities are
only identifiable through their sum, which the trust-region solver copes with.

Notes
-----
Without an initial model, the linear blocks come from a least-squares ARX fit on the raw
inputs (a common ``A`` of order ``nf_i`` as every ``F_i``, unstable roots reflected into
the unit circle), the pwlinear breakpoints sit at the 5-95 % quantiles of the input on the
identity line, and the sigmoid units are spread over the input range with small output
weights on an identity linear term.

The solver is :func:`scipy.optimize.least_squares` (``method="trf"``, ``x_scale="jac"``),
stopped early through its ``callback`` by the stall rule and the caller's ``should_stop``.
The output error's valley is long and flat: on a recorded 20-min session the cost was
within 0.5 % of its 1,600-iteration value after 50 iterations, 30 s of CPU earlier. A
parameter vector with an unstable ``F_i`` (a root of modulus >= 1) gets a large constant
residual, so the trust region steps back; ``success`` is False and the message says so if
the solution is nonetheless unstable.

References
----------
Thesis, section "System Identification for Δ%VO2" (chapter "Estimation and Control of
Oxygen Consumption"). L. Ljung, *System Identification: Theory for the User*, 2nd ed.,
Prentice Hall 1999, section 10.2. MathWorks, System Identification Toolbox: ``idnlhw``,
``pem``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import OptimizeResult, least_squares
from scipy.signal import lfilter, lfiltic

from cardiopace.science._checks import check_positive
from cardiopace.science._hammerstein_layout import Experiment, Layout, initial_model
from cardiopace.science.errors import IdentificationError, InvalidInputError
from cardiopace.science.hammerstein import (
    _STABILITY_MARGIN,
    HammersteinModel,
    SigmoidNet,
    _apply_nl,
    _as_float_array,
)
from cardiopace.science.metrics import quality_of_fit

__all__ = ["HammersteinFit", "HammersteinStructure", "fit_hammerstein"]


_KINDS = ("sigmoid", "pwlinear")


@dataclass(frozen=True, slots=True)
class HammersteinStructure:
    """The structure to identify: a nonlinearity kind and linear orders per input.

    Attributes
    ----------
    kinds : tuple of str
        ``"sigmoid"`` (:class:`SigmoidNet`) or ``"pwlinear"`` (:class:`PiecewiseLinear`)
        per input.
    units : tuple of int
        ``r`` per input: sigmoid units (>= 1) or breakpoints (>= 2).
    nb : tuple of int
        Number of ``B_i`` coefficients from the delay on (>= 1), MATLAB's ``nb``.
    nf : tuple of int
        Order of ``F_i`` (>= 0), MATLAB's ``nf``.
    nk : tuple of int
        Delay of ``B_i`` in samples (>= 0), MATLAB's ``nk``.

    Examples
    --------
    The thesis's VO2 structure (Tables "Estimated G(z)" and "Estimated coefficient f(u)"):

    >>> s = HammersteinStructure(("sigmoid", "pwlinear", "pwlinear"), (4, 3, 3),
    ...                          (3, 3, 1), (4, 3, 3), (2, 1, 3))
    >>> s.nu
    3
    """

    kinds: tuple[str, ...]
    units: tuple[int, ...]
    nb: tuple[int, ...]
    nf: tuple[int, ...]
    nk: tuple[int, ...]

    def __post_init__(self) -> None:
        kinds = tuple(self.kinds)
        n = len(kinds)
        if n == 0:
            raise InvalidInputError("kinds must name at least one input")
        for i, k in enumerate(kinds):
            if k not in _KINDS:
                raise InvalidInputError(f"kinds[{i}] must be 'sigmoid' or 'pwlinear', got {k!r}")
        object.__setattr__(self, "kinds", kinds)
        for name, lo in (("units", 1), ("nb", 1), ("nf", 0), ("nk", 0)):
            vals = tuple(getattr(self, name))
            if len(vals) != n:
                raise InvalidInputError(
                    f"{name} must have one entry per input ({n}), got {len(vals)}"
                )
            for i, v in enumerate(vals):
                if isinstance(v, bool) or not isinstance(v, int | np.integer) or not lo <= v <= 30:
                    raise InvalidInputError(
                        f"{name}[{i}] must be an integer in [{lo}, 30], got {v!r}"
                    )
            object.__setattr__(self, name, tuple(int(v) for v in vals))
        for i, (k, r) in enumerate(zip(kinds, self.units, strict=True)):
            if k == "pwlinear" and r < 2:
                raise InvalidInputError(f"units[{i}] of a pwlinear input must be >= 2, got {r}")

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.kinds)


@dataclass(frozen=True, slots=True)
class HammersteinFit:
    """The result of :func:`fit_hammerstein`.

    Attributes
    ----------
    model : HammersteinModel
        The identified model, every ``B_i`` normalised so its first free coefficient is 1.
    fit_pct : tuple of float, %
        Quality of fit ``(1 - NRMSE) 100`` of the simulation (not the one-step
        prediction), one per experiment.
    cost : float
        ``0.5 * sum of squared simulation errors`` at the solution (least_squares' cost).
    nfev : int
        Residual evaluations of the best start.
    success : bool
        The solver converged and every ``F_i`` is stable.
    message : str
        The solver's message, plus any note on stability.
    init_fit_pct : tuple of float, %
        Quality of fit of the initial model, per experiment.
    """

    model: HammersteinModel
    fit_pct: tuple[float, ...]
    cost: float
    nfev: int
    success: bool
    message: str
    init_fit_pct: tuple[float, ...] = field(default=())


def _check_experiments(
    experiments: Sequence[tuple[ArrayLike, ArrayLike]], nu: int
) -> list[Experiment]:
    if (
        isinstance(experiments, tuple)
        and len(experiments) == 2
        and not isinstance(experiments[0], tuple)
    ):
        try:
            first = np.asarray(experiments[0], dtype=np.float64)
        except (TypeError, ValueError):
            first = np.empty(0)
        if first.ndim == 2:
            raise InvalidInputError(
                "experiments must be a sequence of (u, y) pairs; wrap one experiment in a list"
            )
    try:
        exps = list(experiments)
    except TypeError as exc:
        raise InvalidInputError("experiments must be a sequence of (u, y) pairs") from exc
    if not exps:
        raise InvalidInputError("experiments must hold at least one (u, y) pair")
    out: list[Experiment] = []
    for j, e in enumerate(exps):
        try:
            u_raw, y_raw = e
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"experiments[{j}] must be a pair (u, y)") from exc
        u = _as_float_array(u_raw, f"u of experiment {j}")
        y = _as_float_array(y_raw, f"y of experiment {j}")
        if u.ndim == 1 and nu == 1:
            u = u[:, None]
        if u.ndim == 1 and y.ndim == 2:
            raise InvalidInputError(
                f"experiment {j} looks like (y, u): each experiment is (u, y) with u of shape "
                f"(N, {nu}) and y of shape (N,)"
            )
        if u.ndim != 2 or u.shape[1] != nu:
            raise InvalidInputError(
                f"u of experiment {j} must have shape (N, {nu}), got shape {u.shape}"
            )
        if y.ndim != 1:
            raise InvalidInputError(f"y of experiment {j} must be 1-D, got shape {y.shape}")
        if y.size != u.shape[0]:
            raise InvalidInputError(
                f"u and y of experiment {j} must have the same length, got {u.shape[0]} "
                f"and {y.size}"
            )
        if y.size < 10:
            raise InvalidInputError(f"experiment {j} needs at least 10 samples, got {y.size}")
        out.append((u, y))
    return out


# ---- residuals and the fit -------------------------------------------------------------


def _residuals(
    p: NDArray[np.float64],
    layout: Layout,
    exps: list[Experiment],
    steady: bool,
    penalty: float,
) -> NDArray[np.float64]:
    n_total = sum(y.size for _, y in exps)
    polys = layout.polys(p)
    for _, f in polys:
        if f.size > 1 and np.max(np.abs(np.roots(f))) >= _STABILITY_MARGIN:
            return np.full(n_total, penalty)
    try:
        nls = layout.nls(p)
    except InvalidInputError:
        return np.full(n_total, penalty)
    out = []
    for u, y in exps:
        w = _apply_nl(nls, u)
        ysim = np.zeros(y.size)
        for i, (b, f) in enumerate(polys):
            if steady:
                n = max(b.size, f.size) - 1
                fsum = float(np.sum(f))
                if n and fsum != 0.0:
                    w0 = w[0, i]
                    zi = lfiltic(b, f, np.full(n, float(np.sum(b)) / fsum * w0), np.full(n, w0))
                    ysim += lfilter(b, f, w[:, i], zi=zi)[0]
                    continue
            ysim += lfilter(b, f, w[:, i])
        out.append(y - ysim)
    r = np.concatenate(out)
    if not np.all(np.isfinite(r)):
        return np.full(n_total, penalty)
    return r


def _fit_pct(model: HammersteinModel, exps: list[Experiment], steady: bool) -> tuple[float, ...]:
    pct = []
    for u, y in exps:
        ysim = model.simulate(u, initial=u[0] if steady else None)
        try:
            pct.append(quality_of_fit(y, ysim))
        except InvalidInputError:
            pct.append(math.nan)
    return tuple(pct)


def fit_hammerstein(
    experiments: Sequence[tuple[ArrayLike, ArrayLike]],
    structure: HammersteinStructure,
    *,
    init: HammersteinModel | None = None,
    input_names: Sequence[str] | None = None,
    ts: float = 10.0,
    max_nfev: int = 2000,
    initial: Literal["steady", "zero"] = "steady",
    n_starts: int = 1,
    seed: int = 0,
    stall_rtol: float = 1e-3,
    stall_iters: int = 25,
    should_stop: Callable[[], bool] | None = None,
) -> HammersteinFit:
    """Identify a Hammerstein model by minimising the simulation error (output error).

    Parameters
    ----------
    experiments : sequence of (u, y)
        One pair per experiment (bout): ``u`` of shape ``(N, nu)``, ``y`` of shape
        ``(N,)``. The simulation restarts for each; the residuals are concatenated.
    structure : HammersteinStructure
        Nonlinearity kinds and units, linear orders ``nb``, ``nf``, ``nk`` per input.
    init : HammersteinModel, optional
        Initial model with this structure (e.g. the thesis preset); its ``B_i`` are
        renormalised to a first free coefficient of 1. Omitted: see the module's notes.
    input_names : sequence of str, optional
        Default ``("u0", "u1", ...)``, or the names of ``init``.
    ts : float, s
        Sample time recorded in the model.
    max_nfev : int
        Residual evaluations allowed per start (finite-difference Jacobian).
    initial : {"steady", "zero"}
        Each experiment's simulation starts in the steady state of its first input
        sample (the subject rested at it) or from the zero state (``idnlhw``'s default).
    n_starts, seed : int
        Starts in all: the first from the initial model, the others from it with the
        nonlinearity parameters perturbed by a generator seeded with ``seed``; the best
        cost wins (the fit is deterministic).
    stall_rtol, stall_iters : float, int
        A start stops, as converged, once its cost has fallen by less than ``stall_rtol``
        (relative) over the last ``stall_iters`` iterations (0: off).
    should_stop : callable, optional
        ``should_stop() -> bool``, asked before each start and at each iteration: True
        returns the best iterate so far with ``success`` False (e.g. the caller's clock
        against a time budget; the result then depends on the machine's speed).

    Returns
    -------
    HammersteinFit

    Raises
    ------
    InvalidInputError
        Bad shapes, non-finite data, an ``init`` of another structure.
    IdentificationError
        The data are too short for the orders.

    References
    ----------
    Thesis, sections "Hammerstein System" (Eq. "Eq6") and "Initialisation and Estimation of
    the Hammerstein Model"; Ljung (1999), section 10.2; MathWorks ``idnlhw``, ``pem``.
    """
    s = structure
    if not isinstance(s, HammersteinStructure):
        raise InvalidInputError(f"structure must be a HammersteinStructure, got {type(s).__name__}")
    exps = _check_experiments(experiments, s.nu)
    check_positive(ts, "ts", unit="s")
    _check_options(max_nfev, initial, n_starts, stall_rtol, stall_iters, should_stop)
    names = _input_names(input_names, init, s.nu)
    model0, means = _start_model(exps, s, init, names, ts)
    problem = _Problem(exps, Layout(s, means), initial == "steady", names, ts)
    init_pct = _fit_pct(problem.model(problem.layout.pack(model0)), exps, problem.steady)
    rules = _StopRules(stall_rtol, stall_iters, should_stop)
    best, best_stop = _run_starts(
        problem, problem.layout.pack(model0), n_starts, seed, max_nfev, rules
    )
    return _fit_result(problem, best, best_stop, init_pct)


def _check_options(
    max_nfev: object,
    initial: object,
    n_starts: object,
    stall_rtol: object,
    stall_iters: object,
    should_stop: object,
) -> None:
    """Raise InvalidInputError on a bad option of :func:`fit_hammerstein`."""
    if isinstance(max_nfev, bool) or not isinstance(max_nfev, int) or max_nfev < 1:
        raise InvalidInputError(f"max_nfev must be a positive integer, got {max_nfev!r}")
    if initial not in ("steady", "zero"):
        raise InvalidInputError(f"initial must be 'steady' or 'zero', got {initial!r}")
    if isinstance(n_starts, bool) or not isinstance(n_starts, int) or not 1 <= n_starts <= 50:
        raise InvalidInputError(f"n_starts must be an integer in [1, 50], got {n_starts!r}")
    if not (isinstance(stall_rtol, int | float) and 0.0 <= stall_rtol < 1.0):
        raise InvalidInputError(f"stall_rtol must be in [0, 1), got {stall_rtol!r}")
    if isinstance(stall_iters, bool) or not isinstance(stall_iters, int) or stall_iters < 0:
        raise InvalidInputError(f"stall_iters must be a non-negative integer, got {stall_iters!r}")
    if should_stop is not None and not callable(should_stop):
        raise InvalidInputError(f"should_stop must be callable or None, got {should_stop!r}")


def _input_names(
    input_names: Sequence[str] | None, init: HammersteinModel | None, nu: int
) -> tuple[str, ...]:
    """The inputs' names: given, ``init``'s, or ``u0, u1, ...``."""
    if input_names is not None:
        names = tuple(input_names)
    elif init is not None:
        names = init.input_names
    else:
        names = tuple(f"u{i}" for i in range(nu))
    if len(names) != nu:
        raise InvalidInputError(
            f"input_names must have one name per input ({nu}), got {len(names)}"
        )
    return names


def _start_model(
    exps: list[Experiment],
    s: HammersteinStructure,
    init: HammersteinModel | None,
    names: tuple[str, ...],
    ts: float,
) -> tuple[HammersteinModel, NDArray[np.float64]]:
    """The initial model (``init``, or from an ARX fit) and the sigmoids' regressor means."""
    if init is not None:
        _check_init(init, s)
        means = np.array(
            [f.mean if isinstance(f, SigmoidNet) else 0.0 for f in init.nonlinearities]
        )
        return HammersteinModel(init.nonlinearities, init.blocks, names, ts), means
    means = np.mean(np.vstack([u for u, _ in exps]), axis=0)
    return initial_model(exps, s, means, names, ts), means


@dataclass
class _Problem:
    """One output-error problem: the experiments, the parameter layout, the residual's
    penalty for an unstable parameter vector."""

    exps: list[Experiment]
    layout: Layout
    steady: bool
    names: tuple[str, ...]
    ts: float
    penalty: float = field(init=False)

    def __post_init__(self) -> None:
        y_all = np.concatenate([y for _, y in self.exps])
        self.penalty = 10.0 * (float(np.max(np.abs(y_all))) + 1.0)

    def args(self) -> tuple[Layout, list[Experiment], bool, float]:
        """The extra arguments of :func:`_residuals`."""
        return (self.layout, self.exps, self.steady, self.penalty)

    def model(self, p: NDArray[np.float64]) -> HammersteinModel:
        """The model of the parameter vector ``p``."""
        return self.layout.model(p, self.names, self.ts)


@dataclass(frozen=True)
class _StopRules:
    """When a start stops early: the stall rule and the caller's ``should_stop``."""

    rtol: float
    iters: int
    should_stop: Callable[[], bool] | None


def _run_starts(
    problem: _Problem,
    p0: NDArray[np.float64],
    n_starts: int,
    seed: int,
    max_nfev: int,
    rules: _StopRules,
) -> tuple[OptimizeResult, str]:
    """Run the starts; the best result and why it stopped early ("" if it did not)."""
    rng = np.random.default_rng(seed)
    best = None
    best_stop = ""
    for k in range(n_starts):
        if k and rules.should_stop is not None and rules.should_stop():
            break
        p_start = p0.copy()
        if k:
            for nl, _, _ in problem.layout.slices:
                scale = 0.3 * (np.abs(p_start[nl]) + 0.1)
                p_start[nl] += rng.normal(0.0, 1.0, p_start[nl].size) * scale
            if np.all(_residuals(p_start, *problem.args()) == problem.penalty):
                continue
        stopper = _Stopper(rules)
        res = least_squares(
            _residuals,
            p_start,
            method="trf",
            x_scale="jac",
            max_nfev=max_nfev,
            args=problem.args(),
            callback=stopper,
        )
        if best is None or res.cost < best.cost:
            best, best_stop = res, stopper.why
    if best is None:  # pragma: no cover - the first start always runs
        raise IdentificationError("no start could be evaluated")
    return best, best_stop


def _fit_result(
    problem: _Problem, best: OptimizeResult, best_stop: str, init_pct: tuple[float, ...]
) -> HammersteinFit:
    """The fit of the best start, its stability and its message."""
    model = problem.model(best.x)
    stable = model.is_stable()
    converged = bool(best.success) or best_stop == "stalled"
    message = str(best.message) if not best_stop else _STOP_MESSAGES[best_stop]
    if not stable:
        radii = [float(np.max(np.abs(b.poles()), initial=0.0)) for b in model.blocks]
        message += f"; unstable F: largest pole radius per input {radii}"
    return HammersteinFit(
        model=model,
        fit_pct=_fit_pct(model, problem.exps, problem.steady),
        cost=float(best.cost),
        nfev=int(best.nfev),
        success=converged and stable,
        message=message,
        init_fit_pct=init_pct,
    )


_STOP_MESSAGES = {
    "stalled": "converged: the cost stopped falling (stall rule)",
    "caller": "stopped: the caller's should_stop (e.g. a time budget) ended it before convergence",
}


class _Stopper:
    """``least_squares``' callback: raises ``StopIteration`` on a stall or when the caller's
    ``should_stop`` says so, and records which in :attr:`why`."""

    def __init__(self, rules: _StopRules):
        self.rules = rules
        self.costs: list[float] = []
        self.why = ""

    def __call__(self, intermediate_result: OptimizeResult) -> None:
        cost = float(intermediate_result.cost)
        self.costs.append(cost)
        rules = self.rules
        if rules.should_stop is not None and rules.should_stop():
            self.why = "caller"
            raise StopIteration
        if rules.iters and len(self.costs) > rules.iters:
            before = self.costs[-1 - rules.iters]
            if before - cost <= rules.rtol * before:
                self.why = "stalled"
                raise StopIteration


def _check_init(init: HammersteinModel, s: HammersteinStructure) -> None:
    if not isinstance(init, HammersteinModel):
        raise InvalidInputError(f"init must be a HammersteinModel, got {type(init).__name__}")
    if init.nu != s.nu:
        raise InvalidInputError(f"init must have {s.nu} inputs, got {init.nu}")
    for i, (f, blk) in enumerate(zip(init.nonlinearities, init.blocks, strict=True)):
        kind = "sigmoid" if isinstance(f, SigmoidNet) else "pwlinear"
        if kind != s.kinds[i] or f.units != s.units[i]:
            raise InvalidInputError(
                f"init input {i} is {kind} with {f.units} units; the structure asks for "
                f"{s.kinds[i]} with {s.units[i]}"
            )
        if blk.nk != s.nk[i] or len(blk.b) > s.nk[i] + s.nb[i] or len(blk.f) > s.nf[i] + 1:
            raise InvalidInputError(
                f"init block {i} (nk={blk.nk}, len(b)={len(blk.b)}, len(f)={len(blk.f)}) does "
                f"not fit nb={s.nb[i]}, nf={s.nf[i]}, nk={s.nk[i]}"
            )
