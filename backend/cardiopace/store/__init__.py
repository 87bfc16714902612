"""Persistence: SQLAlchemy 2 models (:mod:`.models`) and the engine, migrations and batch
writer (:mod:`.db`). Migrations live in the top-level ``alembic/`` directory."""

from cardiopace.store.db import (
    StoreError,
    find_alembic_dir,
    insert_samples,
    make_engine,
    make_sessionmaker,
    upgrade_to_head,
)

__all__ = [
    "StoreError",
    "find_alembic_dir",
    "insert_samples",
    "make_engine",
    "make_sessionmaker",
    "upgrade_to_head",
]
