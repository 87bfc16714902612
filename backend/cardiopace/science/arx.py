"""ARX identification by least squares, order selection (AIC, MDL), simulation, fit measures.

Model (the convention of ``docs/thesis.md`` and MATLAB's ``arx``)::

    y[t] + a1 y[t-1] + ... + a_na y[t-na] = b1 u[t-nk] + ... + b_nb u[t-nk-nb+1] + e[t]

so the thesis's HR model is ARX(2, 2, 1) with y = ΔHR (bpm) and u = ER (Hz). Several
experiments (bouts) are fitted jointly: each contributes the regression rows that lie
wholly inside it, so no row mixes two bouts.

Fit measures, as the thesis defines them:

- ``J_N = 1/(N-1) Σ (y - ŷ)^2`` (Eq. "MSEeq"), ŷ the one-step prediction;
- ``R² = 1 - J_N / (1/N Σ y^2)`` (Eq. "Req": note the uncentred denominator, natural for
  y = ΔHR, which starts from zero);
- quality of fit ``(1 - NRMSE) 100 %`` of the free-run simulation (MATLAB's ``compare``).

Order selection: ``AIC = N ln V + 2d`` and ``MDL = N ln V + d ln N`` with ``V`` the mean
squared one-step residual and ``d = na + nb`` (Akaike 1974; Rissanen 1978; Ljung,
*System Identification*, 2nd ed., 1999, section 16.4). MATLAB's ``aic`` adds a constant
that does not change which order wins. Every order of a grid is fitted on the same
samples (the first rows that the largest order needs are dropped for all), so the
criteria compare like with like.

References
----------
Thesis, section "Modelling" (chapter "Materials and Methods") and section "Linear Time
Invariant Model" (chapter "Modelling and Control of Heart Rate").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import lfilter, lfiltic

from cardiopace.science._checks import as_1d_finite
from cardiopace.science.errors import IdentificationError, InvalidInputError
from cardiopace.science.metrics import quality_of_fit

__all__ = [
    "ArxFit",
    "ArxModel",
    "fit_arx",
    "fit_orders",
    "predict",
    "simulate",
]

Bouts = ArrayLike | Sequence[ArrayLike]


@dataclass(frozen=True, slots=True)
class ArxModel:
    """An ARX(na, nb, nk) model.

    Attributes
    ----------
    a : tuple of float
        ``(a1, ..., a_na)``.
    b : tuple of float
        ``(b1, ..., b_nb)``.
    nk : int
        Input delay in samples (>= 0).
    ts : float, s
        Sample time.
    """

    a: tuple[float, ...]
    b: tuple[float, ...]
    nk: int = 1
    ts: float = 10.0

    @property
    def na(self) -> int:
        """Order of A."""
        return len(self.a)

    @property
    def nb(self) -> int:
        """Number of B coefficients."""
        return len(self.b)

    @property
    def theta(self) -> NDArray[np.float64]:
        """``[a1..a_na, b1..b_nb]``."""
        return np.array([*self.a, *self.b], dtype=np.float64)

    def static_gain(self) -> float:
        """``B(1) / A(1)``: steady-state Δy per unit u (bpm/Hz for the HR model)."""
        den = 1.0 + sum(self.a)
        return math.inf if den == 0 else sum(self.b) / den

    def poles(self) -> NDArray[np.complex128]:
        """Roots of ``z^na + a1 z^(na-1) + ... + a_na``."""
        return np.roots(np.array([1.0, *self.a])).astype(np.complex128)


@dataclass(frozen=True, slots=True)
class ArxFit:
    """A fitted model and its figures.

    Attributes
    ----------
    model : ArxModel
    n : int
        Regression rows used (all bouts together).
    loss : float
        ``V``: mean squared one-step residual.
    mse : float
        ``J_N`` of Eq. "MSEeq" (denominator N - 1).
    r2 : float
        Eq. "Req".
    aic, mdl : float
        Information criteria (module docstring).
    fit_pct : float
        Quality of fit of the free-run simulation, %, over all bouts.
    param_sd : ndarray
        Standard errors of ``theta`` from ``V (Φ^T Φ)^-1``.
    """

    model: ArxModel
    n: int
    loss: float
    mse: float
    r2: float
    aic: float
    mdl: float
    fit_pct: float
    param_sd: NDArray[np.float64]


def _is_single_bout(x: Bouts) -> bool:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return False  # ragged: several bouts of different lengths
    return arr.ndim <= 1


def _as_bouts(y: Bouts, u: Bouts) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Accept one bout (two 1-D arrays) or a sequence of bouts."""
    ys = cast(
        "list[ArrayLike]", [y] if _is_single_bout(y) else list(cast("Sequence[ArrayLike]", y))
    )
    us = cast(
        "list[ArrayLike]", [u] if _is_single_bout(u) else list(cast("Sequence[ArrayLike]", u))
    )
    if len(ys) != len(us):
        raise InvalidInputError(
            f"y and u must hold the same number of bouts, got {len(ys)} and {len(us)}"
        )
    if not ys:
        raise InvalidInputError("y and u must hold at least one bout")
    out = []
    for i, (yi, ui) in enumerate(zip(ys, us, strict=True)):
        ya = as_1d_finite(yi, f"y (bout {i})")
        ua = as_1d_finite(ui, f"u (bout {i})")
        if ya.size != ua.size:
            raise InvalidInputError(
                f"y and u of bout {i} must have the same length, got {ya.size} and {ua.size}"
            )
        out.append((ya, ua))
    return out


def _check_orders(na: int, nb: int, nk: int) -> None:
    for name, v, lo in (("na", na, 0), ("nb", nb, 1), ("nk", nk, 0)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo or v > 50:
            raise InvalidInputError(f"{name} must be an integer in [{lo}, 50], got {v!r}")


def _regression(
    ya: NDArray[np.float64], ua: NDArray[np.float64], na: int, nb: int, nk: int, start: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rows ``t = start .. N-1`` of ``φ(t) = [-y(t-1..t-na), u(t-nk..t-nk-nb+1)]``."""
    n = ya.size
    rows = n - start
    if rows <= 0:
        return np.empty((0, na + nb)), np.empty(0)
    t = np.arange(start, n)
    cols = [-ya[t - i] for i in range(1, na + 1)]
    cols += [ua[t - nk - j] for j in range(nb)]
    return np.column_stack(cols), ya[start:]


def _min_start(na: int, nb: int, nk: int) -> int:
    return max(na, nk + nb - 1)


def _fit(
    bouts: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    na: int,
    nb: int,
    nk: int,
    ts: float,
    start: int,
) -> ArxFit:
    phis, targets = [], []
    for ya, ua in bouts:
        phi, yy = _regression(ya, ua, na, nb, nk, start)
        phis.append(phi)
        targets.append(yy)
    phi_all = np.vstack(phis)
    y_all = np.concatenate(targets)
    d = na + nb
    n = y_all.size
    if n <= d:
        raise IdentificationError(
            f"ARX({na},{nb},{nk}) needs more than {d} regression rows, got {n}"
        )
    theta, _, rank, _ = np.linalg.lstsq(phi_all, y_all, rcond=None)
    if rank < d:
        raise IdentificationError(
            f"ARX({na},{nb},{nk}) regression is rank deficient ({rank} < {d}): "
            "the input is not exciting enough"
        )
    resid = y_all - phi_all @ theta
    sse = float(resid @ resid)
    loss = sse / n
    mse = sse / (n - 1)
    msy = float(y_all @ y_all) / n
    if msy == 0.0:
        raise IdentificationError(
            "the output is zero on every regression row: there is nothing to fit"
        )
    r2 = 1.0 - mse / msy
    log_v = math.log(loss) if loss > 0 else -745.0  # exp(-745) ~ smallest double
    aic = n * log_v + 2 * d
    mdl = n * log_v + d * math.log(n)
    cov = loss * np.linalg.inv(phi_all.T @ phi_all)
    model = ArxModel(tuple(theta[:na].tolist()), tuple(theta[na:].tolist()), nk, ts)
    sims = [simulate(model, ua, y_init=ya[:start]) for ya, ua in bouts]
    meas = np.concatenate([ya[start:] for ya, _ in bouts])
    est = np.concatenate([s[start:] for s in sims])
    try:
        fit_pct = quality_of_fit(meas, est)
    except InvalidInputError:
        fit_pct = math.nan
    return ArxFit(model, n, loss, mse, r2, aic, mdl, fit_pct, np.sqrt(np.diag(cov)))


def fit_arx(y: Bouts, u: Bouts, na: int, nb: int, nk: int = 1, *, ts: float = 10.0) -> ArxFit:
    """Least-squares fit of ARX(na, nb, nk) to one bout or several.

    Parameters
    ----------
    y : array_like or sequence of array_like
        Output per sample (ΔHR, bpm), one array per bout.
    u : array_like or sequence of array_like
        Input per sample (ER, Hz), matching ``y``.
    na, nb, nk : int
        Orders and delay.
    ts : float, s
        Sample time recorded in the model.

    Returns
    -------
    ArxFit

    Raises
    ------
    InvalidInputError
        Mismatched lengths, non-finite data, orders out of range.
    IdentificationError
        Too few rows or a rank-deficient regression.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> u = rng.choice([0.8, 1.2], 300)
    >>> m = ArxModel((-0.9, 0.1), (9.0, -1.5))
    >>> fit = fit_arx(simulate(m, u), u, 2, 2)
    >>> np.round(fit.model.theta, 6).tolist()
    [-0.9, 0.1, 9.0, -1.5]
    """
    _check_orders(na, nb, nk)
    bouts = _as_bouts(y, u)
    return _fit(bouts, na, nb, nk, ts, _min_start(na, nb, nk))


def fit_orders(
    y: Bouts,
    u: Bouts,
    orders: Sequence[int] | Sequence[tuple[int, int]] = (1, 2, 3, 4, 5),
    nk: int = 1,
    *,
    ts: float = 10.0,
) -> list[ArxFit]:
    """Fit a grid of orders on the same samples, for AIC / MDL selection.

    Parameters
    ----------
    orders : sequence of int or of (na, nb)
        An int ``p`` means ARX(p, p, nk), the thesis's "p-order model".

    Returns
    -------
    list of ArxFit
        In the order of ``orders``; pick ``min(fits, key=lambda f: f.aic)``.
    """
    pairs: list[tuple[int, int]] = []
    for o in orders:
        na, nb = (o[0], o[1]) if isinstance(o, tuple) else (o, o)
        _check_orders(na, nb, nk)
        pairs.append((int(na), int(nb)))
    if not pairs:
        raise InvalidInputError("orders must not be empty")
    for na, nb in pairs:
        _check_orders(na, nb, nk)
    bouts = _as_bouts(y, u)
    start = max(_min_start(na, nb, nk) for na, nb in pairs)
    return [_fit(bouts, na, nb, nk, ts, start) for na, nb in pairs]


def simulate(
    model: ArxModel, u: ArrayLike, *, y_init: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Free-run simulation ``A(q) y = B(q) u`` (no noise).

    Parameters
    ----------
    model : ArxModel
    u : array_like
        Input per sample; samples before the first are taken as 0.
    y_init : array_like, optional
        Known outputs of the first samples (kept as given); others start from rest.

    Returns
    -------
    ndarray
        Same length as ``u``.
    """
    ua = as_1d_finite(u, "u")
    n = ua.size
    y = np.zeros(n)
    k0 = 0
    if y_init is not None:
        yi = as_1d_finite(y_init, "y_init")
        k0 = min(yi.size, n)
        y[:k0] = yi[:k0]
    num = np.concatenate([np.zeros(model.nk), np.asarray(model.b)])
    den = np.concatenate([[1.0], np.asarray(model.a)])
    if k0 == 0:
        y[:] = lfilter(num, den, ua)
    elif k0 < n:
        zi = lfiltic(num, den, y[:k0][::-1], ua[:k0][::-1])
        y[k0:] = lfilter(num, den, ua[k0:], zi=zi)[0]
    return y


def predict(model: ArxModel, y: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
    """One-step-ahead prediction ``ŷ(t) = φ(t)^T θ`` from measured ``y`` and ``u``.

    Samples before the first are taken as 0, so ``ŷ`` has the length of ``y``.
    """
    ya = as_1d_finite(y, "y")
    ua = as_1d_finite(u, "u")
    if ya.size != ua.size:
        raise InvalidInputError(f"y and u must have the same length, got {ya.size} and {ua.size}")
    pad = _min_start(model.na, model.nb, model.nk)
    yp = np.concatenate([np.zeros(pad), ya])
    up = np.concatenate([np.zeros(pad), ua])
    phi, _ = _regression(yp, up, model.na, model.nb, model.nk, pad)
    return phi @ model.theta
