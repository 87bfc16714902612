"""Build a device client from its JSON configuration.

A session stores its device as a small JSON object whose ``"kind"`` is a
:class:`~cardiopace.devices.base.DeviceKind` value; :func:`make_device` dispatches on it
to the transport class's ``from_config``. Each transport validates the rest of the
object with a pydantic model and reports every problem in one :class:`DeviceConfigError`.

The transport modules are imported on first use, so that a simulator-only service never
imports pyserial and the optional ``bleak`` is only looked for when a BLE device runs.

:func:`check_serial_url` is the policy on what a serial transport may open. It lives here,
not in :mod:`cardiopace.devices.serial`, so that the API can check a URL without importing
pyserial. pyserial's ``serial_for_url`` opens far more than serial ports (``socket://host:port``
is a TCP connection, ``rfc2217://`` too, ``spy://`` also writes a log file), and a device URL
comes from a clinician: unchecked, the server would connect wherever it is told and report
the outcome in an alarm. So only local serial devices and the in-memory ``loop://`` are
accepted, and ``socket://`` / ``rfc2217://`` only once the operator turned on
``serial_allow_network`` (:func:`set_serial_network_allowed`, called by the service from its
settings).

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
import re
from collections.abc import Mapping
from typing import Any, TypeVar
from urllib.parse import urlsplit

import pydantic

from cardiopace.devices.base import DeviceClient, DeviceKind

__all__ = [
    "SERIAL_URL_HELP",
    "DeviceConfigError",
    "check_serial_url",
    "make_device",
    "serial_network_allowed",
    "set_serial_network_allowed",
    "validate_config",
]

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


SERIAL_URL_HELP = (
    "a local serial device (/dev/ttyUSB0, /dev/ttyACM0, /dev/ttyS0, /dev/serial/by-id/..., "
    "/dev/pts/N, /dev/cu.*, /dev/rfcommN, COM3) or loop://"
)
"""What :func:`check_serial_url` accepts (network ports aside), as its message says."""

# One name of /dev: letters, digits and . _ - + : (by-id names hold all of these), no "/".
_DEV_NAME = r"[A-Za-z0-9_+:.\-]+"
_LOCAL_PORT = re.compile(
    r"/dev/(?:tty" + _DEV_NAME + r"|cu\." + _DEV_NAME + r"|pts/[0-9]+|rfcomm[0-9]+"
    r"|serial/by-(?:id|path)/" + _DEV_NAME + r")"
    r"|(?:\\\\\.\\)?COM[1-9][0-9]{0,2}",
    re.IGNORECASE,
)
_NETWORK_SCHEMES = ("socket", "rfc2217")
_MAX_URL = 256
# Off until the service says otherwise (see set_serial_network_allowed).
_network_allowed = False


def set_serial_network_allowed(allowed: bool) -> None:
    """Let serial devices use ``socket://host:port`` and ``rfc2217://host:port``, or not.

    The service calls it with its ``serial_allow_network`` setting when the app is made;
    the default is off. It is process-wide, as the setting is.

    Parameters
    ----------
    allowed : bool
        True only where the operator trusts every clinician with outbound connections
        from the server (a gateway on the clinic's network).
    """
    global _network_allowed
    _network_allowed = bool(allowed)


def serial_network_allowed() -> bool:
    """Whether :func:`check_serial_url` currently accepts network ports."""
    return _network_allowed


def check_serial_url(url: object, *, allow_network: bool | None = None) -> str:
    """``url`` if a serial transport may open it, else a ValueError saying what may be.

    Parameters
    ----------
    url : object
        What the configuration gives: a local serial device path (``/dev/ttyUSB0``,
        ``/dev/ttyACM0``, ``/dev/serial/by-id/...``, ``/dev/pts/3``, ``/dev/cu.usbserial-1``,
        ``/dev/rfcomm0``, ``COM3`` or ``\\\\.\\COM12``), pyserial's in-memory ``loop://``, or,
        when network ports are allowed, ``socket://host:port`` or ``rfc2217://host:port``
        (with pyserial's ``?`` options).
    allow_network : bool, optional
        Overrides :func:`serial_network_allowed` (default: the process's setting).

    Returns
    -------
    str
        ``url`` unchanged.

    Raises
    ------
    ValueError
        Naming ``url``, what is allowed, and the setting that allows network ports.

    Examples
    --------
    >>> check_serial_url("/dev/ttyUSB0")
    '/dev/ttyUSB0'
    >>> check_serial_url("socket://10.0.0.5:22", allow_network=False)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: url must be a local serial device ...
    """
    network = _network_allowed if allow_network is None else allow_network
    if not isinstance(url, str) or not url:
        raise ValueError(f"url must be a non-empty string: {SERIAL_URL_HELP}, got {url!r}")
    shown = url if len(url) <= 80 else url[:80] + "..."
    if (
        len(url) <= _MAX_URL
        and (url == "loop://" or _LOCAL_PORT.fullmatch(url))
        and not any(part in (".", "..") for part in url.split("/"))
    ):
        return url
    scheme = url.split("://", 1)[0].lower() if "://" in url else ""
    if scheme in _NETWORK_SCHEMES:
        if not network:
            raise ValueError(
                f"url must be {SERIAL_URL_HELP}; network ports ({scheme}://) are off "
                "unless the operator sets CARDIOPACE_SERIAL_ALLOW_NETWORK=true, "
                f"got {shown!r}"
            )
        if len(url) <= _MAX_URL and _network_port(url):
            return url
        raise ValueError(f"url must be {scheme}://host:port with a port 1-65535, got {shown!r}")
    allowed = SERIAL_URL_HELP + (", socket://host:port or rfc2217://host:port" if network else "")
    raise ValueError(f"url must be {allowed}, got {shown!r}")


def _network_port(url: str) -> bool:
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError:
        return False
    return (
        bool(parts.hostname)
        and port is not None
        and port > 0
        and parts.path in ("", "/")
        and not parts.fragment
        and parts.username is None
        and not any(c.isspace() or ord(c) < 32 for c in url)
    )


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
