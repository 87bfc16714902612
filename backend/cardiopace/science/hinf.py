"""Mixed-sensitivity H∞ controller design for the discrete ARX heart-rate model.

The plant is the thesis's 2nd-order ARX model, ``A(q) y = B(q) u`` with y = ΔHR (bpm)
and u = ER (Hz), sampled at ``ts`` (10 s)::

    y[t] = -a1 y[t-1] - a2 y[t-2] + b1 u[t-1] + b2 u[t-2]
    G(z) = (b1 z + b2) / (z^2 + a1 z + a2)

The controller acts on the error ``e = r - y`` (ΔHR_T - ΔHR) and gives ``u = K e``
(ER_T); the loop is ``L = G K`` with negative feedback. It minimises the H∞ norm of the
weighted closed loop ``[W1 S; W2 K S; W3 T]`` (``S = 1/(1 + L)``, ``T = L/(1 + L)``).

Design pipeline (:func:`design_hinf`)
-------------------------------------
1. Model checks: finite, stable (poles strictly inside the unit circle; a heart-rate
   response to exercise is stable, and an unstable estimate is an identification
   transient, not a plant to design for), positive finite static gain.
2. Discrete plant to continuous time by the inverse bilinear (Tustin) map
   ``z = (1 + s ts/2)/(1 - s ts/2)``. The map is exact and preserves the H∞ norm, so a
   continuous design on the mapped plant, mapped back by Tustin, is the discrete
   design. python-control 0.10.2's ``mixsyn``/``hinfsyn`` are continuous-time only.
3. Augmented plant with ``control.augw`` (what ``control.mixsyn`` does), the weights
   built as systems (plain floats raise ``TypeError`` in 0.10.2). The weights are
   continuous-time in rad/s and are applied in the Tustin domain, i.e. equivalently
   discretised by Tustin.
4. Optimal γ by SLICOT ``SB10AD`` bisection (``job=1``, the routine behind
   ``control.hinfsyn``), started from γ = 1e6 rather than hinfsyn's 1e100: admissibility
   is monotone in γ, so the optimum is the same (checked by a test against
   ``control.mixsyn``) and the bisection is ten times shorter (~3 ms instead of ~30 ms).
   If γ = 1e6 is not admissible, the bisection is rerun from 1e100.
5. The returned controller is the *central suboptimal* controller at
   ``γ = (1 + gamma_backoff) γ_opt`` (``SB10AD`` ``job=4``), default backoff 1 %.
   The γ-optimal central controller is degenerate: ``I - XY/γ²`` is near singular, one
   controller pole runs off to about -1e6 rad/s (next to z = -1 after sampling), and the
   closed loop is near dead-beat and erratic in γ (measured on the mean model: overshoot
   1.47 % at the optimum, 12.6 % at +0.1 %, 3.9 % at +0.3 %, 0.005 % at +0.5 %, none at
   +1 % to +3 %, where the 2 % settling grows from 50 s to 100 s). Backing off from the
   optimum is standard practice (the γ-iteration of the thesis's MATLAB tool also stops
   at a relative tolerance above the optimum rather than at it); 1 % is the smallest
   backoff that gave a well-behaved loop on the mean model above. ``gamma_backoff=0``
   gives the γ-optimal design.
6. Fast-mode removal: controller modes faster than ``FAST_MODE_FACTOR / ts`` rad/s
   (100/ts: the top 1.3 % of the discrete band below Nyquist after Tustin warping) are
   residualised (singular perturbation in an ordered real Schur basis: ``dx_fast/dt = 0``),
   which keeps the controller's DC gain exactly and changes it only next to Nyquist. With
   the default backoff there is normally nothing to remove; at ``gamma_backoff=0`` this
   removes the -1e6 rad/s pole.
7. Controller back to discrete time by Tustin (``control.sample_system(K, ts,
   'tustin')``), as state space ``(A, B, C, D)`` and as ``num/den`` in z.
8. Loop checks on the design model (:func:`loop_checks`); a loop that is not stable with
   margin (:data:`POLE_RADIUS_LIMIT`) or has non-finite numbers raises
   :class:`~cardiopace.science.errors.DesignError`.

Deadline
--------
SLICOT cannot be interrupted inside a thread, so by default the synthesis runs in a warm
worker process that can be killed (:mod:`cardiopace.science._hinf_worker`, the core's one
piece of process management; :func:`start_worker` and :func:`shutdown_worker` are
re-exported here). ``deadline_s`` bounds the whole call, the worker's start-up included:
call :func:`start_worker` first (e.g. at a session start) when the first design must
succeed. ``in_process=True`` runs the synthesis in this process without a deadline.

python-control is imported by the functions that use it, not with this module: it pulls in
matplotlib (about half a second), which every server start would otherwise pay, while the
service's designs run in the worker process.

References
----------
Thesis, section "Indirect Adaptive H∞ Controller" (Eq. "Eq16", the augmented plant) and
section "Adaptive H∞ Control Design for Unknown Type of Exercise" (the weights, the mean
model Eq. "Eq17" and the printed controller Eq. "Eq18"); ``docs/thesis.md``, section
"Indirect adaptive mixed-sensitivity H∞ controller". K. Glover and J. C. Doyle, "State-space
formulae for all stabilizing controllers that satisfy an H∞-norm bound", Systems & Control
Letters 11 (1988) 167-172 (SLICOT SB10AD). S. Skogestad and I. Postlethwaite,
*Multivariable Feedback Control*, 2nd ed., Wiley 2005: section 3.8 (mixed sensitivity),
section 11.3 (truncation and residualisation).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import check_positive, check_range
from cardiopace.science._hinf_worker import design_via_worker, shutdown_worker, start_worker
from cardiopace.science.arx import ArxModel
from cardiopace.science.errors import DesignError, InvalidInputError
from cardiopace.science.metrics import overshoot_pct, settling_time
from cardiopace.science.presets import MEAN_MODEL, TS

__all__ = [
    "DEFAULT_GAMMA_BACKOFF",
    "FAST_MODE_FACTOR",
    "POLE_RADIUS_LIMIT",
    "THESIS_EQ18",
    "HinfDesign",
    "HinfWeights",
    "LoopChecks",
    "benchmark_design",
    "closed_loop_poles",
    "design_hinf",
    "design_model_problem",
    "is_stable_on",
    "loop_checks",
    "shutdown_worker",
    "start_worker",
]

POLE_RADIUS_LIMIT: float = 0.999
"""Largest closed-loop pole radius counted as stable.

A mode of radius 0.999 at ts = 10 s has a time constant of 1e4 s (2.8 h), longer than any
exercise session: slower than that is not stable for any practical purpose.
"""

FAST_MODE_FACTOR: float = 100.0
"""Controller modes faster than ``FAST_MODE_FACTOR / ts`` rad/s are residualised."""

DEFAULT_GAMMA_BACKOFF: float = 0.01
"""Relative distance of the returned controller's γ above the optimal γ."""

THESIS_EQ18: tuple[tuple[float, ...], tuple[float, ...]] = (
    (0.003205, 0.0005673, -0.002706, -1.293e-5),
    (1.0, -2.091, 1.477, -0.3862),
)
"""The thesis's printed controller K(z) (Eq. "Eq18"), ``(num, den)`` in z, as printed.

The coefficients are rounded: the denominator at z = 1 is -0.0002, so as printed the
near-integrator pole sits at z = 1.00068, just outside the unit circle.
"""

_GAMMA_START: float = 1e6
_GAMMA_START_FALLBACK: float = 1e100  # control.hinfsyn's start
_MIN_STEPS: int = 360  # 1 h at 10 s: the shortest simulated step response
_MAX_STEPS: int = 50_000
_DECAY: float = 1e-9  # simulate until the slowest closed-loop mode has decayed to this


# --- Data -----------------------------------------------------------------------------


def _coeffs(value: Any, name: str) -> tuple[float, ...]:
    try:
        arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a sequence of numbers, got {value!r}") from exc
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be a non-empty 1-D finite sequence, got {value!r}")
    nz = np.flatnonzero(arr)
    if nz.size == 0:
        raise InvalidInputError(f"{name} must not be all zeros")
    return tuple(float(v) for v in arr[int(nz[0]) :])


@dataclass(frozen=True)
class HinfWeights:
    """Continuous-time weights of the mixed-sensitivity problem (s in rad/s).

    Each weight is ``num/den``, coefficients highest power of s first. The defaults are
    the thesis's weights::

        W1 = (1e-5 s + 0.004)/(s + 1.5e-6)      on S (tracking; near-integrator)
        W2 = (0.0003 s + 7.8e-5)/(s + 0.25)     on K S (control effort, Hz per bpm)
        W3 = (0.5 s + 0.262)/(s + 0.5)          on T (robustness)

    Every weight must be proper, stable (poles in the open left half plane) and not zero;
    a constant weight is given as ``num=(c,), den=(1.0,)`` and is built as a static system.

    References
    ----------
    Thesis, section "Adaptive H∞ Control Design for Unknown Type of Exercise".
    """

    w1_num: tuple[float, ...] = (1e-5, 0.004)
    w1_den: tuple[float, ...] = (1.0, 1.5e-6)
    w2_num: tuple[float, ...] = (0.0003, 7.8e-5)
    w2_den: tuple[float, ...] = (1.0, 0.25)
    w3_num: tuple[float, ...] = (0.5, 0.262)
    w3_den: tuple[float, ...] = (1.0, 0.5)

    def __post_init__(self) -> None:
        for k in ("1", "2", "3"):
            num = _coeffs(getattr(self, f"w{k}_num"), f"w{k}_num")
            den = _coeffs(getattr(self, f"w{k}_den"), f"w{k}_den")
            if len(num) > len(den):
                raise InvalidInputError(
                    f"W{k} must be proper: len(w{k}_num) <= len(w{k}_den), "
                    f"got {len(num)} > {len(den)}"
                )
            poles = np.roots(den)
            if poles.size and float(np.max(poles.real)) >= 0.0:
                raise InvalidInputError(
                    f"W{k} must be stable (poles with real part < 0), got poles {poles}"
                )
            object.__setattr__(self, f"w{k}_num", num)
            object.__setattr__(self, f"w{k}_den", den)

    def transfer_functions(self) -> tuple[Any, Any, Any]:
        """Return ``(W1, W2, W3)`` as continuous-time ``control.TransferFunction`` objects."""
        import control  # here, not at module import: see the module's note

        return (
            control.tf(list(self.w1_num), list(self.w1_den)),
            control.tf(list(self.w2_num), list(self.w2_den)),
            control.tf(list(self.w3_num), list(self.w3_den)),
        )


@dataclass(frozen=True)
class LoopChecks:
    """Closed-loop properties of a discrete controller on a discrete ARX model.

    Attributes
    ----------
    stable : bool
        Every closed-loop pole has radius < :data:`POLE_RADIUS_LIMIT` (and all are finite).
    max_pole_radius : float
        Largest closed-loop pole radius.
    overshoot_pct : float, %
        Overshoot of the unit reference step response above the reference, in percent of
        the step (0 if none); ``inf`` if not stable.
    settling_s : float, s
        2 % settling time of the unit reference step (band around the reference);
        ``inf`` if not stable or never settled.
    steady_state_error : float
        ``e_ss = S(1)`` for a unit reference step (final-value theorem; in units of the
        step); NaN if not stable.
    gain_margin_db : float, dB
        Gain margin of ``L = G K`` (``control.stability_margins``); ``inf`` if the phase
        never crosses -180°, NaN if it could not be computed.
    phase_margin_deg : float, degrees
        Phase margin of ``L``; ``inf`` if ``|L|`` never crosses 1.
    poles : tuple of complex
        Closed-loop poles (z), largest radius first.

    References
    ----------
    Thesis, section "Indirect Adaptive H∞ Controller" (stability criterion: the roots of
    ``1 + G(z) K(z)`` inside the unit circle) and the specification of section "Adaptive
    H∞ Control Design for Unknown Type of Exercise" (zero steady-state error, zero
    overshoot, settling <= 200 s).
    """

    stable: bool
    max_pole_radius: float
    overshoot_pct: float
    settling_s: float
    steady_state_error: float
    gain_margin_db: float
    phase_margin_deg: float
    poles: tuple[complex, ...]


@dataclass(frozen=True, eq=False)
class HinfDesign:
    """A discrete mixed-sensitivity H∞ controller ``u = K(z) e`` and its loop checks.

    Attributes
    ----------
    num, den : tuple of float
        ``K(z) = num(z)/den(z)``, highest power of z first, ``den`` monic and ``num`` of
        the same length (input e in bpm, output u in Hz).
    A, B, C, D : ndarray
        Discrete state-space form of the same controller, ``x[t+1] = A x[t] + B e[t]``,
        ``u[t] = C x[t] + D e[t]`` (read-only arrays).
    ts : float, s
        Sample time.
    gamma : float
        H∞ bound the controller was synthesised for: ``||[W1 S; W2 K S; W3 T]||∞ < gamma``
        (before fast-mode removal, which changes the loop only next to Nyquist).
    gamma_opt : float
        Optimal γ of the problem (SB10AD bisection).
    gamma_backoff : float
        ``gamma / gamma_opt - 1``.
    removed_poles : tuple of complex, rad/s
        Continuous-time (Tustin-domain) controller poles removed by residualisation.
    theta : tuple of float
        The design model ``(a1, a2, b1, b2)``.
    checks : LoopChecks
        Loop checks on the design model.
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]
    D: NDArray[np.float64]
    ts: float
    gamma: float
    gamma_opt: float
    gamma_backoff: float
    removed_poles: tuple[complex, ...]
    theta: tuple[float, float, float, float]
    checks: LoopChecks = field(repr=False)

    def __post_init__(self) -> None:
        for name in ("A", "B", "C", "D"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def order(self) -> int:
        """Number of controller states."""
        return int(self.A.shape[0])


@dataclass(frozen=True)
class _Request:
    """One validated design problem, as sent to the worker process."""

    theta: tuple[float, float, float, float]
    ts: float
    weights: HinfWeights
    gamma_backoff: float
    # TEST HOOK ONLY: the worker sleeps hang_s seconds before the synthesis, to simulate a
    # hung SLICOT call. design_hinf never sets it, and the in-process path ignores it.
    hang_s: float = 0.0


def _warmup_request() -> _Request:
    """The worker's warm-up problem: the thesis's mean model with the default weights.

    A fresh process's first synthesis pays a one-off lazy set-up in SLICOT and
    python-control (about 0.5 s, against about 15 ms for the ones after). The worker runs
    this problem once before it says it is ready, so that a ready worker's first real
    design is as fast as any other (:mod:`cardiopace.science._hinf_worker`).
    """
    return _Request(
        theta=_as_theta(MEAN_MODEL),
        ts=TS,
        weights=HinfWeights(),
        gamma_backoff=DEFAULT_GAMMA_BACKOFF,
    )


# --- Validation -----------------------------------------------------------------------


def _as_theta(theta: ArrayLike, name: str = "theta") -> tuple[float, float, float, float]:
    """Shape check only (InvalidInputError); finiteness is the caller's business."""
    try:
        arr = np.asarray(theta, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"{name} must be 4 numbers (a1, a2, b1, b2), got {theta!r}"
        ) from exc
    if arr.shape != (4,):
        raise InvalidInputError(
            f"{name} must have shape (4,) as (a1, a2, b1, b2), got shape {arr.shape}"
        )
    return (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))


def design_model_problem(theta: ArrayLike) -> str | None:
    """Why the mixed-sensitivity design cannot be made for ``theta``, or None if it can.

    The design needs a finite, stable model with a positive static gain (a heart that
    speeds up with exercise and settles): an RLS estimate from a few samples may not be
    one yet.

    Parameters
    ----------
    theta : array_like, shape (4,)
        ``(a1, a2, b1, b2)``.

    Returns
    -------
    str or None
        The reason, in words (the message :func:`design_hinf` would raise), or None.
    """
    try:
        _check_design_model(_as_theta(theta, "theta"))
    except (DesignError, InvalidInputError) as exc:
        return str(exc)
    return None


def _check_design_model(theta: tuple[float, float, float, float]) -> None:
    """Raise DesignError if the model cannot be designed for."""
    a1, a2 = theta[0], theta[1]
    if not all(math.isfinite(v) for v in theta):
        raise DesignError(f"model theta must be finite, got {theta}")
    radius = float(np.max(np.abs(np.roots([1.0, a1, a2]))))
    if radius >= 1.0:
        raise DesignError(
            f"model must be stable (pole radius < 1), got pole radius {radius:.4g} "
            f"for theta={theta}"
        )
    gain = ArxModel(theta[:2], theta[2:]).static_gain()
    if not (math.isfinite(gain) and gain > 0.0):
        raise DesignError(
            f"model static gain (b1 + b2)/(1 + a1 + a2) must be > 0 bpm/Hz, got {gain:.4g}"
        )


# --- Synthesis (runs in the worker, or in-process) ------------------------------------


def _f64(x: Any) -> NDArray[np.float64]:
    return np.atleast_2d(np.asarray(x, dtype=np.float64))


def _plant_ss(
    theta: tuple[float, float, float, float],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Discrete G(z) = (b1 z + b2)/(z^2 + a1 z + a2) in controllable canonical form."""
    a1, a2, b1, b2 = theta
    a = np.array([[-a1, -a2], [1.0, 0.0]])
    b = np.array([[1.0], [0.0]])
    c = np.array([[b1, b2]])
    d = np.zeros((1, 1))
    return a, b, c, d


def _inverse_tustin(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    c: NDArray[np.float64],
    d: NDArray[np.float64],
    ts: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Continuous system whose Tustin discretisation (scipy 'bilinear') is ``(a, b, c, d)``.

    Inverts ``Ad = M^-1 (I + Ac ts/2)``, ``Bd = M^-1 Bc ts``, ``Cd = Cc M^-1``,
    ``Dd = Dc + Cc Bd / 2`` with ``M = I - Ac ts/2``, i.e. ``M = 2 (Ad + I)^-1``.
    """
    eye = np.eye(a.shape[0])
    api = a + eye
    if np.linalg.cond(api) > 1e12:
        raise DesignError("plant has a pole at z = -1: the inverse Tustin map does not exist")
    m = 2.0 * np.linalg.inv(api)
    ac = (2.0 / ts) * (eye - m)
    bc = m @ b / ts
    cc = c @ m
    dc = d - 0.5 * (cc @ b)
    return ac, bc, cc, dc


def _sb10ad(p: Any, gamma: float, job: int) -> tuple[float, Any, Any, Any, Any]:
    from slycot import sb10ad

    n = int(p.nstates)
    m = int(p.ninputs)
    np_ = int(p.noutputs)
    out = sb10ad(n, m, np_, 1, 1, gamma, _f64(p.A), _f64(p.B), _f64(p.C), _f64(p.D), job=job)
    return float(out[0]), out[1], out[2], out[3], out[4]


def _residualise_fast(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    c: NDArray[np.float64],
    d: NDArray[np.float64],
    w_cut: float,
) -> tuple[
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    tuple[complex, ...],
]:
    """Residualise the modes with ``|λ| > w_cut`` (singular perturbation, DC gain kept).

    In an ordered real Schur basis ``A = [[T11, T12], [0, T22]]`` (slow modes first),
    setting ``dx2/dt = 0`` gives ``x2 = -T22^-1 B2 e`` and the reduced system
    ``(T11, B1 - T12 T22^-1 B2, C1, D - C2 T22^-1 B2)``.
    """
    eig = np.linalg.eigvals(a) if a.size else np.zeros(0, dtype=complex)
    fast = eig[np.abs(eig) > w_cut]
    if fast.size == 0:
        return a, b, c, d, ()
    if float(np.max(fast.real)) >= 0.0:
        raise DesignError(f"controller has an unstable mode faster than {w_cut:.3g} rad/s")
    tm, z, sdim = scipy.linalg.schur(
        a, output="real", sort=lambda re, im: bool(abs(complex(re, im)) <= w_cut)
    )
    k = int(sdim)
    bz = z.T @ b
    cz = c @ z
    t11, t12, t22 = tm[:k, :k], tm[:k, k:], tm[k:, k:]
    x = np.linalg.solve(t22, bz[k:])
    removed = tuple(complex(v) for v in sorted(fast, key=lambda v: -abs(v)))
    return t11, bz[:k] - t12 @ x, cz[:, :k], d - cz[:, k:] @ x, removed


def _design_core(req: _Request) -> HinfDesign:
    """The synthesis proper; raises DesignError. Arguments already validated."""
    import control  # here, not at module import: see the module's note

    theta, ts = req.theta, req.ts
    _check_design_model(theta)
    ac, bc, cc, dc = _inverse_tustin(*_plant_ss(theta), ts)
    with warnings.catch_warnings():
        # control.augw uses connect(), which 0.10.2 deprecates with a FutureWarning.
        warnings.simplefilter("ignore", FutureWarning)
        try:
            w1, w2, w3 = req.weights.transfer_functions()
            p = control.augw(control.ss(ac, bc, cc, dc), w1, w2, w3)
        except Exception as exc:  # python-control raises assorted types
            raise DesignError(f"could not build the augmented plant: {exc}") from exc
        try:
            try:
                g_opt, ak, bk, ck, dk = _sb10ad(p, _GAMMA_START, job=1)
            except Exception:
                # γ = 1e6 was not admissible (or failed): restart from hinfsyn's 1e100.
                g_opt, ak, bk, ck, dk = _sb10ad(p, _GAMMA_START_FALLBACK, job=1)
            gamma = g_opt
            if req.gamma_backoff > 0.0:
                gamma = g_opt * (1.0 + req.gamma_backoff)
                _, ak, bk, ck, dk = _sb10ad(p, gamma, job=4)
        except Exception as exc:  # slycot raises its own error classes and ValueError
            raise DesignError(f"H-infinity synthesis (SLICOT SB10AD) failed: {exc}") from exc
    if not (math.isfinite(g_opt) and g_opt > 0.0):
        raise DesignError(f"synthesis returned a non-finite or non-positive gamma: {g_opt}")
    ka, kb, kc, kd = _f64(ak), _f64(bk), _f64(ck), _f64(dk)
    if not all(np.all(np.isfinite(m)) for m in (ka, kb, kc, kd)):
        raise DesignError("synthesis returned a controller with non-finite matrices")
    ka, kb, kc, kd, removed = _residualise_fast(ka, kb, kc, kd, FAST_MODE_FACTOR / ts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        kz = control.sample_system(control.ss(ka, kb, kc, kd), ts, "tustin")
    az, bz, cz, dz = _f64(kz.A), _f64(kz.B), _f64(kz.C), _f64(kz.D)
    if az.size == 0:
        az, bz, cz = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0))
    num2d, den1d = scipy.signal.ss2tf(az, bz, cz, dz)
    num = np.asarray(num2d, dtype=np.float64).ravel()
    den = np.asarray(den1d, dtype=np.float64).ravel()
    if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
        raise DesignError("discrete controller has non-finite coefficients")
    num, den = num / den[0], den / den[0]
    checks = _loop_checks_arrays(theta, num, den, ts)
    if not checks.stable:
        raise DesignError(
            f"designed loop is not stable on the design model: max closed-loop pole radius "
            f"{checks.max_pole_radius:.6g} (limit {POLE_RADIUS_LIMIT})"
        )
    if not math.isfinite(checks.steady_state_error):
        raise DesignError("designed loop has a non-finite steady-state error")
    return HinfDesign(
        num=tuple(float(v) for v in num),
        den=tuple(float(v) for v in den),
        A=az,
        B=bz,
        C=cz,
        D=dz,
        ts=ts,
        gamma=gamma,
        gamma_opt=g_opt,
        gamma_backoff=req.gamma_backoff,
        removed_poles=removed,
        theta=theta,
        checks=checks,
    )


# --- Loop checks ----------------------------------------------------------------------


def _margins(
    l_num: NDArray[np.float64], l_den: NDArray[np.float64], ts: float
) -> tuple[float, float]:
    import control  # here, not at module import: see the module's note

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm, pm, *_ = control.stability_margins(control.tf(l_num, l_den, ts))
        gm_f, pm_f = float(gm), float(pm)
    except Exception:  # a degenerate loop: report "unknown" rather than fail the checks
        return math.nan, math.nan
    if gm_f > 0.0:
        gm_db = 20.0 * math.log10(gm_f) if math.isfinite(gm_f) else math.inf
    else:
        gm_db = math.nan
    return gm_db, pm_f


def _loop_polynomials(
    theta: tuple[float, float, float, float],
    k_num: NDArray[np.float64],
    k_den: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The loop ``L = G K`` as ``(l_num, l_den)`` of equal length, powers of z."""
    a1, a2, b1, b2 = theta
    g_num = np.array([0.0, b1, b2])
    g_den = np.array([1.0, a1, a2])
    l_num = np.polymul(g_num, k_num)
    l_den = np.polymul(g_den, k_den)
    n = max(l_num.size, l_den.size)
    l_num = np.concatenate([np.zeros(n - l_num.size), l_num])
    l_den = np.concatenate([np.zeros(n - l_den.size), l_den])
    return l_num, l_den


def closed_loop_poles(
    theta: ArrayLike, k_num: ArrayLike, k_den: ArrayLike
) -> NDArray[np.complex128]:
    """Poles of the unit negative-feedback loop of an ARX(2,2) model and a discrete law.

    ``G(z) = (b1 z + b2) / (z^2 + a1 z + a2)`` (the convention of ``docs/thesis.md``) and
    ``K(z) = k_num(z) / k_den(z)``: the roots of ``den_G den_K + num_G num_K``.

    Parameters
    ----------
    theta : array_like, shape (4,)
        ``(a1, a2, b1, b2)``.
    k_num, k_den : array_like
        The law's coefficients in powers of ``z``, highest first; ``k_den`` monic or not.

    Returns
    -------
    ndarray of complex
        Sorted by decreasing radius.
    """
    th = _as_theta(theta, "theta")
    l_num, l_den = _loop_polynomials(
        th, np.asarray(k_num, dtype=np.float64), np.asarray(k_den, dtype=np.float64)
    )
    char = np.trim_zeros(l_den + l_num, "f")
    poles = np.roots(char) if char.size > 1 else np.zeros(0, dtype=complex)
    return np.asarray(poles[np.argsort(-np.abs(poles))], dtype=np.complex128)


def _loop_checks_arrays(
    theta: tuple[float, float, float, float],
    k_num: NDArray[np.float64],
    k_den: NDArray[np.float64],
    ts: float,
) -> LoopChecks:
    l_num, l_den = _loop_polynomials(theta, k_num, k_den)
    # 1 + G K = 0  <=>  den_G den_K + num_G num_K = 0. den_G and den_K are monic and G is
    # strictly proper, so the leading coefficient is 1 and T = l_num / char.
    char = l_den + l_num
    poles = np.roots(char) if char.size > 1 else np.zeros(0, dtype=complex)
    radii = np.abs(poles)
    order = np.argsort(-radii)
    poles, radii = poles[order], radii[order]
    max_r = float(radii[0]) if radii.size else 0.0
    stable = bool(np.all(np.isfinite(poles)) and max_r < POLE_RADIUS_LIMIT)
    gm_db, pm_deg = _margins(l_num, l_den, ts)
    pole_t = tuple(complex(p) for p in poles)
    if not stable:
        return LoopChecks(False, max_r, math.inf, math.inf, math.nan, gm_db, pm_deg, pole_t)
    e_ss = float(np.polyval(l_den, 1.0) / np.polyval(char, 1.0))
    steps = _MIN_STEPS
    if max_r > 0.0:
        steps = max(steps, math.ceil(math.log(_DECAY) / math.log(max_r)) + 10)
    steps = min(steps, _MAX_STEPS)
    y = np.asarray(scipy.signal.lfilter(l_num, char, np.ones(steps)), dtype=np.float64)
    t = np.arange(steps, dtype=np.float64) * ts
    if not np.all(np.isfinite(y)):
        return LoopChecks(False, max_r, math.inf, math.inf, math.nan, gm_db, pm_deg, pole_t)
    return LoopChecks(
        stable=True,
        max_pole_radius=max_r,
        overshoot_pct=overshoot_pct(y, 1.0),
        settling_s=settling_time(t, y, 1.0, tol=0.02),
        steady_state_error=e_ss,
        gain_margin_db=gm_db,
        phase_margin_deg=pm_deg,
        poles=pole_t,
    )


def _controller_arrays(
    controller: HinfDesign | tuple[Sequence[float], Sequence[float]],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if isinstance(controller, HinfDesign):
        return np.array(controller.num), np.array(controller.den)
    try:
        num_in, den_in = controller
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"controller must be an HinfDesign or a pair (num, den), got {type(controller)}"
        ) from exc
    num = np.array(_coeffs(num_in, "controller num"))
    den = np.array(_coeffs(den_in, "controller den"))
    if num.size > den.size:
        raise InvalidInputError(
            f"controller must be proper: len(num) <= len(den), got {num.size} > {den.size}"
        )
    return num / den[0], den / den[0]


def loop_checks(
    plant_theta: ArrayLike,
    controller: HinfDesign | tuple[Sequence[float], Sequence[float]],
    ts: float = TS,
) -> LoopChecks:
    """Check a discrete controller ``u = K(z) e`` in the loop with an ARX model.

    Parameters
    ----------
    plant_theta : array_like, shape (4,)
        ``(a1, a2, b1, b2)`` of the plant ``G(z) = (b1 z + b2)/(z^2 + a1 z + a2)``
        (y in bpm, u in Hz); finite.
    controller : HinfDesign or (num, den)
        The controller, or its coefficients in z (highest power first, proper), e.g.
        :data:`THESIS_EQ18`.
    ts : float, s
        Sample time (> 0), used for the time axis and the margins.

    Returns
    -------
    LoopChecks
        Closed-loop poles, stability with margin, unit-reference-step overshoot and 2 %
        settling (simulated until the slowest mode has decayed to 1e-9, at least 1 h),
        steady-state error ``S(1)``, gain and phase margins.

    Raises
    ------
    InvalidInputError
        If ``plant_theta`` is not 4 finite numbers, ``controller`` is not a proper finite
        pair, or ``ts <= 0``.

    References
    ----------
    Thesis, section "Indirect Adaptive H∞ Controller" (stability, performance criteria).

    Examples
    --------
    >>> from cardiopace.science.presets import MEAN_MODEL
    >>> loop_checks(MEAN_MODEL, THESIS_EQ18).stable
    True
    """
    theta = _as_theta(plant_theta, "plant_theta")
    if not all(math.isfinite(v) for v in theta):
        raise InvalidInputError(f"plant_theta must be finite, got {theta}")
    ts_f = check_positive(ts, "ts", unit="s")
    num, den = _controller_arrays(controller)
    return _loop_checks_arrays(theta, num, den, ts_f)


def is_stable_on(design: HinfDesign, plant_theta: ArrayLike) -> bool:
    """Whether ``design``'s controller stabilises the model ``plant_theta`` with margin.

    For the adaptive controller: "is the current design still stable on the latest
    estimate?". A non-finite estimate gives ``False``.

    Parameters
    ----------
    design : HinfDesign
    plant_theta : array_like, shape (4,)
        ``(a1, a2, b1, b2)``.

    Returns
    -------
    bool
        All closed-loop poles have radius < :data:`POLE_RADIUS_LIMIT`.

    References
    ----------
    Thesis, section "Indirect Adaptive H∞ Controller" (stability criterion).
    """
    theta = _as_theta(plant_theta, "plant_theta")
    if not all(math.isfinite(v) for v in theta):
        return False
    # the poles only, as in _loop_checks_arrays: the margins there need python-control,
    # whose first import in this process (about 1 s) must not fall on a control tick
    l_num, l_den = _loop_polynomials(theta, np.array(design.num), np.array(design.den))
    char = l_den + l_num
    poles = np.roots(char) if char.size > 1 else np.zeros(0, dtype=complex)
    return bool(np.all(np.isfinite(poles)) and np.all(np.abs(poles) < POLE_RADIUS_LIMIT))


# --- Public design entry point --------------------------------------------------------


def design_hinf(
    theta: ArrayLike,
    ts: float = TS,
    weights: HinfWeights | None = None,
    deadline_s: float = 2.0,
    *,
    gamma_backoff: float = DEFAULT_GAMMA_BACKOFF,
    in_process: bool = False,
) -> HinfDesign:
    """Design a discrete mixed-sensitivity H∞ controller for an ARX heart-rate model.

    Parameters
    ----------
    theta : array_like, shape (4,)
        ``(a1, a2, b1, b2)`` of ``G(z) = (b1 z + b2)/(z^2 + a1 z + a2)``, y = ΔHR in bpm,
        u = ER in Hz (thesis convention ``A(q) y = B(q) u``).
    ts : float, s
        Sample time, > 0 (the thesis: 10 s).
    weights : HinfWeights, optional
        Continuous-time weights (rad/s); default the thesis's.
    deadline_s : float, s
        Wall-clock limit on the whole call, > 0: waiting for the worker (another caller's
        design, or its start-up) and the synthesis. If the worker is still starting when
        it passes, :class:`DesignError` is raised and the worker keeps starting for later
        calls; call :func:`start_worker` first when the first design must succeed.
        Ignored with ``in_process=True``.
    gamma_backoff : float
        The returned controller is the central one at ``γ = (1 + gamma_backoff) γ_opt``,
        ``0 <= gamma_backoff <= 1``; 0 gives the γ-optimal controller (see the module
        docstring for why the default is 0.01).
    in_process : bool
        Run the synthesis in this process, without a deadline (for callers that run it
        in a worker of their own). The worker runs with ``OPENBLAS_NUM_THREADS=1``; in
        process the caller's BLAS threading applies, and threaded OpenBLAS on these tiny
        matrices was seen to be 15x slower on a loaded machine (median 226 ms instead of
        13 ms): set ``OPENBLAS_NUM_THREADS=1`` in such a worker.

    Returns
    -------
    HinfDesign
        The discrete controller ``u = K(z) e`` (e = ΔHR_T - ΔHR in bpm, u = ER_T in Hz),
        γ, and its loop checks on ``theta``.

    Raises
    ------
    InvalidInputError
        If ``theta`` is not of shape (4,), ``ts <= 0``, ``deadline_s <= 0``,
        ``gamma_backoff`` is outside [0, 1] or ``weights`` is not an HinfWeights.
    DesignError
        If the model is not finite, not stable, or has a static gain that is not
        positive; if the worker is busy or still starting for the whole deadline; if the
        synthesis fails, times out, or returns non-finite numbers; or if the resulting
        loop is not stable with margin on ``theta``.

    References
    ----------
    Thesis, sections "Indirect Adaptive H∞ Controller" and "Adaptive H∞ Control Design
    for Unknown Type of Exercise" (Eqs. "Eq16"-"Eq18"); ``docs/thesis.md``.

    Examples
    --------
    >>> from cardiopace.science.presets import MEAN_MODEL
    >>> d = design_hinf(MEAN_MODEL, in_process=True)
    >>> d.checks.stable, round(d.gamma_opt, 3)
    (True, 0.525)
    """
    th = _as_theta(theta)
    ts_f = check_positive(ts, "ts", unit="s")
    if weights is None:
        weights = HinfWeights()
    elif not isinstance(weights, HinfWeights):
        raise InvalidInputError(f"weights must be an HinfWeights, got {type(weights).__name__}")
    backoff = check_range(gamma_backoff, "gamma_backoff", 0.0, 1.0)
    req = _Request(theta=th, ts=ts_f, weights=weights, gamma_backoff=backoff)
    if in_process:
        return _design_core(req)
    dl = check_positive(deadline_s, "deadline_s", unit="s")
    return design_via_worker(req, dl)


def benchmark_design(
    n: int = 50, theta: ArrayLike = MEAN_MODEL, *, in_process: bool = False
) -> dict[str, float]:
    """Time ``n`` designs on ``theta`` (default the mean model).

    Parameters
    ----------
    n : int
        Number of timed designs, >= 1.
    theta : array_like, shape (4,)
        Design model.
    in_process : bool
        Time the in-process synthesis instead of the worker round trip.

    Returns
    -------
    dict
        ``startup_ms`` (worker start, 0 in-process), ``first_ms`` (the first timed
        design: on a worker just started, it shows whether the worker's warm-up took the
        one-off set-up cost), ``median_ms``, ``p95_ms``, ``min_ms``, ``max_ms`` and ``n``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InvalidInputError(f"n must be an int >= 1, got {n!r}")
    startup_ms = 0.0
    if not in_process:
        t0 = time.perf_counter()
        start_worker()
        startup_ms = (time.perf_counter() - t0) * 1e3
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        design_hinf(theta, in_process=in_process)
        times[i] = (time.perf_counter() - t0) * 1e3
    return {
        "n": float(n),
        "startup_ms": startup_ms,
        "first_ms": float(times[0]),
        "median_ms": float(np.median(times)),
        "p95_ms": float(np.percentile(times, 95)),
        "min_ms": float(np.min(times)),
        "max_ms": float(np.max(times)),
    }
