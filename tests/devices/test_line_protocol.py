"""Gateway line protocol: records, errors, chunking independence, garbage robustness.

The fixtures are written by hand from the protocol as documented in
``cardiopace.devices.line_protocol``.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cardiopace.devices.errors import RAW_KEEP
from cardiopace.devices.line_protocol import (
    MAX_LINE_BYTES,
    LineDecoder,
    LineError,
    format_record,
    parse_line,
)
from cardiopace.devices.samples import AccSample, HrSample, RespSample, RrSample

STREAM = (
    b"# gateway v1.2\r\n"
    b"HR,12.000,72\r\n"
    b"\r\n"
    b"RR,12.000,0.833\n"
    b"ACC, 12.020 ,0.12,-9.79,4e-1\r\n"
    b"RESP,12.040,512\n"
    b"   \t\n"
    b"  # indented comment with caf\xc3\xa9\n"
    b"HR,13,7\xc3\xa92\n"  # a multi-byte char inside a number
    b"HR,13,\xff\xfe\n"  # not UTF-8
    b"XX,1,2\n"
    b"HR,1\n"
    b"HR,1,2,3\n"
    b"HR,1,nan\n"
    b"HR,1,400\n"
    b"RR,1,0x10\n"
    b"RESP,14.5,-3\n"
)
EXPECTED_SAMPLES = [
    HrSample(12.0, 72.0),
    RrSample(12.0, 0.833),
    AccSample(12.02, 0.12, -9.79, 0.4),
    RespSample(12.04, 512.0),
    RespSample(14.5, -3.0),
]


def _decode_all(chunks: list[bytes], max_line: int = MAX_LINE_BYTES) -> list[object]:
    dec = LineDecoder(max_line)
    out: list[object] = []
    for c in chunks:
        out.extend(dec.feed(c))
    return out


def test_stream_gives_samples_and_one_error_per_bad_line() -> None:
    out = _decode_all([STREAM])
    assert [r for r in out if not isinstance(r, LineError)] == EXPECTED_SAMPLES
    errors = [r for r in out if isinstance(r, LineError)]
    assert len(errors) == 8
    reasons = [e.reason for e in errors]
    assert "not a decimal number" in reasons[0]
    assert reasons[1].startswith("not valid UTF-8")
    assert reasons[2].startswith("unknown record type 'XX'")
    assert reasons[3] == "HR needs 2 fields (t,bpm), got 1"
    assert reasons[4] == "HR needs 2 fields (t,bpm), got 3"
    assert "not a decimal number: 'nan'" in reasons[5]
    assert reasons[6].startswith("HR: bpm must satisfy")
    assert "not a decimal number: '0x10'" in reasons[7]
    assert errors[2].raw == b"XX,1,2"


def test_every_split_point_gives_the_same_records() -> None:
    whole = _decode_all([STREAM])
    for i in range(len(STREAM) + 1):
        assert _decode_all([STREAM[:i], STREAM[i:]]) == whole, i
    assert _decode_all([bytes([b]) for b in STREAM]) == whole


def test_overlong_line_is_reported_once_and_buffer_stays_bounded() -> None:
    dec = LineDecoder()
    out = dec.feed(b"HR,1,60\n" + b"A" * 300)
    assert out[0] == HrSample(1.0, 60.0)
    assert len(out) == 2 and isinstance(out[1], LineError)
    assert out[1].reason.startswith(f"line longer than {MAX_LINE_BYTES} bytes")
    assert out[1].raw == b"A" * RAW_KEEP
    for _ in range(100):  # a line that never ends
        assert dec.feed(b"B" * 1000) == []
        assert dec.pending <= MAX_LINE_BYTES + 1
    assert dec.feed(b"C\nHR,2,61\n") == [HrSample(2.0, 61.0)]  # resynchronised


def test_line_at_the_limit_is_accepted() -> None:
    line = b"HR,1," + b"0" * (MAX_LINE_BYTES - 8) + b"72"
    line += b" " * (MAX_LINE_BYTES - len(line))
    assert len(line) == MAX_LINE_BYTES
    assert _decode_all([line + b"\n"]) == [HrSample(1.0, 72.0)]
    assert isinstance(_decode_all([line + b" \n"])[0], LineError)


def test_flush_reports_a_cut_last_line() -> None:
    dec = LineDecoder()
    assert dec.feed(b"HR,1,60\nHR,2,7") == [HrSample(1.0, 60.0)]
    out = dec.flush()
    assert len(out) == 1 and isinstance(out[0], LineError) and out[0].raw == b"HR,2,7"
    assert dec.pending == 0
    dec.feed(b"# no newline")
    assert dec.flush() == []


def test_parse_line_and_format_record() -> None:
    assert parse_line(b"") is None
    assert parse_line(b"#x") is None
    assert parse_line(b"RR,1.5,0.75\r") == RrSample(1.5, 0.75)
    assert format_record(AccSample(1.0, 0.5, -9.75, 0.0)) == b"ACC,1.0,0.5,-9.75,0.0\r\n"


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="max_line_bytes"):
        LineDecoder(4)
    with pytest.raises(TypeError):
        LineDecoder().feed("HR,1,2\n")  # type: ignore[arg-type]


_T = st.floats(0.0, 1e9)
_SAMPLES = st.one_of(
    st.builds(HrSample, _T, st.floats(0.0, 300.0)),
    st.builds(RrSample, _T, st.floats(0.2, 3.0)),
    st.builds(AccSample, _T, st.floats(-150.0, 150.0), st.floats(-150, 150), st.floats(-1, 1)),
    st.builds(RespSample, _T, st.floats(-1e6, 1e6)),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=400), max_size=8))
def test_random_garbage_never_raises_and_stays_bounded(chunks: list[bytes]) -> None:
    dec = LineDecoder()
    for c in chunks:
        for r in dec.feed(c):
            if isinstance(r, LineError):
                assert len(r.raw) <= RAW_KEEP
        assert dec.pending <= MAX_LINE_BYTES + 1
    dec.flush()


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.tuples(st.binary(max_size=300), _SAMPLES), min_size=1, max_size=6),
    st.binary(max_size=300),
    st.lists(st.integers(0, 10_000), max_size=6),
)
def test_valid_lines_embedded_in_garbage_are_recovered(
    parts: list[tuple[bytes, HrSample | RrSample | AccSample | RespSample]],
    tail: bytes,
    cuts: list[int],
) -> None:
    stream = b"".join(g + b"\n" + format_record(s) for g, s in parts) + tail
    points = sorted({min(c, len(stream)) for c in cuts})
    chunks = [stream[a:b] for a, b in zip([0, *points], [*points, len(stream)], strict=True)]
    out = _decode_all(chunks)
    assert out == _decode_all([stream])
    got = iter([r for r in out if not isinstance(r, LineError)])
    # Every embedded record comes out, in order (garbage may add records of its own).
    assert all(any(r == s for r in got) for _, s in parts)
