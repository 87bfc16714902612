"""A session's alarms: raised and cleared on the bus and in the store; device faults; the
safety rules' events (alarms, and the logged actions: stop, loop on and off).

The runtime's own technical alarms, beside the safety rules':

- ``er_missing``: no accelerometer or cadence record for 5 s while exercising (ER_T does
  not rise and the cue is MAINTAIN until it is back);
- ``device_fault``: bad bytes or frames, at most one per 10 s; a device clock that
  restarted (every time);
- ``device_lost``: the transport stopped;
- ``design_rejected``: a controller redesign failed, timed out or was unstable (the last
  good controller stays in charge);
- ``controller_late``: the controller did not answer within its deadline;
- ``controller_unavailable`` (high): no first controller design yet;
- ``ticks_missed``: control ticks skipped (cleared at the next tick on time);
- ``store_error`` (high): cleared only once every sample and control-log row waiting has
  been stored, and never if some were lost;
- ``hr_unavailable`` of the safety rules whenever the tick's 10-s HR mean is missing (fewer
  than 5 valid seconds out of 10: also HR that comes and goes too briefly for the other HR
  rules to fire).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.devices.base import DeviceFault
from cardiopace.runtime.bus import Bus, live_topic
from cardiopace.runtime.session.config import FAULT_ALARM_EVERY_S
from cardiopace.runtime.session.writes import SessionWrites
from cardiopace.runtime.writer import Fenced
from cardiopace.science import safety as sf
from cardiopace.store import models as m

__all__ = ["Alarms"]

_log = logging.getLogger(__name__)


class Alarms:
    """The alarms of one session.

    Parameters
    ----------
    writes : SessionWrites
    bus : Bus
    now : callable
        The session clock, s.

    Attributes
    ----------
    active : dict of str to dict
        The alarms raised and not cleared, by kind.
    faults : int
        Device faults seen.
    """

    def __init__(self, writes: SessionWrites, bus: Bus, now: Callable[[], float]) -> None:
        self.writes = writes
        self.bus = bus
        self.now = now
        self.sid = writes.sid
        self.active: dict[str, dict[str, Any]] = {}
        self.faults = 0
        self._last_fault_alarm = -math.inf

    def raise_(self, kind: str, priority: str, message: str, t: float, once: bool = True) -> None:
        """Raise ``kind`` at session time ``t`` (``once``: unless it is active)."""
        if once and kind in self.active:
            return
        alarm = {"kind": kind, "priority": priority, "message": message, "t": t}
        self.active[kind] = alarm
        self.bus.publish(live_topic(self.sid), {"type": "alarm", "action": "raised", **alarm})
        sid = self.sid

        def job(db: Session) -> int:
            row = m.Alarm(session_id=sid, t=t, priority=priority, kind=kind, message=message)
            db.add(row)
            db.flush()
            return int(row.id)

        self.writes.spawn(self._store(kind, t, job))

    async def _store(self, kind: str, t: float, job: Callable[[Session], int]) -> None:
        """Store a raised alarm, then announce its id (the acknowledge button needs it)."""
        try:
            row_id = await self.writes.submit(job)
        except Fenced:
            return
        except Exception:
            _log.exception("session %s: cannot store alarm %s", self.sid, kind)
            return
        self.bus.publish(
            live_topic(self.sid),
            {"type": "alarm", "action": "stored", "kind": kind, "t": t, "id": row_id},
        )

    def clear(self, kind: str, message: str, t: float) -> None:
        """Clear ``kind`` if it is active, never before its raise."""
        if kind not in self.active:
            return
        # never before its raise: an alarm the watchdog raised at its clock's time can be
        # cleared by a record stamped earlier that came late (HR waits for late beats)
        t = max(t, float(self.active[kind]["t"]))
        del self.active[kind]
        self.bus.publish(
            live_topic(self.sid),
            {"type": "alarm", "action": "cleared", "kind": kind, "message": message, "t": t},
        )
        sid = self.sid

        # Jobs run in submission order, so the row of the raise is there by now.
        def job(db: Session) -> None:
            db.execute(
                sa.update(m.Alarm)
                .where(m.Alarm.session_id == sid, m.Alarm.kind == kind, m.Alarm.cleared_t.is_(None))
                .values(cleared_t=t)
            )

        self.writes.spawn(self.writes.quiet(job))

    # -- device faults -----------------------------------------------------------------

    def device_fault(self, fault: DeviceFault) -> None:
        """A transport or data fault: ``device_lost`` if fatal, else ``device_fault`` at
        most once per ``FAULT_ALARM_EVERY_S``."""
        self.faults += 1
        _log.warning("session %s device fault (%s): %s", self.sid, fault.kind, fault.message)
        t = self.now()
        if fault.fatal:
            self.raise_("device_lost", "high", f"device stopped: {fault.message}", t)
        elif t - self._last_fault_alarm >= FAULT_ALARM_EVERY_S:
            self._last_fault_alarm = t
            self.raise_("device_fault", "low", f"{fault.kind}: {fault.message}", t, once=False)

    def clock_restart(self, back_s: float, t: float) -> None:
        """The device clock restarted (went back ``back_s`` s; negative: forward)."""
        # not rate-limited like other device faults: the clinician must learn of this one
        self.faults += 1
        how = f"went back {back_s:.0f} s" if back_s >= 0 else f"went forward {-back_s:.0f} s"
        msg = (
            f"device clock restarted (it {how}: a sensor or gateway reboot, or its clock "
            "set?): its records are mapped to session time afresh"
        )
        _log.warning("session %s: %s", self.sid, msg)
        self._last_fault_alarm = t
        self.raise_("device_fault", "low", f"clock-restart: {msg}", t, once=False)

    # -- the safety rules' events ------------------------------------------------------

    def safety_events(self, events: Sequence[sf.SafetyEvent]) -> None:
        """Raise, clear or log each event of the safety rules."""
        for ev in events:
            if ev.action is sf.EventAction.RAISED:
                self.raise_(ev.kind.value, ev.priority.value, ev.message, ev.t)
            elif ev.action is sf.EventAction.CLEARED:
                self.clear(ev.kind.value, ev.message, ev.t)
            else:  # logged actions: stop, loop on / off, with who and when
                self._log_action(ev)
                if ev.kind is sf.EventKind.STOPPED:
                    # a stop may be the subject in distress: the clinician sees it at once
                    self.raise_(ev.kind.value, ev.priority.value, ev.message, ev.t)

    def _log_action(self, ev: sf.SafetyEvent) -> None:
        """A logged action on the bus and in the audit log."""
        sid, who = self.sid, ev.who or "system"
        detail = {"t": ev.t, "message": ev.message}
        self.bus.publish(
            live_topic(sid),
            {"type": "action", "kind": ev.kind.value, "who": who, "t": ev.t, "message": ev.message},
        )

        def job(db: Session) -> None:
            clinician_id = None
            if who.startswith("clinician:") and who[len("clinician:") :].isdigit():
                clinician_id = int(who[len("clinician:") :])
            db.add(
                m.AuditLogEntry(
                    who=who,
                    clinician_id=clinician_id,
                    action=f"session.{ev.kind.value}",
                    object_type="session",
                    object_id=str(sid),
                    detail=detail,
                )
            )

        self.writes.spawn(self.writes.quiet(job))
