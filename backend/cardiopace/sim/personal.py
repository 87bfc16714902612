"""The personal-model start on a virtual subject: its identification session and controller.

:func:`identification_record` simulates the identification session of a subject of
:func:`cardiopace.sim.cohort.sample_cohort`: 5 min rest at ER = 0, then the thesis's 20-bit
PRBS (:func:`cardiopace.science.prbs.prbs_signal`, 60-s bits between the exercise's two
levels), cued to the human model of :mod:`cardiopace.sim.human` (reaction delay, lag,
cadence wander, estimator error), logged per 10-s tick as the service logs it.
:class:`StartFromTheta` is the adaptive H∞ controller started from a personal ARX(2,2)
``theta`` (its RLS and first design; ``ControlContext.theta0``), as the service starts it
for a subject with a stored personal model. The benchmark that compares both starts is
:mod:`cardiopace.bench.personal`.

References
----------
Thesis, section "Indirect Adaptive H∞ Controller" (the mean model as the RLS's and first
design's starting point) and chapter "Estimation and Control of Oxygen Consumption"
(the PRBS identification session).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cardiopace.science.controllers import ControlContext
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hinf_control import AdaptiveHinfController
from cardiopace.science.prbs import prbs_signal
from cardiopace.science.presets import TS
from cardiopace.science.profile import THESIS_REST_S
from cardiopace.sim.cohort import ArxSubject
from cardiopace.sim.human import HumanActuation

__all__ = ["StartFromTheta", "identification_record"]


class StartFromTheta(AdaptiveHinfController):
    """The adaptive H∞ controller, started from a given ``theta0`` instead of the context's.

    :func:`~cardiopace.sim.loop.run_closed_loop` builds the
    :class:`~cardiopace.science.controllers.ControlContext` with the default
    ``theta0 = MEAN_MODEL``; this subclass replaces it at :meth:`reset`, as the service
    does when a subject has a stored personal model.
    """

    name = "adaptive-hinf-personal"

    def __init__(self, theta0: Sequence[float], **kwargs: Any) -> None:
        super().__init__(**kwargs)
        th = tuple(float(v) for v in theta0)
        if len(th) != 4 or not all(math.isfinite(v) for v in th):
            raise InvalidInputError(f"theta0 must be 4 finite numbers, got {theta0!r}")
        self._theta0 = (th[0], th[1], th[2], th[3])

    def reset(self, context: ControlContext) -> None:
        super().reset(replace(context, theta0=self._theta0))


def identification_record(
    subject: ArxSubject,
    exercise: str,
    *,
    seed: int = 0,
    ts: float = TS,
    rest_s: float = THESIS_REST_S,
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Simulate a PRBS identification session of ``subject``; return ``(er, hr, hr_rest)``.

    ``er[k]`` (Hz) is ER_est over the period ending at tick ``k`` and ``hr[k]`` (bpm) the
    measured HR at tick ``k`` (``k = 0`` is the start of the rest phase, ``er[0] = 0``);
    ``hr_rest`` is the mean measured HR of the rest phase. The human follows the cues
    with the default parameters of ``exercise`` (:mod:`cardiopace.sim.human`).
    """
    cues = np.concatenate([np.zeros(round(rest_s / ts)), prbs_signal(exercise, ts=ts)])
    plant = HumanActuation.for_exercise(subject, exercise, seed=seed)
    hr = [plant.reset(seed)]
    er = [0.0]
    for cue in cues:
        hr.append(plant.step(float(cue), ts))
        er.append(plant.er_est)
    n_rest = round(rest_s / ts)
    hr_rest = float(np.mean(hr[1 : n_rest + 1]))
    return np.asarray(er), np.asarray(hr), hr_rest
