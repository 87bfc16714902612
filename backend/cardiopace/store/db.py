"""Engines, sessions, migrations and the raw-sample batch writer.

SQLite (the default) is opened in WAL mode with ``synchronous=FULL`` and foreign keys on, set
on every new connection: WAL lets the live view read while the runtime writes, and FULL makes
a committed transaction survive a power cut or a ``kill -9``, so a sample the runtime
acknowledged after its commit is never lost. PostgreSQL needs none of this and gets none.

Finding the migrations
----------------------
The Alembic scripts live in the top-level ``alembic/`` directory of the repository, outside
the package. :func:`find_alembic_dir` looks, in order, at

1. the ``alembic_dir`` argument;
2. the environment variable ``CARDIOPACE_ALEMBIC_DIR``;
3. the parents of this file: in a checkout (and in an editable install, whose modules are
   the checkout's files) ``backend/cardiopace/store/db.py`` is three levels below the
   repository root;
4. the local directory recorded by pip in the distribution's ``direct_url.json`` (PEP 610),
   for an install made from a checkout that still exists.

A directory counts only if it holds ``alembic.ini``, ``env.py`` and ``versions/`` (the
``alembic`` library itself, next to an installed package in ``site-packages``, does not).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from sqlalchemy import event
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.orm import Session, sessionmaker

from cardiopace.store.models import SAMPLE_MODELS, Base

__all__ = [
    "ALEMBIC_DIR_ENV",
    "StoreError",
    "alembic_config",
    "check_integrity",
    "find_alembic_dir",
    "insert_samples",
    "make_engine",
    "make_sessionmaker",
    "upgrade_to_head",
]

_log = logging.getLogger(__name__)

ALEMBIC_DIR_ENV = "CARDIOPACE_ALEMBIC_DIR"
"""Environment variable naming the Alembic directory, overriding the search."""

_DIST_NAME = "cardiopace"


class StoreError(RuntimeError):
    """The database or its migrations cannot be set up."""


def _sqlite_file(url: URL) -> Path | None:
    """The file of a SQLite URL, or None for an in-memory or URI-form database."""
    if url.get_backend_name() != "sqlite":
        return None
    database = url.database
    if not database or database == ":memory:" or url.query.get("uri") in ("true", "1"):
        return None
    if database.startswith("file:"):
        return None
    return Path(database)


def _set_sqlite_pragmas(foreign_keys: bool) -> Any:
    def on_connect(dbapi_connection: Any, _record: Any) -> None:
        # pysqlite opens no transaction for a PRAGMA, so these take effect: journal_mode
        # and foreign_keys are ignored inside a transaction.
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute("PRAGMA journal_mode=WAL")
            mode = str(cursor.fetchone()[0]).lower()
            if mode not in ("wal", "memory"):
                _log.warning("SQLite refused WAL mode (journal_mode=%s)", mode)
            cursor.execute("PRAGMA synchronous=FULL")
            cursor.execute(f"PRAGMA foreign_keys={'ON' if foreign_keys else 'OFF'}")
        finally:
            cursor.close()

    return on_connect


def make_engine(
    url: str | URL, *, foreign_keys: bool = True, must_exist: bool = False, **kwargs: Any
) -> Engine:
    """An engine for ``url``; for SQLite, WAL mode, ``synchronous=FULL`` and foreign keys.

    A SQLite file that does not exist yet is created readable by its owner only (0600: it
    holds health data and password hashes); SQLite gives its WAL and shared-memory files
    the same mode.

    Parameters
    ----------
    url : str or sqlalchemy.engine.URL
        SQLAlchemy URL, e.g. ``sqlite:////srv/cardiopace/cardiopace.db``. The parent
        directory of a SQLite file is created if missing.
    foreign_keys : bool
        SQLite only: enforce foreign keys on every connection (default). Migrations turn
        them off, as Alembic's batch mode (copy, drop, rename a table) requires.
    must_exist : bool
        SQLite only: refuse a file that does not exist (a command that reads a service's
        data, given a mistyped data directory, must not create an empty database there).
    **kwargs
        Passed to :func:`sqlalchemy.create_engine`.

    Raises
    ------
    StoreError
        If the URL does not parse or the SQLite file's directory cannot be created.
    """
    try:
        parsed = make_url(url)
    except sa.exc.ArgumentError as exc:
        raise StoreError(f"database url is not a SQLAlchemy URL: {exc}") from exc
    path = _sqlite_file(parsed)
    if path is not None:
        full = path.expanduser().absolute()
        if must_exist and not full.is_file():
            raise StoreError(f"no database at {full} (is the data directory right?)")
        try:
            full.parent.mkdir(parents=True, exist_ok=True)
            if not full.exists():
                os.close(os.open(full, os.O_CREAT | os.O_WRONLY, 0o600))
        except OSError as exc:
            raise StoreError(f"cannot create the database file {path}: {exc}") from exc
    engine = sa.create_engine(parsed, **kwargs)
    if parsed.get_backend_name() == "sqlite":
        event.listen(engine, "connect", _set_sqlite_pragmas(foreign_keys))
    return engine


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """A session factory bound to ``engine``; objects stay readable after commit."""
    return sessionmaker(bind=engine, expire_on_commit=False)


def _is_alembic_dir(path: Path) -> bool:
    return (
        (path / "alembic.ini").is_file()
        and (path / "env.py").is_file()
        and (path / "versions").is_dir()
    )


def _direct_url_dir() -> Path | None:
    # Several metadata directories may match (a stale backend/cardiopace.egg-info on sys.path
    # beside the installed dist-info): take the first that records where it came from.
    for dist in metadata.distributions(name=_DIST_NAME):
        text = dist.read_text("direct_url.json")
        if not text:
            continue
        try:
            url = str(json.loads(text).get("url", ""))
        except (json.JSONDecodeError, AttributeError):
            continue
        parts = urlsplit(url)
        if parts.scheme == "file":
            return Path(unquote(parts.path))
    return None


def find_alembic_dir(alembic_dir: str | os.PathLike[str] | None = None) -> Path:
    """The directory of the Alembic scripts (see the module docstring for the search order).

    Raises
    ------
    StoreError
        If no candidate holds ``alembic.ini``, ``env.py`` and ``versions/``; the message lists
        the places looked at.
    """
    if alembic_dir is not None:
        candidates = [Path(alembic_dir)]
    elif os.environ.get(ALEMBIC_DIR_ENV):
        candidates = [Path(os.environ[ALEMBIC_DIR_ENV])]
    else:
        here = Path(__file__).resolve()
        candidates = [parent / "alembic" for parent in here.parents]
        root = _direct_url_dir()
        if root is not None:
            candidates.append(root / "alembic")
    for candidate in candidates:
        if _is_alembic_dir(candidate):
            return candidate.resolve()
    looked = ", ".join(str(c) for c in candidates)
    raise StoreError(
        "cannot find the Alembic directory (alembic.ini, env.py, versions/); looked at "
        f"{looked}; set {ALEMBIC_DIR_ENV} to the repository's alembic/ directory"
    )


def alembic_config(url: str | URL, *, alembic_dir: str | os.PathLike[str] | None = None) -> Config:
    """An :class:`alembic.config.Config` for ``url`` that leaves the caller's logging alone."""
    directory = find_alembic_dir(alembic_dir)
    config = Config(str(directory / "alembic.ini"))
    config.set_main_option("script_location", str(directory).replace("%", "%%"))
    rendered = url.render_as_string(hide_password=False) if isinstance(url, URL) else str(url)
    config.attributes["url"] = rendered
    config.attributes["configure_logger"] = False
    return config


def upgrade_to_head(url: str | URL, *, alembic_dir: str | os.PathLike[str] | None = None) -> None:
    """Migrate the database at ``url`` to the newest revision (creating a new SQLite file).

    ``cardiopace serve`` calls this before it listens. Safe to call on an up-to-date database.

    Raises
    ------
    StoreError
        If the Alembic directory cannot be found.
    """
    command.upgrade(alembic_config(url, alembic_dir=alembic_dir), "head")


def _sample_table(table: str | type[Base] | sa.Table) -> sa.Table:
    names = {model.__tablename__: key for key, model in SAMPLE_MODELS.items()}
    if isinstance(table, str):
        name = SAMPLE_MODELS[table].__tablename__ if table in SAMPLE_MODELS else table
    elif isinstance(table, sa.Table):
        name = table.name
    else:
        name = str(getattr(table, "__tablename__", ""))
    if name not in names:
        raise ValueError(
            f"table must be one of the sample streams {sorted(SAMPLE_MODELS)} or tables "
            f"{sorted(names)}, got {table!r}"
        )
    return Base.metadata.tables[name]


def insert_samples(
    session: Session,
    table: str | type[Base] | sa.Table,
    rows: Sequence[Mapping[str, Any]],
) -> int:
    """Insert a batch of raw samples with one executemany (a Core ``INSERT``).

    The runtime calls this about every 0.5 s per stream. It does not commit: the caller
    commits, and a sample counts as acknowledged once that commit has returned
    (``synchronous=FULL`` makes it durable then).

    Parameters
    ----------
    session : sqlalchemy.orm.Session
        The session whose transaction receives the rows.
    table : str, model class or Table
        A stream name (``"hr"``, ``"rr"``, ``"acc"``, ``"resp"``, ``"er"``), a sample model
        such as :class:`~cardiopace.store.models.HrSample`, or its table.
    rows : sequence of mappings
        Column values, each with ``session_id`` and ``t`` (s) and the table's value columns
        (``bpm``; ``rr_s``; ``ax``, ``ay``, ``az``; ``value``; ``er_hz``).

    Returns
    -------
    int
        The number of rows inserted (0 for an empty batch, which touches nothing).

    Raises
    ------
    ValueError
        If ``table`` is not a sample table.
    """
    target = _sample_table(table)
    if not rows:
        return 0
    batch = [dict(row) for row in rows]
    session.execute(sa.insert(target), batch)
    return len(batch)


def _orphans(conn: sa.Connection) -> list[str]:
    """Rows whose foreign key names no row, for every foreign key of the models."""
    problems: list[str] = []
    for table in Base.metadata.sorted_tables:
        for fk in table.foreign_key_constraints:
            cols = list(fk.columns)
            ref = fk.referred_table
            ref_cols = [e.column for e in fk.elements]
            child = table.alias("child")
            parent = ref.alias("parent")
            on = sa.and_(
                *(child.c[c.name] == parent.c[r.name] for c, r in zip(cols, ref_cols, strict=True))
            )
            stmt = (
                sa.select(sa.func.count())
                .select_from(child.outerjoin(parent, on))
                .where(
                    sa.and_(*(child.c[c.name].is_not(None) for c in cols)),
                    parent.c[ref_cols[0].name].is_(None),
                )
            )
            n = int(conn.execute(stmt).scalar_one())
            if n:
                problems.append(f"{table.name}: {n} row(s) with a dangling {fk.name or 'fk'}")
    return problems


def check_integrity(engine: Engine) -> list[str]:
    """Check the database's physical and referential integrity; the problems found.

    - SQLite: ``PRAGMA integrity_check`` (pages, indexes, constraints) and
      ``PRAGMA foreign_key_check``;
    - PostgreSQL: every B-tree index of the public schema with ``amcheck``'s
      ``bt_index_check`` (the extension is created if missing, which needs a role allowed to
      create it; without one, that part is reported as not checked, not as a fault);
    - both: every foreign key of the models is followed (no row names a missing row).

    Returns
    -------
    list of str
        Empty when the database is sound; otherwise one line per problem.
    """
    problems: list[str] = []
    with engine.connect() as conn:
        if engine.dialect.name == "sqlite":
            rows = [str(r[0]) for r in conn.exec_driver_sql("PRAGMA integrity_check")]
            if rows != ["ok"]:
                problems += [f"integrity_check: {r}" for r in rows]
            broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
            problems += [f"foreign_key_check: {tuple(r)}" for r in broken]
        elif engine.dialect.name == "postgresql":
            try:
                conn.exec_driver_sql("CREATE EXTENSION IF NOT EXISTS amcheck")
                conn.commit()
            except sa.exc.DBAPIError as exc:
                conn.rollback()
                _log.warning("amcheck unavailable, indexes not checked: %s", exc.orig)
            else:
                indexes = (
                    conn.exec_driver_sql(
                        "SELECT c.oid::regclass::text FROM pg_index i "
                        "JOIN pg_class c ON c.oid = i.indexrelid "
                        "JOIN pg_am a ON a.oid = c.relam "
                        "JOIN pg_namespace n ON n.oid = c.relnamespace "
                        "WHERE a.amname = 'btree' AND n.nspname = 'public'"
                    )
                    .scalars()
                    .all()
                )
                for name in indexes:
                    try:
                        conn.execute(
                            sa.text("SELECT bt_index_check(CAST(:i AS regclass), true)"),
                            {"i": name},
                        )
                    except sa.exc.DBAPIError as exc:
                        conn.rollback()
                        problems.append(f"bt_index_check {name}: {exc.orig}")
        problems += _orphans(conn)
        conn.rollback()
    return problems
