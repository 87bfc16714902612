"""The lock files agree with ``pyproject.toml``, with each other, and with what is installed.

``requirements/dev.txt`` and ``requirements/run.txt`` pin every package, hashes included
(``make lock``). The checks here are the ones a new release or a hand edit could break:

- every requirement of ``pyproject.toml`` (the dependencies, each extra a lock covers, and
  the build system's) is locked at a version its range allows;
- the two locks agree on every version they share;
- the environment the suite runs in holds exactly the locked versions, nothing more
  (skipped under ``make test-latest``, which installs the newest allowed on purpose,
  with ``CARDIOPACE_UNLOCKED=1``), and ``pip check``, pip's own resolver check, finds every
  installed package's requirements met.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
DEV_LOCK = ROOT / "requirements" / "dev.txt"
RUN_LOCK = ROOT / "requirements" / "run.txt"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))

RUN_EXTRAS = ("ble", "pdf", "postgres", "redis")
"""The extras ``requirements/run.txt`` covers (``requirements/lock.sh``)."""

_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")
_HASH = re.compile(r"--hash=sha256:[0-9a-f]{64}")


def _read_lock(path: Path) -> dict[str, tuple[Version, int]]:
    """``{canonical name: (version, number of hashes)}`` of a requirements lock."""
    pins: dict[str, tuple[Version, int]] = {}
    name: str | None = None
    for line in path.read_text(encoding="utf-8").splitlines():
        m = _PIN.match(line)
        if m:
            name = canonicalize_name(m.group(1))
            assert name not in pins, f"{path.name}: {name} is pinned twice"
            pins[name] = (Version(m.group(2)), 0)
        if name is not None and _HASH.search(line):
            version, n = pins[name]
            pins[name] = (version, n + len(_HASH.findall(line)))
        if not line.rstrip().endswith("\\"):
            name = None
    return pins


DEV = _read_lock(DEV_LOCK)
RUN = _read_lock(RUN_LOCK)


def _requirements(extras: tuple[str, ...]) -> list[Requirement]:
    project = PYPROJECT["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in extras:
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    reqs += [Requirement(r) for r in PYPROJECT["build-system"]["requires"]]
    return reqs


@pytest.mark.parametrize(
    ("lock", "extras"),
    [
        (DEV, tuple(PYPROJECT["project"]["optional-dependencies"])),
        (RUN, RUN_EXTRAS),
    ],
    ids=["dev", "run"],
)
def test_every_requirement_is_locked_within_its_range(
    lock: dict[str, tuple[Version, int]], extras: tuple[str, ...]
) -> None:
    outside = []
    for req in _requirements(extras):
        name = canonicalize_name(req.name)
        assert name in lock, f"{req} is not locked: run `make lock`"
        version = lock[name][0]
        if not req.specifier.contains(version, prereleases=True):
            outside.append(f"{name}=={version} is outside {req}")
    assert not outside, "; ".join(outside) + " (run `make lock`)"


def test_every_pin_has_hashes() -> None:
    for lock, path in ((DEV, DEV_LOCK), (RUN, RUN_LOCK)):
        unhashed = sorted(name for name, (_, n) in lock.items() if n == 0)
        assert not unhashed, f"{path.name}: no hash for {unhashed}"


def test_the_run_lock_is_the_dev_lock_s_versions() -> None:
    assert RUN, "requirements/run.txt pins nothing"
    differ = {n: (str(v), str(DEV[n][0]) if n in DEV else None) for n, (v, _) in RUN.items()}
    assert {n: d for n, d in differ.items() if d[0] != d[1]} == {}


@pytest.mark.skipif(
    os.environ.get("CARDIOPACE_UNLOCKED") == "1",
    reason="make test-latest installs the newest allowed versions, not the lock",
)
def test_the_environment_is_exactly_the_dev_lock() -> None:
    installed = {
        canonicalize_name(d.metadata["Name"]): Version(d.version)
        for d in importlib.metadata.distributions()
    }
    installed.pop("cardiopace")
    locked = {name: version for name, (version, _) in DEV.items()}
    assert installed == locked, "the environment differs from the lock: `make clean test`"


def test_pip_finds_every_installed_requirement_met() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "pip", "check"], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stdout + r.stderr
