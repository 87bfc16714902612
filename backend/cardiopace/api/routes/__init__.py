"""The REST routers, one module per resource; each exports ``router`` with its own prefix."""

from __future__ import annotations

__all__: list[str] = []
