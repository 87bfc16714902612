"""HR controllers behind one interface: PI, and the plumbing every linear law shares.

The H∞ controllers (fixed and adaptive) are in :mod:`cardiopace.science.hinf_control`, the
MPC in :mod:`cardiopace.science.mpc`.

Every controller answers ``update(hr_meas, er_est, t) -> er_target`` once per control
tick (Ts = 10 s) after ``reset(context)``. ``hr_meas`` is the measured HR (bpm; NaN when
missing), ``er_est`` the estimated cadence actually performed (Hz), ``t`` the time from
the start of the profile (s). The output ER_T (Hz) is always inside the exercise's band.

Linear controllers run in **polynomial form with saturated past outputs**::

    den[0] u[k] = sum_i num[i] e[k-i] - sum_{i>=1} den[i] u_sat[k-i]

where ``u_sat`` is what was actually cued (after the band and the rate limit). When the
output saturates, the controller's memory is the saturated output, so its integrator does
not wind up (Åström and Wittenmark, *Computer-Controlled Systems*, 3rd ed., 1997,
section 9.4: the observer polynomial chosen as z^n). Missing HR (NaN) holds the last
output and freezes the memory.

**Bumpless transfer** when a new design takes over: the new law starts from the old law's
histories, and for a while the cue is a blend of both laws' outputs, the old law's weight
1 at the switch tick and halved at every tick after (below 1e-3, after 10 ticks, the old
law is dropped). Every law in the blend remembers the output actually cued, so each
stays consistent with what the plant received. The cue never jumps because the
controller changed, and it does not swing either: the new law's own transient from a
history it did not make is faded in rather than cued at once. (An earlier form carried
only the switch tick's difference as a fading offset; the new law, seeded with the old
law's error history, then swung the cue by about 0.5 Hz in the two ticks after.)

References
----------
Thesis, section "Indirect Adaptive H∞ Controller" and section "Adaptive H∞ Control Design
for Unknown Type of Exercise" (the schedule: first design at N = 3, then every 12
samples; RLS on ER_est and HR_meas every sample). S. Skogestad, "Simple analytic rules for
model reduction and PID controller tuning", J. Process Control 13 (2003) 291-309 (the
SIMC rule of the PI baseline).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_band, check_positive
from cardiopace.science.arx import ArxModel
from cardiopace.science.errors import DesignError, InvalidInputError
from cardiopace.science.presets import MEAN_MODEL, TS

__all__ = [
    "REFERENCE_TAU_S",
    "ControlContext",
    "Controller",
    "LinearController",
    "PiController",
    "PolyLaw",
    "ReferenceFilter",
    "clamp_to_band",
    "hold_on_missing",
    "simc_pi_gains",
]


@dataclass(frozen=True, slots=True)
class ControlContext:
    """What a controller is told at the start of a profile.

    Attributes
    ----------
    band : tuple of float, Hz
        ER band; ER_T never leaves it.
    hr_rest : float, bpm
        Resting HR measured in the rest phase.
    ts : float, s
        Control period.
    target : callable or None
        ``target(t) -> HR_T`` (bpm) for any ``t`` (s from the profile start). Controllers
        that use preview call it for future times; causal ones only for ``t`` now.
    max_step_hz : float or None, Hz
        Largest change of ER_T per tick (None: no limit).
    max_fall_hz : float or None, Hz
        Largest fall of ER_T per tick, where it differs from ``max_step_hz`` (None: the
        limit is ``max_step_hz`` both ways). The service's HR protocols set it to 0.5 Hz: a
        slower cadence is the safe direction, and a fall limited like a rise holds the
        cadence up while HR overshoots (docs/measured.md, "The service's rate limit, made
        one-sided").
    theta0 : tuple of 4 float
        Model to start from (the thesis mean model by default).
    er_start : float or None, Hz
        The cue in force when the controller takes charge, inside the band: a resumed
        or taken-over session's last ER_T. The first output is then rate limited against
        it, the laws start as if they had been giving it (bumpless in steady state; see
        ``continue_from``), and the model is not updated until two ticks of the new run
        have filled its regressor (the samples before are not known to the controller).
        None (the default): the profile starts from rest, at ER = 0 and HR = HR_rest,
        and the first cue is free.
    """

    band: tuple[float, float]
    hr_rest: float
    ts: float = TS
    target: Callable[[float], float] | None = None
    max_step_hz: float | None = None
    theta0: tuple[float, float, float, float] = MEAN_MODEL
    max_fall_hz: float | None = None
    er_start: float | None = None

    def __post_init__(self) -> None:
        check_band(self.band, "band")
        check_positive(self.hr_rest, "hr_rest", unit="bpm")
        check_positive(self.ts, "ts", unit="s")
        if self.max_step_hz is not None:
            check_positive(self.max_step_hz, "max_step_hz", unit="Hz")
        if self.max_fall_hz is not None:
            check_positive(self.max_fall_hz, "max_fall_hz", unit="Hz")
            if self.max_step_hz is None:
                raise InvalidInputError("max_fall_hz needs max_step_hz (the limit on a rise)")
        if self.er_start is not None:
            self.check_cue(self.er_start)

    def check_cue(self, er: object, name: str = "er_start") -> float:
        """``er`` as a cadence inside the band, Hz (else InvalidInputError)."""
        lo, hi = self.band
        ok = isinstance(er, (int, float)) and not isinstance(er, bool)
        if not ok or not math.isfinite(er) or not lo <= er <= hi:  # type: ignore[operator,arg-type]
            raise InvalidInputError(
                f"{name} must be a cadence inside the band [{lo:g}, {hi:g}] Hz, got {er!r}"
            )
        return float(er)  # type: ignore[arg-type]

    def hr_target(self, t: float) -> float:
        """HR_T at ``t`` (bpm)."""
        if self.target is None:
            raise InvalidInputError("this controller needs context.target (the HR profile)")
        return float(self.target(t))


@runtime_checkable
class Controller(Protocol):
    """The controller interface of the closed loop and of the session runtime.

    A controller may also have ``continue_from(er_target)``: the runtime calls it, before
    the first update, when the cue in force as the controller takes charge is not
    ``context.er_start`` (a first design that came late, while the supervisor held a
    cue).

    A controller may also have ``applied(er_target)``: the runtime calls it after an
    update whose ER_T the safety rules changed (a hold, the HR ceiling, the rate limit),
    so that the controller's memory is the cue actually given and its integrator does not
    wind up while the rules override it.
    """

    name: str

    def reset(self, context: ControlContext) -> None: ...

    def update(self, hr_meas: float, er_est: float, t: float) -> float: ...


def hold_on_missing(previous: float | None, band: tuple[float, float]) -> float:
    """The cue when HR is missing: never faster than before, at most the band's middle.

    No speed-up is ever cued on missing data; the safety supervisor of the service adds
    its own fallback and alarm on top.
    """
    mid = 0.5 * (band[0] + band[1])
    return min(previous, mid) if previous is not None else band[0]


def clamp_to_band(
    u: float,
    band: tuple[float, float],
    previous: float | None,
    max_step: float | None,
    max_fall: float | None = None,
) -> float:
    """Saturate ``u`` to the band, then limit its change from ``previous``.

    A rise is limited to ``max_step``, a fall to ``max_fall`` (None: ``max_step`` too).
    The result is always inside the band (the rate limit never pushes it out: the band
    is applied last). A non-finite ``u`` (a numerical failure upstream) holds
    ``previous``, or gives the band's lower edge when there is none.
    """
    lo, hi = band
    if not math.isfinite(u):
        u = previous if previous is not None and math.isfinite(previous) else lo
    v = min(max(u, lo), hi)
    if max_step is not None and previous is not None and math.isfinite(previous):
        fall = max_step if max_fall is None else max_fall
        v = min(max(v, previous - fall), previous + max_step)
        v = min(max(v, lo), hi)
    return v


_HANUS_MAX_ZERO = 0.95
_FADE_DROP = 1e-3  # a fading law with less weight than this is dropped (10 ticks)


class ReferenceFilter:
    """The two-degree-of-freedom form's reference prefilter: HR_T's changes through a
    first-order lag of time constant ``tau_s``, optionally fed ``lead_ticks`` ahead.

    The feedback law then sees ``e = r_f(t) - HR_meas`` instead of ``HR_T(t) - HR_meas``.
    The filter starts at the first target it is given (the climb from rest is not slowed:
    most of the floor is that climb, at the band's top). A later step of HR_T reaches the
    loop as a lag, so that the feedback law does not answer a 15-bpm step at once with
    the band's edge. That answer is where the thesis form's overshoot and undershoot at
    the 100 -> 115 -> 100 bpm steps come from.

    Each call advances the filter by the time since the last call, holding the target
    over the interval (the exact discretisation of the lag for a piecewise-constant
    input), so a skipped tick does not stall it. With ``lead_ticks = 0`` it uses only
    HR_T up to now (causal). With ``lead_ticks > 0`` it reads the protocol ahead
    (preview). Written by hand: one pole, advanced a step at a time, which
    ``scipy.signal.lfilter`` has no use for.

    Parameters
    ----------
    tau_s : float, s
        Time constant.
    lead_ticks : int
        Ticks of preview, ``>= 0``.
    """

    def __init__(self, tau_s: float, lead_ticks: int = 0) -> None:
        check_positive(tau_s, "tau_s", unit="s")
        if isinstance(lead_ticks, bool) or not isinstance(lead_ticks, int) or lead_ticks < 0:
            raise InvalidInputError(f"lead_ticks must be an integer >= 0, got {lead_ticks!r}")
        self.tau_s = float(tau_s)
        self.lead_ticks = lead_ticks
        self._value: float | None = None
        self._t: float | None = None

    def reset(self) -> None:
        self._value = None
        self._t = None

    def __call__(self, ctx: ControlContext, t: float) -> float:
        """``r_f(t)``, bpm, for calls at non-decreasing ``t``.

        The filter starts at the profile's start (``t = 0``). Called first at a later
        ``t`` (a controller that takes charge in a resumed session), it is replayed to
        ``t`` tick by tick from the profile, as an uninterrupted run would have advanced
        it.
        """
        lead = self.lead_ticks * ctx.ts
        if self._value is None or self._t is None:
            t0 = min(t, 0.0)
            self._value = ctx.hr_target(t0 + lead)
            self._t = t0
            tj = t0 + ctx.ts
            while tj < t - 1e-9:
                self._advance(ctx.hr_target(tj + lead), tj)
                tj += ctx.ts
        self._advance(ctx.hr_target(t + lead), t)
        return self._value

    def _advance(self, target: float, t: float) -> None:
        assert self._value is not None and self._t is not None
        if t > self._t:
            alpha = 1.0 - math.exp(-(t - self._t) / self.tau_s)
            self._value += alpha * (target - self._value)
            self._t = t


#: The prefilter's time constant, s: with it, HR_T's step reaches the loop 98 % within
#: 4 tau = 160 s, inside the thesis's settling specification (<= 200 s, section
#: "Adaptive H∞ Control Design"), leaving 40 s for the loop's own lag.
REFERENCE_TAU_S = 40.0


@dataclass(slots=True)
class PolyLaw:
    """A discrete linear control law ``den(z) u = num(z) e`` with saturated-output memory.

    Parameters
    ----------
    num, den : array_like
        Coefficients in powers of ``z`` (highest first), ``len(num) <= len(den)``,
        ``den[0] != 0``.
    """

    num: NDArray[np.float64]
    den: NDArray[np.float64]
    _e: list[float] = field(default_factory=list)  # e[k-1], e[k-2], ... (most recent first)
    _u: list[float] = field(default_factory=list)  # u_sat[k-1], u_sat[k-2], ...
    _hanus: bool = False
    # the error and the memories before the last commit (for recommit)
    _before: tuple[float, list[float], list[float]] | None = None

    def __post_init__(self) -> None:
        num = as_1d_finite(self.num, "num", min_len=1)
        den = as_1d_finite(self.den, "den", min_len=1)
        if num.size > den.size:
            raise InvalidInputError(f"the law must be proper: len(num)={num.size} > {den.size}")
        if den[0] == 0:
            raise InvalidInputError("den[0] must not be 0")
        # pad num so that both describe the same powers of z, and make den monic
        self.num = np.concatenate([np.zeros(den.size - num.size), num]) / den[0]
        self.den = den / den[0]
        zeros = np.roots(self.num) if self.num[0] != 0 and self.num.size > 1 else np.array([])
        self._hanus = bool(self.num[0] != 0 and np.all(np.abs(zeros) < _HANUS_MAX_ZERO))
        self.seed([], [])

    @property
    def order(self) -> int:
        """Number of past samples the law remembers."""
        return int(self.den.size - 1)

    def seed(self, e_hist: ArrayLike, u_hist: ArrayLike) -> None:
        """Set the past errors and applied outputs (most recent first); missing ones are 0."""
        n = self.order
        e = [float(x) for x in np.asarray(e_hist, dtype=np.float64).ravel()][:n]
        u = [float(x) for x in np.asarray(u_hist, dtype=np.float64).ravel()][:n]
        self._e = e + [0.0] * (n - len(e))
        self._u = u + [0.0] * (n - len(u))
        self._before = None

    def propose(self, e: float) -> float:
        """Output for error ``e`` now, without committing it."""
        acc = float(self.num[0]) * e
        for i in range(self.order):
            acc += float(self.num[i + 1]) * self._e[i] - float(self.den[i + 1]) * self._u[i]
        return acc

    @property
    def conditioned(self) -> bool:
        """True when saturation is handled by Hanus conditioning (see :meth:`commit`)."""
        return self._hanus

    def commit(self, e: float, u_applied: float) -> None:
        """Record the error and the output actually applied (saturated).

        When the law's zeros lie well inside the unit circle (radius < 0.95, as for a PI),
        the stored error is the *realisable* one, the error that would have produced the
        applied output (Hanus, Kinnaert and Henrotte, Automatica 23 (1987) 729-739): the
        memory then stays consistent with what the plant received, and a large error
        during saturation does not kick the output when the target returns. Otherwise
        (the H∞ laws have a Tustin zero at z = -1, which would make the conditioned
        memory oscillate) only the saturated output is remembered.
        """
        if not self.order:
            return
        self._before = (e, list(self._e), list(self._u))
        if self._hanus:
            e = e + (u_applied - self.propose(e)) / float(self.num[0])
        self._e = [e, *self._e[:-1]]
        self._u = [u_applied, *self._u[:-1]]

    def recommit(self, u_applied: float) -> None:
        """Replace the output of the last :meth:`commit` by ``u_applied`` (what was cued
        after all: the safety rules changed it), as if it had been committed so."""
        if not self.order or self._before is None:
            return
        e, self._e, self._u = self._before[0], list(self._before[1]), list(self._before[2])
        self.commit(e, u_applied)

    def history(self) -> tuple[list[float], list[float]]:
        """Past errors and applied outputs, most recent first."""
        return list(self._e), list(self._u)


def simc_pi_gains(
    theta: tuple[float, float, float, float] = MEAN_MODEL, ts: float = TS, tau_c: float = 40.0
) -> tuple[float, float]:
    """PI gains ``(kp, ki per tick)`` by the SIMC rule on a first-order-plus-delay fit.

    The ARX(2,2) model is reduced by Skogestad's half rule: the dominant pole gives the
    time constant ``tau = -ts / ln(p1)``, the faster pole's time constant is added to the
    effective delay, with the half sample of the zero-order hold. Then
    ``Kc = tau / (K (tau_c + theta))`` and ``tau_I = min(tau, 4 (tau_c + theta))``.

    ``tau_c`` = 40 s aims at a closed-loop time constant that settles (4 tau_c) well within
    the thesis's 200 s.
    """
    a1, a2 = theta[0], theta[1]
    poles = np.sort(np.abs(np.roots([1.0, a1, a2])))[::-1]
    if not (0 < poles[0] < 1) or (poles.size > 1 and not (0 <= poles[1] < 1)):
        raise DesignError(f"SIMC needs a stable model with positive real poles, got {poles}")
    gain = ArxModel(theta[:2], theta[2:]).static_gain()
    if gain <= 0:
        raise DesignError(f"SIMC needs a positive static gain, got {gain:.3g} bpm/Hz")
    tau = -ts / math.log(poles[0])
    tau2 = -ts / math.log(poles[1]) if poles[1] > 0 else 0.0
    delay = 0.5 * ts + tau2
    kc = tau / (gain * (tau_c + delay))
    tau_i = min(tau, 4.0 * (tau_c + delay))
    return kc, kc * ts / tau_i


class LinearController:
    """Shared plumbing: error from HR_T, saturation, rate limit, missing data, transfer."""

    name = "linear"

    def __init__(self) -> None:
        self._ctx: ControlContext | None = None
        self._law: PolyLaw | None = None
        self._u_prev: float | None = None
        self._fading: list[tuple[PolyLaw, float]] = []  # older laws and their weights
        self._committed = False  # whether the last update committed an output
        self.reference: ReferenceFilter | None = None  # the 2-DOF prefilter, if any

    @property
    def law(self) -> PolyLaw | None:
        """The control law in charge (None before ``reset``)."""
        return self._law

    @property
    def context(self) -> ControlContext:
        if self._ctx is None:
            raise InvalidInputError(f"{self.name}: call reset(context) before update()")
        return self._ctx

    def _error(self, hr_meas: float, t: float) -> float:
        if self.reference is not None:
            return self.reference(self.context, t) - hr_meas
        return self.context.hr_target(t) - hr_meas

    def _apply(self, hr_meas: float, t: float) -> float:
        ctx = self.context
        law = self._law
        assert law is not None
        if not math.isfinite(hr_meas):
            # missing data: freeze the memory and hold safely
            self._committed = False
            self._u_prev = hold_on_missing(self._u_prev, ctx.band)
            return self._u_prev
        self._committed = True
        e = self._error(hr_meas, t)
        w_old = sum(w for _, w in self._fading)
        raw = (1.0 - w_old) * law.propose(e) + sum(w * f.propose(e) for f, w in self._fading)
        u = clamp_to_band(raw, ctx.band, self._u_prev, ctx.max_step_hz, ctx.max_fall_hz)
        law.commit(e, u)
        for f, _ in self._fading:
            f.commit(e, u)
        self._fading = [(f, 0.5 * w) for f, w in self._fading if 0.5 * w >= _FADE_DROP]
        self._u_prev = u
        return u

    def applied(self, er_target: float) -> None:
        """The ER_T actually cued after the last update (the safety rules may change it):
        every law in charge remembers it instead of its own output."""
        if self._law is None or self._u_prev is None or not math.isfinite(er_target):
            return
        if er_target == self._u_prev:
            return
        if self._committed:  # (a hold on missing HR froze the memory: nothing to change)
            for law in (self._law, *(f for f, _ in self._fading)):
                law.recommit(er_target)
        self._u_prev = er_target

    def _start(self, law: PolyLaw) -> None:
        """Put ``law`` in charge at the profile's start (``reset``): from rest, or from
        ``context.er_start`` (:meth:`continue_from`)."""
        self._law = law
        self._u_prev = None
        self._fading = []
        self._committed = False
        if self.context.er_start is not None:
            self.continue_from(self.context.er_start)

    def continue_from(self, er_target: float) -> None:
        """Go on from the cue ``er_target`` (Hz, inside the band), in force when this
        controller takes charge: a resumed session's last cue, or the hold of a first
        design that came late. Before its first update only.

        The law's past outputs become ``er_target`` and its past errors 0, so that with
        HR on its target a law with integral action goes on giving that cue (bumpless in
        steady state; the errors before are not known to it). The next output is rate
        limited from it.
        """
        er = self.context.check_cue(er_target, "er_target")
        law = self._law
        if law is None:
            raise InvalidInputError(f"{self.name}: call reset(context) before continue_from()")
        law.seed([], [er] * law.order)
        self._u_prev = er
        self._fading = []
        self._committed = False

    def _switch_law(self, law: PolyLaw, hr_meas: float, t: float) -> None:
        """Install ``law`` with bumpless transfer (see the module docstring).

        Hand-written: python-control has no bumpless transfer between discrete laws.
        """
        old = self._law
        if old is not None:
            e_hist, u_hist = old.history()
            law.seed(e_hist, u_hist)
            # the old blend, as it stood, takes weight 1: the cue at the switch tick is
            # exactly what it would have been without the switch
            self._fading.append((old, 1.0 - sum(w for _, w in self._fading)))
        self._law = law


class PiController(LinearController):
    """PI with anti-windup, tuned on the mean model by SIMC (the literature's baseline)."""

    name = "pi"

    def __init__(self, kp: float | None = None, ki: float | None = None) -> None:
        super().__init__()
        gains = simc_pi_gains() if kp is None or ki is None else (kp, ki)
        self.kp, self.ki = gains

    def reset(self, context: ControlContext) -> None:
        self._ctx = context
        # u[k] = u[k-1] + (kp + ki) e[k] - kp e[k-1]: PI in velocity (polynomial) form
        self._start(PolyLaw(np.array([self.kp + self.ki, -self.kp]), np.array([1.0, -1.0])))

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        return self._apply(hr_meas, t)
