"""BLE transport (cardiopace.devices.ble_client) driven through an injected fake client.

bleak is an optional extra and there is no radio here, so the client is a small fake
with bleak's coroutine names; the test plays the peripheral by calling the
notification callbacks and the disconnection callback the device registered. The
notification bytes are the same hand-built values as in test_ble.py.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Callable, Sequence
from typing import Any

import pytest

from cardiopace.devices.base import DeviceFault, DeviceKind
from cardiopace.devices.ble_client import (
    BLEAK_MISSING,
    HEART_RATE_UUID,
    INDOOR_BIKE_UUID,
    ROWER_UUID,
    BleDevice,
    bleak_client_factory,
    uuid128,
)
from cardiopace.devices.factory import DeviceConfigError
from cardiopace.devices.samples import CadenceSample, HrSample, RrSample, Sample

# flags 0x16: uint8 HR, contact detected, RR present; 72 bpm; RR 1024/1024, 1040/1024 s
HR_TWO_RR = bytes([0x16, 72, 0x00, 0x04, 0x10, 0x04])
# Indoor Bike Data: flags 0x0044 (speed, cadence, power): 10 km/h, 170 half-rpm, 150 W
BIKE = bytes([0x44, 0x00, 0xE8, 0x03, 0xAA, 0x00, 0x96, 0x00])
# Rower Data: flags 0 (stroke rate + count): 48 half-strokes/min, count 10
ROWER = bytes([0x00, 0x00, 48, 0x0A, 0x00])


class Sink:
    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self.faults: list[DeviceFault] = []

    def on_samples(self, samples: Sequence[Sample]) -> None:
        self.samples.extend(samples)

    def on_fault(self, fault: DeviceFault) -> None:
        self.faults.append(fault)


class FakeClient:
    """bleak.BleakClient's surface, driven by the test."""

    def __init__(
        self,
        address: str,
        on_disconnect: Callable[[], None],
        *,
        connect_error: BaseException | None = None,
        connect_forever: bool = False,
        missing: tuple[str, ...] = (),
    ) -> None:
        self.address = address
        self.on_disconnect = on_disconnect
        self.connect_error = connect_error
        self.connect_forever = connect_forever
        self.missing = missing
        self.callbacks: dict[str, Callable[[Any, bytearray], None]] = {}
        self.connected = False
        self.disconnect_calls = 0

    async def connect(self) -> bool:
        if self.connect_forever:
            await asyncio.Event().wait()
        if self.connect_error is not None:
            raise self.connect_error
        self.connected = True
        return True

    async def start_notify(self, uuid: str, callback: Callable[[Any, bytearray], None]) -> None:
        if uuid in self.missing:
            raise ValueError(f"Characteristic {uuid} was not found!")
        self.callbacks[uuid] = callback

    async def disconnect(self) -> bool:
        self.disconnect_calls += 1
        if self.connected:
            self.connected = False
            self.on_disconnect()  # bleak reports our own disconnection too
        return True

    def notify(self, uuid: str, data: bytes) -> None:
        self.callbacks[uuid](object(), bytearray(data))

    def drop(self) -> None:
        self.connected = False
        self.on_disconnect()


class Clock:
    def __init__(self) -> None:
        self.now = 50.0

    def __call__(self) -> float:
        return self.now


def _device(
    machine: str | None = None, *, timeout: float = 2.0, **client_kw: Any
) -> tuple[BleDevice, list[FakeClient], Clock]:
    clients: list[FakeClient] = []
    clock = Clock()

    def factory(address: str, on_disconnect: Callable[[], None]) -> FakeClient:
        clients.append(FakeClient(address, on_disconnect, **client_kw))
        return clients[-1]

    dev = BleDevice(
        "AA:BB:CC:DD:EE:FF",
        machine,  # type: ignore[arg-type]
        client_factory=factory,
        clock=clock,
        connect_timeout_s=timeout,
    )
    return dev, clients, clock


async def _subscribed(clients: list[FakeClient], n: int) -> FakeClient:
    for _ in range(1000):
        if clients and len(clients[0].callbacks) == n:
            return clients[0]
        await asyncio.sleep(0)
    raise AssertionError("the device did not subscribe")


def test_heart_rate_notifications_give_hr_and_one_rr_per_interval() -> None:
    dev, clients, clock = _device()
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        client = await _subscribed(clients, 1)
        assert client.address == "AA:BB:CC:DD:EE:FF"
        assert set(client.callbacks) == {HEART_RATE_UUID}
        clock.now = 60.0  # 10 s after run started
        client.notify(HEART_RATE_UUID, HR_TWO_RR)
        clock.now = 60.5
        client.notify(HEART_RATE_UUID, bytes([0x10, 75, 0x00, 0x02]))  # RR 0.5 s
        clock.now = 60.7
        # two 0.3-s intervals ending at 10.7 would put the first at 10.4, before 10.5
        rr03 = (307).to_bytes(2, "little")
        client.notify(HEART_RATE_UUID, bytes([0x10, 80]) + rr03 + rr03)
        clock.now = 61.0
        client.notify(HEART_RATE_UUID, bytes([0x04, 0]))  # contact lost, 0 bpm, no RR
        await dev.close()
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert sink.faults == []
    hr = [s for s in sink.samples if isinstance(s, HrSample)]
    rr = [s for s in sink.samples if isinstance(s, RrSample)]
    assert [h.bpm for h in hr] == [72.0, 75.0, 80.0, 0.0]
    assert [h.t for h in hr] == pytest.approx([10.0, 10.5, 10.7, 11.0])
    assert [r.rr_s for r in rr] == [1.0, 1.015625, 0.5, 307 / 1024, 307 / 1024]
    # the last beat at the arrival, earlier ones by subtracting the later intervals
    assert rr[0].t == pytest.approx(10.0 - 1.015625) and rr[1].t == 10.0
    assert rr[2].t == 10.5
    # clamped: never before the previous stamp
    assert rr[3].t == pytest.approx(10.5) and rr[4].t == pytest.approx(10.7)


@pytest.mark.parametrize(
    ("machine", "uuid", "data", "hz"),
    [("bike", INDOOR_BIKE_UUID, BIKE, 85.0 / 60.0), ("rower", ROWER_UUID, ROWER, 0.4)],
)
def test_ftms_cadence(machine: str, uuid: str, data: bytes, hz: float) -> None:
    dev, clients, clock = _device(machine)
    sink = Sink()
    assert dev.characteristics == (HEART_RATE_UUID, uuid)

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        client = await _subscribed(clients, 2)
        clock.now = 52.0
        client.notify(uuid, data)
        # "more data" set: no instantaneous cadence / stroke rate in this one
        client.notify(uuid, bytes([0x01, 0x00]))
        await dev.close()
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert sink.faults == []
    assert len(sink.samples) == 1 and isinstance(sink.samples[0], CadenceSample)
    assert sink.samples[0].t == 2.0 and sink.samples[0].hz == pytest.approx(hz)


def test_malformed_notifications_are_non_fatal() -> None:
    dev, clients, clock = _device("bike")
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        client = await _subscribed(clients, 2)
        client.notify(HEART_RATE_UUID, bytes([0x10, 72, 0x00]))  # odd RR field
        client.notify(HEART_RATE_UUID, bytes([0x10, 72, 100, 0x00]))  # RR 0.098 s: too short
        client.notify(INDOOR_BIKE_UUID, bytes([0x04, 0x00, 0xE8]))  # speed + cadence cut
        # 1200 rpm = 20 Hz, above the 5 Hz ceiling
        client.notify(INDOOR_BIKE_UUID, bytes([0x05, 0x00, 0x60, 0x09]))
        clock.now = 51.0
        client.notify(HEART_RATE_UUID, HR_TWO_RR)  # and the stream goes on
        await dev.close()
        await asyncio.wait_for(task, 1.0)

    asyncio.run(main())
    assert [f.kind for f in sink.faults] == ["frame", "invalid-sample", "frame", "invalid-sample"]
    assert not any(f.fatal for f in sink.faults)
    assert "odd length" in sink.faults[0].message and "10 48 00" in sink.faults[0].message
    assert "rr_s" in sink.faults[1].message
    # the HR of the notification with the bad interval was still delivered
    assert sink.samples[0] == HrSample(0.0, 72.0)
    assert sink.samples[-1] == RrSample(1.0, 1.015625)


def test_disconnection_is_one_fatal_fault_and_run_returns() -> None:
    dev, clients, _ = _device()
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        client = await _subscribed(clients, 1)
        client.drop()
        client.drop()  # a second callback changes nothing
        await asyncio.wait_for(task, 1.0)
        client.notify(HEART_RATE_UUID, HR_TWO_RR)  # late notification: ignored

    asyncio.run(main())
    assert len(sink.faults) == 1
    assert sink.faults[0].kind == "port-lost" and sink.faults[0].fatal
    assert "AA:BB:CC:DD:EE:FF" in sink.faults[0].message
    assert sink.samples == []


def test_close_disconnects_without_a_fault() -> None:
    dev, clients, _ = _device()
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        client = await _subscribed(clients, 1)
        await dev.close()
        await dev.close()
        await asyncio.wait_for(task, 1.0)
        assert client.disconnect_calls == 1 and not client.connected
        await dev.run(sink)  # closed: returns at once, no new client

    asyncio.run(main())
    assert sink.faults == [] and len(clients) == 1


@pytest.mark.parametrize(
    ("client_kw", "match"),
    [
        ({"connect_error": OSError("adapter is off")}, "OSError: adapter is off"),
        ({"missing": (INDOOR_BIKE_UUID,)}, "was not found"),
        ({"connect_forever": True, "timeout": 0.05}, "TimeoutError"),
    ],
)
def test_failed_connection_is_open_failed(client_kw: dict[str, Any], match: str) -> None:
    dev, clients, _ = _device("bike", **client_kw)
    sink = Sink()
    asyncio.run(asyncio.wait_for(dev.run(sink), 2.0))
    assert len(sink.faults) == 1
    fault = sink.faults[0]
    assert fault.kind == "open-failed" and fault.fatal and match in fault.message
    assert clients[0].disconnect_calls == 1  # released whatever was half set up


def test_close_while_connecting_returns_promptly() -> None:
    dev, _, _ = _device(connect_forever=True)
    sink = Sink()

    async def main() -> None:
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0.01)
        await dev.close()
        await asyncio.wait_for(task, 0.5)

    asyncio.run(main())
    assert sink.faults == []


def test_missing_bleak_is_a_clear_open_failed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "bleak", None)  # makes "import bleak" fail
    with pytest.raises(ImportError, match="bleak is not installed"):
        bleak_client_factory("AA", lambda: None)
    sink = Sink()
    asyncio.run(BleDevice("AA:BB:CC:DD:EE:FF").run(sink))
    assert sink.faults == [DeviceFault("open-failed", BLEAK_MISSING, fatal=True)]
    assert BLEAK_MISSING == "bleak is not installed: pip install 'cardiopace[ble]'"


def test_from_config_and_validation() -> None:
    dev = BleDevice.from_config({"kind": "ble", "address": "AA:BB", "machine": "rower"})
    assert (dev.kind, dev.address, dev.machine) == (DeviceKind.BLE, "AA:BB", "rower")
    assert BleDevice.from_config({"kind": "ble", "address": "X"}).characteristics == (
        HEART_RATE_UUID,
    )
    with pytest.raises(DeviceConfigError, match=r"machine: Input should be 'bike' or 'rower'"):
        BleDevice.from_config({"kind": "ble", "address": "X", "machine": "treadmill"})
    with pytest.raises(DeviceConfigError, match=r"address: Field required"):
        BleDevice.from_config({"kind": "ble"})
    with pytest.raises(ValueError, match="address must be a non-empty string"):
        BleDevice("")
    with pytest.raises(ValueError, match="connect_timeout_s must satisfy"):
        BleDevice("X", connect_timeout_s=0)
    assert uuid128(0x2AD2) == INDOOR_BIKE_UUID == "00002ad2-0000-1000-8000-00805f9b34fb"
