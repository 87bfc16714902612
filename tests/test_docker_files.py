"""Static checks of ``Dockerfile``, ``docker-compose.yml`` and ``.dockerignore``.

Docker cannot run where the suite runs, so the files are parsed and checked against the
repository instead: every ``COPY`` source exists and survives ``.dockerignore``, the settings
the image sets are accepted by :class:`cardiopace.settings.Settings`, the health check's
Python one-liner is run against a real HTTP server, and (once ``cardiopace serve`` exists) the
image's command line is started for real on a free local port.
"""

from __future__ import annotations

import contextlib
import http.server
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import pytest
import yaml

from cardiopace.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "docker-compose.yml"
DOCKERIGNORE = ROOT / ".dockerignore"

SERVICE = "cardiopace"
VOLUME = "cardiopace-data"
HEALTH_URL = "http://127.0.0.1:8000/api/health"

# https://docs.docker.com/reference/dockerfile/ (MAINTAINER is deprecated and not allowed here)
_INSTRUCTIONS = frozenset(
    {
        "ADD",
        "ARG",
        "CMD",
        "COPY",
        "ENTRYPOINT",
        "ENV",
        "EXPOSE",
        "FROM",
        "HEALTHCHECK",
        "LABEL",
        "ONBUILD",
        "RUN",
        "SHELL",
        "STOPSIGNAL",
        "USER",
        "VOLUME",
        "WORKDIR",
    }
)

# Files that a COPY'd directory must carry into the image (the rest are checked by name).
_SOURCE_SUFFIXES = frozenset(
    {".py", ".pyi", ".typed", ".ini", ".mako", ".html", ".js", ".css", ".json", ".svg"}
)


# ---------------------------------------------------------------- Dockerfile parsing


@dataclass(frozen=True)
class _Instruction:
    name: str
    args: str
    line: int
    stage: int


def _parse_dockerfile(text: str) -> list[_Instruction]:
    """Instructions with continuations joined and comment lines dropped, as Docker does."""
    out: list[_Instruction] = []
    parts: list[str] = []
    start = 0
    stage = -1
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        # Docker drops comment lines even inside a continuation, and blank lines too.
        if not stripped or stripped.startswith("#"):
            continue
        if not parts:
            start = number
        if stripped.endswith("\\"):
            parts.append(stripped[:-1].strip())
            continue
        parts.append(stripped)
        joined = " ".join(p for p in parts if p)
        parts = []
        name, _, args = joined.partition(" ")
        if name.upper() == "FROM":
            stage += 1
        out.append(_Instruction(name, args.strip(), start, stage))
    assert not parts, "the Dockerfile ends inside a line continuation"
    return out


@pytest.fixture(scope="module")
def instructions() -> list[_Instruction]:
    return _parse_dockerfile(DOCKERFILE.read_text(encoding="utf-8"))


def _final_stage(instructions: list[_Instruction]) -> list[_Instruction]:
    last = max(i.stage for i in instructions)
    return [i for i in instructions if i.stage == last]


def _named(instructions: list[_Instruction], name: str) -> list[_Instruction]:
    return [i for i in instructions if i.name.upper() == name]


def _exec_form(args: str) -> list[str]:
    """The JSON array of an exec-form CMD, ENTRYPOINT or HEALTHCHECK CMD."""
    assert args.startswith("["), f"not in exec (JSON array) form: {args!r}"
    value = json.loads(args)
    assert isinstance(value, list), f"not a JSON array: {args!r}"
    assert value, "empty exec form"
    assert all(isinstance(v, str) for v in value), f"non-string item in {args!r}"
    return value


def _flags_and_rest(args: str) -> tuple[dict[str, str], str]:
    """Split leading ``--flag=value`` / ``--flag`` options from the rest of an instruction."""
    flags: dict[str, str] = {}
    rest = args
    while rest.startswith("--"):
        word, _, rest = rest.partition(" ")
        key, _, value = word[2:].partition("=")
        flags[key] = value
        rest = rest.lstrip()
    return flags, rest


def _env(instructions: list[_Instruction]) -> dict[str, str]:
    """The ENV of the final stage (``KEY=value`` pairs; ``$PATH`` is left unexpanded)."""
    env: dict[str, str] = {}
    for inst in _named(_final_stage(instructions), "ENV"):
        for word in shlex.split(inst.args):
            key, sep, value = word.partition("=")
            assert sep, f"ENV on line {inst.line}: use the KEY=value form, got {word!r}"
            env[key] = value
    return env


@dataclass(frozen=True)
class _Copy:
    sources: list[str]
    dest: PurePosixPath
    line: int


def _copies(instructions: list[_Instruction]) -> list[_Copy]:
    """COPY and ADD from the build context (not ``--from`` a stage), destinations absolute."""
    out: list[_Copy] = []
    workdir = {i.stage: PurePosixPath("/") for i in instructions}
    for inst in instructions:
        if inst.name.upper() == "WORKDIR":
            workdir[inst.stage] = workdir[inst.stage] / inst.args.strip()
            continue
        if inst.name.upper() not in ("COPY", "ADD"):
            continue
        flags, rest = _flags_and_rest(inst.args)
        if "from" in flags:
            continue
        words = _exec_form(rest) if rest.startswith("[") else shlex.split(rest)
        assert len(words) >= 2, f"{inst.name} on line {inst.line} needs a source and a dest"
        out.append(_Copy(words[:-1], workdir[inst.stage] / words[-1], inst.line))
    return out


# ---------------------------------------------------------------- .dockerignore matching


def _pattern_regex(pattern: str) -> re.Pattern[str]:
    """A regex for one ``.dockerignore`` pattern (Go filepath.Match plus ``**``)."""
    out: list[str] = []
    i = 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**", i):
            i += 2
            if pattern.startswith("/", i):
                i += 1
                out.append("(?:.*/)?")
            else:
                out.append(".*")
            continue
        if c == "*":
            out.append("[^/]*")
        elif c == "?":
            out.append("[^/]")
        elif c == "[":
            end = pattern.index("]", i)
            body = pattern[i + 1 : end]
            out.append("[^" + body[1:] + "]" if body.startswith("^") else "[" + body + "]")
            i = end
        elif c == "\\" and i + 1 < len(pattern):
            i += 1
            out.append(re.escape(pattern[i]))
        else:
            out.append(re.escape(c))
        i += 1
    return re.compile("".join(out))


def _ignore_rules(text: str) -> list[tuple[bool, re.Pattern[str]]]:
    """(is_exception, regex) per pattern line, in file order."""
    rules: list[tuple[bool, re.Pattern[str]]] = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = os.path.normpath(line.lstrip("!").strip()).lstrip("/")
        rules.append((negate, _pattern_regex(pattern)))
    return rules


def _is_ignored(path: str, rules: list[tuple[bool, re.Pattern[str]]]) -> bool:
    """Whether Docker leaves ``path`` (relative to the context) out of the build context.

    A path is out when the last pattern matching it or one of its parent directories is not
    an exception (``!pattern``).
    """
    parts = PurePosixPath(path).parts
    prefixes = ["/".join(parts[: n + 1]) for n in range(len(parts))]
    ignored = False
    for negate, regex in rules:
        if any(regex.fullmatch(p) for p in prefixes):
            ignored = not negate
    return ignored


@pytest.fixture(scope="module")
def ignore_rules() -> list[tuple[bool, re.Pattern[str]]]:
    return _ignore_rules(DOCKERIGNORE.read_text(encoding="utf-8"))


# ---------------------------------------------------------------- secrets

# KEY=value or key: value where the key names a secret and the value is a literal (a
# ${...} reference starts with "$" and so does not match).
_SECRET_ASSIGNMENT = re.compile(
    r"(?i)(secret[_-]?key|password|passwd|api[_-]?key|access[_-]?key|private[_-]?key|token)"
    r"[\"']?\s*[:=]\s*[\"']?([A-Za-z0-9_\-+/.~=]{6,})"
)
_JWT = re.compile(r"eyJ[A-Za-z0-9_-]{8,}\.[A-Za-z0-9_-]{8,}\.")
_LONG_TOKEN = re.compile(r"(?<![A-Za-z0-9_-])[A-Za-z0-9_-]{32,}(?![A-Za-z0-9_-])")
_PRIVATE_KEY_BLOCK = re.compile(r"-----BEGIN [A-Z ]*PRIVATE KEY-----")


def _secrets_in(text: str) -> list[str]:
    """Everything in ``text`` that looks like a literal secret."""
    found = [m.group(0) for m in _SECRET_ASSIGNMENT.finditer(text)]
    found += [m.group(0) for m in _JWT.finditer(text)]
    found += [m.group(0) for m in _PRIVATE_KEY_BLOCK.finditer(text)]
    # A long run of token characters with both letters and digits is what
    # secrets.token_urlsafe and most API tokens look like; identifiers have no digits.
    found += [
        m.group(0)
        for m in _LONG_TOKEN.finditer(text)
        if re.search(r"[0-9]", m.group(0)) and re.search(r"[A-Za-z]", m.group(0))
    ]
    return found


# ---------------------------------------------------------------- compose


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    assert isinstance(data, dict), "docker-compose.yml must be a mapping"
    return data


@pytest.fixture(scope="module")
def service(compose: dict[str, Any]) -> dict[str, Any]:
    services = compose.get("services")
    assert isinstance(services, dict), "docker-compose.yml has no services mapping"
    assert SERVICE in services, f"no {SERVICE!r} service, got {sorted(services)}"
    svc = services[SERVICE]
    assert isinstance(svc, dict)
    return svc


def _environment(service: Mapping[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        pairs = (str(item).partition("=") for item in env)
        return {k: v for k, _, v in pairs}
    assert isinstance(env, dict), f"environment must be a mapping or a list, got {env!r}"
    return {str(k): "" if v is None else str(v) for k, v in env.items()}


def test_compose_has_the_one_default_service_built_from_the_repo(
    compose: dict[str, Any], service: dict[str, Any]
) -> None:
    # `docker compose up` starts only the SQLite service: the others are in the scale profile
    default = [name for name, svc in compose["services"].items() if not svc.get("profiles")]
    assert default == [SERVICE]
    build = service["build"]
    context = build if isinstance(build, str) else build["context"]
    assert context == "."
    if isinstance(build, dict):
        assert build.get("dockerfile", "Dockerfile") == "Dockerfile"
    assert (ROOT / context / "Dockerfile").is_file()
    assert service["restart"] == "unless-stopped"


SCALE = {"postgres", "redis", "cardiopace-a", "cardiopace-b"}


def test_compose_scale_profile_runs_two_processes_on_postgres_and_redis(
    compose: dict[str, Any], service: dict[str, Any]
) -> None:
    services = compose["services"]
    scale = {name for name, svc in services.items() if "scale" in (svc.get("profiles") or [])}
    assert scale == SCALE
    mounts = set()
    for name in ("cardiopace-a", "cardiopace-b"):
        svc = services[name]
        assert svc["image"] == service["image"]  # the same image as the default service
        env = _environment(svc)
        url = env["CARDIOPACE_DATABASE_URL"]
        assert url.startswith("postgresql+psycopg://cardiopace:${CARDIOPACE_PG_PASSWORD:?")
        assert url.endswith("@postgres:5432/cardiopace")
        # with the password filled in, the service accepts the URL
        Settings(database_url=re.sub(r"\$\{CARDIOPACE_PG_PASSWORD:\?[^}]*\}", "pw", url))
        assert env["CARDIOPACE_REDIS_URL"] == "${CARDIOPACE_REDIS_URL:-redis://redis:6379/0}"
        Settings(redis_url="redis://redis:6379/0")
        assert svc["depends_on"] == {
            "postgres": {"condition": "service_healthy"},
            "redis": {"condition": "service_healthy"},
        }
        mounts |= {str(v) for v in svc["volumes"]}
    # one shared volume: both processes sign and check tokens with the one generated key
    assert mounts == {"cardiopace-scale-data:/data"}
    assert services["cardiopace-a"]["ports"] != services["cardiopace-b"]["ports"]
    pg_env = _environment(services["postgres"])
    assert pg_env["POSTGRES_PASSWORD"].startswith("${CARDIOPACE_PG_PASSWORD:?")
    assert "healthcheck" in services["postgres"] and "healthcheck" in services["redis"]


def test_compose_publishes_port_8000(service: dict[str, Any]) -> None:
    ports = [str(p) for p in service["ports"]]
    assert ports == ["8000:8000"]


def test_compose_mounts_the_named_volume_at_data(
    compose: dict[str, Any], service: dict[str, Any]
) -> None:
    assert VOLUME in (compose.get("volumes") or {}), "the volume must be declared at top level"
    mounts = []
    for v in service["volumes"]:
        if isinstance(v, str):
            source, _, rest = v.partition(":")
            mounts.append((source, rest.partition(":")[0]))
        else:
            mounts.append((v["source"], v["target"]))
    assert (VOLUME, "/data") in mounts


def test_compose_environment_comes_from_the_host(service: dict[str, Any]) -> None:
    env = _environment(service)
    assert "CARDIOPACE_ALLOWED_ORIGINS" in env
    for key, value in env.items():
        assert re.fullmatch(r"\$\{[A-Za-z_][A-Za-z0-9_]*(:?[-?][^}]*)?\}", value), (
            f"{key} must be a ${{...}} reference to the host environment, got {value!r}"
        )
        assert "SECRET" not in key and "PASSWORD" not in key, f"{key} does not belong here"
    default = env["CARDIOPACE_ALLOWED_ORIGINS"].removeprefix("${").removesuffix("}")
    name, _, fallback = default.partition(":-")
    assert name == "CARDIOPACE_ALLOWED_ORIGINS"
    assert fallback == "http://localhost:8000"
    # The default must be one the service accepts.
    assert Settings(allowed_origins=fallback).allowed_origins == [fallback]


@pytest.mark.parametrize("path", [COMPOSE, DOCKERFILE, DOCKERIGNORE], ids=lambda p: p.name)
def test_no_secret_in_docker_files(path: Path) -> None:
    assert _secrets_in(path.read_text(encoding="utf-8")) == []


@pytest.mark.parametrize(
    "text",
    [
        "CARDIOPACE_SECRET_KEY=Zk3vQ9mT2pL8xW4nR7cY1bH6",
        "environment:\n  CARDIOPACE_SECRET_KEY: 'hunter2hunter2'",
        "POSTGRES_PASSWORD: correcthorse",
        "password=s3cr3t!",
        "api_key: abcdef123456",
        "Authorization: Bearer eyJhbGciOiJIUzI1NiJ9.eyJzdWIiOiIxMjM0NTY3ODkwIn0.c2ln",
        "x: kH7_-2nPq9RtV4wXy6Zb8Cd0Ef1Gh3Jk5Lm",
        "-----BEGIN RSA PRIVATE KEY-----",
    ],
)
def test_secret_scanner_finds_planted_secrets(text: str) -> None:
    assert _secrets_in(text)


@pytest.mark.parametrize(
    "text",
    [
        "CARDIOPACE_SECRET_KEY: ${CARDIOPACE_SECRET_KEY}",
        "POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set it in the env file}",
        "CARDIOPACE_ALLOWED_ORIGINS: ${CARDIOPACE_ALLOWED_ORIGINS:-http://localhost:8000}",
        "PIP_DISABLE_PIP_VERSION_CHECK=1",
        'print("CARDIOPACE_SECRET_KEY=" + secrets.token_urlsafe(48))',
    ],
)
def test_secret_scanner_passes_references(text: str) -> None:
    assert _secrets_in(text) == []


# ---------------------------------------------------------------- Dockerfile


def test_dockerfile_instructions_are_known(instructions: list[_Instruction]) -> None:
    assert instructions, "empty Dockerfile"
    for inst in instructions:
        assert inst.name in _INSTRUCTIONS, f"line {inst.line}: unknown instruction {inst.name!r}"
    first = next(i for i in instructions if i.name != "ARG")
    assert first.name == "FROM", "the first instruction after ARGs must be FROM"


def test_dockerfile_stages_use_python_311_slim(instructions: list[_Instruction]) -> None:
    images = [shlex.split(i.args)[0] for i in _named(instructions, "FROM")]
    assert images, "no FROM"
    assert all(image == "python:3.11-slim" for image in images), images


def test_dockerfile_has_one_exec_form_cmd_running_serve(
    instructions: list[_Instruction],
) -> None:
    cmds = _named(instructions, "CMD")
    assert len(cmds) == 1, f"exactly one CMD, got {len(cmds)}"
    assert cmds[0] in _final_stage(instructions), "CMD must be in the final stage"
    argv = _exec_form(cmds[0].args)
    assert argv == [
        "cardiopace",
        "serve",
        "--host",
        "0.0.0.0",
        "--port",
        "8000",
        "--data-dir",
        "/data",
    ]


def test_dockerfile_entrypoint_is_exec_form_if_present(
    instructions: list[_Instruction],
) -> None:
    entrypoints = _named(instructions, "ENTRYPOINT")
    assert len(entrypoints) <= 1
    for inst in entrypoints:
        argv = _exec_form(inst.args)
        # An entrypoint would turn CMD into its arguments; it must still end up serving.
        assert argv[0] in ("cardiopace", "tini", "/usr/bin/tini"), argv


def test_dockerfile_runs_as_the_created_non_root_user(instructions: list[_Instruction]) -> None:
    final = _final_stage(instructions)
    users = _named(final, "USER")
    assert users, "the final stage must set USER"
    user = users[-1].args.split(":")[0]
    assert user not in ("root", "0"), "the service must not run as root"
    assert user == "cardiopace"
    created = " ".join(i.args for i in _named(final, "RUN"))
    assert re.search(r"\buseradd\b[^&;]*\bcardiopace\b", created), "cardiopace is never created"
    # The user must come after the steps that need root (apt, useradd, chown).
    assert users[-1].line > max(i.line for i in _named(final, "RUN"))


def test_dockerfile_declares_data_volume_and_port(instructions: list[_Instruction]) -> None:
    final = _final_stage(instructions)
    volumes: list[str] = []
    for inst in _named(final, "VOLUME"):
        args = inst.args
        volumes += _exec_form(args) if args.startswith("[") else args.split()
    assert volumes == ["/data"]
    ports = [p for i in _named(final, "EXPOSE") for p in i.args.split()]
    assert ports == ["8000"]
    # /data must belong to the service's user before VOLUME freezes it, or a new named
    # volume is root's and the service cannot write its database.
    volume_line = _named(final, "VOLUME")[0].line
    chown = [
        i
        for i in _named(final, "RUN")
        if re.search(r"\bchown\s+cardiopace(:cardiopace)?\s+/data\b", i.args)
    ]
    assert chown and chown[0].line < volume_line


def test_dockerfile_environment_is_accepted_by_settings(
    instructions: list[_Instruction], monkeypatch: pytest.MonkeyPatch
) -> None:
    env = _env(instructions)
    assert env["CARDIOPACE_DATA_DIR"] == "/data"
    assert env["CARDIOPACE_HOST"] == "0.0.0.0"
    assert env["CARDIOPACE_ALEMBIC_DIR"] == "/app/alembic"
    assert env["PATH"].split(":")[0] == "/opt/venv/bin"
    for name in list(os.environ):
        if name.startswith("CARDIOPACE_"):
            monkeypatch.delenv(name)
    for key, value in env.items():
        if key.startswith("CARDIOPACE_"):
            monkeypatch.setenv(key, value)
    # CARDIOPACE_ALEMBIC_DIR is read by the store, not a Settings field: it must not be
    # rejected as an unknown setting.
    settings = Settings()
    assert settings.data_dir == Path("/data")
    assert settings.host == "0.0.0.0"
    assert settings.database_url == "sqlite:////data/cardiopace.db"
    assert "http://localhost:8000" in settings.allowed_origins


def test_dockerfile_copy_sources_exist(instructions: list[_Instruction]) -> None:
    copies = _copies(instructions)
    assert copies, "no COPY from the build context"
    for copy in copies:
        for source in copy.sources:
            assert not Path(source).is_absolute(), f"line {copy.line}: {source} is absolute"
            path = (ROOT / source).resolve()
            assert path.is_relative_to(ROOT), f"line {copy.line}: {source} leaves the repo"
            assert path.exists(), f"line {copy.line}: COPY source {source} is not in the repo"
    copied = {s.rstrip("/") for c in copies for s in c.sources}
    assert {"pyproject.toml", "README.md", "backend", "alembic", "frontend"} <= copied


def _files_under(path: Path) -> Iterator[Path]:
    if path.is_file():
        yield path
        return
    for f in sorted(path.rglob("*")):
        local = {"__pycache__", "node_modules"}  # caches and the linter's packages
        if f.is_file() and not local & set(f.parts) and f.suffix in _SOURCE_SUFFIXES:
            yield f


def test_dockerignore_keeps_the_copied_files(
    instructions: list[_Instruction], ignore_rules: list[tuple[bool, re.Pattern[str]]]
) -> None:
    for copy in _copies(instructions):
        for source in copy.sources:
            rel = source.rstrip("/")
            assert not _is_ignored(rel, ignore_rules), f".dockerignore drops COPY source {rel}"
            for f in _files_under(ROOT / rel):
                name = f.relative_to(ROOT).as_posix()
                assert not _is_ignored(name, ignore_rules), f".dockerignore drops {name}"
    assert not _is_ignored("backend/cardiopace/py.typed", ignore_rules)


def test_alembic_dir_env_points_at_the_copied_migrations(
    instructions: list[_Instruction],
) -> None:
    env = _env(instructions)
    final = _final_stage(instructions)
    targets = {
        s.rstrip("/"): c.dest
        for c in _copies(instructions)
        if any(i.line == c.line for i in final)
        for s in c.sources
    }
    assert targets.get("alembic") == PurePosixPath(env["CARDIOPACE_ALEMBIC_DIR"])
    # What cardiopace.store.db.find_alembic_dir requires of the directory.
    for needed in ("alembic.ini", "env.py", "versions"):
        assert (ROOT / "alembic" / needed).exists()


def test_dockerfile_installs_the_lock_then_the_project_without_pip_cache(
    instructions: list[_Instruction],
) -> None:
    runs = " ".join(i.args for i in _named(instructions, "RUN"))
    # the lock's packages, hash-checked (it holds the PDF extra: Playwright, driving the
    # image's chromium; and the scale-out extras: psycopg and redis-py) ...
    assert re.search(
        r"\bpip install --no-cache-dir --require-hashes -r requirements/run\.txt(\s|$)", runs
    )
    # ... then the project alone, built by the lock's setuptools
    assert re.search(r"\bpip install --no-cache-dir --no-deps --no-build-isolation \.(\s|$)", runs)
    # exactly two installs: nothing else reaches the image unlocked
    assert len(re.findall(r"\bpip install\b", runs)) == 2
    build = [c for c in _copies(instructions) if "requirements/run.txt" in c.sources]
    assert build, "the lock must be copied into the build stage"
    assert re.search(r"apt-get install -y --no-install-recommends chromium\b", runs)
    assert "--editable" not in runs and " -e " not in runs
    # The runtime stage gets the installed environment from the build stage.
    final = _final_stage(instructions)
    from_build = [i for i in _named(final, "COPY") if "--from=build" in i.args]
    assert [i.args.split()[-2:] for i in from_build] == [["/opt/venv", "/opt/venv"]]


# ---------------------------------------------------------------- health check


def _healthcheck_argv(instructions: list[_Instruction]) -> list[str]:
    checks = _named(_final_stage(instructions), "HEALTHCHECK")
    assert len(checks) == 1, f"exactly one HEALTHCHECK, got {len(checks)}"
    flags, rest = _flags_and_rest(checks[0].args)
    assert set(flags) <= {"interval", "timeout", "start-period", "start-interval", "retries"}
    word, _, command = rest.partition(" ")
    assert word == "CMD", f"HEALTHCHECK must run a CMD, got {rest!r}"
    return _exec_form(command.strip())


class _HealthHandler(http.server.BaseHTTPRequestHandler):
    status = 200

    def do_GET(self) -> None:
        code = self.status if self.path == "/api/health" else 404
        body = b'{"status": "ok"}' if code == 200 else b"{}"
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        pass  # keep the test output clean


@contextlib.contextmanager
def _serve(status: int) -> Iterator[int]:
    handler = type("Handler", (_HealthHandler,), {"status": status})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.server_address[1]
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def _run_check(argv: list[str], port: int) -> int:
    """Exit status of the health check's one-liner, pointed at ``port`` instead of 8000."""
    assert argv[:2] == ["python", "-c"], argv
    code = argv[2].replace("127.0.0.1:8000", f"127.0.0.1:{port}")
    # The container has no proxy; a proxy of the test machine must not swallow the request.
    env = {k: v for k, v in os.environ.items() if not k.lower().endswith("_proxy")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, env=env, timeout=30)
    return result.returncode


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_healthcheck_calls_the_health_endpoint(instructions: list[_Instruction]) -> None:
    argv = _healthcheck_argv(instructions)
    assert argv[:2] == ["python", "-c"]
    assert len(argv) == 3
    compile(argv[2], "<healthcheck>", "exec")
    assert HEALTH_URL in argv[2]
    assert "urllib" in argv[2]


@pytest.mark.parametrize(("status", "healthy"), [(200, True), (503, False), (500, False)])
def test_healthcheck_exit_status_follows_the_endpoint(
    instructions: list[_Instruction], status: int, healthy: bool
) -> None:
    argv = _healthcheck_argv(instructions)
    with _serve(status) as port:
        assert (_run_check(argv, port) == 0) is healthy


def test_healthcheck_fails_when_nothing_listens(instructions: list[_Instruction]) -> None:
    assert _run_check(_healthcheck_argv(instructions), _free_port()) != 0


# ---------------------------------------------------------------- .dockerignore


def test_dockerignore_excludes_venv_and_git(
    ignore_rules: list[tuple[bool, re.Pattern[str]]],
) -> None:
    for path in (
        ".venv",
        ".venv/bin/python",
        ".git",
        ".git/HEAD",
        "data/cardiopace.db",
        "data/secret_key",
        "cardiopace.env",
        "backend/cardiopace/__pycache__/cli.cpython-311.pyc",
        "backend/cardiopace.egg-info/PKG-INFO",
        ".pytest_cache/v/cache/lastfailed",
        ".mypy_cache/3.11/cache.db",
        ".ruff_cache/CACHEDIR.TAG",
        ".hypothesis/examples/x",
    ):
        assert _is_ignored(path, ignore_rules), f"{path} reaches the build context"


@pytest.mark.parametrize(
    ("patterns", "path", "ignored"),
    [
        (".venv", ".venv/lib/x.py", True),
        ("/.git/", ".git/HEAD", True),
        ("data", "backend/data/x", False),
        ("**/__pycache__", "a/b/__pycache__/c.pyc", True),
        ("**/*.py[cod]", "x.pyc", True),
        ("*.md\n!README.md", "README.md", False),
        ("*.md\n!README.md", "NOTES.md", True),
        ("# .venv", ".venv", False),
    ],
)
def test_dockerignore_matcher(patterns: str, path: str, ignored: bool) -> None:
    assert _is_ignored(path, _ignore_rules(patterns)) is ignored


# ---------------------------------------------------------------- tools and the real command


def test_hadolint_passes() -> None:
    hadolint = shutil.which("hadolint")
    if hadolint is None:
        pytest.skip("hadolint is not on PATH")
    result = subprocess.run([hadolint, str(DOCKERFILE)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def _cardiopace_exe() -> str:
    exe = Path(sys.executable).with_name("cardiopace")
    found = str(exe) if exe.is_file() else shutil.which("cardiopace")
    if found is None:
        pytest.skip("the cardiopace console script is not installed")
    return found


def _has_serve(exe: str) -> bool:
    result = subprocess.run([exe, "serve", "--help"], capture_output=True, timeout=60)
    return result.returncode == 0


def test_image_command_serves_health(instructions: list[_Instruction], tmp_path: Path) -> None:
    """Start the image's CMD (on a free loopback port, data in tmp_path) and health-check it."""
    exe = _cardiopace_exe()
    if not _has_serve(exe):
        pytest.skip("`cardiopace serve` does not exist yet")
    argv = _exec_form(_named(instructions, "CMD")[0].args)
    port = _free_port()
    data = tmp_path / "data"
    substitutes = {"0.0.0.0": "127.0.0.1", "8000": str(port), "/data": str(data)}
    command = [exe] + [substitutes.get(a, a) for a in argv[1:]]
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("CARDIOPACE_") and not k.lower().endswith("_proxy")
    }
    image_env = _env(instructions)
    env.update(
        CARDIOPACE_DATA_DIR=str(data),
        CARDIOPACE_HOST="127.0.0.1",
        CARDIOPACE_ALEMBIC_DIR=str(ROOT / "alembic"),
        CARDIOPACE_ALLOWED_ORIGINS=image_env["CARDIOPACE_ALLOWED_ORIGINS"],
    )
    # A file, not a pipe: nobody reads a pipe while polling, and a full one would stall the server.
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            command, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path
        )
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        deadline = time.monotonic() + 30
        while True:
            if proc.poll() is not None:
                output = log.read_text(errors="replace")
                pytest.fail(f"cardiopace serve exited with {proc.returncode}: {output}")
            try:
                with opener.open(f"http://127.0.0.1:{port}/api/health", timeout=2):
                    break
            except OSError:
                assert time.monotonic() < deadline, "no /api/health within 30 s"
                time.sleep(0.1)
        assert _run_check(_healthcheck_argv(instructions), port) == 0
        # docker-compose.yml promises that the key is generated into the volume on first start.
        assert (data / "secret_key").is_file(), "the service did not write its key to /data"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
