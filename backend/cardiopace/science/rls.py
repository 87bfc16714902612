"""Recursive least squares as a Kalman filter (random-walk parameters), and a forgetting variant.

The HR model's parameters θ = [a1, a2, b1, b2] are a random walk, θ[t] = θ[t-1] + w,
E[w w^T] = R1, observed through y[t] = φ[t]^T θ[t] + v, E[v^2] = R2, with
φ[t] = [-y[t-1], -y[t-2], u[t-1], u[t-2]] (the sign convention of ``docs/thesis.md``;
the thesis prints φ without the minus signs, and its P update with φ^T φ where the outer
product φ φ^T is meant). One step::

    e = y - φ^T θ;  K = P φ / (R2 + φ^T P φ);  θ <- θ + K e;  P <- P - K φ^T P + R1

(P's update clips the negative eigenvalues that rounding can leave, so P stays
positive semi-definite in floating point.)

The forgetting-factor variant (Ljung 1999, section 11.2) replaces the random walk by
exponential discounting of old data::

    K = P φ / (λ + φ^T P φ);  θ <- θ + K e;  P <- (P - K φ^T P) / λ

Initialisation (thesis Table "KF Initialisation"): θ(0) = the mean model, R1 = 2e-6 I,
R2 = 1, and P(0) from the parameter SDs of Table "Statistical properties of the
parameters". The thesis prints the SDs themselves on P's diagonal; P is a covariance, so
this module uses their **squares** by default (``p0="variance"``: the prior on θ is the
spread of the 18 identified models), and offers the printed values as
``p0="as_printed"``.

Excitation guard: when the input part of φ (the ER terms, the last ``n_inputs`` entries)
has norm below ``min_input_norm`` (default 0.05 Hz: the subject is not exercising), the
data say nothing about how HR responds to ER; an update would only fit the measurement
noise of a resting HR into the autoregressive terms (with 1 bpm of noise at rest, 30
unguarded updates take the static gain from 53.5 to about 16 bpm/Hz). The same holds
when the whole φ is below ``min_phi_norm``. The step then holds θ (the random walk still
adds R1 to P; the forgetting variant leaves P alone, which prevents the covariance
wind-up that forgetting is known for). The forgetting variant also caps trace(P) at
``p_trace_max``. In steady exercise φ keeps one direction (rank one); the random walk
then lets P grow by R1 per step in the unexcited directions, 3.6e-4 over a 30-min
session at the thesis's R1, which is negligible.

References
----------
Thesis, sections "Modelling" (Eq. "Eq15A") and "Linear Time Variant Model" (Eq. "Eq15",
Table "KF Initialisation"). L. Ljung, *System Identification: Theory for the User*, 2nd
ed., Prentice Hall 1999, chapter 11. F. Gustafsson, *Adaptive Filtering and Change
Detection*, Wiley 2000, section 5.2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_positive, check_range
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import MEAN_MODEL, SD_MODEL

__all__ = [
    "RlsConfig",
    "RlsState",
    "RlsStep",
    "hr_regressor",
    "rls_init",
    "rls_run",
    "rls_update",
]


@dataclass(frozen=True, slots=True)
class RlsConfig:
    """Tuning of the estimator.

    Attributes
    ----------
    r1 : ndarray
        Random-walk covariance (n x n); ignored when ``forgetting`` is set.
    r2 : float, bpm^2
        Measurement noise variance.
    forgetting : float or None
        λ in (0, 1] for the forgetting-factor variant; ``None`` for the Kalman filter.
    min_phi_norm : float
        Excitation guard: no update of θ when ``|φ|`` is below this.
    min_input_norm : float, Hz
        Excitation guard: no update of θ when the input entries of φ have a norm below
        this (0 disables it).
    n_inputs : int
        How many trailing entries of φ are input (ER) terms (2 for the HR model).
    p_trace_max : float
        Upper bound on trace(P) (forgetting variant only).
    """

    r1: NDArray[np.float64] = field(default_factory=lambda: np.diag(np.full(4, 2e-6)))
    r2: float = 1.0
    forgetting: float | None = None
    min_phi_norm: float = 1e-3
    p_trace_max: float = 1e4
    min_input_norm: float = 0.05
    n_inputs: int = 2

    def __post_init__(self) -> None:
        r1 = np.asarray(self.r1, dtype=np.float64)
        if r1.ndim != 2 or r1.shape[0] != r1.shape[1] or not np.all(np.isfinite(r1)):
            raise InvalidInputError(f"r1 must be a finite square matrix, got shape {r1.shape}")
        if not np.allclose(r1, r1.T) or np.min(np.linalg.eigvalsh(r1)) < 0:
            raise InvalidInputError("r1 must be symmetric positive semi-definite")
        r1 = r1.copy()
        r1.setflags(write=False)  # configs are shared: nobody may change them in place
        object.__setattr__(self, "r1", r1)
        if not (math.isfinite(self.min_input_norm) and self.min_input_norm >= 0):
            raise InvalidInputError(f"min_input_norm must be >= 0 Hz, got {self.min_input_norm}")
        if (
            isinstance(self.n_inputs, bool)
            or not isinstance(self.n_inputs, int)
            or self.n_inputs < 0
        ):
            raise InvalidInputError(f"n_inputs must be an int >= 0, got {self.n_inputs!r}")
        check_positive(self.r2, "r2", unit="bpm^2")
        if self.forgetting is not None:
            check_range(self.forgetting, "forgetting", 0.0, 1.0)
            if self.forgetting <= 0:
                raise InvalidInputError(f"forgetting must be in (0, 1], got {self.forgetting}")
        if not (math.isfinite(self.min_phi_norm) and self.min_phi_norm >= 0):
            raise InvalidInputError(f"min_phi_norm must be >= 0, got {self.min_phi_norm}")
        check_positive(self.p_trace_max, "p_trace_max")


@dataclass(frozen=True, slots=True)
class RlsState:
    """θ and P after ``n`` steps.

    Attributes
    ----------
    theta : ndarray
        Parameter estimate ``[a1, a2, b1, b2]`` (or any length n).
    p : ndarray
        Its covariance (n x n), symmetric.
    n : int
        Steps taken.
    n_held : int
        Steps at which the excitation guard held θ.
    """

    theta: NDArray[np.float64]
    p: NDArray[np.float64]
    n: int = 0
    n_held: int = 0

    def __post_init__(self) -> None:
        # states are values: read-only copies, so a new state never aliases an old one
        for name in ("theta", "p"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


@dataclass(frozen=True, slots=True)
class RlsStep:
    """What one update did.

    Attributes
    ----------
    state : RlsState
        The new state.
    error : float
        A-priori prediction error ``y - φ^T θ_old``.
    updated : bool
        False when θ was held: by the excitation guard, or because the products of a
        regressor this large overflow (θ and P then stay finite).
    """

    state: RlsState
    error: float
    updated: bool


def rls_init(
    theta0: ArrayLike = MEAN_MODEL,
    p0: Literal["variance", "as_printed"] | ArrayLike = "variance",
) -> RlsState:
    """Initial state: θ(0) and P(0), by default those of the thesis (module docstring).

    Parameters
    ----------
    theta0 : array_like
        Initial parameters.
    p0 : {'variance', 'as_printed'} or array_like
        'variance': diag(SD^2) of the thesis's parameter statistics; 'as_printed':
        diag(SD) as the thesis prints it; or an explicit diagonal (1-D) or matrix (2-D).
    """
    th = as_1d_finite(theta0, "theta0", min_len=1)
    if isinstance(p0, str):
        if th.size != 4:
            raise InvalidInputError(
                f"p0={p0!r} needs a 4-parameter theta0, got {th.size} parameters"
            )
        sd = np.asarray(SD_MODEL)
        if p0 == "variance":
            p = np.diag(sd**2)
        elif p0 == "as_printed":
            p = np.diag(sd)
        else:
            raise InvalidInputError(f"p0 must be 'variance', 'as_printed' or an array, got {p0!r}")
    else:
        arr = np.asarray(p0, dtype=np.float64)
        p = np.diag(arr) if arr.ndim == 1 else arr
    if p.shape != (th.size, th.size) or not np.all(np.isfinite(p)):
        raise InvalidInputError(
            f"p0 must be finite with shape ({th.size}, {th.size}), got {p.shape}"
        )
    if not np.allclose(p, p.T) or np.min(np.linalg.eigvalsh(p)) <= 0:
        raise InvalidInputError("p0 must be symmetric positive definite")
    return RlsState(th.copy(), p.copy())


def rls_update(
    state: RlsState, phi: ArrayLike, y: float, config: RlsConfig | None = None
) -> RlsStep:
    """One Kalman-filter (or forgetting-factor) RLS step.

    Parameters
    ----------
    state : RlsState
    phi : array_like
        Regressor φ[t] (length n).
    y : float
        Measured output y[t] (ΔHR, bpm).
    config : RlsConfig, optional
        Defaults to the thesis's R1, R2.

    Returns
    -------
    RlsStep
        The new state is a new object; ``state`` is not changed.
    """
    cfg = config if config is not None else _DEFAULT
    ph = as_1d_finite(phi, "phi")
    n = state.theta.size
    if ph.size != n:
        raise InvalidInputError(f"phi must have {n} elements, got {ph.size}")
    try:
        y = float(y)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"y must be a number, got {y!r}") from exc
    if not math.isfinite(y):
        raise InvalidInputError(f"y must be finite, got {y}")
    theta, p = state.theta, state.p
    with np.errstate(over="ignore", invalid="ignore"):
        err = float(y - ph @ theta)
    lam = cfg.forgetting
    if cfg.r1.shape != (n, n) and lam is None:
        raise InvalidInputError(f"config.r1 must be {n} x {n}, got {cfg.r1.shape}")
    k_in = min(cfg.n_inputs, n)
    no_input = k_in > 0 and float(np.linalg.norm(ph[n - k_in :])) < cfg.min_input_norm
    if no_input or float(np.linalg.norm(ph)) < cfg.min_phi_norm:
        p_new = p if lam is not None else p + cfg.r1
        return RlsStep(RlsState(theta, p_new, state.n + 1, state.n_held + 1), err, False)
    with np.errstate(over="ignore", invalid="ignore"):
        p_phi = p @ ph
        denom = (lam if lam is not None else cfg.r2) + float(ph @ p_phi)
        k = p_phi / denom
        theta_new = theta + k * err
    if not (
        math.isfinite(err)
        and math.isfinite(denom)
        and np.all(np.isfinite(theta_new))
        and np.all(np.isfinite(p_phi))
    ):
        # regressors so large that the products overflow: no usable update can come of
        # them, so θ and P are held, as the excitation guard holds them
        p_held = p if lam is not None else p + cfg.r1
        if not np.all(np.isfinite(p_held)):
            p_held = p
        return RlsStep(RlsState(theta, p_held, state.n + 1, state.n_held + 1), err, False)
    # Short form, P - K φ^T P = P - (Pφ)(Pφ)^T / denom, then symmetrised; it cancels when
    # φ^T P φ >> R2 and can leave P slightly indefinite (regressors of 1e7 made a diagonal
    # entry -2e-14: tests/science/test_properties.py), so negative eigenvalues are clipped
    # to 0 (the Joseph form overflows instead on regressors of 1e150).
    with np.errstate(over="ignore", invalid="ignore"):
        p_new = p - np.outer(k, p_phi)
        p_new = 0.5 * (p_new + p_new.T)
    if not np.all(np.isfinite(p_new)):
        return RlsStep(RlsState(theta, p, state.n + 1, state.n_held + 1), err, False)
    w, v = np.linalg.eigh(p_new)
    if float(np.min(w)) < 0.0:
        p_new = (v * np.maximum(w, 0.0)) @ v.T
    if lam is not None:
        p_new = p_new / lam
        tr = float(np.trace(p_new))
        if tr > cfg.p_trace_max:
            p_new = p_new * (cfg.p_trace_max / tr)
    else:
        p_new = p_new + cfg.r1
    p_new = 0.5 * (p_new + p_new.T)
    return RlsStep(RlsState(theta_new, p_new, state.n + 1, state.n_held), err, True)


_DEFAULT = RlsConfig()


def hr_regressor(y_prev: tuple[float, float], u_prev: tuple[float, float]) -> NDArray[np.float64]:
    """φ[t] of the HR model from ``(y[t-1], y[t-2])`` and ``(u[t-1], u[t-2])``."""
    return np.array([-y_prev[0], -y_prev[1], u_prev[0], u_prev[1]], dtype=np.float64)


def rls_run(
    y: ArrayLike,
    u: ArrayLike,
    state: RlsState | None = None,
    config: RlsConfig | None = None,
    *,
    na: int = 2,
    nb: int = 2,
    nk: int = 1,
) -> tuple[RlsState, NDArray[np.float64]]:
    """Run the estimator over a record (ARX(na, nb, nk) regressors, samples before 0 = 0).

    Returns
    -------
    state : RlsState
        After the last sample.
    thetas : ndarray
        θ after each sample, shape ``(len(y), na + nb)``.
    """
    ya = as_1d_finite(y, "y")
    ua = as_1d_finite(u, "u")
    if ya.size != ua.size:
        raise InvalidInputError(f"y and u must have the same length, got {ya.size} and {ua.size}")
    st = state if state is not None else rls_init()
    if st.theta.size != na + nb:
        raise InvalidInputError(f"state has {st.theta.size} parameters, ARX needs {na + nb}")
    out = np.empty((ya.size, na + nb))
    for t in range(ya.size):
        phi = [-(ya[t - i] if t - i >= 0 else 0.0) for i in range(1, na + 1)]
        phi += [ua[t - nk - j] if t - nk - j >= 0 else 0.0 for j in range(nb)]
        st = rls_update(st, phi, float(ya[t]), config).state
        out[t] = st.theta
    return st, out
