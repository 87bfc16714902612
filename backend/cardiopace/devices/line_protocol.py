"""The text line protocol spoken by sensor gateways over a serial port.

Protocol
--------
A gateway (a microcontroller that reads a chest belt, an accelerometer and a
respiratory belt) sends one record per line, ASCII text (UTF-8 is accepted, but every
valid record is ASCII)::

    HR,<t>,<bpm>             heart rate, bpm
    RR,<t>,<s>               R-R interval, s, stamped at the beat that ends it
    ACC,<t>,<ax>,<ay>,<az>   acceleration per axis, m/s²
    RESP,<t>,<v>             respiratory-belt signal, device units

- ``<t>`` is the time in seconds on the gateway's own clock (any origin, >= 0,
  non-decreasing is expected but not enforced here).
- Numbers are decimal: an optional sign, digits with an optional fraction, an optional
  exponent (``72``, ``0.812``, ``-9.81``, ``1.5e3``). ``nan``, ``inf``, hexadecimal and
  digit separators are not numbers here.
- Fields are separated by a comma; spaces and tabs around a field are ignored. The
  record type is upper case and exact.
- A line ends with LF; a CR before the LF is dropped (so CRLF works). At most
  :data:`MAX_LINE_BYTES` (256) bytes may precede the LF, CR included.
- Blank lines and lines whose first non-blank character is ``#`` (comments) are
  ignored.
- Values are range-checked as in :mod:`cardiopace.devices.samples` (bpm 0–300, R-R
  0.2–3 s, each axis within ±16 g, every value finite).

Example::

    # gateway v1.2, belt H10
    HR,12.000,72
    RR,12.000,0.833
    ACC,12.020,0.12,-9.79,0.40
    RESP,12.040,512

Errors
------
The decoder never raises on bad input. Every bad line (unknown type, wrong field count,
a field that is not a number, a value out of range, bytes that are not UTF-8, a line
longer than the limit) yields one :class:`LineError` record with the reason and the
first bytes of the line, and decoding resumes after the next LF. An overlong line is
reported once, when the limit is crossed, and its bytes are discarded up to the next
LF, so the buffer stays bounded whatever the line sends. Because the decoder works on
bytes and splits only at LF (which never occurs inside a multi-byte UTF-8 character),
the records do not depend on how the stream is cut into chunks.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

from cardiopace.devices.errors import RAW_KEEP, InvalidSampleError
from cardiopace.devices.samples import AccSample, HrSample, RespSample, RrSample, Sample

__all__ = [
    "MAX_LINE_BYTES",
    "LineDecoder",
    "LineError",
    "format_record",
    "parse_line",
]

MAX_LINE_BYTES = 256
"""Longest line the decoder accepts, bytes before the LF (CR included)."""

_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_BLANK = b" \t"


@dataclass(frozen=True, slots=True)
class LineError:
    """A line that could not be decoded.

    Attributes
    ----------
    reason : str
        What is wrong, fit for a log line.
    raw : bytes
        The first bytes of the offending line (at most ``RAW_KEEP``, without the LF).
    """

    reason: str
    raw: bytes


def _hr(v: list[float]) -> Sample:
    return HrSample(v[0], v[1])


def _rr(v: list[float]) -> Sample:
    return RrSample(v[0], v[1])


def _acc(v: list[float]) -> Sample:
    return AccSample(v[0], v[1], v[2], v[3])


def _resp(v: list[float]) -> Sample:
    return RespSample(v[0], v[1])


# type -> (names of the numeric fields, constructor)
_RECORDS: dict[str, tuple[tuple[str, ...], Callable[[list[float]], Sample]]] = {
    "HR": (("t", "bpm"), _hr),
    "RR": (("t", "s"), _rr),
    "ACC": (("t", "ax", "ay", "az"), _acc),
    "RESP": (("t", "v"), _resp),
}


def parse_line(line: bytes) -> Sample | LineError | None:
    """Decode one line of the gateway protocol.

    Parameters
    ----------
    line : bytes
        One line without its LF; a trailing CR is dropped.

    Returns
    -------
    Sample or LineError or None
        The sample; a :class:`LineError` if the line is bad; ``None`` for a blank line
        or a comment.

    Examples
    --------
    >>> parse_line(b"HR,12.5,72\\r")
    HrSample(t=12.5, bpm=72.0)
    >>> parse_line(b"# comment") is None
    True
    >>> parse_line(b"HR,12.5").reason
    'HR needs 2 fields (t,bpm), got 1'
    """
    raw = bytes(line[:RAW_KEEP])
    if line.endswith(b"\r"):
        line = line[:-1]
    stripped = line.strip(_BLANK)
    if not stripped or stripped.startswith(b"#"):
        return None
    try:
        text = stripped.decode("utf-8")
    except UnicodeDecodeError as exc:
        return LineError(f"not valid UTF-8 (byte {exc.start})", raw)
    kind, _, rest = text.partition(",")
    kind = kind.strip(" \t")
    spec = _RECORDS.get(kind)
    if spec is None:
        shown = kind if len(kind) <= 16 else kind[:16] + "…"
        return LineError(f"unknown record type {shown!r} (expected HR, RR, ACC or RESP)", raw)
    names, build = spec
    fields = [f.strip(" \t") for f in rest.split(",")] if rest or "," in text else []
    if len(fields) != len(names):
        return LineError(
            f"{kind} needs {len(names)} fields ({','.join(names)}), got {len(fields)}", raw
        )
    values: list[float] = []
    for name, field in zip(names, fields, strict=True):
        if not _NUMBER.fullmatch(field):
            shown = field if len(field) <= 16 else field[:16] + "…"
            return LineError(f"{kind} field {name} is not a decimal number: {shown!r}", raw)
        values.append(float(field))
    try:
        return build(values)
    except InvalidSampleError as exc:
        return LineError(f"{kind}: {exc}", raw)


def format_record(sample: HrSample | RrSample | AccSample | RespSample) -> bytes:
    """Encode a sample as one protocol line (with CRLF), as a gateway would send it.

    Used by simulators and tests; ``repr`` of a float round-trips exactly.

    Parameters
    ----------
    sample : HrSample or RrSample or AccSample or RespSample
        The record to encode.

    Returns
    -------
    bytes
        ASCII line ending in CRLF.

    Examples
    --------
    >>> format_record(HrSample(1.5, 72.0))
    b'HR,1.5,72.0\\r\\n'
    """
    values: tuple[float, ...]
    if isinstance(sample, HrSample):
        kind, values = "HR", (sample.t, sample.bpm)
    elif isinstance(sample, RrSample):
        kind, values = "RR", (sample.t, sample.rr_s)
    elif isinstance(sample, AccSample):
        kind, values = "ACC", (sample.t, sample.ax, sample.ay, sample.az)
    elif isinstance(sample, RespSample):
        kind, values = "RESP", (sample.t, sample.value)
    else:
        raise TypeError(f"sample must be an HR, RR, ACC or RESP sample, got {type(sample)!r}")
    text = ",".join([kind, *(repr(float(v)) for v in values)])
    return text.encode("ascii") + b"\r\n"


class LineDecoder:
    """Streaming decoder of the gateway line protocol.

    Feed it bytes as they arrive, cut anywhere; it returns the records of every line
    completed so far and keeps the unfinished tail (bounded by ``max_line_bytes``).

    Parameters
    ----------
    max_line_bytes : int, bytes
        Longest accepted line before the LF, CR included; at least 16.

    Examples
    --------
    >>> dec = LineDecoder()
    >>> dec.feed(b"HR,1,7")
    []
    >>> dec.feed(b"2\\r\\nRR,1,0.8")
    [HrSample(t=1.0, bpm=72.0)]
    >>> dec.feed(b"\\n")
    [RrSample(t=1.0, rr_s=0.8)]
    """

    def __init__(self, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        if isinstance(max_line_bytes, bool) or not isinstance(max_line_bytes, int):
            raise TypeError(f"max_line_bytes must be an int, got {max_line_bytes!r}")
        if max_line_bytes < 16:
            raise ValueError(f"max_line_bytes must be >= 16, got {max_line_bytes}")
        self._max = max_line_bytes
        self._buf = bytearray()
        self._discarding = False

    @property
    def pending(self) -> int:
        """Bytes of the unfinished line held in the buffer."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Sample | LineError]:
        """Decode the next chunk of the stream.

        Parameters
        ----------
        data : bytes-like
            The next bytes, cut anywhere.

        Returns
        -------
        list of Sample or LineError
            One record per bad line and per good data line completed in this chunk, in
            stream order. Never raises for bad content.
        """
        if not isinstance(data, bytes | bytearray | memoryview):
            raise TypeError(f"data must be bytes-like, got {type(data).__name__}")
        chunk = bytes(data)
        out: list[Sample | LineError] = []
        start, n = 0, len(chunk)
        while start < n:
            nl = chunk.find(b"\n", start)
            end = n if nl < 0 else nl
            if not self._discarding:
                # Keep at most max+1 bytes: enough to know that the line is too long.
                room = self._max + 1 - len(self._buf)
                self._buf += chunk[start : start + min(room, end - start)]
                if len(self._buf) > self._max:
                    out.append(
                        LineError(
                            f"line longer than {self._max} bytes; discarded up to the next LF",
                            bytes(self._buf[:RAW_KEEP]),
                        )
                    )
                    self._buf.clear()
                    self._discarding = True
            if nl < 0:
                break
            if self._discarding:
                self._discarding = False
            else:
                record = parse_line(bytes(self._buf))
                if record is not None:
                    out.append(record)
            self._buf.clear()
            start = nl + 1
        return out

    def flush(self) -> list[Sample | LineError]:
        """End of stream: report an unfinished last line, and reset.

        A line without its LF may have been cut mid-number (``HR,3,7`` of ``HR,3,72``),
        so it is reported as a :class:`LineError`, never decoded.

        Returns
        -------
        list of LineError
            Empty, or one error for an unfinished data line (an unfinished blank
            line or comment is dropped silently).
        """
        out: list[Sample | LineError] = []
        if not self._discarding and parse_line(bytes(self._buf)) is not None:
            out.append(LineError("line cut at end of stream (no LF)", bytes(self._buf[:RAW_KEEP])))
        self._buf.clear()
        self._discarding = False
        return out
