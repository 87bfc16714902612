"""CSAFE framing and the few CSAFE responses the project reads (heart rate, cadence).

CSAFE (Communications SpecificAtion for Fitness Equipment) is the serial protocol of
many ergometers, rowers and treadmills; the Concept2 Performance Monitors (PM3–PM5)
speak it over USB HID, RS-232 and BLE. This module is pure: bytes in, records out.

Framing (CSAFE Protocol Technical Specification, "Frame Protocol", §2)
-----------------------------------------------------------------------
A standard frame is ``F1 <frame contents> <checksum> F2``:

- ``0xF1`` standard start flag, ``0xF2`` stop flag;
- the checksum is the XOR of all frame-contents bytes (starting from 0), taken
  before stuffing;
- byte stuffing: any byte ``0xF0``–``0xF3`` inside the contents *or the checksum* is
  sent as the two bytes ``0xF3, 0x00``–``0x03`` (``F3`` then the low two bits), so
  the flags can only appear at the ends of a frame.

Extended frames (start flag ``0xF0`` followed by destination and source addresses) are
not supported: the decoder reports them as garbage. The Concept2 PM documents a
maximum frame of 96 bytes; the decoder's default bound (256 stuffed bytes between the
flags) is looser on purpose and only protects the buffer.

Commands and responses (CSAFE spec §3; Concept2 "PM CSAFE Communication Definition")
------------------------------------------------------------------------------------
A request's contents are a list of commands; short commands (``0x80``–``0xFF``) are a
single byte. A response's contents are a status byte followed, for each command, by
``<command id> <byte count> <data bytes>``. The status byte holds the server state in
bits 0–3, the previous frame's status in bits 4–5 (0 ok, 1 reject, 2 bad, 3 not ready)
and the frame toggle in bit 7.

- ``CSAFE_GETHRCUR_CMD`` = ``0xB0``: 1 data byte, current heart rate, beats/min
  (0 when no heart-rate belt is paired).
- ``CSAFE_GETCADENCE_CMD`` = ``0xA7``: 3 data bytes, the rate as uint16 LSB first, then
  a units specifier: ``0x51`` steps/min, ``0x52`` revolutions/min, ``0x53`` strides/min,
  ``0x54`` strokes/min (a rower reports strokes/min).

Verification notes: the framing, the status-byte masks (``0x80``, ``0x30``, ``0x0F``),
the command ids and the response data lengths were checked against public
implementations that cite the specification (Concept2 PM SDK headers as used by
PyRow's ``csafe_dic.py``, ``ergarcade``'s C ``csafe.h``, and OpenRowingCommunity's
``csafe-fitness`` which quotes §2.1.2 of the framework spec); the primary PDFs were not
available. In particular ``GETCADENCE`` is ``0xA7`` in every source found (``0x9A`` is
``CSAFE_GETMOTORCURRENT_CMD``), and the unit codes come from the units table as
reproduced in ``csafe-fitness`` (``lib/src/types/enumtypes.dart``), not from the PDF.

References
----------
FitLinxx / CSAFE Committee, "Communications SpecificAtion for Fitness Equipment (CSAFE)
Protocol Technical Specification", v1.x (framing §2, commands §3, units table).
Concept2, "Concept2 PM Communication Interface Definition" (CSAFE command set of the
PM3/PM4/PM5).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from cardiopace.devices.errors import RAW_KEEP, FrameError

__all__ = [
    "CMD_GETCADENCE",
    "CMD_GETHRCUR",
    "CMD_GETSTATUS",
    "EXTENDED_START_FLAG",
    "MAX_FRAME_BYTES",
    "START_FLAG",
    "STOP_FLAG",
    "STUFF_FLAG",
    "CsafeCadence",
    "CsafeDecoder",
    "CsafeResponse",
    "PreviousFrameStatus",
    "RateUnit",
    "build_request",
    "cadence_from_response",
    "checksum",
    "encode_frame",
    "heart_rate_from_response",
    "parse_cadence",
    "parse_heart_rate",
    "parse_response",
    "request_cadence",
    "request_heart_rate",
]

EXTENDED_START_FLAG = 0xF0
START_FLAG = 0xF1
STOP_FLAG = 0xF2
STUFF_FLAG = 0xF3

CMD_GETSTATUS = 0x80
"""``CSAFE_GETSTATUS_CMD``: no data; the response is the status byte alone."""
CMD_GETCADENCE = 0xA7
"""``CSAFE_GETCADENCE_CMD``: rate (uint16, LSB first) and a units specifier."""
CMD_GETHRCUR = 0xB0
"""``CSAFE_GETHRCUR_CMD``: current heart rate, 1 byte, beats/min."""

MAX_FRAME_BYTES = 256
"""Default bound on the stuffed bytes between start and stop flag."""


class RateUnit(IntEnum):
    """CSAFE units specifiers of the per-minute rates a cadence response may carry."""

    STEPS_PER_MIN = 0x51
    REVOLUTIONS_PER_MIN = 0x52
    STRIDES_PER_MIN = 0x53
    STROKES_PER_MIN = 0x54


class PreviousFrameStatus(IntEnum):
    """Bits 4–5 of the status byte: how the server took the previous frame."""

    OK = 0
    REJECT = 1
    BAD = 2
    NOT_READY = 3


def _as_bytes(name: str, data: object) -> bytes:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"{name} must be bytes-like, got {type(data).__name__}")
    return bytes(data)


def checksum(contents: bytes) -> int:
    """XOR of all frame-contents bytes, starting from 0.

    Parameters
    ----------
    contents : bytes
        Unstuffed frame contents.

    Returns
    -------
    int
        Checksum byte, 0–255.

    Examples
    --------
    >>> hex(checksum(bytes([0xA7, 0xB0])))
    '0x17'
    """
    x = 0
    for b in _as_bytes("contents", contents):
        x ^= b
    return x


def _stuff(data: bytes) -> bytes:
    out = bytearray()
    for b in data:
        if 0xF0 <= b <= 0xF3:
            out += bytes((STUFF_FLAG, b & 0x03))
        else:
            out.append(b)
    return bytes(out)


def encode_frame(payload: bytes) -> bytes:
    """Wrap frame contents into a standard CSAFE frame.

    Parameters
    ----------
    payload : bytes
        Frame contents (commands for a request, status and data for a response).

    Returns
    -------
    bytes
        ``F1``, the stuffed contents and checksum, ``F2``.

    Examples
    --------
    >>> encode_frame(bytes([0xB0])).hex(" ")
    'f1 b0 b0 f2'
    >>> encode_frame(bytes([0x01, 0xF1])).hex(" ")   # F1 and the checksum F0 are stuffed
    'f1 01 f3 01 f3 00 f2'
    """
    contents = _as_bytes("payload", payload)
    return (
        bytes((START_FLAG,)) + _stuff(contents + bytes((checksum(contents),))) + bytes((STOP_FLAG,))
    )


def build_request(*commands: int) -> bytes:
    """A framed request made of short (data-less) CSAFE commands.

    Parameters
    ----------
    *commands : int
        Short command ids, each in ``0x80``–``0xFF``; at least one.

    Returns
    -------
    bytes
        The encoded frame.

    Examples
    --------
    >>> build_request(CMD_GETCADENCE, CMD_GETHRCUR).hex(" ")
    'f1 a7 b0 17 f2'
    """
    if not commands:
        raise ValueError("build_request needs at least one command")
    for c in commands:
        if isinstance(c, bool) or not isinstance(c, int) or not 0x80 <= c <= 0xFF:
            raise ValueError(f"each command must be a short command id in 0x80..0xFF, got {c!r}")
    return encode_frame(bytes(commands))


def request_heart_rate() -> bytes:
    """The framed ``CSAFE_GETHRCUR_CMD`` request (``F1 B0 B0 F2``)."""
    return build_request(CMD_GETHRCUR)


def request_cadence() -> bytes:
    """The framed ``CSAFE_GETCADENCE_CMD`` request (``F1 A7 A7 F2``)."""
    return build_request(CMD_GETCADENCE)


class _State(IntEnum):
    IDLE = 0  # hunting for a start flag; other bytes are garbage
    FRAME = 1  # inside a frame
    ESCAPE = 2  # inside a frame, after a stuff flag
    SKIP = 3  # the current frame is already reported bad: drop up to F2 or F1


class CsafeDecoder:
    """Streaming decoder that finds standard CSAFE frames in a byte stream.

    Feed it bytes as they arrive, cut anywhere. Good frames come out as their
    (unstuffed) contents without the checksum; every problem comes out as a
    :class:`~cardiopace.devices.errors.FrameError` *record* (returned, never raised):

    - garbage outside frames, reported once per run when the next start flag arrives
      (or every ``max_frame_bytes`` bytes of a long run);
    - a frame cut by a new start flag;
    - bad stuffing (``F3`` followed by anything but ``00``–``03``, or a bare ``F0``);
    - a wrong checksum, an empty frame (no checksum byte);
    - an oversized frame (more than ``max_frame_bytes`` bytes between the flags).

    After an error it resynchronises on the next ``F1``. The output does not depend on
    how the stream is cut into chunks.

    Parameters
    ----------
    max_frame_bytes : int, bytes
        Bound on the stuffed bytes between start and stop flag; at least 2.

    Examples
    --------
    >>> dec = CsafeDecoder()
    >>> dec.feed(b"\\x00\\xf1\\x81\\xb0")
    [FrameError('1 garbage byte(s) outside a frame', raw=b'\\x00')]
    >>> dec.feed(b"\\x01\\x48\\x78\\xf2")
    [b'\\x81\\xb0\\x01H']
    """

    def __init__(self, max_frame_bytes: int = MAX_FRAME_BYTES) -> None:
        if isinstance(max_frame_bytes, bool) or not isinstance(max_frame_bytes, int):
            raise TypeError(f"max_frame_bytes must be an int, got {max_frame_bytes!r}")
        if max_frame_bytes < 2:
            raise ValueError(f"max_frame_bytes must be >= 2, got {max_frame_bytes}")
        self._max = max_frame_bytes
        self._state = _State.IDLE
        self._body = bytearray()  # unstuffed contents + checksum of the current frame
        self._raw = bytearray()  # first RAW_KEEP bytes as received (from F1, or garbage)
        self._raw_len = 0  # stuffed bytes between the flags so far (or garbage count)

    def _keep(self, b: int) -> None:
        if len(self._raw) < RAW_KEEP:
            self._raw.append(b)

    def _start_frame(self) -> None:
        self._state = _State.FRAME
        self._body.clear()
        self._raw.clear()
        self._raw_len = 0
        self._keep(START_FLAG)

    def _fail(self, out: list[bytes | FrameError], reason: str, state: _State) -> None:
        out.append(FrameError(reason, bytes(self._raw)))
        self._state = state
        self._body.clear()
        self._raw.clear()
        self._raw_len = 0

    def _garbage(self, out: list[bytes | FrameError]) -> None:
        if self._raw_len:
            out.append(
                FrameError(f"{self._raw_len} garbage byte(s) outside a frame", bytes(self._raw))
            )
        self._raw.clear()
        self._raw_len = 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes | FrameError]:
        """Decode the next chunk of the stream.

        Parameters
        ----------
        data : bytes-like
            The next bytes, cut anywhere.

        Returns
        -------
        list of bytes or FrameError
            Frame contents (without checksum) and error records, in stream order.
        """
        out: list[bytes | FrameError] = []
        for b in _as_bytes("data", data):
            state = self._state
            if state is _State.IDLE:
                if b == START_FLAG:
                    self._garbage(out)
                    self._start_frame()
                else:
                    self._keep(b)
                    self._raw_len += 1
                    if self._raw_len >= self._max:
                        self._garbage(out)
                continue
            if state is _State.SKIP:
                if b == START_FLAG:
                    self._start_frame()
                elif b == STOP_FLAG:
                    self._state = _State.IDLE
                continue
            # Inside a frame (FRAME or ESCAPE).
            if b == START_FLAG:
                self._fail(out, "frame cut: start flag before stop flag", _State.FRAME)
                self._start_frame()
                continue
            self._keep(b)
            if b == STOP_FLAG:
                if state is _State.ESCAPE:
                    self._fail(out, "bad byte stuffing: stuff flag before stop flag", _State.IDLE)
                else:
                    self._end_frame(out)
                continue
            self._raw_len += 1
            if self._raw_len > self._max:
                self._fail(out, f"frame longer than {self._max} bytes", _State.SKIP)
                continue
            if state is _State.ESCAPE:
                if b <= 0x03:
                    self._body.append(0xF0 | b)
                    self._state = _State.FRAME
                else:
                    self._fail(out, f"bad byte stuffing: 0xF3 followed by 0x{b:02X}", _State.SKIP)
            elif b == STUFF_FLAG:
                self._state = _State.ESCAPE
            elif b == EXTENDED_START_FLAG:
                self._fail(out, "bad byte stuffing: bare 0xF0 inside a frame", _State.SKIP)
            else:
                self._body.append(b)
        return out

    def flush(self) -> list[FrameError]:
        """End of stream: report pending garbage or an unfinished frame, and reset.

        Returns
        -------
        list of FrameError
            Empty, or one error.
        """
        out: list[bytes | FrameError] = []
        if self._state is _State.IDLE:
            self._garbage(out)
        elif self._state is not _State.SKIP:
            self._fail(out, "frame cut at end of stream (no stop flag)", _State.IDLE)
        self._state = _State.IDLE
        self._body.clear()
        self._raw.clear()
        self._raw_len = 0
        return [r for r in out if isinstance(r, FrameError)]

    def _end_frame(self, out: list[bytes | FrameError]) -> None:
        if not self._body:
            self._fail(out, "empty frame: no checksum byte", _State.IDLE)
            return
        contents, received = bytes(self._body[:-1]), self._body[-1]
        computed = checksum(contents)
        if computed != received:
            self._fail(
                out,
                f"checksum mismatch: computed 0x{computed:02X}, received 0x{received:02X}",
                _State.IDLE,
            )
            return
        out.append(contents)
        self._state = _State.IDLE
        self._body.clear()
        self._raw.clear()
        self._raw_len = 0


@dataclass(frozen=True, slots=True)
class CsafeResponse:
    """A parsed CSAFE response: the status byte and one data block per command.

    Attributes
    ----------
    status : int
        The status byte.
    blocks : tuple of (int, bytes)
        ``(command id, data bytes)`` in the order received.
    """

    status: int
    blocks: tuple[tuple[int, bytes], ...]

    @property
    def server_state(self) -> int:
        """Server state, bits 0–3 (1 ready, 2 idle, 3 have ID, 5 in use, 6 paused, ...)."""
        return self.status & 0x0F

    @property
    def previous_frame_status(self) -> PreviousFrameStatus:
        """How the server took the previous frame, bits 4–5."""
        return PreviousFrameStatus((self.status >> 4) & 0x03)

    @property
    def frame_toggle(self) -> bool:
        """Frame toggle, bit 7 (alternates with each frame the server answers)."""
        return bool(self.status & 0x80)

    def get(self, command: int) -> bytes | None:
        """Data bytes of the first block for ``command``, or ``None`` if absent."""
        for cmd, data in self.blocks:
            if cmd == command:
                return data
        return None


def parse_response(payload: bytes) -> CsafeResponse:
    """Split the contents of a response frame into status and command blocks.

    Parameters
    ----------
    payload : bytes
        Frame contents as returned by :class:`CsafeDecoder` (no flags, no checksum).

    Returns
    -------
    CsafeResponse

    Raises
    ------
    FrameError
        If the payload is empty or a block is truncated.

    Examples
    --------
    >>> r = parse_response(bytes([0x05, 0xB0, 0x01, 72]))
    >>> r.server_state, r.get(CMD_GETHRCUR)
    (5, b'H')
    """
    data = _as_bytes("payload", payload)
    if not data:
        raise FrameError("empty CSAFE response: no status byte")
    blocks: list[tuple[int, bytes]] = []
    i = 1
    while i < len(data):
        if i + 1 >= len(data):
            raise FrameError(
                f"CSAFE response truncated: command 0x{data[i]:02X} at offset {i} "
                "has no byte count",
                data,
            )
        cmd, count = data[i], data[i + 1]
        start, end = i + 2, i + 2 + count
        if end > len(data):
            raise FrameError(
                f"CSAFE response truncated: command 0x{cmd:02X} announces {count} byte(s), "
                f"{len(data) - start} left",
                data,
            )
        blocks.append((cmd, data[start:end]))
        i = end
    return CsafeResponse(status=data[0], blocks=tuple(blocks))


def parse_heart_rate(data: bytes) -> int:
    """Decode the data of a ``CSAFE_GETHRCUR_CMD`` response.

    Parameters
    ----------
    data : bytes
        The block's data bytes: exactly one.

    Returns
    -------
    int, bpm
        Current heart rate; 0 means no heart-rate belt (left to the caller).

    Raises
    ------
    FrameError
        If ``data`` is not one byte long.
    """
    data = _as_bytes("data", data)
    if len(data) != 1:
        raise FrameError(f"GETHRCUR data must be 1 byte, got {len(data)}", data)
    return data[0]


@dataclass(frozen=True, slots=True)
class CsafeCadence:
    """A cadence or stroke rate from ``CSAFE_GETCADENCE_CMD``.

    Attributes
    ----------
    per_minute : int, 1/min
        Rate in the units of ``unit``.
    unit : RateUnit
        CSAFE units specifier.
    """

    per_minute: int
    unit: RateUnit

    @property
    def hz(self) -> float:
        """Rate in Hz (events per second)."""
        return self.per_minute / 60.0


def parse_cadence(data: bytes) -> CsafeCadence:
    """Decode the data of a ``CSAFE_GETCADENCE_CMD`` response.

    Parameters
    ----------
    data : bytes
        Exactly three bytes: rate LSB, rate MSB, units specifier.

    Returns
    -------
    CsafeCadence

    Raises
    ------
    FrameError
        If ``data`` is not three bytes or the unit is not a per-minute rate.

    Examples
    --------
    >>> c = parse_cadence(bytes([24, 0, 0x54]))
    >>> c.per_minute, c.unit.name, c.hz
    (24, 'STROKES_PER_MIN', 0.4)
    """
    data = _as_bytes("data", data)
    if len(data) != 3:
        raise FrameError(f"GETCADENCE data must be 3 bytes, got {len(data)}", data)
    try:
        unit = RateUnit(data[2])
    except ValueError as exc:
        raise FrameError(
            f"GETCADENCE unit 0x{data[2]:02X} is not a per-minute rate unit "
            f"(expected one of {', '.join(f'0x{u:02X}' for u in RateUnit)})",
            data,
        ) from exc
    return CsafeCadence(per_minute=data[0] | (data[1] << 8), unit=unit)


def heart_rate_from_response(response: CsafeResponse) -> int | None:
    """Heart rate in a response, bpm, or ``None`` if it holds no ``GETHRCUR`` block.

    Raises
    ------
    FrameError
        If the block is malformed.
    """
    data = response.get(CMD_GETHRCUR)
    return None if data is None else parse_heart_rate(data)


def cadence_from_response(response: CsafeResponse) -> CsafeCadence | None:
    """Cadence in a response, or ``None`` if it holds no ``GETCADENCE`` block.

    Raises
    ------
    FrameError
        If the block is malformed.
    """
    data = response.get(CMD_GETCADENCE)
    return None if data is None else parse_cadence(data)
