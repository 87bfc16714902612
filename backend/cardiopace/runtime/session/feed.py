"""The device's records into the session: mapped to session time
(:mod:`~cardiopace.runtime.session.intake`), buffered for the store, through the streaming
estimators (:class:`~cardiopace.runtime.pipeline.SignalPipeline`), and out to the live
view; the ``er_missing`` watchdog.

The safety rules' state stays with the runner: :meth:`SignalFeed.hr_in_order` gives it the
HR to take, in time order.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from cardiopace.devices.base import DeviceFault
from cardiopace.devices.samples import Sample
from cardiopace.runtime.bus import Bus, live_topic
from cardiopace.runtime.pipeline import PipelineOutput, SignalPipeline
from cardiopace.runtime.protocols import Protocol
from cardiopace.runtime.session import intake
from cardiopace.runtime.session.alarms import Alarms
from cardiopace.runtime.session.config import ER_MISSING_S, finite_or_none

__all__ = ["SignalFeed"]


class SignalFeed:
    """A session's records in, and its estimators.

    Parameters
    ----------
    sid : int
    pipeline : SignalPipeline
    buf : Buffers
        Where the store rows wait for their flush.
    alarms : Alarms
    bus : Bus

    Attributes
    ----------
    offset : float or None, s
        Session time minus device time, as mapped at the device's first batch (or after
        a clock restart); None before any data.
    received : dict of str to int
        Records received, by stream.
    rejected : dict of str to int
        Records not taken, by why.
    """

    def __init__(
        self, sid: int, pipeline: SignalPipeline, buf: intake.Buffers, alarms: Alarms, bus: Bus
    ) -> None:
        self.sid = sid
        self.pipeline = pipeline
        self.buf = buf
        self.alarms = alarms
        self.bus = bus
        self.offset: float | None = None
        self.received: dict[str, int] = {"rr": 0, "acc": 0, "resp": 0, "hr": 0, "cadence": 0}
        self.rejected: dict[str, int] = {}
        # device clock: each stream's last record in session time (restart detection)
        self._stream_last: dict[type[Sample], float] = {}
        self._recv_wall: float | None = None
        self._new_rr: list[tuple[float, float]] = []
        self._implausible: list[tuple[float, float]] = []

    def take(self, samples: Sequence[Sample], now: float) -> int:
        """Map, buffer and process a batch (device clock) at session time ``now`` (s); the
        number of its records not taken (counted in :attr:`rejected`, with a
        ``device_fault`` alarm)."""
        if not samples:
            return 0
        mapping = intake.map_clock(self.offset, samples, now, self._stream_last)
        self.offset = off = mapping.offset
        if mapping.moved_s is not None:
            self.alarms.clock_restart(mapping.moved_s, now)
        ahead = intake.too_far_ahead(samples, off, now)
        taken = [s for s, a in zip(samples, ahead, strict=True) if not a] if any(ahead) else samples
        try:
            got: Sequence[str | None] = self.pipeline.add(taken, off)
        except ValueError as exc:  # a stream the estimators cannot take: keep the data
            got = [None] * len(taken)
            self.alarms.device_fault(DeviceFault("invalid-sample", f"records not processed: {exc}"))
        verdicts = intake.merge_verdicts(ahead, got)
        batch = intake.sort_batch(samples, verdicts, off, self.sid, self._stream_last)
        self._stream_last = batch.stream_last
        self.buf.extend(batch.rows)
        self._new_rr.extend(batch.rr)
        for k, n in batch.received.items():
            self.received[k] += n
        for why, n in batch.dropped.items():
            self.rejected[why] = self.rejected.get(why, 0) + n
        if self._recv_wall is None:
            self._recv_wall = time.time()
        for why, n in batch.dropped.items():
            self.alarms.device_fault(DeviceFault(why, intake.dropped_message(why, n)))
        return sum(batch.dropped.values())

    def hr_in_order(
        self,
        now: float,
        implausible: Sequence[tuple[float, float]],
        hr: Sequence[tuple[float, float]],
    ) -> list[tuple[float, float]]:
        """The HR (s, bpm) the safety rules take now, in time order, implausible beats
        merged in: those are known as they arrive, the 1-Hz HR only ``hr_latency_s``
        later, so the beats are held back to merge them."""
        horizon = now - self.pipeline.hr_latency_s
        self._implausible.extend(implausible)
        due = [x for x in self._implausible if x[0] <= horizon]
        self._implausible = [x for x in self._implausible if x[0] > horizon]
        return sorted([*due, *((t, v) for t, v in hr if math.isfinite(v))])

    def buffer_derived(self, out: PipelineOutput) -> None:
        """Buffer the estimators' series that the device did not send as they are."""
        if self.received["rr"]:
            # HR from R-R beats is stored as the 1-Hz series; a device that sends HR
            # values has them stored as they came (take)
            for t, bpm in out.hr:
                if math.isfinite(bpm):
                    self.buf.hr.append({"session_id": self.sid, "t": t, "bpm": bpm})
        # (cadence records were stored as they came, by take)
        for t, hz in out.er[: len(out.er) - out.cadence]:
            self.buf.er.append({"session_id": self.sid, "t": t, "er_hz": hz})

    def check_er(self, protocol: Protocol, now: float) -> None:
        """``er_missing`` while exercising without ER input for ``ER_MISSING_S``."""
        _, phase, _ = protocol.phase_at(now)
        if phase.is_rest:
            return
        last = self.pipeline.last_er_input_t
        if last is None or now - last > ER_MISSING_S:
            self.alarms.raise_("er_missing", "medium", "no cadence data for 5 s: ER unknown", now)
        else:
            self.alarms.clear("er_missing", "cadence data again", now)

    def publish(self, now: float, out: PipelineOutput) -> None:
        """The live samples to the clinician's view (when there are any)."""
        rr, self._new_rr = self._new_rr, []
        if not (out.hr or out.er or out.resp or rr):
            return
        recv, self._recv_wall = self._recv_wall, None
        msg: dict[str, Any] = {
            "type": "samples",
            "t": now,
            "hr": [[t, finite_or_none(v)] for t, v in out.hr],
            "er": [[t, v] for t, v in out.er],
            "resp": [[t, v] for t, v in out.resp],
            "rr": [[t, v] for t, v in rr],
            "received_at": recv,
            "published_at": time.time(),
        }
        self.bus.publish(live_topic(self.sid), msg)
