"""Engine pragmas, integrity constraints, timestamps and the raw-sample batch writer."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from sqlalchemy import Engine, event
from sqlalchemy.exc import IntegrityError, StatementError
from sqlalchemy.orm import Session

from cardiopace.store.db import check_integrity, insert_samples, make_engine, upgrade_to_head
from cardiopace.store.models import (
    AccSample,
    Alarm,
    Clinician,
    ControlLogEntry,
    ExerciseSession,
    HrSample,
)


def test_pragmas_on_every_connection(sqlite_url: str) -> None:
    upgrade_to_head(sqlite_url)
    engine = make_engine(sqlite_url)
    for _ in range(2):
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        engine.dispose()  # the next connect is a new DBAPI connection


def test_make_engine_creates_the_directory(tmp_path: Path) -> None:
    db = tmp_path / "a" / "b" / "x.db"
    engine = make_engine(f"sqlite:///{db}")
    with engine.connect() as conn:
        conn.exec_driver_sql("CREATE TABLE t (x)")
    engine.dispose()
    assert db.is_file()


def test_foreign_keys_enforced(session: Session, exercise_session: ExerciseSession) -> None:
    session.add(
        ExerciseSession(
            subject_id=9999,
            owner_id=exercise_session.owner_id,
            exercise="cycling",
            protocol="hr-thesis",
            controller="pi",
        )
    )
    # SQLite: "FOREIGN KEY constraint failed"; PostgreSQL: "violates foreign key constraint"
    with pytest.raises(IntegrityError, match=r"(?i)foreign key"):
        session.commit()


def test_clinician_email_unique_and_normalised(
    session: Session, exercise_session: ExerciseSession
) -> None:
    assert exercise_session.owner.email == "dr.who@example.org"
    session.add(Clinician(email="dr.who@example.org ", password_hash="x"))
    with pytest.raises(IntegrityError, match=r"(?i)unique"):
        session.commit()


def test_session_state_check(session: Session, exercise_session: ExerciseSession) -> None:
    assert exercise_session.state == "created"
    assert exercise_session.loop_on is False
    exercise_session.state = "paused"
    with pytest.raises(IntegrityError, match="ck_sessions_state"):
        session.commit()


@pytest.mark.parametrize(
    ("model", "values", "check"),
    [
        (Alarm, {"t": 1.0, "priority": "urgent", "kind": "hr", "message": "m"}, "priority"),
        (ControlLogEntry, {"tick": 0, "t": 0.0, "cue": "faster"}, "cue"),
        (ControlLogEntry, {"tick": -1, "t": 0.0}, "tick_nonnegative"),
    ],
)
def test_other_checks(
    session: Session,
    exercise_session: ExerciseSession,
    model: Any,
    values: dict[str, Any],
    check: str,
) -> None:
    session.add(model(session_id=exercise_session.id, **values))
    with pytest.raises(IntegrityError, match=f"ck_{model.__tablename__}_{check}"):
        session.commit()


def test_timestamps_are_aware_utc(session: Session, exercise_session: ExerciseSession) -> None:
    start = dt.datetime(2025, 3, 1, 10, 0, tzinfo=dt.timezone(dt.timedelta(hours=2)))
    exercise_session.started_at = start
    session.commit()
    session.expire_all()
    got = session.get(ExerciseSession, exercise_session.id)
    assert got is not None and got.started_at is not None
    assert got.started_at.tzinfo is dt.UTC
    assert got.started_at == start
    assert got.created_at.tzinfo is dt.UTC


def test_naive_timestamp_refused(session: Session, exercise_session: ExerciseSession) -> None:
    exercise_session.started_at = dt.datetime(2025, 3, 1, 10, 0)
    with pytest.raises(StatementError, match="timezone-aware"):
        session.commit()


def test_insert_samples_one_executemany(
    engine: Engine, session: Session, exercise_session: ExerciseSession
) -> None:
    n = 500
    rows = [
        {"session_id": exercise_session.id, "t": i * 0.02, "ax": 0.1 * i, "ay": 0.0, "az": 1.0}
        for i in range(n)
    ]
    inserts: list[bool] = []

    @event.listens_for(engine, "before_cursor_execute")
    def _count(conn: Any, cursor: Any, statement: str, params: Any, ctx: Any, many: bool) -> None:
        if statement.lstrip().upper().startswith("INSERT"):
            inserts.append(many)

    assert insert_samples(session, AccSample, rows) == n
    session.commit()
    event.remove(engine, "before_cursor_execute", _count)
    assert inserts == [True]

    got = session.execute(
        sa.select(AccSample.t, AccSample.ax)
        .where(AccSample.session_id == exercise_session.id)
        .order_by(AccSample.t, AccSample.id)
    ).all()
    assert len(got) == n
    assert [(t, ax) for t, ax in got] == [(r["t"], r["ax"]) for r in rows]


def test_insert_samples_by_stream_name(session: Session, exercise_session: ExerciseSession) -> None:
    rows = [{"session_id": exercise_session.id, "t": float(i), "bpm": 60.0 + i} for i in range(5)]
    assert insert_samples(session, "hr", rows) == 5
    assert insert_samples(session, HrSample.__table__, []) == 0  # type: ignore[arg-type]
    session.commit()
    bpm = session.scalars(sa.select(HrSample.bpm).order_by(HrSample.t)).all()
    assert bpm == [60.0, 61.0, 62.0, 63.0, 64.0]


def test_insert_samples_rejects_other_tables(session: Session) -> None:
    with pytest.raises(ValueError, match="sample streams"):
        insert_samples(session, Clinician, [{"email": "a@b.c"}])
    with pytest.raises(ValueError, match="sample streams"):
        insert_samples(session, "clinicians", [])


def test_samples_cascade_with_their_session(
    session: Session, exercise_session: ExerciseSession
) -> None:
    insert_samples(session, "rr", [{"session_id": exercise_session.id, "t": 0.0, "rr_s": 0.8}])
    session.commit()
    session.delete(exercise_session)
    session.commit()
    assert session.scalar(sa.select(sa.func.count()).select_from(sa.table("rr_samples"))) == 0


def test_check_integrity_finds_a_dangling_foreign_key(db_url: str) -> None:
    upgrade_to_head(db_url)
    engine = make_engine(db_url, foreign_keys=False)
    try:
        assert check_integrity(engine) == []
        with engine.begin() as conn:
            if engine.dialect.name == "postgresql":
                # the superuser's way round the foreign-key triggers, as a bad restore would do
                conn.exec_driver_sql("SET session_replication_role = replica")
            conn.execute(
                sa.insert(HrSample.__table__), [{"session_id": 4242, "t": 1.0, "bpm": 70.0}]
            )
        problems = check_integrity(engine)
        assert any("hr_samples" in p and "dangling" in p for p in problems), problems
    finally:
        engine.dispose()
