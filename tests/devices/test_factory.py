"""Device factory (cardiopace.devices.factory): dispatch on "kind" and config errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cardiopace.devices.base import DeviceClient, DeviceKind
from cardiopace.devices.ble_client import BleDevice
from cardiopace.devices.factory import DeviceConfigError, make_device
from cardiopace.devices.serial import SerialCsafeDevice, SerialLineDevice
from cardiopace.devices.simulated import SimulatedDevice
from cardiopace.devices.websocket import WebSocketDevice

CONFIGS: list[tuple[dict[str, object], type[DeviceClient]]] = [
    (
        {
            "kind": "simulated",
            "subject": "S1",
            "exercise": "cycling",
            "time_scale": 60,
            "seed": 0,
            "human": True,
            "faults": [{"kind": "hr-stop", "start_s": 900, "duration_s": 60}],
        },
        SimulatedDevice,
    ),
    ({"kind": "serial-line", "url": "/dev/pts/3", "baudrate": 115200}, SerialLineDevice),
    ({"kind": "serial-csafe", "url": "loop://", "poll_s": 0.25}, SerialCsafeDevice),
    ({"kind": "ble", "address": "AA:BB:CC:DD:EE:FF", "machine": "bike"}, BleDevice),
    ({"kind": "websocket"}, WebSocketDevice),
]


@pytest.mark.parametrize(("config", "cls"), CONFIGS, ids=[c["kind"] for c, _ in CONFIGS])
def test_each_kind_builds_its_class(config: dict[str, object], cls: type[DeviceClient]) -> None:
    dev = make_device(config)
    assert type(dev) is cls
    assert dev.kind is DeviceKind(config["kind"])


def test_every_kind_is_covered() -> None:
    assert {c["kind"] for c, _ in CONFIGS} == {k.value for k in DeviceKind}


def test_the_fields_reach_the_device() -> None:
    sim = make_device(CONFIGS[0][0])
    assert isinstance(sim, SimulatedDevice)
    assert sim.time_scale == 60.0 and sim.faults[0].start_s == 900.0
    erg = make_device(CONFIGS[2][0])
    assert isinstance(erg, SerialCsafeDevice) and erg.poll_s == 0.25 and erg.url == "loop://"


@pytest.mark.parametrize("kind", ["usb", None, 3, "SIMULATED", ""])
def test_unknown_kind_names_the_allowed_ones(kind: object) -> None:
    config = {} if kind is None else {"kind": kind}
    with pytest.raises(ValueError, match=r"kind must be one of") as info:
        make_device(config)
    assert isinstance(info.value, DeviceConfigError)
    for k in DeviceKind:
        assert k.value in str(info.value)
    assert repr(kind) in str(info.value)


def test_a_transport_rejecting_its_fields_is_a_config_error() -> None:
    with pytest.raises(DeviceConfigError, match=r"^serial-line device config: url: Field required"):
        make_device({"kind": "serial-line"})
    with pytest.raises(DeviceConfigError, match=r"time_scale"):
        make_device({"kind": "simulated", "subject": "S1", "exercise": "cycling", "time_scale": 0})


def test_not_an_object() -> None:
    with pytest.raises(DeviceConfigError, match="device config must be a JSON object, got list"):
        make_device(["simulated"])  # type: ignore[arg-type]


def test_a_simulator_does_not_import_the_other_transports() -> None:
    lazy = ("serial", "cardiopace.devices.serial", "cardiopace.devices.ble_client", "bleak")
    code = (
        "import sys\n"
        "from cardiopace.devices.factory import make_device\n"
        "make_device({'kind': 'simulated', 'subject': 'S1', 'exercise': 'walking'})\n"
        f"print(sorted(m for m in {lazy!r} if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("kind", ["serial-line", "serial-csafe"])
@pytest.mark.parametrize("url", ["socket://10.0.0.5:22", "rfc2217://h:2217", "spy://COM1"])
def test_a_serial_device_cannot_be_pointed_at_the_network(kind: str, url: str) -> None:
    with pytest.raises(DeviceConfigError, match=rf"^{kind} device config: url: .*local serial"):
        make_device({"kind": kind, "url": url})
