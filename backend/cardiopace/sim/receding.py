"""Receding-horizon control that knows the switch model: the benchmark's references, recomputed.

docs/thesis.md ("The switch-model benchmark") scores the controllers against two
references. The *floor* (:mod:`cardiopace.sim.oracle`) knows the plant and the whole
profile. The *causal reference* is "receding-horizon control (30-sample horizon) that
knows the plant exactly but not the future targets". This module is that controller, in
both forms, so that the causal reference can be recomputed and the gap between the
learned controllers and the floor split into what the plant is worth and what the
profile's future is worth:

- causal (``preview=False``): every target of the horizon is HR_T now, at ``t``;
- preview (``preview=True``): the target of the HR at ``t + (j + 1) ts`` is
  HR_T(t + (j + 1) ts), as the preview MPC reads it (:mod:`cardiopace.science.mpc`).

At tick ``k`` it holds the ERs performed so far, ``u[0 .. k-1]``, as the ERs it cued: it
assumes that the subject performs every cue exactly (the benchmark's clean variant, the
only one the bench runs it on) and reads neither the measured HR nor the cadence
estimate; with the plant known and noise-free, the HR is what the ERs make it. It
chooses ``u[k .. k+H-1]`` minimising the squared error of the HR at the end of each of
those periods against the horizon's targets, and applies ``u[k]`` (receding horizon).

The cost is the floor's, and so is the search: the windowed local search of
:func:`cardiopace.sim.floor_search.window_search` (coordinate sweeps that may change the switch
model's row, alternated with the exact QP of a fixed row sequence). It starts from the
last plan shifted by one tick and from a constant ER inside each row's interval, and keeps
the best. Under a rate limit (``context.max_step_hz``) the plan keeps to it from the last
cue, as the floor search does (the first cue after rest is free). The plan is a heuristic
optimum, as the floor is: a value it gives is an upper bound on the true receding-horizon
optimum.

It knows the plant, so, like the oracle, it is for the benchmark only and must never drive
a person. Written here because no library optimises over a switched model's row sequence;
the search is the oracle's (see that module for its references).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from cardiopace.science.controllers import ControlContext, clamp_to_band
from cardiopace.science.errors import InvalidInputError
from cardiopace.sim.floor_problem import FloorProblem
from cardiopace.sim.floor_search import window_search
from cardiopace.sim.subjects import SwitchModelPlant

__all__ = ["KnownPlantRecedingController"]


class KnownPlantRecedingController:
    """Receding-horizon control on the known switch model (see the module docstring).

    Parameters
    ----------
    plant : SwitchModelPlant
        The plant it knows (its rows and thresholds; its state is not read).
    horizon : int
        Ticks planned at each tick, >= 1 (the causal reference of docs/thesis.md uses 30).
    preview : bool
        Read the profile's upcoming targets (else HR_T now is held over the horizon).
    max_rounds : int
        Rounds of the local search per start and tick.
    first_er : float, optional, Hz
        Cue this ER at the first tick instead of planning it (inside the band), and plan
        every later one: what the plant is worth to a controller that knows it only from
        its second cue on, as one that learns it in the session can at best.
    """

    def __init__(
        self,
        plant: SwitchModelPlant,
        *,
        horizon: int = 30,
        preview: bool = True,
        max_rounds: int = 50,
        first_er: float | None = None,
    ) -> None:
        if not isinstance(plant, SwitchModelPlant):
            raise InvalidInputError(
                f"plant must be a SwitchModelPlant (its rows are planned on), got {plant!r}"
            )
        if not (isinstance(horizon, int) and horizon >= 1):
            raise InvalidInputError(f"horizon must be an int >= 1, got {horizon!r}")
        if not (isinstance(max_rounds, int) and max_rounds >= 1):
            raise InvalidInputError(f"max_rounds must be an int >= 1, got {max_rounds!r}")
        self.rows = plant.theta_rows.copy()
        self.switch_lo = plant.switch_lo
        self.switch_hi = plant.switch_hi
        self.ts = plant.ts
        self.horizon = horizon
        self.preview = preview
        self.max_rounds = max_rounds
        if first_er is not None and not (math.isfinite(first_er) and first_er > 0):
            raise InvalidInputError(f"first_er must be a finite ER > 0 Hz, got {first_er!r}")
        self.first_er = first_er
        base = "oracle-rh" if preview else "oracle-rh-causal"
        self.name = base if first_er is None else f"{base}-first-{first_er:g}"
        self._ctx: ControlContext | None = None
        self._u: list[float] = []
        self._plan: NDArray[np.float64] | None = None

    def reset(self, context: ControlContext) -> None:
        """Start a profile; ``context.target`` (the profile) is required."""
        context.hr_target(0.0)  # raises a clear error without a profile
        if not math.isclose(context.ts, self.ts, rel_tol=1e-9):
            raise InvalidInputError(
                f"{self.name}: the plant's rows are at Ts = {self.ts} s, the loop runs at "
                f"{context.ts} s"
            )
        lo_b, hi_b = context.band
        if self.first_er is not None and not (lo_b <= self.first_er <= hi_b):
            raise InvalidInputError(
                f"first_er {self.first_er} Hz is outside the band [{lo_b}, {hi_b}] Hz"
            )
        self._ctx = context
        self._u = []
        self._plan = None

    def _targets(self, k: int) -> NDArray[np.float64]:
        """ΔHR targets of the HRs after ticks ``0 .. k + H - 1``: the past ones (a
        constant of the cost) and the horizon's, as this form knows them."""
        ctx = self._ctx
        assert ctx is not None
        ts = ctx.ts
        past = [ctx.hr_target((i + 1) * ts) for i in range(k)]
        if self.preview:
            ahead = [ctx.hr_target((k + 1 + j) * ts) for j in range(self.horizon)]
        else:
            ahead = [ctx.hr_target(k * ts)] * self.horizon
        return np.asarray(past + ahead, dtype=np.float64) - ctx.hr_rest

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        """ER_T for the tick at ``t`` (s from the profile start), inside the band."""
        ctx = self._ctx
        if ctx is None:
            raise InvalidInputError(f"{self.name}: call reset(context) before update()")
        k = round(t / ctx.ts)
        if k != len(self._u) or abs(t - k * ctx.ts) > 1e-6:
            raise InvalidInputError(
                f"{self.name}: ticks must come in order, expected t = {len(self._u) * ctx.ts} s,"
                f" got {t} s"
            )
        if k == 0 and self.first_er is not None:
            self._u.append(self.first_er)
            return self.first_er
        problem = FloorProblem(
            self.rows,
            self.switch_lo,
            self.switch_hi,
            ctx.band,
            self._targets(k),
            ctx.hr_rest,
            max_step=ctx.max_step_hz,
        )
        past = np.asarray(self._u[:k], dtype=np.float64)
        end = k + self.horizon
        iv = problem.intervals()
        starts = [np.full(self.horizon, 0.5 * (a + b)) for a, b in iv if a <= b]
        if self._plan is not None:
            starts.insert(0, np.r_[self._plan[1:], self._plan[-1]])
        best: NDArray[np.float64] | None = None
        best_cost = math.inf
        for start in starts:
            # the past, its own cues, keeps to the band and the limit: the projection moves
            # only the start's ERs, into the limit from the last cue
            u, cost = window_search(
                problem, problem.project(np.r_[past, start]), (k, end), max_rounds=self.max_rounds
            )
            if cost < best_cost:
                best, best_cost = u, cost
        assert best is not None
        self._plan = best[k:end].copy()
        # feasible by construction; the clamp only guards the band and the limit
        er = clamp_to_band(float(best[k]), ctx.band, self._u[-1] if k else None, ctx.max_step_hz)
        self._u.append(er)
        return er

    def applied(self, er_target: float) -> None:
        """The ER_T actually cued after the last update (the safety rules may change it):
        it is the performed ER the next plans start from."""
        if self._u and self._ctx is not None and math.isfinite(er_target):
            lo_b, hi_b = self._ctx.band
            self._u[-1] = min(max(float(er_target), lo_b), hi_b)
