"""The HR controllers by name: what the service, the CLI and the benchmarks build.

The names alone are in :mod:`cardiopace.science.controller_names`. The H∞ controllers
design through the :class:`~cardiopace.science.hinf.DesignExecutor` their builder injects
(the service's is the warm worker process of :mod:`cardiopace.runtime.design_worker`);
without one they design in the caller's process.
"""

from __future__ import annotations

from collections.abc import Callable

from cardiopace.science.controllers import (
    REFERENCE_TAU_S,
    Controller,
    PiController,
    ReferenceFilter,
)
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hinf import DesignExecutor
from cardiopace.science.hinf_control import AdaptiveHinfController, FixedHinfController
from cardiopace.science.mpc import MpcController

__all__ = ["CONTROLLERS", "HINF_LEAD_TICKS", "make_controller"]

HINF_LEAD_TICKS = 1
"""Ticks of preview of the H∞ preview form: one, the loop's input delay (HR answers the
cadence of the period before, ``u[t-1]`` in the ARX regressor), so that the prefiltered
target starts to move when a cue can first act on the step."""

ControllerFactory = Callable[[DesignExecutor | None], Controller]

CONTROLLERS: dict[str, ControllerFactory] = {
    "adaptive-hinf": lambda ex: AdaptiveHinfController(executor=ex),
    "adaptive-hinf-2dof": lambda ex: AdaptiveHinfController(
        reference=ReferenceFilter(REFERENCE_TAU_S), name="adaptive-hinf-2dof", executor=ex
    ),
    "adaptive-hinf-preview": lambda ex: AdaptiveHinfController(
        reference=ReferenceFilter(REFERENCE_TAU_S, HINF_LEAD_TICKS),
        name="adaptive-hinf-preview",
        executor=ex,
    ),
    "fixed-hinf": lambda ex: FixedHinfController(executor=ex),
    "pi": lambda ex: PiController(),
    "mpc": lambda ex: MpcController(),
    "mpc-causal": lambda ex: MpcController(preview=False),
}
"""Controller factories by name, each called with the design executor (the oracle is the
benchmark's, not here). Causal: ``adaptive-hinf`` (the thesis's form),
``adaptive-hinf-2dof`` (the same law behind a reference prefilter that reads HR_T up to
now), ``fixed-hinf``, ``pi``, ``mpc-causal``. With preview of the protocol:
``adaptive-hinf-preview`` (the prefilter fed one tick ahead) and ``mpc``."""


def make_controller(name: str, *, executor: DesignExecutor | None = None) -> Controller:
    """A new controller by name (see :data:`CONTROLLERS`).

    Parameters
    ----------
    name : str
        One of :data:`CONTROLLERS`.
    executor : DesignExecutor, optional
        Runs the H∞ designs under their deadline; None: in this process, no deadline.

    Raises
    ------
    InvalidInputError
        If ``name`` is not a controller's.
    """
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        names = ", ".join(CONTROLLERS)
        raise InvalidInputError(f"controller must be one of {names}, got {name!r}") from None
    return factory(executor)
