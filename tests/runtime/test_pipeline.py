"""The signal pipeline's control samples: implausible HR values are reported, never averaged."""

from __future__ import annotations

import math

from cardiopace.devices.samples import HrSample, RrSample
from cardiopace.runtime.pipeline import OUT_OF_ORDER, SignalPipeline
from cardiopace.science import safety as sf


def _feed_direct(p: SignalPipeline, values: dict[int, float]) -> list[tuple[float, float]]:
    implausible: list[tuple[float, float]] = []
    for sec, bpm in sorted(values.items()):
        p.add([HrSample(sec - 0.5, bpm)])
        implausible += p.advance(sec + 1.5).implausible
    return implausible


def test_implausible_direct_hr_never_enters_the_control_mean() -> None:
    # a direct-HR device glitching to 20 bpm (and once to 260) between readings of 150
    values = {t: 150.0 for t in range(1, 21)}
    values.update({12: 20.0, 14: 20.0, 16: 260.0, 18: 20.0})
    p = SignalPipeline("cycling", t0=0.0)
    implausible = _feed_direct(p, values)
    assert p.hr_mean(20.0) == 150.0  # before: 98 bpm, the glitches averaged in
    assert all(
        sf.HR_VALID_RANGE[0] <= v <= sf.HR_VALID_RANGE[1] for _, v in p.hr_hist if math.isfinite(v)
    )
    assert sum(math.isnan(v) for t, v in p.hr_hist if 10 < t <= 20) == 4  # missing seconds
    # still reported to the safety rules, once each, and counted
    assert sorted(v for _, v in implausible) == [20.0, 20.0, 20.0, 260.0]
    assert p.implausible_hr == 4


def test_implausible_seconds_count_as_missing_for_the_mean() -> None:
    # 6 implausible seconds of 10: too few valid samples for a 10-s mean
    values = {t: (25.0 if t % 10 < 6 else 120.0) for t in range(1, 21)}
    p = SignalPipeline("cycling", t0=0.0)
    _feed_direct(p, values)
    assert math.isnan(p.hr_mean(20.0))


def test_no_contact_zero_is_missing_but_not_implausible() -> None:
    p = SignalPipeline("cycling", t0=0.0)
    implausible = _feed_direct(p, {t: (0.0 if t == 5 else 100.0) for t in range(1, 11)})
    assert not implausible and p.implausible_hr == 0
    assert p.hr_mean(10.0) == 100.0


def test_hr_from_beats_is_unchanged() -> None:
    p = SignalPipeline("cycling", t0=0.0)
    p.add([RrSample(0.5 * i, 0.5) for i in range(1, 41)])
    p.advance(21.5)
    assert p.hr_mean(20.0) == 120.0
    assert p.implausible_hr == 0


def test_direct_hr_buffered_across_a_lost_connection_is_taken_late() -> None:
    # Found by an exploratory review: a phone that lost its connection for 15 s and then
    # sent the buffered seconds had them answered "accepted", then dropped as out of
    # order (its seconds' 1-Hz HR had gone out already), so they were never stored.
    p = SignalPipeline("cycling", t0=0.0)
    assert p.add([HrSample(0.5, 70.0)]) == [None]
    p.advance(16.0)  # 15 s of missing HR go out meanwhile
    late = [HrSample(0.5 + k, 70.0 + k) for k in range(1, 16)]
    assert p.add(late) == [None] * 15  # taken: the session stores them
    # seconds 2 to 14 had gone out (the stream waits 1.5 s): late, and missing for the
    # estimate; seconds 15 and 16 had not, and count
    assert p.late_hr == 13 and p.out_of_order == 0
    assert all(math.isnan(v) for t, v in p.hr_hist if 2 <= t <= 14)
    p.add([HrSample(16.5, 90.0)])
    assert p.advance(19.0).hr == [(15.0, 84.0), (16.0, 85.0), (17.0, 90.0)]
    # a record not after the stream's previous one is still out of order
    assert p.add([HrSample(16.5, 91.0), HrSample(10.0, 80.0)]) == [OUT_OF_ORDER, OUT_OF_ORDER]
    assert p.out_of_order == 2 and p.late_hr == 13
