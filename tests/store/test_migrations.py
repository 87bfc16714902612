"""Alembic migrations: round trips on a real file, agreement with the models, the lookup."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from cardiopace.store.db import (
    ALEMBIC_DIR_ENV,
    StoreError,
    alembic_config,
    find_alembic_dir,
    make_engine,
    upgrade_to_head,
)
from cardiopace.store.models import Base

REPO = Path(__file__).resolve().parents[2]
ALEMBIC = Path(sys.executable).parent / "alembic"


def _tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(sa.inspect(engine).get_table_names())
    finally:
        engine.dispose()


def _revision(url: str) -> str | None:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()


EXPECTED_TABLES = {t.name for t in Base.metadata.sorted_tables} | {"alembic_version"}


def test_programmatic_upgrade_downgrade_upgrade(db_url: str) -> None:
    upgrade_to_head(db_url)
    assert _tables(db_url) == EXPECTED_TABLES
    assert _revision(db_url) == "0005"
    command.downgrade(alembic_config(db_url), "base")
    assert _tables(db_url) == {"alembic_version"}
    assert _revision(db_url) is None
    upgrade_to_head(db_url)
    upgrade_to_head(db_url)  # idempotent at head
    assert _tables(db_url) == EXPECTED_TABLES


def test_command_line_upgrade_downgrade_upgrade(tmp_path: Path) -> None:
    db = tmp_path / "cli" / "cardiopace.db"
    url = f"sqlite:///{db}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("CARDIOPACE_")}
    for args, tables in (
        (["upgrade", "head"], EXPECTED_TABLES),
        (["downgrade", "base"], {"alembic_version"}),
        (["upgrade", "head"], EXPECTED_TABLES),
    ):
        proc = subprocess.run(
            [str(ALEMBIC), "-c", "alembic/alembic.ini", "-x", f"url={url}", *args],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr
        assert db.is_file()
        assert _tables(url) == tables


def test_migration_matches_models(db_url: str) -> None:
    upgrade_to_head(db_url)
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, Base.metadata) == []
            # autogenerate does not compare CHECK constraints: compare their names here.
            inspector = sa.inspect(conn)
            for table in Base.metadata.sorted_tables:
                want = {c.name for c in table.constraints if isinstance(c, sa.CheckConstraint)}
                got = {c["name"] for c in inspector.get_check_constraints(table.name)}
                assert got == want, table.name
    finally:
        engine.dispose()


def test_constraint_names_follow_the_convention() -> None:
    for table in Base.metadata.sorted_tables:
        for constraint in table.constraints:
            name = str(constraint.name)
            assert name.split("_")[0] in ("pk", "fk", "uq", "ck"), name
            assert len(name) <= 63, name  # PostgreSQL's identifier limit
        for index in table.indexes:
            assert str(index.name).startswith(f"ix_{table.name}_")


def test_alembic_dir_found_from_the_checkout() -> None:
    assert find_alembic_dir() == REPO / "alembic"


def test_alembic_dir_override(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert find_alembic_dir(REPO / "alembic") == REPO / "alembic"
    monkeypatch.setenv(ALEMBIC_DIR_ENV, str(tmp_path))
    with pytest.raises(StoreError, match=ALEMBIC_DIR_ENV):
        find_alembic_dir()
    monkeypatch.setenv(ALEMBIC_DIR_ENV, str(REPO / "alembic"))
    assert find_alembic_dir() == REPO / "alembic"


def test_alembic_dir_found_through_direct_url(monkeypatch: pytest.MonkeyPatch) -> None:
    """An install whose modules are not in the checkout finds it through direct_url.json."""
    from cardiopace.store import db

    root = db._direct_url_dir()
    if root is None or root.resolve() != REPO:
        pytest.skip("cardiopace is not installed from this checkout")
    monkeypatch.setattr(db, "__file__", "/nonexistent/site-packages/cardiopace/store/db.py")
    assert find_alembic_dir() == REPO / "alembic"
