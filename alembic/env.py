"""Alembic environment of cardiopace: the models' metadata, SQLite batch mode, the URL.

The URL is, in order: ``config.attributes["url"]`` (set by
:func:`cardiopace.store.db.upgrade_to_head`), ``-x url=...`` on the command line,
``CARDIOPACE_DATABASE_URL``, and the default of :class:`cardiopace.settings.Settings`.

On SQLite, migrations run with foreign keys off (batch mode copies and drops tables, which
foreign keys would block or cascade through) and end with ``PRAGMA foreign_key_check``.
"""

from __future__ import annotations

import os
from logging.config import fileConfig

from alembic import context
from sqlalchemy import pool

from cardiopace.store.db import make_engine
from cardiopace.store.models import Base

config = context.config

if config.config_file_name is not None and config.attributes.get("configure_logger", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)

target_metadata = Base.metadata


def _database_url() -> str:
    url = config.attributes.get("url")
    if url:
        return str(url)
    url = context.get_x_argument(as_dictionary=True).get("url")
    if url:
        return str(url)
    url = os.environ.get("CARDIOPACE_DATABASE_URL", "").strip()
    if url:
        return url
    from cardiopace.settings import Settings

    return Settings().database_url


def run_migrations_offline() -> None:
    """Emit the SQL to stdout (``alembic upgrade head --sql``)."""
    url = _database_url()
    context.configure(
        url=url,
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
        render_as_batch=url.startswith("sqlite"),
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Run the migrations on a connection of their own."""
    engine = make_engine(_database_url(), foreign_keys=False, poolclass=pool.NullPool)
    sqlite = engine.dialect.name == "sqlite"
    try:
        with engine.connect() as connection:
            context.configure(
                connection=connection,
                target_metadata=target_metadata,
                render_as_batch=sqlite,
                compare_type=True,
            )
            with context.begin_transaction():
                context.run_migrations()
            if sqlite:
                broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                connection.commit()
                if broken:
                    raise RuntimeError(f"foreign keys broken by the migration: {broken[:10]}")
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
