"""Wall-clock timing of the science core: H∞ design time and ER-estimator throughput.

The core reads no clock; these helpers time it from outside (``cardiopace bench-core``,
:mod:`cardiopace.bench.core`).
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import ArrayLike

from cardiopace.runtime.design_worker import WORKER_EXECUTOR, start_worker
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.exercise_rate import estimate_er
from cardiopace.science.hinf import design_hinf
from cardiopace.science.presets import MEAN_MODEL

__all__ = ["benchmark_design", "time_estimate_er"]


def benchmark_design(
    n: int = 50, theta: ArrayLike = MEAN_MODEL, *, in_process: bool = False
) -> dict[str, float]:
    """Time ``n`` designs on ``theta`` (default the mean model).

    Parameters
    ----------
    n : int
        Number of timed designs, >= 1.
    theta : array_like, shape (4,)
        Design model.
    in_process : bool
        Time the in-process synthesis instead of the worker round trip.

    Returns
    -------
    dict
        ``startup_ms`` (worker start, 0 in-process), ``first_ms`` (the first timed
        design: on a worker just started, it shows whether the worker's warm-up took the
        one-off set-up cost), ``median_ms``, ``p95_ms``, ``min_ms``, ``max_ms`` and ``n``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InvalidInputError(f"n must be an int >= 1, got {n!r}")
    executor = None if in_process else WORKER_EXECUTOR
    startup_ms = 0.0
    if not in_process:
        t0 = time.perf_counter()
        start_worker()
        startup_ms = (time.perf_counter() - t0) * 1e3
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        design_hinf(theta, executor=executor)
        times[i] = (time.perf_counter() - t0) * 1e3
    return {
        "n": float(n),
        "startup_ms": startup_ms,
        "first_ms": float(times[0]),
        "median_ms": float(np.median(times)),
        "p95_ms": float(np.percentile(times, 95)),
        "min_ms": float(np.min(times)),
        "max_ms": float(np.max(times)),
    }


def time_estimate_er(acc: ArrayLike, fs: float, band: tuple[float, float]) -> float:
    """Wall time of one batch :func:`~cardiopace.science.exercise_rate.estimate_er`, s.

    Parameters
    ----------
    acc : array_like, shape (n, 3)
        Accelerometer samples.
    fs : float, Hz
        Sample rate.
    band : tuple of float, Hz
        ER band.
    """
    t0 = time.perf_counter()
    estimate_er(acc, fs, band)
    return time.perf_counter() - t0
