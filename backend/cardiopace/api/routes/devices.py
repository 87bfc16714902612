"""``/api/devices``: a clinician's sensors and machines, and their ingest tokens.

A device's token (``cpd_...``) is shown once, when the device is created or the token
rotated; only its sha256 is stored. Rotating invalidates the old token at once: new
handshakes with it are refused, and ingest sockets already open with it are closed with
4401 (:mod:`cardiopace.api.revocation`); deleting the device does the same. Another
clinician's device is a 404, the same as a missing one. Writes are audited.

A serial device's ``config.url``, when given, must be a port the serial transports may open
(:func:`~cardiopace.devices.factory.check_serial_url`: a local serial device, or a network
port only where the operator allowed them), else the request is a 422 naming it.
"""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, Request, Response, status

from cardiopace.api.deps import (
    CurrentClinician,
    DbSession,
    IdPath,
    LimitQuery,
    OffsetQuery,
    audit,
    owned_device,
)
from cardiopace.api.revocation import announce_revoked, device_token_topic
from cardiopace.api.schemas import DeviceCreated, DeviceIn, DeviceOut, DevicePatch
from cardiopace.api.security import new_device_token
from cardiopace.devices.base import DeviceKind
from cardiopace.devices.factory import check_serial_url
from cardiopace.runtime.bus import Bus
from cardiopace.store.models import Device

__all__ = ["router"]

router = APIRouter(prefix="/api/devices", tags=["devices"])

_SERIAL_KINDS = frozenset({DeviceKind.SERIAL_LINE.value, DeviceKind.SERIAL_CSAFE.value})


def _check_serial_url(kind: str, config: dict[str, Any]) -> None:
    """422 when a serial device's ``config.url`` is not a port it may open."""
    if kind in _SERIAL_KINDS and "url" in config:
        try:
            check_serial_url(config["url"])
        except ValueError as exc:
            raise HTTPException(422, f"config.url: {exc}") from exc


def _bus(request: Request) -> Bus | None:
    # the base app (no session runtime) has no manager, and so no socket to close
    manager = getattr(request.app.state, "manager", None)
    return None if manager is None else manager.bus


@router.get("")
def list_devices(
    db: DbSession, me: CurrentClinician, offset: OffsetQuery = 0, limit: LimitQuery = 200
) -> list[DeviceOut]:
    """The clinician's devices, oldest first."""
    devices = db.scalars(
        sa.select(Device)
        .where(Device.owner_id == me.id)
        .order_by(Device.id)
        .offset(offset)
        .limit(limit)
    ).all()
    return [DeviceOut.from_device(d) for d in devices]


@router.post("", status_code=status.HTTP_201_CREATED)
def create_device(body: DeviceIn, db: DbSession, me: CurrentClinician) -> DeviceCreated:
    """Register a device; the response carries its ingest token, shown this once."""
    _check_serial_url(body.kind.value, body.config)
    token, token_hash = new_device_token()
    device = Device(
        owner_id=me.id,
        kind=body.kind.value,
        name=body.name,
        config=body.config,
        token_hash=token_hash,
    )
    db.add(device)
    db.flush()
    audit(db, me, "device.create", "device", device.id, {"kind": device.kind})
    db.commit()
    return DeviceCreated.with_token(device, token)


@router.get("/{device_id}")
def read_device(device_id: IdPath, db: DbSession, me: CurrentClinician) -> DeviceOut:
    """One device (without its token)."""
    return DeviceOut.from_device(owned_device(db, me, device_id))


@router.patch("/{device_id}")
def update_device(
    device_id: IdPath, body: DevicePatch, db: DbSession, me: CurrentClinician
) -> DeviceOut:
    """Change the fields given (``config`` is replaced whole, not merged)."""
    device = owned_device(db, me, device_id)
    changes = body.model_dump(exclude_unset=True, mode="json")
    _check_serial_url(changes.get("kind", device.kind), changes.get("config", device.config or {}))
    for field, value in changes.items():
        setattr(device, field, value)
    audit(db, me, "device.update", "device", device.id, {"fields": sorted(changes)})
    db.commit()
    return DeviceOut.from_device(device)


@router.delete("/{device_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_device(
    device_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> Response:
    """Delete a device; sessions that used it keep their data and lose the link. Its open
    ingest sockets are closed."""
    device = owned_device(db, me, device_id)
    old_hash = device.token_hash
    db.delete(device)
    audit(db, me, "device.delete", "device", device_id)
    db.commit()
    announce_revoked(_bus(request), device_token_topic(device_id), old_hash)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/{device_id}/token")
def rotate_device_token(
    device_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> DeviceCreated:
    """Give the device a new ingest token (shown this once); the old one stops working, and
    ingest sockets open with it are closed (4401)."""
    device = owned_device(db, me, device_id)
    old_hash = device.token_hash
    token, device.token_hash = new_device_token()
    audit(db, me, "device.token_rotate", "device", device.id)
    db.commit()
    announce_revoked(_bus(request), device_token_topic(device_id), old_hash)
    return DeviceCreated.with_token(device, token)
