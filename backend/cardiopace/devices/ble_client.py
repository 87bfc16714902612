"""Bluetooth LE transport: a heart-rate belt, optionally an FTMS bike or rower.

:class:`BleDevice` (``"ble"``) connects to one peripheral, subscribes to the Heart Rate
Measurement characteristic (0x2A37) and, for a fitness machine, to FTMS Indoor Bike Data
(0x2AD2) or Rower Data (0x2AD1), and turns each notification into records with the pure
parsers of :mod:`cardiopace.devices.ble`:

- Heart Rate Measurement: one :class:`~cardiopace.devices.samples.HrSample`, and one
  :class:`~cardiopace.devices.samples.RrSample` per R-R interval. A notification carries
  the intervals that ended since the last one, oldest first, but no beat times; the last
  beat is stamped at the notification's arrival and the earlier ones by subtracting the
  later intervals (clamped so that stamps never go backwards or below 0);
- Indoor Bike Data: a :class:`~cardiopace.devices.samples.CadenceSample` of the
  instantaneous cadence, when the notification has one;
- Rower Data: a :class:`~cardiopace.devices.samples.CadenceSample` of the stroke rate,
  when present.

Times are monotonic seconds since ``run`` started. A malformed notification is a
non-fatal ``"frame"`` fault and a value out of range a non-fatal ``"invalid-sample"``
fault; a failed connection or subscription is one fatal ``"open-failed"`` fault and a
disconnection one fatal ``"port-lost"`` fault, after which ``run`` returns.

The BLE stack is `bleak <https://github.com/hbldh/bleak>`_, an optional extra
(``pip install 'cardiopace[ble]'``), imported only when the default client factory is
used. Tests and other stacks inject ``client_factory(address, on_disconnect)``
returning an object with bleak's ``connect``, ``start_notify(uuid, callback)`` and
``disconnect`` coroutines (:class:`BleClient`).
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import time
from collections.abc import Callable, Mapping
from typing import Any, Literal, Protocol

import pydantic

from cardiopace.devices.base import DeviceClient, DeviceFault, DeviceKind, SampleSink
from cardiopace.devices.ble import (
    HEART_RATE_MEASUREMENT_UUID16,
    INDOOR_BIKE_DATA_UUID16,
    ROWER_DATA_UUID16,
    parse_heart_rate_measurement,
    parse_indoor_bike_data,
    parse_rower_data,
)
from cardiopace.devices.errors import FrameError, InvalidSampleError
from cardiopace.devices.factory import validate_config
from cardiopace.devices.samples import CadenceSample, HrSample, RrSample, Sample

__all__ = [
    "BLEAK_MISSING",
    "HEART_RATE_UUID",
    "INDOOR_BIKE_UUID",
    "ROWER_UUID",
    "BleClient",
    "BleConfig",
    "BleDevice",
    "ClientFactory",
    "bleak_client_factory",
    "uuid128",
]

BLEAK_MISSING = "bleak is not installed: pip install 'cardiopace[ble]'"
"""Message of the fault reported when the default factory cannot import bleak."""


def uuid128(uuid16: int) -> str:
    """The full 128-bit UUID string of a 16-bit SIG-assigned UUID.

    Examples
    --------
    >>> uuid128(0x2A37)
    '00002a37-0000-1000-8000-00805f9b34fb'
    """
    if isinstance(uuid16, bool) or not isinstance(uuid16, int) or not 0 <= uuid16 <= 0xFFFF:
        raise ValueError(f"uuid16 must be an integer in [0, 0xFFFF], got {uuid16!r}")
    return f"0000{uuid16:04x}-0000-1000-8000-00805f9b34fb"


HEART_RATE_UUID = uuid128(HEART_RATE_MEASUREMENT_UUID16)
INDOOR_BIKE_UUID = uuid128(INDOOR_BIKE_DATA_UUID16)
ROWER_UUID = uuid128(ROWER_DATA_UUID16)

_DISCONNECT_WAIT_S = 5.0

Machine = Literal["bike", "rower"]
NotifyCallback = Callable[[Any, bytearray], None]
Clock = Callable[[], float]


class BleClient(Protocol):
    """The part of :class:`bleak.BleakClient` this transport uses."""

    async def connect(self) -> Any:
        """Connect to the peripheral; raises on failure."""

    async def start_notify(self, char_specifier: str, callback: NotifyCallback) -> None:
        """Subscribe to a characteristic; ``callback(sender, data)`` per notification."""

    async def disconnect(self) -> Any:
        """Disconnect (no error if already disconnected)."""


ClientFactory = Callable[[str, Callable[[], None]], BleClient]
"""``factory(address, on_disconnect) -> client``; ``on_disconnect()`` is to be called
when the link drops."""


def bleak_client_factory(address: str, on_disconnect: Callable[[], None]) -> BleClient:
    """A :class:`bleak.BleakClient` for ``address`` (the default factory).

    Raises
    ------
    ImportError
        With :data:`BLEAK_MISSING` as the message, if bleak is not installed.
    """
    try:
        bleak = importlib.import_module("bleak")
    except ImportError as exc:
        raise ImportError(BLEAK_MISSING) from exc
    client: BleClient = bleak.BleakClient(address, disconnected_callback=lambda _c: on_disconnect())
    return client


class BleConfig(pydantic.BaseModel):
    """JSON configuration of :class:`BleDevice`.

    Attributes
    ----------
    kind : "ble"
    address : str
        MAC address (``"AA:BB:CC:DD:EE:FF"``) or, on macOS, the CoreBluetooth UUID.
    machine : "bike", "rower" or None
        FTMS machine to read cadence from (default None: heart rate only).
    connect_timeout_s : float, s
        In ``(0, 120]``, default 20.
    """

    model_config = pydantic.ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    kind: Literal["ble"]
    address: str = pydantic.Field(min_length=1, max_length=64)
    machine: Literal["bike", "rower"] | None = None
    connect_timeout_s: float = pydantic.Field(20.0, gt=0, le=120)


class BleDevice(DeviceClient):
    """A BLE heart-rate belt, optionally with an FTMS bike or rower.

    Parameters
    ----------
    address : str
        The peripheral's address (non-empty).
    machine : {"bike", "rower"} or None
        Also subscribe to Indoor Bike Data (0x2AD2) or Rower Data (0x2AD1) for cadence.
    client_factory : ClientFactory, optional
        Builds the client; default :func:`bleak_client_factory`.
    connect_timeout_s : float, s
        Longest wait for the connection and subscriptions, in ``(0, 120]`` (default 20).
    clock : callable, optional
        Monotonic time, s; default :func:`time.monotonic`.
    """

    kind = DeviceKind.BLE

    def __init__(
        self,
        address: str,
        machine: Machine | None = None,
        *,
        client_factory: ClientFactory | None = None,
        connect_timeout_s: float = 20.0,
        clock: Clock | None = None,
    ) -> None:
        if not isinstance(address, str) or not address:
            raise ValueError(f"address must be a non-empty string, got {address!r}")
        if machine not in (None, "bike", "rower"):
            raise ValueError(f"machine must be 'bike', 'rower' or None, got {machine!r}")
        if (
            isinstance(connect_timeout_s, bool)
            or not isinstance(connect_timeout_s, int | float)
            or not 0.0 < connect_timeout_s <= 120.0
        ):
            raise ValueError(
                f"connect_timeout_s must satisfy 0 < connect_timeout_s <= 120 s, "
                f"got {connect_timeout_s!r}"
            )
        self.address = address
        self.machine = machine
        self.connect_timeout_s = float(connect_timeout_s)
        self._factory: ClientFactory = (
            bleak_client_factory if client_factory is None else client_factory
        )
        self._clock: Clock = time.monotonic if clock is None else clock
        self._closed = False
        self._lost = False
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sink: SampleSink | None = None
        self._t0 = 0.0
        self._last_rr_t = 0.0

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> BleDevice:
        """Build from ``{"kind": "ble", "address": "AA:BB:CC:DD:EE:FF", "machine": "bike"}``.

        Raises
        ------
        DeviceConfigError
            Naming every bad field.
        """
        c = validate_config(BleConfig, config, "ble device config")
        return cls(c.address, c.machine, connect_timeout_s=c.connect_timeout_s)

    @property
    def characteristics(self) -> tuple[str, ...]:
        """The 128-bit UUIDs subscribed to, heart rate first."""
        extra = {"bike": (INDOOR_BIKE_UUID,), "rower": (ROWER_UUID,), None: ()}[self.machine]
        return (HEART_RATE_UUID, *extra)

    async def run(self, sink: SampleSink) -> None:
        """Connect, subscribe, and deliver notifications until closed or disconnected.

        Parameters
        ----------
        sink : SampleSink
            Receives the records and the faults.
        """
        if self._closed:
            return
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._sink = sink
        self._lost = False
        self._t0 = self._clock()
        self._last_rr_t = 0.0
        try:
            client = self._factory(self.address, self._on_disconnect)
        except ImportError as exc:
            sink.on_fault(DeviceFault("open-failed", str(exc), fatal=True))
            return
        try:
            if await self._connect(client, sink):
                await self._stop.wait()
        finally:
            if not self._lost:
                self._stop.set()  # from here on, a disconnection callback is ours
                await self._disconnect(client)
        if self._lost and not self._closed:
            sink.on_fault(
                DeviceFault("port-lost", f"BLE device {self.address} disconnected", fatal=True)
            )

    async def close(self) -> None:
        """Disconnect; ``run`` returns. Safe to call more than once."""
        self._closed = True
        if self._stop is not None:
            self._stop.set()

    # -- internals -----------------------------------------------------------------------

    async def _connect(self, client: BleClient, sink: SampleSink) -> bool:
        """Connect and subscribe, unless closed or disconnected first; True on success."""
        assert self._stop is not None
        sub = asyncio.create_task(self._subscribe(client, self.connect_timeout_s))
        stop = asyncio.create_task(self._stop.wait())
        try:
            await asyncio.wait({sub, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
            if not sub.done():
                sub.cancel()
                await asyncio.wait({sub})  # let it unwind; its CancelledError is not ours
        if sub.cancelled():
            return False
        exc = sub.exception()
        if exc is None:
            return True
        if not self._closed:
            what = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            sink.on_fault(
                DeviceFault("open-failed", f"cannot connect to {self.address}: {what}", True)
            )
        return False

    async def _subscribe(self, client: BleClient, timeout_s: float) -> None:
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for loses a cancellation that
        # comes as the connection completes (CPython gh-86296), and a closed client would
        # then report itself connected
        async with asyncio.timeout(timeout_s):
            await client.connect()
            handlers: dict[str, NotifyCallback] = {
                HEART_RATE_UUID: self._on_heart_rate,
                INDOOR_BIKE_UUID: self._on_bike,
                ROWER_UUID: self._on_rower,
            }
            for uuid in self.characteristics:
                await client.start_notify(uuid, handlers[uuid])

    async def _disconnect(self, client: BleClient) -> None:
        # best effort: the link may be half gone, and the fault (if any) is already decided
        with contextlib.suppress(Exception):
            async with asyncio.timeout(_DISCONNECT_WAIT_S):
                await client.disconnect()

    def _on_disconnect(self) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        # bleak calls this on the event loop on most backends, but not on every one;
        # a loop closed in between has nobody left to tell
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._mark_lost)

    def _mark_lost(self) -> None:
        if self._stop is None or self._stop.is_set():
            return
        self._lost = True
        self._stop.set()

    def _now(self) -> float:
        return max(0.0, self._clock() - self._t0)

    def _active(self) -> SampleSink | None:
        if self._closed or self._stop is None or self._stop.is_set():
            return None
        return self._sink

    def _fault(self, sink: SampleSink, kind: str, what: str, data: bytes, reason: str) -> None:
        sink.on_fault(DeviceFault(kind, f"{what} notification {data.hex(' ')}: {reason}"))

    def _on_heart_rate(self, _sender: Any, data: bytearray) -> None:
        sink = self._active()
        if sink is None:
            return
        raw = bytes(data)
        t = self._now()
        try:
            m = parse_heart_rate_measurement(raw)
        except FrameError as exc:
            self._fault(sink, "frame", "heart rate", raw, exc.reason)
            return
        samples: list[Sample] = []
        try:
            samples.append(HrSample(t, float(m.bpm)))
        except InvalidSampleError as exc:
            self._fault(sink, "invalid-sample", "heart rate", raw, str(exc))
        # beat times back from the arrival: the last interval ends now
        ends: list[float] = []
        end = t
        for rr in reversed(m.rr_s):
            ends.append(end)
            end -= rr
        for rr, t_beat in zip(m.rr_s, reversed(ends), strict=True):
            stamp = max(t_beat, self._last_rr_t)
            try:
                samples.append(RrSample(stamp, rr))
            except InvalidSampleError as exc:
                self._fault(sink, "invalid-sample", "heart rate", raw, str(exc))
                continue
            self._last_rr_t = stamp
        if samples:
            sink.on_samples(samples)

    def _on_cadence(self, what: str, raw: bytes, hz: float | None) -> None:
        sink = self._active()
        if sink is None or hz is None:
            return
        try:
            sample = CadenceSample(self._now(), hz)
        except InvalidSampleError as exc:
            self._fault(sink, "invalid-sample", what, raw, str(exc))
            return
        sink.on_samples([sample])

    def _on_bike(self, _sender: Any, data: bytearray) -> None:
        raw = bytes(data)
        try:
            hz = parse_indoor_bike_data(raw).cadence_hz
        except FrameError as exc:
            sink = self._active()
            if sink is not None:
                self._fault(sink, "frame", "indoor bike data", raw, exc.reason)
            return
        self._on_cadence("indoor bike data", raw, hz)

    def _on_rower(self, _sender: Any, data: bytearray) -> None:
        raw = bytes(data)
        try:
            hz = parse_rower_data(raw).stroke_rate_hz
        except FrameError as exc:
            sink = self._active()
            if sink is not None:
                self._fault(sink, "frame", "rower data", raw, exc.reason)
            return
        self._on_cadence("rower data", raw, hz)
