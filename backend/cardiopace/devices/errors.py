"""The device layer's exception hierarchy.

Each error derives from a builtin so that callers who do not know this package can
still catch it (``except ValueError``), while the service catches the precise type.
The streaming decoders never raise these for bad input: they return them as records
in their output, so that one corrupt frame is logged and the stream goes on.
"""

from __future__ import annotations

__all__ = [
    "RAW_KEEP",
    "DeviceError",
    "FrameError",
    "InvalidSampleError",
]

RAW_KEEP = 64
"""Bytes of offending raw input kept in an error record (the rest is dropped)."""


class DeviceError(RuntimeError):
    """Base class of every error raised by :mod:`cardiopace.devices`."""


class InvalidSampleError(DeviceError, ValueError):
    """A sample field is not finite or is outside its physiological range.

    The message names the field and the allowed range.
    """


class FrameError(DeviceError, ValueError):
    """A frame or notification is malformed: cut, truncated, bad checksum, bad stuffing.

    Parameters
    ----------
    reason : str
        What is wrong, in words fit for a log line.
    raw : bytes, optional
        The offending bytes; only the first :data:`RAW_KEEP` are kept.

    Attributes
    ----------
    reason : str
        As given.
    raw : bytes
        At most :data:`RAW_KEEP` bytes of the offending input.
    """

    def __init__(self, reason: str, raw: bytes = b"") -> None:
        super().__init__(reason)
        self.reason = reason
        self.raw = bytes(raw[:RAW_KEEP])

    def __repr__(self) -> str:
        return f"FrameError({self.reason!r}, raw={self.raw!r})"
