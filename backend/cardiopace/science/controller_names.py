"""The HR controllers' names, in one place, with nothing heavy to import.

:data:`cardiopace.science.registry.CONTROLLERS` builds them; the API's schema and the CLI's
choices take the names from here (a test checks the registry has exactly these).
"""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["CONTROLLER_NAMES", "ControllerName"]

ControllerName = Literal[
    "adaptive-hinf",
    "adaptive-hinf-2dof",
    "adaptive-hinf-preview",
    "fixed-hinf",
    "pi",
    "mpc",
    "mpc-causal",
]
CONTROLLER_NAMES: tuple[str, ...] = get_args(ControllerName)
