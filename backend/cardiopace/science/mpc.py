"""Constrained model-predictive control of HR on the online ARX model, with target preview.

At each tick the controller predicts ΔHR over a horizon of ``horizon`` samples with the
current RLS estimate of the ARX(2,2) model (the same Kalman-filter RLS as the adaptive H∞
controller). The prediction runs from an internal model, driven by the cadence actually
performed, plus a constant output disturbance ``d = ΔHR_meas - ΔHR_model`` (the DMC
device that makes the loop offset-free under model error: in steady state the predicted
and measured outputs coincide; Cutler and Ramaker 1980). It chooses the ER sequence
minimising

    sum_j (ŷ[k+1+j] - r[j])^2 + lam * sum_j (u[k+j] - u[k+j-1])^2

subject to the band ``lo <= u <= hi`` and, if set, the rate limit ``-max_fall <= Δu <=
max_step`` (``max_fall`` is ``max_step`` unless the context sets another), and applies
the first move (receding horizon). The targets ``r[j]`` are the profile's upcoming
values, HR_T at ``t + (j + 1) ts``, when ``preview`` is on (the protocol is known in
advance, so using it is legitimate, and goes beyond the thesis); without preview the
current target is held over the horizon (the causal form).

The quadratic programme is solved by OSQP (Stellato et al., Math. Prog. Comp. 12 (2020)
637-672, doi:10.1007/s12532-020-00179-2), warm-started from the previous solution.

The move penalty ``lam`` is in bpm² per Hz²: the default 200 makes a 0.1 Hz change of
cadence cost as much as 1.4 bpm of tracking error held for one sample, which keeps the
cue smooth (the thesis's ΔER_T,rms) without slowing the climb, where the error is tens of
bpm. When the estimate is not usable for prediction (unstable, or a non-positive static
gain, as RLS transients can give), the thesis mean model is used for that tick.

References
----------
J. M. Maciejowski, *Predictive Control with Constraints*, Prentice Hall 2002, chapters 2-3.
S.W. Su et al., heart-rate MPC on treadmill exercise, cited by the thesis (section
"Adaptive H∞ Control Design for Unknown Type of Exercise").
"""

from __future__ import annotations

import math

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from cardiopace.science.arx import ArxModel
from cardiopace.science.controllers import ControlContext, clamp_to_band, hold_on_missing
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import MEAN_MODEL
from cardiopace.science.rls import RlsConfig, RlsState, hr_regressor, rls_init, rls_update

__all__ = ["MpcController", "prediction_matrices"]


def prediction_matrices(
    theta: tuple[float, float, float, float],
    y_now: float,
    y_prev: float,
    u_prev: float,
    horizon: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``ŷ[k+1..k+N] = F @ U + g`` for ``U = u[k..k+N-1]`` under an ARX(2,2) model.

    Parameters
    ----------
    theta : (a1, a2, b1, b2)
    y_now, y_prev : float, bpm
        ΔHR at k and k-1.
    u_prev : float, Hz
        ER applied over the last period (u[k-1]).
    horizon : int
        N >= 1.

    Returns
    -------
    F : ndarray (N, N), lower triangular
    g : ndarray (N,), the free response
    """
    a1, a2, b1, b2 = theta
    n = horizon
    # free response: U = 0
    g = np.empty(n)
    y1, y2, u1 = y_now, y_prev, u_prev
    for j in range(n):
        yn = -a1 * y1 - a2 * y2 + b2 * u1 if j == 0 else -a1 * y1 - a2 * y2
        g[j] = yn
        y1, y2, u1 = yn, y1, 0.0
    # impulse response h of y to u (u[k] at j = 0 affects y[k+1] by b1, y[k+2] by ...)
    h = np.empty(n)
    y1 = y2 = 0.0
    for j in range(n):
        yn = -a1 * y1 - a2 * y2 + (b1 if j == 0 else 0.0) + (b2 if j == 1 else 0.0)
        h[j] = yn
        y1, y2 = yn, y1
    f = np.zeros((n, n))
    for j in range(n):
        f[j:, j] = h[: n - j]
    return f, g


def _usable(theta: tuple[float, float, float, float]) -> bool:
    if not all(math.isfinite(v) for v in theta):
        return False
    if np.max(np.abs(np.roots([1.0, theta[0], theta[1]]))) >= 0.999:
        return False
    return ArxModel(theta[:2], theta[2:]).static_gain() > 0


class MpcController:
    """Receding-horizon control on the RLS model (see the module docstring).

    Parameters
    ----------
    horizon : int
        Prediction horizon in ticks (default 30 = 5 min, longer than the mean model's
        settling, so the optimiser sees the consequence of each move).
    lam : float, bpm²/Hz²
        Move penalty.
    preview : bool
        Use the profile's upcoming targets.
    adapt : bool
        Update the model by RLS every tick (else the mean model throughout).
    rls_config : RlsConfig, optional
    """

    def __init__(
        self,
        *,
        horizon: int = 30,
        lam: float = 200.0,
        preview: bool = True,
        adapt: bool = True,
        rls_config: RlsConfig | None = None,
    ) -> None:
        if not (isinstance(horizon, int) and 2 <= horizon <= 200):
            raise InvalidInputError(f"horizon must be an int in [2, 200], got {horizon!r}")
        if not (math.isfinite(lam) and lam >= 0):
            raise InvalidInputError(f"lam must be >= 0, got {lam}")
        self.horizon = horizon
        self.lam = lam
        self.preview = preview
        self.adapt = adapt
        self.rls_config = rls_config
        self.name = "mpc" if preview else "mpc-causal"
        self._ctx: ControlContext | None = None
        self.rls: RlsState = rls_init()
        self._y = [0.0, 0.0]
        self._u_prev = 0.0
        self._applied: float | None = None
        self._known = 2
        self._ym = [0.0, 0.0]
        self._d = 0.0
        self._x_warm: NDArray[np.float64] | None = None
        self.n_fallback = 0

    @property
    def theta(self) -> tuple[float, float, float, float]:
        """Current model estimate ``(a1, a2, b1, b2)``."""
        th = self.rls.theta
        return float(th[0]), float(th[1]), float(th[2]), float(th[3])

    def reset(self, context: ControlContext) -> None:
        self._ctx = context
        self.rls = rls_init(context.theta0)
        self._y = [0.0, 0.0]
        # from rest (ER = 0, HR = HR_rest) the regressor's past is known
        self._known = 2
        self._u_prev = 0.0
        self._applied = None
        self._ym = [0.0, 0.0]
        self._d = 0.0
        self._x_warm = None
        self.n_fallback = 0
        if context.er_start is not None:
            self.continue_from(context.er_start)

    def continue_from(self, er_target: float) -> None:
        """Go on from the cue ``er_target`` (Hz, inside the band), in force when this
        controller takes charge (a resumed session's last cue, or the hold of a first
        design that came late); before the first update only.

        The next move is limited and penalised against it; the internal model starts as
        it would stand after holding it (on the model :meth:`update` will use), so that
        the disturbance estimate is HR's departure from that and not the whole climb
        from rest; and the RLS regressor's past is not known, so the model is updated
        from the third update on.
        """
        ctx = self._ctx
        if ctx is None:
            raise InvalidInputError("mpc: call reset(context) before continue_from()")
        er = ctx.check_cue(er_target, "er_target")
        self._known = 0
        self._u_prev = er
        self._applied = er
        th = ctx.theta0 if _usable(ctx.theta0) else MEAN_MODEL  # as update() falls back
        y_ss = ArxModel(th[:2], th[2:]).static_gain() * er
        self._ym = [y_ss, y_ss]
        self._d = 0.0

    def _targets(self, t: float) -> NDArray[np.float64]:
        ctx = self._ctx
        assert ctx is not None
        ts = ctx.ts
        if self.preview:
            # ŷ[k+1+j] is the HR at t + (j + 1) ts, scored against HR_T there
            r = [ctx.hr_target(t + (j + 1) * ts) for j in range(self.horizon)]
        else:
            r = [ctx.hr_target(t)] * self.horizon
        return np.asarray(r) - ctx.hr_rest

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        ctx = self._ctx
        if ctx is None:
            raise InvalidInputError("mpc: call reset(context) before update()")
        lo, hi = ctx.band
        if not math.isfinite(hr_meas):
            self._applied = hold_on_missing(self._applied, ctx.band)
            return self._applied
        y = hr_meas - ctx.hr_rest
        u_last = er_est if math.isfinite(er_est) else self._u_prev
        if self.adapt and self._known >= 2:
            phi = hr_regressor((self._y[0], self._y[1]), (u_last, self._u_prev))
            self.rls = rls_update(self.rls, phi, y, self.rls_config).state
        self._known = min(self._known + 1, 2)
        theta = self.theta if self.adapt else ctx.theta0
        if not _usable(theta):
            theta = ctx.theta0 if _usable(ctx.theta0) else MEAN_MODEL
            self.n_fallback += 1
        # advance the internal model with the cadence performed over the last period
        a1, a2, b1, b2 = theta
        ym = -a1 * self._ym[0] - a2 * self._ym[1] + b1 * u_last + b2 * self._u_prev
        self._ym = [ym, self._ym[0]]
        self._d = y - ym
        self._y = [y, self._y[0]]
        self._u_prev = u_last

        f, g = prediction_matrices(theta, self._ym[0], self._ym[1], u_last, self.horizon)
        r = self._targets(t) - self._d
        # the first cue of a session that starts from rest has no previous cue to limit
        # or penalise it against (the safety supervisor's rule, ``science/safety.py``);
        # one that continues has context.er_start
        step, fall = ctx.max_step_hz, ctx.max_fall_hz
        u_opt = self._solve(f, g, r, self._applied, (lo, hi), step, fall)
        u = clamp_to_band(float(u_opt[0]), (lo, hi), self._applied, step, fall)
        self._applied = u
        return u

    def applied(self, er_target: float) -> None:
        """The ER_T actually cued after the last update (the safety rules may change it):
        the next move is limited and penalised against it."""
        if math.isfinite(er_target):
            self._applied = float(er_target)

    def _solve(
        self,
        f: NDArray[np.float64],
        g: NDArray[np.float64],
        r: NDArray[np.float64],
        u_prev: float | None,
        band: tuple[float, float],
        max_step: float | None,
        max_fall: float | None = None,
    ) -> NDArray[np.float64]:
        """The optimal ER sequence over the horizon; ``u_prev`` is the last cue (None
        before the first: then the first move is neither penalised nor rate limited).
        Each move rises by at most ``max_step`` and falls by at most ``max_fall`` (None:
        ``max_step``)."""
        n = self.horizon
        # Δ operator: (D U)[0] = U[0] - u_prev, (D U)[j] = U[j] - U[j-1]
        d = np.eye(n) - np.eye(n, k=-1)
        e0 = np.zeros(n)
        if u_prev is None:
            d[0, 0] = 0.0  # no previous cue: the first move is free
        else:
            e0[0] = u_prev
        hess = 2.0 * (f.T @ f + self.lam * d.T @ d)
        grad = 2.0 * (f.T @ (g - r) - self.lam * d.T @ e0)
        rows = [np.eye(n)]
        lower = [np.full(n, band[0])]
        upper = [np.full(n, band[1])]
        if max_step is not None:
            rows.append(d)
            lower.append(-(max_step if max_fall is None else max_fall) + e0)
            upper.append(max_step + e0)
            if u_prev is None:
                lower[-1][0], upper[-1][0] = -np.inf, np.inf
        a = sp.csc_matrix(np.vstack(rows))
        prob = osqp.OSQP()
        prob.setup(
            sp.csc_matrix(np.triu(hess)),
            grad,
            a,
            np.concatenate(lower),
            np.concatenate(upper),
            verbose=False,
            eps_abs=1e-7,
            eps_rel=1e-7,
            max_iter=20000,
        )
        if self._x_warm is not None:
            prob.warm_start(x=np.r_[self._x_warm[1:], self._x_warm[-1]])
        res = prob.solve(raise_error=False)
        x = np.asarray(res.x, dtype=np.float64)
        if res.info.status_val not in (1, 2) or not np.all(np.isfinite(x)):
            # not solved: hold the last move (inside the band by construction); before
            # the first cue, the band's midpoint (the safety supervisor's fallback)
            hold = 0.5 * (band[0] + band[1]) if u_prev is None else u_prev
            x = np.full(n, min(max(hold, band[0]), band[1]))
        self._x_warm = x
        return x
