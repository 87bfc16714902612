"""The WebSockets: the clinician's live view, the subject's cues, device ingest.

Authentication happens on the handshake, before ``accept``: the token comes as
``?token=`` (or the session cookie for the clinician), and a browser's ``Origin`` must be
one of the allowed origins. A refused handshake is closed with a code that says why:

- 4401: no token, or a token that is not valid for this socket; also, on an open cue or
  ingest socket, when its share or device token is replaced (rotated, or the device
  deleted: :mod:`cardiopace.api.revocation`), after which nothing it sends is acted on;
- 4403: the ``Origin`` is not allowed;
- 4404: no such session for this clinician (another clinician's session looks missing),
  or no live session for this device; on an open ingest socket, once its session has
  ended (the message that found it ended is answered ``closed`` first);
- 1009: a message too large; 1008: a message that breaks the rules (bad JSON, schema,
  rate): ingest replies with an error message first and closes only after repeated abuse.

``/ws/sessions/{id}/live`` (clinician): a ``backfill`` message with the session so far
(its state, every control-log row and every marker), then every ``samples``, ``tick``, ``alarm``,
``marker``, ``stored`` and ``state`` message as it happens. ``/ws/sessions/{id}/cues`` (subject
screen, share token): the current cue, then each new one; the screen may send
``{"type": "stop"}`` (the subject's stop button). ``/ws/ingest`` (device token): JSON
messages of samples, each answered, once its records are committed, with
``{"type": "accepted", "accepted": n, "duplicates": d, "refused": r}`` (``n`` records
stored; ``d`` already delivered: a resend; ``r`` refused by the session, out of order or
stamped ahead) or an error (``not-stored``: not committed in time, send it again). With several
processes (Redis), a device may connect to any of them: a process that does not run its
session relays each message to the one that does, and closes with 1013 (try again later)
when that one cannot be reached.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any

import sqlalchemy as sa
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketState

from cardiopace.api.auth import ws_token
from cardiopace.api.csrf import check_ws_origin
from cardiopace.api.revocation import (
    TokenWatch,
    access_token_topic,
    device_token_topic,
    share_token_topic,
)
from cardiopace.api.schemas import MAX_JSON_ID
from cardiopace.api.security import TokenError, access_token_expiry, hash_token
from cardiopace.runtime.bus import Subscription, cues_topic, live_topic, marker_message
from cardiopace.runtime.manager import SessionManager
from cardiopace.services.audit import audit
from cardiopace.services.auth import (
    clinician_from_token,
    device_from_token,
    session_from_share_token,
    token_revoked,
)
from cardiopace.services.sessions import LOG_COLUMNS
from cardiopace.settings import Settings
from cardiopace.store import models as m

__all__ = ["MAX_CLIENT_MESSAGE_BYTES", "router"]

_log = logging.getLogger(__name__)

router = APIRouter(tags=["websockets"])

MAX_CLIENT_MESSAGE_BYTES = 4096
"""Largest message a clinician or subject socket accepts (they only send small commands)."""


def _state(ws: WebSocket) -> tuple[Settings, Any, SessionManager]:
    app = ws.app
    return app.state.settings, app.state.sessionmaker, app.state.manager


async def _refuse(ws: WebSocket, code: int, reason: str) -> None:
    """Refuse a handshake with a close code the client can read: accept, then close at
    once (nothing is sent). A close before the accept reaches a browser as an HTTP 403,
    which carries no code, and the cue page could not tell a link that is no longer
    valid (4401) from a server it cannot reach."""
    with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError):
        await ws.accept()
        await ws.close(code=code, reason=reason)


def _json_default(x: Any) -> Any:
    if hasattr(x, "isoformat"):
        return x.isoformat()
    return str(x)


def _clean(value: Any) -> Any:
    if isinstance(value, float) and value != value:  # NaN
        return None
    if isinstance(value, float) and value in (float("inf"), float("-inf")):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


async def _send(ws: WebSocket, msg: dict[str, Any]) -> None:
    await ws.send_text(json.dumps(_clean(msg), allow_nan=False, default=_json_default))


_BINARY_REFUSED = "binary frames are not accepted: send JSON text"


class _BinaryFrame(Exception):
    """The peer sent a binary frame: every socket here speaks JSON text only."""


async def _receive_text(ws: WebSocket) -> str:
    """The next text frame (Starlette's ``receive_text`` fails with a KeyError on a binary
    one).

    Raises
    ------
    WebSocketDisconnect
        When the peer has gone.
    _BinaryFrame
        On a binary frame.
    """
    message = await ws.receive()
    if message["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(message.get("code", 1000), message.get("reason"))
    text = message.get("text")
    if text is None:
        raise _BinaryFrame
    return str(text)


async def _refuse_binary(ws: WebSocket) -> None:
    """Say why, then close with 1003 (unsupported data, RFC 6455 section 7.4.1)."""
    with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError):
        await _send(ws, {"type": "error", "code": "binary", "message": _BINARY_REFUSED})
    await _close(ws, 1003, _BINARY_REFUSED)


async def _reader(ws: WebSocket, on_message: Any) -> None:
    while True:
        try:
            text = await _receive_text(ws)
        except _BinaryFrame:
            await _refuse_binary(ws)
            return
        if len(text) > MAX_CLIENT_MESSAGE_BYTES:
            await ws.close(code=1009, reason="message too large")
            return
        await on_message(text)


_SHARE_REPLACED = "this share link was replaced: open the new one"
_DEVICE_REPLACED = "this device token was replaced: pair the device again"
_SIGNED_OUT = "signed out: sign in again"


async def _close(ws: WebSocket, code: int, reason: str) -> None:
    """Close unless already closing: two tasks may both decide to close one socket. A
    socket not yet accepted is refused with the same code."""
    if ws.application_state != WebSocketState.DISCONNECTED:
        # the state turns DISCONNECTED before close's first await, so no second close follows
        with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError):
            await ws.close(code=code, reason=reason)


async def _close_when_revoked(ws: WebSocket, watch: TokenWatch, reason: str) -> None:
    await watch.wait()
    await _close(ws, 4401, reason)


async def _serve(
    ws: WebSocket,
    sub: Subscription,
    on_message: Any = None,
    *,
    expires_at: float | None = None,
    watch: TokenWatch | None = None,
    revoked_reason: str = "",
) -> None:
    """Pump ``sub`` to the socket and feed what it sends to ``on_message`` until either side
    ends; with ``expires_at`` (Unix s, the token's expiry), close with 4401 then; with
    ``watch``, close with 4401 and ``revoked_reason`` once the token is replaced."""

    async def ignore(_text: str) -> None:
        return None

    async def expire(at: float) -> None:
        await asyncio.sleep(max(0.0, at - time.time()))
        await ws.close(code=4401, reason="token expired: sign in again")

    pump = asyncio.ensure_future(_pump_clean(ws, sub))
    read = asyncio.ensure_future(_reader(ws, on_message or ignore))
    tasks = {pump, read}
    if expires_at is not None:
        tasks.add(asyncio.ensure_future(expire(expires_at)))
    if watch is not None:
        tasks.add(asyncio.ensure_future(_close_when_revoked(ws, watch, revoked_reason)))
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        sub.close()
        for task in tasks:
            task.cancel()
        # the handler itself may be cancelled (the server closing the connection): the two
        # tasks are cancelled already, and the cancellation must not escape the endpoint
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.shield(asyncio.gather(*tasks, return_exceptions=True))
        with contextlib.suppress(Exception):
            await ws.close()


async def _pump_clean(ws: WebSocket, sub: Subscription) -> None:
    while True:
        msg = await sub.get()
        await _send(ws, msg)
        if msg.get("type") == "end":
            return


@router.websocket("/ws/sessions/{session_id}/live")
async def live(ws: WebSocket, session_id: int) -> None:
    """The clinician's live view of one of their sessions."""
    settings, sessionmaker, manager = _state(ws)
    if not check_ws_origin(ws, settings):
        await _refuse(ws, 4403, "origin not allowed")
        return
    token = ws_token(ws)

    def authorise() -> tuple[int | None, dict[str, Any] | None]:
        with sessionmaker() as db:
            clinician = clinician_from_token(db, settings, token)
            if clinician is None or token is None:
                return None, None
            # an id no session can have (beyond what JSON and the store hold) is missing
            row = db.get(m.ExerciseSession, session_id) if 1 <= session_id <= MAX_JSON_ID else None
            if row is None or row.owner_id != clinician.id:
                return clinician.id, None
            audit(db, clinician, "session.live", "session", session_id)
            db.commit()
            cols = [getattr(m.ControlLogEntry, c) for c in LOG_COLUMNS]
            log = [
                dict(zip(LOG_COLUMNS, r, strict=True))
                for r in db.execute(
                    sa.select(*cols)
                    .where(m.ControlLogEntry.session_id == session_id)
                    .order_by(m.ControlLogEntry.tick)
                ).all()
            ]
            return clinician.id, {"state": row.state, "phase": row.phase, "log": log}

    clinician_id, backfill = await run_in_threadpool(authorise)
    if clinician_id is None:
        await _refuse(ws, 4401, "a clinician token is required")
        return
    if backfill is None:
        await _refuse(ws, 4404, "no such session")
        return
    assert token is not None  # authorised by it
    try:
        # the token bounds the stream as it bounds each request
        expires_at = access_token_expiry(settings, token)
    except TokenError:  # expired in the meantime
        await _refuse(ws, 4401, "a clinician token is required")
        return
    signed_in = token

    async def serve(watch: TokenWatch) -> None:
        # subscribe before the backfill is sent, so nothing falls between the two
        sub = manager.bus.subscribe(live_topic(session_id))
        try:
            await ws.accept()
            view = await run_in_threadpool(manager.live_view, session_id)
            backfill["markers"] = await run_in_threadpool(_markers, sessionmaker, session_id)
        except BaseException:  # a socket gone, or the store failing: no subscription left
            sub.close()
            raise
        snapshot = view.snapshot if view is not None else None
        try:
            await _send(ws, {"type": "backfill", "session": snapshot, **backfill})
        except (WebSocketDisconnect, RuntimeError):
            sub.close()
            return
        await _serve(ws, sub, expires_at=expires_at, watch=watch, revoked_reason=_SIGNED_OUT)

    # a sign-out (POST /api/auth/logout) of this token closes the stream too
    await _while_token_valid(
        ws,
        manager,
        sessionmaker,
        access_token_topic(clinician_id),
        hash_token(token),
        lambda db: not token_revoked(db, signed_in),
        "a clinician token is required",
        serve,
    )


def _markers(sessionmaker: Any, session_id: int) -> list[dict[str, Any]]:
    """The session's markers as live messages. The live socket reads them once
    subscribed: a marker stored meanwhile comes in both (the page keeps one of each id),
    none in neither (a page that resumes a session reconnects after the runtime stored
    its resume marker)."""
    with sessionmaker() as db:
        return [
            marker_message(k.id, k.t, k.note, k.author)
            for k in db.scalars(m.Marker.timeline(session_id))
        ]


@router.websocket("/ws/sessions/{session_id}/cues")
async def cues(ws: WebSocket, session_id: int) -> None:
    """The subject screen: cues only, with the session's share token."""
    await _cues(ws, session_id)


@router.websocket("/ws/cues")
async def cues_by_token(ws: WebSocket) -> None:
    """The subject screen by its share token alone (the cue page knows only the token)."""
    await _cues(ws, None)


async def _cues(ws: WebSocket, wanted: int | None) -> None:
    settings, sessionmaker, manager = _state(ws)
    if not check_ws_origin(ws, settings):
        await _refuse(ws, 4403, "origin not allowed")
        return
    token = ws.query_params.get("token")

    def authorise() -> int | None:
        with sessionmaker() as db:
            row = session_from_share_token(db, token)
            if row is None or (wanted is not None and row.id != wanted):
                return None
            return int(row.id)

    found = await run_in_threadpool(authorise)
    if found is None or token is None:
        await _refuse(ws, 4401, "this session's share token is required")
        return
    session_id = found
    token_hash = hash_token(token)
    stored = sa.select(m.ExerciseSession.share_token_hash).where(m.ExerciseSession.id == session_id)
    await _while_token_valid(
        ws,
        manager,
        sessionmaker,
        share_token_topic(session_id),
        token_hash,
        lambda db: db.scalar(stored) == token_hash,
        "this session's share token is required",
        lambda watch: _serve_cues(ws, manager, session_id, watch),
    )


async def _while_token_valid(
    ws: WebSocket,
    manager: SessionManager,
    sessionmaker: Any,
    topic: str,
    token_hash: str,
    valid: Callable[[Session], bool],
    refusal: str,
    serve: Callable[[TokenWatch], Awaitable[None]],
) -> None:
    """Serve ``ws`` for as long as ``valid(db)`` holds (the database still holds
    ``token_hash``, or has not signed it out): a rotation or sign-out announced on
    ``topic``, or seen by the watch's re-check, revokes it.

    The watch starts before the socket is accepted, and the hash is looked at again once
    watching: a rotation between the first look-up and the subscription would otherwise
    go unseen.
    """

    async def still_valid() -> bool:
        def check() -> bool:
            with sessionmaker() as db:
                return bool(valid(db))

        return await run_in_threadpool(check)

    watch = TokenWatch(manager.bus, topic, token_hash, still_valid=still_valid)
    try:
        if not await still_valid():
            await _refuse(ws, 4401, refusal)
            return
        await serve(watch)
    finally:
        watch.close()


async def _serve_cues(
    ws: WebSocket, manager: SessionManager, session_id: int, watch: TokenWatch
) -> None:
    sub = manager.bus.subscribe(cues_topic(session_id), maxsize=50)
    await ws.accept()
    view = await run_in_threadpool(manager.live_view, session_id)
    first: dict[str, Any] = {"type": "hello", "session_id": session_id}
    if view is not None:
        first["state"] = view.state
        first["unit"] = view.unit
    await _send(ws, first)

    async def on_message(text: str) -> None:
        if watch.revoked:
            # an old link's socket: its stop must not end the session; the close follows
            await _close(ws, 4401, _SHARE_REPLACED)
            return
        try:
            msg = json.loads(text)
        except json.JSONDecodeError:
            await _send(ws, {"type": "error", "message": "messages must be JSON"})
            return
        if isinstance(msg, dict) and msg.get("type") == "stop":
            # here or in another server process; a session not running is left alone
            await manager.stop_running(session_id, "subject")
            await _send(ws, {"type": "stopped"})
        else:
            await _send(ws, {"type": "error", "message": 'the only command is {"type": "stop"}'})

    await _serve(ws, sub, on_message, watch=watch, revoked_reason=_SHARE_REPLACED)


@router.websocket("/ws/ingest")
async def ingest(ws: WebSocket) -> None:
    """Device ingest with a device token, into the live session that uses the device."""
    settings, sessionmaker, manager = _state(ws)
    if not check_ws_origin(ws, settings):
        await _refuse(ws, 4403, "origin not allowed")
        return
    token = ws.query_params.get("token")

    def authorise() -> tuple[int, int | None] | None:
        with sessionmaker() as db:
            device = device_from_token(db, token)
            if device is None:
                return None
            running = db.scalars(
                sa.select(m.ExerciseSession.id)
                .where(m.ExerciseSession.device_id == device.id)
                .where(m.ExerciseSession.state == "running")
                .order_by(m.ExerciseSession.id.desc())
            ).first()
            return int(device.id), (None if running is None else int(running))

    found = await run_in_threadpool(authorise)
    if found is None or token is None:
        await _refuse(ws, 4401, "a device token is required")
        return
    device_id, running_sid = found
    device_hash = hash_token(token)
    device_stored = sa.select(m.Device.token_hash).where(m.Device.id == device_id)
    await _while_token_valid(
        ws,
        manager,
        sessionmaker,
        device_token_topic(device_id),
        device_hash,
        lambda db: db.scalar(device_stored) == device_hash,
        "a device token is required",
        lambda watch: _ingest(ws, manager, device_id, running_sid, watch),
    )


async def _ingest(
    ws: WebSocket,
    manager: SessionManager,
    device_id: int,
    running_sid: int | None,
    watch: TokenWatch,
) -> None:
    runner = next((r for r in manager.runners.values() if r.config.device_id == device_id), None)
    # another member runs the session: relay each message to it (the cluster's commands),
    # so a phone may reach any process behind a load balancer
    if (
        runner is None
        and running_sid is not None
        and manager.cluster is not None
        and await manager.cluster.owner(running_sid) is not None
    ):
        remote = _ingest_remote(ws, manager, running_sid, device_id, watch)
        if await _until_revoked(ws, watch, remote):
            from cardiopace.runtime.manager import SessionError

            with contextlib.suppress(SessionError):  # the owner notes the device gone
                await manager.forward_ingest(running_sid, device_id, None)
        return
    push = getattr(runner.device, "push_json", None) if runner is not None else None
    if runner is None or push is None:
        await _refuse(ws, 4404, "no live session uses this device")
        return
    if await _until_revoked(ws, watch, _ingest_local(ws, manager, runner, watch)):
        from cardiopace.devices.base import DeviceFault

        # the data stop on purpose, but the clinician should know why they stopped
        runner.on_fault(DeviceFault("disconnected", "the device's token was replaced"))


async def _until_revoked(ws: WebSocket, watch: TokenWatch, work: Coroutine[Any, Any, None]) -> bool:
    """Run ``work`` (an ingest loop) until it ends or the token is replaced; then close the
    socket with 4401 and answer True. The loop is cancelled rather than closed under it, so
    no send of it races the close."""
    job = asyncio.ensure_future(work)
    stop = asyncio.ensure_future(watch.wait())
    try:
        await asyncio.wait({job, stop}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (job, stop):
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.shield(asyncio.gather(job, stop, return_exceptions=True))
    error = None if job.cancelled() else job.exception()
    if error is not None:
        raise error
    if watch.revoked:
        await _close(ws, 4401, _DEVICE_REPLACED)
        return True
    return False


async def _ingest_local(
    ws: WebSocket, manager: SessionManager, runner: Any, watch: TokenWatch
) -> None:
    """Ingest into a session this process runs."""
    await ws.accept()
    errors = 0
    try:
        while True:
            text = await _receive_text(ws)
            if watch.revoked:
                return  # sent with a replaced token: not taken (the caller closes)
            reply = await manager.ingest(runner, text)
            errors = await _answer_ingest(ws, reply, errors)
            if reply.get("error") == "closed":
                # the session has ended: nothing more is taken, and the phone hears so
                await ws.close(code=4404, reason="the session has ended")
                return
            if errors >= _MAX_INGEST_ERRORS:
                await ws.close(code=1008, reason="too many invalid messages")
                return
    except (WebSocketDisconnect, _BinaryFrame) as exc:
        # the phone may reconnect (a pocket, a tunnel): a technical alarm, not the end of
        # the device; the no-HR rule takes over if the data stay away
        from cardiopace.devices.base import DeviceFault

        why = "the device's websocket closed"
        if isinstance(exc, _BinaryFrame):
            await _refuse_binary(ws)
            why = "the device sent a binary frame: its websocket was closed"
        runner.on_fault(DeviceFault("disconnected", why))
        return


_MAX_INGEST_ERRORS = 20  # refused messages in a row before an ingest socket is closed


async def _ingest_remote(
    ws: WebSocket, manager: SessionManager, sid: int, device_id: int, watch: TokenWatch
) -> None:
    """Ingest for a session another member runs: each message is handed to the owner
    (:meth:`SessionManager.forward_ingest`), which parses and takes it and answers as a
    local ingest would. When the owner cannot be reached (it died; a member takes the
    session over within the lease's ttl) the socket closes with 1013 (try again later):
    the phone page keeps what was not accepted and reconnects."""
    from cardiopace.devices.websocket import MAX_MESSAGE_BYTES
    from cardiopace.runtime.manager import SessionError

    await ws.accept()
    errors = 0
    try:
        while True:
            text = await _receive_text(ws)
            if watch.revoked:
                return  # sent with a replaced token: not forwarded (the caller closes)
            if len(text.encode()) > MAX_MESSAGE_BYTES:
                reply: dict[str, Any] = {
                    "error": "too-large",
                    "message": f"message larger than {MAX_MESSAGE_BYTES} bytes",
                }
            else:
                try:
                    reply = await manager.forward_ingest(sid, device_id, text)
                except SessionError as exc:
                    if exc.code != "conflict":  # the owner refused: not a transient fault
                        await ws.close(code=1008, reason=str(exc)[:120])
                        return
                    _log.warning("ingest for session %s: the owner is unreachable: %s", sid, exc)
                    await ws.close(code=1013, reason="the session's process is unreachable")
                    return
            errors = await _answer_ingest(ws, reply, errors)
            if reply.get("error") == "closed":
                await ws.close(code=4404, reason="the session has ended")
                return
            if errors >= _MAX_INGEST_ERRORS:
                await ws.close(code=1008, reason="too many invalid messages")
                return
    except (WebSocketDisconnect, _BinaryFrame) as exc:
        if isinstance(exc, _BinaryFrame):
            await _refuse_binary(ws)
        with contextlib.suppress(SessionError):
            await manager.forward_ingest(sid, device_id, None)
        return


async def _answer_ingest(ws: WebSocket, reply: dict[str, Any], errors: int) -> int:
    """Send a device its message's answer (:meth:`SessionManager.ingest`); the count of
    refused messages in a row after it (``not-stored`` is the server's delay, not the
    client's fault: it counts not)."""
    from cardiopace.runtime.manager import NOT_STORED

    if "error" in reply:
        code = str(reply["error"])
        await _send(ws, {"type": "error", "code": code, "message": reply.get("message")})
        return errors if code == NOT_STORED else errors + 1
    await _send(
        ws,
        {
            "type": "accepted",
            "accepted": int(reply.get("accepted", 0)),
            "duplicates": int(reply.get("duplicates", 0)),
            "refused": int(reply.get("refused", 0)),
        },
    )
    return 0
