"""Device intake: device time mapped to session time, and a batch sorted into store rows.

Pure functions and dataclasses; the runner (:meth:`SessionRunner.on_samples
<cardiopace.runtime.session.runner.SessionRunner.on_samples>`) calls them and does the I/O.

Device time is mapped to session time by the offset seen on the first batch, and mapped
again when the device clock restarts (a batch of two or more records, every one of them
more than :data:`~cardiopace.runtime.session.config.CLOCK_RESTART_S` behind its stream's
last record: a belt or gateway that rebooted; a lone late record is still rejected) or
jumps forward (a batch of two or more records, every one of them more than
:data:`~cardiopace.runtime.session.config.FUTURE_S` ahead of the session clock). A
record stamped that far ahead on its own is refused (:data:`FUTURE`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from cardiopace.devices.samples import (
    AccSample,
    CadenceSample,
    HrSample,
    RespSample,
    RrSample,
    Sample,
)
from cardiopace.runtime.pipeline import OUT_OF_ORDER
from cardiopace.runtime.session.config import CLOCK_RESTART_S, FUTURE, FUTURE_S

__all__ = [
    "Buffers",
    "ClockMapping",
    "SortedBatch",
    "clock_jumped",
    "clock_restarted",
    "dropped_message",
    "map_clock",
    "merge_verdicts",
    "sort_batch",
    "too_far_ahead",
]

StreamLast = Mapping[type[Sample], float]
"""Each stream's last taken record, in session time (s), by sample type."""


@dataclass(slots=True)
class Buffers:
    """Store rows waiting for the next flush, by table (``rr``, ``acc``, ``resp``, ``hr``,
    ``er``)."""

    rr: list[dict[str, Any]] = field(default_factory=list)
    acc: list[dict[str, Any]] = field(default_factory=list)
    resp: list[dict[str, Any]] = field(default_factory=list)
    hr: list[dict[str, Any]] = field(default_factory=list)
    er: list[dict[str, Any]] = field(default_factory=list)

    def take(self) -> dict[str, list[dict[str, Any]]]:
        """Every row waiting, by table; the buffers are left empty."""
        out = {"rr": self.rr, "acc": self.acc, "resp": self.resp, "hr": self.hr, "er": self.er}
        self.rr, self.acc, self.resp, self.hr, self.er = [], [], [], [], []
        return out

    def put_back(self, rows: Mapping[str, list[dict[str, Any]]]) -> None:
        """Put rows taken (a write that failed) back before those that came since."""
        for k, v in rows.items():
            getattr(self, k)[:0] = v

    def extend(self, rows: Mapping[str, list[dict[str, Any]]]) -> None:
        """Add new rows after those waiting."""
        for k, v in rows.items():
            getattr(self, k).extend(v)


def clock_restarted(samples: Sequence[Sample], off: float, stream_last: StreamLast) -> bool:
    """True if every record of the batch lies more than ``CLOCK_RESTART_S`` behind its
    stream's last record (records of a stream not seen yet say nothing). One late record
    is a late record, not a restart: it takes two.

    Parameters
    ----------
    samples : sequence of Sample
        Device time.
    off : float, s
        Session time minus device time, as mapped.
    stream_last : mapping
        Each stream's last record, session time.
    """
    if len(samples) < 2:
        return False
    behind = 0
    for s in samples:
        last = stream_last.get(type(s))
        if last is None:
            continue
        if s.t + off >= last - CLOCK_RESTART_S:
            return False
        behind += 1
    return behind >= 2


def clock_jumped(samples: Sequence[Sample], off: float, now: float) -> bool:
    """True if every record of a batch of two or more lies more than ``FUTURE_S`` ahead of
    the session clock ``now`` (s): the device clock was set forward. One such record is a
    garbled time stamp, refused on its own."""
    return len(samples) >= 2 and all(s.t + off > now + FUTURE_S for s in samples)


@dataclass(frozen=True, slots=True)
class ClockMapping:
    """The offset a batch is mapped with.

    Attributes
    ----------
    offset : float, s
        Session time minus device time.
    moved_s : float or None, s
        How far the offset moved when the batch shows the device clock restarted or
        jumped (new minus old: positive when the device clock went back); None otherwise.
    """

    offset: float
    moved_s: float | None = None


def map_clock(
    offset: float | None, samples: Sequence[Sample], now: float, stream_last: StreamLast
) -> ClockMapping:
    """The mapping of a non-empty batch: the offset of the first batch, kept, or taken
    afresh when the device clock restarted or jumped.

    Parameters
    ----------
    offset : float or None, s
        The mapping in force (None before the first batch).
    samples : sequence of Sample
    now : float, s
        Session clock.
    stream_last : mapping
        Each stream's last record, session time.
    """
    fresh = now - max(s.t for s in samples)
    if offset is None:
        return ClockMapping(fresh)
    if clock_restarted(samples, offset, stream_last) or clock_jumped(samples, offset, now):
        return ClockMapping(fresh, fresh - offset)
    return ClockMapping(offset)


def too_far_ahead(samples: Sequence[Sample], off: float, now: float) -> list[bool]:
    """For each record, whether it is stamped more than ``FUTURE_S`` ahead of the session
    (a garbled time stamp: it would be stored as hours or years of session)."""
    return [s.t + off > now + FUTURE_S for s in samples]


def merge_verdicts(ahead: Sequence[bool], got: Sequence[str | None]) -> list[str | None]:
    """Each record's verdict: :data:`FUTURE` for one too far ahead, else the estimators'
    (``got``, one for each record not ahead, in order; None: taken)."""
    it = iter(got)
    return [FUTURE if a else next(it) for a in ahead]


_STREAM = {
    AccSample: ("acc", "acc"),
    RrSample: ("rr", "rr"),
    RespSample: ("resp", "resp"),
    HrSample: ("hr", "hr"),
    CadenceSample: ("cadence", "er"),
}
"""Sample type: (its :attr:`SessionRunner.received` counter, its table)."""


def _row(sid: int, t: float, s: Sample) -> dict[str, Any]:
    """The store row of one record taken, at session time ``t``."""
    if isinstance(s, AccSample):
        return {"session_id": sid, "t": t, "ax": s.ax, "ay": s.ay, "az": s.az}
    if isinstance(s, RrSample):
        return {"session_id": sid, "t": t, "rr_s": s.rr_s}
    if isinstance(s, RespSample):
        return {"session_id": sid, "t": t, "value": s.value}
    if isinstance(s, HrSample):
        return {"session_id": sid, "t": t, "bpm": s.bpm}
    assert isinstance(s, CadenceSample)
    return {"session_id": sid, "t": t, "er_hz": s.hz}  # ER as it is (the pipeline's too)


@dataclass(slots=True)
class SortedBatch:
    """A batch sorted: the rows to store, the counts, and each stream's last record.

    Attributes
    ----------
    rows : dict of str to list of dict
        Store rows by table, of the records taken.
    received : dict of str to int
        Records by :attr:`SessionRunner.received` counter, taken or not.
    dropped : dict of str to int
        Records not taken, by why.
    rr : list of (float, float)
        The R-R intervals taken, (session time s, interval s), for the live view.
    stream_last : dict
        Each stream's last taken record, session time, this batch included.
    """

    rows: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    received: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    rr: list[tuple[float, float]] = field(default_factory=list)
    stream_last: dict[type[Sample], float] = field(default_factory=dict)


def sort_batch(
    samples: Sequence[Sample],
    verdicts: Sequence[str | None],
    off: float,
    sid: int,
    stream_last: StreamLast,
) -> SortedBatch:
    """Sort a batch into store rows and counts; records with a verdict are counted, not
    stored.

    Parameters
    ----------
    samples : sequence of Sample
        Device time.
    verdicts : sequence of str or None
        Why each record is not taken (None: taken); see :func:`merge_verdicts`.
    off : float, s
        Session time minus device time.
    sid : int
        The session.
    stream_last : mapping
        Each stream's last record before the batch.
    """
    out = SortedBatch(stream_last=dict(stream_last))
    for s, why in zip(samples, verdicts, strict=True):
        t = s.t + off
        kind = type(s)
        counter, table = next(
            (names for typ, names in _STREAM.items() if isinstance(s, typ)), (None, None)
        )
        if counter is not None:
            out.received[counter] = out.received.get(counter, 0) + 1
        if why is not None:
            out.dropped[why] = out.dropped.get(why, 0) + 1
            continue
        out.stream_last[kind] = max(t, out.stream_last.get(kind, -math.inf))
        if table is not None:
            out.rows.setdefault(table, []).append(_row(sid, t, s))
        if isinstance(s, RrSample):
            out.rr.append((t, s.rr_s))
    return out


def dropped_message(why: str, n: int) -> str:
    """The ``device_fault`` message for ``n`` records not taken for ``why``."""
    what = (
        "not after their stream's previous record (repeated or backward time stamps)"
        if why == OUT_OF_ORDER
        else f"stamped more than {FUTURE_S:.0f} s ahead of the session clock"
        if why == FUTURE
        else "with values the estimators cannot take"
    )
    return f"{n} records {what}: not stored nor processed"
