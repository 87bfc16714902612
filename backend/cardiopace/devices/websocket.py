"""Samples pushed over a websocket: the phone page and device-token ingest.

The API's websocket endpoint owns the connection; for each text message it calls
:meth:`WebSocketDevice.push_json` and answers the client with the result (the number of
records accepted) or, for an :class:`IngestError`, an error reply carrying its ``code``.
:meth:`WebSocketDevice.run` hands the accepted batches to the session's sink, in the
order they were pushed.

Every batch pushed gets a number (:attr:`IngestResult.seq`), and :meth:`run` counts
the batches it has handed over in :attr:`WebSocketDevice.delivered`. The session reads
that count before each commit of its samples and, once the commit is done, marks every
batch up to it stored: the endpoint answers a message only then
(:meth:`cardiopace.runtime.manager.SessionManager.ingest`), so that an ``accepted``
answer means committed, even if the server is killed right after it. The answer also
counts the records the session refused (:meth:`WebSocketDevice.refused`).

Message
-------
One JSON object (UTF-8 text, at most :data:`MAX_MESSAGE_BYTES`)::

    {"type": "samples",
     "hr":      [[t, bpm], ...],
     "rr":      [[t, s], ...],
     "acc":     [[t, ax, ay, az], ...],
     "resp":    [[t, v], ...],
     "cadence": [[t, hz], ...]}

Every list is optional; together they hold at most :data:`MAX_RECORDS` records. ``t``
is seconds on the sender's clock (>= 0); the units and ranges are those of
:mod:`cardiopace.devices.samples` (bpm 0-300, R-R 0.2-3 s, each axis within ±16 g in
m/s², cadence 0-5 Hz). Numbers must be JSON numbers (no strings, booleans, NaN or
infinities). A message with any bad record is rejected whole: nothing of it is
delivered, so a client can resend it corrected. Records this device already delivered,
exactly as they were and in order, at the start of a message (a message resent after its
answer was lost) are skipped and counted, not delivered twice; the reply carries their
number as ``duplicates``.

Limits
------
At most :data:`MAX_MESSAGES_PER_S` messages per second, by a token bucket of that
capacity refilled at that rate (a burst of 20 is accepted, then one message every
50 ms); a rejected message still costs its token, so a flood of bad messages is throttled
too. At most :data:`MAX_RECORDS_PER_S` records per second, by a second bucket of
:data:`MAX_RECORD_BURST` records: a message that would overdraw it is refused whole with
``"rate-limited"`` and costs no records, so the client sends it again a little later
(a message that surely would is refused before its JSON is parsed). At
most :data:`MAX_PENDING` accepted batches wait for ``run``; beyond that messages
are refused with ``"busy"`` until it catches up.

Error codes: ``"closed"``, ``"rate-limited"``, ``"too-large"``, ``"busy"``,
``"invalid-json"``, ``"invalid-message"``, ``"too-many-records"``, ``"invalid-sample"``.

Examples
--------
>>> dev = WebSocketDevice()
>>> dev.push_json('{"type": "samples", "hr": [[1.0, 72]], "rr": [[1.0, 0.83]]}')
IngestResult(accepted=2, duplicates=0, seq=1)
>>> try:
...     dev.push_json('{"type": "samples", "hr": [[1.0, 720]]}')
... except IngestError as exc:
...     print(exc.code, "-", exc.message)
invalid-sample - hr[0]: bpm must satisfy 0 <= bpm <= 300 bpm, got 720
"""

from __future__ import annotations

import asyncio
import collections
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import pydantic

from cardiopace.devices.base import DeviceClient, DeviceFault, DeviceKind, SampleSink
from cardiopace.devices.errors import InvalidSampleError
from cardiopace.devices.factory import validate_config
from cardiopace.devices.samples import (
    AccSample,
    CadenceSample,
    HrSample,
    RespSample,
    RrSample,
    Sample,
)

__all__ = [
    "MAX_MESSAGES_PER_S",
    "MAX_MESSAGE_BYTES",
    "MAX_PENDING",
    "MAX_RECORDS",
    "MAX_RECORDS_PER_S",
    "MAX_RECORD_BURST",
    "IngestError",
    "IngestMessage",
    "IngestResult",
    "WebSocketConfig",
    "WebSocketDevice",
]

MAX_RECORDS = 5000
"""Most records one message may carry, all lists together."""
MAX_MESSAGE_BYTES = 512 * 1024
"""Longest message, bytes of UTF-8 text."""
MAX_MESSAGES_PER_S = 20
"""Sustained message rate, messages/s (also the burst size)."""
MAX_RECORDS_PER_S = 500
"""Sustained record rate, records/s: about 8 times what a 50-Hz accelerometer sends with
its HR, R-R and respiration belt, so that a device catches up after a gap, but one device
cannot make the store's writer work for many sessions (5,000-record messages at 20 a
second are 100,000 records/s)."""
MAX_RECORD_BURST = 4 * MAX_RECORDS
"""Records accepted at once before the sustained rate applies: a phone's whole buffer
after a gap (the phone page keeps at most 60 s, about 4,000 records), several times over."""
MAX_PENDING = 256
"""Most accepted batches waiting for ``run``."""
_REFUSED_KEPT = 1024  # batches whose refused count waits for its answer

Clock = Callable[[], float]

_Pair = tuple[float, float]
_Quad = tuple[float, float, float, float]


_STREAMS = ("hr", "rr", "acc", "resp", "cadence")  # the lists of a message


class IngestMessage(pydantic.BaseModel):
    """One ``"samples"`` message (see the module docstring); every list is optional."""

    model_config = pydantic.ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    type: Literal["samples"]
    hr: list[_Pair] = pydantic.Field(default_factory=list)
    rr: list[_Pair] = pydantic.Field(default_factory=list)
    acc: list[_Quad] = pydantic.Field(default_factory=list)
    resp: list[_Pair] = pydantic.Field(default_factory=list)
    cadence: list[_Pair] = pydantic.Field(default_factory=list)

    @property
    def n_records(self) -> int:
        """Records in all lists."""
        return len(self.hr) + len(self.rr) + len(self.acc) + len(self.resp) + len(self.cadence)


@dataclass(frozen=True, slots=True)
class IngestResult:
    """What :meth:`WebSocketDevice.push_json` accepted.

    Attributes
    ----------
    accepted : int
        Records queued for the sink.
    duplicates : int
        Records skipped because this device already delivered them (a resend).
    seq : int
        The batch number that must be stored before the answer: this message's, or for a
        message of duplicates only, the latest batch pushed (its records may be the ones
        still on their way to the store). 0 when nothing was ever pushed.
    """

    accepted: int
    duplicates: int = 0
    seq: int = 0


class IngestError(ValueError):
    """A pushed message was refused; nothing of it is delivered.

    Parameters
    ----------
    code : str
        Machine-readable reason (see the module docstring).
    message : str
        What is wrong, in words fit for the client.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class WebSocketConfig(pydantic.BaseModel):
    """JSON configuration of :class:`WebSocketDevice`: ``{"kind": "websocket"}``."""

    model_config = pydantic.ConfigDict(extra="forbid", strict=True)

    kind: Literal["websocket"]


def _location(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "message"


def _repeated_end(records: list[Sample], tail: collections.deque[Sample] | None) -> int:
    """The largest ``k`` such that the first ``k`` of ``records`` are the last ``k`` of
    ``tail``, in order (0 when they do not start with its end).

    Examples
    --------
    >>> tail = collections.deque([HrSample(1.0, 70), HrSample(2.0, 71)])
    >>> _repeated_end([HrSample(2.0, 71), HrSample(3.0, 72)], tail)
    1
    >>> _repeated_end([HrSample(1.0, 70), HrSample(3.0, 72)], tail)
    0
    """
    if not tail or not records:
        return 0
    end = tail[-1]
    best = 0
    last = list(tail)[-len(records) :]
    for j, s in enumerate(records[: len(last)]):
        if s == end and records[: j + 1] == last[len(last) - j - 1 :]:
            best = j + 1
    return best


def _fewest_records(text: str) -> int:
    """A lower bound on the records a message carries, read without parsing it.

    A message's ``[`` open its lists (at most one per stream) and its records, so a message
    with ``k`` of them carries at least ``k - len(_STREAMS)`` records. A message that the
    record budget cannot take is refused on this count, before the JSON is parsed: parsing
    5,000 records costs the event loop about 15 ms, and a flood of refused messages would
    otherwise cost that each.
    """
    return max(0, text.count("[") - len(_STREAMS))


def _build(msg: IngestMessage) -> list[Sample]:
    """The records of a message, or an IngestError naming the first bad one."""
    streams: tuple[tuple[str, list[_Pair] | list[_Quad], Callable[..., Sample]], ...] = (
        ("hr", msg.hr, HrSample),
        ("rr", msg.rr, RrSample),
        ("acc", msg.acc, AccSample),
        ("resp", msg.resp, RespSample),
        ("cadence", msg.cadence, CadenceSample),
    )
    out: list[Sample] = []
    for name, rows, make in streams:
        for i, row in enumerate(rows):
            try:
                out.append(make(*row))
            except InvalidSampleError as exc:
                raise IngestError("invalid-sample", f"{name}[{i}]: {exc}") from exc
    return out


class WebSocketDevice(DeviceClient):
    """Samples pushed by the API's websocket endpoint, delivered by :meth:`run`.

    Parameters
    ----------
    clock : callable, optional
        Monotonic time, s, for the rate limit; default :func:`time.monotonic`.

    Notes
    -----
    :meth:`push_json`, :meth:`connection_lost` and :meth:`run` must be called from the
    same event loop (the endpoint's handler and the session task share it).
    """

    kind = DeviceKind.WEBSOCKET

    def __init__(self, *, clock: Clock | None = None) -> None:
        self._clock: Clock = time.monotonic if clock is None else clock
        self._tokens = float(MAX_MESSAGES_PER_S)
        self._refilled = self._clock()
        self._record_tokens = float(MAX_RECORD_BURST)
        self._records_refilled = self._refilled
        self._pending: collections.deque[tuple[int, list[Sample]]] = collections.deque()
        self._wake: asyncio.Event | None = None
        self._closed = False
        self._lost: str | None = None
        self.accepted = 0
        self.rejected = 0
        self.duplicates = 0
        self.pushed = 0
        """Batches queued by :meth:`push_json` so far."""
        self.delivered = 0
        """Batches :meth:`run` has handed to the sink so far (in order, so every batch
        numbered up to this is in the sink's hands)."""
        self._refused: dict[int, int] = {}  # batch number: records the sink did not take
        # per stream: its last MAX_RECORDS records delivered, in order
        self._tail: dict[type, collections.deque[Sample]] = {}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> WebSocketDevice:
        """Build from ``{"kind": "websocket"}``.

        Raises
        ------
        DeviceConfigError
            If the config has other fields.
        """
        validate_config(WebSocketConfig, config, "websocket device config")
        return cls()

    # -- ingest (called by the endpoint) -----------------------------------------------

    def push_json(self, text: str) -> IngestResult:
        """Validate one message and queue its records for the sink.

        Parameters
        ----------
        text : str
            The message as received (see the module docstring).

        Returns
        -------
        IngestResult
            How many records were accepted.

        Raises
        ------
        IngestError
            If the device is closed, the client is over its rate, the message is too
            large or malformed, or any record is invalid (nothing is queued then).
        """
        try:
            batch = self._validate(text)
        except IngestError:
            self.rejected += 1
            raise
        batch, duplicates = self._skip_delivered(batch)
        if batch:
            self.pushed += 1
            self._pending.append((self.pushed, batch))
            if self._wake is not None:
                self._wake.set()
        self.accepted += 1
        self.duplicates += duplicates
        return IngestResult(accepted=len(batch), duplicates=duplicates, seq=self.pushed)

    def refused(self, seq: int) -> int:
        """How many records of batch ``seq`` the sink did not take (out of order, say),
        once :meth:`run` has delivered it; asked once per batch, by its answer.

        Parameters
        ----------
        seq : int
            :attr:`IngestResult.seq` of a message that carried records.
        """
        return self._refused.pop(seq, 0)

    def connection_lost(self, reason: str = "websocket closed") -> None:
        """The endpoint's connection dropped: ``run`` reports a fatal fault and returns.

        Parameters
        ----------
        reason : str
            Goes into the fault's message.
        """
        if self._closed or self._lost is not None:
            return
        self._lost = reason or "websocket closed"
        if self._wake is not None:
            self._wake.set()

    # -- DeviceClient ------------------------------------------------------------------

    async def run(self, sink: SampleSink) -> None:
        """Deliver the pushed batches to ``sink`` in order until closed or lost.

        Batches accepted before :meth:`close` are still delivered; after
        :meth:`connection_lost` the queued batches go out, then one fatal
        ``"port-lost"`` fault.

        Parameters
        ----------
        sink : SampleSink
        """
        self._wake = asyncio.Event()
        while True:
            while self._pending:
                seq, batch = self._pending.popleft()
                refused = sink.on_samples(batch)
                if refused:
                    self._refused[seq] = refused
                    while len(self._refused) > _REFUSED_KEPT:
                        del self._refused[next(iter(self._refused))]
                self.delivered = seq
            if self._lost is not None:
                sink.on_fault(DeviceFault("port-lost", self._lost, fatal=True))
                return
            if self._closed:
                return
            self._wake.clear()
            await self._wake.wait()

    async def close(self) -> None:
        """Refuse further messages and make ``run`` return; safe to call more than once."""
        self._closed = True
        if self._wake is not None:
            self._wake.set()

    # -- internals -----------------------------------------------------------------------

    def _skip_delivered(self, batch: list[Sample]) -> tuple[list[Sample], int]:
        """Drop the records this device already delivered: per stream, the leading
        records of the batch that repeat, in order, the last ones it delivered.

        A message in flight when its answer is lost (a dropped socket, a relay that timed
        out) is sent again by the phone, often with newer records after its own. Its old
        records are the same data, not a fault of the device: they are skipped and
        counted, so they neither reach the session twice nor raise its out-of-order alarm.
        Only a repeat of the stream's end is one: records that match older ones (a device
        whose clock restarted, sending the same values at the same stamps again) are new,
        and so are records after one the session refused (stamped far ahead, say). The
        memory holds the last :data:`MAX_RECORDS` records of each stream, one message's
        worth. A resend of records the session refused is skipped too: its first answer
        said what became of them.
        """
        streams: dict[type, list[Sample]] = {}
        for s in batch:
            streams.setdefault(type(s), []).append(s)
        skip = {
            kind: _repeated_end(records, self._tail.get(kind)) for kind, records in streams.items()
        }
        kept: list[Sample] = []
        duplicates = 0
        for s in batch:
            kind = type(s)
            if skip[kind] > 0:
                skip[kind] -= 1
                duplicates += 1
                continue
            kept.append(s)
            tail = self._tail.get(kind)
            if tail is None:
                tail = self._tail[kind] = collections.deque(maxlen=MAX_RECORDS)
            tail.append(s)
        return kept, duplicates

    def _take_token(self) -> bool:
        now = self._clock()
        elapsed = max(0.0, now - self._refilled)
        self._refilled = now
        self._tokens = min(float(MAX_MESSAGES_PER_S), self._tokens + elapsed * MAX_MESSAGES_PER_S)
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def _refill_records(self) -> None:
        now = self._clock()
        elapsed = max(0.0, now - self._records_refilled)
        self._records_refilled = now
        self._record_tokens = min(
            float(MAX_RECORD_BURST), self._record_tokens + elapsed * MAX_RECORDS_PER_S
        )

    def _could_take_records(self, n: int) -> bool:
        self._refill_records()
        return self._record_tokens >= n

    def _take_records(self, n: int) -> bool:
        self._refill_records()
        if self._record_tokens < n:
            return False
        self._record_tokens -= n
        return True

    def _validate(self, text: str) -> list[Sample]:
        if self._closed or self._lost is not None:
            raise IngestError("closed", "the device is closed; no more samples are accepted")
        if not self._take_token():
            raise IngestError(
                "rate-limited", f"more than {MAX_MESSAGES_PER_S} messages per second; slow down"
            )
        if not isinstance(text, str):
            raise IngestError("invalid-message", f"message must be text, got {type(text).__name__}")
        # a str of n characters is at least n bytes of UTF-8: skip encoding a huge one
        if len(text) > MAX_MESSAGE_BYTES or len(text.encode("utf-8", "surrogatepass")) > (
            MAX_MESSAGE_BYTES
        ):
            raise IngestError(
                "too-large", f"message must be at most {MAX_MESSAGE_BYTES} bytes of UTF-8"
            )
        if len(self._pending) >= MAX_PENDING:
            raise IngestError("busy", "too many batches waiting to be processed; retry shortly")
        if not self._could_take_records(_fewest_records(text)):
            raise self._records_refused()
        try:
            msg = IngestMessage.model_validate_json(text)
        except pydantic.ValidationError as exc:
            errors = exc.errors()
            if any(e["type"] in ("json_invalid", "json_type") for e in errors):
                raise IngestError("invalid-json", f"not a JSON object: {errors[0]['msg']}") from exc
            shown = "; ".join(f"{_location(e['loc'])}: {e['msg']}" for e in errors[:5])
            more = f" (and {len(errors) - 5} more)" if len(errors) > 5 else ""
            raise IngestError("invalid-message", shown + more) from exc
        n = msg.n_records
        if n > MAX_RECORDS:
            raise IngestError(
                "too-many-records", f"a message may carry at most {MAX_RECORDS} records, got {n}"
            )
        if not self._take_records(n):
            raise self._records_refused()
        return _build(msg)

    def _records_refused(self) -> IngestError:
        return IngestError(
            "rate-limited",
            f"more than {MAX_RECORDS_PER_S} records per second (bursts up to "
            f"{MAX_RECORD_BURST}); send this message again shortly",
        )
