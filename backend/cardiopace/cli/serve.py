"""``cardiopace serve``, ``create-clinician`` and ``report``: the service's own commands, and
the work of ``identify --session`` on the service's database.

``serve`` migrates the database to head, starts the session runtime and listens with
uvicorn, whose access and error logs go through
:class:`~cardiopace.api.redaction.TokenRedactingFilter` (tokens in URLs never reach a log).
``--demo`` makes sure a demo clinician exists (its password is generated and printed once,
when it is created), adds a demo subject, and creates and starts a session on the simulator
with the loop on, so a new user sees a live session at once.

The service's packages are imported in the functions that use them: the other commands do
not wait for them.
"""

from __future__ import annotations

import argparse
import secrets
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cardiopace.cli.common import CliError

if TYPE_CHECKING:
    from fastapi import FastAPI

    from cardiopace.settings import Settings

__all__ = [
    "DEMO_EMAIL",
    "LOCK_NAME",
    "PARSERS",
    "DataDirBusy",
    "create_clinician_command",
    "lock_data_dir",
    "make_settings",
    "serve",
]

DEMO_EMAIL = "demo@cardiopace.local"
"""The demo clinician's e-mail."""


def make_settings(
    *, data_dir: str | None = None, host: str | None = None, port: int | None = None
) -> Settings:
    """Settings from the environment, overridden by the command's options."""
    from cardiopace.settings import Settings

    kw: dict[str, Any] = {}
    if data_dir is not None:
        kw["data_dir"] = Path(data_dir)
    if host is not None:
        kw["host"] = host
    if port is not None:
        kw["port"] = port
    return Settings(**kw)


def create_clinician_command(email: str, password: str, data_dir: str | None) -> int:
    """Create a clinician account in the service's database (migrated first)."""
    from cardiopace.api.accounts import AccountError, create_clinician
    from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head

    settings = make_settings(data_dir=data_dir)
    upgrade_to_head(settings.database_url)
    engine = make_engine(settings.database_url)
    try:
        with make_sessionmaker(engine)() as db:
            try:
                clinician = create_clinician(db, email, password)
            except AccountError as exc:
                raise ValueError(str(exc)) from exc
            db.commit()
            print(f"created clinician {clinician.email} (id {clinician.id})")
    finally:
        engine.dispose()
    return 0


def require_database(settings: Settings) -> None:
    """Refuse a command on a service's data when its SQLite database does not exist (a
    mistyped ``--data-dir`` would otherwise get a new, empty one), with ValueError."""
    from cardiopace.store.db import StoreError, make_engine

    try:
        make_engine(settings.database_url, must_exist=True).dispose()
    except StoreError as exc:
        raise ValueError(str(exc)) from exc


def identify_session_command(session_id: int, data_dir: str | None) -> list[dict[str, Any]]:
    """Fit and store the personal models of a recorded session (``cardiopace identify
    --session``), on the service's database; returns the stored models.

    Raises
    ------
    ValueError
        No such session, or the session cannot give a model (the message says why).
    """
    from cardiopace.runtime.personal import IdentifyError, identify_session, model_out
    from cardiopace.services.audit import audit
    from cardiopace.store import models as m
    from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head

    settings = make_settings(data_dir=data_dir)
    require_database(settings)
    upgrade_to_head(settings.database_url)
    engine = make_engine(settings.database_url)
    try:
        with make_sessionmaker(engine)() as db:
            row = db.get(m.ExerciseSession, session_id)
            if row is None:
                raise ValueError(f"session {session_id} does not exist")
            try:
                models = identify_session(db, row)
            except IdentifyError as exc:
                raise ValueError(str(exc)) from exc
            audit(
                db,
                "cli",
                "subject.model.identify",
                "session",
                session_id,
                {"models": [p.id for p in models]},
            )
            db.commit()
            return [model_out(p) for p in models]
    finally:
        engine.dispose()


def report_command(session_id: int, fmt: str, data_dir: str | None) -> bytes:
    """A recorded session's report (``cardiopace report``) as bytes: ``html``, ``pdf``,
    ``csv`` (a zip) or ``tcx``; the export is written to the audit log as ``cli``.

    Raises
    ------
    ValueError
        No such session, a live one, or a report that cannot be made (the message says
        why).
    """
    from cardiopace.reports import (
        ReportError,
        build_report,
        report_html,
        report_pdf,
        report_tcx,
        session_csv_zip,
    )
    from cardiopace.services.audit import audit
    from cardiopace.store import models as m
    from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head

    settings = make_settings(data_dir=data_dir)
    require_database(settings)
    upgrade_to_head(settings.database_url)
    engine = make_engine(settings.database_url)
    try:
        with make_sessionmaker(engine)() as db:
            row = db.get(m.ExerciseSession, session_id)
            if row is None:
                raise ValueError(f"session {session_id} does not exist")
            if row.state not in ("finished", "stopped", "interrupted"):
                raise ValueError(f"session {session_id} is {row.state}: it has not ended")
            try:
                if fmt == "csv":
                    data = session_csv_zip(db, session_id)
                else:
                    report = build_report(db, session_id)
                    if fmt == "html":
                        data = report_html(report).encode("utf-8")
                    elif fmt == "pdf":
                        data = report_pdf(report)
                    elif fmt == "tcx":
                        data = report_tcx(report)
                    else:
                        raise ValueError(f"format must be html, pdf, csv or tcx, got {fmt!r}")
            except ReportError as exc:
                raise ValueError(str(exc)) from exc
            audit(db, "cli", "session.report", "session", session_id, {"format": fmt})
            db.commit()
            return data
    finally:
        engine.dispose()


def _demo_setup(app: FastAPI) -> dict[str, Any]:
    """The demo clinician (created once), the demo subject and a new live session."""
    import sqlalchemy as sa

    from cardiopace.api.accounts import create_clinician
    from cardiopace.api.security import new_share_token
    from cardiopace.store import models as m

    info: dict[str, Any] = {}
    with app.state.sessionmaker() as db:
        clinician = db.scalars(
            sa.select(m.Clinician).where(m.Clinician.email == DEMO_EMAIL)
        ).first()
        if clinician is None:
            password = secrets.token_urlsafe(12)
            clinician = create_clinician(db, DEMO_EMAIL, password)
            info["password"] = password
        subject = db.scalars(
            sa.select(m.Subject).where(
                m.Subject.owner_id == clinician.id, m.Subject.name == "Demo subject"
            )
        ).first()
        if subject is None:
            subject = m.Subject(
                owner_id=clinician.id,
                name="Demo subject",
                age=40,
                sex="female",
                mass_kg=65.0,
                height_cm=168.0,
            )
            db.add(subject)
            db.flush()
        token, token_hash = new_share_token()
        session = m.ExerciseSession(
            subject_id=subject.id,
            owner_id=clinician.id,
            exercise="cycling",
            protocol="hr-thesis",
            controller="adaptive-hinf",
            params={
                "device": {"kind": "simulated", "subject": "S1", "exercise": "cycling"},
                "time_scale": 1.0,
                "loop_on_at_start": True,
            },
            share_token_hash=token_hash,
        )
        db.add(session)
        db.commit()
        info.update(session_id=session.id, share_token=token, email=clinician.email)
    return info


LOCK_NAME = "server.lock"
"""File under the data directory that one ``serve`` process holds locked (no cluster)."""


class DataDirBusy(ValueError):
    """Another ``cardiopace serve`` runs on the data directory (see :func:`lock_data_dir`)."""


def lock_data_dir(settings: Settings) -> Any:
    """Hold the data directory for this process: an exclusive ``flock`` on
    :data:`LOCK_NAME`, kept while the returned file stays open (the process's life).

    Without a cluster (no ``redis_url``) one process owns the sessions of a database. A
    second ``serve`` on the same data directory would mark the first one's running
    sessions interrupted at its start-up, and a resume through it would run a session
    twice: it stops before it touches the database. With ``redis_url`` several processes
    share the database by design (fenced leases): no lock is taken, and None is returned.

    Raises
    ------
    DataDirBusy
        The lock is held by another process (its pid, as it wrote it, is in the message).
    """
    if settings.redis_url:
        return None
    import fcntl
    import os

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    path = settings.data_dir / LOCK_NAME
    fh = open(path, "a+", encoding="utf-8")  # noqa: SIM115 (held for the process's life)
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        pid = fh.read().strip() or "?"
        fh.close()
        raise DataDirBusy(
            f"another cardiopace server (pid {pid}) is using the data directory "
            f"{settings.data_dir}; stop it first, or give this one its own --data-dir "
            "(several servers share one database only as a cluster, with "
            "CARDIOPACE_REDIS_URL)"
        ) from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def serve(
    *,
    host: str | None = None,
    port: int | None = None,
    data_dir: str | None = None,
    demo: bool = False,
    log_level: str = "info",
) -> int:
    """Run the service until interrupted."""
    import uvicorn

    from cardiopace.api.redaction import uvicorn_log_config
    from cardiopace.api.service import create_service_app

    settings = make_settings(data_dir=data_dir, host=host, port=port)
    lock = lock_data_dir(settings)  # before the database is touched
    base = f"http://{settings.host}:{settings.port}"

    async def on_started(app: FastAPI) -> None:
        if not demo:
            return
        from starlette.concurrency import run_in_threadpool

        info = await run_in_threadpool(_demo_setup, app)
        await app.state.manager.start(info["session_id"])
        lines = [
            "cardiopace demo:",
            f"  clinician   {info['email']}",
            (
                f"  password    {info['password']}   (shown once; keep it)"
                if "password" in info
                else "  password    (printed when the demo clinician was created)"
            ),
            f"  session     {info['session_id']} (simulated subject S1, cycling, loop on)",
            f"  dashboard   {base}/  (sign in, then {base}/sessions/{info['session_id']})",
            f"  cue screen  {base}/cue/{info['share_token']}",
            f"  OpenAPI     {base}/openapi.json",
            f"  live        ws://{settings.host}:{settings.port}/ws/sessions/"
            f"{info['session_id']}/live?token=<access token>",
            f"  cues        ws://{settings.host}:{settings.port}/ws/sessions/"
            f"{info['session_id']}/cues?token={info['share_token']}",
        ]
        print("\n".join(lines), flush=True)

    app = create_service_app(settings, on_started=on_started)
    print(f"cardiopace: data in {settings.data_dir}, listening on {base}", flush=True)
    # the share, device and access tokens ride in URLs (?token=, /cue/..., /sensor/...),
    # which uvicorn logs: its logging configuration carries the filter that redacts them
    # X-Forwarded-* only from the proxies named in settings (uvicorn would believe them
    # from loopback by default, so anyone on the host could pick their address)
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_level=log_level,
        log_config=uvicorn_log_config(),
        proxy_headers=bool(settings.trusted_proxies),
        forwarded_allow_ips=list(settings.trusted_proxies),
    )
    if lock is not None:
        lock.close()
    return 0


# ---------------------------------------------------------------- commands


def _cmd_report(args: argparse.Namespace) -> int:
    """Write a recorded session's report to ``--out``."""
    try:
        data = report_command(args.session_id, args.format, args.data_dir)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    try:
        Path(args.out).write_bytes(data)
    except OSError as exc:
        raise CliError(f"--out {args.out}: cannot write ({exc})") from exc
    print(
        f"session {args.session_id}: {args.format} report written to {args.out} ({len(data)} bytes)"
    )
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    """Run the service until interrupted."""
    from pydantic import ValidationError

    try:
        return serve(host=args.host, port=args.port, data_dir=args.data_dir, demo=args.demo)
    except DataDirBusy as exc:
        raise CliError(str(exc)) from exc
    except ValidationError as exc:  # a setting out of range (--port 99999, an env variable)
        raise CliError(_settings_errors(exc)) from exc


def _settings_errors(exc: Any) -> str:
    """A pydantic settings error in one line: ``port: Input should be ... ; ...``."""
    parts = []
    for err in exc.errors():
        where = ".".join(str(x) for x in err.get("loc", ())) or "settings"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or str(exc)


def _read_password(args: argparse.Namespace) -> str:
    """The new account's password: ``--password``, the first line of standard input
    (``--password-stdin``), or, at a terminal, typed twice without echo."""
    if args.password is not None and args.password_stdin:
        raise CliError("give --password or --password-stdin, not both")
    if args.password is not None:
        return str(args.password)
    if args.password_stdin:
        line = sys.stdin.readline()
        if not line:
            raise CliError("--password-stdin: standard input is empty")
        return line.rstrip("\r\n")
    if not sys.stdin.isatty():
        raise CliError("give --password, or --password-stdin to read it from standard input")
    import getpass

    first = getpass.getpass("password: ")
    if getpass.getpass("again: ") != first:
        raise CliError("the two passwords differ")
    return first


def _cmd_create_clinician(args: argparse.Namespace) -> int:
    """Create a clinician account."""
    password = _read_password(args)
    try:
        return create_clinician_command(args.email, password, args.data_dir)
    except ValueError as exc:
        raise CliError(str(exc)) from exc


def _add_serve(sub: Any) -> None:
    """Add ``serve`` to the subcommands ``sub``."""
    s = sub.add_parser("serve", help="run the service (API, WebSockets, session runtime)")
    s.add_argument("--host", default=None, help="interface (default CARDIOPACE_HOST or 127.0.0.1)")
    s.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    s.add_argument("--data-dir", default=None, help="database and secret key (default ./data)")
    s.add_argument(
        "--demo",
        action="store_true",
        help="create a demo clinician, subject and a live simulated session",
    )
    s.set_defaults(func=_cmd_serve)


def _add_create_clinician(sub: Any) -> None:
    """Add ``create-clinician`` to the subcommands ``sub``."""
    s = sub.add_parser("create-clinician", help="create a clinician account")
    s.add_argument("--email", required=True)
    s.add_argument(
        "--password",
        help="the password (visible to other users of the machine in the process list; one "
        "that starts with '-' is given as --password=-...)",
    )
    s.add_argument(
        "--password-stdin",
        action="store_true",
        help="read the password from the first line of standard input",
    )
    s.add_argument("--data-dir", default=None, help="the service's data directory")
    s.set_defaults(func=_cmd_create_clinician)


def _add_report(sub: Any) -> None:
    """Add ``report`` to the subcommands ``sub``."""
    s = sub.add_parser("report", help="export a recorded session: html, pdf, csv (zip) or tcx")
    s.add_argument("session_id", type=int, metavar="SESSION_ID")
    s.add_argument("--format", required=True, choices=["html", "pdf", "csv", "tcx"])
    s.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    s.add_argument("--data-dir", default=None, help="the service's data directory")
    s.set_defaults(func=_cmd_report)


PARSERS: dict[str, Callable[[Any], None]] = {
    "serve": _add_serve,
    "create-clinician": _add_create_clinician,
    "report": _add_report,
}
"""What adds each subcommand of this group to the ``cardiopace`` parser, by name."""
