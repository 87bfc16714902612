"""Live VO2 estimation: the baseline, the Hammerstein inputs and the streaming estimator.

The estimator (thesis, section "Real-time Implementation of Estimation based Self
Biofeedback Control of VO2", steps 1-2): from the 5-min rest phase the runtime knows
HR_rest and RespR_rest; with age, sex, mass and height they give HRmax = 220 - age,
VO2max (Uth) and VO2rest (Harris-Benedict), :func:`vo2_baseline`. Every 10-s tick the
measured HR, RespR and ER become the Hammerstein inputs (:func:`vo2_inputs`, the order of
:data:`~cardiopace.science.vo2_presets.VO2_INPUTS`)::

    ER,   ΔRespR = RespR - RespR_rest,   Δ%HRmax = (HR - HR_rest) / HRmax

and the model's output Δ%VO2 gives ``VO2_est = VO2rest + VO2max * Δ%VO2``
(:func:`vo2_from_fraction`). :class:`Vo2Estimator` runs the model one tick at a time; its
state (:class:`Vo2EstimatorState`) is a small frozen value the runtime may snapshot.

The controllers that use the estimate are in :mod:`cardiopace.science.vo2_control`.

References
----------
Thesis, chapter "Estimation and Control of Oxygen Consumption During Cycling and Rowing
Exercises": sections "Estimating Rest and Maximum VO2", "Real-time Implementation of
Estimation based Self Biofeedback Control of VO2" and Table "Steady state error and
transient time" (``table11a``); ``docs/thesis.md``, "VO2 estimation".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import check_range
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hammerstein import HammersteinModel, LinearBlock
from cardiopace.science.physiology import HR_REST_RANGE, Sex, hr_max, vo2_max, vo2_rest

__all__ = [
    "RESP_REST_RANGE",
    "VO2MAX_RANGE",
    "VO2REST_RANGE",
    "Vo2Baseline",
    "Vo2Estimator",
    "Vo2EstimatorState",
    "vo2_baseline",
    "vo2_estimator_init",
    "vo2_estimator_step",
    "vo2_from_fraction",
    "vo2_inputs",
    "vo2_to_fraction",
]

VO2MAX_RANGE: tuple[float, float] = (10.0, 95.0)
"""Accepted measured VO2max, ml/min/kg (from a deconditioned patient to an elite athlete)."""
VO2REST_RANGE: tuple[float, float] = (1.5, 8.0)
"""Accepted measured VO2rest, ml/min/kg (1 MET is 3.5)."""
RESP_REST_RANGE: tuple[float, float] = (4.0, 40.0)
"""Accepted resting respiratory rate, breaths/min."""


# --------------------------------------------------------------------------------------
# Baseline and inputs
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Vo2Baseline:
    """The subject's constants of the VO2 estimator.

    Attributes
    ----------
    hr_rest : float, bpm
        Mean HR of the rest phase.
    resp_rest : float, breaths/min
        Mean RespR of the rest phase.
    hr_max : float, bpm
    vo2_rest : float, ml/min/kg
    vo2_max : float, ml/min/kg
    hr_max_source, vo2_rest_source, vo2_max_source : str
        ``"measured"`` or ``"formula"``.
    """

    hr_rest: float
    resp_rest: float
    hr_max: float
    vo2_rest: float
    vo2_max: float
    hr_max_source: str = "formula"
    vo2_rest_source: str = "formula"
    vo2_max_source: str = "formula"

    def __post_init__(self) -> None:
        check_range(self.hr_rest, "hr_rest", *HR_REST_RANGE, unit="bpm")
        check_range(self.resp_rest, "resp_rest", *RESP_REST_RANGE, unit="breaths/min")
        check_range(self.hr_max, "hr_max", self.hr_rest, 260.0, inclusive=False, unit="bpm")
        check_range(self.vo2_rest, "vo2_rest", *VO2REST_RANGE, unit="ml/min/kg")
        check_range(self.vo2_max, "vo2_max", *VO2MAX_RANGE, unit="ml/min/kg")
        if self.vo2_max <= self.vo2_rest:
            raise InvalidInputError(
                f"vo2_max must exceed vo2_rest = {self.vo2_rest}, got {self.vo2_max}"
            )
        for name in ("hr_max_source", "vo2_rest_source", "vo2_max_source"):
            if getattr(self, name) not in ("measured", "formula"):
                raise InvalidInputError(f"{name} must be 'measured' or 'formula'")


def vo2_baseline(
    *,
    age: float,
    sex: str | Sex,
    mass_kg: float,
    height_cm: float,
    hr_rest: float,
    resp_rest: float,
    vo2max_measured: float | None = None,
    vo2rest_measured: float | None = None,
) -> Vo2Baseline:
    """The estimator's baseline from the subject's data and the rest phase.

    Parameters
    ----------
    age : float, years
        10 to 100.
    sex : {'male', 'female'}
    mass_kg : float, kg
        20 to 250.
    height_cm : float, cm
        100 to 230.
    hr_rest : float, bpm
        Mean HR of the rest phase, 30 to 120.
    resp_rest : float, breaths/min
        Mean RespR of the rest phase, 4 to 40.
    vo2max_measured : float, optional, ml/min/kg
        A measured VO2max (e.g. from a gas-analyser test), 10 to 95; replaces Uth's
        ``15.33 HRmax / HRrest``.
    vo2rest_measured : float, optional, ml/min/kg
        A measured VO2rest, 1.5 to 8; replaces Harris-Benedict.

    Returns
    -------
    Vo2Baseline

    References
    ----------
    Thesis, section "Estimating Rest and Maximum VO2"; :mod:`cardiopace.science.physiology`.

    Examples
    --------
    >>> b = vo2_baseline(age=25, sex="male", mass_kg=75, height_cm=175, hr_rest=60,
    ...                  resp_rest=12)
    >>> b.hr_max, round(b.vo2_max, 2), round(b.vo2_rest, 3), b.vo2_max_source
    (195.0, 49.82, 3.463, 'formula')
    """
    hmax = hr_max(age)
    hr_r = check_range(hr_rest, "hr_rest", *HR_REST_RANGE, unit="bpm")
    if vo2max_measured is None:
        vmax, vmax_src = vo2_max(age, hr_r), "formula"
    else:
        vmax = check_range(vo2max_measured, "vo2max_measured", *VO2MAX_RANGE, unit="ml/min/kg")
        vmax_src = "measured"
    if vo2rest_measured is None:
        vrest, vrest_src = vo2_rest(sex, age, mass_kg, height_cm), "formula"
    else:
        vrest = check_range(vo2rest_measured, "vo2rest_measured", *VO2REST_RANGE, unit="ml/min/kg")
        vrest_src = "measured"
    return Vo2Baseline(
        hr_rest=hr_r,
        resp_rest=check_range(resp_rest, "resp_rest", *RESP_REST_RANGE, unit="breaths/min"),
        hr_max=hmax,
        vo2_rest=vrest,
        vo2_max=vmax,
        vo2_rest_source=vrest_src,
        vo2_max_source=vmax_src,
    )


def vo2_inputs(
    baseline: Vo2Baseline, *, hr: ArrayLike, er_hz: ArrayLike, resp: ArrayLike
) -> NDArray[np.float64]:
    """The Hammerstein inputs ``[ER, ΔRespR, Δ%HRmax]`` from measured values.

    Parameters
    ----------
    baseline : Vo2Baseline
    hr : float or array_like, bpm
    er_hz : float or array_like, Hz
    resp : float or array_like, breaths/min

    Returns
    -------
    ndarray, shape (3,) for scalars or (N, 3)
        ``[er_hz, resp - resp_rest, (hr - hr_rest) / hr_max]`` (NaN passes through).

    Examples
    --------
    >>> b = Vo2Baseline(hr_rest=70, resp_rest=12, hr_max=190, vo2_rest=3.5, vo2_max=40)
    >>> vo2_inputs(b, hr=108, er_hz=1.0, resp=20).tolist()
    [1.0, 8.0, 0.2]
    """
    h, e, r = np.broadcast_arrays(
        np.asarray(hr, dtype=np.float64),
        np.asarray(er_hz, dtype=np.float64),
        np.asarray(resp, dtype=np.float64),
    )
    out = np.stack([e, r - baseline.resp_rest, (h - baseline.hr_rest) / baseline.hr_max], -1)
    return np.asarray(out, dtype=np.float64)


def vo2_from_fraction(baseline: Vo2Baseline, d_pct_vo2: ArrayLike) -> NDArray[np.float64]:
    """``VO2 = VO2rest + VO2max * Δ%VO2`` (ml/min/kg) from the model's output (fraction)."""
    d = np.asarray(d_pct_vo2, dtype=np.float64)
    return np.asarray(baseline.vo2_rest + baseline.vo2_max * d, dtype=np.float64)


def vo2_to_fraction(baseline: Vo2Baseline, vo2: ArrayLike) -> NDArray[np.float64]:
    """``Δ%VO2 = (VO2 - VO2rest) / VO2max``, the inverse of :func:`vo2_from_fraction`."""
    v = np.asarray(vo2, dtype=np.float64)
    return np.asarray((v - baseline.vo2_rest) / baseline.vo2_max, dtype=np.float64)


# --------------------------------------------------------------------------------------
# Streaming estimator
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Vo2EstimatorState:
    """The estimator's memory: one transposed-direct-form-II state per linear block.

    Attributes
    ----------
    z : tuple of tuple of float
        ``z_i`` of block ``i`` (the ``zi`` of :func:`scipy.signal.lfilter`).
    last : tuple of float
        Last good raw measurements ``(hr, er_hz, resp)``, held over missing values.
    ticks : int
        Updates so far.
    """

    z: tuple[tuple[float, ...], ...]
    last: tuple[float, float, float]
    ticks: int = 0


def _padded(block: LinearBlock) -> tuple[list[float], list[float]]:
    n = block.order
    b = [*block.b, *([0.0] * (n + 1 - len(block.b)))]
    f = [*block.f, *([0.0] * (n + 1 - len(block.f)))]
    return b, f


def _steady_z(block: LinearBlock, w: float) -> tuple[float, ...]:
    # back-substitution of the DF2T recursion for a constant input w and output G(1) w
    b, f = _padded(block)
    n = block.order
    y = block.dc_gain() * w
    z = [0.0] * n
    acc = 0.0
    for i in range(n - 1, -1, -1):
        acc += b[i + 1] * w - f[i + 1] * y
        z[i] = acc
    return tuple(z)


def _block_step(
    block: LinearBlock, z: tuple[float, ...], w: float
) -> tuple[float, tuple[float, ...]]:
    b, f = _padded(block)
    n = block.order
    y = b[0] * w + (z[0] if n else 0.0)
    new = [0.0] * n
    for i in range(n):
        nxt = z[i + 1] if i + 1 < n else 0.0
        new[i] = b[i + 1] * w - f[i + 1] * y + nxt
    return y, tuple(new)


def _scalar(x: object) -> float:
    return float(np.asarray(x, dtype=np.float64).reshape(-1)[0])


def _good(x: object, lo: float, hi: float) -> float | None:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and lo <= v <= hi else None


def vo2_estimator_init(model: HammersteinModel, baseline: Vo2Baseline) -> Vo2EstimatorState:
    """The estimator at rest: every block in the steady state of the rest inputs.

    The rest inputs are ER = 0, ΔRespR = 0 and Δ%HRmax = 0 (HR = HR_rest, RespR =
    RespR_rest), which are also the held values until a first good measurement arrives.
    """
    if model.nu != 3:
        raise InvalidInputError(f"model must have 3 inputs (ER, ΔRespR, Δ%HRmax), got {model.nu}")
    z = tuple(
        _steady_z(blk, _scalar(nl(0.0)))
        for blk, nl in zip(model.blocks, model.nonlinearities, strict=True)
    )
    return Vo2EstimatorState(z=z, last=(baseline.hr_rest, 0.0, baseline.resp_rest))


def vo2_estimator_step(
    model: HammersteinModel,
    baseline: Vo2Baseline,
    state: Vo2EstimatorState,
    *,
    hr: float | None,
    er_hz: float | None,
    resp: float | None,
) -> tuple[Vo2EstimatorState, float]:
    """One 10-s tick of the estimator: new state and VO2_est (ml/min/kg).

    Parameters
    ----------
    model : HammersteinModel
        Inputs ``[ER, ΔRespR, Δ%HRmax]``, output Δ%VO2.
    baseline : Vo2Baseline
    state : Vo2EstimatorState
    hr : float or None, bpm
        Measured HR of this tick; None, NaN, inf or outside 30-230 bpm is *missing*.
    er_hz : float or None, Hz
        Estimated cadence over the last period; missing if None, non-finite, < 0 or > 5.
    resp : float or None, breaths/min
        Measured RespR; missing if None, non-finite, < 0 or > 80.

    Returns
    -------
    state : Vo2EstimatorState
    vo2_est : float, ml/min/kg
        Always finite: a missing input holds its last good value (the rest value before
        the first one), so a dropped sensor freezes that input rather than the estimate.

    References
    ----------
    Thesis, section "Real-time Implementation of Estimation based Self Biofeedback Control
    of VO2" (the linear blocks as state-space models, one step per 10-s sample).
    """
    h = _good(hr, 30.0, 230.0)
    e = _good(er_hz, 0.0, 5.0)
    r = _good(resp, 0.0, 80.0)
    last = (
        state.last[0] if h is None else h,
        state.last[1] if e is None else e,
        state.last[2] if r is None else r,
    )
    u = vo2_inputs(baseline, hr=last[0], er_hz=last[1], resp=last[2])
    y = 0.0
    zs: list[tuple[float, ...]] = []
    for i, (blk, nl) in enumerate(zip(model.blocks, model.nonlinearities, strict=True)):
        yi, zi = _block_step(blk, state.z[i], _scalar(nl(u[i])))
        y += yi
        zs.append(zi)
    vo2 = baseline.vo2_rest + baseline.vo2_max * y
    return Vo2EstimatorState(z=tuple(zs), last=last, ticks=state.ticks + 1), float(vo2)


class Vo2Estimator:
    """Streaming VO2 estimator: ``update(hr=, er_hz=, resp=) -> VO2_est`` once per tick.

    Parameters
    ----------
    model : HammersteinModel
        e.g. :func:`cardiopace.science.vo2_presets.vo2_preset`.
    baseline : Vo2Baseline

    Notes
    -----
    Starts in the steady state of the rest inputs (see :func:`vo2_estimator_init`); a
    missing input holds its last good value (see :func:`vo2_estimator_step`). ``state``
    is a frozen value: the runtime may keep it as a snapshot and ``restore`` it later.

    Examples
    --------
    >>> from cardiopace.science.vo2_presets import vo2_preset
    >>> b = Vo2Baseline(hr_rest=70, resp_rest=12, hr_max=190, vo2_rest=3.5, vo2_max=40)
    >>> est = Vo2Estimator(vo2_preset("cycling"), b)
    >>> v = est.update(hr=70, er_hz=0.0, resp=12)   # at rest: the model's rest value
    >>> round(v, 2)
    2.18
    """

    def __init__(self, model: HammersteinModel, baseline: Vo2Baseline) -> None:
        self.model = model
        self.baseline = baseline
        self.state = vo2_estimator_init(model, baseline)
        self.last_inputs: NDArray[np.float64] = vo2_inputs(
            baseline, hr=baseline.hr_rest, er_hz=0.0, resp=baseline.resp_rest
        )

    def update(self, *, hr: float | None, er_hz: float | None, resp: float | None) -> float:
        """Advance one tick; returns VO2_est (ml/min/kg)."""
        self.state, vo2 = vo2_estimator_step(
            self.model, self.baseline, self.state, hr=hr, er_hz=er_hz, resp=resp
        )
        h, e, r = self.state.last
        self.last_inputs = vo2_inputs(self.baseline, hr=h, er_hz=e, resp=r)
        return vo2

    def restore(self, state: Vo2EstimatorState) -> None:
        """Continue from a snapshot taken from :attr:`state`."""
        if len(state.z) != len(self.model.blocks):
            raise InvalidInputError("state does not belong to this model (block count)")
        self.state = state
        h, e, r = state.last
        self.last_inputs = vo2_inputs(self.baseline, hr=h, er_hz=e, resp=r)
