"""A discrete controller in the loop with the ARX heart-rate model: poles and checks.

The plant is the thesis's 2nd-order ARX model ``G(z) = (b1 z + b2) / (z^2 + a1 z + a2)``
(y = ΔHR in bpm, u = ER in Hz) and the controller ``u = K(z) e`` acts on
``e = ΔHR_T - ΔHR`` with negative feedback. :class:`HinfDesign` is the result of
:func:`cardiopace.science.hinf.design_hinf`; :func:`loop_checks` and :func:`is_stable_on`
judge any such controller on any model.

References
----------
Thesis, section "Indirect Adaptive H∞ Controller" (stability criterion: the roots of
``1 + G(z) K(z)`` inside the unit circle; the performance criteria); ``docs/thesis.md``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import check_positive
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.metrics import overshoot_pct, settling_time
from cardiopace.science.presets import TS

__all__ = [
    "POLE_RADIUS_LIMIT",
    "THESIS_EQ18",
    "HinfDesign",
    "LoopChecks",
    "closed_loop_poles",
    "is_stable_on",
    "loop_checks",
]

POLE_RADIUS_LIMIT: float = 0.999
"""Largest closed-loop pole radius counted as stable.

A mode of radius 0.999 at ts = 10 s has a time constant of 1e4 s (2.8 h), longer than any
exercise session: slower than that is not stable for any practical purpose.
"""

THESIS_EQ18: tuple[tuple[float, ...], tuple[float, ...]] = (
    (0.003205, 0.0005673, -0.002706, -1.293e-5),
    (1.0, -2.091, 1.477, -0.3862),
)
"""The thesis's printed controller K(z) (Eq. "Eq18"), ``(num, den)`` in z, as printed.

The coefficients are rounded: the denominator at z = 1 is -0.0002, so as printed the
near-integrator pole sits at z = 1.00068, just outside the unit circle.
"""

_MIN_STEPS: int = 360  # 1 h at 10 s: the shortest simulated step response
_MAX_STEPS: int = 50_000
_DECAY: float = 1e-9  # simulate until the slowest closed-loop mode has decayed to this


def coeffs(value: Any, name: str) -> tuple[float, ...]:
    """A finite 1-D coefficient sequence without leading zeros (InvalidInputError)."""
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


def as_theta(theta: ArrayLike, name: str = "theta") -> tuple[float, float, float, float]:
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
    th = as_theta(theta, "theta")
    l_num, l_den = _loop_polynomials(
        th, np.asarray(k_num, dtype=np.float64), np.asarray(k_den, dtype=np.float64)
    )
    char = np.trim_zeros(l_den + l_num, "f")
    poles = np.roots(char) if char.size > 1 else np.zeros(0, dtype=complex)
    return np.asarray(poles[np.argsort(-np.abs(poles))], dtype=np.complex128)


def loop_checks_arrays(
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
    num = np.array(coeffs(num_in, "controller num"))
    den = np.array(coeffs(den_in, "controller den"))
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
    theta = as_theta(plant_theta, "plant_theta")
    if not all(math.isfinite(v) for v in theta):
        raise InvalidInputError(f"plant_theta must be finite, got {theta}")
    ts_f = check_positive(ts, "ts", unit="s")
    num, den = _controller_arrays(controller)
    return loop_checks_arrays(theta, num, den, ts_f)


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
    theta = as_theta(plant_theta, "plant_theta")
    if not all(math.isfinite(v) for v in theta):
        return False
    # the poles only, as in loop_checks_arrays: the margins there need python-control,
    # whose first import in this process (about 1 s) must not fall on a control tick
    l_num, l_den = _loop_polynomials(theta, np.array(design.num), np.array(design.den))
    char = l_den + l_num
    poles = np.roots(char) if char.size > 1 else np.zeros(0, dtype=complex)
    return bool(np.all(np.isfinite(poles)) and np.all(np.abs(poles) < POLE_RADIUS_LIMIT))
