"""VO2 control on the live estimate: the thesis's self-biofeedback rule and a model-based
controller.

Two controllers answer ``update(vo2_est, er_est, t, *, inputs=None) -> ER_T`` after
``reset(ctx)`` (:class:`Vo2ControlContext`), with ER_T always inside ``ctx.band``:

- :class:`SbfController`, the thesis's self-biofeedback rule (speed up below 0.95 target,
  slow down above 1.05, maintain between), expressed as a cadence target so that the word
  rides through the same HAS cue and safety supervisor as every other controller;
- :class:`Vo2ModelController`, a model-based controller: static-map inversion of the
  Hammerstein model for the ER input (feedforward) plus a PI correction with gains from
  the linearised ER path (lambda tuning), anti-windup and the rate limit.

The estimate they act on comes from :mod:`cardiopace.science.vo2`.

References
----------
Thesis, chapter "Estimation and Control of Oxygen Consumption During Cycling and Rowing
Exercises": section "Real-time Implementation of Estimation based Self Biofeedback Control
of VO2" and Table "Steady state error and transient time" (``table11a``).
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
from numpy.typing import NDArray
from scipy.optimize import brentq

from cardiopace.science._checks import check_band, check_positive, check_range
from cardiopace.science.controllers import clamp_to_band, hold_on_missing
from cardiopace.science.cues import HAS_DEAD_BAND, Cue, sbf_cue
from cardiopace.science.errors import DesignError, InvalidInputError
from cardiopace.science.hammerstein import HammersteinModel, LinearBlock
from cardiopace.science.presets import TS
from cardiopace.science.vo2 import Vo2Baseline, _block_step, _scalar, _steady_z

__all__ = [
    "SBF_ER_FACTOR",
    "THESIS_VO2_PROFILE",
    "ErPathTuning",
    "SbfController",
    "Vo2ControlContext",
    "Vo2ModelController",
    "Vo2Phase",
    "Vo2Profile",
    "er_path_tuning",
    "invert_er",
]

_COUPLING_TAU_S = 60.0
_COUPLING_MEMORY_S = 600.0

SBF_ER_FACTOR = 2.0 * HAS_DEAD_BAND
"""Relative offset of the SBF cadence target from ER_est (twice the HAS dead band)."""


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
    er_start : float or None, Hz
        The cue in force when the controller takes charge, inside the band (a resumed or
        taken-over session's last ER_T): the model-based controller is rate limited from
        it at once, and the SBF rule holds it while the cadence is unknown. None: the
        exercise starts from rest.
    """

    band: tuple[float, float]
    baseline: Vo2Baseline
    model: HammersteinModel
    target: Callable[[float], float]
    ts: float = TS
    max_step_hz: float | None = None
    er_start: float | None = None

    def __post_init__(self) -> None:
        check_band(self.band, "band")
        check_positive(self.ts, "ts", unit="s")
        if self.max_step_hz is not None:
            check_positive(self.max_step_hz, "max_step_hz", unit="Hz")
        if self.model.nu != 3:
            raise InvalidInputError(f"model must have 3 inputs, got {self.model.nu}")
        if self.er_start is not None and _in_band(self.er_start, self.band) is None:
            lo, hi = self.band
            raise InvalidInputError(
                f"er_start must be a cadence inside the band [{lo:g}, {hi:g}] Hz, "
                f"got {self.er_start!r}"
            )

    def vo2_target(self, t: float) -> float:
        """The target at ``t``, checked to be a finite positive number."""
        return check_positive(self.target(t), "target(t)", unit="ml/min/kg")


def _finite(x: object) -> float | None:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _in_band(x: object, band: tuple[float, float]) -> float | None:
    """``x`` as a cadence inside ``band`` (Hz), else None (a string is not a cadence)."""
    if isinstance(x, (str, bytes, bool)):
        return None
    v = _finite(x)
    return v if v is not None and band[0] <= v <= band[1] else None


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
    <= 0) the last ER_T cued is held (``ctx.er_start``, or the band's middle, at the
    first tick).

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
        """Start a new exercise phase (from ``ctx.er_start`` when it is set)."""
        self._ctx = ctx
        self._u_prev = ctx.er_start
        self.cue = Cue.MAINTAIN

    def applied(self, er_target: float) -> None:
        """The ER_T actually cued after the last update (the safety rules may change it):
        a hold while the cadence is unknown holds it. Not a cadence in the band: ignored."""
        if self._ctx is not None and (u := _in_band(er_target, self._ctx.band)) is not None:
            self._u_prev = u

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
       tracking), so it never winds up at a band edge. When the safety rules cue
       something else (a hold, the HR ceiling), :meth:`applied` makes the rate limit and
       the integrator go on from the cue given instead.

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
        self._u_prev = ctx.er_start
        self._v = 0.0
        self._y_prev = None
        self._d_resp = 0.0
        self._d_hr = 0.0
        self.u_ff = math.nan
        self.reached = True
        self.tuning = None
        self._er_lp = 0.0
        self._ls = [0.0, 0.0, 0.0]

    def applied(self, er_target: float) -> None:
        """The ER_T actually cued after the last update (the safety rules may change it:
        a hold, the HR ceiling, their rate limit). The rate limit goes on from it and the
        integrator tracks it (``v = ER_T - u_ff``), so a cue held below what was asked
        does not wind the integrator up. Not a cadence in the band: ignored."""
        if self._ctx is None or (u := _in_band(er_target, self._ctx.band)) is None:
            return
        self._u_prev = u
        if math.isfinite(self.u_ff):
            self._v = u - self.u_ff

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
