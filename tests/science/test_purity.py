"""The science core's promise, checked on its source: no I/O, no clock, no processes.

Every import in ``backend/cardiopace/science/`` (module level and inside functions, read
with :mod:`ast`) must be numerical (numpy, scipy, python-control and its SLICOT, the OSQP
solver of the MPC), a computational module of the standard library, or the core's own.
And the shell's ``runtime/`` and ``api/`` build nothing from the benchmarks' ``sim/``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "backend" / "cardiopace"
SCIENCE = PACKAGE / "science"

NUMERICAL = {"numpy", "scipy", "control", "slycot", "osqp"}
"""Third-party packages the core computes with (OSQP: the MPC's quadratic programs)."""

STDLIB_PURE = {
    "__future__",
    "abc",
    "bisect",
    "cmath",
    "collections",
    "csv",  # parses lines the caller read (``csv.reader`` on a list of strings)
    "dataclasses",
    "enum",
    "functools",
    "itertools",
    "math",
    "re",
    "typing",
    "warnings",
}
"""Standard-library modules that compute and touch nothing outside the process."""

FORBIDDEN = {
    "asyncio",
    "multiprocessing",
    "os",
    "socket",
    "subprocess",
    "threading",
    "time",
}
"""What the core's promise rules out by name (the allowed list already excludes them)."""


def _modules(root: Path) -> list[Path]:
    return sorted(root.rglob("*.py"))


def _imports(path: Path, source: str | None = None) -> Iterator[tuple[int, str]]:
    """``(line, absolute module name)`` of every import in ``path`` (or in ``source``, as
    if it were that file), imports inside functions and classes included."""
    text = path.read_text(encoding="utf-8") if source is None else source
    tree = ast.parse(text, filename=str(path))
    package = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1])
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            parts = package.split(".")
            base = parts[: len(parts) - node.level + 1] if node.level else []
            module = ".".join([*base, node.module] if node.module else base)
            for alias in node.names:  # the name may be a submodule: `from . import sim`
                yield node.lineno, f"{module}.{alias.name}"


def _allowed_in_core(name: str) -> bool:
    top = name.split(".")[0]
    if name == "cardiopace.science" or name.startswith("cardiopace.science."):
        return True
    return top in NUMERICAL or top in STDLIB_PURE


@pytest.mark.parametrize("path", _modules(SCIENCE), ids=lambda p: p.name)
def test_science_module_imports_only_numerics_and_the_core(path: Path) -> None:
    bad = [
        f"{path.name}:{line}: {name}"
        for line, name in _imports(path)
        if not _allowed_in_core(name) or name.split(".")[0] in FORBIDDEN
    ]
    assert not bad, "the science core imports outside its promise:\n" + "\n".join(bad)


def test_the_check_sees_nested_and_relative_imports() -> None:
    # the walk finds imports inside a function body, and a relative import resolves
    # against the module's package
    src = "def f():\n    import time\n    from . import hinf\n    from .. import sim\n"
    names = {n for _, n in _imports(SCIENCE / "any.py", src)}
    assert names == {"time", "cardiopace.science.hinf", "cardiopace.sim"}
    assert not _allowed_in_core("time") and not _allowed_in_core("cardiopace.sim")


@pytest.mark.parametrize("part", ["runtime", "api"])
def test_the_shell_builds_nothing_from_sim(part: str) -> None:
    bad = [
        f"{path.relative_to(PACKAGE)}:{line}: {name}"
        for path in _modules(PACKAGE / part)
        for line, name in _imports(path)
        if name == "cardiopace.sim" or name.startswith("cardiopace.sim.")
    ]
    assert not bad, f"{part}/ imports from cardiopace.sim:\n" + "\n".join(bad)
