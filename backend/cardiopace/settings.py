"""The service's settings: one typed :class:`Settings`, read from ``CARDIOPACE_*`` variables.

Every field can be given as a keyword argument or as an environment variable named
``CARDIOPACE_<FIELD>`` (``CARDIOPACE_DATA_DIR``, ``CARDIOPACE_DATABASE_URL``, ``CARDIOPACE_PORT``,
...). ``CARDIOPACE_ALLOWED_ORIGINS`` and ``CARDIOPACE_TRUSTED_PROXIES`` take a JSON list or a
comma-separated string.

The secret key is never a default constant: when it is not given, the first call of
:meth:`Settings.get_secret_key` generates one with :func:`secrets.token_urlsafe` into
``<data_dir>/secret_key`` (mode 0600), and later calls, in this or another process, read that
file back. Constructing a :class:`Settings` touches no file.

Examples
--------
>>> s = Settings(data_dir="/srv/cardiopace", port=8080)
>>> s.database_url
'sqlite:////srv/cardiopace/cardiopace.db'
>>> s.allowed_origins
['http://127.0.0.1:8080', 'http://localhost:8080']
"""

from __future__ import annotations

import contextlib
import functools
import ipaddress
import json
import logging
import os
import secrets
import stat
import tempfile
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlsplit

from pydantic import Field, PrivateAttr, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = [
    "DEFAULT_DATABASE_FILE",
    "MIN_SECRET_KEY_LENGTH",
    "SECRET_KEY_FILE",
    "SecretKeyError",
    "Settings",
    "get_settings",
]

_log = logging.getLogger(__name__)

DEFAULT_DATABASE_FILE = "cardiopace.db"
"""Name of the SQLite file under ``data_dir`` used when no ``database_url`` is given."""
SECRET_KEY_FILE = "secret_key"
"""Name of the generated secret key file under ``data_dir``."""
MIN_SECRET_KEY_LENGTH = 32
"""Shortest secret key accepted, in characters."""

_LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})


class SecretKeyError(RuntimeError):
    """The secret key file cannot be created or read, or holds an unusable key."""


def _origin(host: str, port: int) -> str:
    netloc = f"[{host}]" if ":" in host else host
    return f"http://{netloc}:{port}"


class Settings(BaseSettings):
    """Settings of the cardiopace service.

    Parameters
    ----------
    data_dir : Path
        Directory for the SQLite database and the generated secret key; made absolute.
        Default ``./data`` (relative to the working directory at start).
    database_url : str
        SQLAlchemy URL. Default: the SQLite file ``cardiopace.db`` under ``data_dir`` (WAL
        mode, ``synchronous=FULL``, set by :func:`cardiopace.store.db.make_engine`).
        PostgreSQL works through the same field (``postgresql+psycopg://...``).
    host : str
        Interface the server listens on. Default ``127.0.0.1``.
    port : int
        TCP port, 1-65535. Default 8000.
    secret_key : SecretStr or None
        Key for signing tokens, at least 32 characters. Leave unset to have one generated
        into ``data_dir``; read it through :meth:`get_secret_key`, never this field.
    allowed_origins : list of str
        Browser origins (``scheme://host[:port]``) accepted on WebSocket handshakes and CORS.
        Default: the service's own origin (and its ``localhost`` alias on a loopback host).
    redis_url : str
        ``redis://host:port/db`` to run as one of several processes sharing the database:
        the live bus goes through Redis and sessions are held by leases there (see
        :mod:`cardiopace.runtime.cluster`). Empty (the default): one process, the
        in-process bus.
    lease_ttl_s : float, s
        With ``redis_url``: how long a dead process's sessions stay held before another
        takes them over (renewed every quarter of it). Default 8, range 2-60.
    serial_allow_network : bool
        Let serial devices use pyserial's network ports (``socket://host:port``,
        ``rfc2217://host:port``). Off by default: such a URL makes the server open a TCP
        connection wherever a clinician's device config says, and report the outcome.
        Local serial devices (``/dev/tty*``, ``/dev/serial/...``, ``/dev/pts/N``, ``COMn``)
        and ``loop://`` are always allowed.
    trusted_proxies : list of str
        Addresses or networks (``10.0.0.5``, ``10.0.0.0/24``, ``::1``) of reverse proxies
        whose ``X-Forwarded-For`` and ``X-Forwarded-Proto`` are believed: the client's
        address (the per-address login limit, the audit log) and scheme are then taken from
        them. Empty (the default): those headers are ignored from every peer, loopback
        included. Behind a proxy on the same host, set ``127.0.0.1`` (and ``::1``).
    report_workers : int
        Worker processes that build reports, 1-8 (default 1); each renders one PDF at a
        time, so this many chromium browsers run at most.
    report_queue : int
        Reports that may wait for a worker, 0-32 (default 4); a request beyond those is
        a 503 with ``Retry-After``.
    """

    model_config = SettingsConfigDict(
        env_prefix="CARDIOPACE_",
        extra="forbid",
        validate_default=True,
        # A rejected secret key or a database URL with a password must not reach a log.
        hide_input_in_errors=True,
    )

    data_dir: Path = Path("./data")
    database_url: str = ""
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    secret_key: SecretStr | None = None
    allowed_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    redis_url: str = ""
    lease_ttl_s: float = Field(default=8.0, ge=2.0, le=60.0)
    serial_allow_network: bool = False
    trusted_proxies: Annotated[list[str], NoDecode] = Field(default_factory=list)
    report_workers: int = Field(default=1, ge=1, le=8)
    report_queue: int = Field(default=4, ge=0, le=32)

    _secret_cache: SecretStr | None = PrivateAttr(default=None)

    @field_validator("data_dir", mode="after")
    @classmethod
    def _absolute_data_dir(cls, value: Path) -> Path:
        if not str(value).strip():
            raise ValueError("data_dir must be a non-empty path")
        return value.expanduser().absolute()

    @field_validator("host", mode="after")
    @classmethod
    def _check_host(cls, value: str) -> str:
        value = value.strip()
        if not value or any(c.isspace() or c in "/?#@" for c in value):
            raise ValueError(f"host must be a host name or IP address, got {value!r}")
        return value

    @field_validator("secret_key", mode="after")
    @classmethod
    def _check_secret_key(cls, value: SecretStr | None) -> SecretStr | None:
        if value is None:
            return None
        n = len(value.get_secret_value().strip())
        if n < MIN_SECRET_KEY_LENGTH:
            # The message never echoes the key itself.
            raise ValueError(
                f"secret_key must have at least {MIN_SECRET_KEY_LENGTH} characters, got {n}; "
                "unset it to have one generated, or use secrets.token_urlsafe(48)"
            )
        return SecretStr(value.get_secret_value().strip())

    @field_validator("redis_url", mode="after")
    @classmethod
    def _check_redis_url(cls, value: str) -> str:
        value = value.strip()
        if value and urlsplit(value).scheme not in ("redis", "rediss", "unix"):
            raise ValueError(
                "redis_url must be a redis://host:port/db, rediss:// or unix:// URL "
                "(or empty for a single process)"
            )
        return value

    @field_validator("trusted_proxies", mode="after")
    @classmethod
    def _check_proxies(cls, value: list[str]) -> list[str]:
        out: list[str] = []
        for entry in value:
            try:
                net = ipaddress.ip_network(entry.strip())
            except ValueError as exc:
                raise ValueError(
                    "trusted_proxies entries must be IP addresses or networks such as "
                    f"127.0.0.1 or 10.0.0.0/24, got {entry!r}"
                ) from exc
            text = str(net.network_address) if net.num_addresses == 1 else str(net)
            if text not in out:
                out.append(text)
        return out

    @field_validator("allowed_origins", "trusted_proxies", mode="before")
    @classmethod
    def _split_list(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                try:
                    return json.loads(text)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"not a valid JSON list: {exc}") from exc
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    @field_validator("allowed_origins", mode="after")
    @classmethod
    def _check_origins(cls, value: list[str]) -> list[str]:
        out: list[str] = []
        for origin in value:
            o = origin.strip().rstrip("/")
            parts = urlsplit(o)
            if (
                parts.scheme not in ("http", "https")
                or not parts.hostname
                or parts.path
                or parts.query
                or parts.fragment
                or parts.username is not None
            ):
                raise ValueError(
                    "allowed_origins entries must be origins of the form "
                    f"http(s)://host[:port] with no path, got {origin!r}"
                )
            if o not in out:
                out.append(o)
        return out

    @model_validator(mode="after")
    def _derive_defaults(self) -> Settings:
        if not self.database_url.strip():
            self.database_url = f"sqlite:///{self.data_dir / DEFAULT_DATABASE_FILE}"
        else:
            # Parse with SQLAlchemy so that a typo fails here, naming the field, rather than
            # at the first query.
            from sqlalchemy.engine import make_url
            from sqlalchemy.exc import ArgumentError

            try:
                make_url(self.database_url.strip())
            except ArgumentError as exc:
                raise ValueError(
                    "database_url must be a SQLAlchemy URL such as sqlite:///path/to/file.db "
                    f"or postgresql+psycopg://user@host/db: {exc}"
                ) from exc
            self.database_url = self.database_url.strip()
        if not self.allowed_origins:
            origins = [_origin(self.host, self.port)]
            if self.host in _LOOPBACK_HOSTS:
                origins += [
                    _origin(h, self.port) for h in ("127.0.0.1", "localhost") if h != self.host
                ]
            self.allowed_origins = origins
        return self

    @property
    def secret_key_path(self) -> Path:
        """Where a generated secret key lives: ``<data_dir>/secret_key``."""
        return self.data_dir / SECRET_KEY_FILE

    def get_secret_key(self) -> SecretStr:
        """The secret key: the configured one, else the one in ``data_dir`` (made if absent).

        Generation is atomic: the key is written to a private temporary file and hard-linked
        into place, so two processes starting together agree on one key and no reader ever
        sees a half-written file.

        Raises
        ------
        SecretKeyError
            If the file cannot be created or read, or holds fewer than 32 characters.
        """
        if self.secret_key is not None:
            return self.secret_key
        if self._secret_cache is None:
            self._secret_cache = SecretStr(_load_or_create_secret(self.secret_key_path))
        return self._secret_cache


def _load_or_create_secret(path: Path) -> str:
    if not path.exists():
        _create_secret(path)
    return _read_secret(path)


def _create_secret(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # mkstemp creates the file with mode 0600 whatever the umask.
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".secret_key.")
    except OSError as exc:
        raise SecretKeyError(f"cannot create the secret key file in {path.parent}: {exc}") from exc
    try:
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write(secrets.token_urlsafe(48) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass  # another process won the race; its key is the one
        except OSError as exc:
            raise SecretKeyError(f"cannot create the secret key file {path}: {exc}") from exc
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def _read_secret(path: Path) -> str:
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
        key = path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise SecretKeyError(f"cannot read the secret key file {path}: {exc}") from exc
    if mode & 0o077:
        _log.warning(
            "secret key file %s is readable by group or others (mode %o); chmod 600 it",
            path,
            mode,
        )
    if len(key) < MIN_SECRET_KEY_LENGTH:
        raise SecretKeyError(
            f"secret key file {path} holds {len(key)} characters, at least "
            f"{MIN_SECRET_KEY_LENGTH} are needed; delete it to have a new key generated"
        )
    return key


@functools.cache
def get_settings() -> Settings:
    """The process's settings, read once from the environment.

    Tests that change ``CARDIOPACE_*`` variables call ``get_settings.cache_clear()``.
    """
    return Settings()
