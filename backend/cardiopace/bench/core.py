"""The science core's benchmark: ER-estimator throughput and H∞ design time.

Run it as ``cardiopace bench-core`` (``--json`` for machine-readable output). It is a
benchmark, not a test: the machine is shared and noisy, so it repeats each measurement
and reports the best run for throughput (the least disturbed one) and the median and
95th percentile for design time.
"""

from __future__ import annotations

import math
import time
from typing import Any

import control
import numpy as np
from numpy.typing import NDArray

from cardiopace.bench.core_timing import benchmark_design
from cardiopace.runtime.design_worker import WORKER_EXECUTOR, start_worker
from cardiopace.science._checks import finite_or_none
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.exercise_rate import estimate_er
from cardiopace.science.hinf import design_hinf
from cardiopace.science.hinf_loop import THESIS_EQ18, loop_checks
from cardiopace.science.presets import MEAN_MODEL, TS, exercise_spec
from cardiopace.sim.accelerometer import cadence_constant, cadence_steps, synth_rhythmic_acc

__all__ = ["compare_with_thesis_controller", "er_accuracy", "run_bench_core"]

_EXERCISES = ("walking", "cycling", "rowing")
_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)


def _lock_time(
    t: NDArray[np.float64],
    er: NDArray[np.float64],
    truth: NDArray[np.float64],
    t0: float,
    t1: float,
    tol: float = 0.03,
) -> float:
    """Seconds from t0 to the first output after which every output before t1 is within tol."""
    sel = np.flatnonzero((t >= t0) & (t < t1))
    bad = np.flatnonzero(np.abs(er[sel] - truth[sel]) > tol * truth[sel])
    if bad.size == 0:
        return float(t[sel[0]] - t0)
    if bad[-1] == sel.size - 1:
        return math.inf
    return float(t[sel[bad[-1] + 1]] - t0)


def er_accuracy(
    snr_db: float, seeds: int = 4, seconds: float = 40.0, lock_tol: float = 0.03
) -> dict[str, float | None]:
    """ER estimator accuracy on synthetic signals with known cadence.

    Constant cadences at the edges, quarters and middle of each exercise's band
    (``seeds`` random phases, rotations and noise each), and 20 % steps up and down at the
    bottom, top and middle of each band (15 s per level). Errors are relative to the true
    cadence, counted from 5 s after the start or a step. A lock time is the time to the
    first output after which every output of that level is within ``lock_tol`` of the truth; it
    is None (never) when the last output of a level is still outside.
    """
    errs, ratios, start_locks, step_locks = [], [], [], []
    for ex_i, name in enumerate(_EXERCISES):
        lo, hi = exercise_spec(name).band
        for k, frac in enumerate(_FRACTIONS):
            f = lo + frac * (hi - lo)
            for seed in range(seeds):
                rng = np.random.default_rng([seed, k, ex_i, 11])
                rec = synth_rhythmic_acc(cadence_constant(f, seconds, _FS), _FS, rng, snr_db=snr_db)
                t, er = estimate_er(rec.acc, _FS, (lo, hi))
                truth = rec.cadence_hz[np.round(t * _FS).astype(int)]
                start_locks.append(_lock_time(t, er, truth, 0.0, math.inf, lock_tol))
                sel = t >= 5.0
                errs.append(np.abs(er[sel] - truth[sel]) / truth[sel])
                ratios.append(er[sel] / truth[sel])
        mid = 0.5 * (lo + hi)
        # 20 % steps up and down, including back to each edge of the band
        sequences = (
            [lo, 1.2 * lo, 1.44 * lo, 1.2 * lo, lo],
            [hi, hi / 1.2, hi / 1.44, hi / 1.2, hi],
            [mid, 1.2 * mid, mid, mid / 1.2, mid],
        )
        for k, levels in enumerate(sequences):
            for seed in range(seeds):
                rng = np.random.default_rng([seed, k, ex_i, 13])
                cad = cadence_steps(levels, 15.0, _FS)
                rec = synth_rhythmic_acc(cad, _FS, rng, snr_db=snr_db)
                t, er = estimate_er(rec.acc, _FS, (lo, hi))
                truth = cad[np.round(t * _FS).astype(int)]
                step_locks += [
                    _lock_time(t, er, truth, i * 15.0, (i + 1) * 15.0, lock_tol)
                    for i in range(1, len(levels))
                ]
    e = np.concatenate(errs)
    r = np.concatenate(ratios)
    octave = np.mean((r < 0.7) | (r > 1.4))
    return {
        "snr_db": snr_db,
        "lock_tol_pct": lock_tol * 100,
        "median_err_pct": float(np.median(e) * 100),
        "p95_err_pct": float(np.percentile(e, 95) * 100),
        "octave_err_pct": float(octave * 100),
        "start_lock_max_s": finite_or_none(float(np.max(start_locks))),
        "start_locked_within_5s_pct": float(np.mean(np.array(start_locks) <= 5.0) * 100),
        "step_lock_median_s": float(np.median(step_locks)),
        "step_lock_max_s": finite_or_none(float(np.max(step_locks))),
        "step_locked_within_5s_pct": float(np.mean(np.array(step_locks) <= 5.0) * 100),
        "runs": float(len(start_locks)),
        "steps": float(len(step_locks)),
    }


def compare_with_thesis_controller() -> dict[str, float]:
    """This project's mean-model design against the thesis's printed controller (Eq18).

    Returns the ratio |K_ours| / |K_thesis| at 1e-3, 1e-2 and 0.1 rad/s, the largest
    phase difference above 1e-3 rad/s, both loops' overshoot, settling time and
    steady-state error on the mean model, and the RMS difference of the two closed-loop
    unit-step responses over one hour.
    """
    start_worker()  # a cold worker would make the deadline-bound design fail fast
    ours = design_hinf(MEAN_MODEL, executor=WORKER_EXECUTOR)
    num_t, den_t = THESIS_EQ18
    k_us = control.tf(list(ours.num), list(ours.den), TS)
    k_th = control.tf(list(num_t), list(den_t), TS)
    w = np.logspace(-3, math.log10(math.pi / TS * 0.999), 300)
    r_us = np.asarray(control.frequency_response(k_us, w).complex).ravel()
    r_th = np.asarray(control.frequency_response(k_th, w).complex).ravel()
    ratio = np.abs(r_us) / np.abs(r_th)
    dph = np.abs((np.angle(r_us, deg=True) - np.angle(r_th, deg=True) + 180.0) % 360.0 - 180.0)
    a1, a2, b1, b2 = MEAN_MODEL
    g = control.tf([b1, b2], [1.0, a1, a2], TS)
    t = np.arange(361) * TS
    y_us = np.asarray(control.step_response(control.feedback(g * k_us, 1), t).outputs).ravel()
    y_th = np.asarray(control.step_response(control.feedback(g * k_th, 1), t).outputs).ravel()
    th = loop_checks(MEAN_MODEL, THESIS_EQ18)
    return {
        "k_ratio_1e-3": float(np.interp(1e-3, w, ratio)),
        "k_ratio_1e-2": float(np.interp(1e-2, w, ratio)),
        "k_ratio_1e-1": float(np.interp(1e-1, w, ratio)),
        "max_phase_diff_deg": float(np.max(dph)),
        "ours_overshoot_pct": ours.checks.overshoot_pct,
        "ours_settling_s": ours.checks.settling_s,
        "ours_e_ss": ours.checks.steady_state_error,
        "thesis_overshoot_pct": th.overshoot_pct,
        "thesis_settling_s": th.settling_s,
        "thesis_e_ss": th.steady_state_error,
        "thesis_max_pole_radius_controller": float(np.max(np.abs(np.roots(den_t)))),
        "step_rms_diff": float(np.sqrt(np.mean((y_us - y_th) ** 2))),
        "ours_order": float(len(ours.den) - 1),
        "ours_gamma": ours.gamma,
    }


_FS = 50.0


def run_bench_core(
    *,
    er_seconds: float = 3600.0,
    designs: int = 50,
    seed: int = 0,
    repeats: int = 3,
    accuracy: bool = True,
) -> dict[str, Any]:
    """Measure ER throughput on ``er_seconds`` of synthetic data and time ``designs`` designs.

    Returns
    -------
    dict
        ``er_data_s``, ``er_wall_s`` (best of ``repeats``, the slower of the
        walking/cycling band and the rowing band; each also given), ``er_realtime_x``,
        ``er_wall_s_per_hour``, ``designs``, ``design_median_ms``, ``design_p95_ms``,
        ``design_startup_ms`` (the worker process's start-up, its warm-up synthesis
        included, not counted in the others) and ``design_first_ms`` (the first design on
        the worker just started).
    """
    if not (er_seconds >= 10.0):
        raise InvalidInputError(f"er_seconds must be >= 10 s, got {er_seconds}")
    if designs < 1:
        raise InvalidInputError(f"designs must be >= 1, got {designs}")
    rng = np.random.default_rng(seed)
    walls_by_band: dict[str, float] = {}
    for name, cadence in (("cycling", 1.0), ("rowing", 0.45)):
        rec = synth_rhythmic_acc(cadence_constant(cadence, er_seconds, _FS), _FS, rng, snr_db=10.0)
        band = exercise_spec(name).band
        walls = []
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            estimate_er(rec.acc, _FS, band)
            walls.append(time.perf_counter() - t0)
        walls_by_band[name] = min(walls)
    # the rowing band's longer periods mean more lags: it is the slower of the two
    wall = max(walls_by_band.values())
    d = benchmark_design(designs)
    extra: dict[str, Any] = {}
    if accuracy:
        # lock is judged against 3 % at 10 dB; at 0 dB the estimate's own 95th percentile
        # error is about 2.5 %, so 3 % would measure the noise, not the lock: 5 % there
        extra["er_accuracy"] = [er_accuracy(10.0), er_accuracy(0.0, lock_tol=0.05)]
        extra["thesis_controller"] = compare_with_thesis_controller()
    return {
        **extra,
        "er_data_s": er_seconds,
        "er_wall_s": wall,
        "er_wall_s_cycling_band": walls_by_band["cycling"],
        "er_wall_s_rowing_band": walls_by_band["rowing"],
        "er_realtime_x": er_seconds / wall,
        "er_wall_s_per_hour": wall * 3600.0 / er_seconds,
        "designs": designs,
        "design_median_ms": d["median_ms"],
        "design_p95_ms": d["p95_ms"],
        "design_startup_ms": d["startup_ms"],
        "design_first_ms": d["first_ms"],
    }
