"""The load bench's client: the sessions created, started and watched through the API.

:func:`drive` creates N subjects and simulated sessions through the first server, connects
one clinician live WebSocket per session, starts each session and switches its loop on,
and reads each socket until its session ends, while it times
``GET /api/health`` on every server and :class:`~cardiopace.bench.service.ProcSampler`
samples their processes (see :mod:`cardiopace.bench.load` for the figures).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import Sequence
from typing import Any

from cardiopace.bench.load_report import Watch
from cardiopace.bench.service import REST_S, LoadBenchError, ProcSampler, Server, post

__all__ = ["drive"]

_EXERCISE_BPM = 110.0
_HEALTH_PERIOD_S = 0.1
_STOP_GRACE_S = 20.0


def _session_body(subject_id: int, i: int, time_scale: float, duration_s: float | None) -> Any:
    body: dict[str, Any] = {
        "subject_id": subject_id,
        "exercise": "cycling",
        "protocol": "hr-thesis",
        "controller": "adaptive-hinf",
        # both virtual subjects and a seed per session, so the sessions do not move in
        # lock-step (identical sessions would redesign their controllers at the same tick)
        "device": {
            "kind": "simulated",
            "subject": "S1" if i % 2 == 0 else "S2",
            "seed": i,
            "time_scale": time_scale,
        },
        "time_scale": time_scale,
    }
    if duration_s is not None:
        body["protocol"] = "constant"
        body["phases"] = [
            {"name": "rest", "duration_s": REST_S, "target_bpm": None},
            {"name": "exercise", "duration_s": duration_s - REST_S, "target_bpm": _EXERCISE_BPM},
        ]
    return body


async def _poll_health(base_url: str, stop: asyncio.Event, out: list[float]) -> int:
    """Poll ``/api/health`` every 100 ms until ``stop``; latencies (ms) into ``out``."""
    import httpx2

    failures = 0
    async with httpx2.AsyncClient(base_url=base_url, timeout=10.0) as http:
        next_t = time.perf_counter()
        while not stop.is_set():
            t = time.perf_counter()
            try:
                r = await http.get("/api/health")
                if r.status_code == 200:
                    out.append(1000.0 * (time.perf_counter() - t))
                else:
                    failures += 1
            except httpx2.HTTPError:
                failures += 1
            # a fixed 100-ms grid; a late answer starts the next poll at once, not a burst
            next_t = max(next_t + _HEALTH_PERIOD_S, time.perf_counter())
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(next_t - time.perf_counter()):
                    await stop.wait()
    return failures


async def _read_live(conn: Any, watch: Watch) -> None:
    from websockets.exceptions import ConnectionClosed

    try:
        async for raw in conn:
            now = time.time()
            watch.messages += 1
            msg = json.loads(raw)
            kind = msg.get("type")
            if kind == "samples":
                recv = msg.get("received_at")
                if isinstance(recv, int | float):
                    watch.latencies_ms.append(1000.0 * (now - recv))
                watch.ws_rr += len(msg.get("rr") or ())
            elif kind == "alarm" and msg.get("action") == "raised":
                watch.alarms[str(msg.get("kind"))] += 1
            elif kind == "state":
                watch.final = msg
                watch.ended_at = now
                return
    except ConnectionClosed as exc:
        watch.error = f"live socket closed before the session ended: {exc}"
        return
    watch.error = "live socket closed before the session ended"


async def drive(
    servers: Sequence[Server],
    n: int,
    email: str,
    password: str,
    time_scale: float,
    duration_s: float | None,
    session_s: float,
    extra_pids: Sequence[int] = (),
) -> dict[str, Any]:
    """Create, watch and run the sessions. With several servers, session ``i`` is started
    through server ``i mod k`` (which then runs it) and watched through the next one, so
    that every measured sample crosses the bus between processes."""
    import httpx2

    clients = [httpx2.AsyncClient(base_url=s.base_url, timeout=60.0) for s in servers]
    async with contextlib.AsyncExitStack() as stack:
        for c in clients:
            await stack.enter_async_context(c)
        http = clients[0]
        login = {"email": email, "password": password}
        token = (await post(http, "/api/auth/login", login, {}, 200))["access_token"]
        headers = {"Authorization": f"Bearer {token}"}
        sids = await _create_sessions(http, headers, n, time_scale, duration_s)
        conns = await _open_live(servers, sids, token)
        try:
            watches = await _backfilled(conns, sids)
            meters = _Meters(servers, extra_pids)
            return await _run_sessions(
                clients, conns, watches, headers, meters, session_s / time_scale
            )
        finally:
            for conn in conns:
                with contextlib.suppress(Exception):
                    await conn.close()


async def _create_sessions(
    http: Any, headers: dict[str, str], n: int, time_scale: float, duration_s: float | None
) -> list[int]:
    """Create ``n`` subjects and a simulated session for each; the session ids."""
    sids: list[int] = []
    for i in range(n):
        subject = {
            "name": f"Load subject {i + 1}",
            "age": 30 + i % 30,
            "sex": "female" if i % 2 else "male",
            "mass_kg": 70.0,
            "height_cm": 175.0,
        }
        subject_id = (await post(http, "/api/subjects", subject, headers, 201))["id"]
        body = _session_body(subject_id, i, time_scale, duration_s)
        sids.append(int((await post(http, "/api/sessions", body, headers, 201))["id"]))
    return sids


async def _open_live(servers: Sequence[Server], sids: Sequence[int], token: str) -> list[Any]:
    """Connect each session's live socket through the server after the one that runs it."""
    from websockets.asyncio.client import connect

    k = len(servers)
    # connected before the sessions start, so that every samples message is seen
    ws_bases = [s.base_url.replace("http://", "ws://", 1) for s in servers]
    return list(
        await asyncio.gather(
            *(
                # no client pings: a server that falls seconds behind must not have its
                # sockets closed for a late pong, which would be an artefact of the client
                connect(
                    f"{ws_bases[(i + 1) % k]}/ws/sessions/{sid}/live?token={token}",
                    open_timeout=30,
                    ping_interval=None,
                )
                for i, sid in enumerate(sids)
            )
        )
    )


async def _backfilled(conns: Sequence[Any], sids: Sequence[int]) -> list[Watch]:
    """Read each socket's backfill message; a watch per session."""
    for conn in conns:
        backfill = json.loads(await conn.recv())
        if backfill.get("type") != "backfill":
            raise LoadBenchError(f"expected a backfill message, got {backfill!r:.200}")
    return [Watch(sid) for sid in sids]


class _Meters:
    """The health polls of every server and the CPU and memory samplers of the processes."""

    def __init__(self, servers: Sequence[Server], extra_pids: Sequence[int]) -> None:
        self.servers = servers
        self.extra_pids = extra_pids
        self.health: list[float] = []
        self.samplers: list[ProcSampler] = []
        self.others: list[ProcSampler] = []
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Future[int]] = []

    def start(self) -> None:
        """Start polling ``/api/health`` on every server and sampling every process."""
        self._tasks = [
            asyncio.ensure_future(_poll_health(s.base_url, self._stop, self.health))
            for s in self.servers
        ]
        self.samplers = [ProcSampler(s.proc.pid) for s in self.servers]
        self.others = [ProcSampler(pid) for pid in self.extra_pids]
        for smp in (*self.samplers, *self.others):
            smp.start()

    async def stop(self) -> int:
        """Stop the polls and the samplers; the number of failed health polls."""
        self._stop.set()
        failures = sum(await asyncio.gather(*self._tasks))
        for smp in (*self.samplers, *self.others):
            smp.stop()
        return failures


async def _run_sessions(
    clients: Sequence[Any],
    conns: Sequence[Any],
    watches: list[Watch],
    headers: dict[str, str],
    meters: _Meters,
    wall_s: float,
) -> dict[str, Any]:
    """Start every session, read the sockets until each ends; the run's raw figures."""
    readers = [asyncio.ensure_future(_read_live(c, w)) for c, w in zip(conns, watches, strict=True)]
    meters.start()
    t0 = time.time()
    cpu0 = time.process_time()
    await _start_sessions(clients, watches, headers)
    # generous: an overloaded server runs late, and that is to be measured, not cut
    timed_out = await _await_ends(readers, watches, clients[0], headers, 3.0 * wall_s + 120.0)
    ended = [w.ended_at for w in watches if w.ended_at is not None]
    t1 = max(ended) if ended else time.time()
    client_cpu_s = time.process_time() - cpu0
    health_failures = await meters.stop()
    return {
        "watches": watches,
        "health": meters.health,
        "health_failures": health_failures,
        "samplers": meters.samplers,
        "others": meters.others,
        "wall_s": t1 - t0,
        "client_cpu_s": client_cpu_s,
        "timed_out": timed_out,
    }


async def _start_sessions(
    clients: Sequence[Any], watches: Sequence[Watch], headers: dict[str, str]
) -> None:
    """Start each session through the server that runs it, and switch its loop on."""
    k = len(clients)
    for i, w in enumerate(watches):
        owner = clients[i % k]
        await post(owner, f"/api/sessions/{w.session_id}/start", None, headers, 200)
        # right after its start: an overloaded server can take seconds per request,
        # and a loop-on sent after all N starts could find a session already ended.
        # A refusal is a finding of the run, not a reason to abandon it.
        try:
            await post(owner, f"/api/sessions/{w.session_id}/loop-on", None, headers, 200)
        except LoadBenchError as exc:
            w.setup_errors.append(str(exc))


async def _await_ends(
    readers: Sequence[asyncio.Future[None]],
    watches: Sequence[Watch],
    http: Any,
    headers: dict[str, str],
    deadline_s: float,
) -> bool:
    """Wait for every session's end; stop those not ended by ``deadline_s``. Whether any was."""
    import httpx2

    _, pending = await asyncio.wait(readers, timeout=deadline_s)
    if not pending:
        return False
    for w in watches:
        if w.final is None:
            with contextlib.suppress(httpx2.HTTPError, LoadBenchError):
                await post(http, f"/api/sessions/{w.session_id}/stop", None, headers, 200)
    _, pending = await asyncio.wait(pending, timeout=_STOP_GRACE_S)
    for task in pending:
        task.cancel()
    for w in watches:
        if w.final is None and w.error is None:
            w.error = "no final state within the deadline"
    return True
