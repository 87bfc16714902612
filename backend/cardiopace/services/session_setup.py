"""A new exercise session: its request checked against the subject, the exercise, the
device and the safety rules, then stored (state ``created``) with a share token.

Each check refuses with :class:`~cardiopace.services.errors.Invalid` (a 422), naming the
field and why; the HR ceiling's rules are the science core's
(:data:`~cardiopace.science.safety.CEILING_FRACTION`,
:data:`~cardiopace.science.safety.CEILING_GUARD_RAILS`, and
:class:`~cardiopace.science.safety.SafetyConfig`'s ceiling in force).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.api.security import new_share_token
from cardiopace.runtime.protocols import Protocol, ProtocolError, get_protocol
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.physiology import hr_max, vo2_max, vo2_rest
from cardiopace.science.presets import exercise_spec
from cardiopace.science.safety import CEILING_FRACTION, CEILING_GUARD_RAILS, SafetyConfig
from cardiopace.services.access import owned_device, owned_subject
from cardiopace.services.audit import audit
from cardiopace.services.errors import Invalid
from cardiopace.store import models as m

__all__ = ["NewSession", "create_session"]

_MODE_CONTROLLERS = {"prbs": "prbs-open-loop", "vo2-sbf": "vo2-sbf", "vo2-control": "vo2-model"}
"""The controller a protocol's mode imposes: the HR controller is chosen only in an HR one."""


@dataclass(frozen=True)
class NewSession:
    """What the clinician asks of a new session (the fields of ``POST /api/sessions``).

    ``phases`` are the phase table's rows as dicts (None: the preset's); ``band`` a
    narrowing of the exercise's band, Hz; ``device`` a device spec (``{"kind": ...}``) when
    ``device_id`` (a registered device) is not given; ``time_scale`` the session clock's
    speed-up; ``hr_ceiling_bpm`` the clinician's HR ceiling, bpm.
    """

    subject_id: int
    exercise: str
    protocol: str = "hr-thesis"
    phases: list[dict[str, Any]] | None = None
    controller: str = "adaptive-hinf"
    device: dict[str, Any] | None = None
    device_id: int | None = None
    hr_ceiling_bpm: float | None = None
    band: tuple[float, float] | None = None
    time_scale: float | None = None
    loop_on_at_start: bool = False
    initial_model: str = "auto"


@dataclass(frozen=True)
class _Device:
    """The session's device: its spec, and the registered device's id and name if any."""

    spec: dict[str, Any]
    device_id: int | None = None
    name: str | None = None


def _check_subject(subject: m.Subject) -> None:
    """The session's formulas (HRmax, Harris-Benedict, Uth) accept the subject's stored
    values. The API stores only such subjects; one stored otherwise (in the database by
    hand) is refused by name until it is edited."""
    try:
        vo2_rest(subject.sex, subject.age, subject.mass_kg, subject.height_cm)
        if subject.hr_rest is not None:
            vo2_max(subject.age, subject.hr_rest)
    except InvalidInputError as exc:
        raise Invalid(
            f"subject {subject.id} cannot have a session until it is edited: {exc}"
        ) from exc


def _band(spec: NewSession) -> list[float] | None:
    """The session's band: None for the exercise's, else a narrowing of it."""
    if spec.band is None:
        return None
    lo, hi = exercise_spec(spec.exercise).band
    b_lo, b_hi = spec.band
    if not (lo <= b_lo < b_hi <= hi):
        raise Invalid(
            f"band must be a narrowing of the {spec.exercise} band [{lo}, {hi}] Hz "
            f"with lo < hi, got {list(spec.band)}"
        )
    return [b_lo, b_hi]


def _protocol(spec: NewSession) -> Protocol:
    """The protocol preset, or its phase table as given."""
    try:
        return get_protocol(spec.protocol, spec.phases, exercise=spec.exercise)
    except ProtocolError as exc:
        raise Invalid(str(exc)) from exc


def _start_models(db: Session, spec: NewSession) -> tuple[int | None, int | None]:
    """The ids of the personal models (HR, VO2) the session starts from, by
    ``initial_model``; Invalid when ``personal`` is asked and the subject has none."""
    if spec.initial_model == "thesis":
        return None, None
    ids: list[int | None] = []
    for kind in ("hr-arx", "vo2-hammerstein"):
        ids.append(
            db.scalar(
                sa.select(m.PersonalModel.id)
                .where(
                    m.PersonalModel.subject_id == spec.subject_id,
                    m.PersonalModel.exercise == spec.exercise,
                    m.PersonalModel.kind == kind,
                )
                .order_by(m.PersonalModel.id.desc())
                .limit(1)
            )
        )
    if spec.initial_model == "personal" and ids[0] is None:
        raise Invalid(
            f"initial_model is personal but subject {spec.subject_id} has no personal HR "
            f"model for {spec.exercise}: identify one from a recorded session first"
        )
    return ids[0], ids[1]


def _device(db: Session, me: m.Clinician, spec: NewSession) -> _Device:
    """The session's device: the registered one, the spec given, or a simulated subject;
    a spec its transport refuses, or an unregistered websocket device, is Invalid."""
    from cardiopace.devices.factory import make_device

    if spec.device_id is not None:
        dev = owned_device(db, me, spec.device_id)
        # the name is kept: the report names the device after it is deleted
        device = _Device({**(dev.config or {}), "kind": dev.kind}, dev.id, dev.name)
    else:
        device = _Device(dict(spec.device) if spec.device is not None else {"kind": "simulated"})
    config = device.spec
    if config["kind"] == "simulated":
        config.setdefault("subject", "S1")  # the thesis's first switch-model subject
        config.setdefault("exercise", spec.exercise)
        if spec.time_scale is not None:
            config["time_scale"] = spec.time_scale
    if config["kind"] == "websocket" and device.device_id is None:
        raise Invalid("a websocket device must be a registered device (device_id)")
    try:
        make_device(config)
    except (ValueError, TypeError) as exc:
        raise Invalid(f"device: {exc}") from exc
    if config["kind"] == "simulated" and config["exercise"] != spec.exercise:
        raise Invalid(
            f"device.exercise: the virtual subject exercises as the session does "
            f"({spec.exercise}), got {config['exercise']!r}"
        )
    return device


def _time_scale(spec: NewSession, device: dict[str, Any]) -> float:
    """The session clock's speed-up: the request's, else the device's, else 1."""
    time_scale = spec.time_scale or device.get("time_scale") or 1.0
    if not isinstance(time_scale, int | float) or not 0 < float(time_scale) <= 1000:
        raise Invalid("time_scale must satisfy 0 < time_scale <= 1000")
    return float(time_scale)


def _check_ceiling(subject: m.Subject, ceiling_bpm: float | None) -> None:
    """The clinician's HR ceiling lies within the guard rails (fractions of HRmax)."""
    if ceiling_bpm is None:
        return
    hmax = hr_max(subject.age)
    lo_f, hi_f = CEILING_GUARD_RAILS
    if not lo_f * hmax <= ceiling_bpm <= hi_f * hmax:
        raise Invalid(
            f"hr_ceiling_bpm must lie within {lo_f * 100:.0f}-{hi_f * 100:.0f} % of HRmax "
            f"({lo_f * hmax:.0f} to {hi_f * hmax:.0f} bpm at age {subject.age}), got "
            f"{ceiling_bpm}"
        )


def _check_targets(subject: m.Subject, protocol: Protocol, spec: NewSession) -> None:
    """Refuse targets the subject must not be steered to, saying which and why.

    - An HR target at or above the HR ceiling the session's supervisor will hold
      (:attr:`SafetyConfig.ceiling_bpm`: the clinician's ``hr_ceiling_bpm``, else
      :data:`CEILING_FRACTION` of HRmax): the controller would drive HR into the ceiling,
      whose SLOW DOWN then fights it, tick after tick.
    - A VO2 target at or above the subject's measured VO2max.
    """
    band = exercise_spec(spec.exercise).band
    ceiling = SafetyConfig(band, subject.age, spec.hr_ceiling_bpm).ceiling_bpm
    for phase in protocol.phases:
        target = phase.target_bpm
        if target is not None and target >= ceiling:
            where = (
                f"{CEILING_FRACTION:.0%} of HRmax at age {subject.age}"
                if spec.hr_ceiling_bpm is None
                else "the session's hr_ceiling_bpm"
            )
            raise Invalid(
                f"phase {phase.name!r} targets {target:g} bpm, at or above the HR ceiling of "
                f"{ceiling:.0f} bpm ({where}): lower the target, or set hr_ceiling_bpm (up "
                f"to {CEILING_GUARD_RAILS[1] * 100:.0f} % of HRmax)"
            )
        vo2 = phase.target_vo2
        if vo2 is not None and subject.vo2max is not None and vo2 >= subject.vo2max:
            raise Invalid(
                f"phase {phase.name!r} targets VO2 {vo2:g} ml/min/kg, at or above the "
                f"subject's measured VO2max of {subject.vo2max:g} ml/min/kg"
            )


def create_session(db: Session, me: m.Clinician, spec: NewSession) -> tuple[m.ExerciseSession, str]:
    """Create a session for one of the clinician's subjects (state ``created``).

    Returns
    -------
    row : ExerciseSession
        Committed, with a ``session.create`` audit row.
    share_token : str
        The subject screen's token (``cps_...``), shown this once.

    Raises
    ------
    NotFound
        No such subject, or registered device, of this clinician.
    Invalid
        A check above refused the request.
    """
    subject = owned_subject(db, me, spec.subject_id)
    _check_subject(subject)
    band = _band(spec)
    protocol = _protocol(spec)
    hr_model_id, vo2_model_id = _start_models(db, spec)
    device = _device(db, me, spec)
    time_scale = _time_scale(spec, device.spec)
    _check_ceiling(subject, spec.hr_ceiling_bpm)
    _check_targets(subject, protocol, spec)
    token, token_hash = new_share_token()
    row = m.ExerciseSession(
        subject_id=spec.subject_id,
        owner_id=me.id,
        device_id=device.device_id,
        exercise=spec.exercise,
        protocol=spec.protocol,
        controller=_MODE_CONTROLLERS.get(protocol.mode, spec.controller),
        params={
            "device": device.spec,
            "device_name": device.name,
            "phases": spec.phases,
            "initial_model": spec.initial_model,
            "hr_model_id": hr_model_id,
            "vo2_model_id": vo2_model_id,
            "band": band,
            "hr_ceiling_bpm": spec.hr_ceiling_bpm,
            "time_scale": time_scale,
            "loop_on_at_start": spec.loop_on_at_start,
        },
        share_token_hash=token_hash,
    )
    db.add(row)
    db.flush()
    audit(db, me, "session.create", "session", row.id, {"subject_id": spec.subject_id})
    db.commit()
    return row, token
