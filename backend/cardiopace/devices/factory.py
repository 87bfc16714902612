"""Build a device client from its JSON configuration.

A session stores its device as a small JSON object whose ``"kind"`` is a
:class:`~cardiopace.devices.base.DeviceKind` value; :func:`make_device` dispatches on it
to the transport class's ``from_config``. Each transport validates the rest of the
object with a pydantic model and reports every problem in one :class:`DeviceConfigError`.

The transport modules are imported on first use, so that a simulator-only service never
imports pyserial and the optional ``bleak`` is only looked for when a BLE device runs.

Examples
--------
>>> dev = make_device({"kind": "simulated", "subject": "S1", "exercise": "cycling"})
>>> dev.kind.value
'simulated'
>>> make_device({"kind": "usb"})  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
cardiopace.devices.factory.DeviceConfigError: device config: kind must be one of simulated, ...
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, TypeVar

import pydantic

from cardiopace.devices.base import DeviceClient, DeviceKind

__all__ = ["DeviceConfigError", "make_device", "validate_config"]

_M = TypeVar("_M", bound=pydantic.BaseModel)

# kind -> (module, class); imported lazily (see the module docstring)
_CLASSES: dict[DeviceKind, tuple[str, str]] = {
    DeviceKind.SIMULATED: ("cardiopace.devices.simulated", "SimulatedDevice"),
    DeviceKind.SERIAL_LINE: ("cardiopace.devices.serial", "SerialLineDevice"),
    DeviceKind.SERIAL_CSAFE: ("cardiopace.devices.serial", "SerialCsafeDevice"),
    DeviceKind.BLE: ("cardiopace.devices.ble_client", "BleDevice"),
    DeviceKind.WEBSOCKET: ("cardiopace.devices.websocket", "WebSocketDevice"),
}


class DeviceConfigError(ValueError):
    """A device configuration is malformed; the message lists every problem."""


def _location(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(config)"


def validate_config(model: type[_M], config: Mapping[str, Any], what: str) -> _M:
    """Validate ``config`` with ``model``, or raise a :class:`DeviceConfigError`.

    Parameters
    ----------
    model : type of pydantic.BaseModel
        The transport's configuration model.
    config : Mapping
        The JSON object (already decoded).
    what : str
        Names the device in the message (``"simulated device config"``).

    Returns
    -------
    pydantic.BaseModel
        The validated model instance.

    Raises
    ------
    DeviceConfigError
        Naming each bad field (``faults[0].start_s: Input should be greater than or
        equal to 0``).
    """
    if not isinstance(config, Mapping):
        raise DeviceConfigError(f"{what} must be a JSON object, got {type(config).__name__}")
    try:
        return model.model_validate(dict(config))
    except pydantic.ValidationError as exc:
        problems = "; ".join(f"{_location(e['loc'])}: {e['msg']}" for e in exc.errors())
        raise DeviceConfigError(f"{what}: {problems}") from exc


def make_device(config: Mapping[str, Any]) -> DeviceClient:
    """A new device client for ``config``.

    Parameters
    ----------
    config : Mapping
        JSON object with ``"kind"`` (a :class:`DeviceKind` value) and the transport's
        own fields (see each class's ``from_config``).

    Returns
    -------
    DeviceClient
        Not yet running: the session runtime calls ``run(sink)``.

    Raises
    ------
    DeviceConfigError
        If ``config`` is not an object, ``kind`` is missing or unknown (the message
        lists the allowed kinds), or the transport rejects its fields.
    """
    if not isinstance(config, Mapping):
        raise DeviceConfigError(f"device config must be a JSON object, got {type(config).__name__}")
    allowed = ", ".join(k.value for k in DeviceKind)
    raw = config.get("kind")
    kind = next((k for k in DeviceKind if k.value == raw), None)
    if kind is None:
        raise DeviceConfigError(f"device config: kind must be one of {allowed}, got {raw!r}")
    module, name = _CLASSES[kind]
    cls = getattr(importlib.import_module(module), name)
    device: DeviceClient = cls.from_config(config)
    return device
