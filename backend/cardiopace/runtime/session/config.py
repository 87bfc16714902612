"""What a session runner is given (:class:`RunnerConfig`, :class:`SubjectInfo`), its
timing constants, and the bounded wait it uses for futures (:func:`wait_done`)."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field
from typing import Any

from cardiopace.runtime.protocols import Protocol
from cardiopace.science.hammerstein import HammersteinModel
from cardiopace.science.presets import MEAN_MODEL, TS
from cardiopace.science.safety_types import MAX_STEP_HZ  # ER_T's largest rise per tick

__all__ = [
    "CLOCK_RESTART_S",
    "CUE_LOG_WAIT_S",
    "CUE_LOG_WAIT_TICKS",
    "DATA_LATENCY_S",
    "ER_MISSING_S",
    "FAULT_ALARM_EVERY_S",
    "FINISH_RETRIES",
    "FINISH_RETRY_WAIT_S",
    "FUTURE",
    "FUTURE_S",
    "HR_LATENCY_S",
    "MAX_FALL_HZ",
    "MAX_STEP_HZ",
    "MIN_TICK_GAP_S",
    "RESP_REST_DEFAULT",
    "REST_WINDOW_S",
    "START_GRACE_S",
    "WALL_SLACK_S",
    "RunnerConfig",
    "SubjectInfo",
    "finite_or_none",
    "wait_done",
]

REST_WINDOW_S = 120.0
ER_MISSING_S = 5.0
FAULT_ALARM_EVERY_S = 10.0
MAX_FALL_HZ = 0.5  # ER_T's largest fall per tick in an HR protocol (see modes.HrMode)
HR_LATENCY_S = 1.5
DATA_LATENCY_S = 2.0
WALL_SLACK_S = 0.1
START_GRACE_S = 5.0
# session s from one tick's end to the next tick's start: a tick whose controller used
# its whole 5-s deadline (real time) still leaves the next one its turn
MIN_TICK_GAP_S = 0.4 * TS
CLOCK_RESTART_S = 5.0  # a whole batch this far behind its streams: the device clock restarted
FUTURE_S = 60.0  # a record this far ahead of the session clock: a garbled time stamp
FUTURE = "in-the-future"
"""Why a record was refused: stamped more than :data:`FUTURE_S` ahead of the session."""
CUE_LOG_WAIT_S = 0.25  # wall s at most that a cue waits for its control-log row's commit
CUE_LOG_WAIT_TICKS = 0.05  # and at most this share of a tick, on a sped-up clock
FINISH_RETRIES = 3  # last attempts at storing what is waiting when the session ends
FINISH_RETRY_WAIT_S = 0.5  # wall s between them
RESP_REST_DEFAULT = 12.0  # breaths/min, a resting adult's typical rate (12-20)


async def wait_done(fut: asyncio.Future[Any], timeout: float | None) -> bool:
    """Wait up to ``timeout`` s (None: without limit) for ``fut``; True if it is done.

    A timeout leaves ``fut`` running, and a cancellation of the waiting task always
    propagates.

    Notes
    -----
    ``asyncio.wait_for(asyncio.shield(fut), t)`` does not do: on Python 3.11 it loses the
    cancellation when ``fut`` completes in the same loop iteration as the cancel, and
    returns ``fut``'s result instead (CPython gh-86296; 3.12 rebuilt ``wait_for`` on
    ``asyncio.timeout``, python/cpython#98518), so that a server's shutdown would not
    interrupt a session whose controller had just answered.
    """
    done, _ = await asyncio.wait({fut}, timeout=timeout)
    return bool(done)


@dataclass(frozen=True, slots=True)
class SubjectInfo:
    """What the VO2 estimator needs to know about the subject.

    Attributes
    ----------
    age : float, years
    sex : str
    mass_kg : float, kg
    height_cm : float, cm
    vo2max, vo2rest : float or None, ml/min/kg
        Measured values; they replace the formulas when given.
    """

    age: float
    sex: str
    mass_kg: float
    height_cm: float
    vo2max: float | None = None
    vo2rest: float | None = None


@dataclass(slots=True)
class RunnerConfig:
    """What a runner needs to know about its session.

    Attributes
    ----------
    session_id : int
    exercise : str
    protocol : Protocol
    controller : str
        A name of :data:`cardiopace.science.registry.CONTROLLERS`.
    age : float, years
    hr_ceiling_bpm : float or None, bpm
    band : tuple of float or None, Hz
        Narrowed band (inside the exercise's); None for the exercise's own.
    time_scale : float
        Session seconds per wall second.
    loop_on : bool
        Cues go to the subject from the start (else advisory until switched on).
    t_start : float, s
        Session time to start from (a resumed session continues).
    hr_rest, resp_rest : float or None
        Already measured (a resumed session); then the rest phase is not repeated.
    theta0 : tuple of 4 float
        Model the controller starts from.
    flush_s : float, s (wall)
        Raw-sample batch period.
    controller_deadline_s : float, s (wall)
        Longest wait for one controller update (an H∞ redesign has its own 2-s deadline).
    device_id : int or None
        The registered device the session reads (None for an ad-hoc simulator).
    subject : SubjectInfo or None
        For the VO2 estimator (None: no VO2_est).
    vo2_model : HammersteinModel or None
        The subject's personal VO2 model; None for the exercise's thesis preset.
    stored_until : dict of str to float, s
        A resumed session's last stored sample time per stream (``hr``, ``rr``, ...),
        for a replaying device (the simulator) only: the runner before may have stored
        samples past its last logged tick, and this one starts from that tick and makes
        them again, so its samples up to these times are not stored again. Empty for a
        live device, whose every record is new.
    last_er_target : float or None, Hz
        A resumed or taken-over session's last cued ER_T (None: the session starts
        from rest, or was interrupted before its first cue). The supervisor limits the
        first cue against it, and the controller starts from it
        (``ControlContext.er_start``; ``Vo2ControlContext.er_start`` in a VO2 protocol).
    continued : str or None
        ``"resumed"`` (by a clinician, after an interruption) or ``"taken over"`` (by
        this process, in a cluster) for a session that continues; None for one that
        starts. A session that continues puts a marker at ``t_start`` on its timeline,
        by ``system``, so that its report shows where and how it went on.
    """

    session_id: int
    exercise: str
    protocol: Protocol
    controller: str
    age: float
    hr_ceiling_bpm: float | None = None
    band: tuple[float, float] | None = None
    time_scale: float = 1.0
    loop_on: bool = False
    t_start: float = 0.0
    hr_rest: float | None = None
    resp_rest: float | None = None
    theta0: tuple[float, float, float, float] = MEAN_MODEL
    flush_s: float = 0.5
    controller_deadline_s: float = 5.0
    device_id: int | None = None
    subject: SubjectInfo | None = None
    vo2_model: HammersteinModel | None = None
    stored_until: dict[str, float] = field(default_factory=dict)
    last_er_target: float | None = None
    continued: str | None = None


def finite_or_none(x: float | None) -> float | None:
    """``x`` as a float, or None when it is None or not finite (the store takes no NaN)."""
    return None if x is None or not math.isfinite(x) else float(x)
