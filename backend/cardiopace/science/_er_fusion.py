"""The rhythm detector and the Kalman fusion of the exercise-rate estimator.

Private to :mod:`cardiopace.science.exercise_rate`. Each hop, the four channels' period
estimates and clarities go in; ER (Hz), its standard deviation and whether a rhythm is
locked come out. The vector channel, when measured, is the last measurement and anchors
the state (docs/decisions/0006-er-estimator.md, "Kalman fusion").
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["ErFusion"]

_MIN_CLARITY = 0.1  # channels below this clarity are not measurements
_MEAS_FLOOR = 0.002  # relative measurement SD at clarity 1
_MEAS_SCALE = 0.025  # relative measurement SD scale: SD ~ scale (1 - q) / q
_GATE = 0.3  # measurements within ±30 % of the state update it
_CLUSTER_TOL = 0.1  # channels within ±10 % vote together
_LOCK_RUN = 2  # after start-up, lock conditions needed on this many consecutive hops


class ErFusion:
    """The detector's hysteresis and the fusion's state, for one estimator.

    Parameters
    ----------
    band : tuple of float, Hz
        The output is clipped to it.
    on, off : float
        Lock at a rhythm score >= ``on``; unlock after ``off_hops`` hops below ``off``.
    off_hops : int
    rw : float
        Relative random-walk SD of ER per hop.
    reinit_hops : int
        Hops a consensus away from the state must last to re-initialise it.
    """

    def __init__(
        self,
        band: tuple[float, float],
        on: float,
        off: float,
        off_hops: int,
        rw: float,
        reinit_hops: int,
    ) -> None:
        self.band = band
        self.on, self.off, self.off_hops = on, off, off_hops
        self.rw, self.reinit_hops = rw, reinit_hops
        self._locked = False
        self._below = 0
        self._run = 0
        self._rejects = 0
        self._f = 0.0
        self._p = 0.0

    def update(
        self,
        periods_s: NDArray[np.float64],
        clarity: NDArray[np.float64],
        rhythm: float,
        *,
        lockable: bool,
        startup: bool,
    ) -> tuple[float, float, bool]:
        """Rhythm detector with hysteresis and the Kalman fusion: (er, sd, locked).

        ``rhythm`` is the vector channel's clarity on the uniformly weighted AMDF;
        ``lockable`` is False when the split-window check fails (no new lock then).
        """
        lo, hi = self.band
        ok = np.isfinite(periods_s) & (clarity >= _MIN_CLARITY)
        z = 1.0 / periods_s[ok]  # not clipped to the band: docs/decisions/0006-er-estimator.md
        q = clarity[ok]
        rel_var = _MEAS_FLOOR**2 + (_MEAS_SCALE * (1.0 - q) / np.maximum(q, 1e-6)) ** 2
        w = 1.0 / rel_var
        r = z**2 * rel_var
        # Rhythm is judged on the vector channel: it pools the three axes, so a chance dip
        # of one noisy axis does not count as movement.
        score = rhythm if np.isfinite(periods_s[3]) else 0.0

        run = self._run
        self._run = run + 1 if score >= self.on and lockable else 0
        if self._locked:
            if score < self.off:
                self._below += 1
                if self._below >= self.off_hops:
                    self._locked = False
            else:
                self._below = 0
        elif score >= self.on and lockable and (startup or run >= _LOCK_RUN - 1):
            self._locked = True
            self._below = 0
            self._init_state(z, w, r, np.ones(z.size, dtype=bool), anchor=bool(ok[3]))
        if not self._locked:
            return 0.0, 0.0, False

        self._p += (self.rw * self._f) ** 2
        if z.size:
            mine = np.abs(z / self._f - 1.0) <= _GATE
            support = float(np.sum(w[mine]))
            others = ~mine
            other_support = 0.0
            vector_agrees = True
            if others.any():
                cluster = _best_cluster(z, w, others)
                other_support = float(np.sum(w[cluster]))
                # The vector channel, when measured, is z's last entry; see the module docstring.
                vector_agrees = not ok[3] or bool(cluster[-1])
            if other_support > support and vector_agrees:
                # The channels' consensus disagrees with the state: an octave error of the
                # state, or a change of cadence beyond the gate. Re-initialise if it persists.
                self._rejects += 1
                if self._rejects >= self.reinit_hops:
                    self._init_state(z, w, r, others, anchor=bool(ok[3]))
                    mine[:] = False
            else:
                self._rejects = 0
            for zj, rj in zip(z[mine].tolist(), r[mine].tolist(), strict=True):
                gain = self._p / (self._p + rj)
                self._f += gain * (zj - self._f)
                self._p *= 1.0 - gain
        return float(min(hi, max(lo, self._f))), math.sqrt(self._p), True

    def _init_state(
        self,
        z: NDArray[np.float64],
        w: NDArray[np.float64],
        r: NDArray[np.float64],
        allowed: NDArray[np.bool_],
        *,
        anchor: bool,
    ) -> None:
        """State at the weighted mean of a cluster of measurements among ``allowed``.

        With ``anchor`` (the vector channel is measured: z's last entry, and allowed),
        the cluster is the allowed measurements within ±10 % of the vector channel's;
        otherwise the best-supported cluster (:func:`_best_cluster`).
        """
        self._rejects = 0
        if not allowed.any():
            return
        if anchor and allowed[-1]:
            members = (np.abs(z / z[-1] - 1.0) <= _CLUSTER_TOL) & allowed
        else:
            members = _best_cluster(z, w, allowed)
        self._f = float(np.sum(w[members] * z[members]) / np.sum(w[members]))
        self._p = float(1.0 / np.sum(1.0 / r[members]))


def _best_cluster(
    z: NDArray[np.float64], w: NDArray[np.float64], allowed: NDArray[np.bool_]
) -> NDArray[np.bool_]:
    """Members of the best-supported cluster of channel frequencies among ``allowed``.

    Each allowed measurement ``z[j]`` gathers the weights ``w[k]`` of the allowed
    measurements within ±10 % of it; the members around the best-supported one are
    returned as a mask. A channel with an octave error (factor 2 or ½) is outvoted by the
    others unless it carries more of the clarity than they do together.
    """
    near = (np.abs(z[None, :] / z[:, None] - 1.0) <= _CLUSTER_TOL) & allowed[None, :]
    support = np.where(allowed, near.astype(np.float64) @ w, -1.0)
    return np.asarray(near[int(np.argmax(support))], dtype=bool)
