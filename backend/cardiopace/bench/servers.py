"""Throwaway PostgreSQL and Redis servers on loopback, for the tests and the load benchmark.

``make test`` runs the store, end-to-end, lease and fault tests against a real PostgreSQL and
a real Redis as well as against SQLite and the in-process bus. Those servers are started here,
each in a temporary directory of its own, on a free loopback port, and stopped (their
directory removed) when the context exits. ``cardiopace bench-load --setup cluster``
(:mod:`cardiopace.bench.load`) starts its own the same way. Nothing here is used by the
service itself.

- **PostgreSQL**: ``initdb`` (trust authentication on loopback only, ``fsync`` on, as in
  production, so a ``kill -9`` of *our* server loses nothing the database acknowledged) and
  ``pg_ctl start``. The binaries are looked for on ``PATH``, then in Debian's
  ``/usr/lib/postgresql/<version>/bin``. PostgreSQL refuses to run as root: when the process
  is root, the cluster is owned by, and the server runs as, the ``postgres`` user that
  Debian's package creates (through ``runuser``).
- **Redis**: ``redis-server`` with no persistence (the bus and the leases are live state).

:func:`find_postgres` and :func:`find_redis` say what is missing, so a test can skip with a
reason outside CI (``CARDIOPACE_REQUIRE_SERVERS=1``, set by ``.ci/run``, turns that skip into a
failure).
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "LocalServerError",
    "PostgresServer",
    "RedisServer",
    "find_postgres",
    "find_redis",
    "free_port",
    "postgres_server",
    "redis_server",
]


class LocalServerError(RuntimeError):
    """A throwaway server cannot be found or started; the message says what to install."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def find_postgres() -> Path:
    """The directory holding ``initdb``, ``pg_ctl`` and ``postgres``.

    Raises
    ------
    LocalServerError
        If none is found.
    """
    on_path = shutil.which("initdb")
    candidates = []
    if on_path:
        candidates.append(Path(os.path.realpath(on_path)).parent)
    candidates += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    for directory in candidates:
        if all((directory / b).is_file() for b in ("initdb", "pg_ctl", "postgres")):
            return directory
    raise LocalServerError(
        "PostgreSQL server binaries (initdb, pg_ctl, postgres) not found on PATH or in "
        "/usr/lib/postgresql/*/bin; install Debian's postgresql package"
    )


def find_redis() -> Path:
    """The ``redis-server`` binary.

    Raises
    ------
    LocalServerError
        If none is found.
    """
    found = shutil.which("redis-server")
    if found is None:
        raise LocalServerError("redis-server not found on PATH; install Debian's redis-server")
    return Path(found)


def _wait_port(port: int, timeout: float, proc: subprocess.Popen[bytes] | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise LocalServerError(f"server exited with code {proc.returncode} before listening")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise LocalServerError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


@dataclass
class PostgresServer:
    """A running throwaway PostgreSQL cluster."""

    port: int
    data_dir: Path
    bin_dir: Path
    run_as: str | None
    user: str = "postgres"

    def url(self, database: str = "postgres") -> str:
        """The SQLAlchemy URL of ``database`` (psycopg 3 driver)."""
        return f"postgresql+psycopg://{self.user}@127.0.0.1:{self.port}/{database}"

    def _cmd(self, *args: str) -> list[str]:
        if self.run_as is None:
            return list(args)
        return ["runuser", "-u", self.run_as, "--", *args]

    def postmaster_pid(self) -> int:
        """The server's main process id (from ``postmaster.pid``)."""
        return int((self.data_dir / "postmaster.pid").read_text().split()[0])

    def create_database(self, name: str) -> str:
        """Create an empty database ``name`` (letters, digits, ``_``); returns its URL."""
        if not name.replace("_", "").isalnum():
            raise ValueError(f"database name must be letters, digits and _, got {name!r}")
        import psycopg

        with psycopg.connect(
            host="127.0.0.1", port=self.port, user=self.user, dbname="postgres", autocommit=True
        ) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def stop(self) -> None:
        """Stop the server at once (``pg_ctl stop -m immediate``)."""
        subprocess.run(
            self._cmd(
                str(self.bin_dir / "pg_ctl"),
                "-D",
                str(self.data_dir),
                "-m",
                "immediate",
                "-w",
                "stop",
            ),
            check=False,
            capture_output=True,
            timeout=30,
        )


@contextlib.contextmanager
def postgres_server(base_dir: Path | None = None) -> Iterator[PostgresServer]:
    """Start a throwaway PostgreSQL cluster on a free loopback port; stop it on exit.

    Raises
    ------
    LocalServerError
        If the binaries are missing or the server does not start (the message carries its
        log's tail).
    """
    bin_dir = find_postgres()
    run_as = None
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError as exc:
            raise LocalServerError(
                "running as root, and PostgreSQL refuses root: no 'postgres' user to run it as "
                "(Debian's postgresql package creates one)"
            ) from exc
        run_as = "postgres"
    root = Path(tempfile.mkdtemp(prefix="cardiopace-pg-", dir=base_dir))
    data_dir = root / "data"
    log = root / "server.log"
    port = free_port()
    server = PostgresServer(port=port, data_dir=data_dir, bin_dir=bin_dir, run_as=run_as)
    try:
        if run_as is not None:
            shutil.chown(root, user=run_as)
            root.chmod(0o700)
        done = subprocess.run(
            server._cmd(
                str(bin_dir / "initdb"),
                "-D",
                str(data_dir),
                "-U",
                "postgres",
                "--auth=trust",
                "--encoding=UTF8",
                "--locale=C.UTF-8",
                "--no-instructions",
            ),
            capture_output=True,
            timeout=120,
            check=False,
        )
        if done.returncode != 0:
            raise LocalServerError(f"initdb failed: {done.stderr.decode(errors='replace')[-2000:]}")
        options = (
            f"-c listen_addresses=127.0.0.1 -c port={port} -c unix_socket_directories='{root}' "
            "-c max_connections=300 -c shared_buffers=64MB"
        )
        done = subprocess.run(
            server._cmd(
                str(bin_dir / "pg_ctl"),
                "-D",
                str(data_dir),
                "-l",
                str(log),
                "-o",
                options,
                "-w",
                "-t",
                "60",
                "start",
            ),
            capture_output=True,
            timeout=90,
            check=False,
        )
        if done.returncode != 0:
            tail = log.read_text(errors="replace")[-2000:] if log.exists() else ""
            raise LocalServerError(f"pg_ctl start failed: {done.stderr.decode()[-500:]} {tail}")
        _wait_port(port, 30)
        yield server
    finally:
        server.stop()
        shutil.rmtree(root, ignore_errors=True)


@dataclass
class RedisServer:
    """A running throwaway Redis server."""

    port: int
    proc: subprocess.Popen[bytes]

    @property
    def url(self) -> str:
        """Its ``redis://`` URL."""
        return f"redis://127.0.0.1:{self.port}/0"


@contextlib.contextmanager
def redis_server(base_dir: Path | None = None) -> Iterator[RedisServer]:
    """Start a throwaway Redis server (no persistence) on a free loopback port.

    Raises
    ------
    LocalServerError
        If ``redis-server`` is missing or does not start.
    """
    binary = find_redis()
    root = Path(tempfile.mkdtemp(prefix="cardiopace-redis-", dir=base_dir))
    port = free_port()
    log = root / "redis.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [
                str(binary),
                "--port",
                str(port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(root),
                "--protected-mode",
                "yes",
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        try:
            _wait_port(port, 30, proc)
        except LocalServerError as exc:
            raise LocalServerError(f"{exc}: {log.read_text(errors='replace')[-1000:]}") from exc
        yield RedisServer(port=port, proc=proc)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(root, ignore_errors=True)
