"""``/api/sessions``: create, start, steer, stop and read exercise sessions.

Every route takes the clinician from the bearer token (or cookie) and reaches only that
clinician's sessions: another clinician's session is a 404, the same as a missing one.
Every read and every action is written to the audit log. A new share token closes the cue
sockets opened with the old one (4401, :mod:`cardiopace.api.revocation`). The work is
:mod:`cardiopace.services.session_setup`'s (a new session) and
:mod:`cardiopace.services.sessions`' (the rest).
"""

from __future__ import annotations

import io
from typing import Annotated, Any

import segno
from fastapi import APIRouter, Query, Request, status

from cardiopace.api.deps import CurrentClinician, DbSession, IdPath, OffsetQuery
from cardiopace.api.openapi import conflict, error
from cardiopace.api.session_schemas import (
    AlarmOut,
    ControlLogPage,
    MarkerIn,
    MarkerOut,
    SessionCreated,
    SessionIn,
    SessionOut,
)
from cardiopace.runtime.manager import SessionManager
from cardiopace.runtime.protocols import get_protocol
from cardiopace.science.physiology import hr_max
from cardiopace.science.presets import exercise_spec
from cardiopace.science.safety import CEILING_FRACTION
from cardiopace.services import sessions as service
from cardiopace.services.session_setup import NewSession
from cardiopace.services.session_setup import create_session as setup_session
from cardiopace.store import models as m

__all__ = ["router"]

router = APIRouter(prefix="/api/sessions", tags=["sessions"])

MAX_LOG_ROWS = 5000
"""Most control-log rows one page of ``GET /api/sessions/{id}/log`` returns."""


def _manager(request: Request) -> SessionManager:
    manager: SessionManager = request.app.state.manager
    return manager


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
    alarms = [_alarm_out(a).model_dump() for a in service.alarms_of(db, row.id)]
    notes = [
        MarkerOut(id=k.id, t=k.t, note=k.note, author=k.author)
        for k in (service.markers_of(db, row.id) if markers else ())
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


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses={404: error("No such subject, or registered device, of this clinician")},
)
def create_session(body: SessionIn, db: DbSession, me: CurrentClinician) -> SessionCreated:
    """Create a session for one of the clinician's subjects (state ``created``)."""
    row, token = setup_session(db, me, NewSession(**body.model_dump()))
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
    return [session_out(r, _manager(request), db) for r in service.list_sessions(db, me)]


@router.get("/{session_id}")
def get_session(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> SessionOut:
    """State, phase, latest values, alarms and markers of one session."""
    row = service.read_session(db, me, session_id)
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
    page = service.read_log(db, me, session_id, offset, limit)
    return ControlLogPage(items=page.items, total=page.total, offset=page.offset, limit=page.limit)


async def _action(
    request: Request, db: DbSession, me: CurrentClinician, session_id: int, action: service.Action
) -> SessionOut:
    manager = _manager(request)
    row = await service.act(db, me, manager, session_id, action)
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
    marker = service.add_marker(db, me, _manager(request), session_id, body.note)
    return {"id": marker.id, "t": marker.t, "note": marker.note, "author": marker.author}


@router.post("/{session_id}/alarms/{alarm_id}/ack")
def ack_alarm(
    session_id: IdPath, alarm_id: IdPath, db: DbSession, me: CurrentClinician
) -> AlarmOut:
    """Acknowledge an alarm."""
    return _alarm_out(service.ack_alarm(db, me, session_id, alarm_id))


@router.post("/{session_id}/share-token")
def new_share_link(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> dict[str, Any]:
    """A new share token for the subject screen (the old link stops working, and screens
    open with it are closed), with the screen's URL and a QR code of it (SVG)."""
    token = service.renew_share_token(db, me, _manager(request).bus, session_id)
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
    raw = await request.body()
    return service.import_vo2(db, me, session_id, raw, t_offset_s)


@router.get("/{session_id}/vo2-measurements")
def get_vo2(session_id: IdPath, db: DbSession, me: CurrentClinician) -> dict[str, Any]:
    """The attached VO2 averaged on the session's 10-s ticks (``t``, ``vo2`` with null
    where no breath) and its comparison with VO2_est."""
    grid = service.read_vo2(db, me, session_id)
    return {"t": grid.t, "vo2": grid.vo2, "comparison": grid.comparison}
