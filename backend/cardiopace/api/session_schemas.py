"""Request and response bodies of the session routes (pydantic v2).

Control characters are refused as in :mod:`cardiopace.api.schemas`: none in a protocol or
phase name nor in any string of a device, only tab and line breaks in a marker note.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    field_validator,
    model_validator,
)

from cardiopace.api.schemas import (
    MAX_JSON_ID,
    NAME_PATTERN,
    NOTE_PATTERN,
    PRINTABLE_PATTERN,
    Whole,
    check_json_strings,
    check_note,
    check_printable,
    stripped,
)
from cardiopace.science.controller_names import ControllerName
from cardiopace.science.safety_types import CEILING_FRACTION

__all__ = [
    "AlarmOut",
    "ControlLogPage",
    "DeviceSpec",
    "MarkerIn",
    "PhaseIn",
    "SessionCreated",
    "SessionIn",
    "SessionOut",
]

Exercise = Literal["walking", "cycling", "rowing"]
PhaseName = Annotated[
    str,
    StringConstraints(min_length=1, max_length=40),
    AfterValidator(check_printable),
    AfterValidator(stripped),
    Field(json_schema_extra={"pattern": NAME_PATTERN}),
]
Id = Annotated[int, Field(strict=True, ge=1, le=MAX_JSON_ID), Whole]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PhaseIn(_In):
    """One row of a protocol's phase table (the first is the rest phase, every target null).

    An HR protocol's phases take ``target_bpm``, a VO2 protocol's (``vo2-sbf``,
    ``vo2-control``) ``target_vo2``, a PRBS protocol's ``er_hz`` and ``bit``.
    """

    name: PhaseName
    duration_s: Annotated[float, Field(strict=True, ge=10, le=7200, allow_inf_nan=False)]
    target_bpm: Annotated[float, Field(strict=True, ge=40, le=220, allow_inf_nan=False)] | None = (
        None
    )
    target_vo2: Annotated[float, Field(strict=True, ge=3, le=80, allow_inf_nan=False)] | None = None
    er_hz: Annotated[float, Field(strict=True, gt=0, le=5, allow_inf_nan=False)] | None = None
    bit: Literal[0, 1] | None = None


class DeviceSpec(BaseModel):
    """The device of a session: a transport kind and its parameters.

    ``{"kind": "simulated", "time_scale": 60}`` or ``{"kind": "serial-line", "url": ...}``;
    the parameters are checked by the transport's own configuration model.
    """

    model_config = ConfigDict(extra="allow")

    kind: Literal["simulated", "serial-line", "serial-csafe", "ble", "websocket"]

    @model_validator(mode="after")
    def _no_control_characters(self) -> DeviceSpec:
        # the parameters are free-form here; the transport checks their meaning later, but
        # a NUL would first reach the database (in the session, then in a device alarm)
        check_json_strings(self.model_extra or {}, "device")
        return self


class SessionIn(_In):
    """A new session."""

    # a registered device or a spec, not both (null is leaving it out)
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "not": {
                "required": ["device", "device_id"],
                "properties": {
                    "device": {"not": {"type": "null"}},
                    "device_id": {"not": {"type": "null"}},
                },
            }
        },
    )

    subject_id: Id
    exercise: Exercise
    protocol: Annotated[
        str,
        StringConstraints(min_length=1, max_length=64),
        AfterValidator(check_printable),
        Field(json_schema_extra={"pattern": PRINTABLE_PATTERN}),
    ] = "hr-thesis"
    phases: Annotated[list[PhaseIn], Field(min_length=2, max_length=50)] | None = None
    controller: ControllerName = "adaptive-hinf"
    device: DeviceSpec | None = None
    device_id: Id | None = None
    hr_ceiling_bpm: (
        Annotated[float, Field(strict=True, ge=60, le=220, allow_inf_nan=False)] | None
    ) = None
    band: (
        tuple[
            Annotated[float, Field(strict=True, gt=0, le=5, allow_inf_nan=False)],
            Annotated[float, Field(strict=True, gt=0, le=5, allow_inf_nan=False)],
        ]
        | None
    ) = None
    time_scale: Annotated[float, Field(strict=True, gt=0, le=1000, allow_inf_nan=False)] | None = (
        None
    )
    loop_on_at_start: Annotated[bool, Field(strict=True)] = False
    initial_model: Literal["auto", "personal", "thesis"] = Field(
        "auto",
        description="what the RLS, the first H∞ design and the VO2 estimator start from: "
        "the subject's personal models for this exercise ('personal': required), the "
        "thesis's mean models ('thesis'), or personal when the subject has them ('auto')",
    )

    @field_validator("device")
    @classmethod
    def _small(cls, value: DeviceSpec | None) -> DeviceSpec | None:
        if value is not None and len(value.model_dump_json()) > 4096:
            raise ValueError("device must serialise to at most 4096 bytes of JSON")
        return value

    @model_validator(mode="after")
    def _one_device(self) -> SessionIn:
        # before, the spec was silently ignored when both came: the clinician could not
        # tell which device the session would use
        if self.device is not None and self.device_id is not None:
            raise ValueError("give device_id (a registered device) or device (a spec), not both")
        return self


class SessionCreated(BaseModel):
    """A created session, with its share token for the subject screen (shown once)."""

    id: int
    share_token: str
    state: str
    subject_id: int
    exercise: str
    protocol: str
    controller: str
    cue_url: str


class MarkerOut(BaseModel):
    """A note on a session's timeline."""

    id: int
    t: float = Field(description="session time, s")
    note: str
    author: str = Field(
        description="who put it there: clinician:N, or system for the runtime's own (a "
        "resume or a takeover)"
    )


class SessionOut(BaseModel):
    """A session's state and, while it runs, its latest values."""

    id: int
    subject_id: int
    exercise: str
    protocol: str
    controller: str
    state: Literal["created", "running", "finished", "interrupted", "stopped"]
    phase: str | None
    loop_on: bool
    # a list of exactly two, not tuple[float, float]: the same JSON, but its schema is
    # "items" + min/maxItems rather than "prefixItems", which schemathesis 4.32 mistranslates
    # when it validates a response against an OpenAPI 3.1 schema (found by the campaign of
    # tests/security/test_schemathesis.py)
    band: Annotated[list[float], Field(min_length=2, max_length=2, description="lo, hi (Hz)")]
    phases: list[dict[str, Any]]
    hr_rest: float | None
    resp_rest: float | None
    hr_ceiling_bpm: float = Field(
        description=(
            f"the ceiling in force: the session's, else {round(100 * CEILING_FRACTION)} % HRmax"
        )
    )
    device_id: int | None
    device_kind: str
    time_scale: float
    initial_model: str = Field(
        "thesis", description="what the session starts from: auto, personal or thesis"
    )
    hr_model_id: int | None = Field(None, description="the personal HR model it starts from")
    vo2_model_id: int | None = Field(None, description="the personal VO2 model it uses")
    live: dict[str, Any] | None = None
    alarms: list[dict[str, Any]] = []
    markers: list[MarkerOut] = Field(
        [],
        description="the notes on its timeline, in time order (GET of one session only: "
        "the list leaves them out)",
    )
    created_at: str
    started_at: str | None
    ended_at: str | None


class ControlLogPage(BaseModel):
    """A page of the 10-s control log."""

    items: list[dict[str, Any]]
    total: int
    offset: int
    limit: int


class MarkerIn(_In):
    """A note on the session's timeline."""

    note: Annotated[
        str,
        StringConstraints(min_length=1, max_length=2000),
        AfterValidator(check_note),
        AfterValidator(stripped),
        Field(json_schema_extra={"pattern": NOTE_PATTERN}),
    ]


class AlarmOut(BaseModel):
    """A stored alarm."""

    id: int
    t: float
    priority: str
    kind: str
    message: str
    cleared_t: float | None
    acknowledged_at: str | None
