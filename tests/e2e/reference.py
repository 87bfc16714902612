"""The closed-loop reference (the controller benchmark's loop) for the end-to-end bounds.

The service runs the same virtual subject (thesis switch model, the human actuation model,
the sensor-level pipeline) with the same controller, and the same rate limit that the safety
rules impose in an HR protocol (a rise of 0.1 Hz per tick, a fall of 0.5 Hz).
``run_closed_loop`` of :mod:`cardiopace.sim.loop` measures that set-up in-process; the
service must track about as well. It is scored here on the *measured* HR, as the service's
log holds only what the sensors saw.
"""

from __future__ import annotations

import numpy as np

from cardiopace.runtime.session.config import MAX_FALL_HZ as _MAX_FALL_HZ
from cardiopace.science.presets import exercise_spec
from cardiopace.science.registry import make_controller
from cardiopace.sim.loop import run_closed_loop
from cardiopace.sim.registry import make_plant

MARGIN_FACTOR = 1.25
"""The service may be 25 % worse than the in-process loop: it measures HR from batches of
R-R beats with 2 s of latency, its subject's noise is a different draw, and the rest phase
runs with the loop in advisory mode until the test switches it on."""
MARGIN_BPM = 1.0


def reference_rmse(subject: str, exercise: str, controller: str, seed: int = 0) -> float:
    """RMSE (bpm) of measured HR against HR_T of the in-process loop."""
    plant = make_plant(subject, exercise, human=True, sensors=True, seed=seed)
    r = run_closed_loop(
        plant,
        make_controller(controller),
        band=exercise_spec(exercise).band,
        max_step_hz=0.1,
        max_fall_hz=_MAX_FALL_HZ,
        seed=seed,
    )
    # the service's log scores the rows after the profile's start (each row's HR is the
    # mean of the period before it), not the resting HR at the start that the benchmark
    # counts: leave tick 0 out, so that both score the same samples
    err = r.hr_meas[1:] - r.hr_target[1:]
    return float(np.sqrt(np.nanmean(err**2)))


def bound(subject: str, exercise: str, controller: str) -> float:
    """The end-to-end RMSE bound, bpm."""
    return MARGIN_FACTOR * reference_rmse(subject, exercise, controller) + MARGIN_BPM
