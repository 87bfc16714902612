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
8. Loop checks on the design model (:func:`~cardiopace.science.hinf_loop.loop_checks`);
   a loop that is not stable with margin
   (:data:`~cardiopace.science.hinf_loop.POLE_RADIUS_LIMIT`) or has non-finite numbers
   raises :class:`~cardiopace.science.errors.DesignError`.

Executor
--------
SLICOT cannot be interrupted inside a thread, so a wall-clock bound on a synthesis needs a
process that can be killed. The core does not manage one: :func:`design_hinf` hands the
validated problem (:class:`SynthesisRequest`) and ``deadline_s`` to an injected
:class:`DesignExecutor`, which runs :func:`synthesize` where it likes (the service's is
the warm worker process of :mod:`cardiopace.runtime.design_worker`). Without an executor
the synthesis runs in the caller's process, with no deadline.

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
import warnings
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import check_positive, check_range
from cardiopace.science.arx import ArxModel
from cardiopace.science.errors import DesignError, InvalidInputError
from cardiopace.science.hinf_loop import (
    POLE_RADIUS_LIMIT,
    HinfDesign,
    as_theta,
    coeffs,
    loop_checks_arrays,
)
from cardiopace.science.presets import MEAN_MODEL, TS

__all__ = [
    "DEFAULT_GAMMA_BACKOFF",
    "FAST_MODE_FACTOR",
    "DesignExecutor",
    "HinfWeights",
    "SynthesisRequest",
    "design_hinf",
    "design_model_problem",
    "synthesize",
    "warmup_request",
]

FAST_MODE_FACTOR: float = 100.0
"""Controller modes faster than ``FAST_MODE_FACTOR / ts`` rad/s are residualised."""

DEFAULT_GAMMA_BACKOFF: float = 0.01
"""Relative distance of the returned controller's γ above the optimal γ."""

_GAMMA_START: float = 1e6
_GAMMA_START_FALLBACK: float = 1e100  # control.hinfsyn's start


# --- Data -----------------------------------------------------------------------------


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
            num = coeffs(getattr(self, f"w{k}_num"), f"w{k}_num")
            den = coeffs(getattr(self, f"w{k}_den"), f"w{k}_den")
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
class SynthesisRequest:
    """One validated design problem: what an executor hands to :func:`synthesize`.

    Attributes
    ----------
    theta : tuple of 4 float
        The design model ``(a1, a2, b1, b2)``.
    ts : float, s
        Sample time.
    weights : HinfWeights
    gamma_backoff : float
        See :func:`design_hinf`.
    """

    theta: tuple[float, float, float, float]
    ts: float
    weights: HinfWeights
    gamma_backoff: float


class DesignExecutor(Protocol):
    """Runs :func:`synthesize` on a request within a deadline, e.g. in a worker process.

    The service's is :data:`cardiopace.runtime.design_worker.WORKER_EXECUTOR`.
    """

    def start(self) -> None:
        """Get ready for a first design (blocking), e.g. start and warm a worker."""

    def __call__(self, request: SynthesisRequest, deadline_s: float) -> HinfDesign:
        """``synthesize(request)``, or DesignError if it fails or misses ``deadline_s`` (s)."""


def warmup_request() -> SynthesisRequest:
    """A worker's warm-up problem: the thesis's mean model with the default weights.

    A fresh process's first synthesis pays a one-off lazy set-up in SLICOT and
    python-control (about 0.5 s, against about 15 ms for the ones after). A worker runs
    this problem once before it says it is ready, so that its first real design is as
    fast as any other.
    """
    return SynthesisRequest(
        theta=as_theta(MEAN_MODEL),
        ts=TS,
        weights=HinfWeights(),
        gamma_backoff=DEFAULT_GAMMA_BACKOFF,
    )


# --- Validation -----------------------------------------------------------------------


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
        _check_design_model(as_theta(theta, "theta"))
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


# --- Synthesis (in the caller's process or an executor's) ----------------------------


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


def synthesize(req: SynthesisRequest) -> HinfDesign:
    """The synthesis proper (steps 1-8 of the module's pipeline); raises DesignError."""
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
    checks = loop_checks_arrays(theta, num, den, ts)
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


# --- Public design entry point --------------------------------------------------------


def design_hinf(
    theta: ArrayLike,
    ts: float = TS,
    weights: HinfWeights | None = None,
    deadline_s: float = 2.0,
    *,
    gamma_backoff: float = DEFAULT_GAMMA_BACKOFF,
    executor: DesignExecutor | None = None,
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
        Limit on the synthesis, > 0, handed to ``executor`` (the service's worker bounds
        the whole call by it: waiting for the worker and the synthesis; call
        ``executor.start()`` first when the first design must succeed). Not used without
        an executor.
    gamma_backoff : float
        The returned controller is the central one at ``γ = (1 + gamma_backoff) γ_opt``,
        ``0 <= gamma_backoff <= 1``; 0 gives the γ-optimal controller (see the module
        docstring for why the default is 0.01).
    executor : DesignExecutor, optional
        Runs the synthesis under the deadline (the service's warm worker process). None:
        in this process, without a deadline; the caller's BLAS threading then applies,
        and threaded OpenBLAS on these tiny matrices was seen to be 15x slower on a loaded
        machine (median 226 ms instead of 13 ms): set ``OPENBLAS_NUM_THREADS=1`` in a
        thread or process that designs.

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
        positive; if the executor misses the deadline; if the synthesis fails or returns
        non-finite numbers; or if the resulting
        loop is not stable with margin on ``theta``.

    References
    ----------
    Thesis, sections "Indirect Adaptive H∞ Controller" and "Adaptive H∞ Control Design
    for Unknown Type of Exercise" (Eqs. "Eq16"-"Eq18"); ``docs/thesis.md``.

    Examples
    --------
    >>> from cardiopace.science.presets import MEAN_MODEL
    >>> d = design_hinf(MEAN_MODEL)
    >>> d.checks.stable, round(d.gamma_opt, 3)
    (True, 0.525)
    """
    th = as_theta(theta)
    ts_f = check_positive(ts, "ts", unit="s")
    if weights is None:
        weights = HinfWeights()
    elif not isinstance(weights, HinfWeights):
        raise InvalidInputError(f"weights must be an HinfWeights, got {type(weights).__name__}")
    backoff = check_range(gamma_backoff, "gamma_backoff", 0.0, 1.0)
    dl = check_positive(deadline_s, "deadline_s", unit="s")
    req = SynthesisRequest(theta=th, ts=ts_f, weights=weights, gamma_backoff=backoff)
    if executor is None:
        return synthesize(req)
    return executor(req, dl)
