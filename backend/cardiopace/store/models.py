"""SQLAlchemy 2 models of everything the service stores.

The schema is created by the Alembic revisions in the top-level ``alembic/`` directory, never
by ``metadata.create_all`` in the service; ``tests/store`` checks that the migrations and these
models agree.

Conventions
-----------
- Every constraint and index is named through :data:`NAMING_CONVENTION`, so that migrations
  are deterministic and can drop or alter constraints on SQLite (batch mode) and PostgreSQL.
- Timestamps are timezone-aware UTC (:class:`UTCDateTime`); a naive datetime is refused.
- Sample times ``t`` are seconds since the session's start (float), the clock of the runtime.
- Units: heart rate in beats/min, R-R intervals in s, acceleration in m/s², respiration belt in
  arbitrary units, exercise rate in Hz, respiration rate in breaths/min, VO2 in ml/min/kg.
- Raw samples are stored as received (out-of-range values included: the safety rules decide
  what counts as missing), so the sample tables carry no range checks.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, ClassVar

import sqlalchemy as sa
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, validates

from cardiopace.science.cues import Cue

__all__ = [
    "ALARM_PRIORITIES",
    "CUES",
    "EXERCISES",
    "NAMING_CONVENTION",
    "SAMPLE_MODELS",
    "SESSION_STATES",
    "SEXES",
    "AccSample",
    "Alarm",
    "AuditLogEntry",
    "Base",
    "Clinician",
    "ControlLogEntry",
    "Device",
    "ErSample",
    "ExerciseSession",
    "HrSample",
    "Marker",
    "PersonalModel",
    "RespSample",
    "RrSample",
    "SampleMixin",
    "Subject",
    "UTCDateTime",
    "Vo2Measurement",
    "utcnow",
]

NAMING_CONVENTION: dict[str, str] = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}
"""Constraint names; a CHECK constraint gets a short ``name``, made ``ck_<table>_<name>``."""

SESSION_STATES = ("created", "running", "finished", "interrupted", "stopped")
"""States of a session; ``interrupted`` marks one found running after a server restart."""
EXERCISES = ("walking", "cycling", "rowing")
SEXES = ("male", "female")
ALARM_PRIORITIES = ("high", "medium", "low")
CUES = tuple(c.value for c in Cue)
"""Cue values of :class:`cardiopace.science.cues.Cue`; a new cue needs a migration."""

# SQLite only makes INTEGER PRIMARY KEY an alias of the rowid (auto-increment); BIGINT would not.
_BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def utcnow() -> dt.datetime:
    """The current time, timezone-aware UTC."""
    return dt.datetime.now(dt.UTC)


def _in(column: str, values: tuple[str, ...]) -> str:
    quoted = ", ".join(f"'{v}'" for v in values)
    return f"{column} IN ({quoted})"


class UTCDateTime(sa.TypeDecorator[dt.datetime]):
    """A timezone-aware UTC timestamp on every backend.

    PostgreSQL stores ``timestamptz``; SQLite has no time zones, so the value is stored as UTC
    without an offset and given back with ``tzinfo=UTC``. Naive datetimes are refused rather
    than guessed at.
    """

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError(f"timestamps must be timezone-aware, got naive {value.isoformat()}")
        value = value.astimezone(dt.UTC)
        if dialect.name == "sqlite":
            return value.replace(tzinfo=None)
        return value

    def process_result_value(self, value: Any, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        if not isinstance(value, dt.datetime):
            raise TypeError(f"expected a datetime from the database, got {type(value).__name__}")
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    """Declarative base of every model, carrying the naming convention."""

    metadata = sa.MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dt.datetime: UTCDateTime(),
        dict[str, Any]: sa.JSON(),
        list[Any]: sa.JSON(),
    }


class Clinician(Base):
    """A clinician account. Accounts are deactivated, not deleted (the audit log cites them)."""

    __tablename__ = "clinicians"
    __table_args__ = (
        sa.CheckConstraint("email = lower(email)", name="email_lowercase"),
        sa.CheckConstraint("length(email) >= 3", name="email_length"),
        sa.CheckConstraint("length(password_hash) > 0", name="password_hash_nonempty"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    email: Mapped[str] = mapped_column(sa.String(320), unique=True)
    password_hash: Mapped[str] = mapped_column(sa.String(255))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    active: Mapped[bool] = mapped_column(default=True, server_default=sa.true())

    subjects: Mapped[list[Subject]] = relationship(back_populates="owner")

    @validates("email")
    def _normalise_email(self, key: str, value: str) -> str:
        return value.strip().lower()


class RevokedToken(Base):
    """An access token signed out before it expired, by its hash: refused until it would
    have expired, then forgotten (:func:`cardiopace.services.auth.revoke_access_token`)."""

    __tablename__ = "revoked_tokens"
    __table_args__ = (sa.Index("ix_revoked_tokens_expires_at", "expires_at"),)

    token_hash: Mapped[str] = mapped_column(sa.String(64), primary_key=True)  # sha256 hex
    clinician_id: Mapped[int] = mapped_column(sa.ForeignKey("clinicians.id", ondelete="CASCADE"))
    expires_at: Mapped[dt.datetime]
    revoked_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Subject(Base):
    """An exerciser, owned by one clinician; resting values once measured."""

    __tablename__ = "subjects"
    __table_args__ = (
        sa.CheckConstraint("length(name) > 0", name="name_nonempty"),
        sa.CheckConstraint("age > 0 AND age <= 120", name="age_range"),
        sa.CheckConstraint(_in("sex", SEXES), name="sex"),
        sa.CheckConstraint("mass_kg > 0 AND mass_kg <= 500", name="mass_range"),
        sa.CheckConstraint("height_cm > 0 AND height_cm <= 300", name="height_range"),
        sa.CheckConstraint("hr_rest > 0 AND hr_rest < 250", name="hr_rest_range"),
        sa.CheckConstraint("resp_rest > 0 AND resp_rest < 100", name="resp_rest_range"),
        sa.CheckConstraint("vo2max > 0 AND vo2max < 150", name="vo2max_range"),
        sa.CheckConstraint("vo2rest > 0 AND vo2rest < 50", name="vo2rest_range"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    owner_id: Mapped[int] = mapped_column(
        sa.ForeignKey("clinicians.id", ondelete="RESTRICT"), index=True
    )
    name: Mapped[str] = mapped_column(sa.String(200))
    age: Mapped[int]
    sex: Mapped[str] = mapped_column(sa.String(8))
    mass_kg: Mapped[float]
    height_cm: Mapped[float]
    hr_rest: Mapped[float | None]  # beats/min, once measured
    resp_rest: Mapped[float | None]  # breaths/min, once measured
    vo2max: Mapped[float | None]  # ml/min/kg, measured
    vo2rest: Mapped[float | None]  # ml/min/kg, measured
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    owner: Mapped[Clinician] = relationship(back_populates="subjects")
    sessions: Mapped[list[ExerciseSession]] = relationship(back_populates="subject")


class Device(Base):
    """A sensor or machine a clinician registered; ``token_hash`` authenticates its ingest."""

    __tablename__ = "devices"
    __table_args__ = (
        sa.CheckConstraint("length(kind) > 0", name="kind_nonempty"),
        sa.CheckConstraint("length(name) > 0", name="name_nonempty"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    owner_id: Mapped[int] = mapped_column(
        sa.ForeignKey("clinicians.id", ondelete="RESTRICT"), index=True
    )
    kind: Mapped[str] = mapped_column(sa.String(32))  # transport, e.g. simulated, serial
    name: Mapped[str] = mapped_column(sa.String(200))
    token_hash: Mapped[str | None] = mapped_column(sa.String(255), unique=True)
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)  # transport parameters
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ExerciseSession(Base):
    """One recorded exercise session (table ``sessions``).

    A new session is advisory (``loop_on`` false: cues go to the clinician only) until the
    clinician switches the loop on.
    """

    __tablename__ = "sessions"
    __table_args__ = (
        sa.CheckConstraint(_in("state", SESSION_STATES), name="state"),
        sa.CheckConstraint(_in("exercise", EXERCISES), name="exercise"),
        sa.CheckConstraint("length(protocol) > 0", name="protocol_nonempty"),
        sa.CheckConstraint("length(controller) > 0", name="controller_nonempty"),
        sa.CheckConstraint("hr_rest > 0 AND hr_rest < 250", name="hr_rest_range"),
        sa.CheckConstraint("resp_rest > 0 AND resp_rest < 100", name="resp_rest_range"),
        sa.CheckConstraint(
            "started_at IS NULL OR ended_at IS NULL OR ended_at >= started_at",
            name="ended_after_started",
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(
        sa.ForeignKey("subjects.id", ondelete="RESTRICT"), index=True
    )
    owner_id: Mapped[int] = mapped_column(
        sa.ForeignKey("clinicians.id", ondelete="RESTRICT"), index=True
    )
    device_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("devices.id", ondelete="SET NULL"), index=True
    )
    exercise: Mapped[str] = mapped_column(sa.String(16))
    protocol: Mapped[str] = mapped_column(sa.String(64))
    controller: Mapped[str] = mapped_column(sa.String(64))
    # Session options the runtime needs again after a restart: device spec, HR ceiling, ...
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    state: Mapped[str] = mapped_column(
        sa.String(16), default="created", server_default="created", index=True
    )
    phase: Mapped[str | None] = mapped_column(sa.String(32))
    share_token_hash: Mapped[str | None] = mapped_column(sa.String(255), unique=True)
    loop_on: Mapped[bool] = mapped_column(default=False, server_default=sa.false())
    hr_rest: Mapped[float | None]  # beats/min, measured in the rest phase
    resp_rest: Mapped[float | None]  # breaths/min, measured in the rest phase
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None]
    ended_at: Mapped[dt.datetime | None]

    subject: Mapped[Subject] = relationship(back_populates="sessions")
    owner: Mapped[Clinician] = relationship()


class SampleMixin:
    """Columns shared by the raw sample tables: id, session, time, plus the index on both."""

    # sort_order puts these columns first, before the value columns of each table.
    id: Mapped[int] = mapped_column(_BigId, primary_key=True, sort_order=-3)
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("sessions.id", ondelete="CASCADE"), sort_order=-2
    )
    t: Mapped[float] = mapped_column(sort_order=-1)  # s since the session start

    @classmethod
    def _sample_index(cls, table: str) -> sa.Index:
        return sa.Index(f"ix_{table}_session_id_t", "session_id", "t")


class HrSample(SampleMixin, Base):
    """Heart rate as reported by the sensor."""

    __tablename__ = "hr_samples"
    __table_args__ = (SampleMixin._sample_index(__tablename__),)

    bpm: Mapped[float]  # beats/min


class RrSample(SampleMixin, Base):
    """One R-R interval."""

    __tablename__ = "rr_samples"
    __table_args__ = (SampleMixin._sample_index(__tablename__),)

    rr_s: Mapped[float]  # s


class AccSample(SampleMixin, Base):
    """One accelerometer sample (50 Hz)."""

    __tablename__ = "acc_samples"
    __table_args__ = (SampleMixin._sample_index(__tablename__),)

    ax: Mapped[float]  # m/s²
    ay: Mapped[float]  # m/s²
    az: Mapped[float]  # m/s²


class RespSample(SampleMixin, Base):
    """One respiratory belt sample."""

    __tablename__ = "resp_samples"
    __table_args__ = (SampleMixin._sample_index(__tablename__),)

    value: Mapped[float]  # belt signal, arbitrary units


class ErSample(SampleMixin, Base):
    """One exercise-rate estimate ER_est."""

    __tablename__ = "er_samples"
    __table_args__ = (SampleMixin._sample_index(__tablename__),)

    er_hz: Mapped[float]  # Hz


SAMPLE_MODELS: dict[str, type[Base]] = {
    "hr": HrSample,
    "rr": RrSample,
    "acc": AccSample,
    "resp": RespSample,
    "er": ErSample,
}
"""The raw sample models by stream name."""


class ControlLogEntry(Base):
    """One row of the 10-s control log (table ``control_log``).

    ``theta`` holds the ARX parameters (a1, a2, b1, b2) of the RLS estimate and ``p11..p44``
    the diagonal of its covariance; ``controller_num``, ``controller_den`` and ``gamma`` are
    set only on ticks where the controller was redesigned. Values may be missing (NULL) on a
    tick with missing data.
    """

    __tablename__ = "control_log"
    __table_args__ = (
        sa.UniqueConstraint("session_id", "tick"),
        sa.CheckConstraint("tick >= 0", name="tick_nonnegative"),
        sa.CheckConstraint(_in("cue", CUES), name="cue"),
        sa.CheckConstraint("gamma > 0", name="gamma_positive"),
    )

    id: Mapped[int] = mapped_column(_BigId, primary_key=True)
    session_id: Mapped[int] = mapped_column(sa.ForeignKey("sessions.id", ondelete="CASCADE"))
    tick: Mapped[int]
    t: Mapped[float]  # s since the session start
    hr: Mapped[float | None]  # beats/min
    d_hr: Mapped[float | None]  # beats/min, HR - HR_rest
    hr_target: Mapped[float | None]  # beats/min
    er_target: Mapped[float | None]  # Hz
    er_est: Mapped[float | None]  # Hz
    a1: Mapped[float | None]
    a2: Mapped[float | None]
    b1: Mapped[float | None]
    b2: Mapped[float | None]
    p11: Mapped[float | None]
    p22: Mapped[float | None]
    p33: Mapped[float | None]
    p44: Mapped[float | None]
    controller_num: Mapped[list[Any] | None]
    controller_den: Mapped[list[Any] | None]
    gamma: Mapped[float | None]
    cue: Mapped[str | None] = mapped_column(sa.String(16))
    vo2_est: Mapped[float | None]  # ml/min/kg
    vo2_target: Mapped[float | None]  # ml/min/kg, in a VO2 protocol
    prbs_bit: Mapped[int | None]  # 0 or 1, in a PRBS identification protocol
    phase: Mapped[str | None] = mapped_column(sa.String(32))
    resp_rate: Mapped[float | None]  # breaths/min
    delivered: Mapped[bool | None]  # cue shown to the subject (loop on), not advisory only
    # the cue went out at all, as a command or advisory (false: held back; NULL: before
    # revision 0004, when every logged cue went out)
    sent: Mapped[bool | None]
    reason: Mapped[str | None] = mapped_column(sa.String(16))  # which safety rule chose it


class Alarm(Base):
    """An alarm raised during a session; acknowledged by a clinician."""

    __tablename__ = "alarms"
    __table_args__ = (
        sa.Index("ix_alarms_session_id_t", "session_id", "t"),
        sa.CheckConstraint(_in("priority", ALARM_PRIORITIES), name="priority"),
        sa.CheckConstraint("length(kind) > 0", name="kind_nonempty"),
        sa.CheckConstraint(
            "(acknowledged_by IS NULL) = (acknowledged_at IS NULL)", name="acknowledged_both"
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(sa.ForeignKey("sessions.id", ondelete="CASCADE"))
    t: Mapped[float]  # s since the session start
    priority: Mapped[str] = mapped_column(sa.String(8))
    kind: Mapped[str] = mapped_column(sa.String(64))
    message: Mapped[str] = mapped_column(sa.Text)
    acknowledged_by: Mapped[int | None] = mapped_column(
        sa.ForeignKey("clinicians.id", ondelete="RESTRICT")
    )
    acknowledged_at: Mapped[dt.datetime | None]
    cleared_t: Mapped[float | None]  # s since the session start, when the condition ended


class Marker(Base):
    """A note placed on a session's timeline."""

    __tablename__ = "markers"
    __table_args__ = (sa.Index("ix_markers_session_id_t", "session_id", "t"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(sa.ForeignKey("sessions.id", ondelete="CASCADE"))
    t: Mapped[float]  # s since the session start
    note: Mapped[str] = mapped_column(sa.Text)
    author: Mapped[str] = mapped_column(sa.String(320))  # who, e.g. clinician:3

    @classmethod
    def timeline(cls, session_id: int) -> sa.Select[Marker]:
        """The session's markers in time order (ties by id): the query of every view."""
        return sa.select(cls).where(cls.session_id == session_id).order_by(cls.t, cls.id)


class AuditLogEntry(Base):
    """Who did or read what, when (table ``audit_log``). Rows are never updated."""

    __tablename__ = "audit_log"
    __table_args__ = (
        sa.Index("ix_audit_log_object_type_object_id", "object_type", "object_id"),
        sa.CheckConstraint("length(who) > 0", name="who_nonempty"),
        sa.CheckConstraint("length(action) > 0", name="action_nonempty"),
    )

    id: Mapped[int] = mapped_column(_BigId, primary_key=True)
    who: Mapped[str] = mapped_column(sa.String(320))  # e.g. clinician:3, system
    clinician_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("clinicians.id", ondelete="SET NULL"), index=True
    )
    action: Mapped[str] = mapped_column(sa.String(64))
    object_type: Mapped[str | None] = mapped_column(sa.String(32))
    object_id: Mapped[str | None] = mapped_column(sa.String(64))
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    detail: Mapped[dict[str, Any] | None]


class Vo2Measurement(Base):
    """One breath of a gas analyser's breath-by-breath VO2, attached to a session.

    ``t`` is on the session's clock (the import's time offset applied); the 10-s averages
    the reports show are computed from these rows, so nothing of the file is lost.
    """

    __tablename__ = "vo2_measurements"
    __table_args__ = (sa.CheckConstraint("vo2 >= 0", name="vo2_nonnegative"),)

    id: Mapped[int] = mapped_column(_BigId, primary_key=True)
    session_id: Mapped[int] = mapped_column(
        sa.ForeignKey("sessions.id", ondelete="CASCADE"), index=True
    )
    t: Mapped[float]  # s since the session start
    vo2: Mapped[float]  # ml/min/kg


class PersonalModel(Base):
    """A model identified from a subject's recorded session (``cardiopace identify``).

    ``kind`` is ``hr-arx`` (the ARX HR model: the next session's RLS and first H∞ design may
    start from it) or ``vo2-hammerstein`` (the VO2 estimator's model). ``params`` holds the
    model as the science core serialises it, ``fit`` its fit figures.
    """

    __tablename__ = "personal_models"
    __table_args__ = (
        sa.CheckConstraint(_in("kind", ("hr-arx", "vo2-hammerstein")), name="kind"),
        sa.CheckConstraint(_in("exercise", EXERCISES), name="exercise"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(
        sa.ForeignKey("subjects.id", ondelete="CASCADE"), index=True
    )
    source_session_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("sessions.id", ondelete="SET NULL")
    )
    kind: Mapped[str] = mapped_column(sa.String(32))
    exercise: Mapped[str] = mapped_column(sa.String(16))
    params: Mapped[dict[str, Any]]
    fit: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
