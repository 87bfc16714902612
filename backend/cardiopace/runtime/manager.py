"""The session manager: starts, stops and tracks one runner task per live session.

It is the runtime's entry point for the API. At start-up it marks every session that was
``running`` when the last process died as ``interrupted`` (its data stay as they were).
An interrupted session can be resumed (a new runner continues from its last logged
time, with its measured HR_rest and the last identified model) or ended.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from cardiopace.devices.base import DeviceClient
from cardiopace.runtime.bus import Bus
from cardiopace.runtime.protocols import get_protocol
from cardiopace.runtime.session import RunnerConfig, SessionRunner, SubjectInfo
from cardiopace.runtime.writer import StoreWriter
from cardiopace.science.controllers import Controller
from cardiopace.science.identify import PersonalHrModel, PersonalVo2Model
from cardiopace.store import models as m

__all__ = ["SessionError", "SessionManager"]

_log = logging.getLogger(__name__)


class SessionError(RuntimeError):
    """A session cannot do what was asked in its state; the message says why.

    Attributes
    ----------
    code : str
        ``"not_found"``, ``"conflict"`` or ``"invalid"``.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def _default_device_factory(config: Mapping[str, Any]) -> DeviceClient:
    from cardiopace.devices.factory import make_device

    return make_device(config)


def _default_controller_factory(name: str) -> Controller:
    from cardiopace.sim.registry import make_controller

    return make_controller(name)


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
    """

    def __init__(
        self,
        sessionmaker: sessionmaker[Session],
        bus: Bus,
        *,
        device_factory: Callable[[Mapping[str, Any]], DeviceClient] | None = None,
        controller_factory: Callable[[str], Controller] | None = None,
        flush_s: float = 0.5,
    ) -> None:
        self.sessionmaker = sessionmaker
        self.bus = bus
        self.writer = StoreWriter(sessionmaker)
        self.device_factory = device_factory or _default_device_factory
        self.controller_factory = controller_factory or _default_controller_factory
        self.flush_s = flush_s
        self.runners: dict[int, SessionRunner] = {}
        self._tasks: dict[int, asyncio.Task[str]] = {}

    # -- lifecycle ---------------------------------------------------------------------

    async def startup(self) -> int:
        """Mark sessions left ``running`` by a dead process as ``interrupted``; returns how
        many."""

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
        """Interrupt every live session (their data are flushed first)."""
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
        self.writer.close()

    # -- actions -----------------------------------------------------------------------

    def _load(self, db: Session, session_id: int) -> tuple[m.ExerciseSession, m.Subject]:
        row = db.get(m.ExerciseSession, session_id)
        if row is None:
            raise SessionError("not_found", f"session {session_id} does not exist")
        subject = db.get(m.Subject, row.subject_id)
        if subject is None:  # pragma: no cover - foreign key
            raise SessionError("not_found", f"subject of session {session_id} does not exist")
        return row, subject

    def _config(
        self, row: m.ExerciseSession, subject: m.Subject, *, resume: dict[str, Any] | None
    ) -> tuple[RunnerConfig, Mapping[str, Any]]:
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
            flush_s=self.flush_s,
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
        self._personal(cfg, row, params)
        if device_cfg.get("kind") == "simulated":
            # the virtual subject lives on the session's clock
            device_cfg["time_scale"] = cfg.time_scale
        if resume is not None:
            cfg.t_start = float(resume["t"])
            cfg.hr_rest = row.hr_rest
            cfg.resp_rest = row.resp_rest
            cfg.loop_on = bool(row.loop_on)
            theta = resume.get("theta")
            if theta is not None and all(x is not None and math.isfinite(x) for x in theta):
                cfg.theta0 = (float(theta[0]), float(theta[1]), float(theta[2]), float(theta[3]))
            # else: the start model (personal or the thesis mean) as at the first start
        return cfg, device_cfg

    def _personal(
        self, cfg: RunnerConfig, row: m.ExerciseSession, params: Mapping[str, Any]
    ) -> None:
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

    async def start(self, session_id: int, *, resume: bool = False) -> SessionRunner:
        """Start (or resume an interrupted) session.

        Raises
        ------
        SessionError
            ``not_found``; ``conflict`` when it is not in a state that can start;
            ``invalid`` when its device or protocol cannot be built.
        """
        if session_id in self.runners:
            raise SessionError("conflict", f"session {session_id} is already running")

        def load(db: Session) -> tuple[RunnerConfig, Mapping[str, Any]]:
            row, subject = self._load(db, session_id)
            want = "interrupted" if resume else "created"
            if row.state != want:
                verb = "resume" if resume else "start"
                raise SessionError(
                    "conflict", f"session {session_id} is {row.state}: only a {want} one can {verb}"
                )
            info: dict[str, Any] | None = None
            if resume:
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
                info = {"t": 0.0, "theta": None}
                if last is not None:
                    info = {"t": float(last[0]), "theta": list(last[1:])}
            return self._config(row, subject, resume=info)

        cfg, device_cfg = await self.writer.submit(load)
        try:
            device = self.device_factory(device_cfg)
        except (ValueError, TypeError) as exc:
            raise SessionError("invalid", f"session {session_id}: device: {exc}") from exc
        runner = SessionRunner(cfg, device, self.writer, self.bus, self.controller_factory)
        self.runners[session_id] = runner
        task = asyncio.ensure_future(runner.run())
        self._tasks[session_id] = task
        task.add_done_callback(lambda _t: self._forget(session_id))
        return runner

    def _forget(self, session_id: int) -> None:
        self.runners.pop(session_id, None)
        self._tasks.pop(session_id, None)

    def get(self, session_id: int) -> SessionRunner | None:
        """The live runner of a session, if any."""
        return self.runners.get(session_id)

    def require(self, session_id: int) -> SessionRunner:
        """The live runner, or SessionError ``conflict`` if the session is not running."""
        runner = self.runners.get(session_id)
        if runner is None:
            raise SessionError("conflict", f"session {session_id} is not running")
        return runner

    async def stop(self, session_id: int, who: str) -> str:
        """Stop a running session (STOP cue at once) or end an interrupted / created one;
        returns the new state."""
        runner = self.runners.get(session_id)
        if runner is not None:
            runner.stop(who)
            task = self._tasks.get(session_id)
            if task is not None:
                with contextlib.suppress(asyncio.CancelledError):
                    await asyncio.shield(task)
            return "stopped"

        def job(db: Session) -> str:
            row = db.get(m.ExerciseSession, session_id)
            if row is None:
                raise SessionError("not_found", f"session {session_id} does not exist")
            if row.state in ("finished", "stopped"):
                raise SessionError("conflict", f"session {session_id} has already ended")
            row.state = "stopped"
            return "stopped"

        return await self.writer.submit(job)

    async def wait(self, session_id: int) -> str | None:
        """Wait for a live session to end; its final state (None if none is live)."""
        task = self._tasks.get(session_id)
        if task is None:
            return None
        return await asyncio.shield(task)
