"""``/api/devices``: a clinician's sensors and machines, and their ingest tokens.

A device's token (``cpd_...``) is shown once, when the device is created or the token
rotated; only its sha256 is stored. Rotating invalidates the old token at once: new
handshakes with it are refused, and ingest sockets already open with it are closed with
4401 (:mod:`cardiopace.api.revocation`); deleting the device does the same. Another
clinician's device is a 404, the same as a missing one. Writes are audited.

A serial device's ``config.url``, when given, must be a port the serial transports may open
(:func:`~cardiopace.devices.factory.check_serial_url`: a local serial device, or a network
port only where the operator allowed them), else the request is a 422 naming it. The work
is :mod:`cardiopace.services.devices`'.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response, status

from cardiopace.api.deps import CurrentClinician, DbSession, IdPath, LimitQuery, OffsetQuery
from cardiopace.api.schemas import DeviceCreated, DeviceIn, DeviceOut, DevicePatch
from cardiopace.runtime.bus import Bus
from cardiopace.services import devices as service

__all__ = ["router"]

router = APIRouter(prefix="/api/devices", tags=["devices"])


def _bus(request: Request) -> Bus | None:
    # the base app (no session runtime) has no manager, and so no socket to close
    manager = getattr(request.app.state, "manager", None)
    return None if manager is None else manager.bus


@router.get("")
def list_devices(
    db: DbSession, me: CurrentClinician, offset: OffsetQuery = 0, limit: LimitQuery = 200
) -> list[DeviceOut]:
    """The clinician's devices, oldest first."""
    return [DeviceOut.from_device(d) for d in service.list_devices(db, me, offset, limit)]


@router.post("", status_code=status.HTTP_201_CREATED)
def create_device(body: DeviceIn, db: DbSession, me: CurrentClinician) -> DeviceCreated:
    """Register a device; the response carries its ingest token, shown this once."""
    device, token = service.create_device(db, me, body.kind.value, body.name, body.config)
    return DeviceCreated.with_token(device, token)


@router.get("/{device_id}")
def read_device(device_id: IdPath, db: DbSession, me: CurrentClinician) -> DeviceOut:
    """One device (without its token)."""
    return DeviceOut.from_device(service.read_device(db, me, device_id))


@router.patch("/{device_id}")
def update_device(
    device_id: IdPath, body: DevicePatch, db: DbSession, me: CurrentClinician
) -> DeviceOut:
    """Change the fields given (``config`` is replaced whole, not merged)."""
    changes = body.model_dump(exclude_unset=True, mode="json")
    return DeviceOut.from_device(service.update_device(db, me, device_id, changes))


@router.delete("/{device_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_device(
    device_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> Response:
    """Delete a device; sessions that used it keep their data and lose the link. Its open
    ingest sockets are closed."""
    service.delete_device(db, me, device_id, _bus(request))
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/{device_id}/token")
def rotate_device_token(
    device_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> DeviceCreated:
    """Give the device a new ingest token (shown this once); the old one stops working, and
    ingest sockets open with it are closed (4401)."""
    device, token = service.rotate_device_token(db, me, device_id, _bus(request))
    return DeviceCreated.with_token(device, token)
