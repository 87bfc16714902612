"""What the ticks send out: the cue to the device and the subject screen, and the tick to
the clinician's live view.

A control tick's cue goes out once its row's write is over, as things stand then
(:func:`~cardiopace.runtime.session.tick.cue_release`); a cue not delivered after all has
its row's ``delivered`` set false again (in the row still waiting, in the store, and in
the tick the clinician sees).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from cardiopace.devices.base import DeviceClient
from cardiopace.runtime.bus import Bus, cues_topic, live_topic
from cardiopace.runtime.clock import SessionClock
from cardiopace.runtime.session.config import wait_done
from cardiopace.runtime.session.outbox import ControlLogOutbox, delivery_marks
from cardiopace.runtime.session.tick import cue_release
from cardiopace.science import safety as sf
from cardiopace.science.cues import Cue

__all__ = ["TickOutput"]


class TickOutput:
    """A session's outputs to the subject and the clinician.

    Parameters
    ----------
    sid : int
    unit : str
        The exercise's cadence unit, for the subject screen.
    device : DeviceClient
    bus : Bus
    outbox : ControlLogOutbox
        Its writes' fence is the session's.
    clock : callable
        The session clock (the runner's, looked up at each use).

    Attributes
    ----------
    cue : SupervisedCue or None
        The last cue sent.
    last_tick : dict or None
        The last tick logged, as the clinician is shown it.
    ticks : int
        Ticks logged.
    """

    def __init__(
        self,
        sid: int,
        unit: str,
        device: DeviceClient,
        bus: Bus,
        outbox: ControlLogOutbox,
        clock: Callable[[], SessionClock],
    ) -> None:
        self.sid = sid
        self.unit = unit
        self.device = device
        self.bus = bus
        self.outbox = outbox
        self.clock = clock
        self.cue: sf.SupervisedCue | None = None
        self.last_tick: dict[str, Any] | None = None
        self.ticks = 0

    def keep_tick(self, row: dict[str, Any], alarms: list[dict[str, Any]], loop_on: bool) -> None:
        """Keep a tick's row as :attr:`last_tick`, with the alarms and the loop's state."""
        self.ticks += 1
        self.last_tick = {
            **{k: v for k, v in row.items() if k != "session_id"},
            "alarms": alarms,
            "loop_on": loop_on,
        }

    def publish_tick(self) -> None:
        """The last tick made (:attr:`last_tick`) to the clinician's live view."""
        if self.last_tick is not None:
            self.bus.publish(live_topic(self.sid), {"type": "tick", **self.last_tick})

    def rest_cue(self, phase: str, left: float, ttl_s: float) -> None:
        """The rest cue to the subject screen (``ttl_s``: its lifetime, session s)."""
        self.bus.publish(
            cues_topic(self.sid),
            {
                "type": "cue",
                "cue": "rest",
                "er_target": None,
                "beep_period_s": None,
                "phase": phase,
                "phase_left_s": left,
                "unit": self.unit,
                "expires_in_s": ttl_s / self.clock().time_scale,
                "issued_at_unix": time.time(),
            },
        )

    def send_cue(
        self,
        cue: sf.SupervisedCue,
        t: float,
        *,
        phase: str,
        left: float = 0.0,
        prbs_bit: int | None = None,
    ) -> None:
        """The cue to the device (when delivered) and to the subject screen."""
        self.cue = cue
        deliver = cue.deliver_to_subject or cue.cue is Cue.STOP
        er_t = cue.er_target
        if deliver:
            self.device.command(er_t if cue.cue is not Cue.STOP else None, cue.cue.value)
        ttl_wall = (cue.expires_at - cue.issued_at) / self.clock().time_scale
        msg = {
            "type": "cue",
            "cue": cue.cue.value if deliver else "advisory",
            "er_target": er_t if deliver else None,
            "er_target_per_min": er_t * 60.0 if deliver and er_t is not None else None,
            "beep_period_s": cue.beep_period_s if deliver else None,
            "unit": self.unit,
            "phase": phase,
            "phase_left_s": left,
            "t": t,
            "expires_at": cue.expires_at,
            "expires_in_s": ttl_wall,
            "issued_at_unix": time.time(),
        }
        if prbs_bit is not None:
            msg["prbs_bit"] = prbs_bit if deliver else None
        self.bus.publish(cues_topic(self.sid), msg)

    async def after_row(
        self,
        cue: sf.SupervisedCue,
        row: dict[str, Any],
        written: asyncio.Future[str],
        *,
        wait_s: float,
        before: sf.SafetyState,
        now: Callable[[], sf.SafetyState],
        phase: str,
        left: float,
        prbs_bit: int | None,
    ) -> None:
        """Send a control tick's cue once its row is stored: a process that dies between
        the two has stored every cue the subject saw, and a resumed run is rate limited
        from the one they saw last. A slow store holds the cue up by ``wait_s`` (wall s)
        at most; ``now`` gives the safety state in force after the wait."""
        send = functools.partial(
            self.release,
            cue,
            row,
            written,
            before=before,
            phase=phase,
            left=left,
            prbs_bit=prbs_bit,
        )
        try:
            await wait_done(written, wait_s)
        except asyncio.CancelledError:
            # the session is ending (a shutdown, a handover) while the row is on its way:
            # its cue goes out only once the row is stored (within the same bound), so
            # that a run going on from this log is limited from what the subject got
            with contextlib.suppress(asyncio.CancelledError):
                await wait_done(written, wait_s)
            send(now=now(), only_if_stored=True)
            raise
        send(now=now())

    def release(
        self,
        cue: sf.SupervisedCue,
        row: dict[str, Any],
        written: asyncio.Future[str],
        *,
        before: sf.SafetyState,
        now: sf.SafetyState,
        phase: str,
        left: float,
        prbs_bit: int | None,
        only_if_stored: bool = False,
    ) -> None:
        """Send a control tick's cue once its row is stored (or the wait for it is over),
        as things stand *now*: the wait lets the API run in between. ``before`` is the
        safety state the cue was made in, ``now`` the one in force. Then publish the tick
        to the clinician."""
        outcome = written.result() if written.done() and not written.cancelled() else None
        fence = self.outbox.writes.fence
        decided = cue_release(
            cue,
            outcome,
            lease_lost=outcome not in ("stored", "fenced")
            and fence is not None
            and not fence.is_valid(),
            before=before,
            now=now,
            only_if_stored=only_if_stored,
        )
        if decided.undeliver:
            self._undeliver(row, in_store=decided.in_store, held_back=decided.held_back)
            cue = replace(cue, deliver_to_subject=False)
        if decided.send:
            self.send_cue(cue, row["t"], phase=phase, left=left, prbs_bit=prbs_bit)
        self.publish_tick()

    def _undeliver(self, row: dict[str, Any], *, in_store: bool, held_back: bool) -> None:
        """Mark a control-log row's cue as not delivered (``held_back``: not sent at all,
        not even as advisory): in the row (a row still waiting is written so), in the
        tick the clinician is shown, and (``in_store``) in the row already stored or
        being written."""
        marks = delivery_marks(held_back)
        row.update(marks)
        if self.last_tick is not None and self.last_tick.get("tick") == row["tick"]:
            self.last_tick.update(marks)
        if in_store:  # (fenced: nothing of this runner's reaches the store)
            self.outbox.undeliver(int(row["tick"]), held_back=held_back)
