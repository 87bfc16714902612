"""The control tick's decisions, pure: which tick runs and what kind, the control-log row,
and whether a tick's cue goes out once its row's write is over.

In the style of :func:`cardiopace.science.safety.supervise`: each function takes a state
and inputs and returns a new state and a decision; the runner
(:class:`~cardiopace.runtime.session.runner.SessionRunner`) does the waiting and the I/O.

Tick k at t = 10 k logs the period (t - 10, t] just ended and, while the protocol lasts,
cues the next one: the phase at t is the phase about to run. It runs at its *due* time,
``DATA_LATENCY_S`` = 2 s after the period's end (once its last records are in) plus the
wall slack in session seconds on a sped-up clock.

Ticks keep to their schedule: a tick that would start more than the grace after its due
time (half a tick plus the wall slack, under a tick) or sooner than ``MIN_TICK_GAP_S`` =
4 s after the end of the one before (the loop was held up: a slow controller or store, a
stalled event loop) is *missed*, not replayed: it is logged with its period's measurements
and no cue (reason ``tick_missed``), and the next tick takes one rate-limited step.
Replayed, the missed ticks would take one step each, at once: ER_T would climb the band in
a fraction of a second. The protocol's last tick is never missed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

import numpy as np

from cardiopace.runtime.protocols import Phase, Protocol
from cardiopace.runtime.session.config import MIN_TICK_GAP_S, REST_WINDOW_S, finite_or_none
from cardiopace.science import safety as sf
from cardiopace.science.cues import Cue
from cardiopace.science.presets import TS

__all__ = [
    "CueRelease",
    "TickAction",
    "TickDecision",
    "TickInputs",
    "TickKind",
    "TickPlan",
    "TickState",
    "cue_release",
    "decide_tick",
    "rest_means",
    "tick_done",
    "tick_init",
    "tick_row",
]


class TickAction(StrEnum):
    """What the runner does on waking for a tick."""

    STOP = "stop"
    """The session was stopped: no more ticks."""
    LATE = "late"
    """Woken too late: wait for the (later) tick of the new state instead."""
    RUN = "run"
    """Run the tick (after logging the ticks missed before it)."""


class TickKind(StrEnum):
    """What a tick that runs does."""

    REST = "rest"
    """Logs HR; cues rest."""
    CONTROL = "control"
    """Asks the mode for ER_T, supervises it, logs and cues."""
    FINAL = "final"
    """The protocol's end: logs the last period, no cue."""


@dataclass(frozen=True, slots=True)
class TickPlan:
    """A session's tick schedule.

    Attributes
    ----------
    protocol : Protocol
    data_latency_s : float, s
        From a period's end to its tick (the wall slack included).
    grace_s : float, s
        How late a tick may start before it is missed.
    min_gap_s : float, s
        Least time from one tick's end to the next tick's start.
    """

    protocol: Protocol
    data_latency_s: float
    grace_s: float
    min_gap_s: float = MIN_TICK_GAP_S

    def due(self, k: int) -> float:
        """Session time at which tick ``k`` runs: its period's records are in by then."""
        return k * TS + self.data_latency_s

    @property
    def k_end(self) -> int:
        """The final tick: never missed."""
        return math.ceil(self.protocol.duration_s / TS - 1e-9)


@dataclass(frozen=True, slots=True)
class TickState:
    """Where the schedule stands.

    Attributes
    ----------
    plan : TickPlan
    k : int
        The tick to run next.
    expected : int
        The next tick of the schedule (ticks from it to ``k`` - 1 are missed).
    last_end : float, s
        Session time the last tick that ran ended (-inf: none yet).
    """

    plan: TickPlan
    k: int
    expected: int
    last_end: float = -math.inf

    @property
    def due(self) -> float:
        """Session time to wake for tick :attr:`k`."""
        return self.plan.due(self.k)


@dataclass(frozen=True, slots=True)
class TickInputs:
    """What the runner saw on waking: the session clock (s) and whether it was stopped."""

    now: float
    stopped: bool = False


@dataclass(frozen=True, slots=True)
class TickDecision:
    """What to do on waking.

    Attributes
    ----------
    action : TickAction
    k : int
        The tick (RUN).
    t : float, s
        Its period's end, 10 k.
    kind : TickKind or None
    phase : Phase or None
        The phase about to run (the last one for the final tick).
    left : float, s
        Seconds left in it.
    t_prof : float, s
        Profile time, t minus the rest.
    missed : range
        Ticks due before ``k`` that were not run: logged without a cue.
    """

    action: TickAction
    k: int = 0
    t: float = 0.0
    kind: TickKind | None = None
    phase: Phase | None = None
    left: float = 0.0
    t_prof: float = 0.0
    missed: range = field(default_factory=lambda: range(0))


def _keep_gap(state: TickState) -> TickState:
    """Skip the ticks that would start sooner than ``min_gap_s`` after the last one's end
    (a tick that overran must not be followed at once by the next)."""
    plan, k = state.plan, state.k
    while k < plan.k_end and plan.due(k) < state.last_end + plan.min_gap_s:
        k += 1
    return state if k == state.k else replace(state, k=k)


def tick_init(plan: TickPlan, t_start: float) -> TickState:
    """The schedule of a session that starts (or continues) at ``t_start`` (s): the first
    tick after it."""
    k = math.floor(t_start / TS + 1e-9) + 1
    return TickState(plan, k, k)


def decide_tick(state: TickState, inputs: TickInputs) -> tuple[TickState, TickDecision]:
    """What to do on waking for tick ``state.k``.

    Parameters
    ----------
    state : TickState
    inputs : TickInputs

    Returns
    -------
    state : TickState
        The same for RUN and STOP; for LATE, the first tick still in time.
    decision : TickDecision

    Notes
    -----
    Woken too late (the event loop was held up), the runner goes on to the first tick
    still in time, one step, rather than one step for each tick missed.
    """
    if inputs.stopped:
        return state, TickDecision(TickAction.STOP)
    plan, k = state.plan, state.k
    if k < plan.k_end and inputs.now - plan.due(k) > plan.grace_s:
        first_in_time = math.ceil((inputs.now - plan.grace_s - plan.data_latency_s) / TS)
        late = replace(state, k=min(plan.k_end, max(k + 1, first_in_time)))
        return _keep_gap(late), TickDecision(TickAction.LATE, k=late.k)
    proto = plan.protocol
    end = proto.duration_s
    t = k * TS
    _, phase, left = proto.phase_at(min(t, end - 1e-6))
    if t >= end - 1e-9:
        kind = TickKind.FINAL
    else:
        kind = TickKind.REST if phase.is_rest else TickKind.CONTROL
    decision = TickDecision(
        TickAction.RUN,
        k=k,
        t=t,
        kind=kind,
        phase=phase,
        left=left,
        t_prof=t - proto.rest_s,
        missed=range(state.expected, k),
    )
    return state, decision


def tick_done(state: TickState, now: float) -> TickState:
    """The schedule after tick ``state.k`` ran, ending at session time ``now`` (s)."""
    k = state.k + 1
    return _keep_gap(replace(state, k=k, expected=k, last_end=now))


@dataclass(frozen=True, slots=True)
class CueRelease:
    """What becomes of a control tick's cue once the wait for its row is over.

    Attributes
    ----------
    send : bool
        Send it (as advisory when ``undeliver``).
    undeliver : bool
        Mark its row not delivered.
    held_back : bool
        Not sent at all: its row is marked not sent, too.
    in_store : bool
        Its row is (or may be) in the store: mark it there too (not when fenced).
    """

    send: bool
    undeliver: bool
    held_back: bool
    in_store: bool


def cue_release(
    cue: sf.SupervisedCue,
    outcome: str | None,
    *,
    lease_lost: bool,
    before: sf.SafetyState,
    now: sf.SafetyState,
    only_if_stored: bool = False,
) -> CueRelease:
    """Whether a control tick's cue goes out, as things stand after the wait for its row.

    Parameters
    ----------
    cue : SupervisedCue
    outcome : str or None
        The row's write: "stored", "fenced", "failed", or None (still on its way).
    lease_lost : bool
        The session's lease is no longer held for sure (the fence failed).
    before, now : SafetyState
        The safety state the cue was made in, and the one now (the API ran meanwhile).
    only_if_stored : bool
        The session is being cancelled: the cue goes out only if its row is stored.

    Notes
    -----
    - The lease is no longer held for sure and the row is not known stored, or the row
      was dropped by the fence: not sent; the session's new owner cues.
    - ``only_if_stored`` and the row not stored: not sent.
    - The session was stopped meanwhile: not sent (the STOP went out already).
    - The loop was switched off meanwhile: sent as advisory.
    """
    fenced = outcome == "fenced" or (outcome != "stored" and lease_lost)
    stopped = now.stopped and not before.stopped
    loop_off = before.loop_on and not now.loop_on
    held_back = fenced or stopped or (only_if_stored and outcome != "stored")
    undeliver = cue.deliver_to_subject and cue.cue is not Cue.STOP and (held_back or loop_off)
    return CueRelease(
        send=not held_back, undeliver=undeliver, held_back=held_back, in_store=not fenced
    )


def tick_row(
    sid: int,
    k: int,
    t: float,
    phase: str,
    *,
    hr: float,
    resp: float,
    hr_rest: float | None,
    target: float | None = None,
    er: float = math.nan,
    cue: sf.SupervisedCue | None = None,
    vo2: float | None = None,
    vo2_target: float | None = None,
    prbs_bit: int | None = None,
    controller: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The control-log row of tick ``k`` (session ``sid``, period end ``t`` s).

    ``controller`` adds the controller's fields
    (:meth:`~cardiopace.runtime.session.slot.ControllerSlot.log_fields`).
    """
    row: dict[str, Any] = {
        "session_id": sid,
        "tick": k,
        "t": t,
        "phase": phase,
        "hr": finite_or_none(hr),
        "d_hr": finite_or_none(hr - hr_rest) if hr_rest is not None else None,
        "hr_target": target,
        "er_target": cue.er_target if cue else None,
        "er_est": finite_or_none(er),
        "resp_rate": finite_or_none(resp),
        "cue": cue.cue.value if cue else None,
        "delivered": (cue.deliver_to_subject or cue.cue is Cue.STOP) if cue else None,
        # stored before the cue goes out; set false if it is held back after all
        "sent": True if cue else None,
        "reason": cue.reason.value if cue else None,
        "vo2_est": finite_or_none(vo2),
        "vo2_target": vo2_target,
        "prbs_bit": prbs_bit,
    }
    if controller:
        row.update(controller)
    return row


def rest_means(
    hr_hist: Iterable[tuple[float, float]],
    resp_hist: Iterable[tuple[float, float]],
    t: float,
    rest_s: float,
) -> tuple[float | None, float | None]:
    """HR_rest (bpm) and RespR_rest (breaths/min): the means of the rest's last
    ``REST_WINDOW_S`` = 2 minutes, even when the first exercise tick (at ``t`` s) was
    missed; HR_rest needs 10 valid seconds (None: not measured).

    Parameters
    ----------
    hr_hist, resp_hist : iterable of (float, float)
        The 1-Hz HR and the respiratory rate, (session time s, value).
    t : float, s
        The first exercise tick.
    rest_s : float, s
        The rest phase's duration.
    """
    t_rest = min(t, rest_s)
    hr = [v for tt, v in hr_hist if t_rest - REST_WINDOW_S < tt <= t_rest and math.isfinite(v)]
    resp = [v for tt, v in resp_hist if t_rest - REST_WINDOW_S < tt <= t_rest]
    return (
        float(np.mean(hr)) if len(hr) >= 10 else None,
        float(np.mean(resp)) if resp else None,
    )
