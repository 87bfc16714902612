"""The controller slot of an HR session: the first design, the updates, the redesigns'
outcomes, and the rule that the last good controller stays in charge.

The first design (``controller.reset``: an H∞ synthesis for the H∞ controllers, after the
synthesis worker is ready) runs in a worker thread, waited for ``controller_deadline_s``
and a third of a tick at most. A design that fails is made again from a fresh controller
at the next tick; one that is late is left to finish and looked at again at each tick,
without waiting (a design that never returns keeps the alarm on for the session: a second
thread for the same design would only add to the load that made it late). Until then the
high alarm ``controller_unavailable`` is active and the supervisor cues MAINTAIN at the
band's lower edge (at the last ER_T in a resumed session). A design that came late goes
on from the cue held meanwhile (``continue_from``).

Each update runs in a worker thread with a wall-clock deadline (an H∞ redesign never
blocks the event loop); a late one leaves ER_T held and raises ``controller_late``. A
redesign the controller rejected (failed, timed out or unstable) raises
``design_rejected``: the controller keeps its last good design.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from cardiopace.runtime.design_worker import start_worker
from cardiopace.runtime.session.alarms import Alarms
from cardiopace.runtime.session.config import RunnerConfig, finite_or_none, wait_done
from cardiopace.science.controllers import ControlContext, Controller

__all__ = ["ControllerSlot", "warm_up"]

_log = logging.getLogger(__name__)


def warm_up(controller: str) -> bool:
    """True if the controller called ``controller`` designs with the H∞ synthesis worker."""
    return "hinf" in controller


def start_synthesis_worker() -> None:
    """Start the H∞ synthesis worker (about 1.2 s, its warm-up synthesis included)."""
    start_worker()


def _first_design(ctrl: Controller, ctx: ControlContext, warm: bool) -> None:
    """The first design, in a worker thread."""
    if warm:
        # a design does not wait for a synthesis worker that is (re)starting: after a
        # timed-out design killed it, the next attempt would fail the same way
        start_worker()
    ctrl.reset(ctx)


class ControllerSlot:
    """Who sets ER_T in an HR session (see the module docstring).

    Parameters
    ----------
    config : RunnerConfig
    alarms : Alarms
    factory : callable
        ``factory(name) -> Controller``.

    Attributes
    ----------
    controller : Controller or None
        The controller in charge; None until its first design succeeded.
    ctx : ControlContext or None
        What the first design is made with (set when control starts).
    """

    def __init__(
        self, config: RunnerConfig, alarms: Alarms, factory: Callable[[str], Controller]
    ) -> None:
        self.config = config
        self.alarms = alarms
        self.sid = config.session_id
        self._factory = factory
        self.controller: Controller | None = None
        self.ctx: ControlContext | None = None
        self._design: asyncio.Future[None] | None = None  # the first design, in flight
        self._design_ctrl: Controller | None = None
        self._design_er_start: float | None = None  # the er_start it was designed with
        self._attempts = 0
        self._pending_update: asyncio.Future[float] | None = None
        self._design_events = 0

    # -- the first design --------------------------------------------------------------

    async def ensure(
        self, t: float, held: float | None, band: tuple[float, float], wait_s: float
    ) -> bool:
        """Put a controller in charge if none is; True once one is.

        Parameters
        ----------
        t : float, s
            Session time of the tick.
        held : float or None, Hz
            The ER_T the supervisor holds (its rule 3); None: the band's lower edge.
        band : (float, float), Hz
        wait_s : float, s (wall)
            How long a new design is waited for.
        """
        if self.controller is not None:
            return True
        if held is None:
            hold = f"ER_T held at {band[0]:g} Hz (the band's lower edge), cue MAINTAIN"
        else:
            hold = f"ER_T held at {held:g} Hz (the last ER_T), cue MAINTAIN"
        fut = self._design
        wait: float | None = None  # a design in flight since an earlier tick: no new wait
        if fut is None:
            try:
                fut = self._start_design(held)
            except Exception as exc:
                return self._failed(exc, t, hold)
            wait = wait_s
        if not fut.done():
            if wait is not None:
                # its outcome is read from fut below; a timeout leaves it running
                await wait_done(fut, wait)
            if not fut.done():
                self.alarms.raise_(
                    "controller_unavailable",
                    "high",
                    f"no controller yet: its first design is still running; {hold} until "
                    "it answers",
                    t,
                )
                return False
        return self._take_design(fut, t, held, hold)

    def _start_design(self, held: float | None) -> asyncio.Future[None]:
        """Start a first design from a fresh controller, in a worker thread."""
        ctx = self.ctx
        assert ctx is not None
        self._attempts += 1
        # the controller starts from the cue in force (a resumed session's last, or the
        # hold after a first design that failed), which the supervisor limits its first
        # cue from
        ctx = replace(ctx, er_start=held)
        ctrl = self._factory(self.config.controller)
        self._design_ctrl = ctrl
        self._design_er_start = held
        warm = warm_up(self.config.controller)
        self._design = asyncio.ensure_future(asyncio.to_thread(_first_design, ctrl, ctx, warm))
        return self._design

    def _take_design(
        self, fut: asyncio.Future[None], t: float, held: float | None, hold: str
    ) -> bool:
        """Put the controller of a finished design in charge, or count it failed."""
        self._design = None
        err = fut.exception() if not fut.cancelled() else asyncio.CancelledError()
        if err is not None:
            return self._failed(err, t, hold)
        done = self._design_ctrl
        assert done is not None
        if held is not None and held != self._design_er_start:
            # a design that came late: the supervisor held a cue meanwhile, and the
            # controller goes on from it (a controller without continue_from is still
            # limited from it by the supervisor)
            go_on = getattr(done, "continue_from", None)
            if go_on is not None:
                try:
                    go_on(held)
                except Exception as exc:
                    self._design_ctrl = None
                    return self._failed(exc, t, hold)
        self.controller = done
        self._design_ctrl = None
        _log.info(
            "session %s: controller in charge (first design, attempt %d)",
            self.sid,
            self._attempts,
        )
        self.alarms.clear("controller_unavailable", "controller in charge", self.alarms.now())
        return True

    def _failed(self, exc: BaseException, t: float, hold: str) -> bool:
        """A first design that failed: ``controller_unavailable``; tried again next tick."""
        _log.error(
            "session %s: first controller design failed (attempt %d): %s: %s",
            self.sid,
            self._attempts,
            type(exc).__name__,
            exc,
            exc_info=exc if self._attempts == 1 else None,  # once is enough
        )
        self._design_ctrl = None
        self.alarms.raise_(
            "controller_unavailable",
            "high",
            f"no controller: its first design failed ({type(exc).__name__}: {exc}); "
            f"{hold}; tried again at every tick",
            t,
        )
        return False

    # -- updates -----------------------------------------------------------------------

    async def update(self, hr: float, er: float, t_prof: float) -> float | None:
        """The controller's ER_T (Hz) for HR (bpm, NaN when unusable) and ER_est (Hz) at
        profile time ``t_prof`` (s); None when it is late, still busy or failed."""
        ctrl = self.controller
        assert ctrl is not None
        if self._pending_update is not None and not self._pending_update.done():
            self.alarms.raise_(
                "controller_late", "medium", "controller still busy: ER_T held", t_prof
            )
            return None
        fut: asyncio.Future[float] = asyncio.ensure_future(
            asyncio.to_thread(ctrl.update, hr, er, t_prof)
        )
        self._pending_update = fut
        deadline = self.config.controller_deadline_s
        if not await wait_done(fut, deadline):
            self.alarms.raise_(
                "controller_late",
                "medium",
                f"controller gave no ER_T within {deadline:g} s: held",
                self.alarms.now(),
            )
            return None
        try:
            u = fut.result()
        except Exception as exc:
            _log.exception("session %s controller failed", self.sid)
            self.alarms.raise_("controller_error", "medium", f"controller failed: {exc}", t_prof)
            return None
        self.alarms.clear("controller_late", "controller answering again", self.alarms.now())
        return float(u)

    def tell(self, asked: float | None, cued: float | None) -> None:
        """Give the controller the ER_T the rules cued when they changed its answer (a
        hold, the ceiling, the rate limit), so that it remembers what the subject was
        asked to do and does not wind up. Only after an update that answered: one still
        running in its thread must not be raced."""
        tell = getattr(self.controller, "applied", None)
        if tell is None or asked is None or cued is None or cued == asked:
            return
        if self._pending_update is None or not self._pending_update.done():
            return
        try:
            tell(float(cued))
        except Exception:  # the cue is decided already; a controller's bug must not stop ticks
            _log.exception("session %s: controller.applied failed", self.sid)

    # -- redesigns ---------------------------------------------------------------------

    def check_designs(self, t: float) -> None:
        """``design_rejected`` for each redesign rejected since the last look (the last
        good controller is kept)."""
        events = getattr(self.controller, "events", None)
        if not events:
            return
        new = events[self._design_events :]
        self._design_events = len(events)
        for ev in new:
            if not getattr(ev, "accepted", True):
                self.alarms.raise_(
                    "design_rejected",
                    "low",
                    f"redesign rejected, last good controller kept: {ev.reason}",
                    t,
                    once=False,
                )

    @property
    def rejected_designs(self) -> int:
        """Redesigns the controller rejected."""
        return int(getattr(self.controller, "rejected_designs", 0) or 0)

    def log_fields(self, t_prof: float) -> dict[str, Any]:
        """The controller's part of a control-log row at profile time ``t_prof`` (s): its
        model, the RLS covariance's diagonal, and the design accepted at this tick."""
        ctrl = self.controller
        row: dict[str, Any] = {}
        theta = getattr(ctrl, "theta", None) if ctrl is not None else None
        if theta is not None:
            row.update(
                zip(
                    ("a1", "a2", "b1", "b2"), (finite_or_none(float(x)) for x in theta), strict=True
                )
            )
        p = getattr(getattr(ctrl, "rls", None), "p", None)
        if p is not None:
            d = np.diag(np.asarray(p, dtype=np.float64))
            if d.size == 4:
                row.update(
                    zip(
                        ("p11", "p22", "p33", "p44"),
                        (finite_or_none(x) for x in d.tolist()),
                        strict=True,
                    )
                )
        events = getattr(ctrl, "events", None)
        design = getattr(ctrl, "design", None)
        if events and design is not None:
            last = events[-1]
            if last.accepted and abs(last.t - t_prof) < 1e-6:
                row["controller_num"] = [float(x) for x in np.ravel(design.num)]
                row["controller_den"] = [float(x) for x in np.ravel(design.den)]
                row["gamma"] = finite_or_none(float(design.gamma))
        return row
