"""Names for controllers and virtual subjects, shared by the CLI and the benchmark.

A researcher who brings their own model passes ``--plant module:factory``: the factory is
imported and called with no arguments, and must return an object following
:class:`cardiopace.sim.subjects.Plant` (``hr_rest``, ``reset(seed) -> hr``,
``step(er_hz, dt) -> hr``, optionally ``true_hr``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from cardiopace.science.controllers import (
    REFERENCE_TAU_S,
    AdaptiveHinfController,
    Controller,
    FixedHinfController,
    PiController,
    ReferenceFilter,
)
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.mpc import MpcController
from cardiopace.sim.human import HumanActuation
from cardiopace.sim.sensors import SensorLevelPlant
from cardiopace.sim.subjects import Plant, switch_model

__all__ = [
    "CONTROLLERS",
    "load_plant_factory",
    "make_controller",
    "make_plant",
]

#: Ticks of preview of the H∞ preview form: one, the loop's input delay (HR answers the
#: cadence of the period before, ``u[t-1]`` in the ARX regressor), so that the prefiltered
#: target starts to move when a cue can first act on the step.
HINF_LEAD_TICKS = 1

CONTROLLERS: dict[str, Callable[[], Controller]] = {
    "adaptive-hinf": AdaptiveHinfController,
    "adaptive-hinf-2dof": lambda: AdaptiveHinfController(
        reference=ReferenceFilter(REFERENCE_TAU_S), name="adaptive-hinf-2dof"
    ),
    "adaptive-hinf-preview": lambda: AdaptiveHinfController(
        reference=ReferenceFilter(REFERENCE_TAU_S, HINF_LEAD_TICKS), name="adaptive-hinf-preview"
    ),
    "fixed-hinf": FixedHinfController,
    "pi": PiController,
    "mpc": MpcController,
    "mpc-causal": lambda: MpcController(preview=False),
}
"""Controllers by name (the oracle is the benchmark's, not here). Causal: ``adaptive-hinf``
(the thesis's form), ``adaptive-hinf-2dof`` (the same law behind a reference prefilter that
reads HR_T up to now), ``fixed-hinf``, ``pi``, ``mpc-causal``. With preview of the protocol:
``adaptive-hinf-preview`` (the prefilter fed one tick ahead) and ``mpc``."""


def make_controller(name: str) -> Controller:
    """A new controller by name (see :data:`CONTROLLERS`)."""
    try:
        return CONTROLLERS[name]()
    except KeyError:
        names = ", ".join(CONTROLLERS)
        raise InvalidInputError(f"controller must be one of {names}, got {name!r}") from None


def load_plant_factory(spec: str) -> Callable[[], Plant]:
    """Import ``module:factory`` and return the factory (checked to be callable)."""
    mod_name, sep, attr = spec.partition(":")
    if not sep or not mod_name or not attr:
        raise InvalidInputError(f"--plant must look like module:factory, got {spec!r}")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise InvalidInputError(f"--plant: cannot import module {mod_name!r}: {exc}") from exc
    factory = getattr(mod, attr, None)
    if not callable(factory):
        raise InvalidInputError(f"--plant: {mod_name!r} has no callable {attr!r}")
    return factory  # type: ignore[no-any-return]


def make_plant(
    subject: str,
    exercise: str,
    *,
    noise: bool = False,
    human: bool = False,
    sensors: bool = False,
    plant: str | None = None,
    seed: int = 0,
) -> Plant:
    """A virtual subject: a thesis switch model (or ``plant``'s factory), optionally wrapped.

    Wrapping order: the human follows the cue (``human``), and the sensors observe what
    the human does and what the heart does (``sensors``).
    """
    if plant is not None:
        factory = load_plant_factory(plant)
        try:
            p: Plant = factory()
        except Exception as exc:  # the researcher's code: say whose failure it is
            raise InvalidInputError(
                f"--plant: {plant}() failed ({type(exc).__name__}: {exc}); it must take no "
                "argument and return a Plant (README, 'Bring your own subject')"
            ) from exc
        for attr in ("reset", "step", "hr_rest"):
            if not hasattr(p, attr):
                raise InvalidInputError(f"--plant: the factory's object has no {attr!r}")
    else:
        p = switch_model(subject, exercise, noise=noise)
    if human:
        p = HumanActuation.for_exercise(p, exercise, seed=seed)
    if sensors:
        p = SensorLevelPlant(p, exercise, seed=seed)
    return p
