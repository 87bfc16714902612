"""Who sets ER_T, by the protocol's mode (:class:`~cardiopace.runtime.protocols.ProtocolMode`).

- ``hr``: the HR controller (:class:`HrMode`, through the controller slot);
- ``prbs``: the PRBS bit's level, open loop (:class:`PrbsMode`);
- ``vo2-sbf``: the self-biofeedback rule (:class:`SbfMode`);
- ``vo2-control``: the model-based VO2 controller (:class:`Vo2ControlMode`).

Every ER_T goes through the same safety supervisor (band, rate limit, HR ceiling, stale
data); the strategies differ in what they ask it for and in what a tick logs.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import ClassVar

from cardiopace.runtime.protocols import Phase, ProtocolMode
from cardiopace.runtime.session.alarms import Alarms
from cardiopace.runtime.session.config import MAX_FALL_HZ, MAX_STEP_HZ, RunnerConfig
from cardiopace.runtime.session.slot import ControllerSlot
from cardiopace.runtime.session.vo2 import Vo2Branch
from cardiopace.science.controllers import ControlContext
from cardiopace.science.presets import TS
from cardiopace.science.vo2 import vo2_inputs
from cardiopace.science.vo2_control import (
    SbfController,
    Vo2ControlContext,
    Vo2ModelController,
)

__all__ = [
    "ControlInputs",
    "HrMode",
    "ModeEnv",
    "ModeStrategy",
    "PrbsMode",
    "SbfMode",
    "Vo2ControlMode",
    "make_mode",
]

_log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ModeEnv:
    """What a mode's strategy works with.

    Attributes
    ----------
    config : RunnerConfig
    band : (float, float), Hz
    alarms : Alarms
    slot : ControllerSlot
    vo2 : Vo2Branch
    """

    config: RunnerConfig
    band: tuple[float, float]
    alarms: Alarms
    slot: ControllerSlot
    vo2: Vo2Branch


@dataclass(frozen=True, slots=True)
class ControlInputs:
    """What a control tick hands its mode.

    Attributes
    ----------
    t, t_prof : float, s
        Session time; profile time (since the end of rest).
    phase : Phase
        The phase about to run.
    hr : float, bpm
        The period's 10-s HR mean (NaN when missing).
    hr_usable : bool
        The safety rules take HR as usable, and the mean is there.
    er : float, Hz
        The period's ER_est (NaN when missing).
    resp : float, breaths/min
    vo2 : float or None, ml/min/kg
    held : float or None, Hz
        The ER_T the supervisor holds (None: none cued yet).
    design_wait_s : float, s (wall)
        How long a new first design is waited for.
    """

    t: float
    t_prof: float
    phase: Phase
    hr: float
    hr_usable: bool
    er: float
    resp: float
    vo2: float | None
    held: float | None
    design_wait_s: float


class ModeStrategy:
    """A mode's strategy: what it asks the supervisor for, and what its ticks log."""

    mode: ClassVar[ProtocolMode]
    max_fall_hz: ClassVar[float | None] = None
    """ER_T's largest fall per tick, Hz (None: the rise's, :data:`MAX_STEP_HZ`)."""

    def __init__(self, env: ModeEnv) -> None:
        self.env = env
        self.protocol = env.config.protocol

    def start(self, t: float, *, hr_rest: float | None, er_start: float | None) -> None:
        """Control starts at session time ``t`` (the first exercise tick)."""

    async def decide(self, x: ControlInputs) -> tuple[float | None, bool]:
        """``(ER_T asked for, Hz, or None: hold; whether control is available)``."""
        raise NotImplementedError

    def tell(self, asked: float | None, cued: float | None) -> None:
        """The supervisor cued ``cued`` where ``asked`` was asked for."""

    def period_target(self, t_prof: float) -> float | None:
        """HR_T of the period (t - 10, t] a tick logs (bpm; None outside ``hr``)."""
        return None

    def period_vo2_target(self, t_prof: float) -> float | None:
        """VO2_T of the period (t - 10, t] a tick logs (None outside the VO2 modes)."""
        if t_prof - TS < -1e-9:
            return None
        return self.protocol.vo2_target(t_prof - TS)

    def prbs_bit_logged(self, t_prof: float) -> int | None:
        """The PRBS bit of the period (t - 10, t] a tick logs (None outside ``prbs``)."""
        return None

    def cue_bit(self, phase: Phase) -> int | None:
        """The PRBS bit a cue shows (None outside ``prbs``)."""
        return None


class HrMode(ModeStrategy):
    """The HR controller sets ER_T.

    ER_T may fall by :data:`MAX_FALL_HZ` in one tick (30 steps, revolutions or strokes per
    minute: about half the walking and cycling band, more than the whole rowing band): a
    fall limited to :data:`MAX_STEP_HZ` held the cadence up while HR overshot
    (docs/measured.md, "The service's rate limit, made one-sided"). It is not the band's
    width: from the top, one tick may not cue the subject nearly to a halt (abrupt
    stopping is what a cool-down avoids). The VO2 and PRBS modes keep the symmetric limit:
    their cadence targets were not measured so (the SBF rule's target can start below the
    cadence the subject already has, and a free fall would cue SLOW DOWN while VO2 is
    below its target).
    """

    mode = ProtocolMode.HR
    max_fall_hz = MAX_FALL_HZ

    def start(self, t: float, *, hr_rest: float | None, er_start: float | None) -> None:
        """The first design's context; the first control tick makes the design."""
        self.env.slot.ctx = ControlContext(
            band=self.env.band,
            hr_rest=hr_rest or 70.0,
            ts=TS,
            target=self.protocol.profile.target,
            max_step_hz=MAX_STEP_HZ,
            max_fall_hz=self.max_fall_hz,  # as the supervisor's
            theta0=self.env.config.theta0,
        )

    async def decide(self, x: ControlInputs) -> tuple[float | None, bool]:
        """The controller's answer, once a controller is in charge."""
        slot = self.env.slot
        if not await slot.ensure(x.t, x.held, self.env.band, x.design_wait_s):
            return None, False
        return await slot.update(x.hr if x.hr_usable else math.nan, x.er, x.t_prof), True

    def tell(self, asked: float | None, cued: float | None) -> None:
        """See :meth:`ControllerSlot.tell`."""
        self.env.slot.tell(asked, cued)

    def period_target(self, t_prof: float) -> float | None:
        """HR_T of the period (None for the rest's last)."""
        if t_prof - TS < -1e-9:
            return None
        return self.protocol.profile.target(t_prof - TS)


class PrbsMode(ModeStrategy):
    """Open loop: ER_T is the PRBS bit's level."""

    mode = ProtocolMode.PRBS

    async def decide(self, x: ControlInputs) -> tuple[float | None, bool]:
        """The bit's level."""
        return x.phase.er_hz, True

    def prbs_bit_logged(self, t_prof: float) -> int | None:
        """The bit of the period (None for the rest's last)."""
        proto = self.protocol
        if t_prof - TS < -1e-9:
            return None
        _, phase, _ = proto.phase_at(proto.rest_s + t_prof - TS)
        return phase.bit

    def cue_bit(self, phase: Phase) -> int | None:
        """The bit of the phase about to run."""
        return phase.bit


class _Vo2Mode(ModeStrategy):
    """A VO2 controller sets ER_T from VO2_est; without one, ER_T is the band's midpoint."""

    def __init__(self, env: ModeEnv) -> None:
        super().__init__(env)
        self.controller: SbfController | Vo2ModelController | None = None

    def _make(self) -> SbfController | Vo2ModelController:
        raise NotImplementedError

    def _unavailable(self, why: str, t: float) -> None:
        self.env.alarms.raise_(
            "vo2_unavailable",
            "high",
            f"{why}: the VO2 protocol holds ER_T at the band's midpoint",
            t,
        )

    def start(self, t: float, *, hr_rest: float | None, er_start: float | None) -> None:
        """The VO2 controller, if the session has a VO2 estimate."""
        vo2 = self.env.vo2
        if vo2.estimator is None or vo2.baseline is None:
            self._unavailable("no VO2 estimate for this exercise or subject", t)
            return
        ctl = self._make()
        try:
            ctl.reset(
                Vo2ControlContext(
                    band=self.env.band,
                    ts=TS,
                    target=self._target,
                    max_step_hz=MAX_STEP_HZ,
                    model=vo2.estimator.model,
                    baseline=vo2.baseline,
                    # a resumed session's last cue: the controller goes on from it
                    er_start=er_start,
                )
            )
        except Exception as exc:
            # the session goes on, as without a VO2 estimate: ER_T at the midpoint
            _log.exception("session %s: the VO2 controller could not start", self.env.slot.sid)
            self._unavailable(f"the VO2 controller could not start ({exc})", t)
            return
        self.controller = ctl

    def _target(self, t_prof: float) -> float:
        v = self.protocol.vo2_target(t_prof)
        return float(v) if v is not None else math.nan

    async def decide(self, x: ControlInputs) -> tuple[float | None, bool]:
        """The VO2 controller's answer (None: the supervisor holds the last ER_T)."""
        ctl = self.controller
        if ctl is None:
            lo, hi = self.env.band
            return 0.5 * (lo + hi), True
        base = self.env.vo2.baseline
        if x.vo2 is None or base is None:
            return None, True
        try:
            inputs = vo2_inputs(base, hr=x.hr, er_hz=x.er, resp=x.resp)
            return float(ctl.update(x.vo2, x.er, x.t_prof, inputs=inputs)), True
        except Exception as exc:
            _log.exception("session %s VO2 controller failed", self.env.slot.sid)
            self.env.alarms.raise_(
                "controller_error", "medium", f"VO2 controller failed: {exc}", x.t_prof
            )
            return None, True

    def tell(self, asked: float | None, cued: float | None) -> None:
        """As :meth:`ControllerSlot.tell`, for the VO2 controller (it runs on the event
        loop: nothing to race)."""
        ctl = self.controller
        if ctl is None or asked is None or cued is None or cued == asked:
            return
        try:
            ctl.applied(float(cued))
        except Exception:  # the cue is decided already; a controller's bug must not stop ticks
            _log.exception("session %s: the VO2 controller's applied failed", self.env.slot.sid)


class SbfMode(_Vo2Mode):
    """The thesis's self-biofeedback rule."""

    mode = ProtocolMode.VO2_SBF

    def _make(self) -> SbfController | Vo2ModelController:
        return SbfController()


class Vo2ControlMode(_Vo2Mode):
    """The model-based VO2 controller."""

    mode = ProtocolMode.VO2_CONTROL

    def _make(self) -> SbfController | Vo2ModelController:
        return Vo2ModelController()


_STRATEGIES: dict[ProtocolMode, type[ModeStrategy]] = {
    ProtocolMode.HR: HrMode,
    ProtocolMode.PRBS: PrbsMode,
    ProtocolMode.VO2_SBF: SbfMode,
    ProtocolMode.VO2_CONTROL: Vo2ControlMode,
}


def make_mode(env: ModeEnv) -> ModeStrategy:
    """The strategy of the session's protocol's mode."""
    return _STRATEGIES[env.config.protocol.mode](env)


def max_fall_hz(mode: ProtocolMode) -> float | None:
    """ER_T's largest fall per tick in ``mode``, Hz (None: the rise's)."""
    return _STRATEGIES[mode].max_fall_hz
