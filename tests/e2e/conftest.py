"""A real ``cardiopace serve`` subprocess on a temporary data directory, and its clients."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx2
import pytest
import sqlalchemy as sa
from websockets.sync.client import connect

from cardiopace.store.db import make_engine

PASSWORD = "e2e-" + secrets.token_urlsafe(12)
EMAIL = "e2e@example.org"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Server:
    """A running server process."""

    data_dir: Path
    port: int
    proc: subprocess.Popen[bytes] | None = None
    log: Path | None = None
    database_url: str | None = None  # None: the SQLite file under data_dir
    extra_env: dict[str, str] = field(default_factory=dict)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_base(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def db_file(self) -> Path:
        return self.data_dir / "cardiopace.db"

    @property
    def db_url(self) -> str:
        """The store's SQLAlchemy URL (SQLite or PostgreSQL)."""
        return self.database_url or f"sqlite:///{self.db_file}"

    def sql(self, query: str, **params: Any) -> list[tuple[Any, ...]]:
        """Rows of ``query`` (named ``:params``) on the server's store, read from outside."""
        engine = make_engine(self.db_url)
        try:
            with engine.connect() as conn:
                return [tuple(r) for r in conn.execute(sa.text(query), params)]
        finally:
            engine.dispose()

    def env(self) -> dict[str, str]:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.extra_env}
        env.pop("CARDIOPACE_DATABASE_URL", None)
        if self.database_url:
            env["CARDIOPACE_DATABASE_URL"] = self.database_url
        return env

    def start(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.log = self.data_dir / f"server-{time.time_ns()}.log"
        env = self.env()
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "cardiopace.cli",
                    "serve",
                    "--port",
                    str(self.port),
                    "--data-dir",
                    str(self.data_dir),
                ],
                stdout=out,
                stderr=subprocess.STDOUT,
                env=env,
            )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.log.read_text()[-3000:]}")
            with contextlib.suppress(httpx2.HTTPError):
                if httpx2.get(f"{self.base}/api/health", timeout=1).status_code == 200:
                    return
            time.sleep(0.2)
        raise RuntimeError("server did not start within 60 s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.kill()  # SIGKILL
        self.proc.wait(10)


def create_clinician(
    data_dir: Path,
    email: str = EMAIL,
    password: str = PASSWORD,
    database_url: str | None = None,
) -> None:
    env = {**os.environ}
    env.pop("CARDIOPACE_DATABASE_URL", None)
    if database_url:
        env["CARDIOPACE_DATABASE_URL"] = database_url
    subprocess.run(
        [
            sys.executable,
            "-m",
            "cardiopace.cli",
            "create-clinician",
            "--email",
            email,
            "--password",
            password,
            "--data-dir",
            str(data_dir),
        ],
        check=True,
        capture_output=True,
        env=env,
    )


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    create_clinician(tmp_path)
    srv = Server(tmp_path, free_port())
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(params=["sqlite", "postgresql"])
def any_db_server(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Server]:
    """A server on SQLite, then on a fresh PostgreSQL database (``tests/conftest.py``)."""
    url = None if request.param == "sqlite" else str(request.getfixturevalue("pg_url"))
    create_clinician(tmp_path, database_url=url)
    srv = Server(tmp_path, free_port(), database_url=url)
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


@dataclass
class Api:
    """A logged-in REST client."""

    base: str
    token: str
    client: httpx2.Client = field(init=False)

    def __post_init__(self) -> None:
        # idle connections are dropped after 2 s, before uvicorn closes them (its keep-alive
        # timeout is 5 s, httpx2's default expiry too): a request sent on a connection the
        # server was closing at that moment was reset ("Connection reset by peer", a CI run)
        self.client = httpx2.Client(
            base_url=self.base,
            headers={"Authorization": f"Bearer {self.token}"},
            timeout=30,
            limits=httpx2.Limits(keepalive_expiry=2.0),
        )

    def post(self, path: str, body: dict[str, Any] | None = None, expect: int = 200) -> Any:
        r = self.client.post(path, json=body)
        assert r.status_code == expect, (path, r.status_code, r.text)
        return r.json()

    def get(self, path: str) -> Any:
        r = self.client.get(path)
        assert r.status_code == 200, (path, r.status_code, r.text)
        return r.json()


def login(server: Server, email: str = EMAIL, password: str = PASSWORD) -> Api:
    r = httpx2.post(
        f"{server.base}/api/auth/login", json={"email": email, "password": password}, timeout=30
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["token_type"] == "bearer"
    return Api(server.base, body["access_token"])


class Reader(threading.Thread):
    """Reads a WebSocket into a list until the server closes it or ``stop`` is set."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.messages: list[dict[str, Any]] = []
        self.error: BaseException | None = None
        self.stop_flag = threading.Event()
        self.connected = threading.Event()

    def run(self) -> None:
        try:
            with connect(self.url, open_timeout=20, max_size=2**24) as ws:
                self.connected.set()
                while not self.stop_flag.is_set():
                    try:
                        text = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    msg = json.loads(text)
                    self.messages.append(msg)
                    if msg.get("type") == "end":
                        return
        except Exception as exc:  # closed by the server at the end, or a failure
            if not self.stop_flag.is_set() and not self.ended:
                self.error = exc
        finally:
            self.connected.set()

    @property
    def ended(self) -> bool:
        return any(m.get("type") in ("end",) for m in self.messages) or any(
            m.get("type") == "state" and m.get("state") in ("finished", "stopped")
            for m in self.messages
        )

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [m for m in self.messages if m.get("type") == kind]
