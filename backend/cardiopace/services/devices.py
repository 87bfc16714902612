"""A clinician's sensors and machines, and their ingest tokens.

A device's token (``cpd_...``) is returned once, when the device is created or the token
rotated; only its sha256 is stored. Rotating or deleting invalidates the old token at once,
and the ingest sockets open with it are closed (:mod:`cardiopace.api.revocation`). A serial
device's ``config.url`` must be a port the serial transports may open. Writes are audited.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.api.revocation import announce_revoked, device_token_topic
from cardiopace.api.security import new_device_token
from cardiopace.devices.base import DeviceKind
from cardiopace.devices.factory import check_serial_url
from cardiopace.runtime.bus import Bus
from cardiopace.services.access import owned_device
from cardiopace.services.audit import audit
from cardiopace.services.errors import Invalid
from cardiopace.store.models import Clinician, Device

__all__ = [
    "create_device",
    "delete_device",
    "list_devices",
    "read_device",
    "rotate_device_token",
    "update_device",
]

_SERIAL_KINDS = frozenset({DeviceKind.SERIAL_LINE.value, DeviceKind.SERIAL_CSAFE.value})


def _check_serial_url(kind: str, config: dict[str, Any]) -> None:
    """Invalid when a serial device's ``config.url`` is not a port it may open."""
    if kind in _SERIAL_KINDS and "url" in config:
        try:
            check_serial_url(config["url"])
        except ValueError as exc:
            raise Invalid(f"config.url: {exc}") from exc


def list_devices(db: Session, me: Clinician, offset: int, limit: int) -> Sequence[Device]:
    """The clinician's devices, oldest first, one page."""
    return db.scalars(
        sa.select(Device)
        .where(Device.owner_id == me.id)
        .order_by(Device.id)
        .offset(offset)
        .limit(limit)
    ).all()


def create_device(
    db: Session, me: Clinician, kind: str, name: str, config: dict[str, Any]
) -> tuple[Device, str]:
    """Register a device; returns it with its ingest token (the only time it is shown)."""
    _check_serial_url(kind, config)
    token, token_hash = new_device_token()
    device = Device(owner_id=me.id, kind=kind, name=name, config=config, token_hash=token_hash)
    db.add(device)
    db.flush()
    audit(db, me, "device.create", "device", device.id, {"kind": device.kind})
    db.commit()
    return device, token


def read_device(db: Session, me: Clinician, device_id: int) -> Device:
    """One of the clinician's devices."""
    return owned_device(db, me, device_id)


def update_device(db: Session, me: Clinician, device_id: int, changes: dict[str, Any]) -> Device:
    """Set the fields in ``changes`` (``config`` is replaced whole, not merged)."""
    device = owned_device(db, me, device_id)
    _check_serial_url(changes.get("kind", device.kind), changes.get("config", device.config or {}))
    for field, value in changes.items():
        setattr(device, field, value)
    audit(db, me, "device.update", "device", device.id, {"fields": sorted(changes)})
    db.commit()
    return device


def delete_device(db: Session, me: Clinician, device_id: int, bus: Bus | None) -> None:
    """Delete a device (sessions that used it keep their data) and close its sockets."""
    device = owned_device(db, me, device_id)
    old_hash = device.token_hash
    db.delete(device)
    audit(db, me, "device.delete", "device", device_id)
    db.commit()
    announce_revoked(bus, device_token_topic(device_id), old_hash)


def rotate_device_token(
    db: Session, me: Clinician, device_id: int, bus: Bus | None
) -> tuple[Device, str]:
    """A new ingest token for the device, returned with it; the old one's sockets close."""
    device = owned_device(db, me, device_id)
    old_hash = device.token_hash
    token, device.token_hash = new_device_token()
    audit(db, me, "device.token_rotate", "device", device.id)
    db.commit()
    announce_revoked(bus, device_token_topic(device_id), old_hash)
    return device, token
