"""The code's size: no module over 700 lines, no function over 80.

A long module or function is where a newcomer gets lost: each is split into named steps
(docs/architecture.md, "House style"). A declarative table may run longer when it is only
data; each such exception is listed below with its reason.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "backend" / "cardiopace"
MAX_MODULE_LINES = 700
MAX_FUNCTION_LINES = 80

# "path:function": why it may be longer (data only)
LONG_TABLES: dict[str, str] = {}


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_no_module_is_over_700_lines() -> None:
    long = {
        str(p.relative_to(PACKAGE)): n
        for p in _modules()
        if (n := p.read_text().count("\n")) > MAX_MODULE_LINES
    }
    assert long == {}


def test_no_function_is_over_80_lines() -> None:
    long = {}
    for p in _modules():
        rel = str(p.relative_to(PACKAGE))
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = (node.end_lineno or node.lineno) - node.lineno + 1
                key = f"{rel}:{node.name}"
                if n > MAX_FUNCTION_LINES and key not in LONG_TABLES:
                    long[key] = n
    assert long == {}


def test_every_allowed_table_still_exists_and_is_long() -> None:
    """An exception that no longer applies is removed, not kept."""
    found = set()
    for p in _modules():
        rel = str(p.relative_to(PACKAGE))
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = (node.end_lineno or node.lineno) - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    found.add(f"{rel}:{node.name}")
    assert set(LONG_TABLES) <= found
