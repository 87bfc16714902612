"""The session manager: starts, stops and tracks one runner task per live session.

It is the runtime's entry point for the API. At start-up it marks every session that was
``running`` when the last process died as ``interrupted`` (its data stay as they were).
An interrupted session can be resumed (a new runner continues from its last logged
time, with its measured HR_rest, the last identified model and its last cue, which its
first cue is rate limited from) or ended.

With a :class:`~cardiopace.runtime.cluster.Cluster` (several processes on one database and
one Redis), a session runs in the process holding its lease. Nothing is interrupted at
start-up: a session left ``running`` by a dead process is *taken over* by a member that
finds it without a lease (resumed from its last logged tick, as above, with no clinician
needed), and a graceful shutdown hands its sessions over the same way. Commands to a
session another process runs (stop, loop on/off) are forwarded to it, and its live view
(:meth:`SessionManager.live_view`) is read from the cluster.

Each runner of a cluster session carries its lease's :class:`~cardiopace.runtime.cluster.Fence`:
its store writes are committed only while the fence is valid (checked in the writer's
thread), and once the fence fails (lease lost, or not renewed in time) the runner is
abandoned: cancelled without storing an end, the session left ``running`` for a member to
take over, this one included once its renewals succeed again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from cardiopace.devices.base import DeviceClient
from cardiopace.runtime.bus import Bus
from cardiopace.runtime.cluster import Cluster, Fence, RemoteCallError
from cardiopace.runtime.errors import SessionError
from cardiopace.runtime.session import RunnerConfig, SessionRunner
from cardiopace.runtime.start_config import (
    check_device_free,
    load_session,
    resume_info,
    runner_config,
)
from cardiopace.runtime.writer import FenceLike, StoreWriter
from cardiopace.science.controllers import Controller
from cardiopace.store import models as m

__all__ = ["INGEST_STORE_WAIT_S", "NOT_STORED", "LiveView", "SessionError", "SessionManager"]

_log = logging.getLogger(__name__)

#: How long a loop on / off waits for its store write before it answers, s (wall).
_LOOP_STORE_WAIT_S = 5.0
INGEST_STORE_WAIT_S = 8.0
"""Longest wait, s of wall time, for a device message's records to be committed before
its answer: past it the message is answered ``not-stored`` (under the phone page's 10-s
reply timeout, so that the page hears it rather than giving the socket up)."""
NOT_STORED = "not-stored"
"""The ingest error code of a message whose records are not committed in time."""


@dataclass(frozen=True)
class LiveView:
    """What a running session looks like now, wherever it runs.

    Attributes
    ----------
    state : str
    loop_on : bool
    unit : str
        The exercise's cadence unit.
    snapshot : dict
        :meth:`SessionRunner.snapshot`.
    now : float, s
        The session clock now (extrapolated from the owner's last view when remote).
    remote : bool
        The session runs in another process.
    """

    state: str
    loop_on: bool
    unit: str
    snapshot: dict[str, Any]
    now: float
    remote: bool = False


def _view_of(runner: SessionRunner) -> dict[str, Any]:
    return {
        "state": runner.state,
        "loop_on": runner.loop_is_on,
        "unit": runner.unit,
        "snapshot": runner.snapshot(),
        "now": runner.clock.now(),
        "time_scale": runner.config.time_scale,
    }


def _default_device_factory(config: Mapping[str, Any]) -> DeviceClient:
    from cardiopace.devices.factory import make_device

    return make_device(config)


def _default_controller_factory(name: str) -> Controller:
    from cardiopace.runtime.design_worker import WORKER_EXECUTOR
    from cardiopace.science.registry import make_controller

    return make_controller(name, executor=WORKER_EXECUTOR)


class SessionManager:
    """Live sessions of this process.

    Parameters
    ----------
    sessionmaker : sqlalchemy.orm.sessionmaker
    bus : Bus
    device_factory : callable, optional
        ``factory(device_config) -> DeviceClient``.
    controller_factory : callable, optional
        ``factory(name) -> Controller``; tests inject failing controllers.
    flush_s : float, s
        Raw-sample batch period.
    cluster : Cluster, optional
        Membership of a cluster of processes (leases, takeover, forwarded commands); None
        for a process on its own.
    """

    def __init__(
        self,
        sessionmaker: sessionmaker[Session],
        bus: Bus,
        *,
        device_factory: Callable[[Mapping[str, Any]], DeviceClient] | None = None,
        controller_factory: Callable[[str], Controller] | None = None,
        flush_s: float = 0.5,
        cluster: Cluster | None = None,
    ) -> None:
        self.cluster = cluster
        self._cluster_task: asyncio.Task[None] | None = None
        self.takeovers = 0
        self.sessionmaker = sessionmaker
        self.bus = bus
        self.writer = StoreWriter(sessionmaker)
        self.device_factory = device_factory or _default_device_factory
        self.controller_factory = controller_factory or _default_controller_factory
        self.flush_s = flush_s
        self.runners: dict[int, SessionRunner] = {}
        self._tasks: dict[int, asyncio.Task[str]] = {}
        self._starting: set[int] = set()  # sessions between start() and their runner

    # -- lifecycle ---------------------------------------------------------------------

    async def startup(self) -> int:
        """Mark sessions left ``running`` by a dead process as ``interrupted``; returns how
        many. In a cluster, interrupt nothing: start the lease loop, which takes over the
        sessions no live process holds, and answer forwarded commands; returns 0."""
        if self.cluster is not None:
            loop = asyncio.get_running_loop()

            def on_fenced(fence: Fence) -> None:  # from the renewal thread
                with contextlib.suppress(RuntimeError):  # the loop is closed: nothing runs
                    loop.call_soon_threadsafe(self._fenced, fence)

            self.cluster.on_fenced = on_fenced
            self.cluster.serve(self._remote_command)
            self._cluster_task = asyncio.ensure_future(self._cluster_loop())
            return 0

        def job(db: Session) -> int:
            res = db.execute(
                sa.update(m.ExerciseSession)
                .where(m.ExerciseSession.state == "running")
                .values(state="interrupted")
            )
            return int(getattr(res, "rowcount", 0) or 0)

        n = await self.writer.submit(job)
        if n:
            _log.warning("%d session(s) were running when the server stopped: interrupted", n)
        return n

    async def shutdown(self) -> None:
        """Interrupt every live session (their data are flushed first). In a cluster, hand
        them over instead: their leases are released, and another member (or this one at
        its next start) resumes them."""
        if self._cluster_task is not None:
            self._cluster_task.cancel()
            await asyncio.gather(self._cluster_task, return_exceptions=True)
        if self.cluster is not None:
            for runner in self.runners.values():
                runner.abandoned = True
        tasks = list(self._tasks.values())
        runners = list(self.runners.values())
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        # a cancelled runner still stores its last batch and its state (shielded): wait
        # for that before the writer stops taking jobs
        waits = [asyncio.ensure_future(r.finished.wait()) for r in runners]
        if waits:
            await asyncio.wait(waits, timeout=15.0)
        if self.cluster is not None:
            for runner in runners:
                if runner.fence is not None and not runner.fence.is_valid():
                    continue  # fenced: the lease may be another's by now; it expires anyway
                with contextlib.suppress(Exception):
                    await self.cluster.release(runner.sid)
            await self.cluster.close()
        self.writer.close()

    # -- actions -----------------------------------------------------------------------

    async def start(
        self, session_id: int, *, resume: bool = False, takeover: bool = False
    ) -> SessionRunner:
        """Start (or resume an interrupted) session; in a cluster, take its lease first.

        ``takeover`` (the cluster's own use) resumes a session left ``running`` by a dead
        process, whose lease this process has just taken.

        Raises
        ------
        SessionError
            ``not_found``; ``conflict`` when it is not in a state that can start, or another
            process holds it; ``invalid`` when its device or protocol cannot be built.
        """
        if session_id in self.runners or session_id in self._starting:
            raise SessionError("conflict", f"session {session_id} is already running")
        # from here to its runner, a start of the same session is refused: two clicks at
        # once would otherwise both pass the stored state's check and run it twice
        self._starting.add(session_id)
        try:
            return await self._acquire_and_start(session_id, resume=resume, takeover=takeover)
        finally:
            self._starting.discard(session_id)

    async def _acquire_and_start(
        self, session_id: int, *, resume: bool, takeover: bool
    ) -> SessionRunner:
        """:meth:`start` once it holds the session's start: the lease, then the runner."""
        taken = takeover or self.cluster is None or await self.cluster.acquire(session_id)
        if not taken:
            raise SessionError(
                "conflict", f"session {session_id} is running in another server process"
            )
        fence = self.cluster.fence(session_id) if self.cluster is not None else None
        if self.cluster is not None and fence is None:
            raise SessionError("conflict", f"session {session_id}: its lease was lost")
        try:
            return await self._start(
                session_id, resume=resume or takeover, takeover=takeover, fence=fence
            )
        except BaseException:
            if self.cluster is not None:
                with contextlib.suppress(Exception):
                    await self.cluster.release(session_id)
            raise

    async def _start(
        self, session_id: int, *, resume: bool, takeover: bool, fence: Fence | None = None
    ) -> SessionRunner:
        def load(db: Session) -> tuple[RunnerConfig, Mapping[str, Any]]:
            row, subject = load_session(db, session_id)
            want = "running" if takeover else "interrupted" if resume else "created"
            if row.state != want:
                verb = "resume" if resume else "start"
                raise SessionError(
                    "conflict", f"session {session_id} is {row.state}: only a {want} one can {verb}"
                )
            check_device_free(db, row)
            info = resume_info(db, session_id, takeover=takeover) if resume else None
            return runner_config(row, subject, resume=info, flush_s=self.flush_s)

        cfg, device_cfg = await self.writer.submit(load)
        in_use = next(
            (sid for sid, r in self.runners.items() if r.config.device_id == cfg.device_id),
            None,
        )
        if cfg.device_id is not None and in_use is not None:
            raise SessionError(
                "conflict", f"device {cfg.device_id} feeds session {in_use}, which is running"
            )
        try:
            device = self.device_factory(device_cfg)
        except (ValueError, TypeError) as exc:
            raise SessionError("invalid", f"session {session_id}: device: {exc}") from exc
        runner = SessionRunner(
            cfg, device, self.writer, self.bus, self.controller_factory, fence=fence
        )
        self.runners[session_id] = runner
        task = asyncio.ensure_future(runner.run())
        self._tasks[session_id] = task
        task.add_done_callback(lambda _t: self._forget(session_id))
        return runner

    def _forget(self, session_id: int) -> None:
        runner = self.runners.pop(session_id, None)
        self._tasks.pop(session_id, None)
        if self.cluster is not None and runner is not None and not runner.abandoned:
            # the final state is stored: the lease can go
            task = asyncio.ensure_future(self.cluster.release(session_id))
            task.add_done_callback(lambda t: t.cancelled() or t.exception())

    # -- the cluster -------------------------------------------------------------------

    async def _cluster_loop(self) -> None:
        """Abandon our fenced sessions, publish our views, take over the sessions nobody
        holds (the leases are renewed by the cluster's own thread)."""
        assert self.cluster is not None
        cluster = self.cluster
        while True:
            try:
                await self._cluster_pass(cluster)
            except asyncio.CancelledError:
                raise
            except Exception:
                _log.exception("cluster pass failed")
            await asyncio.sleep(cluster.period_s)

    def _fenced(self, fence: FenceLike) -> None:
        """The session's fence failed: abandon its runner (its writes are dropped already),
        leaving the session ``running`` for whoever takes the lease next."""
        runner = self.runners.get(fence.session_id)
        if runner is None or runner.fence is not fence or runner.abandoned:
            return
        _log.error(
            "session %s: this process can no longer be sure it holds the lease (%r); it "
            "lets the session go, to be taken over",
            fence.session_id,
            fence,
        )
        runner.abandoned = True
        task = self._tasks.get(fence.session_id)
        if task is not None:
            task.cancel()

    async def _cluster_pass(self, cluster: Cluster) -> None:
        # the renewal thread reports fenced leases at once; this catches a fence that
        # failed with the thread itself stuck or gone
        for runner in list(self.runners.values()):
            if runner.fence is not None and not runner.fence.is_valid():
                self._fenced(runner.fence)
        await cluster.put_views(
            {
                sid: _view_of(r)
                for sid, r in self.runners.items()
                if not r.abandoned and r.fence is not None and r.fence.is_valid()
            }
        )

        def running(db: Session) -> list[int]:
            return [
                int(i)
                for i in db.scalars(
                    sa.select(m.ExerciseSession.id).where(m.ExerciseSession.state == "running")
                )
            ]

        ids = [sid for sid in await self.writer.submit(running) if sid not in self.runners]
        for sid, owner in (await cluster.owners(ids)).items():
            if owner is not None or not await cluster.acquire(sid):
                continue
            _log.warning("session %s has no live owner: taking it over", sid)
            try:
                await self.start(sid, takeover=True)
                self.takeovers += 1
            except SessionError as exc:
                _log.warning("cannot take over session %s: %s", sid, exc)

    async def _remote_command(self, session_id: int, op: str, args: dict[str, Any]) -> Any:
        """A command forwarded by another member to a session this process runs."""
        runner = self.runners.get(session_id)
        if runner is None:
            raise SessionError("conflict", f"session {session_id} is not running here")
        who = str(args.get("who") or "unknown")
        if op == "stop":
            return await self.stop(session_id, who)
        if op == "loop":
            await self.loop(session_id, bool(args.get("on")), who)
            # the caller answers from the shared view: bring it up to date first
            if self.cluster is not None:
                await self.cluster.put_views({session_id: _view_of(runner)})
            return runner.loop_is_on
        if op in ("ingest", "ingest_closed"):
            return await self._remote_ingest(runner, op, args)
        raise SessionError("invalid", f"unknown command {op!r}")

    @staticmethod
    async def ingest(runner: SessionRunner, text: str) -> dict[str, Any]:
        """Take one device message into a session this process runs, and answer once its
        records are committed.

        Returns
        -------
        dict
            ``{"accepted": n, "duplicates": d, "refused": r}`` (``n`` records stored,
            ``d`` skipped as already delivered, ``r`` refused by the session: out of order
            or stamped ahead, with a ``device_fault`` alarm); ``{"error": code,
            "message": ...}`` for a message refused whole (nothing of it is taken); or
            ``{"error": "not-stored", ...}`` when its records are not committed within
            :data:`INGEST_STORE_WAIT_S` or the session ended first (the client sends
            it again: its records are then duplicates, answered once they are stored).
        """
        from cardiopace.devices.websocket import IngestError, WebSocketDevice

        device = runner.device
        if not isinstance(device, WebSocketDevice):
            raise SessionError("invalid", "the session's device does not take ingest")
        try:
            result = device.push_json(text)
        except IngestError as exc:
            return {"error": exc.code, "message": str(exc)}
        if result.seq and not await runner.until_ingested(result.seq, INGEST_STORE_WAIT_S):
            return {
                "error": NOT_STORED,
                "message": "the records are not stored yet: send them again",
            }
        refused = device.refused(result.seq) if result.accepted else 0
        return {
            "accepted": int(result.accepted) - refused,
            "duplicates": int(result.duplicates),
            "refused": refused,
        }

    @classmethod
    async def _remote_ingest(cls, runner: SessionRunner, op: str, args: dict[str, Any]) -> Any:
        """A phone's message (or the close of its socket) that reached another member."""
        from cardiopace.devices.base import DeviceFault

        # the forwarder authenticated the device token; the owner checks that this session
        # uses that device, so that no message can land in another session
        if runner.config.device_id is None or args.get("device_id") != runner.config.device_id:
            raise SessionError("invalid", "the session does not use this device")
        if getattr(runner.device, "push_json", None) is None:
            raise SessionError("invalid", "the session's device does not take ingest")
        if op == "ingest_closed":
            runner.on_fault(DeviceFault("disconnected", "the device's websocket closed"))
            return True
        return await cls.ingest(runner, str(args.get("text", "")))

    async def forward_ingest(
        self, session_id: int, device_id: int, text: str | None
    ) -> dict[str, Any]:
        """Hand a device message to the member that runs the session (``text`` None: the
        device's socket closed). Returns what :meth:`ingest` returns there.

        Raises
        ------
        SessionError
            ``conflict`` when no member runs the session or none answers in time.
        """
        op = "ingest" if text is not None else "ingest_closed"
        args: dict[str, Any] = {"device_id": device_id}
        if text is not None:
            args["text"] = text
        result = await self._forward(session_id, op, args)
        return result if isinstance(result, dict) else {}

    def live_view(self, session_id: int) -> LiveView | None:
        """The live view of a running session, here or in another member; None when no
        process runs it. Blocking for a remote session (one loopback round trip)."""
        runner = self.runners.get(session_id)
        if runner is not None:
            v = _view_of(runner)
            return LiveView(v["state"], v["loop_on"], v["unit"], v["snapshot"], v["now"])
        if self.cluster is None:
            return None
        view = self.cluster.get_view(session_id)
        if view is None:
            return None
        try:
            age = max(0.0, time.time() - float(view["written"]))
            now = float(view["now"]) + age * float(view.get("time_scale") or 1.0)
            return LiveView(
                str(view["state"]),
                bool(view["loop_on"]),
                str(view["unit"]),
                dict(view["snapshot"]),
                now,
                remote=True,
            )
        except (KeyError, TypeError, ValueError):
            return None

    async def loop(self, session_id: int, on: bool, who: str) -> None:
        """Switch the loop on or off, here or in the member that runs the session.

        Raises
        ------
        SessionError
            ``conflict`` when no process runs the session.
        """
        runner = self.runners.get(session_id)
        if runner is not None:
            stored = runner.loop_on(who) if on else runner.loop_off(who)
            # answered once the loop's state is stored: a process that takes the session
            # over reads it back, and must not deliver cues the clinician switched off
            # (a write that hangs does not hold the answer up for long; it is logged)
            done, _ = await asyncio.wait({stored}, timeout=_LOOP_STORE_WAIT_S)
            if not done:
                _log.warning("session %s: the loop's state is not stored yet", session_id)
            return
        await self._forward(session_id, "loop", {"on": on, "who": who})

    async def _forward(self, session_id: int, op: str, args: dict[str, Any]) -> Any:
        if self.cluster is None:
            raise SessionError("conflict", f"session {session_id} is not running")
        try:
            return await self.cluster.call(session_id, op, args)
        except RemoteCallError as exc:
            code = "conflict" if exc.code == "unavailable" else exc.code
            raise SessionError(code, str(exc)) from exc

    def get(self, session_id: int) -> SessionRunner | None:
        """The live runner of a session, if any."""
        return self.runners.get(session_id)

    def require(self, session_id: int) -> SessionRunner:
        """The live runner, or SessionError ``conflict`` if the session is not running."""
        runner = self.runners.get(session_id)
        if runner is None:
            raise SessionError("conflict", f"session {session_id} is not running")
        return runner

    async def _start_settled(self, session_id: int) -> None:
        """Wait while this process is starting the session, so that a stop meets its
        runner: a stop between the start's checks and its runner would end the stored
        session while the runner starts anyway, and the subject would be cued on."""
        while session_id in self._starting:
            await asyncio.sleep(0.01)

    async def stop(self, session_id: int, who: str) -> str:
        """Stop a running session (STOP cue at once) or end an interrupted / created one;
        returns the new state."""
        await self._start_settled(session_id)
        runner = self.runners.get(session_id)
        if runner is not None:
            runner.stop(who)
            task = self._tasks.get(session_id)
            if task is not None:
                with contextlib.suppress(asyncio.CancelledError):
                    await asyncio.shield(task)
            return "stopped"
        if self.cluster is not None and await self.cluster.owner(session_id) is not None:
            return str(await self._forward(session_id, "stop", {"who": who}))

        def job(db: Session) -> str:
            row = db.get(m.ExerciseSession, session_id)
            if row is None:
                raise SessionError("not_found", f"session {session_id} does not exist")
            if row.state in ("finished", "stopped"):
                raise SessionError("conflict", f"session {session_id} has already ended")
            row.state = "stopped"
            return "stopped"

        return await self.writer.submit(job)

    async def stop_running(self, session_id: int, who: str) -> bool:
        """Stop the session if a process runs it (here or in another member); True if one
        did. Unlike :meth:`stop`, never ends a created or interrupted session."""
        await self._start_settled(session_id)
        runner = self.runners.get(session_id)
        if runner is not None:
            runner.stop(who)
            return True
        if self.cluster is None or await self.cluster.owner(session_id) is None:
            return False
        try:
            await self._forward(session_id, "stop", {"who": who})
        except SessionError:
            return False
        return True

    async def wait(self, session_id: int) -> str | None:
        """Wait for a live session to end; its final state (None if none is live)."""
        task = self._tasks.get(session_id)
        if task is None:
            return None
        return await asyncio.shield(task)
