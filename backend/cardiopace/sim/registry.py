"""Virtual subjects by name, shared by the CLI and the benchmark.

The controllers are built by name in :mod:`cardiopace.science.registry`.

A researcher who brings their own model passes ``--plant module:factory``: the factory is
imported and called with no arguments, and must return an object following
:class:`cardiopace.sim.subjects.Plant` (``hr_rest``, ``reset(seed) -> hr``,
``step(er_hz, dt) -> hr``, optionally ``true_hr``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from cardiopace.science.errors import InvalidInputError
from cardiopace.sim.human import HumanActuation
from cardiopace.sim.sensors import SensorLevelPlant
from cardiopace.sim.subjects import Plant, switch_model

__all__ = ["load_plant_factory", "make_plant"]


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
