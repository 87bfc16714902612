"""The H∞ HR controllers: the fixed mean-model design and the thesis's adaptive one.

Both run their law in the polynomial form with saturated past outputs of
:class:`~cardiopace.science.controllers.LinearController`, which also does the bumpless
transfer to a new design. The designs go through :func:`~cardiopace.science.hinf.design_hinf`
and the :class:`~cardiopace.science.hinf.DesignExecutor` their builder injects (the
service's warm worker process, with a deadline); without one they run in this process.

References
----------
Thesis, section "Indirect Adaptive H∞ Controller" and section "Adaptive H∞ Control Design
for Unknown Type of Exercise" (the schedule: first design at N = 3, then every 12
samples; RLS on ER_est and HR_meas every sample).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cardiopace.science.controllers import (
    ControlContext,
    LinearController,
    PolyLaw,
    ReferenceFilter,
)
from cardiopace.science.errors import DesignError, InvalidInputError
from cardiopace.science.hinf import DesignExecutor, design_hinf, design_model_problem
from cardiopace.science.hinf_loop import HinfDesign, is_stable_on
from cardiopace.science.rls import RlsConfig, RlsState, hr_regressor, rls_init, rls_update

__all__ = ["AdaptiveHinfController", "DesignEvent", "DesignFn", "FixedHinfController"]


def _law_from_design(d: HinfDesign) -> PolyLaw:
    """The polynomial law ``den u = num e`` of a design."""
    return PolyLaw(np.asarray(d.num, dtype=np.float64), np.asarray(d.den, dtype=np.float64))


class FixedHinfController(LinearController):
    """The mean-model mixed-sensitivity H∞ design, never redesigned.

    Parameters
    ----------
    design : HinfDesign, optional
        The design to use (None: designed on the context's ``theta0`` at reset).
    deadline_s : float, s
        The design's deadline, handed to ``executor``.
    reference : ReferenceFilter, optional
        The two-degree-of-freedom form (see :class:`AdaptiveHinfController`).
    executor : DesignExecutor, optional
        Runs the design (:func:`~cardiopace.science.hinf.design_hinf`); started (blocking)
        before it, so that no deadline pays a worker's start-up. None: in this process.
    """

    name = "fixed-hinf"

    def __init__(
        self,
        design: HinfDesign | None = None,
        *,
        deadline_s: float = 5.0,
        reference: ReferenceFilter | None = None,
        executor: DesignExecutor | None = None,
    ) -> None:
        super().__init__()
        self._design = design
        self._deadline = deadline_s
        self.reference = reference
        self._executor = executor

    def reset(self, context: ControlContext) -> None:
        self._ctx = context
        if self._design is None or self._design.theta != tuple(context.theta0):
            if self._executor is not None:
                self._executor.start()
            self._design = design_hinf(
                context.theta0, ts=context.ts, deadline_s=self._deadline, executor=self._executor
            )
        self._start(_law_from_design(self._design))
        if self.reference is not None:
            self.reference.reset()

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        return self._apply(hr_meas, t)


@dataclass(frozen=True, slots=True)
class DesignEvent:
    """A redesign attempt of the adaptive controller.

    Attributes
    ----------
    tick : int
        Index of the control tick (0 at the profile start, ``t = tick ts``).
    t : float, s
    theta : tuple of 4 float
        Model the design was made on.
    accepted : bool
    reason : str
        Empty when accepted; else why it was rejected.
    gamma : float
        NaN when rejected.
    """

    tick: int
    t: float
    theta: tuple[float, float, float, float]
    accepted: bool
    reason: str
    gamma: float


DesignFn = Callable[[tuple[float, float, float, float], float, float], HinfDesign]


class AdaptiveHinfController(LinearController):
    """The thesis's indirect adaptive mixed-sensitivity H∞ controller.

    RLS (Kalman filter, thesis initialisation) on ΔHR_meas and ER_est every tick; the
    first design from the mean model at reset, a redesign on the current estimate at tick
    ``first`` (3: t = 30 s, after three RLS updates) and then every ``every`` (12) ticks
    (t = 150, 270, ... s). A due redesign waits while the estimate is not a model the
    design can be made for (unstable, or a static gain <= 0): it is made at the first
    tick the estimate allows, and the wait is recorded in ``postponed``; no design is
    attempted on such an estimate. A redesign that raises (anything, not only a
    DesignError), times out (``deadline_s``), or is not stable on the current estimate is
    rejected and counted:
    the last good controller stays in charge. A new design takes over bumplessly.

    Parameters
    ----------
    first, every : int
        Schedule (ticks).
    deadline_s : float, s
        Per-design deadline.
    rls_config : RlsConfig, optional
    design_fn : callable, optional
        ``design_fn(theta, ts, deadline_s) -> HinfDesign``; tests inject failing ones.
        None: :func:`~cardiopace.science.hinf.design_hinf` through ``executor``.
    executor : DesignExecutor, optional
        Runs the designs of the default ``design_fn`` under ``deadline_s``; started
        (blocking) at reset, where a session's start-up belongs. None: in this process,
        without a deadline.
    reference : ReferenceFilter, optional
        The two-degree-of-freedom form: the law sees the prefiltered HR_T (None: the
        thesis's one-degree-of-freedom form, ``e = HR_T - HR_meas``).
    name : str, optional
        The name reported (default ``"adaptive-hinf"``).
    """

    name = "adaptive-hinf"

    def __init__(
        self,
        *,
        first: int = 3,
        every: int = 12,
        deadline_s: float = 2.0,
        rls_config: RlsConfig | None = None,
        design_fn: DesignFn | None = None,
        reference: ReferenceFilter | None = None,
        name: str | None = None,
        executor: DesignExecutor | None = None,
    ) -> None:
        super().__init__()
        self.reference = reference
        if name is not None:
            self.name = name
        if first < 1 or every < 1:
            raise InvalidInputError(f"first and every must be >= 1, got {first}, {every}")
        self.first, self.every = first, every
        self.deadline_s = deadline_s
        self.rls_config = rls_config
        self._executor = executor if design_fn is None else None
        self._design_fn: DesignFn = design_fn or self._design_through_executor
        self.rls: RlsState = rls_init()
        self.events: list[DesignEvent] = []
        self.design: HinfDesign | None = None
        self._tick = 0
        self._y_hist = [0.0, 0.0]
        self._u_hist = [0.0, 0.0]
        self._known = 2  # past samples of the regressor known (see reset)
        self._waiting = False
        self._due_tick = -1
        self._postponed: list[tuple[int, str]] = []

    def _design_through_executor(
        self, theta: tuple[float, float, float, float], ts: float, deadline: float
    ) -> HinfDesign:
        """The default design function: :func:`design_hinf` through the executor."""
        return design_hinf(theta, ts=ts, deadline_s=deadline, executor=self._executor)

    @property
    def rejected_designs(self) -> int:
        """Redesigns rejected so far."""
        return sum(1 for ev in self.events if not ev.accepted)

    @property
    def theta(self) -> tuple[float, float, float, float]:
        """Current RLS estimate ``(a1, a2, b1, b2)``."""
        th = self.rls.theta
        return float(th[0]), float(th[1]), float(th[2]), float(th[3])

    def reset(self, context: ControlContext) -> None:
        self._ctx = context
        self.rls = rls_init(context.theta0)
        self.events = []
        self._tick = 0
        self._y_hist = [0.0, 0.0]
        self._u_hist = [0.0, 0.0]
        # past samples of the regressor known: from rest both are (ER = 0, HR = HR_rest);
        # a controller that continues (continue_from) knows none until it measured two
        self._known = 2
        self._waiting = False
        self._due_tick = -1
        self._postponed = []
        if self._executor is not None:
            self._executor.start()
        self.design = self._design_fn(context.theta0, context.ts, self.deadline_s)
        self._start(_law_from_design(self.design))
        if self.reference is not None:
            self.reference.reset()

    def continue_from(self, er_target: float) -> None:
        """As :meth:`LinearController.continue_from`; and the RLS regressor's past is not
        known: the model is updated from the third update on, once two samples of the
        new run fill it. The redesign schedule counts from the first update, so the
        first redesign (``first`` = 3 ticks) is made on two updates of the model."""
        super().continue_from(er_target)
        self._known = 0

    def _due(self) -> bool:
        # tick k is at t = k ts: the first design at k = first (N = 3: t = 30 s, the
        # thesis's "N % delay == 0"), then every `every` ticks (t = 150, 270, ... s)
        k = self._tick
        due = k == self.first or (k > self.first and (k - self.first) % self.every == 0)
        if due:
            self._due_tick = k
        return due

    @property
    def postponed_designs(self) -> int:
        """Due redesigns that had to wait for a designable estimate (see ``postponed``)."""
        return len(self._postponed)

    @property
    def postponed(self) -> list[tuple[int, str]]:
        """``(tick it was due, why the estimate could not be designed for)`` of each
        redesign that waited; it was made at the first tick the estimate allowed, or
        dropped for the next one due."""
        return list(self._postponed)

    def _try_redesign(self, hr_meas: float, t: float) -> None:
        theta = self.theta
        try:
            d = self._design_fn(theta, self.context.ts, self.deadline_s)
            if not is_stable_on(d, theta):
                raise DesignError("the design is not stable on the current estimate")
            law = _law_from_design(d)
        except Exception as exc:  # any failure of a design is a rejection
            # a design function that fails in a way nobody foresaw must not take the cue
            # down with it: the last good law stays in charge, as for a DesignError
            why = str(exc) if isinstance(exc, DesignError) else f"{type(exc).__name__}: {exc}"
            self.events.append(DesignEvent(self._tick, t, theta, False, why, math.nan))
            return
        self._switch_law(law, hr_meas, t)
        self.design = d
        self.events.append(DesignEvent(self._tick, t, theta, True, "", float(d.gamma)))

    def update(self, hr_meas: float, er_est: float, t: float) -> float:
        ctx = self.context
        if math.isfinite(hr_meas) and math.isfinite(er_est):
            # er_est at tick k is the cadence performed over the last period, u[k-1]
            self._u_hist = [er_est, self._u_hist[0]]
            y = hr_meas - ctx.hr_rest
            if self._known >= 2:
                phi = hr_regressor(
                    (self._y_hist[0], self._y_hist[1]), (self._u_hist[0], self._u_hist[1])
                )
                self.rls = rls_update(self.rls, phi, y, self.rls_config).state
            self._y_hist = [y, self._y_hist[0]]
            self._known = min(self._known + 1, 2)
        if self._due():
            self._waiting = True
        if self._waiting:
            # a due redesign waits for an estimate it can be made for: a stable model with
            # a positive gain (from three samples, RLS can still be far from one)
            why = design_model_problem(self.theta)
            if why is None:
                self._waiting = False
                self._try_redesign(hr_meas, t)
            elif not self._postponed or self._postponed[-1][0] != self._due_tick:
                self._postponed.append((self._due_tick, why))
        self._tick += 1
        return self._apply(hr_meas, t)
