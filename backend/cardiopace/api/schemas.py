"""Request and response bodies of the REST API (pydantic v2).

Inputs forbid unknown fields and bound every string and number, so that a malformed or
oversized value is a 422 naming the field and its allowed range, never a database error.
Numbers are strict (``"30"`` is not an age) and finite; an integer may come as a number
without a fraction (``34.0``), as JSON Schema's ``integer`` allows. Names and e-mails are
stripped of surrounding white space and must hold something else. Fields that may be left
out but not nulled do not offer null in the schema. What the OpenAPI document says of an
input is what the service accepts: the patterns in it state the control-character rules
below. Outputs are built from the ORM objects
(``from_attributes``) and never carry a hash of a password or token.

Control characters: PostgreSQL refuses a NUL in text and SQLite's ``length()`` stops at one,
so a NUL that got in would surface later as a lost write (an alarm quoting a device's URL,
say). Names, phase names, protocol names, e-mails and every string (key or value) of a device
configuration refuse all C0 control characters (U+0000-U+001F) and DEL (U+007F), tab
included: none of them is text with a layout. Marker notes are text with a layout and keep
tab, line feed and carriage return, refusing the other C0 characters and DEL
(:func:`check_note`). C1 characters (U+0080-U+009F) are stored as they are.
"""

from __future__ import annotations

import datetime as dt
import json
from typing import Annotated, Any, ClassVar, Literal, Self

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    field_validator,
    model_validator,
)

from cardiopace.devices.base import DeviceKind
from cardiopace.science.physiology import AGE_RANGE, HEIGHT_RANGE, HR_REST_RANGE, MASS_RANGE
from cardiopace.store.models import Device

__all__ = [
    "MAX_CONFIG_BYTES",
    "MAX_CONFIG_DEPTH",
    "MAX_JSON_ID",
    "NAME_PATTERN",
    "NOTE_PATTERN",
    "PRINTABLE_PATTERN",
    "ClinicianOut",
    "DeviceCreated",
    "DeviceIn",
    "DeviceOut",
    "DevicePatch",
    "LoginIn",
    "SessionSummary",
    "SubjectIn",
    "SubjectOut",
    "SubjectPatch",
    "TokenOut",
    "Whole",
    "check_json_strings",
    "check_note",
    "check_printable",
    "stripped",
]

MAX_CONFIG_BYTES = 4096
"""Largest device ``config``, in bytes of its compact JSON (UTF-8)."""
MAX_CONFIG_DEPTH = 8
"""Deepest nesting of lists and objects allowed in a device ``config``."""
MAX_JSON_ID = 2**53 - 1
"""Largest id a request may name: every integer up to it is exact as a JSON number in any
client (a double), and in the schema's ``maximum``."""

_C0_DEL = r"\x00-\x1f\x7f"
# str.isspace() outside C0: what str.strip() removes besides control characters, spelled
# out so that every regular-expression dialect reads the same set
_SPACE = r"\x20\x85\xa0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000"
PRINTABLE_PATTERN = f"^[^{_C0_DEL}]*$"
"""JSON Schema ``pattern`` of :func:`check_printable`: no C0 control character nor DEL."""
NAME_PATTERN = f"^[^{_C0_DEL}]*[^{_C0_DEL}{_SPACE}][^{_C0_DEL}]*$"
"""``pattern`` of a name: printable, and not only white space (it is stripped)."""
_NOTE_CONTROL = r"\x00-\x08\x0b\x0c\x0e-\x1f\x7f"
NOTE_PATTERN = f"^[^{_NOTE_CONTROL}]*[^{_C0_DEL}{_SPACE}][^{_NOTE_CONTROL}]*$"
"""``pattern`` of a note (:func:`check_note`): tab, line feed and carriage return allowed,
and not only white space (it is stripped)."""


def _is_control(c: str) -> bool:
    return ord(c) < 32 or ord(c) == 127


def check_printable(value: str) -> str:
    """``value`` if it holds no C0 control character (tab included) nor DEL.

    A control character (NUL above all) is no part of a name: SQLite's ``length()`` stops at
    a NUL and PostgreSQL refuses one in text, so it would reach the database as an error.

    Raises
    ------
    ValueError
        ``"must not contain control characters (U+0000 at 3)"``.
    """
    for i, c in enumerate(value):
        if _is_control(c):
            raise ValueError(f"must not contain control characters (U+{ord(c):04X} at {i})")
    return value


def check_note(value: str) -> str:
    """``value`` if it holds no NUL and no control character but tab, LF and CR.

    Raises
    ------
    ValueError
        Naming the character and its position.
    """
    nul = value.find("\x00")
    if nul >= 0:
        raise ValueError(f"must not contain a NUL character (at {nul})")
    for i, c in enumerate(value):
        if _is_control(c) and c not in "\t\n\r":
            raise ValueError(
                "must not contain control characters other than tab and line breaks "
                f"(U+{ord(c):04X} at {i})"
            )
    return value


def check_json_strings(value: Any, where: str) -> None:
    """Refuse a control character in any string of a JSON value, keys included.

    Parameters
    ----------
    value : JSON value
        Decoded (dicts, lists, strings, numbers).
    where : str
        The field's name, the root of the path in the message (``"config"``).

    Raises
    ------
    ValueError
        ``"config.url must not contain control characters (U+0000 at 9)"``.
    """
    # iterative, so that a deep value cannot exhaust the stack (depth is bounded elsewhere)
    stack: list[tuple[str, Any]] = [(where, value)]
    while stack:
        path, item = stack.pop()
        if isinstance(item, str):
            try:
                check_printable(item)
            except ValueError as exc:
                raise ValueError(f"{path} {exc}") from None
        elif isinstance(item, dict):
            for key, sub in item.items():
                if isinstance(key, str) and any(_is_control(c) for c in key):
                    raise ValueError(f"{path} has a key with control characters: {key!r}")
                stack.append((f"{path}.{key}", sub))
        elif isinstance(item, list):
            stack.extend((f"{path}[{i}]", sub) for i, sub in enumerate(item))


def stripped(value: str) -> str:
    """``value`` without surrounding white space, which must leave something."""
    out = value.strip()
    if not out:
        raise ValueError("must not be blank")
    return out


def _whole(value: Any) -> Any:
    """An integral float as the int it is (``34.0``: 34); anything else unchanged."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


Whole = BeforeValidator(_whole)
"""Put in an ``Annotated[int, ...]`` to take ``34.0`` as 34 (JSON Schema's ``integer``)."""

# the length is that of the text as sent, as the schema's maxLength says
Name = Annotated[
    str,
    StringConstraints(min_length=1, max_length=200),
    AfterValidator(check_printable),
    AfterValidator(stripped),
    Field(json_schema_extra={"pattern": NAME_PATTERN}),
]
Email = Annotated[
    str,
    StringConstraints(min_length=1, max_length=320),
    AfterValidator(check_printable),
    AfterValidator(stripped),
    Field(json_schema_extra={"pattern": NAME_PATTERN}),
]
Password = Annotated[str, StringConstraints(min_length=1, max_length=1024)]
Sex = Literal["male", "female"]
# the ranges the physiology formulas accept (HRmax, Harris-Benedict, Uth), so that every
# subject the API stores can have a session
Age = Annotated[
    int,
    Field(strict=True, ge=int(AGE_RANGE[0]), le=int(AGE_RANGE[1]), description="years"),
    Whole,
]
MassKg = Annotated[
    float, Field(strict=True, ge=MASS_RANGE[0], le=MASS_RANGE[1], allow_inf_nan=False)
]
HeightCm = Annotated[
    float, Field(strict=True, ge=HEIGHT_RANGE[0], le=HEIGHT_RANGE[1], allow_inf_nan=False)
]
HrRest = Annotated[
    float, Field(strict=True, ge=HR_REST_RANGE[0], le=HR_REST_RANGE[1], allow_inf_nan=False)
]
RespRest = Annotated[float, Field(strict=True, ge=4, le=40, allow_inf_nan=False)]
# measured VO2 (gas analyser), the ranges science.vo2.vo2_baseline accepts
Vo2Max = Annotated[float, Field(strict=True, ge=10, le=95, allow_inf_nan=False)]
Vo2Rest = Annotated[float, Field(strict=True, ge=1.5, le=8, allow_inf_nan=False)]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class LoginIn(_In):
    """``POST /api/auth/login``: the clinician's email and password."""

    email: Email
    password: Password


class TokenOut(BaseModel):
    """An access token, also set as the ``cardiopace_token`` cookie."""

    access_token: str
    token_type: Literal["bearer"] = "bearer"
    expires_in: int = Field(description="seconds until the token expires")


class ClinicianOut(_Out):
    """The logged-in clinician (``GET /api/auth/me``)."""

    id: int
    email: str
    active: bool
    created_at: dt.datetime


class SubjectIn(_In):
    """A new subject (exerciser).

    Parameters
    ----------
    name : str
        1-200 characters after stripping.
    age : int, years
        10-100.
    sex : {"male", "female"}
    mass_kg : float, kg
        20-250.
    height_cm : float, cm
        100-230.
    hr_rest : float, beats/min, optional
        30-120, when already measured.
    resp_rest : float, breaths/min, optional
        4-40, when already measured.
    vo2max, vo2rest : float, ml/min/kg, optional
        10-95 and 1.5-8, when measured (a gas analyser); they then replace the formulas
        (Uth, Harris-Benedict) in the VO2 estimator.
    """

    name: Name
    age: Age
    sex: Sex
    mass_kg: MassKg
    height_cm: HeightCm
    hr_rest: HrRest | None = None
    resp_rest: RespRest | None = None
    vo2max: Vo2Max | None = None
    vo2rest: Vo2Rest | None = None


class SubjectPatch(_In):
    """A partial update of a subject: the fields given replace the stored ones.

    ``hr_rest``, ``resp_rest``, ``vo2max`` and ``vo2rest`` may be set to null (not
    measured); the other fields may be left out but not nulled.
    """

    _NULLABLE: ClassVar[frozenset[str]] = frozenset({"hr_rest", "resp_rest", "vo2max", "vo2rest"})

    model_config = ConfigDict(
        json_schema_extra=lambda schema, _: _offer_no_null(
            schema, ("name", "age", "sex", "mass_kg", "height_cm")
        )
    )

    name: Name | None = None
    age: Age | None = None
    sex: Sex | None = None
    mass_kg: MassKg | None = None
    height_cm: HeightCm | None = None
    hr_rest: HrRest | None = None
    resp_rest: RespRest | None = None
    vo2max: Vo2Max | None = None
    vo2rest: Vo2Rest | None = None

    @model_validator(mode="after")
    def _no_null_required(self) -> SubjectPatch:
        _refuse_nulls(self, self._NULLABLE)
        return self


class SubjectOut(_Out):
    """A stored subject; ``vo2max`` and ``vo2rest`` (ml/min/kg) once measured."""

    id: int
    name: str
    age: int
    sex: str
    mass_kg: float
    height_cm: float
    hr_rest: float | None
    resp_rest: float | None
    vo2max: float | None
    vo2rest: float | None
    created_at: dt.datetime


class SessionSummary(_Out):
    """One line of ``GET /api/subjects/{id}/sessions``."""

    id: int
    subject_id: int
    exercise: str
    protocol: str
    controller: str
    state: str
    phase: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    ended_at: dt.datetime | None


def _depth(value: Any, limit: int) -> int:
    """Nesting depth of a JSON value, stopping once past ``limit`` (no deep recursion)."""
    depth = 0
    level: list[Any] = [value]
    while level:
        containers = [v for v in level if isinstance(v, dict | list)]
        if not containers:
            break
        depth += 1
        if depth > limit:
            break
        level = [item for c in containers for item in (c.values() if isinstance(c, dict) else c)]
    return depth


def _check_config(value: dict[str, Any]) -> dict[str, Any]:
    depth = _depth(value, MAX_CONFIG_DEPTH)
    if depth > MAX_CONFIG_DEPTH:
        raise ValueError(f"config may nest at most {MAX_CONFIG_DEPTH} levels deep")
    check_json_strings(value, "config")
    try:
        text = json.dumps(value, allow_nan=False, separators=(",", ":"), ensure_ascii=False)
    except ValueError as exc:
        raise ValueError("config must hold only finite numbers (no NaN or Infinity)") from exc
    except TypeError as exc:
        raise ValueError(f"config must be plain JSON: {exc}") from exc
    size = len(text.encode("utf-8"))
    if size > MAX_CONFIG_BYTES:
        raise ValueError(f"config must be at most {MAX_CONFIG_BYTES} bytes as JSON, got {size}")
    return value


class DeviceIn(_In):
    """A new device.

    Parameters
    ----------
    kind : DeviceKind
        The transport: ``simulated``, ``serial-line``, ``serial-csafe``, ``ble``,
        ``websocket``.
    name : str
        1-200 characters after stripping.
    config : dict
        Transport parameters (port, baud rate, address, ...), at most 4 KiB as JSON and 8
        levels deep; checked against the transport when a session opens the device.
    """

    kind: Annotated[DeviceKind, Field(strict=False)]
    name: Name
    config: dict[str, Any] = Field(default_factory=dict)

    @field_validator("config", mode="after")
    @classmethod
    def _bounded_config(cls, value: dict[str, Any]) -> dict[str, Any]:
        return _check_config(value)


class DevicePatch(_In):
    """A partial update of a device; none of the given fields may be null."""

    model_config = ConfigDict(
        json_schema_extra=lambda schema, _: _offer_no_null(schema, ("kind", "name", "config"))
    )

    kind: Annotated[DeviceKind, Field(strict=False)] | None = None
    name: Name | None = None
    config: dict[str, Any] | None = None

    @field_validator("config", mode="after")
    @classmethod
    def _bounded_config(cls, value: dict[str, Any] | None) -> dict[str, Any] | None:
        return None if value is None else _check_config(value)

    @model_validator(mode="after")
    def _no_nulls(self) -> DevicePatch:
        _refuse_nulls(self, frozenset())
        return self


class DeviceOut(BaseModel):
    """A stored device; ``has_token`` says whether an ingest token is set (never the hash)."""

    id: int
    kind: str
    name: str
    config: dict[str, Any]
    created_at: dt.datetime
    has_token: bool

    @classmethod
    def from_device(cls, device: Device) -> Self:
        """The view of ``device`` (the token hash stays behind)."""
        return cls(
            id=device.id,
            kind=device.kind,
            name=device.name,
            config=device.config,
            created_at=device.created_at,
            has_token=device.token_hash is not None,
        )


class DeviceCreated(DeviceOut):
    """A device with its ingest token ``cpd_...``, shown this once (creation or rotation)."""

    token: str

    @classmethod
    def with_token(cls, device: Device, token: str) -> DeviceCreated:
        """The view of ``device`` plus its new plain-text ``token``."""
        return cls(**DeviceOut.from_device(device).model_dump(), token=token)


def _offer_no_null(schema: dict[str, Any], fields: tuple[str, ...]) -> None:
    """Drop null from the JSON Schema of ``fields``: a patch may leave them out, not null
    them (:func:`_refuse_nulls` refuses a null)."""
    for name in fields:
        prop = schema["properties"][name]
        options = [o for o in prop.pop("anyOf", []) if o.get("type") != "null"]
        if len(options) == 1:
            prop.update(options[0])
        elif options:
            prop["anyOf"] = options
        prop.pop("default", None)


def _refuse_nulls(model: BaseModel, nullable: frozenset[str]) -> None:
    nulled = sorted(
        name
        for name in model.model_fields_set
        if getattr(model, name) is None and name not in nullable
    )
    if nulled:
        raise ValueError(f"{', '.join(nulled)} cannot be null; leave the field out instead")
