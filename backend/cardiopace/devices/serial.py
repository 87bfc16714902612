"""Serial-port transports: a sensor gateway's text lines, and a CSAFE ergometer.

Both open the port with :func:`serial.serial_for_url`: a real port (``/dev/ttyUSB0``), a
pseudo-terminal (``/dev/pts/3``) or pyserial's in-memory ``loop://``. The URL is checked by
:func:`~cardiopace.devices.factory.check_serial_url` first: pyserial's network handlers
(``socket://host:port``, ``rfc2217://...``) open TCP connections from the server, so they are
refused unless the operator set ``serial_allow_network``, and its other handlers (``spy://``,
``hwgrep://``, ...) always are. A background thread blocks in
``read`` (with a short timeout, so that it notices :meth:`close`) and hands each chunk
of bytes to the event loop with :meth:`asyncio.AbstractEventLoop.call_soon_threadsafe`;
decoding and every call into the sink happen on the event-loop thread. No
pyserial-asyncio is needed.

- :class:`SerialLineDevice` (``"serial-line"``) decodes the gateway line protocol of
  :mod:`cardiopace.devices.line_protocol`. A bad line is a non-fatal fault
  (``"invalid-sample"`` for a well-formed record whose value is out of range,
  ``"garbage"`` for anything else) and the stream goes on.
- :class:`SerialCsafeDevice` (``"serial-csafe"``) polls a CSAFE fitness machine every
  ``poll_s``: one request frame carrying ``GETHRCUR`` and ``GETCADENCE`` (a CSAFE
  server answers one frame at a time, so the two commands share a frame rather than
  racing). Each response gives an :class:`~cardiopace.devices.samples.HrSample` and a
  :class:`~cardiopace.devices.samples.CadenceSample` stamped with monotonic seconds since
  ``run`` started. A bad checksum is a ``"checksum"`` fault, a cut or malformed frame a
  ``"frame"`` fault, stray bytes ``"garbage"``; ``timeout_s`` without a good response is
  one ``"timeout"`` fault (repeated only after responses resumed). All non-fatal.

A port that cannot be opened gives one fatal ``"open-failed"`` fault; a port that
vanishes while running (USB unplugged, the pty's master closed: ``SerialException`` or
``OSError``) gives one fatal ``"port-lost"`` fault. Either way ``run`` returns; no
exception escapes it.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import pydantic
import serial  # type: ignore[import-untyped]

from cardiopace.devices.base import DeviceClient, DeviceFault, DeviceKind, SampleSink
from cardiopace.devices.csafe import (
    CMD_GETCADENCE,
    CMD_GETHRCUR,
    CsafeDecoder,
    build_request,
    cadence_from_response,
    heart_rate_from_response,
    parse_response,
)
from cardiopace.devices.errors import FrameError, InvalidSampleError
from cardiopace.devices.factory import check_serial_url, validate_config
from cardiopace.devices.line_protocol import LineDecoder, LineError
from cardiopace.devices.samples import CadenceSample, HrSample, Sample

__all__ = [
    "CsafeConfig",
    "SerialCsafeDevice",
    "SerialLineConfig",
    "SerialLineDevice",
]

_READ_TIMEOUT_S = 0.05  # how often the reader thread looks at the stop flag
_READ_MAX = 4096
# Writes run in a worker thread, bounded so that a peer that stops reading (a full pty or
# USB-CDC buffer) cannot hold the thread forever; a poll that times out shows up as a
# missing response. (pyserial's write_timeout=0 spins forever on a full buffer.)
_WRITE_TIMEOUT_S = 0.5
_CLOSE_WAIT_S = 2.0  # close() waits this long for the reader thread at most
# line_protocol formats a range error as "<TYPE>: <InvalidSampleError message>"
_RANGE_ERROR = re.compile(r"^(HR|RR|ACC|RESP): ")

Clock = Callable[[], float]
OpenPort = Callable[..., Any]


def _check_url(url: object) -> str:
    # the policy (local devices only, network ports on the operator's word) is the
    # factory's, so that the API can apply it without importing pyserial
    return check_serial_url(url)


def _check_positive(name: str, value: object, hi: float, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not 0.0 < v <= hi:
        raise ValueError(f"{name} must satisfy 0 < {name} <= {hi:g} {unit}, got {value!r}")
    return v


def _check_baudrate(baudrate: object) -> int:
    if (
        isinstance(baudrate, bool)
        or not isinstance(baudrate, int)
        or not 50 <= baudrate <= 4_000_000
    ):
        raise ValueError(f"baudrate must be an integer in [50, 4000000], got {baudrate!r}")
    return baudrate


class _SerialDevice(DeviceClient):
    """The shared part: open, read in a thread, report open-failed / port-lost once."""

    def __init__(self, url: str, baudrate: int, *, open_port: OpenPort | None = None) -> None:
        self.url = _check_url(url)
        self.baudrate = _check_baudrate(baudrate)
        self._open_port: OpenPort = serial.serial_for_url if open_port is None else open_port
        self._port: Any = None
        self._stop = threading.Event()
        self._closed = False
        self._done: asyncio.Future[BaseException | None] | None = None
        self._sink: SampleSink | None = None
        self._lost = False
        self._writing: asyncio.Future[Any] | None = None

    @property
    def is_open(self) -> bool:
        """True while the port is open and being read."""
        return self._port is not None and self._done is not None and not self._done.done()

    async def run(self, sink: SampleSink) -> None:
        """Read the port and deliver to ``sink`` until closed, cancelled or the port is lost.

        Parameters
        ----------
        sink : SampleSink
            Receives the samples and the faults (one fatal fault if the port cannot be
            opened or is lost).
        """
        if self._closed:
            return
        loop = asyncio.get_running_loop()
        self._stop.clear()
        self._lost = False
        self._sink = sink
        try:
            port = await asyncio.to_thread(self._open)
        except (OSError, ValueError) as exc:  # SerialException is an OSError
            sink.on_fault(
                DeviceFault("open-failed", f"cannot open serial port {self.url}: {exc}", True)
            )
            return
        if self._closed:
            await asyncio.to_thread(port.close)
            return
        self._port = port
        done: asyncio.Future[BaseException | None] = loop.create_future()
        self._done = done
        reader = threading.Thread(
            target=self._read_loop, args=(port, loop, done), name=f"serial {self.url}", daemon=True
        )
        reader.start()
        self._started(loop)
        try:
            error = await asyncio.shield(done)
        finally:
            # on cancellation too: stop the thread, it closes the port on its way out
            self._stop.set()
            self._cancel_read(port)
            self._stopped()
        if error is not None:
            self._port_lost(str(error) or type(error).__name__)

    async def close(self) -> None:
        """Stop reading and close the port; ``run`` returns. Safe to call more than once."""
        self._closed = True
        self._stop.set()
        if self._port is not None:
            self._cancel_read(self._port)
        done = self._done
        if done is not None and not done.done():
            await asyncio.wait([done], timeout=_CLOSE_WAIT_S)

    # -- hooks for the subclasses ------------------------------------------------------

    def _started(self, loop: asyncio.AbstractEventLoop) -> None:
        """Called on the loop once the reader runs."""

    def _stopped(self) -> None:
        """Called on the loop when reading ends (any reason)."""

    def _on_bytes(self, data: bytes) -> None:
        """Called on the loop with each chunk read."""
        raise NotImplementedError

    def _on_end(self) -> None:
        """Called on the loop when the port is lost, before the fatal fault."""

    # -- internals -----------------------------------------------------------------------

    def _open(self) -> Any:
        return self._open_port(
            self.url, self.baudrate, timeout=_READ_TIMEOUT_S, write_timeout=_WRITE_TIMEOUT_S
        )

    def _write(self, data: bytes) -> None:
        """Start writing ``data`` in a worker thread, unless a write is still in flight."""
        port = self._port
        if port is None or self._lost or self._stop.is_set():
            return
        if self._writing is not None and not self._writing.done():
            return  # the peer is not taking bytes: skip this one rather than queue up
        self._writing = asyncio.ensure_future(asyncio.to_thread(port.write, data))
        self._writing.add_done_callback(self._wrote)

    def _wrote(self, fut: asyncio.Future[Any]) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is None or isinstance(exc, serial.SerialTimeoutException) or self._stop.is_set():
            return
        if isinstance(exc, OSError | ValueError | TypeError):
            self._port_lost(f"write failed: {exc}")
            self._stop.set()
            port = self._port
            if port is not None:
                self._cancel_read(port)

    def _port_lost(self, reason: str) -> None:
        if self._lost or self._closed or self._sink is None:
            return
        self._lost = True
        self._on_end()
        self._sink.on_fault(
            DeviceFault("port-lost", f"serial port {self.url} lost: {reason}", True)
        )

    @staticmethod
    def _cancel_read(port: Any) -> None:
        """Wake a blocked read (and write) so that the threads notice the stop flag."""
        for name in ("cancel_read", "cancel_write"):
            cancel = getattr(port, name, None)
            if cancel is None:
                continue
            # the port may be closing already; the timeouts stop the threads anyway
            with contextlib.suppress(OSError, ValueError, TypeError):
                cancel()

    def _deliver(self, data: bytes) -> None:
        if not self._closed and not self._lost:
            self._on_bytes(data)

    def _read_loop(
        self,
        port: Any,
        loop: asyncio.AbstractEventLoop,
        done: asyncio.Future[BaseException | None],
    ) -> None:
        """The reader thread: blocking reads, each chunk posted to the loop."""
        error: BaseException | None = None
        try:
            while not self._stop.is_set():
                waiting = port.in_waiting
                data = port.read(min(max(1, waiting), _READ_MAX))
                if data and not self._stop.is_set():
                    loop.call_soon_threadsafe(self._deliver, bytes(data))
        except (OSError, ValueError, TypeError) as exc:
            # OSError covers SerialException; pyserial raises TypeError / ValueError from
            # read() when close() races with it on some platforms
            error = None if self._stop.is_set() else exc
        finally:
            with contextlib.suppress(OSError):  # a vanished device has nothing left to release
                port.close()
            self._port = None
            with contextlib.suppress(RuntimeError):  # a closed loop has nobody waiting
                loop.call_soon_threadsafe(_resolve, done, error)


def _resolve(done: asyncio.Future[BaseException | None], error: BaseException | None) -> None:
    if not done.done():
        done.set_result(error)


class SerialLineConfig(pydantic.BaseModel):
    """JSON configuration of :class:`SerialLineDevice`.

    Attributes
    ----------
    kind : "serial-line"
    url : str
        A local serial device or ``loop://`` (see
        :func:`~cardiopace.devices.factory.check_serial_url`).
    baudrate : int
        In ``[50, 4000000]``, default 115200.
    """

    model_config = pydantic.ConfigDict(extra="forbid", strict=True)

    kind: Literal["serial-line"]
    url: str = pydantic.Field(min_length=1)
    baudrate: int = pydantic.Field(115200, ge=50, le=4_000_000)

    @pydantic.field_validator("url")
    @classmethod
    def _allowed_url(cls, value: str) -> str:
        return check_serial_url(value)


class SerialLineDevice(_SerialDevice):
    """A sensor gateway speaking the text line protocol over a serial port.

    Parameters
    ----------
    url : str
        Port path (``/dev/ttyUSB0``, ``/dev/pts/3``, ``COM3``) or ``loop://``; network
        ports only when allowed (see :func:`~cardiopace.devices.factory.check_serial_url`).
    baudrate : int, baud
        In ``[50, 4000000]`` (default 115200; ignored by ptys and ``loop://``).
    open_port : callable, optional
        ``open_port(url, baudrate, timeout=..., write_timeout=...)`` returning a
        pyserial-like port;
        default :func:`serial.serial_for_url`.
    """

    kind = DeviceKind.SERIAL_LINE

    def __init__(
        self, url: str, baudrate: int = 115200, *, open_port: OpenPort | None = None
    ) -> None:
        super().__init__(url, baudrate, open_port=open_port)
        self._decoder = LineDecoder()

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> SerialLineDevice:
        """Build from ``{"kind": "serial-line", "url": "/dev/pts/3", "baudrate": 115200}``.

        Raises
        ------
        DeviceConfigError
            Naming every bad field.
        """
        c = validate_config(SerialLineConfig, config, "serial-line device config")
        return cls(c.url, c.baudrate)

    def _started(self, loop: asyncio.AbstractEventLoop) -> None:
        self._decoder = LineDecoder()

    def _on_bytes(self, data: bytes) -> None:
        self._emit(self._decoder.feed(data))

    def _on_end(self) -> None:
        self._emit(self._decoder.flush())

    def _emit(self, records: Sequence[Sample | LineError]) -> None:
        sink = self._sink
        if sink is None:
            return
        batch: list[Sample] = []
        for rec in records:
            if isinstance(rec, LineError):
                # keep the stream order: samples before the bad line go out first
                if batch:
                    sink.on_samples(batch)
                    batch = []
                kind = "invalid-sample" if _RANGE_ERROR.match(rec.reason) else "garbage"
                sink.on_fault(DeviceFault(kind, f"bad line {rec.raw!r}: {rec.reason}"))
            else:
                batch.append(rec)
        if batch:
            sink.on_samples(batch)


class CsafeConfig(pydantic.BaseModel):
    """JSON configuration of :class:`SerialCsafeDevice`.

    Attributes
    ----------
    kind : "serial-csafe"
    url : str
    baudrate : int
        In ``[50, 4000000]``, default 9600 (the CSAFE serial rate).
    poll_s : float, s
        In ``(0, 60]``, default 0.5.
    timeout_s : float, s
        In ``(0, 600]``, default 3.
    """

    model_config = pydantic.ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    kind: Literal["serial-csafe"]
    url: str = pydantic.Field(min_length=1)
    baudrate: int = pydantic.Field(9600, ge=50, le=4_000_000)
    poll_s: float = pydantic.Field(0.5, gt=0, le=60)
    timeout_s: float = pydantic.Field(3.0, gt=0, le=600)

    @pydantic.field_validator("url")
    @classmethod
    def _allowed_url(cls, value: str) -> str:
        return check_serial_url(value)


class SerialCsafeDevice(_SerialDevice):
    """A CSAFE fitness machine (ergometer, rower) polled over a serial port.

    Parameters
    ----------
    url : str
        Port path or ``loop://``, as for :class:`SerialLineDevice`.
    baudrate : int, baud
        In ``[50, 4000000]`` (default 9600).
    poll_s : float, s
        Poll period, in ``(0, 60]`` (default 0.5).
    timeout_s : float, s
        Silence after which a non-fatal ``"timeout"`` fault is reported, in ``(0, 600]``
        (default 3).
    open_port : callable, optional
        As for :class:`SerialLineDevice`.
    clock : callable, optional
        Monotonic time, s, for the sample stamps and the timeout; default
        :func:`time.monotonic`.
    """

    kind = DeviceKind.SERIAL_CSAFE

    def __init__(
        self,
        url: str,
        baudrate: int = 9600,
        *,
        poll_s: float = 0.5,
        timeout_s: float = 3.0,
        open_port: OpenPort | None = None,
        clock: Clock | None = None,
    ) -> None:
        super().__init__(url, baudrate, open_port=open_port)
        self.poll_s = _check_positive("poll_s", poll_s, 60.0, "s")
        self.timeout_s = _check_positive("timeout_s", timeout_s, 600.0, "s")
        self._clock: Clock = time.monotonic if clock is None else clock
        self._decoder = CsafeDecoder()
        self._request = build_request(CMD_GETHRCUR, CMD_GETCADENCE)
        self._t0 = 0.0
        self._last_ok = 0.0
        self._timed_out = False
        self._poller: asyncio.Task[None] | None = None

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> SerialCsafeDevice:
        """Build from ``{"kind": "serial-csafe", "url": "/dev/ttyUSB0", "poll_s": 0.5}``.

        Raises
        ------
        DeviceConfigError
            Naming every bad field.
        """
        c = validate_config(CsafeConfig, config, "serial-csafe device config")
        return cls(c.url, c.baudrate, poll_s=c.poll_s, timeout_s=c.timeout_s)

    def _started(self, loop: asyncio.AbstractEventLoop) -> None:
        self._decoder = CsafeDecoder()
        self._t0 = self._clock()
        self._last_ok = self._t0
        self._timed_out = False
        self._poller = loop.create_task(self._poll())

    def _stopped(self) -> None:
        if self._poller is not None:
            self._poller.cancel()
            self._poller = None

    async def _poll(self) -> None:
        start = self._clock()
        k = 0
        while not self._stop.is_set():
            self._write(self._request)
            if self._clock() - self._last_ok > self.timeout_s and not self._timed_out:
                self._timed_out = True
                self._fault(
                    "timeout",
                    f"no valid CSAFE response from {self.url} for {self.timeout_s:g} s",
                )
            k += 1
            # on a fixed grid from the start, so a slow write does not stretch the period
            await asyncio.sleep(max(0.0, start + k * self.poll_s - self._clock()))

    def _fault(self, kind: str, message: str) -> None:
        if self._sink is not None:
            self._sink.on_fault(DeviceFault(kind, message))

    def _on_bytes(self, data: bytes) -> None:
        sink = self._sink
        if sink is None:
            return
        for rec in self._decoder.feed(data):
            if isinstance(rec, FrameError):
                self._fault(
                    _frame_kind(rec.reason), f"CSAFE {rec.reason} (bytes {rec.raw.hex(' ')})"
                )
                continue
            t = max(0.0, self._clock() - self._t0)
            try:
                response = parse_response(rec)
                bpm = heart_rate_from_response(response)
                cadence = cadence_from_response(response)
            except FrameError as exc:
                self._fault("frame", f"CSAFE response {rec.hex(' ')}: {exc.reason}")
                continue
            samples: list[Sample] = []
            try:
                if bpm is not None:
                    samples.append(HrSample(t, float(bpm)))
                if cadence is not None:
                    samples.append(CadenceSample(t, cadence.hz))
            except InvalidSampleError as exc:
                self._fault("invalid-sample", f"CSAFE response {rec.hex(' ')}: {exc}")
                continue
            self._last_ok = self._clock()
            self._timed_out = False
            if samples:
                sink.on_samples(samples)


def _frame_kind(reason: str) -> str:
    if reason.startswith("checksum"):
        return "checksum"
    if "garbage" in reason:
        return "garbage"
    return "frame"
