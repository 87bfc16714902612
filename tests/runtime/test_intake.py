"""Device intake, pure (cardiopace.runtime.session.intake): device time mapped to session
time, and a batch sorted into store rows and counts."""

from __future__ import annotations

from cardiopace.devices.samples import AccSample, CadenceSample, HrSample, RrSample, Sample
from cardiopace.runtime.pipeline import OUT_OF_ORDER
from cardiopace.runtime.session.config import FUTURE
from cardiopace.runtime.session.intake import (
    Buffers,
    clock_jumped,
    clock_restarted,
    dropped_message,
    map_clock,
    merge_verdicts,
    sort_batch,
    too_far_ahead,
)


def test_the_first_batch_sets_the_offset_and_later_ones_keep_it() -> None:
    first = map_clock(None, [RrSample(1000.0, 0.6), RrSample(1000.6, 0.6)], 30.0, {})
    assert first.offset == 30.0 - 1000.6 and first.moved_s is None
    later = map_clock(first.offset, [RrSample(1010.0, 0.6)], 40.0, {RrSample: 30.0})
    assert later.offset == first.offset and later.moved_s is None


def test_a_device_clock_that_restarted_is_mapped_afresh() -> None:
    off = 30.0 - 1000.0
    last = {RrSample: 30.0, AccSample: 30.0}
    batch: list[Sample] = [RrSample(5.0, 0.6), AccSample(5.0, 0.0, 0.0, 9.8)]
    assert clock_restarted(batch, off, last)
    m = map_clock(off, batch, 40.0, last)
    assert m.offset == 35.0 and m.moved_s == 35.0 - off


def test_a_lone_late_record_or_one_lagging_stream_is_no_restart() -> None:
    off = 30.0 - 1000.0
    last = {RrSample: 30.0, AccSample: 30.0}
    assert not clock_restarted([RrSample(5.0, 0.6)], off, last)  # one record
    # one stream behind, the other on time
    assert not clock_restarted([RrSample(5.0, 0.6), AccSample(1000.0, 0, 0, 9.8)], off, last)
    # less than 5 s behind
    assert not clock_restarted([RrSample(996.0, 0.6), RrSample(996.6, 0.6)], off, last)
    # streams not seen yet say nothing
    assert not clock_restarted([HrSample(5.0, 70.0), HrSample(6.0, 70.0)], off, last)


def test_a_device_clock_set_forward_is_mapped_afresh_but_a_lone_record_is_refused() -> None:
    off = 0.0
    ahead = [RrSample(500.0, 0.6), RrSample(500.6, 0.6)]
    assert clock_jumped(ahead, off, 30.0)
    assert map_clock(off, ahead, 30.0, {RrSample: 29.0}).moved_s is not None
    lone = [RrSample(500.0, 0.6)]
    assert not clock_jumped(lone, off, 30.0)
    assert too_far_ahead([RrSample(31.0, 0.6), *lone], off, 30.0) == [False, True]


def test_verdicts_merge_the_refused_records_back_in_order() -> None:
    assert merge_verdicts([False, True, False], [None, OUT_OF_ORDER]) == [
        None,
        FUTURE,
        OUT_OF_ORDER,
    ]


def test_a_batch_is_sorted_into_rows_and_counts() -> None:
    batch: list[Sample] = [
        RrSample(10.0, 0.6),
        AccSample(10.0, 0.1, 0.2, 9.8),
        CadenceSample(10.0, 1.2),
        HrSample(10.0, 70.0),
        RrSample(9.0, 0.6),
    ]
    out = sort_batch(batch, [None, None, None, None, OUT_OF_ORDER], 5.0, 7, {RrSample: 14.0})
    assert out.received == {"rr": 2, "acc": 1, "cadence": 1, "hr": 1}
    assert out.dropped == {OUT_OF_ORDER: 1}
    assert out.rows["rr"] == [{"session_id": 7, "t": 15.0, "rr_s": 0.6}]
    assert out.rows["acc"] == [{"session_id": 7, "t": 15.0, "ax": 0.1, "ay": 0.2, "az": 9.8}]
    assert out.rows["er"] == [{"session_id": 7, "t": 15.0, "er_hz": 1.2}]
    assert out.rows["hr"] == [{"session_id": 7, "t": 15.0, "bpm": 70.0}]
    assert out.rr == [(15.0, 0.6)]
    assert out.stream_last[RrSample] == 15.0 and out.stream_last[AccSample] == 15.0


def test_buffers_put_failed_rows_back_before_new_ones() -> None:
    buf = Buffers()
    buf.extend({"rr": [{"t": 2.0}]})
    taken = buf.take()
    assert taken["rr"] == [{"t": 2.0}] and buf.rr == []
    buf.extend({"rr": [{"t": 3.0}]})
    buf.put_back(taken)
    assert [r["t"] for r in buf.rr] == [2.0, 3.0]


def test_the_fault_message_says_why() -> None:
    assert "repeated or backward" in dropped_message(OUT_OF_ORDER, 3)
    assert "ahead of the session clock" in dropped_message(FUTURE, 1)
    assert dropped_message("nan", 2).startswith("2 records with values")
