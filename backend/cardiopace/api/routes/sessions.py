"""``/api/sessions``: create, start, steer, stop and read exercise sessions.

Every route takes the clinician from the bearer token (or cookie) and reaches only that
clinician's sessions: another clinician's session is a 404, the same as a missing one.
Every read and every action is written to the audit log. A new share token closes the cue
sockets opened with the old one (4401, :mod:`cardiopace.api.revocation`).
"""

from __future__ import annotations

import logging
import math
from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, Query, Request, status

from cardiopace.api.deps import (
    CurrentClinician,
    DbSession,
    IdPath,
    OffsetQuery,
    actor_name,
    audit,
    not_found,
    owned_device,
    owned_session,
    owned_subject,
)
from cardiopace.api.openapi import conflict, error
from cardiopace.api.publish import publish_from_route
from cardiopace.api.revocation import announce_revoked, share_token_topic
from cardiopace.api.security import new_share_token
from cardiopace.api.session_schemas import (
    AlarmOut,
    ControlLogPage,
    MarkerIn,
    MarkerOut,
    SessionCreated,
    SessionIn,
    SessionOut,
)
from cardiopace.runtime.bus import live_topic, marker_message
from cardiopace.runtime.manager import SessionError, SessionManager
from cardiopace.runtime.measurements import (
    GasImportError,
    attach_gas_analyser,
    measured_vo2_grid,
    vo2_comparison,
)
from cardiopace.runtime.protocols import ProtocolError, get_protocol
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.physiology import hr_max, vo2_max, vo2_rest
from cardiopace.science.presets import exercise_spec
from cardiopace.science.safety import CEILING_FRACTION, SafetyConfig
from cardiopace.store import models as m

__all__ = ["router"]

_log = logging.getLogger(__name__)
router = APIRouter(prefix="/api/sessions", tags=["sessions"])

_LOG_COLUMNS = (
    "tick",
    "t",
    "phase",
    "hr",
    "d_hr",
    "hr_target",
    "er_target",
    "er_est",
    "resp_rate",
    "cue",
    "delivered",
    "sent",
    "reason",
    "a1",
    "a2",
    "b1",
    "b2",
    "p11",
    "p22",
    "p33",
    "p44",
    "controller_num",
    "controller_den",
    "gamma",
    "vo2_est",
    "vo2_target",
    "prbs_bit",
)

MAX_LOG_ROWS = 5000
"""Most control-log rows one page of ``GET /api/sessions/{id}/log`` returns."""


def _manager(request: Request) -> SessionManager:
    manager: SessionManager = request.app.state.manager
    return manager


def _http(exc: SessionError) -> HTTPException:
    code = {"not_found": 404, "conflict": 409, "invalid": 422}.get(exc.code, 400)
    return HTTPException(status_code=code, detail=str(exc))


def _iso(x: Any) -> str | None:
    return None if x is None else x.isoformat()


def _alarm_out(a: m.Alarm) -> AlarmOut:
    return AlarmOut(
        id=a.id,
        t=a.t,
        priority=a.priority,
        kind=a.kind,
        message=a.message,
        cleared_t=a.cleared_t,
        acknowledged_at=_iso(a.acknowledged_at),
    )


def _check_device(spec: dict[str, Any]) -> None:
    from cardiopace.devices.factory import make_device

    try:
        make_device(spec)
    except (ValueError, TypeError) as exc:
        raise HTTPException(status_code=422, detail=f"device: {exc}") from exc


_MODE_CONTROLLERS = {"prbs": "prbs-open-loop", "vo2-sbf": "vo2-sbf", "vo2-control": "vo2-model"}


def _start_models(
    db: DbSession, subject_id: int, exercise: str, body: SessionIn
) -> tuple[int | None, int | None]:
    """The ids of the personal models (HR, VO2) the session starts from, by
    ``initial_model``; 422 when ``personal`` is asked and the subject has none."""
    if body.initial_model == "thesis":
        return None, None
    ids: list[int | None] = []
    for kind in ("hr-arx", "vo2-hammerstein"):
        ids.append(
            db.scalar(
                sa.select(m.PersonalModel.id)
                .where(
                    m.PersonalModel.subject_id == subject_id,
                    m.PersonalModel.exercise == exercise,
                    m.PersonalModel.kind == kind,
                )
                .order_by(m.PersonalModel.id.desc())
                .limit(1)
            )
        )
    if body.initial_model == "personal" and ids[0] is None:
        raise HTTPException(
            422,
            f"initial_model is personal but subject {subject_id} has no personal HR model for "
            f"{exercise}: identify one from a recorded session first",
        )
    return ids[0], ids[1]


def session_out(
    row: m.ExerciseSession, manager: SessionManager, db: DbSession, *, markers: bool = False
) -> SessionOut:
    """The response body of one session (live values when it runs); with ``markers``,
    the notes on its timeline too (one session's page: the list leaves them out)."""
    params = row.params or {}
    protocol = get_protocol(row.protocol, params.get("phases"), exercise=row.exercise)
    band = params.get("band") or exercise_spec(row.exercise).band
    view = manager.live_view(row.id)
    live = view.snapshot if view is not None else None
    alarms = [
        _alarm_out(a).model_dump()
        for a in db.scalars(
            sa.select(m.Alarm).where(m.Alarm.session_id == row.id).order_by(m.Alarm.id)
        )
    ]
    notes = [
        MarkerOut(id=k.id, t=k.t, note=k.note, author=k.author)
        for k in (db.scalars(m.Marker.timeline(row.id)) if markers else ())
    ]
    return SessionOut(
        id=row.id,
        subject_id=row.subject_id,
        exercise=row.exercise,
        protocol=row.protocol,
        controller=row.controller,
        state=view.state if view is not None else row.state,  # type: ignore[arg-type]
        phase=(live or {}).get("phase") or row.phase,
        loop_on=view.loop_on if view is not None else row.loop_on,
        band=[float(band[0]), float(band[1])],
        phases=protocol.as_table(),
        hr_rest=row.hr_rest,
        resp_rest=row.resp_rest,
        hr_ceiling_bpm=params.get("hr_ceiling_bpm") or CEILING_FRACTION * hr_max(row.subject.age),
        device_id=row.device_id,
        device_kind=str((params.get("device") or {}).get("kind", "simulated")),
        time_scale=float(params.get("time_scale") or 1.0),
        initial_model=str(params.get("initial_model") or "thesis"),
        hr_model_id=params.get("hr_model_id"),
        vo2_model_id=params.get("vo2_model_id"),
        live=live,
        alarms=alarms,
        markers=notes,
        created_at=row.created_at.isoformat(),
        started_at=_iso(row.started_at),
        ended_at=_iso(row.ended_at),
    )


def _check_subject(subject: m.Subject) -> None:
    """The session's formulas (HRmax, Harris-Benedict, Uth) accept the subject's stored
    values. The API stores only such subjects; one stored otherwise (by an older version, or
    in the database by hand) is refused by name until it is edited."""
    try:
        vo2_rest(subject.sex, subject.age, subject.mass_kg, subject.height_cm)
        if subject.hr_rest is not None:
            vo2_max(subject.age, subject.hr_rest)
    except InvalidInputError as exc:
        raise HTTPException(
            422, f"subject {subject.id} cannot have a session until it is edited: {exc}"
        ) from exc


def _check_targets(subject: m.Subject, protocol: Any, ceiling: float, *, default: bool) -> None:
    """Refuse targets the subject must not be steered to (422, saying which and why).

    - An HR target at or above the session's HR ceiling (its ``hr_ceiling_bpm``, else
      85 % of HRmax): the controller would drive HR into the ceiling, whose SLOW DOWN
      then fights it, tick after tick.
    - A VO2 target at or above the subject's measured VO2max.

    ``ceiling`` is the session's (``SafetyConfig.ceiling_bpm``); ``default``: it is 85 % of
    HRmax, not the clinician's.
    """
    for phase in protocol.phases:
        target = phase.target_bpm
        if target is not None and target >= ceiling:
            where = (
                f"{CEILING_FRACTION:.0%} of HRmax at age {subject.age}"
                if default
                else "the session's hr_ceiling_bpm"
            )
            raise HTTPException(
                422,
                f"phase {phase.name!r} targets {target:g} bpm, at or above the HR ceiling of "
                f"{ceiling:.0f} bpm ({where}): lower the target, or set hr_ceiling_bpm (up "
                "to 95 % of HRmax)",
            )
        vo2 = phase.target_vo2
        if vo2 is not None and subject.vo2max is not None and vo2 >= subject.vo2max:
            raise HTTPException(
                422,
                f"phase {phase.name!r} targets VO2 {vo2:g} ml/min/kg, at or above the "
                f"subject's measured VO2max of {subject.vo2max:g} ml/min/kg",
            )


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses={404: error("No such subject, or registered device, of this clinician")},
)
def create_session(body: SessionIn, db: DbSession, me: CurrentClinician) -> SessionCreated:
    """Create a session for one of the clinician's subjects (state ``created``)."""
    subject = owned_subject(db, me, body.subject_id)
    _check_subject(subject)
    lo, hi = exercise_spec(body.exercise).band
    band = None
    if body.band is not None:
        b_lo, b_hi = body.band
        if not (lo <= b_lo < b_hi <= hi):
            raise HTTPException(
                422,
                f"band must be a narrowing of the {body.exercise} band [{lo}, {hi}] Hz "
                f"with lo < hi, got {list(body.band)}",
            )
        band = [b_lo, b_hi]
    phases = [p.model_dump() for p in body.phases] if body.phases else None
    try:
        protocol = get_protocol(body.protocol, phases, exercise=body.exercise)
    except ProtocolError as exc:
        raise HTTPException(422, str(exc)) from exc
    # the phases' mode chooses who sets ER_T: the HR controller only in an HR protocol
    controller = _MODE_CONTROLLERS.get(protocol.mode, body.controller)
    hr_model_id, vo2_model_id = _start_models(db, body.subject_id, body.exercise, body)
    device_id = None
    device_name = None
    if body.device_id is not None:
        dev = owned_device(db, me, body.device_id)
        device: dict[str, Any] = {**(dev.config or {}), "kind": dev.kind}
        device_id = dev.id
        device_name = dev.name  # kept: the report names it after the device is deleted
    elif body.device is not None:
        device = body.device.model_dump()
    else:
        device = {"kind": "simulated"}
    if device["kind"] == "simulated":
        device.setdefault("subject", "S1")  # the thesis's first switch-model subject
        device.setdefault("exercise", body.exercise)
        if body.time_scale is not None:
            device["time_scale"] = body.time_scale
    if device["kind"] == "websocket" and device_id is None:
        raise HTTPException(422, "a websocket device must be a registered device (device_id)")
    _check_device(device)
    time_scale = body.time_scale or device.get("time_scale") or 1.0
    if not isinstance(time_scale, int | float) or not 0 < float(time_scale) <= 1000:
        raise HTTPException(422, "time_scale must satisfy 0 < time_scale <= 1000")
    if body.hr_ceiling_bpm is not None:
        hmax = hr_max(subject.age)
        if not 0.5 * hmax <= body.hr_ceiling_bpm <= 0.95 * hmax:
            raise HTTPException(
                422,
                f"hr_ceiling_bpm must lie within 50-95 % of HRmax ({0.5 * hmax:.0f} to "
                f"{0.95 * hmax:.0f} bpm at age {subject.age}), got {body.hr_ceiling_bpm}",
            )
    # the ceiling the session's supervisor will hold (its own rule, not a copy of it)
    ceiling = SafetyConfig((lo, hi), subject.age, body.hr_ceiling_bpm).ceiling_bpm
    _check_targets(subject, protocol, ceiling, default=body.hr_ceiling_bpm is None)
    token, token_hash = new_share_token()
    row = m.ExerciseSession(
        subject_id=body.subject_id,
        owner_id=me.id,
        device_id=device_id,
        exercise=body.exercise,
        protocol=body.protocol,
        controller=controller,
        params={
            "device": device,
            "device_name": device_name,
            "phases": phases,
            "initial_model": body.initial_model,
            "hr_model_id": hr_model_id,
            "vo2_model_id": vo2_model_id,
            "band": band,
            "hr_ceiling_bpm": body.hr_ceiling_bpm,
            "time_scale": float(time_scale),
            "loop_on_at_start": body.loop_on_at_start,
        },
        share_token_hash=token_hash,
    )
    db.add(row)
    db.flush()
    audit(db, me, "session.create", "session", row.id, {"subject_id": body.subject_id})
    db.commit()
    return SessionCreated(
        id=row.id,
        share_token=token,
        state=row.state,
        subject_id=row.subject_id,
        exercise=row.exercise,
        protocol=row.protocol,
        controller=row.controller,
        cue_url=f"/cue/{token}",
    )


@router.get("")
def list_sessions(request: Request, db: DbSession, me: CurrentClinician) -> list[SessionOut]:
    """The clinician's sessions, newest first."""
    rows = db.scalars(
        sa.select(m.ExerciseSession)
        .where(m.ExerciseSession.owner_id == me.id)
        .order_by(m.ExerciseSession.id.desc())
        .limit(500)
    ).all()
    audit(db, me, "session.list", "session", None, {"count": len(rows)})
    db.commit()
    return [session_out(r, _manager(request), db) for r in rows]


@router.get("/{session_id}")
def get_session(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> SessionOut:
    """State, phase, latest values, alarms and markers of one session."""
    row = owned_session(db, me, session_id)
    audit(db, me, "session.read", "session", session_id)
    db.commit()
    return session_out(row, _manager(request), db, markers=True)


@router.get("/{session_id}/log")
def get_log(
    session_id: IdPath,
    db: DbSession,
    me: CurrentClinician,
    offset: OffsetQuery = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_LOG_ROWS, description="rows to return at most")] = 500,
) -> ControlLogPage:
    """The 10-s control log, in tick order, paged (``limit`` at most 5000)."""
    owned_session(db, me, session_id)
    cols = [getattr(m.ControlLogEntry, c) for c in _LOG_COLUMNS]
    where = m.ControlLogEntry.session_id == session_id
    total = db.scalar(sa.select(sa.func.count()).select_from(m.ControlLogEntry).where(where))
    rows = db.execute(
        sa.select(*cols).where(where).order_by(m.ControlLogEntry.tick).offset(offset).limit(limit)
    ).all()
    items = []
    for r in rows:
        item = dict(zip(_LOG_COLUMNS, r, strict=True))
        for k, v in item.items():
            if isinstance(v, float) and not math.isfinite(v):
                item[k] = None
        items.append(item)
    audit(db, me, "session.log.read", "session", session_id, {"offset": offset, "limit": limit})
    db.commit()
    return ControlLogPage(items=items, total=int(total or 0), offset=offset, limit=limit)


async def _action(
    request: Request, db: DbSession, me: CurrentClinician, session_id: int, action: str
) -> SessionOut:
    owned_session(db, me, session_id)
    manager = _manager(request)
    who = actor_name(me)
    try:
        if action == "start":
            await manager.start(session_id)
        elif action == "resume":
            await manager.start(session_id, resume=True)
        elif action == "stop":
            await manager.stop(session_id, who)
        elif action in ("loop-on", "loop-off"):
            await manager.loop(session_id, action == "loop-on", who)
    except SessionError as exc:
        raise _http(exc) from exc
    audit(db, me, f"session.{action}", "session", session_id)
    db.commit()
    db.expire_all()
    row = db.get(m.ExerciseSession, session_id)
    if row is None:  # pragma: no cover - deleted meanwhile
        raise not_found("session")
    return session_out(row, manager, db)


@router.post("/{session_id}/start", responses=conflict("The session is not in the created state"))
async def start_session(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> SessionOut:
    """Start a created session (advisory until loop-on, unless created with
    ``loop_on_at_start``)."""
    return await _action(request, db, me, session_id, "start")


@router.post("/{session_id}/resume", responses=conflict("The session is not interrupted"))
async def resume_session(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> SessionOut:
    """Resume an interrupted session from its last logged time."""
    return await _action(request, db, me, session_id, "resume")


@router.post("/{session_id}/stop", responses=conflict("The session has already ended"))
async def stop_session(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> SessionOut:
    """Stop: a STOP cue at once, then the session ends (``stopped``). Also ends a created
    or interrupted session."""
    return await _action(request, db, me, session_id, "stop")


@router.post("/{session_id}/loop-on", responses=conflict("The session is not running"))
async def loop_on(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> SessionOut:
    """Deliver cues to the subject."""
    return await _action(request, db, me, session_id, "loop-on")


@router.post("/{session_id}/loop-off", responses=conflict("The session is not running"))
async def loop_off(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> SessionOut:
    """Back to advisory mode (cues to the clinician only)."""
    return await _action(request, db, me, session_id, "loop-off")


@router.post("/{session_id}/markers", status_code=status.HTTP_201_CREATED)
def add_marker(
    session_id: IdPath, body: MarkerIn, request: Request, db: DbSession, me: CurrentClinician
) -> dict[str, Any]:
    """Put a note on the session's timeline (at the current session time when it runs)."""
    owned_session(db, me, session_id)
    view = _manager(request).live_view(session_id)
    t = view.now if view is not None else 0.0
    marker = m.Marker(session_id=session_id, t=t, note=body.note, author=actor_name(me))
    db.add(marker)
    db.flush()
    audit(db, me, "session.marker", "session", session_id, {"marker_id": marker.id})
    db.commit()
    # every page open on the session adds it (this clinician's other tabs, or the
    # process's that runs the session, through the bus). It is stored: a page that
    # misses the message has it from its next backfill, and the answer is not an error
    try:
        publish_from_route(
            _manager(request).bus,
            live_topic(session_id),
            marker_message(marker.id, t, marker.note, marker.author),
        )
    except Exception:
        _log.exception("session %s: marker %s stored but not announced", session_id, marker.id)
    return {"id": marker.id, "t": t, "note": marker.note, "author": marker.author}


@router.post("/{session_id}/alarms/{alarm_id}/ack")
def ack_alarm(
    session_id: IdPath, alarm_id: IdPath, db: DbSession, me: CurrentClinician
) -> AlarmOut:
    """Acknowledge an alarm."""
    import datetime as dt

    owned_session(db, me, session_id)
    alarm = db.get(m.Alarm, alarm_id)
    if alarm is None or alarm.session_id != session_id:
        raise not_found("alarm")
    if alarm.acknowledged_at is None:
        alarm.acknowledged_by = me.id
        alarm.acknowledged_at = dt.datetime.now(dt.UTC)
    audit(db, me, "alarm.ack", "alarm", alarm_id, {"session_id": session_id})
    db.commit()
    return _alarm_out(alarm)


@router.post("/{session_id}/share-token")
def new_share_link(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> dict[str, Any]:
    """A new share token for the subject screen (the old link stops working, and screens
    open with it are closed), with the screen's URL and a QR code of it (SVG)."""
    import io

    import segno

    row = owned_session(db, me, session_id)
    old_hash = row.share_token_hash
    token, token_hash = new_share_token()
    row.share_token_hash = token_hash
    audit(db, me, "session.share_token", "session", session_id)
    db.commit()
    announce_revoked(_manager(request).bus, share_token_topic(session_id), old_hash)
    url = str(request.base_url).rstrip("/") + f"/cue/{token}"
    buf = io.BytesIO()
    segno.make(url, error="m").save(buf, kind="svg", scale=6, border=2, xmldecl=False)
    return {"share_token": token, "cue_url": url, "qr_svg": buf.getvalue().decode()}


@router.post(
    "/{session_id}/vo2-measurements",
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "The analyser's export: a COSMED K4b2/K5 style CSV, or "
            "``t_s,vo2_ml_min_kg`` lines (UTF-8)",
            "content": {"text/csv": {"schema": {"type": "string", "minLength": 1}}},
        }
    },
)
async def import_vo2(
    session_id: IdPath,
    request: Request,
    db: DbSession,
    me: CurrentClinician,
    t_offset_s: Annotated[float, Query(ge=-86400, le=86400, allow_inf_nan=False)] = 0.0,
) -> dict[str, Any]:
    """Attach a gas analyser's breath-by-breath VO2 export (the request body: a COSMED
    K4b2/K5 style CSV, or ``t_s,vo2_ml_min_kg``) to the session; ``t_offset_s`` is the
    analyser's time at the session's start. Replaces an earlier import; answers the
    comparison of the 10-s averages with the logged VO2_est. A malformed file is a 422
    naming the line."""
    row = owned_session(db, me, session_id)
    raw = await request.body()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise HTTPException(422, f"the file is not UTF-8 text ({exc})") from exc
    try:
        summary = attach_gas_analyser(db, row, text, t_offset_s=t_offset_s)
    except GasImportError as exc:
        db.rollback()
        raise HTTPException(422, str(exc)) from exc
    audit(
        db,
        me,
        "session.vo2.import",
        "session",
        session_id,
        {"breaths": summary["breaths"], "t_offset_s": t_offset_s},
    )
    db.commit()
    return summary


@router.get("/{session_id}/vo2-measurements")
def get_vo2(session_id: IdPath, db: DbSession, me: CurrentClinician) -> dict[str, Any]:
    """The attached VO2 averaged on the session's 10-s ticks (``t``, ``vo2`` with null
    where no breath) and its comparison with VO2_est."""
    owned_session(db, me, session_id)
    t, vo2 = measured_vo2_grid(db, session_id)
    out = {
        "t": [float(x) for x in t],
        "vo2": [float(x) if math.isfinite(x) else None for x in vo2],
        "comparison": vo2_comparison(db, session_id),
    }
    audit(db, me, "session.vo2.read", "session", session_id)
    db.commit()
    return out
