"""Personal models from a recorded session: the subject's HR ARX model and VO2 model.

HR (:func:`identify_hr`)
------------------------
As the thesis's LTI identification: ``y = ΔHR = HR - HR_rest`` (bpm) against ``u = ER``
(Hz), ``A(q) y = B(q) u`` with ``nk = 1`` (the convention of
:data:`~cardiopace.science.presets.MEAN_MODEL`)::

    y[t] = -a1 y[t-1] - a2 y[t-2] + b1 u[t-1] + b2 u[t-2]

where ``u[t-1]`` is the cadence performed over the period from ``t - 1`` to ``t``. The
orders are chosen by AIC over ``na, nb = 1 .. max_order`` (all fitted on the same samples,
:func:`cardiopace.science.arx.fit_orders`); the ARX(2,2) fit is reported as well, since
the RLS and the H∞ design are ARX(2,2) and start the next session from it. A (2,2) fit
that is unstable (a root of ``z² + a1 z + a2`` on or outside the unit circle) or whose
static gain ``(b1 + b2) / (1 + a1 + a2)`` is not positive is rejected: a controller
designed on it would drive HR the wrong way.

Missing samples (NaN in ER or HR) split the record into bouts, fitted jointly (no
regression row straddles a gap) rather than interpolated: an interpolated ΔHR would be
data the heart never produced. Bouts of fewer than 3 samples hold no ARX(2,2) row and are
dropped.

ER timing: the session logs, at tick ``k``, the HR measured at ``t_k`` and ER_est, the
cadence performed over the period *ending* at ``t_k`` (``er_timing="period_ending"``, the
default), so ``u[k] = er[k + 1]``. A record of cued targets (ER_T at tick ``k``, performed
over the period *starting* at ``t_k``) is ``er_timing="period_starting"``, ``u[k] =
er[k]``.

VO2 (:func:`identify_vo2`)
--------------------------
A Hammerstein fit (:func:`cardiopace.science.hammerstein_fit.fit_hammerstein`) with the
structure of the exercise's thesis preset, started from the preset; NaN rows split the
record into experiments as for HR.

Both results serialise to JSON-able dicts (``to_dict`` / ``from_dict``; NaN and infinity
become None), so the service can store them with the subject.

References
----------
Thesis, chapter "Modelling and Control of Heart Rate During Rhythmic Exercises", section
"Linear Time Invariant Model" (ARX by least squares, AIC order selection); chapter
"Estimation and Control of Oxygen Consumption", section "Initialisation and Estimation of
the Hammerstein Model".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import check_positive, finite_or_none
from cardiopace.science.arx import ArxFit, ArxModel, fit_arx, fit_orders
from cardiopace.science.errors import IdentificationError, InvalidInputError
from cardiopace.science.hammerstein import (
    HammersteinModel,
    LinearBlock,
    Nonlinearity,
    PiecewiseLinear,
    SigmoidNet,
)
from cardiopace.science.hammerstein_fit import HammersteinStructure, fit_hammerstein
from cardiopace.science.metrics import quality_of_fit
from cardiopace.science.presets import TS
from cardiopace.science.vo2_presets import VO2_INPUTS, vo2_preset

__all__ = [
    "PersonalHrModel",
    "PersonalModelError",
    "PersonalVo2Model",
    "identify_hr",
    "identify_vo2",
    "split_bouts",
]

ErTiming = Literal["period_ending", "period_starting"]

_MIN_BOUT = 3  # an ARX(2,2) regression row needs y[t-2..t]
_HR_KIND = "hr-arx"
_VO2_KIND = "vo2-hammerstein"
_VERSION = 1


class PersonalModelError(IdentificationError):
    """No acceptable personal model: too little data, or a fit that is unstable or of
    non-positive static gain. The message says which."""


def split_bouts(
    *columns: NDArray[np.float64], min_len: int = _MIN_BOUT
) -> list[tuple[NDArray[np.float64], ...]]:
    """Split equally long arrays (1-D or 2-D by rows) into runs where every value is finite.

    Parameters
    ----------
    *columns : ndarray
        Arrays of the same length ``N`` (rows are samples).
    min_len : int
        Runs shorter than this are dropped.

    Returns
    -------
    list of tuple of ndarray
        One tuple of slices per run, in time order.
    """
    if not columns:
        raise InvalidInputError("split_bouts needs at least one array")
    n = columns[0].shape[0]
    ok = np.ones(n, dtype=bool)
    for c in columns:
        if c.shape[0] != n:
            raise InvalidInputError(
                f"the arrays must have the same length, got {n} and {c.shape[0]}"
            )
        fin = np.isfinite(c)
        ok &= fin if fin.ndim == 1 else np.all(fin, axis=tuple(range(1, fin.ndim)))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if b - a >= min_len:
            out.append(tuple(c[a:b] for c in columns))
    return out


def _as_1d(x: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric, got {type(x).__name__}") from exc
    if arr.ndim != 1:
        raise InvalidInputError(f"{name} must be 1-D, got shape {arr.shape}")
    if np.any(np.isinf(arr)):
        raise InvalidInputError(f"{name} must be finite or NaN (missing), got infinity")
    return arr


def _f(x: float) -> float | None:
    return finite_or_none(float(x))


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def _check_kind(d: Mapping[str, Any], kind: str) -> None:
    if not isinstance(d, Mapping):
        raise InvalidInputError(f"expected a dict, got {type(d).__name__}")
    if d.get("kind") != kind:
        raise InvalidInputError(f"dict kind must be {kind!r}, got {d.get('kind')!r}")
    if d.get("version") != _VERSION:
        raise InvalidInputError(f"dict version must be {_VERSION}, got {d.get('version')!r}")


@dataclass(frozen=True, slots=True)
class PersonalHrModel:
    """A subject's HR model identified from one session.

    Attributes
    ----------
    theta : tuple of 4 float
        ARX(2,2) ``(a1, a2, b1, b2)`` in the convention of ``MEAN_MODEL`` (bpm, Hz).
    hr_rest : float, bpm
        The resting HR the record's ΔHR was taken from.
    fit_pct : float, %
        Quality of fit of the ARX(2,2) free-run simulation over all bouts.
    r2 : float
        R² (thesis Eq. "Req") of the ARX(2,2) one-step prediction.
    param_sd : tuple of 4 float
        Standard errors of ``theta``.
    order : tuple of int
        ``(na, nb)`` chosen by AIC (``nk = 1``).
    order_a, order_b : tuple of float
        Coefficients of the AIC-chosen model.
    order_aic : float
        Its AIC (on the grid's common samples).
    order_fit_pct : float, %
        Its simulation quality of fit.
    aic_table : tuple of (int, int, float)
        ``(na, nb, AIC)`` of every order tried.
    n_samples : int
        Regression rows of the ARX(2,2) fit.
    n_bouts : int
        Bouts used.
    ts : float, s
    """

    theta: tuple[float, float, float, float]
    hr_rest: float
    fit_pct: float
    r2: float
    param_sd: tuple[float, float, float, float]
    order: tuple[int, int]
    order_a: tuple[float, ...]
    order_b: tuple[float, ...]
    order_aic: float
    order_fit_pct: float
    aic_table: tuple[tuple[int, int, float], ...]
    n_samples: int
    n_bouts: int
    ts: float = TS

    @property
    def static_gain(self) -> float:
        """``(b1 + b2) / (1 + a1 + a2)``, bpm/Hz."""
        return ArxModel(self.theta[:2], self.theta[2:], 1, self.ts).static_gain()

    @property
    def poles(self) -> NDArray[np.complex128]:
        """Roots of ``z² + a1 z + a2``."""
        return ArxModel(self.theta[:2], self.theta[2:], 1, self.ts).poles()

    def arx_model(self) -> ArxModel:
        """The ARX(2,2,1) model of ``theta``."""
        return ArxModel(self.theta[:2], self.theta[2:], 1, self.ts)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (NaN and infinity as None); :meth:`from_dict` reads it back."""
        return {
            "kind": _HR_KIND,
            "version": _VERSION,
            "theta": list(self.theta),
            "hr_rest": self.hr_rest,
            "static_gain": _f(self.static_gain),
            "fit_pct": _f(self.fit_pct),
            "r2": _f(self.r2),
            "param_sd": [_f(v) for v in self.param_sd],
            "order": list(self.order),
            "order_a": list(self.order_a),
            "order_b": list(self.order_b),
            "order_aic": _f(self.order_aic),
            "order_fit_pct": _f(self.order_fit_pct),
            "aic_table": [[na, nb, _f(a)] for na, nb, a in self.aic_table],
            "n_samples": self.n_samples,
            "n_bouts": self.n_bouts,
            "ts": self.ts,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PersonalHrModel:
        """Rebuild from :meth:`to_dict`'s output.

        Raises
        ------
        InvalidInputError
            Wrong kind or version, a missing key, or values of the wrong shape.
        """
        _check_kind(d, _HR_KIND)
        try:
            th = tuple(float(v) for v in d["theta"])
            sd = tuple(_nan(v) for v in d["param_sd"])
            if len(th) != 4 or len(sd) != 4 or not all(math.isfinite(v) for v in th):
                raise ValueError("theta and param_sd must hold 4 values, theta finite")
            na, nb = (int(v) for v in d["order"])
            return cls(
                theta=(th[0], th[1], th[2], th[3]),
                hr_rest=check_positive(d["hr_rest"], "hr_rest", unit="bpm"),
                fit_pct=_nan(d["fit_pct"]),
                r2=_nan(d["r2"]),
                param_sd=(sd[0], sd[1], sd[2], sd[3]),
                order=(na, nb),
                order_a=tuple(float(v) for v in d["order_a"]),
                order_b=tuple(float(v) for v in d["order_b"]),
                order_aic=_nan(d["order_aic"]),
                order_fit_pct=_nan(d["order_fit_pct"]),
                aic_table=tuple((int(r[0]), int(r[1]), _nan(r[2])) for r in d["aic_table"]),
                n_samples=int(d["n_samples"]),
                n_bouts=int(d["n_bouts"]),
                ts=check_positive(d["ts"], "ts", unit="s"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"not a valid PersonalHrModel dict: {exc!r}") from exc


def _check_22(fit: ArxFit) -> None:
    a1, a2 = fit.model.a
    poles = np.abs(fit.model.poles())
    if not (abs(a2) < 1.0 and 1.0 + a1 + a2 > 0.0 and 1.0 - a1 + a2 > 0.0):
        raise PersonalModelError(
            f"the ARX(2,2) fit is unstable (pole radii {np.round(poles, 4).tolist()}, "
            f"theta {np.round(fit.model.theta, 4).tolist()}): the record does not support "
            "a personal model"
        )
    gain = fit.model.static_gain()
    if not gain > 0.0:
        raise PersonalModelError(
            f"the ARX(2,2) fit has a non-positive static gain ({gain:.3g} bpm/Hz): "
            "faster exercise would lower HR, so the record does not support a personal model"
        )


def identify_hr(
    er: ArrayLike,
    hr: ArrayLike,
    hr_rest: float,
    *,
    ts: float = TS,
    max_order: int = 4,
    er_timing: ErTiming = "period_ending",
) -> PersonalHrModel:
    """Identify a subject's ARX HR model from one recorded session.

    Parameters
    ----------
    er : array_like, Hz
        Cadence per control sample (NaN: missing); see ``er_timing``.
    hr : array_like, bpm
        HR measured at each control tick (NaN: missing), same length as ``er``.
    hr_rest : float, bpm
        Resting HR (> 0), e.g. the mean over the session's rest phase.
    ts : float, s
        Sample time (> 0).
    max_order : int
        AIC grid ``na, nb = 1 .. max_order``, in ``[2, 6]``.
    er_timing : {"period_ending", "period_starting"}
        ``er[k]`` is the cadence over the period ending at tick ``k`` (the session's
        ER_est log, default) or starting at it (the cued ER_T). See the module docstring.

    Returns
    -------
    PersonalHrModel

    Raises
    ------
    InvalidInputError
        Mismatched lengths, negative ER, non-positive HR, arguments out of range.
    PersonalModelError
        Too little data, a regression that is not exciting (constant ER), or an ARX(2,2)
        fit that is unstable or of non-positive static gain.

    References
    ----------
    Thesis, section "Linear Time Invariant Model" (chapter "Modelling and Control of Heart
    Rate"): LS ARX fits, AIC over orders, order 2 fixed for control.
    """
    e, h, rest, step = _check_hr_record(er, hr, hr_rest, ts, max_order, er_timing)
    u = np.append(e[1:], np.nan) if er_timing == "period_ending" else e
    bouts = split_bouts(h - rest, u)
    if not bouts:
        raise PersonalModelError(
            f"no run of at least {_MIN_BOUT} samples with both ER and HR present"
        )
    ys = [b[0] for b in bouts]
    us = [b[1] for b in bouts]
    try:
        fit22 = fit_arx(ys, us, 2, 2, 1, ts=step)
    except IdentificationError as exc:
        raise PersonalModelError(f"ARX(2,2) could not be fitted: {exc}") from exc
    _check_22(fit22)
    pairs, grid_fits = _order_grid(ys, us, max_order, step, fit22)
    best = min(range(len(grid_fits)), key=lambda i: grid_fits[i].aic)
    bf = grid_fits[best]
    a1, a2 = fit22.model.a
    b1, b2 = fit22.model.b
    sd = fit22.param_sd
    return PersonalHrModel(
        theta=(a1, a2, b1, b2),
        hr_rest=rest,
        fit_pct=fit22.fit_pct,
        r2=fit22.r2,
        param_sd=(float(sd[0]), float(sd[1]), float(sd[2]), float(sd[3])),
        order=pairs[best],
        order_a=bf.model.a,
        order_b=bf.model.b,
        order_aic=bf.aic,
        order_fit_pct=bf.fit_pct,
        aic_table=tuple((na, nb, f.aic) for (na, nb), f in zip(pairs, grid_fits, strict=True)),
        n_samples=fit22.n,
        n_bouts=len(bouts),
        ts=step,
    )


def _check_hr_record(
    er: ArrayLike, hr: ArrayLike, hr_rest: float, ts: float, max_order: object, er_timing: object
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float]:
    """``(er, hr, hr_rest, ts)`` checked, or InvalidInputError (see :func:`identify_hr`)."""
    e = _as_1d(er, "er")
    h = _as_1d(hr, "hr")
    if e.size != h.size:
        raise InvalidInputError(f"er and hr must have the same length, got {e.size} and {h.size}")
    rest = check_positive(hr_rest, "hr_rest", unit="bpm")
    step = check_positive(ts, "ts", unit="s")
    if isinstance(max_order, bool) or not isinstance(max_order, int) or not 2 <= max_order <= 6:
        raise InvalidInputError(f"max_order must be an integer in [2, 6], got {max_order!r}")
    if er_timing not in ("period_ending", "period_starting"):
        raise InvalidInputError(
            f"er_timing must be 'period_ending' or 'period_starting', got {er_timing!r}"
        )
    if np.any(e[np.isfinite(e)] < 0):
        raise InvalidInputError("er must be >= 0 Hz where present")
    if np.any(h[np.isfinite(h)] <= 0):
        raise InvalidInputError("hr must be > 0 bpm where present")
    return e, h, rest, step


def _order_grid(
    ys: list[NDArray[np.float64]],
    us: list[NDArray[np.float64]],
    max_order: int,
    step: float,
    fit22: ArxFit,
) -> tuple[list[tuple[int, int]], list[ArxFit]]:
    """The AIC grid's orders and fits, shrunk while a high order is rank deficient."""
    for top in range(max_order, 1, -1):
        pairs = [(na, nb) for na in range(1, top + 1) for nb in range(1, top + 1)]
        try:
            return pairs, fit_orders(ys, us, pairs, 1, ts=step)
        except IdentificationError:
            continue
    return [(2, 2)], [fit22]


# --- VO2 -------------------------------------------------------------------------------


def _structure_of(model: HammersteinModel) -> HammersteinStructure:
    kinds, units, nb, nf, nk = [], [], [], [], []
    for f, blk in zip(model.nonlinearities, model.blocks, strict=True):
        if isinstance(f, SigmoidNet):
            kinds.append("sigmoid")
            units.append(len(f.dilation))
        else:
            kinds.append("pwlinear")
            units.append(len(f.x))
        nk.append(blk.nk)
        nb.append(len(blk.b) - blk.nk)
        nf.append(len(blk.f) - 1)
    return HammersteinStructure(tuple(kinds), tuple(units), tuple(nb), tuple(nf), tuple(nk))


def _nl_to_dict(f: Nonlinearity) -> dict[str, Any]:
    if isinstance(f, SigmoidNet):
        return {
            "kind": "sigmoid",
            "mean": f.mean,
            "linear": f.linear,
            "dilation": list(f.dilation),
            "translation": list(f.translation),
            "output": list(f.output),
            "offset": f.offset,
        }
    return {"kind": "pwlinear", "x": list(f.x), "y": list(f.y)}


def _nl_from_dict(d: Mapping[str, Any]) -> Nonlinearity:
    if d["kind"] == "sigmoid":
        return SigmoidNet(
            float(d["mean"]),
            float(d["linear"]),
            tuple(float(v) for v in d["dilation"]),
            tuple(float(v) for v in d["translation"]),
            tuple(float(v) for v in d["output"]),
            float(d["offset"]),
        )
    if d["kind"] == "pwlinear":
        return PiecewiseLinear(tuple(float(v) for v in d["x"]), tuple(float(v) for v in d["y"]))
    raise ValueError(f"unknown nonlinearity kind {d['kind']!r}")


def _model_to_dict(m: HammersteinModel) -> dict[str, Any]:
    return {
        "input_names": list(m.input_names),
        "ts": m.ts,
        "nonlinearities": [_nl_to_dict(f) for f in m.nonlinearities],
        "blocks": [{"b": list(b.b), "f": list(b.f)} for b in m.blocks],
    }


def _model_from_dict(d: Mapping[str, Any]) -> HammersteinModel:
    return HammersteinModel(
        nonlinearities=tuple(_nl_from_dict(f) for f in d["nonlinearities"]),
        blocks=tuple(
            LinearBlock(tuple(float(v) for v in b["b"]), tuple(float(v) for v in b["f"]))
            for b in d["blocks"]
        ),
        input_names=tuple(str(n) for n in d["input_names"]),
        ts=float(d["ts"]),
    )


@dataclass(frozen=True, slots=True)
class PersonalVo2Model:
    """A subject's Δ%VO2 Hammerstein model identified from one session.

    Attributes
    ----------
    model : HammersteinModel
        Inputs :data:`~cardiopace.science.vo2_presets.VO2_INPUTS`, output Δ%VO2 (fraction).
    exercise : str
        The preset it started from ('cycling' or 'rowing').
    fit_pct : tuple of float, %
        Simulation quality of fit per experiment (bout).
    init_fit_pct : tuple of float, %
        The preset's quality of fit on the same data (what the fit improved on).
    cost : float
        ``0.5 Σ e²`` at the solution.
    success : bool
        The solver converged and every linear block is stable.
    message : str
    n_samples : int
        Samples used, all bouts.
    n_bouts : int
    """

    model: HammersteinModel
    exercise: str
    fit_pct: tuple[float, ...]
    init_fit_pct: tuple[float, ...]
    cost: float
    success: bool
    message: str
    n_samples: int
    n_bouts: int

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (NaN as None); :meth:`from_dict` reads it back."""
        return {
            "kind": _VO2_KIND,
            "version": _VERSION,
            "exercise": self.exercise,
            "model": _model_to_dict(self.model),
            "fit_pct": [_f(v) for v in self.fit_pct],
            "init_fit_pct": [_f(v) for v in self.init_fit_pct],
            "cost": _f(self.cost),
            "success": self.success,
            "message": self.message,
            "n_samples": self.n_samples,
            "n_bouts": self.n_bouts,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PersonalVo2Model:
        """Rebuild from :meth:`to_dict`'s output.

        Raises
        ------
        InvalidInputError
            Wrong kind or version, a missing key, or an invalid model.
        """
        _check_kind(d, _VO2_KIND)
        try:
            return cls(
                model=_model_from_dict(d["model"]),
                exercise=str(d["exercise"]),
                fit_pct=tuple(_nan(v) for v in d["fit_pct"]),
                init_fit_pct=tuple(_nan(v) for v in d["init_fit_pct"]),
                cost=_nan(d["cost"]),
                success=bool(d["success"]),
                message=str(d["message"]),
                n_samples=int(d["n_samples"]),
                n_bouts=int(d["n_bouts"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"not a valid PersonalVo2Model dict: {exc!r}") from exc


def identify_vo2(
    inputs: ArrayLike,
    d_pct_vo2: ArrayLike,
    *,
    exercise: str,
    ts: float = TS,
    max_nfev: int = 2000,
    should_stop: Callable[[], bool] | None = None,
) -> PersonalVo2Model:
    """Fit a subject's Δ%VO2 Hammerstein model, started from the exercise's thesis preset.

    Parameters
    ----------
    inputs : array_like, shape (N, 3)
        Columns :data:`~cardiopace.science.vo2_presets.VO2_INPUTS`: ER (Hz), ΔRespR
        (breaths/min), Δ%HRmax (fraction); a row with a NaN is missing.
    d_pct_vo2 : array_like, shape (N,)
        Measured Δ%VO2 = (VO2 - VO2rest) / VO2max (fraction; NaN: missing), e.g. the
        10-s averages of :func:`cardiopace.science.gas_exchange.average_to_grid`.
    exercise : str
        'cycling' or 'rowing' (walking has no thesis preset).
    ts : float, s
    max_nfev : int
        Residual evaluations allowed to the solver.
    should_stop : callable, optional
        ``should_stop() -> bool``: True ends the fit early with the best iterate so far
        (e.g. the caller's time budget; see :func:`fit_hammerstein`); ``success`` is then
        False.

    Returns
    -------
    PersonalVo2Model

    Raises
    ------
    InvalidInputError
        Bad shapes, no preset for ``exercise``.
    PersonalModelError
        Too little data for the preset's orders.

    References
    ----------
    Thesis, section "Initialisation and Estimation of the Hammerstein Model"; Tables
    "Estimated coefficient f(u)" and "Estimated G(z)" (the preset).
    """
    preset = vo2_preset(exercise)
    u, y = _check_vo2_record(inputs, d_pct_vo2)
    step = check_positive(ts, "ts", unit="s")
    structure = _structure_of(preset)
    bouts = _vo2_bouts(u, y, structure)
    experiments: Sequence[tuple[ArrayLike, ArrayLike]] = [(b[0], b[1]) for b in bouts]
    try:
        fit = fit_hammerstein(
            experiments,
            structure,
            init=preset,
            input_names=VO2_INPUTS,
            ts=step,
            max_nfev=max_nfev,
            should_stop=should_stop,
        )
    except IdentificationError as exc:
        raise PersonalModelError(f"the Hammerstein model could not be fitted: {exc}") from exc
    init_fit = fit.init_fit_pct or tuple(
        _safe_fit(b[1], preset.simulate(b[0], initial=b[0][0])) for b in bouts
    )
    return PersonalVo2Model(
        model=fit.model,
        exercise=str(exercise).lower(),
        fit_pct=tuple(float(v) for v in fit.fit_pct),
        init_fit_pct=tuple(float(v) for v in init_fit),
        cost=float(fit.cost),
        success=bool(fit.success),
        message=str(fit.message),
        n_samples=sum(int(b[1].size) for b in bouts),
        n_bouts=len(bouts),
    )


def _vo2_bouts(
    u: NDArray[np.float64], y: NDArray[np.float64], structure: HammersteinStructure
) -> list[tuple[NDArray[np.float64], ...]]:
    """The runs with every input and Δ%VO2 present, long enough for the orders."""
    min_len = (
        max(
            max(nk + nb, nf)
            for nk, nb, nf in zip(structure.nk, structure.nb, structure.nf, strict=True)
        )
        + 2
    )
    bouts = split_bouts(u, y, min_len=min_len)
    if not bouts:
        raise PersonalModelError(
            f"no run of at least {min_len} samples with every input and Δ%VO2 present"
        )
    return bouts


def _check_vo2_record(
    inputs: ArrayLike, d_pct_vo2: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(inputs, d_pct_vo2)`` as float arrays, or InvalidInputError (see
    :func:`identify_vo2`)."""
    try:
        u = np.asarray(inputs, dtype=np.float64)
        y = np.asarray(d_pct_vo2, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError("inputs and d_pct_vo2 must be numeric arrays") from exc
    if u.ndim != 2 or u.shape[1] != len(VO2_INPUTS):
        raise InvalidInputError(
            f"inputs must have shape (N, {len(VO2_INPUTS)}) with columns {VO2_INPUTS}, "
            f"got {u.shape}"
        )
    if y.ndim != 1 or y.size != u.shape[0]:
        raise InvalidInputError(
            f"d_pct_vo2 must be 1-D with one value per row of inputs ({u.shape[0]}), "
            f"got shape {y.shape}"
        )
    if np.any(np.isinf(u)) or np.any(np.isinf(y)):
        raise InvalidInputError("inputs and d_pct_vo2 must be finite or NaN (missing)")
    return u, y


def _safe_fit(y: NDArray[np.float64], yh: NDArray[np.float64]) -> float:
    try:
        return quality_of_fit(y, yh)
    except InvalidInputError:
        return math.nan
