"""The report model: everything a session report shows, read once from the store.

:func:`build_report` reads a session (finished, stopped or interrupted) and returns a
frozen :class:`Report`; the renderers (:mod:`.html`, :mod:`.pdf`, :mod:`.tcx`) only read
it. Times are seconds of session time (the runtime's clock, ``t = 0`` at the start) unless
named ``*_at`` (timezone-aware UTC). On a sped-up simulation (``time_scale`` > 1) a session
second lasts ``1 / time_scale`` wall seconds; the wall time of a session time ``t`` is
``started_at + t / time_scale``.

The session's end: the last logged time over the control log and every raw stream
(``end_t``). An interrupted session (found running after a server restart) ends there: the
report shows that time as the interruption, and its phases stop at it.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import sqlalchemy as sa
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from cardiopace.reports import metrics as rm
from cardiopace.runtime.measurements import measured_vo2_grid
from cardiopace.runtime.protocols import Protocol, ProtocolError, get_protocol
from cardiopace.science.physiology import hr_max
from cardiopace.science.presets import exercise_spec
from cardiopace.science.safety import CEILING_FRACTION
from cardiopace.store import models as m

__all__ = [
    "ActionItem",
    "AlarmItem",
    "ControlSeries",
    "DeviceInfo",
    "MarkerItem",
    "PhaseItem",
    "Report",
    "ReportError",
    "ReportNotFoundError",
    "SessionMetrics",
    "build_report",
]

_SECRET_WORDS = ("token", "secret", "password", "key")


class ReportError(RuntimeError):
    """A report cannot be produced (no data, no renderer); the message says why."""


class ReportNotFoundError(ReportError, LookupError):
    """No session with that id."""


@dataclass(frozen=True, slots=True)
class PhaseItem:
    """One protocol phase as run.

    Attributes
    ----------
    name : str
    start_s, end_s : float, s
        Planned bounds on the session clock.
    duration_s : float, s
        Planned duration.
    target : float or None
        HR target (bpm), VO2 target (ml/min/kg) or the PRBS bit's ER (Hz) by the mode.
    target_unit : str
    bit : int or None
    reached : bool
        False for a phase that the session never got to (stopped or interrupted before).
    run_s : float, s
        How long it ran (``<= duration_s``).
    """

    name: str
    start_s: float
    end_s: float
    duration_s: float
    target: float | None
    target_unit: str
    bit: int | None
    reached: bool
    run_s: float


@dataclass(frozen=True, slots=True)
class AlarmItem:
    """One alarm (``t``, ``cleared_t`` in s of session time)."""

    t: float
    priority: str
    kind: str
    message: str
    cleared_t: float | None
    acknowledged: bool


@dataclass(frozen=True, slots=True)
class ActionItem:
    """A clinician's action on the timeline: the loop switched on or off."""

    t: float
    kind: str  # ``loop_on`` or ``loop_off``
    who: str


@dataclass(frozen=True, slots=True)
class MarkerItem:
    """One marker on the timeline."""

    t: float
    note: str
    author: str


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """The session's device: the registered one, or the spec in the session's params."""

    kind: str
    name: str
    device_id: int | None
    config: dict[str, Any]


@dataclass(frozen=True, eq=False)
class ControlSeries:
    """The 10-s control log as float arrays (NaN where NULL), one entry per tick.

    ``hr_1hz_t``/``hr_1hz`` hold the stored 1-Hz HR samples and ``er_1hz_t``/``er_1hz`` the
    ER_est samples averaged over each session second ``(k - 1, k]`` (stamped ``k``);
    ``vo2_measured`` holds the 10-s averages of the attached breaths on the tick times
    (NaN where none), all NaN when no gas file is attached.
    """

    tick: NDArray[np.int64]
    t: NDArray[np.float64]
    hr: NDArray[np.float64]
    hr_target: NDArray[np.float64]
    er_target: NDArray[np.float64]
    er_est: NDArray[np.float64]
    resp_rate: NDArray[np.float64]
    vo2_est: NDArray[np.float64]
    vo2_target: NDArray[np.float64]
    vo2_measured: NDArray[np.float64]
    a1: NDArray[np.float64]
    a2: NDArray[np.float64]
    b1: NDArray[np.float64]
    b2: NDArray[np.float64]
    gamma: NDArray[np.float64]
    prbs_bit: NDArray[np.float64]
    cue: tuple[str | None, ...]
    phase: tuple[str | None, ...]
    hr_1hz_t: NDArray[np.float64]
    hr_1hz: NDArray[np.float64]
    er_1hz_t: NDArray[np.float64]
    er_1hz: NDArray[np.float64]

    @property
    def redesign_t(self) -> NDArray[np.float64]:
        """Tick times at which the controller was redesigned, s."""
        return self.t[np.isfinite(self.gamma)]


@dataclass(frozen=True, slots=True)
class SessionMetrics:
    """Per phase and whole-session metrics (:mod:`cardiopace.reports.metrics`).

    Attributes
    ----------
    tracked : str
        ``HR`` (bpm), ``VO2`` (ml/min/kg) or ``none`` (PRBS: no target).
    unit : str
        Unit of ``e_rms``.
    phases : tuple of BlockMetrics
        The control phases that ran.
    whole : BlockMetrics
    redesigns : int
        Ticks with a controller redesign.
    rejected_designs : int
        ``design_rejected`` alarms.
    completeness : tuple of Completeness
    vo2_attached : bool
        A gas file is attached.
    """

    tracked: str
    unit: str
    phases: tuple[rm.BlockMetrics, ...]
    whole: rm.BlockMetrics
    redesigns: int
    rejected_designs: int
    completeness: tuple[rm.Completeness, ...]
    vo2_attached: bool


@dataclass(frozen=True, slots=True)
class Report:
    """A session report (see the module docstring).

    Attributes
    ----------
    session_id : int
    subject : dict
        ``id``, ``name``, ``age``, ``sex``, ``mass_kg``, ``height_cm``, ``vo2max``,
        ``vo2rest``.
    exercise : str
    unit : str
        How this exercise's cadence is counted (``pedals/min`` ...).
    band : tuple of float, Hz
    protocol : str
    mode : str
        ``hr``, ``prbs``, ``vo2-sbf`` or ``vo2-control``.
    phases : tuple of PhaseItem
    controller : str
    device : DeviceInfo
    state : str
        ``finished``, ``stopped``, ``interrupted`` (or ``running``/``created``).
    created_at, started_at, ended_at : datetime or None
    time_scale : float
    end_t : float, s
        Last logged session time.
    interrupted_at_t : float or None, s
        For an interrupted session, ``end_t``.
    stopped_by : str or None
        Who stopped a stopped session (from the audit log).
    hr_rest, resp_rest : float or None
        Measured in the rest phase (bpm, breaths/min).
    hr_ceiling_bpm : float
    ceiling_is_default : bool
    loop_on : bool
    alarms, markers, actions : tuple
    cues_delivered, cues_logged : int
        Control ticks whose cue reached the subject as a command, and all control ticks
        with a cue (the others were advisory, the loop off, or held back).
    series : ControlSeries
    metrics : SessionMetrics
    """

    session_id: int
    subject: dict[str, Any]
    exercise: str
    unit: str
    band: tuple[float, float]
    protocol: str
    mode: str
    phases: tuple[PhaseItem, ...]
    controller: str
    device: DeviceInfo
    state: str
    created_at: dt.datetime | None
    started_at: dt.datetime | None
    ended_at: dt.datetime | None
    time_scale: float
    end_t: float
    interrupted_at_t: float | None
    stopped_by: str | None
    hr_rest: float | None
    resp_rest: float | None
    hr_ceiling_bpm: float
    ceiling_is_default: bool
    loop_on: bool
    alarms: tuple[AlarmItem, ...]
    markers: tuple[MarkerItem, ...]
    series: ControlSeries = field(repr=False)
    metrics: SessionMetrics
    actions: tuple[ActionItem, ...] = ()
    cues_delivered: int = 0
    cues_logged: int = 0

    def wall_time(self, t: float) -> dt.datetime | None:
        """The UTC time of session time ``t`` (None before the start)."""
        if self.started_at is None:
            return None
        return self.started_at + dt.timedelta(seconds=t / self.time_scale)

    @property
    def interrupted_at(self) -> dt.datetime | None:
        """Wall time of the interruption, for an interrupted session."""
        if self.interrupted_at_t is None:
            return None
        return self.wall_time(self.interrupted_at_t)


def _col(rows: list[Any], name: str) -> NDArray[np.float64]:
    return np.array(
        [math.nan if getattr(r, name) is None else float(getattr(r, name)) for r in rows],
        dtype=np.float64,
    )


def _device(db: Session, row: m.ExerciseSession) -> DeviceInfo:
    spec = dict((row.params or {}).get("device") or {})
    safe = {k: v for k, v in spec.items() if not any(w in k.lower() for w in _SECRET_WORDS)}
    if row.device_id is not None:
        dev = db.get(m.Device, row.device_id)
        if dev is not None:
            return DeviceInfo(dev.kind, dev.name, dev.id, safe)
    kind = str(spec.get("kind", "unknown"))
    kept = (row.params or {}).get("device_name")
    if isinstance(kept, str) and kept:
        return DeviceInfo(kind, f"{kept} (deleted since)", None, safe)
    name = f"{kind} ({spec['subject']})" if "subject" in spec else kind
    return DeviceInfo(kind, name, None, safe)


def _actions(db: Session, session_id: int) -> tuple[ActionItem, ...]:
    """The loop switched on and off, from the audit log (the runtime writes each there,
    with its session time)."""
    kinds = {"session.loop_on": "loop_on", "session.loop_off": "loop_off"}
    out = []
    for e in db.scalars(
        sa.select(m.AuditLogEntry)
        .where(
            m.AuditLogEntry.action.in_(tuple(kinds)),
            m.AuditLogEntry.object_id == str(session_id),
        )
        .order_by(m.AuditLogEntry.id)
    ):
        t = (e.detail or {}).get("t")
        if isinstance(t, int | float) and math.isfinite(t):
            out.append(ActionItem(float(t), kinds[e.action], e.who))
    return tuple(sorted(out, key=lambda a: a.t))


def _protocol(row: m.ExerciseSession) -> Protocol:
    try:
        return get_protocol(row.protocol, (row.params or {}).get("phases"), exercise=row.exercise)
    except ProtocolError as exc:
        raise ReportError(f"session {row.id}: its protocol cannot be read ({exc})") from exc


def _per_second(t: NDArray[np.float64], v: NDArray[np.float64]) -> tuple[Any, Any]:
    """Mean of ``v`` over each second ``(k - 1, k]``, stamped ``k``."""
    ok = np.isfinite(t) & np.isfinite(v)
    t, v = t[ok], v[ok]
    if t.size == 0:
        return np.empty(0), np.empty(0)
    k = np.ceil(t).astype(np.int64)
    keys, inv = np.unique(k, return_inverse=True)
    sums = np.bincount(inv, weights=v)
    counts = np.bincount(inv)
    return keys.astype(np.float64), sums / counts


def _series(db: Session, sid: int) -> ControlSeries:
    rows = list(
        db.scalars(
            sa.select(m.ControlLogEntry)
            .where(m.ControlLogEntry.session_id == sid)
            .order_by(m.ControlLogEntry.tick)
        )
    )
    t = _col(rows, "t")
    hr = db.execute(
        sa.select(m.HrSample.t, m.HrSample.bpm)
        .where(m.HrSample.session_id == sid)
        .order_by(m.HrSample.t, m.HrSample.id)
    ).all()
    er = db.execute(
        sa.select(m.ErSample.t, m.ErSample.er_hz)
        .where(m.ErSample.session_id == sid)
        .order_by(m.ErSample.t, m.ErSample.id)
    ).all()
    hr_a = np.asarray(hr, dtype=np.float64).reshape(-1, 2)
    er_a = np.asarray(er, dtype=np.float64).reshape(-1, 2)
    er_t, er_v = _per_second(er_a[:, 0], er_a[:, 1])
    grid_t, grid_v = measured_vo2_grid(db, sid)
    measured = dict(zip(np.round(grid_t, 6).tolist(), grid_v.tolist(), strict=True))
    vo2_meas = np.array([measured.get(round(float(x), 6), math.nan) for x in t], dtype=np.float64)
    return ControlSeries(
        tick=np.array([r.tick for r in rows], dtype=np.int64),
        t=t,
        hr=_col(rows, "hr"),
        hr_target=_col(rows, "hr_target"),
        er_target=_col(rows, "er_target"),
        er_est=_col(rows, "er_est"),
        resp_rate=_col(rows, "resp_rate"),
        vo2_est=_col(rows, "vo2_est"),
        vo2_target=_col(rows, "vo2_target"),
        vo2_measured=vo2_meas,
        a1=_col(rows, "a1"),
        a2=_col(rows, "a2"),
        b1=_col(rows, "b1"),
        b2=_col(rows, "b2"),
        gamma=_col(rows, "gamma"),
        prbs_bit=_col(rows, "prbs_bit"),
        cue=tuple(r.cue for r in rows),
        phase=tuple(r.phase for r in rows),
        hr_1hz_t=hr_a[:, 0].copy(),
        hr_1hz=hr_a[:, 1].copy(),
        er_1hz_t=er_t,
        er_1hz=er_v,
    )


def _counts_and_end(db: Session, sid: int) -> tuple[dict[str, int], float]:
    counts: dict[str, int] = {}
    end = 0.0
    for name, model in m.SAMPLE_MODELS.items():
        col_t = model.t  # type: ignore[attr-defined]
        col_sid = model.session_id  # type: ignore[attr-defined]
        n, tmax = db.execute(
            sa.select(sa.func.count(), sa.func.max(col_t)).where(col_sid == sid)
        ).one()
        counts[name] = int(n)
        if tmax is not None:
            end = max(end, float(tmax))
    tmax = db.scalar(
        sa.select(sa.func.max(m.ControlLogEntry.t)).where(m.ControlLogEntry.session_id == sid)
    )
    if tmax is not None:
        end = max(end, float(tmax))
    # the stream order of the CSV export and of the report's table
    order = ("hr", "rr", "acc", "resp", "er")
    return {k: counts[k] for k in order if k in counts}, end


def _phase_items(protocol: Protocol, end_t: float, mode: str) -> tuple[PhaseItem, ...]:
    out = []
    start = 0.0
    unit = {"hr": "bpm", "prbs": "Hz", "vo2-sbf": "ml/min/kg", "vo2-control": "ml/min/kg"}[mode]
    for p in protocol.phases:
        end = start + p.duration_s
        target = p.target_bpm if mode == "hr" else p.er_hz if mode == "prbs" else p.target_vo2
        out.append(
            PhaseItem(
                name=p.name,
                start_s=start,
                end_s=end,
                duration_s=p.duration_s,
                target=target,
                target_unit=unit,
                bit=p.bit,
                reached=end_t > start,
                run_s=float(min(max(end_t - start, 0.0), p.duration_s)),
            )
        )
        start = end
    return tuple(out)


def _metrics(
    series: ControlSeries,
    phases: tuple[PhaseItem, ...],
    mode: str,
    band: tuple[float, float],
    counts: dict[str, int],
    end_t: float,
    rejected: int,
) -> SessionMetrics:
    vo2 = mode in ("vo2-sbf", "vo2-control")
    if vo2:
        y, target, tol_abs, tol_rel = series.vo2_est, series.vo2_target, 0.0, rm.VO2_TOL_FRACTION
        tracked, unit = "VO2", "ml/min/kg"
    elif mode == "hr":
        y, target, tol_abs, tol_rel = series.hr, series.hr_target, rm.HR_TOL_BPM, 0.0
        tracked, unit = "HR", "bpm"
    else:
        y, target, tol_abs, tol_rel = series.hr, np.full_like(series.hr, math.nan), 0.0, 0.0
        tracked, unit = "none", "bpm"
    t = series.t
    blocks = []
    for p in phases[1:]:
        if not p.reached:
            continue
        mask = rm.phase_mask(t, p.start_s, p.end_s)
        before = np.flatnonzero((t <= p.start_s) & np.isfinite(y))
        y0 = float(y[before[-1]]) if before.size else math.nan
        blocks.append(
            rm.block_metrics(
                p.name,
                t[mask],
                y[mask],
                target[mask],
                series.er_target[mask],
                series.er_est[mask],
                t0=p.start_s,
                t1=min(p.end_s, max(end_t, p.start_s + 1e-9)),
                band=band,
                phase_target=p.target if mode != "prbs" else None,
                y0=y0,
                tol_abs=tol_abs,
                tol_rel=tol_rel,
                vo2_est=series.vo2_est[mask],
                vo2_measured=series.vo2_measured[mask],
            )
        )
    rest_end = phases[0].end_s
    last = max(end_t, rest_end + 1e-9)
    mask = rm.phase_mask(t, rest_end, last)
    whole = rm.block_metrics(
        "whole session",
        t[mask],
        y[mask],
        target[mask],
        series.er_target[mask],
        series.er_est[mask],
        t0=rest_end,
        t1=last,
        band=band,
        tol_abs=tol_abs,
        tol_rel=tol_rel,
        vo2_est=series.vo2_est[mask],
        vo2_measured=series.vo2_measured[mask],
    )
    overs = [b.overshoot_pct for b in blocks if math.isfinite(b.overshoot_pct)]
    # per phase only: the whole session has no one target to reach
    whole = _with(whole, overshoot_pct=max(overs) if overs else math.nan, time_to_target_s=math.nan)
    hr_ok = series.hr[np.isfinite(series.hr)]
    mean_hr = float(hr_ok.mean()) if hr_ok.size else math.nan
    return SessionMetrics(
        tracked=tracked,
        unit=unit,
        phases=tuple(blocks),
        whole=whole,
        redesigns=int(np.isfinite(series.gamma).sum()),
        rejected_designs=rejected,
        completeness=rm.completeness(counts, end_t, mean_hr),
        vo2_attached=bool(np.isfinite(series.vo2_measured).any()),
    )


def _with(b: rm.BlockMetrics, **kw: Any) -> rm.BlockMetrics:
    return dataclasses.replace(b, **kw)


def _alarms(db: Session, session_id: int) -> tuple[AlarmItem, ...]:
    """The session's alarms in time order."""
    return tuple(
        AlarmItem(a.t, a.priority, a.kind, a.message, a.cleared_t, a.acknowledged_by is not None)
        for a in db.scalars(
            sa.select(m.Alarm).where(m.Alarm.session_id == session_id).order_by(m.Alarm.t)
        )
    )


def _stopped_by(db: Session, row: m.ExerciseSession, alarms: tuple[AlarmItem, ...]) -> str | None:
    """Who stopped a stopped session (the audit log's actor, else the stop alarm's
    message); None for a session in any other state."""
    if row.state != "stopped":
        return None
    stopped_by = db.scalar(
        sa.select(m.AuditLogEntry.who)
        .where(
            m.AuditLogEntry.action == "session.stopped",
            m.AuditLogEntry.object_id == str(row.id),
        )
        .order_by(m.AuditLogEntry.id.desc())
        .limit(1)
    )
    if stopped_by is None:
        # rows without the object id: the alarm's message names who stopped it
        stop = [a for a in alarms if a.kind == "stopped"]
        stopped_by = stop[0].message if stop else None
    return stopped_by


def _cue_counts(db: Session, session_id: int) -> tuple[int, int]:
    """How many logged cues (a stop cue aside) were delivered, and how many were logged."""
    log = m.ControlLogEntry
    delivered, logged = db.execute(
        sa.select(
            sa.func.count().filter(log.delivered.is_(True)),
            sa.func.count(),
        ).where(log.session_id == session_id, log.cue.is_not(None), log.cue != "stop")
    ).one()
    return int(delivered or 0), int(logged or 0)


def _subject(subj: m.Subject) -> dict[str, Any]:
    """The subject's facts the report shows."""
    return {
        "id": subj.id,
        "name": subj.name,
        "age": subj.age,
        "sex": subj.sex,
        "mass_kg": subj.mass_kg,
        "height_cm": subj.height_cm,
        "vo2max": subj.vo2max,
        "vo2rest": subj.vo2rest,
    }


def build_report(db: Session, session_id: int) -> Report:
    """Read session ``session_id`` from the store into a :class:`Report`.

    Parameters
    ----------
    db : Session
        Read only.
    session_id : int

    Returns
    -------
    Report

    Raises
    ------
    ReportNotFoundError
        No such session.
    ReportError
        Its protocol cannot be read.
    """
    row = db.get(m.ExerciseSession, session_id)
    if row is None:
        raise ReportNotFoundError(f"session_id {session_id} does not exist")
    subj = row.subject
    params = dict(row.params or {})
    protocol = _protocol(row)
    mode = protocol.mode
    spec = exercise_spec(row.exercise)
    band_p = params.get("band")
    band = (float(band_p[0]), float(band_p[1])) if band_p else spec.band
    counts, end_t = _counts_and_end(db, session_id)
    series = _series(db, session_id)
    alarms = _alarms(db, session_id)
    markers = tuple(
        MarkerItem(k.t, k.note, k.author) for k in db.scalars(m.Marker.timeline(session_id))
    )
    stopped_by = _stopped_by(db, row, alarms)
    actions = _actions(db, session_id)
    delivered, logged = _cue_counts(db, session_id)
    phases = _phase_items(protocol, end_t, mode)
    rejected = sum(1 for a in alarms if a.kind == "design_rejected")
    ceiling = params.get("hr_ceiling_bpm")
    default_ceiling = CEILING_FRACTION * hr_max(float(subj.age))
    return Report(
        session_id=row.id,
        subject=_subject(subj),
        exercise=row.exercise,
        unit=spec.unit,
        band=band,
        protocol=protocol.name,
        mode=mode,
        phases=phases,
        controller=row.controller,
        device=_device(db, row),
        state=row.state,
        created_at=row.created_at,
        started_at=row.started_at,
        ended_at=row.ended_at,
        time_scale=float(params.get("time_scale") or 1.0),
        end_t=end_t,
        interrupted_at_t=end_t if row.state == "interrupted" else None,
        stopped_by=stopped_by,
        hr_rest=row.hr_rest,
        resp_rest=row.resp_rest,
        hr_ceiling_bpm=float(ceiling) if ceiling is not None else default_ceiling,
        ceiling_is_default=ceiling is None,
        loop_on=bool(row.loop_on),
        alarms=alarms,
        markers=markers,
        actions=actions,
        cues_delivered=delivered,
        cues_logged=logged,
        series=series,
        metrics=_metrics(series, phases, mode, band, counts, end_t, rejected),
    )
