"""CSAFE framing, streaming decoder and response parsing.

Byte fixtures are written by hand from the CSAFE framing rules (start F1, stop F2,
F0–F3 stuffed as F3 00–03, checksum = XOR of the contents, stuffed too) and the command
layout of the Concept2 PM CSAFE definition (GETHRCUR 0xB0: 1 byte; GETCADENCE 0xA7:
rate LSB, MSB, unit), as cited in ``cardiopace.devices.csafe``.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cardiopace.devices.csafe import (
    CMD_GETCADENCE,
    CMD_GETHRCUR,
    MAX_FRAME_BYTES,
    CsafeCadence,
    CsafeDecoder,
    PreviousFrameStatus,
    RateUnit,
    build_request,
    cadence_from_response,
    checksum,
    encode_frame,
    heart_rate_from_response,
    parse_cadence,
    parse_heart_rate,
    parse_response,
    request_cadence,
    request_heart_rate,
)
from cardiopace.devices.errors import RAW_KEEP, FrameError

# Response of a PM in use (status 0x05) to GETCADENCE + GETHRCUR: 24 strokes/min, 72 bpm.
# Checksum by hand: 05^A7^03^18^00^54^B0^01^48 = 0x14.
RESPONSE_PAYLOAD = bytes([0x05, 0xA7, 0x03, 0x18, 0x00, 0x54, 0xB0, 0x01, 0x48])
RESPONSE_FRAME = bytes([0xF1, *RESPONSE_PAYLOAD, 0x14, 0xF2])


def _decode(chunks: list[bytes], max_frame: int = MAX_FRAME_BYTES) -> list[bytes | FrameError]:
    dec = CsafeDecoder(max_frame)
    out: list[bytes | FrameError] = []
    for c in chunks:
        out.extend(dec.feed(c))
    return out


def _key(records: list[bytes | FrameError]) -> list[object]:
    return [(r.reason, r.raw) if isinstance(r, FrameError) else r for r in records]


def test_encode_fixtures() -> None:
    assert checksum(RESPONSE_PAYLOAD) == 0x14
    assert encode_frame(RESPONSE_PAYLOAD) == RESPONSE_FRAME
    assert request_heart_rate() == bytes([0xF1, 0xB0, 0xB0, 0xF2])
    assert request_cadence() == bytes([0xF1, 0xA7, 0xA7, 0xF2])
    assert build_request(CMD_GETCADENCE, CMD_GETHRCUR) == bytes([0xF1, 0xA7, 0xB0, 0x17, 0xF2])
    # Contents needing stuffing: F0 F2 F3, checksum F0^F2^F3 = F1 (stuffed as well).
    assert encode_frame(bytes([0xF0, 0xF2, 0x10, 0xF3])) == bytes(
        [0xF1, 0xF3, 0x00, 0xF3, 0x02, 0x10, 0xF3, 0x03, 0xE1, 0xF2]
    )
    assert encode_frame(bytes([0x01, 0xF1])) == bytes([0xF1, 0x01, 0xF3, 0x01, 0xF3, 0x00, 0xF2])
    assert encode_frame(b"") == bytes([0xF1, 0x00, 0xF2])


def test_build_request_validates() -> None:
    with pytest.raises(ValueError, match="at least one"):
        build_request()
    with pytest.raises(ValueError, match=r"0x80\.\.0xFF"):
        build_request(0x1A)


def test_decode_stuffed_frames_and_garbage() -> None:
    stuffed = encode_frame(bytes([0xF0, 0xF2, 0x10, 0xF3]))
    out = _decode([b"\x00\x13" + RESPONSE_FRAME + b"\xf2\xf0zz" + stuffed])
    assert _key(out) == [
        ("2 garbage byte(s) outside a frame", b"\x00\x13"),
        RESPONSE_PAYLOAD,
        ("4 garbage byte(s) outside a frame", b"\xf2\xf0zz"),
        bytes([0xF0, 0xF2, 0x10, 0xF3]),
    ]


@pytest.mark.parametrize(
    ("stream", "reason"),
    [
        (b"\xf1\xb0\x01", "frame cut: start flag before stop flag"),
        (b"\xf1\xb0\x01\x48\x00\xf2", "checksum mismatch: computed 0xF9, received 0x00"),
        (b"\xf1\xb0\xf3\x05\x05\xf2", "bad byte stuffing: 0xF3 followed by 0x05"),
        (b"\xf1\xb0\xf3\xf2", "bad byte stuffing: stuff flag before stop flag"),
        (b"\xf1\xb0\xf0\xb0\xf2", "bad byte stuffing: bare 0xF0 inside a frame"),
        (b"\xf1\xf2", "empty frame: no checksum byte"),
    ],
)
def test_each_bad_frame_gives_one_error_then_resync(stream: bytes, reason: str) -> None:
    out = _decode([stream + request_heart_rate()])
    assert len(out) == 2
    assert isinstance(out[0], FrameError) and out[0].reason == reason
    assert out[0].raw.startswith(b"\xf1")
    assert out[1] == bytes([0xB0])


def test_oversized_frame_is_bounded() -> None:
    dec = CsafeDecoder(max_frame_bytes=32)
    out = dec.feed(b"\xf1" + b"\x11" * 1000 + b"\xf2")
    assert _key(out) == [("frame longer than 32 bytes", b"\xf1" + b"\x11" * 33)]
    assert dec.feed(RESPONSE_FRAME) == [RESPONSE_PAYLOAD]
    # A long run of garbage is reported every max_frame_bytes bytes, not buffered.
    assert len(dec.feed(b"\x00" * 100)) == 3
    assert _key(list(dec.flush())) == [("4 garbage byte(s) outside a frame", b"\x00" * 4)]
    big = CsafeDecoder()
    big.feed(b"\xf1" + b"\x22" * 200)
    assert _key(list(big.flush())) == [
        ("frame cut at end of stream (no stop flag)", b"\xf1" + b"\x22" * (RAW_KEEP - 1))
    ]
    assert big.flush() == []


def test_every_split_point_gives_the_same_records() -> None:
    stream = (
        b"\x07" + RESPONSE_FRAME + b"\xf1\xb0\xf3\x09\xf2" + encode_frame(b"\xf3\xf1") + b"\xf1\x01"
    )
    whole = _key(_decode([stream]))
    assert len(whole) == 4  # the last frame is unfinished
    for i in range(len(stream) + 1):
        assert _key(_decode([stream[:i], stream[i:]])) == whole, i
    assert _key(_decode([bytes([b]) for b in stream])) == whole


def test_parse_response_fixture() -> None:
    r = parse_response(RESPONSE_PAYLOAD)
    assert r.server_state == 5
    assert r.previous_frame_status is PreviousFrameStatus.OK
    assert not r.frame_toggle
    assert r.blocks == ((0xA7, bytes([0x18, 0x00, 0x54])), (0xB0, bytes([0x48])))
    assert heart_rate_from_response(r) == 72
    cad = cadence_from_response(r)
    assert cad == CsafeCadence(24, RateUnit.STROKES_PER_MIN)
    assert cad is not None and cad.hz == pytest.approx(0.4, abs=1e-12)
    status_only = parse_response(bytes([0xA9]))  # 0x80 toggle + 0x20 previous BAD + state 9
    assert status_only.frame_toggle
    assert status_only.previous_frame_status is PreviousFrameStatus.BAD
    assert status_only.server_state == 9
    assert heart_rate_from_response(status_only) is None
    assert cadence_from_response(status_only) is None


def test_cadence_in_revolutions_and_16_bit() -> None:
    # 0x012C = 300 rev/min, LSB first.
    assert parse_cadence(bytes([0x2C, 0x01, 0x52])) == CsafeCadence(
        300, RateUnit.REVOLUTIONS_PER_MIN
    )


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"", "no status byte"),
        (bytes([0x05, 0xB0]), "has no byte count"),
        (bytes([0x05, 0xB0, 0x02, 0x48]), "announces 2 byte"),
    ],
)
def test_parse_response_truncated(payload: bytes, match: str) -> None:
    with pytest.raises(FrameError, match=match):
        parse_response(payload)


def test_bad_data_blocks() -> None:
    with pytest.raises(FrameError, match="1 byte"):
        parse_heart_rate(b"\x48\x00")
    with pytest.raises(FrameError, match="3 bytes"):
        parse_cadence(b"\x18\x00")
    with pytest.raises(FrameError, match="0x24 is not a per-minute"):
        parse_cadence(bytes([0x18, 0x00, 0x24]))  # 0x24 = metres


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_random_garbage_never_raises(chunks: list[bytes]) -> None:
    dec = CsafeDecoder()
    for c in chunks:
        for r in dec.feed(c):
            assert isinstance(r, bytes | FrameError)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=100))
def test_encode_decode_round_trip(payload: bytes) -> None:
    frame = encode_frame(payload)
    assert frame[0] == 0xF1 and frame[-1] == 0xF2
    assert not any(b in (0xF0, 0xF1, 0xF2) for b in frame[1:-1])
    assert CsafeDecoder().feed(frame) == [payload]


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.tuples(st.binary(max_size=80), st.binary(max_size=60)), min_size=1, max_size=5),
    st.binary(max_size=80),
    st.lists(st.integers(0, 5000), max_size=6),
)
def test_frames_embedded_in_garbage_are_recovered(
    parts: list[tuple[bytes, bytes]], tail: bytes, cuts: list[int]
) -> None:
    stream = b"".join(g + encode_frame(p) for g, p in parts) + tail
    points = sorted({min(c, len(stream)) for c in cuts})
    chunks = [stream[a:b] for a, b in zip([0, *points], [*points, len(stream)], strict=True)]
    out = _decode(chunks)
    assert _key(out) == _key(_decode([stream]))
    got = iter([r for r in out if isinstance(r, bytes)])
    # Every embedded frame comes out, in order (garbage may hold frames of its own).
    assert all(any(r == p for r in got) for _, p in parts)
