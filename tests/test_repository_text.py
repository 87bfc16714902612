"""The repository describes the present and stands alone.

History belongs to ``CHANGELOG.md`` and the records of ``docs/decisions/``: no other tracked
file speaks of stops or issue numbers. And no tracked file cites a path outside the
repository (the thesis's facts are in ``docs/thesis.md``).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# built from parts, so that this file does not match itself
HISTORY = re.compile("|".join(["this " + "stop", "until " + "this", "issue " + "#"]), re.I)
OUTSIDE = re.compile("|".join([r"\.\./" + "shared", "thesis-" + "facts", "/work/" + "shared"]))
HISTORY_KEPT = ("CHANGELOG.md", "docs/decisions/")


def _tracked_text_files() -> list[Path]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, text=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git work tree")
    files = []
    for name in filter(None, out.split("\0")):
        path = ROOT / name
        if not path.is_file():
            continue
        head = path.read_bytes()[:8192]
        if b"\0" in head:
            continue  # binary
        files.append(path)
    return files


def _hits(pattern: re.Pattern[str], skip: tuple[str, ...] = ()) -> list[str]:
    found = []
    for path in _tracked_text_files():
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(skip):
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        for n, line in enumerate(text.splitlines(), start=1):
            if pattern.search(line):
                found.append(f"{rel}:{n}: {line.strip()[:100]}")
    return found


def test_no_file_but_the_changelog_and_the_decisions_speaks_of_history() -> None:
    assert _hits(HISTORY, HISTORY_KEPT) == []


def test_no_file_cites_a_path_outside_the_repository() -> None:
    assert _hits(OUTSIDE) == []
