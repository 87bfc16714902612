"""What a session's runner starts from, read from the store: its configuration, its
resume point, and whether its device is free.

:class:`~cardiopace.runtime.manager.SessionManager` calls these in the store's writer
thread before it builds a runner.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.runtime.errors import SessionError
from cardiopace.runtime.protocols import get_protocol
from cardiopace.runtime.session import RunnerConfig, SubjectInfo
from cardiopace.science.identify import PersonalHrModel, PersonalVo2Model
from cardiopace.store import models as m

__all__ = ["check_device_free", "last_cue", "load_session", "resume_info", "runner_config"]


def load_session(db: Session, session_id: int) -> tuple[m.ExerciseSession, m.Subject]:
    row = db.get(m.ExerciseSession, session_id)
    if row is None:
        raise SessionError("not_found", f"session {session_id} does not exist")
    subject = db.get(m.Subject, row.subject_id)
    if subject is None:  # pragma: no cover - foreign key
        raise SessionError("not_found", f"subject of session {session_id} does not exist")
    return row, subject


def runner_config(
    row: m.ExerciseSession,
    subject: m.Subject,
    *,
    resume: dict[str, Any] | None,
    flush_s: float,
) -> tuple[RunnerConfig, Mapping[str, Any]]:
    """The runner's configuration and the device's, from the stored session (``resume``:
    what :func:`resume_info` read, for a runner that continues it)."""
    params = dict(row.params or {})
    device_cfg = dict(params.get("device") or {"kind": "simulated"})
    protocol = get_protocol(row.protocol, params.get("phases"), exercise=row.exercise)
    band = params.get("band")
    cfg = RunnerConfig(
        session_id=row.id,
        exercise=row.exercise,
        protocol=protocol,
        controller=row.controller,
        age=float(subject.age),
        hr_ceiling_bpm=params.get("hr_ceiling_bpm"),
        band=(float(band[0]), float(band[1])) if band else None,
        time_scale=float(params.get("time_scale") or device_cfg.get("time_scale") or 1.0),
        loop_on=bool(params.get("loop_on_at_start", False)),
        flush_s=flush_s,
        device_id=row.device_id,
        subject=SubjectInfo(
            age=float(subject.age),
            sex=subject.sex,
            mass_kg=float(subject.mass_kg),
            height_cm=float(subject.height_cm),
            vo2max=subject.vo2max,
            vo2rest=subject.vo2rest,
        ),
    )
    _personal(cfg, row, params)
    if device_cfg.get("kind") == "simulated":
        # the virtual subject lives on the session's clock
        device_cfg["time_scale"] = cfg.time_scale
    if resume is not None:
        cfg.t_start = float(resume["t"])
        # Only the simulator replays: it starts again from the last logged tick and
        # makes the same samples the run before may have stored past it. A live device
        # (serial, BLE, websocket) sends what is happening now; each record it sends is
        # new and is stored, even where its session time falls before the last stored
        # sample (the clock starts again from the last logged tick).
        if device_cfg.get("kind") == "simulated":
            cfg.stored_until = dict(resume.get("stored_until") or {})
        cfg.last_er_target = resume.get("last_er_target")
        cfg.continued = resume.get("how")
        cfg.hr_rest = row.hr_rest
        cfg.resp_rest = row.resp_rest
        # a takeover goes on as the session was (seconds later, no clinician there);
        # a clinician's resume, after an outage of any length, is advisory again
        # until the clinician switches the loop on, as a new session is
        cfg.loop_on = bool(row.loop_on) if resume.get("how") == "taken over" else False
        theta = resume.get("theta")
        if theta is not None and all(x is not None and math.isfinite(x) for x in theta):
            cfg.theta0 = (float(theta[0]), float(theta[1]), float(theta[2]), float(theta[3]))
        # else: the start model (personal or the thesis mean) as at the first start
    return cfg, device_cfg


def _personal(cfg: RunnerConfig, row: m.ExerciseSession, params: Mapping[str, Any]) -> None:
    """Start from the personal models the session was created with (by id): the HR
    model's ARX(2,2) for the RLS and first design, the VO2 model for the estimator."""
    db = Session.object_session(row)
    assert db is not None
    hr_id, vo2_id = params.get("hr_model_id"), params.get("vo2_model_id")
    if hr_id is not None:
        pm = db.get(m.PersonalModel, int(hr_id))
        if pm is not None:
            theta = PersonalHrModel.from_dict(pm.params).theta
            cfg.theta0 = (float(theta[0]), float(theta[1]), float(theta[2]), float(theta[3]))
    if vo2_id is not None:
        pm = db.get(m.PersonalModel, int(vo2_id))
        if pm is not None:
            cfg.vo2_model = PersonalVo2Model.from_dict(pm.params).model


def resume_info(db: Session, session_id: int, *, takeover: bool) -> dict[str, Any]:
    """What a runner that continues a session needs of the one before: the last logged
    tick's time and model, the last stored sample of each stream, the last cue, and how
    it continues ("resumed" or "taken over")."""
    last = db.execute(
        sa.select(
            m.ControlLogEntry.t,
            m.ControlLogEntry.a1,
            m.ControlLogEntry.a2,
            m.ControlLogEntry.b1,
            m.ControlLogEntry.b2,
        )
        .where(m.ControlLogEntry.session_id == session_id)
        .order_by(m.ControlLogEntry.tick.desc())
        .limit(1)
    ).first()
    info: dict[str, Any] = {"t": 0.0, "theta": None}
    if last is not None:
        info = {"t": float(last[0]), "theta": list(last[1:])}
    # the last stored sample of each stream: the runner before may have
    # stored samples past its last logged tick, which this one replays
    until: dict[str, float] = {}
    for kind, model in m.SAMPLE_MODELS.items():
        tbl = sa.inspect(model).local_table
        t_max = db.execute(
            sa.select(sa.func.max(tbl.c.t)).where(tbl.c.session_id == session_id)
        ).scalar()
        if t_max is not None:
            until[kind] = float(t_max)
    info["stored_until"] = until
    info["last_er_target"] = last_cue(db, session_id)
    info["how"] = "taken over" if takeover else "resumed"
    return info


def last_cue(db: Session, session_id: int) -> float | None:
    """The ER_T of a session's last cue, for a runner that continues it: the supervisor's
    memory as it stood (missed ticks, which cue nothing, and cues held back, which never
    went out, are passed over). None when the last tick logged cued no cadence (the rest
    phase, or none logged)."""
    log = m.ControlLogEntry
    er = db.execute(
        sa.select(log.er_target)
        .where(log.session_id == session_id)
        .where(sa.or_(log.reason.is_(None), log.reason != "tick_missed"))
        .where(sa.or_(log.sent.is_(None), log.sent.is_(True)))
        .order_by(log.tick.desc())
        .limit(1)
    ).scalar()
    return float(er) if er is not None and math.isfinite(er) else None


def check_device_free(db: Session, row: m.ExerciseSession) -> None:
    """Refuse a start whose registered device feeds another running session.

    A device's records go to one session: with two running on it, one got them all and
    the other sat with a missing-HR alarm.

    Raises
    ------
    SessionError
        ``conflict``, naming the running session.
    """
    if row.device_id is None:
        return
    other = db.execute(
        sa.select(m.ExerciseSession.id)
        .where(m.ExerciseSession.device_id == row.device_id)
        .where(m.ExerciseSession.state == "running")
        .where(m.ExerciseSession.id != row.id)
        .limit(1)
    ).scalar()
    if other is not None:
        raise SessionError(
            "conflict", f"device {row.device_id} feeds session {other}, which is running"
        )
