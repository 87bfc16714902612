"""Live VO2 estimation and VO2 control: baseline, streaming estimator, SBF and model-based.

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

Two controllers answer ``update(vo2_est, er_est, t, *, inputs=None) -> ER_T`` after
``reset(ctx)`` (:class:`Vo2ControlContext`), with ER_T always inside ``ctx.band``:

- :class:`SbfController`, the thesis's self-biofeedback rule (speed up below 0.95 target,
  slow down above 1.05, maintain between), expressed as a cadence target so that the word
  rides through the same HAS cue and safety supervisor as every other controller;
- :class:`Vo2ModelController`, a model-based controller: static-map inversion of the
  Hammerstein model for the ER input (feedforward) plus a PI correction with gains from
  the linearised ER path (lambda tuning), anti-windup and the rate limit.

References
----------
Thesis, chapter "Estimation and Control of Oxygen Consumption During Cycling and Rowing
Exercises": sections "Estimating Rest and Maximum VO2", "Real-time Implementation of
Estimation based Self Biofeedback Control of VO2" and Table "Steady state error and
transient time" (``table11a``); ``thesis-facts.md``, "VO2 estimation".
D. E. Rivera, M. Morari and S. Skogestad, "Internal model control. 4. PID controller
design", Ind. Eng. Chem. Process Des. Dev. 25 (1986) 252-265 (lambda tuning).
K. J. Åström and T. Hägglund, *Advanced PID Control*, ISA 2006, sections 3.4 (set-point
weighting) and 3.5 (anti-windup by tracking).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

from cardiopace.science._checks import check_band, check_positive, check_range
from cardiopace.science.controllers import clamp_to_band, hold_on_missing
from cardiopace.science.cues import HAS_DEAD_BAND, Cue, sbf_cue
from cardiopace.science.errors import DesignError, InvalidInputError
from cardiopace.science.hammerstein import HammersteinModel, LinearBlock
from cardiopace.science.physiology import HR_REST_RANGE, Sex, hr_max, vo2_max, vo2_rest
from cardiopace.science.presets import TS

__all__ = [
    "RESP_REST_RANGE",
    "SBF_ER_FACTOR",
    "THESIS_VO2_PROFILE",
    "VO2MAX_RANGE",
    "VO2REST_RANGE",
    "ErPathTuning",
    "SbfController",
    "Vo2Baseline",
    "Vo2ControlContext",
    "Vo2Estimator",
    "Vo2EstimatorState",
    "Vo2ModelController",
    "Vo2Phase",
    "Vo2Profile",
    "er_path_tuning",
    "invert_er",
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

_COUPLING_TAU_S = 60.0
_COUPLING_MEMORY_S = 600.0

SBF_ER_FACTOR = 2.0 * HAS_DEAD_BAND
"""Relative offset of the SBF cadence target from ER_est (twice the HAS dead band)."""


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


# --------------------------------------------------------------------------------------
# Targets
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Vo2Phase:
    """One constant-target phase of a VO2 profile (``duration_s`` s at ``vo2_target``)."""

    name: str
    duration_s: float
    vo2_target: float

    def __post_init__(self) -> None:
        check_positive(self.duration_s, "duration_s", unit="s")
        check_range(self.vo2_target, "vo2_target", 1.0, 90.0, unit="ml/min/kg")


@dataclass(frozen=True, slots=True)
class Vo2Profile:
    """A piecewise-constant VO2 target from t = 0 (the end of rest); the last phase holds."""

    phases: tuple[Vo2Phase, ...]

    def __post_init__(self) -> None:
        if not self.phases:
            raise InvalidInputError("a VO2 profile needs at least one phase")

    @property
    def duration_s(self) -> float:
        """Total duration, s."""
        return sum(p.duration_s for p in self.phases)

    def starts(self) -> tuple[float, ...]:
        """Start time of each phase, s."""
        out, acc = [], 0.0
        for p in self.phases:
            out.append(acc)
            acc += p.duration_s
        return tuple(out)

    def target(self, t: float) -> float:
        """VO2 target at ``t`` (s from the end of rest), ml/min/kg."""
        acc = 0.0
        for p in self.phases:
            acc += p.duration_s
            if t < acc:
                return p.vo2_target
        return self.phases[-1].vo2_target


THESIS_VO2_PROFILE = Vo2Profile((Vo2Phase("high", 600.0, 20.0), Vo2Phase("low", 600.0, 10.0)))
"""The thesis's SBF experiment after the 5-min rest: 10 min at 20 ml/min/kg, then 10 min at
10. The thesis gives the targets, not the durations; its subjects reach the low phase's
steady state at 690-820 s, 90-210 s after the switch (Table ``table11a``, T_HL), which puts
the switch at 600 s. The low phase is given the same 10 min."""


# --------------------------------------------------------------------------------------
# Controllers
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Vo2ControlContext:
    """What a VO2 controller is told at the start of the exercise.

    Attributes
    ----------
    band : tuple of float, Hz
        ER band; ER_T never leaves it.
    baseline : Vo2Baseline
    model : HammersteinModel
        The estimator's model.
    target : callable
        ``target(t) -> VO2 target`` (ml/min/kg), ``t`` in s since the end of rest.
    ts : float, s
    max_step_hz : float or None, Hz
        Largest change of ER_T per tick.
    """

    band: tuple[float, float]
    baseline: Vo2Baseline
    model: HammersteinModel
    target: Callable[[float], float]
    ts: float = TS
    max_step_hz: float | None = None

    def __post_init__(self) -> None:
        check_band(self.band, "band")
        check_positive(self.ts, "ts", unit="s")
        if self.max_step_hz is not None:
            check_positive(self.max_step_hz, "max_step_hz", unit="Hz")
        if self.model.nu != 3:
            raise InvalidInputError(f"model must have 3 inputs, got {self.model.nu}")

    def vo2_target(self, t: float) -> float:
        """The target at ``t``, checked to be a finite positive number."""
        return check_positive(self.target(t), "target(t)", unit="ml/min/kg")


def _finite(x: object) -> float | None:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class SbfController:
    """The thesis's VO2 self-biofeedback rule as a cadence target.

    The SBF word (:func:`cardiopace.science.cues.sbf_cue`, ±5 % of the target) is turned
    into ``ER_T = ER_est (1 + 2 d)`` for *speed up*, ``ER_est (1 - 2 d)`` for *slow down*
    and ``ER_T = ER_est`` for *maintain*, with ``d`` = :data:`~cardiopace.science.cues.
    HAS_DEAD_BAND` (5 %). The runtime's HAS cue from ``(ER_T, ER_est)`` then says the same
    word (an error of ±9-11 % is beyond the HAS dead band, 0 % is inside it), so the SBF
    word rides through the same safety supervisor as any other controller's ER_T: band,
    rate limit, HR ceiling, missing-HR rule, stop. ER_T is clipped to the band (at the
    band's top *speed up* becomes *maintain*, which is the safe reading). No rate limit
    is applied here: ER_T is always within 10 % of the cadence performed, and the
    supervisor applies ``max_step_hz`` on its own. With ER_est unknown (None, NaN,
    <= 0) the last ER_T is held (the band's middle at the first tick).

    References
    ----------
    Thesis, section "Real-time Implementation of Estimation based Self Biofeedback Control
    of VO2", the rule U(n).
    """

    name = "vo2-sbf"

    def __init__(self) -> None:
        self._ctx: Vo2ControlContext | None = None
        self._u_prev: float | None = None
        self.cue: Cue = Cue.MAINTAIN

    def reset(self, ctx: Vo2ControlContext) -> None:
        """Start a new exercise phase."""
        self._ctx = ctx
        self._u_prev = None
        self.cue = Cue.MAINTAIN

    def update(
        self,
        vo2_est: float,
        er_est: float,
        t: float,
        *,
        inputs: NDArray[np.float64] | None = None,
    ) -> float:
        """ER_T (Hz) for this tick; see the class docstring."""
        if self._ctx is None:
            raise InvalidInputError(f"{self.name}: call reset(ctx) before update()")
        lo, hi = self._ctx.band
        self.cue = sbf_cue(_finite(vo2_est), self._ctx.vo2_target(t))
        e = _finite(er_est)
        if e is None or e <= 0.0:
            u = self._u_prev if self._u_prev is not None else 0.5 * (lo + hi)
        elif self.cue is Cue.SPEED_UP:
            u = e * (1.0 + SBF_ER_FACTOR)
        elif self.cue is Cue.SLOW_DOWN:
            u = e * (1.0 - SBF_ER_FACTOR)
        else:
            u = e
        u = min(max(u, lo), hi)
        self._u_prev = u
        return u


def invert_er(
    model: HammersteinModel,
    d_target: float,
    d_resp: float,
    d_pct_hrmax: float,
    band: tuple[float, float],
    *,
    near: float | None = None,
    grid: int = 57,
    coupling: tuple[float, float] = (0.0, 0.0),
) -> tuple[float, bool]:
    """Solve the static map for ER: ``model.steady_state([ER, d_resp, d_pct_hrmax]) = d``.

    Parameters
    ----------
    model : HammersteinModel
    d_target : float
        Wanted Δ%VO2 (fraction).
    d_resp : float, breaths/min
    d_pct_hrmax : float
        Held at their current values.
    band : tuple of float, Hz
        Search interval.
    near : float, optional, Hz
        With several solutions (the map need not be monotonic), the one closest to
        ``near``; else the lowest cadence that reaches the target.
    grid : int
        Points of the bracketing grid over the band (>= 2).
    coupling : tuple of float
        ``(g_r, g_h)``: ΔRespR and Δ%HRmax are taken as ``d_resp + g_r ER`` and
        ``d_pct_hrmax + g_h ER`` (breaths/min per Hz, 1/Hz); (0, 0) holds them.

    Returns
    -------
    er : float, Hz
        Inside the band. When no ER in the band reaches ``d_target`` it is the grid point
        whose steady state comes closest (saturation).
    reached : bool
        Whether the target is reachable in the band.

    References
    ----------
    Brent's method (:func:`scipy.optimize.brentq`) on each bracket of a sign change.
    """
    lo, hi = check_band(band, "band")
    xs = np.linspace(lo, hi, max(2, int(grid)))
    gr, gh = float(coupling[0]), float(coupling[1])
    u = np.column_stack([xs, d_resp + gr * xs, d_pct_hrmax + gh * xs])
    g = np.asarray(model.steady_state(u), dtype=np.float64) - d_target
    if not np.all(np.isfinite(g)):
        raise InvalidInputError("the static map is not finite over the band")

    def fun(x: float) -> float:
        ux = np.array([x, d_resp + gr * x, d_pct_hrmax + gh * x])
        return float(model.steady_state(ux)) - d_target

    roots: list[float] = [float(xs[i]) for i in np.flatnonzero(g == 0.0)]
    for i in np.flatnonzero(g[:-1] * g[1:] < 0.0):
        roots.append(float(brentq(fun, float(xs[i]), float(xs[i + 1]), xtol=1e-9)))
    if not roots:
        return float(xs[int(np.argmin(np.abs(g)))]), False
    if near is not None and math.isfinite(near):
        return min(roots, key=lambda r: abs(r - near)), True
    return min(roots), True


@dataclass(frozen=True, slots=True)
class ErPathTuning:
    """Lambda-tuned PI gains of the linearised ER path at one operating point.

    Attributes
    ----------
    gain : float, ml/min/kg per Hz
        ``K = G_1(1) f_1'(ER) VO2max``.
    tau_s : float, s
        Time constant of ``B_1/F_1`` (63 % of its step response, after the delay).
    delay_s : float, s
        ``theta = (nk_1 + 0.5) ts``.
    lam_s : float, s
        Closed-loop time constant lambda.
    kc : float, Hz per ml/min/kg
        ``tau / (K (lambda + theta))``.
    ti_s : float, s
        ``tau``.
    """

    gain: float
    tau_s: float
    delay_s: float
    lam_s: float
    kc: float
    ti_s: float


def _step_tau(block: LinearBlock, ts: float) -> float:
    # 63 % rise time of the unit step response, minus the block's own delay
    n = 2000
    y = np.zeros(n)
    z = _steady_z(block, 0.0)
    for k in range(n):
        y[k], z = _block_step(block, z, 1.0)
    final = block.dc_gain()
    if not (math.isfinite(final) and final != 0.0):
        raise DesignError("B_1/F_1 needs a finite non-zero DC gain")
    k63 = int(np.argmax(y / final >= 1.0 - math.exp(-1.0)))
    return max(ts, (k63 - block.nk + 1) * ts)


def er_path_tuning(
    model: HammersteinModel,
    baseline: Vo2Baseline,
    er_hz: float,
    *,
    ts: float = TS,
    lam_s: float | None = None,
    min_gain: float = 0.0,
    coupled: tuple[float, float] = (0.0, 0.0),
) -> ErPathTuning:
    """PI gains from the Hammerstein ER path linearised at ``er_hz``.

    The path ``ER -> f_1 -> B_1/F_1 -> Δ%VO2 -> VO2`` is approximated as first order plus
    delay: gain ``K = G_1(1) f_1'(ER) VO2max``; time constant ``tau`` the time the step
    response of ``B_1/F_1`` takes from its delay to 63 % of its final value (the
    two-point FOPDT fit; the largest pole radius would mislead where a slow pole carries
    little of the gain, as rowing's 0.989); delay ``theta = (nk_1 + 0.5) ts``, the model's
    delay plus the half sample of the cadence being a mean over the period. Lambda
    (IMC) tuning: ``Kc = tau / (K (lambda + theta))``, ``Ti = tau``, with ``lambda = tau``
    by default (closed loop as fast as the open loop: the robust choice of Rivera, Morari
    and Skogestad 1986, which tolerates a plant gain up to about twice the model's).
    ``K`` is floored at ``min_gain`` (where ``f_1`` is flat or folds over).

    Parameters
    ----------
    model : HammersteinModel
    baseline : Vo2Baseline
    er_hz : float, Hz
        Operating point.
    ts : float, s
    lam_s : float, optional, s
        Lambda; default ``tau``.
    min_gain : float, ml/min/kg per Hz
        Floor of ``K`` (>= 0); a ``K`` <= 0 after the floor raises DesignError.
    coupled : tuple of float
        ``(K_c, tau_c)``: the gain (ml/min/kg per Hz) and time constant (s) of the paths
        through HR and RespR, added to ``K``; ``tau`` becomes the gain-weighted mean of
        the two time constants (used by :class:`Vo2ModelController` with coupling).

    Returns
    -------
    ErPathTuning
    """
    blk = model.blocks[0]
    g1 = blk.dc_gain()
    slope = _scalar(model.nonlinearities[0].derivative(er_hz))
    k = max(g1 * slope * baseline.vo2_max, float(min_gain))
    if not (math.isfinite(k) and k > 0.0):
        raise DesignError(f"the ER path has no positive gain at ER = {er_hz} Hz (K = {k})")
    tau = _step_tau(blk, ts)
    kc_gain, tau_c = float(coupled[0]), float(coupled[1])
    if kc_gain > 0.0 and math.isfinite(kc_gain) and math.isfinite(tau_c):
        tau = (k * tau + kc_gain * tau_c) / (k + kc_gain)
        k += kc_gain
    theta = (blk.nk + 0.5) * ts
    lam = tau if lam_s is None else check_positive(lam_s, "lam_s", unit="s")
    kc = tau / (k * (lam + theta))
    return ErPathTuning(gain=k, tau_s=tau, delay_s=theta, lam_s=lam, kc=kc, ti_s=tau)


class Vo2ModelController:
    """Model-based VO2 control: static-map inversion plus a lambda-tuned PI correction.

    Each tick, with ``d* = (target - VO2rest) / VO2max``:

    1. **Feedforward.** ``u_ff`` solves the Hammerstein static map for ER with
       :func:`invert_er` on the band (saturating when the target is out of reach), with
       ΔRespR and Δ%HRmax taken at their *predicted steady state* ``g_r ER`` and
       ``g_h ER``. The coupling gains ``g_r``, ``g_h`` are the subject's, estimated online
       by exponentially weighted least squares (forgetting time 600 s) of the measured
       ΔRespR and Δ%HRmax (``inputs``) on the cadence ER_est low-passed with a 60-s time
       constant (the order of the HR response of the thesis's mean model, 56 s, and of
       the ventilatory response, 30-60 s); before any exercise data they are 0. Why not
       hold ΔRespR and Δ%HRmax at their *current* values (``coupling=False``): the
       feedforward then feeds back HR through the map, with a loop gain
       ``(G_3 f_3' dΔ%HRmax/dER + G_2 f_2' dΔRespR/dER) / (G_1 f_1')`` of about 0.05 for
       cycling but about 4 for rowing (its ER path is weak, 6.5 ml/min/kg per Hz, and
       VO2 rises mostly through HR): on the rowing subjects of :mod:`cardiopace.sim.vo2`
       the cue then swung between the band's edges with a period of about 2 min.
    2. **Correction.** A PI in velocity form with the proportional part on the measurement
       (set-point weight 0), ``v_k = v_{k-1} - Kc (y_k - y_{k-1}) + Kc ts / Ti e_k``,
       ``e = target - VO2_est``: a step of the target moves only the feedforward, and when
       VO2_est follows a first-order response to it the two PI terms cancel (no
       overshoot from the integral), while any lasting error (a model mismatch of the
       HR and RespR paths, a subject who does not follow the cue) is integrated away.
       Gains: :func:`er_path_tuning` at ``u_ff``, K floored at a quarter of the ER path's
       mean gain over the band (its secant); with coupling, K also counts the gain
       through the predicted HR and RespR (``VO2max (G_2 f_2' g_r + G_3 f_3' g_h)``,
       time constant 60 s), so the PI is not 5 times too aggressive for rowing.
    3. **Limits.** ``ER_T = u_ff + v`` is clipped to the band and rate-limited by
       ``ctx.max_step_hz`` (:func:`~cardiopace.science.controllers.clamp_to_band`); the
       integrator then tracks what was applied, ``v = ER_T - u_ff`` (anti-windup by
       tracking), so it never winds up at a band edge.

    A missing VO2_est (NaN) holds the last ER_T, never faster than the band's middle
    (:func:`~cardiopace.science.controllers.hold_on_missing`). ``er_est`` is not used:
    the estimator has already seen it through VO2_est.

    Parameters
    ----------
    lam_s : float, optional, s
        Lambda of the tuning (default: the ER path's time constant).
    coupling : bool
        Predict ΔRespR and Δ%HRmax from the cadence (default) or hold the current ones.

    References
    ----------
    Rivera, Morari and Skogestad (1986); Åström and Hägglund (2006), sections 3.4-3.5.
    """

    name = "vo2-control"

    def __init__(self, *, lam_s: float | None = None, coupling: bool = True) -> None:
        self.lam_s = lam_s
        self.coupling = coupling
        self._er_lp = 0.0
        self._ls = [0.0, 0.0, 0.0]  # sum x_r er_lp, sum x_h er_lp, sum er_lp^2 (weighted)
        self._ctx: Vo2ControlContext | None = None
        self._u_prev: float | None = None
        self._v = 0.0
        self._y_prev: float | None = None
        self._d_resp = 0.0
        self._d_hr = 0.0
        self._min_gain = 0.0
        self.u_ff = math.nan
        self.reached = True
        self.tuning: ErPathTuning | None = None

    def reset(self, ctx: Vo2ControlContext) -> None:
        """Start a new exercise phase (checks that the ER path raises VO2 over the band)."""
        lo, hi = ctx.band
        s = ctx.model.steady_state(np.array([[lo, 0.0, 0.0], [hi, 0.0, 0.0]]))
        s_arr = np.asarray(s, dtype=np.float64)
        secant = float(s_arr[1] - s_arr[0]) / (hi - lo) * ctx.baseline.vo2_max
        if not (math.isfinite(secant) and secant > 0.0):
            raise DesignError(
                f"the model's ER path does not raise VO2 over the band {ctx.band} Hz "
                f"(mean gain {secant:.3g} ml/min/kg per Hz)"
            )
        self._ctx = ctx
        self._min_gain = 0.25 * secant
        self._u_prev = None
        self._v = 0.0
        self._y_prev = None
        self._d_resp = 0.0
        self._d_hr = 0.0
        self.u_ff = math.nan
        self.reached = True
        self.tuning = None
        self._er_lp = 0.0
        self._ls = [0.0, 0.0, 0.0]

    @property
    def coupling_gains(self) -> tuple[float, float]:
        """Estimated ``(g_r, g_h)``: breaths/min per Hz and Δ%HRmax per Hz (>= 0)."""
        den = self._ls[2]
        if den < 1e-6:
            return 0.0, 0.0
        return max(0.0, self._ls[0] / den), max(0.0, self._ls[1] / den)

    def _learn(self, er: float | None, dr: float | None, dh: float | None, ts: float) -> None:
        if er is None or dr is None or dh is None:
            return
        a = math.exp(-ts / _COUPLING_TAU_S)
        self._er_lp = a * self._er_lp + (1.0 - a) * er
        rho = math.exp(-ts / _COUPLING_MEMORY_S)
        x = self._er_lp
        self._ls = [
            rho * self._ls[0] + dr * x,
            rho * self._ls[1] + dh * x,
            rho * self._ls[2] + x * x,
        ]

    def update(
        self,
        vo2_est: float,
        er_est: float,
        t: float,
        *,
        inputs: NDArray[np.float64] | None = None,
    ) -> float:
        """ER_T (Hz) for this tick; see the class docstring."""
        ctx = self._ctx
        if ctx is None:
            raise InvalidInputError(f"{self.name}: call reset(ctx) before update()")
        if inputs is not None:
            arr = np.asarray(inputs, dtype=np.float64).reshape(-1)
            if arr.size == 3:
                er, dr, dh = _finite(arr[0]), _finite(arr[1]), _finite(arr[2])
                self._d_resp = self._d_resp if dr is None else dr
                self._d_hr = self._d_hr if dh is None else dh
                self._learn(er, dr, dh, ctx.ts)
        y = _finite(vo2_est)
        if y is None:
            self._u_prev = hold_on_missing(self._u_prev, ctx.band)
            return self._u_prev
        target = ctx.vo2_target(t)
        d_star = (target - ctx.baseline.vo2_rest) / ctx.baseline.vo2_max
        if self.coupling:
            u_ff, self.reached = invert_er(
                ctx.model,
                d_star,
                0.0,
                0.0,
                ctx.band,
                near=self._u_prev,
                coupling=self.coupling_gains,
            )
        else:
            u_ff, self.reached = invert_er(
                ctx.model, d_star, self._d_resp, self._d_hr, ctx.band, near=self._u_prev
            )
        coupled = (0.0, 0.0)
        if self.coupling:
            gr, gh = self.coupling_gains
            m = ctx.model
            g2 = m.blocks[1].dc_gain() * _scalar(m.nonlinearities[1].derivative(gr * u_ff))
            g3 = m.blocks[2].dc_gain() * _scalar(m.nonlinearities[2].derivative(gh * u_ff))
            kcoup = ctx.baseline.vo2_max * (g2 * gr + g3 * gh)
            coupled = (max(0.0, kcoup), _COUPLING_TAU_S)
        tun = er_path_tuning(
            ctx.model,
            ctx.baseline,
            u_ff,
            ts=ctx.ts,
            lam_s=self.lam_s,
            min_gain=self._min_gain,
            coupled=coupled,
        )
        dy = 0.0 if self._y_prev is None else y - self._y_prev
        v = self._v - tun.kc * dy + tun.kc * ctx.ts / tun.ti_s * (target - y)
        u = clamp_to_band(u_ff + v, ctx.band, self._u_prev, ctx.max_step_hz)
        self._v = u - u_ff
        self._y_prev = y
        self._u_prev = u
        self.u_ff = u_ff
        self.tuning = tun
        return u

    def snapshot_integrator(self) -> float:
        """The integrator's value ``v`` (Hz), for logs."""
        return self._v
