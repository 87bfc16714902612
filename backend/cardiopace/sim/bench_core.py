"""The science core's benchmark: ER-estimator throughput and H∞ design time.

Run it as ``cardiopace bench-core`` (``--json`` for machine-readable output). It is a
benchmark, not a test: the machine is shared and noisy, so it repeats each measurement
and reports the best run for throughput (the least disturbed one) and the median and
95th percentile for design time.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.exercise_rate import estimate_er
from cardiopace.science.hinf import benchmark_design
from cardiopace.science.presets import exercise_spec
from cardiopace.sim.accelerometer import cadence_constant, synth_rhythmic_acc

__all__ = ["run_bench_core"]

_FS = 50.0


def run_bench_core(
    *, er_seconds: float = 3600.0, designs: int = 50, seed: int = 0, repeats: int = 3
) -> dict[str, Any]:
    """Measure ER throughput on ``er_seconds`` of synthetic data and time ``designs`` designs.

    Returns
    -------
    dict
        ``er_data_s``, ``er_wall_s`` (best of ``repeats``), ``er_realtime_x``,
        ``er_wall_s_per_hour``, ``designs``, ``design_median_ms``, ``design_p95_ms``,
        ``design_first_ms`` (worker start-up plus first design).
    """
    if not (er_seconds >= 10.0):
        raise InvalidInputError(f"er_seconds must be >= 10 s, got {er_seconds}")
    if designs < 1:
        raise InvalidInputError(f"designs must be >= 1, got {designs}")
    rng = np.random.default_rng(seed)
    rec = synth_rhythmic_acc(cadence_constant(1.0, er_seconds, _FS), _FS, rng, snr_db=10.0)
    band = exercise_spec("cycling").band
    walls = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        estimate_er(rec.acc, _FS, band)
        walls.append(time.perf_counter() - t0)
    wall = min(walls)
    d = benchmark_design(designs)
    return {
        "er_data_s": er_seconds,
        "er_wall_s": wall,
        "er_realtime_x": er_seconds / wall,
        "er_wall_s_per_hour": wall * 3600.0 / er_seconds,
        "designs": designs,
        "design_median_ms": d["median_ms"],
        "design_p95_ms": d["p95_ms"],
        "design_first_ms": d["startup_ms"],
    }
