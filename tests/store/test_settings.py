"""Settings: environment, derived defaults, the generated secret key, validation."""

from __future__ import annotations

import stat
from pathlib import Path
from typing import Any

import pytest
from pydantic import SecretStr, ValidationError

from cardiopace.settings import SECRET_KEY_FILE, SecretKeyError, Settings, get_settings


def test_defaults(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    s = Settings()
    assert s.data_dir == tmp_path / "data"
    assert s.database_url == f"sqlite:///{tmp_path / 'data' / 'cardiopace.db'}"
    assert (s.host, s.port) == ("127.0.0.1", 8000)
    assert s.allowed_origins == ["http://127.0.0.1:8000", "http://localhost:8000"]
    assert s.secret_key is None
    assert not (tmp_path / "data").exists()  # constructing touches no file


def test_env_prefix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CARDIOPACE_DATA_DIR", str(tmp_path / "d"))
    monkeypatch.setenv("CARDIOPACE_HOST", "0.0.0.0")
    monkeypatch.setenv("CARDIOPACE_PORT", "9001")
    monkeypatch.setenv("CARDIOPACE_ALLOWED_ORIGINS", "https://clinic.example, http://x:1/")
    monkeypatch.setenv("PORT", "1")  # unprefixed: ignored
    monkeypatch.setenv("CARDIOPACE_ALEMBIC_DIR", "/x")  # prefixed but not a field: ignored
    s = Settings()
    assert s.data_dir == tmp_path / "d"
    assert s.database_url.endswith("/d/cardiopace.db")
    assert (s.host, s.port) == ("0.0.0.0", 9001)
    assert s.allowed_origins == ["https://clinic.example", "http://x:1"]
    monkeypatch.setenv("CARDIOPACE_ALLOWED_ORIGINS", '["http://a:2"]')
    monkeypatch.setenv("CARDIOPACE_DATABASE_URL", "postgresql+psycopg://u@db/cardiopace")
    s = Settings()
    assert s.allowed_origins == ["http://a:2"]
    assert s.database_url == "postgresql+psycopg://u@db/cardiopace"
    get_settings.cache_clear()
    try:
        assert get_settings() is get_settings()
        assert get_settings().port == 9001
    finally:
        get_settings.cache_clear()


def test_secret_key_generated_once(tmp_path: Path) -> None:
    s = Settings(data_dir=tmp_path / "data")
    key = s.get_secret_key().get_secret_value()
    path = tmp_path / "data" / SECRET_KEY_FILE
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(key) >= 64  # token_urlsafe(48): 64 characters
    assert s.get_secret_key().get_secret_value() == key
    assert Settings(data_dir=tmp_path / "data").get_secret_key().get_secret_value() == key
    assert path.read_text().strip() == key
    assert [p.name for p in path.parent.iterdir()] == [SECRET_KEY_FILE]  # no temp file left
    for text in (repr(s), str(s), repr(s.get_secret_key()), s.model_dump_json()):
        assert key not in text


def test_given_secret_key_wins_and_is_hidden(tmp_path: Path) -> None:
    secret = "k" * 40
    s = Settings(data_dir=tmp_path, secret_key=SecretStr(secret))
    assert s.get_secret_key().get_secret_value() == secret
    assert secret not in repr(s)
    assert not (tmp_path / SECRET_KEY_FILE).exists()


def test_short_secret_key_rejected_without_echo(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CARDIOPACE_SECRET_KEY", "hunter2-hunter2")
    with pytest.raises(ValidationError, match="at least 32 characters") as err:
        Settings()
    assert "hunter2" not in str(err.value)


def test_unusable_secret_key_file(tmp_path: Path) -> None:
    (tmp_path / SECRET_KEY_FILE).write_text("short\n")
    with pytest.raises(SecretKeyError, match="holds 5 characters"):
        Settings(data_dir=tmp_path).get_secret_key()


@pytest.mark.parametrize("port", [0, -1, 65536, "http"])
def test_bad_port_rejected(port: object, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CARDIOPACE_PORT", str(port))
    with pytest.raises(ValidationError, match="port"):
        Settings()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("allowed_origins", ["http://a/path"], "no path"),
        ("allowed_origins", ["*"], "http\\(s\\)://host"),
        ("database_url", "not a url", "database_url must be a SQLAlchemy URL"),
        ("host", "a b", "host must be"),
        ("bogus", 1, "Extra inputs"),
    ],
)
def test_validation_messages(field: str, value: Any, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        Settings(**{field: value})
