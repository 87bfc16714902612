"""Websocket ingest device (cardiopace.devices.websocket): validation, limits, delivery."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Sequence
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cardiopace.devices.base import DeviceFault, DeviceKind
from cardiopace.devices.factory import DeviceConfigError
from cardiopace.devices.samples import (
    AccSample,
    CadenceSample,
    HrSample,
    RespSample,
    RrSample,
    Sample,
)
from cardiopace.devices.websocket import (
    _STREAMS,
    MAX_MESSAGE_BYTES,
    MAX_MESSAGES_PER_S,
    MAX_PENDING,
    MAX_RECORD_BURST,
    MAX_RECORDS,
    MAX_RECORDS_PER_S,
    IngestError,
    IngestMessage,
    IngestResult,
    WebSocketDevice,
    _fewest_records,
)


class Sink:
    def __init__(self) -> None:
        self.batches: list[list[Sample]] = []
        self.faults: list[DeviceFault] = []

    def on_samples(self, samples: Sequence[Sample]) -> None:
        self.batches.append(list(samples))

    def on_fault(self, fault: DeviceFault) -> None:
        self.faults.append(fault)


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _msg(**streams: object) -> str:
    return json.dumps({"type": "samples", **streams})


def _code(dev: WebSocketDevice, text: str) -> str:
    with pytest.raises(IngestError) as info:
        dev.push_json(text)
    assert info.value.message and str(info.value).startswith(info.value.code + ": ")
    return info.value.code


def test_a_message_becomes_records_delivered_in_order() -> None:
    dev = WebSocketDevice(clock=Clock())
    assert dev.kind is DeviceKind.WEBSOCKET
    sink = Sink()
    first = _msg(
        cadence=[[1.0, 1.5]],
        resp=[[1.0, 512]],
        acc=[[1.0, 0.1, -9.8, 0.4], [1.02, 0.2, -9.7, 0.3]],
        rr=[[1.0, 0.8]],
        hr=[[1.0, 72]],
    )

    async def main() -> None:
        assert dev.push_json(first) == IngestResult(accepted=6, seq=1)  # before run starts
        assert dev.delivered == 0
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0)
        assert dev.delivered == 1
        assert dev.push_json(_msg(hr=[[2.0, 73.5]])) == IngestResult(accepted=1, seq=2)
        # nothing is fine; it waits on the batch before it
        assert dev.push_json(_msg()) == IngestResult(accepted=0, seq=2)
        await asyncio.sleep(0)
        assert dev.delivered == 2
        await dev.close()
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert sink.batches == [
        [
            HrSample(1.0, 72.0),
            RrSample(1.0, 0.8),
            AccSample(1.0, 0.1, -9.8, 0.4),
            AccSample(1.02, 0.2, -9.7, 0.3),
            RespSample(1.0, 512.0),
            CadenceSample(1.0, 1.5),
        ],
        [HrSample(2.0, 73.5)],
    ]
    assert sink.faults == []
    assert (dev.accepted, dev.rejected) == (3, 0)


def test_the_records_a_sink_refuses_are_counted_for_their_own_batch() -> None:
    """A sink that refuses some records of a batch (a session, for records out of order)
    says how many; the device keeps that count for the batch's answer, once."""

    class Refusing(Sink):
        def on_samples(self, samples: Sequence[Sample]) -> int:
            super().on_samples(samples)
            return sum(1 for s in samples if isinstance(s, HrSample) and s.bpm == 0)

    dev = WebSocketDevice(clock=Clock())
    sink = Refusing()

    async def main() -> tuple[int, int, int, int]:
        a = dev.push_json(_msg(hr=[[1.0, 0], [2.0, 0], [3.0, 70]]))
        b = dev.push_json(_msg(hr=[[4.0, 71]]))
        c = dev.push_json(_msg(hr=[[5.0, 0]]))
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0)
        await dev.close()
        await asyncio.wait_for(task, 1.0)
        return dev.refused(a.seq), dev.refused(b.seq), dev.refused(c.seq), dev.refused(a.seq)

    assert asyncio.run(main()) == (2, 0, 1, 0)


def test_only_a_repeat_of_a_streams_end_is_a_duplicate() -> None:
    """A repeat is of the records last delivered, in order. A record stamped far ahead
    moved the device's memory of its stream past everything after it, so that later
    resends went through as out-of-order records; and a device whose clock restarted had
    its new records that matched old ones (same stamp, same value) dropped as
    duplicates."""
    dev = WebSocketDevice(clock=Clock())
    sink = Sink()

    async def main() -> list[IngestResult]:
        out = [
            dev.push_json(_msg(hr=[[506.0, 75], [506.0 + 1e7, 75]])),  # the session refuses one
            dev.push_json(_msg(hr=[[507.0, 76], [508.0, 77]])),
            dev.push_json(_msg(hr=[[507.0, 76], [508.0, 77]])),  # resent
            dev.push_json(_msg(resp=[[float(t), 0.5] for t in range(30)])),
            # the device's clock restarted: new records, some equal to old ones
            dev.push_json(_msg(resp=[[float(t), 0.7 if t % 2 else 0.5] for t in range(10)])),
            dev.push_json(_msg(resp=[[8.0, 0.5], [9.0, 0.7], [10.0, 0.5]])),  # resent + 1
        ]
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0)
        await dev.close()
        await asyncio.wait_for(task, 1.0)
        return out

    got = [(r.accepted, r.duplicates) for r in asyncio.run(main())]
    assert got == [(2, 0), (2, 0), (0, 2), (30, 0), (10, 0), (1, 2)]


def test_a_resent_message_is_not_delivered_twice() -> None:
    """The phone resends a message whose answer it lost, merged with newer records: the
    old records are skipped and counted (no second delivery, so no out-of-order fault in
    the session), the new ones go through. A record that goes back in time with other
    values is delivered, for the session to reject as out of order."""
    dev = WebSocketDevice(clock=Clock())
    sink = Sink()
    first = _msg(rr=[[1.0, 0.8], [1.8, 0.8]], acc=[[1.0, 0.1, -9.8, 0.4]], hr=[[1.0, 72]])
    resent = _msg(
        rr=[[1.0, 0.8], [1.8, 0.8], [2.6, 0.8]],
        acc=[[1.0, 0.1, -9.8, 0.4], [1.02, 0.2, -9.7, 0.3]],
        hr=[[1.0, 72], [2.0, 73]],
    )
    backwards = _msg(rr=[[2.0, 0.5]])

    async def main() -> None:
        assert dev.push_json(first) == IngestResult(accepted=4, seq=1)
        assert dev.push_json(resent) == IngestResult(accepted=3, duplicates=4, seq=2)
        # all duplicates: answered once the batches before it are stored
        assert dev.push_json(resent) == IngestResult(accepted=0, duplicates=7, seq=2)
        assert dev.push_json(backwards) == IngestResult(accepted=1, seq=3)
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0)
        await dev.close()
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert sink.batches == [
        [
            HrSample(1.0, 72.0),
            RrSample(1.0, 0.8),
            RrSample(1.8, 0.8),
            AccSample(1.0, 0.1, -9.8, 0.4),
        ],
        [HrSample(2.0, 73.0), RrSample(2.6, 0.8), AccSample(1.02, 0.2, -9.7, 0.3)],
        [RrSample(2.0, 0.5)],
    ]
    assert (dev.accepted, dev.duplicates) == (4, 11)


def test_one_bad_record_rejects_the_whole_message() -> None:
    dev = WebSocketDevice(clock=Clock())
    with pytest.raises(IngestError) as info:
        dev.push_json(_msg(hr=[[1.0, 72], [2.0, 72]], rr=[[1.0, 0.8], [2.0, 0.1]]))
    assert info.value.code == "invalid-sample"
    assert info.value.message == "rr[1]: rr_s must satisfy 0.2 <= rr_s <= 3 s, got 0.1"
    for bad in (
        _msg(hr=[[-1.0, 72]]),
        _msg(acc=[[0.0, 0.0, 0.0, 200.0]]),
        _msg(cadence=[[0.0, 6.0]]),
    ):
        assert _code(dev, bad) == "invalid-sample"
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        await dev.close()
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert sink.batches == []  # nothing of a rejected message was delivered
    assert dev.rejected == 4


@pytest.mark.parametrize(
    ("text", "code", "fragment"),
    [
        ('{"type": "samples", "hr": [[1, 72]', "invalid-json", "EOF"),
        ("", "invalid-json", "Invalid JSON"),
        ("[1, 2]", "invalid-message", "Input should be an object"),
        ('{"type": "heartbeat"}', "invalid-message", "type: Input should be 'samples'"),
        ('{"hr": [[1, 72]]}', "invalid-message", "type: Field required"),
        ('{"type": "samples", "spo2": []}', "invalid-message", "spo2: Extra inputs"),
        ('{"type": "samples", "hr": [["1", 72]]}', "invalid-message", "hr[0][0]: Input should"),
        ('{"type": "samples", "hr": [[1, true]]}', "invalid-message", "hr[0][1]"),
        ('{"type": "samples", "hr": [[1, NaN]]}', "invalid-message", "finite number"),
        ('{"type": "samples", "hr": [[1, 1e999]]}', "invalid-message", "finite number"),
        ('{"type": "samples", "acc": [[1, 2, 3]]}', "invalid-message", "acc[0][3]: Field"),
        ('{"type": "samples", "rr": [[1, 0.8, 2]]}', "invalid-message", "rr[0]: Tuple"),
        ('{"type": "samples", "rr": {"t": 1}}', "invalid-message", "rr: Input should be"),
    ],
)
def test_malformed_messages(text: str, code: str, fragment: str) -> None:
    dev = WebSocketDevice(clock=Clock())
    with pytest.raises(IngestError) as info:
        dev.push_json(text)
    assert info.value.code == code
    assert fragment in info.value.message


def test_record_count_limit() -> None:
    dev = WebSocketDevice(clock=Clock())
    half = MAX_RECORDS // 2
    ok = _msg(hr=[[float(i), 70] for i in range(half)], resp=[[float(i), 1] for i in range(half)])
    assert dev.push_json(ok).accepted == MAX_RECORDS
    over = _msg(hr=[[float(i), 70] for i in range(half)], rr=[[0.0, 0.8]] * (half + 1))
    with pytest.raises(IngestError) as info:
        dev.push_json(over)
    assert info.value.code == "too-many-records" and str(MAX_RECORDS + 1) in info.value.message


def test_size_limit_counts_utf8_bytes() -> None:
    dev = WebSocketDevice(clock=Clock())
    # fewer characters than the limit, but two bytes each: refused before parsing
    wide = '{"type": "samples", "note": "' + "é" * (MAX_MESSAGE_BYTES // 2 + 10) + '"}'
    assert len(wide) < MAX_MESSAGE_BYTES < len(wide.encode())
    assert _code(dev, wide) == "too-large"
    assert _code(dev, " " * (MAX_MESSAGE_BYTES + 1)) == "too-large"
    # exactly at the limit (trailing blanks are valid JSON) it is accepted
    padded = _msg(hr=[[1.0, 72]]).ljust(MAX_MESSAGE_BYTES)
    assert dev.push_json(padded).accepted == 1


def test_rate_limit_is_a_token_bucket_on_the_injected_clock() -> None:
    clock = Clock()
    dev = WebSocketDevice(clock=clock)
    good = _msg(hr=[[1.0, 72]])
    for _ in range(MAX_MESSAGES_PER_S):  # the burst
        dev.push_json(good)
    assert _code(dev, good) == "rate-limited"
    clock.now += 0.5 / MAX_MESSAGES_PER_S  # half a token
    assert _code(dev, good) == "rate-limited"
    clock.now += 0.5 / MAX_MESSAGES_PER_S + 1e-9  # one whole token since the burst
    dev.push_json(good)
    assert _code(dev, good) == "rate-limited"
    clock.now += 10.0  # refills up to the burst size, not beyond
    for _ in range(MAX_MESSAGES_PER_S):
        dev.push_json(good)
    assert _code(dev, good) == "rate-limited"
    # rejected messages spend tokens too
    clock.now += 1.0
    for _ in range(MAX_MESSAGES_PER_S):
        assert _code(dev, "not json") == "invalid-json"
    assert _code(dev, good) == "rate-limited"


def test_backlog_limit_when_run_does_not_keep_up() -> None:
    clock = Clock()
    dev = WebSocketDevice(clock=clock)

    def good(i: int) -> str:  # each message new data (a repeat would be a duplicate)
        return _msg(hr=[[float(i), 72]])

    for i in range(MAX_PENDING):
        clock.now += 1.0  # stay under the rate limit
        dev.push_json(good(i))
    clock.now += 1.0
    assert _code(dev, good(MAX_PENDING)) == "busy"
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0)
        clock.now += 1.0
        dev.push_json(good(MAX_PENDING))  # drained: accepted again
        await dev.close()
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert len(sink.batches) == MAX_PENDING + 1


def test_close_delivers_what_was_accepted_then_refuses() -> None:
    dev = WebSocketDevice(clock=Clock())
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0)
        dev.push_json(_msg(hr=[[1.0, 72]]))
        await dev.close()
        await dev.close()
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert sink.batches == [[HrSample(1.0, 72.0)]]
    assert sink.faults == []
    assert _code(dev, _msg(hr=[[2.0, 72]])) == "closed"


def test_connection_lost_is_one_fatal_fault_after_the_queued_batches() -> None:
    dev = WebSocketDevice(clock=Clock())
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0)
        dev.push_json(_msg(rr=[[1.0, 0.8]]))
        dev.connection_lost("phone page went away")
        dev.connection_lost("again")  # once only
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert sink.batches == [[RrSample(1.0, 0.8)]]
    assert sink.faults == [DeviceFault("port-lost", "phone page went away", fatal=True)]
    assert _code(dev, _msg()) == "closed"


def test_from_config() -> None:
    assert isinstance(WebSocketDevice.from_config({"kind": "websocket"}), WebSocketDevice)
    with pytest.raises(DeviceConfigError, match=r"token: Extra inputs are not permitted"):
        WebSocketDevice.from_config({"kind": "websocket", "token": "x"})


def _acc(t0: float, n: int) -> str:
    return _msg(acc=[[t0 + i / 50.0, 0.1, 9.8, 0.2] for i in range(n)])


def test_records_are_limited_too_with_a_burst_for_catching_up() -> None:
    # one device sending 5,000-record messages at the message limit made the store's
    # writer carry 100,000 records/s, and every other request waited on it
    clock = Clock()
    dev = WebSocketDevice(clock=clock)
    t = 0.0
    for _ in range(MAX_RECORD_BURST // MAX_RECORDS):  # a phone's buffer after a gap
        assert dev.push_json(_acc(t, MAX_RECORDS)).accepted == MAX_RECORDS
        t += MAX_RECORDS / 50.0
    clock.now += 1.0  # message tokens back; one second of records only
    with pytest.raises(IngestError) as info:
        dev.push_json(_acc(t, MAX_RECORDS))
    assert info.value.code == "rate-limited" and "records per second" in info.value.message
    # a refused message costs no records: it goes through once they have refilled
    clock.now += MAX_RECORDS / MAX_RECORDS_PER_S - 1.0
    assert dev.push_json(_acc(t, MAX_RECORDS)).accepted == MAX_RECORDS
    assert _code(dev, _acc(t + 200.0, 1)) == "rate-limited"


def test_a_real_sensor_s_rate_is_never_refused() -> None:
    # a 50-Hz accelerometer with HR and R-R, sent twice a second for 10 minutes
    clock = Clock()
    dev = WebSocketDevice(clock=clock)
    for k in range(1200):
        t = k * 0.5
        text = _msg(
            acc=[[t + i / 50.0, 0.1, 9.8, 0.2] for i in range(25)],
            hr=[[t, 72]],
            rr=[[t, 0.83]],
        )
        assert dev.push_json(text).accepted == 27
        clock.now += 0.5
        dev._pending.clear()  # the session's task takes the batches as they come
    assert dev.rejected == 0


def test_a_message_over_the_record_budget_is_refused_before_it_is_parsed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # a flood of 5,000-record messages from several sockets of one token: each refused
    # message was parsed first (about 15 ms of the event loop each), and the service's
    # reads slowed to seconds
    clock = Clock()
    dev = WebSocketDevice(clock=clock)
    t = 0.0
    for _ in range(MAX_RECORD_BURST // MAX_RECORDS):
        dev.push_json(_acc(t, MAX_RECORDS))
        t += MAX_RECORDS / 50.0
    clock.now += 1.0
    parsed = []
    real = IngestMessage.model_validate_json

    def counting(text: str) -> IngestMessage:
        parsed.append(len(text))
        return real(text)

    monkeypatch.setattr(IngestMessage, "model_validate_json", counting)
    assert _code(dev, _acc(t, MAX_RECORDS)) == "rate-limited"
    assert parsed == []
    # one second refilled 500 records: a message of that many is parsed and taken
    assert dev.push_json(_acc(t, MAX_RECORDS_PER_S)).accepted == MAX_RECORDS_PER_S
    assert len(parsed) == 1


@given(
    st.dictionaries(
        st.sampled_from(["hr", "rr", "acc", "resp", "cadence"]),
        st.integers(min_value=0, max_value=30),
    )
)
def test_the_count_before_parsing_never_exceeds_the_records(sizes: dict[str, int]) -> None:
    """The bound read before parsing (`_fewest_records`) is at most the true count, for
    every mix of the message's lists, so no message the budget could take is refused."""
    body: dict[str, Any] = {
        k: [[float(i), 0.1, 9.8, 0.2] if k == "acc" else [float(i), 1.0] for i in range(n)]
        for k, n in sizes.items()
    }
    text = _msg(**body)
    n = IngestMessage.model_validate_json(text).n_records
    assert _fewest_records(text) <= n == sum(sizes.values())
    assert set(_STREAMS) == set(IngestMessage.model_fields) - {"type"}
