"""The closed-loop benchmark: every thesis case x every controller x variants, and a cohort.

Cases are the thesis's switch models (S1, S2 x walking, cycling, rowing) on the fixed
scenario of ``docs/thesis.md``. Variants:

- ``clean``: noise-free, the subject performs ER_T exactly (the thesis's assumption);
- ``noisy``: the benchmark's HR measurement noise (RMSE still scored on the true HR);
- ``human``: the human actuation model (lag, delay, cadence wander, estimator error);
- ``sensors``: the human model and the whole sensor pipeline in the loop.

Every row carries the floor and causal reference of its case in docs/thesis.md, and the
ratio to each. The ``oracle`` row is this project's own floor: the best open-loop
sequence found by :func:`cardiopace.sim.oracle.optimise_floor` with full knowledge of the
clean plant and profile, started also from every controller's clean sequence (so no
causal controller can beat it by more than the optimiser's tolerance), and replayed open
loop in each variant.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cardiopace.runtime.design_worker import WORKER_EXECUTOR
from cardiopace.science._checks import finite_or_none
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import (
    BENCHMARK_CAUSAL_REF_BPM,
    BENCHMARK_FLOOR_BPM,
    exercise_spec,
)
from cardiopace.science.registry import CONTROLLERS, make_controller
from cardiopace.sim.cohort import ArxSubject, sample_cohort
from cardiopace.sim.human import HumanActuation
from cardiopace.sim.loop import LoopResult, run_closed_loop, segment_overshoots_pct
from cardiopace.sim.registry import make_plant
from cardiopace.sim.subjects import switch_model

__all__ = [
    "CASES",
    "COHORT_EXERCISES",
    "VARIANTS",
    "BenchRow",
    "bench_cohorts",
    "law_stable_on",
    "run_bench",
    "run_cohort",
    "summarise_cohort",
    "tail_stable",
]

CASES: tuple[tuple[str, str], ...] = tuple(
    (s, e) for s in ("S1", "S2") for e in ("walking", "cycling", "rowing")
)
VARIANTS: tuple[str, ...] = ("clean", "noisy", "human", "sensors")

Progress = Callable[[int, int, str], None]


@dataclass(frozen=True, slots=True)
class BenchRow:
    """One run of the benchmark (all figures of :class:`~cardiopace.sim.loop.LoopResult`)."""

    subject: str
    exercise: str
    variant: str
    controller: str
    rmse_bpm: float
    floor_bpm: float
    causal_ref_bpm: float
    overshoot_pct: float
    d_er_rms: float
    r_er: float
    er_min_hz: float
    er_max_hz: float
    rejected_designs: int
    wall_s: float
    stable: bool = True
    """:func:`tail_stable` on the run's tracking error (true HR)."""

    @property
    def ratio_floor(self) -> float:
        """RMSE over the floor of docs/thesis.md."""
        return self.rmse_bpm / self.floor_bpm

    def as_dict(self) -> dict[str, Any]:
        f = finite_or_none
        return {
            "subject": self.subject,
            "exercise": self.exercise,
            "variant": self.variant,
            "controller": self.controller,
            "rmse_bpm": f(self.rmse_bpm),
            "floor_bpm": self.floor_bpm,
            "causal_ref_bpm": self.causal_ref_bpm,
            "ratio_floor": f(self.ratio_floor),
            "ratio_causal_ref": f(self.rmse_bpm / self.causal_ref_bpm),
            "overshoot_pct": f(self.overshoot_pct),
            "d_er_rms": f(self.d_er_rms),
            "r_er": f(self.r_er),
            "er_min_hz": f(self.er_min_hz),
            "er_max_hz": f(self.er_max_hz),
            "rejected_designs": self.rejected_designs,
            "wall_s": self.wall_s,
            "stable": self.stable,
        }


def _row(subject: str, exercise: str, variant: str, name: str, r: LoopResult) -> BenchRow:
    key = (subject, exercise)
    return BenchRow(
        subject,
        exercise,
        variant,
        name,
        r.rmse_bpm,
        BENCHMARK_FLOOR_BPM[key],
        BENCHMARK_CAUSAL_REF_BPM[key],
        r.overshoot_pct,
        r.d_er_rms,
        r.r_er,
        r.er_min_hz,
        r.er_max_hz,
        r.rejected_designs,
        r.wall_s,
        tail_stable(r.hr_true - r.hr_target),
    )


def _variant_plant(subject: str, exercise: str, variant: str, seed: int) -> Any:
    return make_plant(
        subject,
        exercise,
        noise=variant == "noisy",
        human=variant in ("human", "sensors"),
        sensors=variant == "sensors",
        seed=seed,
    )


def run_bench(
    *,
    controllers: Sequence[str] | None = None,
    variants: Sequence[str] = ("clean", "noisy", "human"),
    cases: Sequence[tuple[str, str]] = CASES,
    oracle: bool = True,
    oracle_budget_s: float = 10.0,
    seed: int = 0,
    progress: Progress | None = None,
    max_step_hz: float | None = None,
    references: bool = False,
    reference_horizon: int = 30,
    max_fall_hz: float | None = None,
    reference_first_er: float | None = None,
) -> list[BenchRow]:
    """Run every case x variant x controller (and the oracle) once.

    Parameters
    ----------
    controllers : sequence of str, optional
        Names from :data:`cardiopace.science.registry.CONTROLLERS` (default: all).
    variants : sequence of str
        From :data:`VARIANTS`.
    cases : sequence of (subject, exercise)
        Thesis cases from :data:`CASES` (default: all six).
    oracle : bool
        Add the ``oracle`` rows (needs the clean variant's sequences as starts).
    oracle_budget_s : float, s
        Time budget of each case's floor search.
    progress : callable, optional
        ``progress(done, total, label)`` after each run.
    max_step_hz : float, optional, Hz
        Rate limit of every cue after the first (the safety supervisor's rule in the
        service, 0.1 Hz per tick by default there), for every controller and for the
        floor search (:func:`cardiopace.sim.oracle.optimise_floor`); None: the
        scenario of docs/thesis.md, without one.
    references : bool
        Add, on the clean variant, the receding-horizon references that know the plant
        (:mod:`cardiopace.sim.receding`): ``oracle-rh`` with the profile's preview and
        ``oracle-rh-causal`` without (the causal reference of docs/thesis.md, recomputed). Their
        sequences are also starts of the floor search.
    reference_horizon : int
        Their horizon in ticks (the causal reference of docs/thesis.md uses 30).
    max_fall_hz : float, optional, Hz
        Largest fall of every cue after the first, where it differs from ``max_step_hz``
        (the service's HR protocols: 0.5 Hz). For the controllers only: the floor search
        and the references limit both ways alike, so it needs ``oracle=False`` and
        ``references=False``.
    reference_first_er : float, optional, Hz
        With ``references``: the references cue this ER first and plan every later one
        (``KnownPlantRecedingController(first_er=...)``; inside every case's band). Their
        rows are named ``oracle-rh-first-<ER>`` and ``oracle-rh-causal-first-<ER>``.
    """
    _check_limits(max_step_hz, max_fall_hz, oracle=oracle, references=references)
    if references and not (isinstance(reference_horizon, int) and reference_horizon >= 1):
        raise InvalidInputError(f"reference_horizon must be an int >= 1, got {reference_horizon!r}")
    names = list(controllers) if controllers is not None else list(CONTROLLERS)
    _check_runs(variants, cases)
    if reference_first_er is not None:
        _check_first_er(reference_first_er, cases, references=references)
    for n in names:
        make_controller(n)  # validates the name
    n_refs = 2 if references and "clean" in variants else 0
    total = len(cases) * ((len(names) + int(oracle)) * len(variants) + int(oracle) + n_refs)
    tick = _Ticker(total, progress)
    rows: list[BenchRow] = []
    for subject, exercise in cases:
        case = _Case(subject, exercise, seed, max_step_hz, tick)
        clean_sequences = _controller_rows(case, variants, names, max_fall_hz, rows)
        if n_refs:
            _reference_rows(case, reference_horizon, reference_first_er, rows, clean_sequences)
        if oracle:
            _oracle_rows(case, variants, clean_sequences, oracle_budget_s, rows)
    return rows


def _check_limits(
    max_step_hz: float | None, max_fall_hz: float | None, *, oracle: bool, references: bool
) -> None:
    """Check the cue rate limits of :func:`run_bench`."""
    if max_step_hz is not None and not (math.isfinite(max_step_hz) and max_step_hz > 0):
        raise InvalidInputError(f"max_step_hz must be > 0 Hz, got {max_step_hz}")
    if max_fall_hz is not None:
        if max_step_hz is None or not (math.isfinite(max_fall_hz) and max_fall_hz > 0):
            raise InvalidInputError(
                f"max_fall_hz must be > 0 Hz and needs max_step_hz, got {max_fall_hz}"
            )
        if oracle or references:
            raise InvalidInputError(
                "max_fall_hz is for the controllers only: the floor search and the references "
                "limit a fall like a rise (run without the oracle and the references)"
            )


def _check_runs(variants: Sequence[str], cases: Sequence[tuple[str, str]]) -> None:
    """Check the variants and cases of :func:`run_bench`."""
    for v in variants:
        if v not in VARIANTS:
            raise InvalidInputError(f"variant must be one of {', '.join(VARIANTS)}, got {v!r}")
    for case in cases:
        if tuple(case) not in CASES:
            known = ", ".join(f"{a}:{b}" for a, b in CASES)
            raise InvalidInputError(f"case must be one of {known}, got {case!r}")


def _check_first_er(
    reference_first_er: float, cases: Sequence[tuple[str, str]], *, references: bool
) -> None:
    """Check the references' first ER: it needs the references and lies in every band."""
    if not references:
        raise InvalidInputError("reference_first_er needs references")
    for case in cases:
        lo, hi = exercise_spec(case[1]).band
        if not (math.isfinite(reference_first_er) and lo <= reference_first_er <= hi):
            raise InvalidInputError(
                f"reference_first_er must be inside the band [{lo:g}, {hi:g}] Hz of "
                f"{case[0]} {case[1]}, got {reference_first_er}"
            )


class _Ticker:
    """Counts the runs done and reports each to ``progress``."""

    def __init__(self, total: int, progress: Progress | None) -> None:
        self.total = total
        self.done = 0
        self.progress = progress

    def __call__(self, label: str) -> None:
        self.done += 1
        if self.progress:
            self.progress(self.done, self.total, label)


@dataclass(frozen=True, slots=True)
class _Case:
    """One thesis case of a bench run and the settings every run of it shares."""

    subject: str
    exercise: str
    seed: int
    max_step_hz: float | None
    tick: _Ticker

    @property
    def band(self) -> tuple[float, float]:
        """The exercise's ER band, Hz."""
        return exercise_spec(self.exercise).band

    def run(self, variant: str, controller: Any, max_fall_hz: float | None = None) -> LoopResult:
        """One closed-loop run of ``controller`` on the case's plant in ``variant``."""
        return run_closed_loop(
            _variant_plant(self.subject, self.exercise, variant, self.seed),
            controller,
            band=self.band,
            seed=self.seed,
            max_step_hz=self.max_step_hz,
            max_fall_hz=max_fall_hz,
        )


def _controller_rows(
    case: _Case,
    variants: Sequence[str],
    names: Sequence[str],
    max_fall_hz: float | None,
    rows: list[BenchRow],
) -> list[NDArray[np.float64]]:
    """Every controller in every variant; returns the clean runs' ER_T sequences."""
    clean_sequences: list[NDArray[np.float64]] = []
    for variant in variants:
        for name in names:
            r = case.run(variant, make_controller(name, executor=WORKER_EXECUTOR), max_fall_hz)
            rows.append(_row(case.subject, case.exercise, variant, name, r))
            if variant == "clean":
                clean_sequences.append(r.er_target)
            case.tick(f"{case.subject} {case.exercise} {variant} {name}")
    return clean_sequences


def _reference_rows(
    case: _Case,
    horizon: int,
    first_er: float | None,
    rows: list[BenchRow],
    clean_sequences: list[NDArray[np.float64]],
) -> None:
    """The receding-horizon references on the clean variant, with and without preview."""
    from cardiopace.sim.receding import KnownPlantRecedingController

    for preview in (True, False):
        ref = KnownPlantRecedingController(
            switch_model(case.subject, case.exercise),
            horizon=horizon,
            preview=preview,
            first_er=first_er,
        )
        r = case.run("clean", ref)
        rows.append(_row(case.subject, case.exercise, "clean", ref.name, r))
        clean_sequences.append(r.er_target)
        case.tick(f"{case.subject} {case.exercise} clean {ref.name}")


def _oracle_rows(
    case: _Case,
    variants: Sequence[str],
    clean_sequences: Sequence[NDArray[np.float64]],
    budget_s: float,
    rows: list[BenchRow],
) -> None:
    """The floor search from the clean sequences, then its replay in every variant."""
    from cardiopace.sim.oracle import OracleController, optimise_floor

    fl = optimise_floor(
        case.subject,
        case.exercise,
        starts=clean_sequences,
        seed=case.seed,
        time_budget_s=budget_s,
        max_step_hz=case.max_step_hz,
    )
    case.tick(f"{case.subject} {case.exercise} floor search")
    for variant in variants:
        r = case.run(variant, OracleController(fl.er))
        rows.append(_row(case.subject, case.exercise, variant, "oracle", r))
        case.tick(f"{case.subject} {case.exercise} {variant} oracle")


TAIL_TICKS = 30
"""The window of the cohort's stability verdict: 5 minutes (30 ticks of 10 s)."""

TAIL_MAX_BPM = 15.0
"""Largest |HR - HR_T| in the last window of a stable run, bpm."""


def tail_stable(error_bpm: NDArray[np.float64] | Sequence[float]) -> bool:
    """Whether a closed-loop run ended stable, judged from its tracking error.

    A run is stable when, over its last 5 minutes (:data:`TAIL_TICKS`), HR stays within
    :data:`TAIL_MAX_BPM` of the target and the swing does not grow: the RMS error of the
    last 5 minutes is at most twice that of the 5 minutes before, plus 1 bpm (so that a
    loop already at the noise level is not judged on the ratio of two small numbers).
    Windows of 5 minutes hold 2.5 periods of the noisy variant's 120-s disturbance; shorter
    ones compare phases of it rather than swings.

    Parameters
    ----------
    error_bpm : array_like, bpm
        HR - HR_T per tick, at least ``2 * TAIL_TICKS`` values.

    Raises
    ------
    InvalidInputError
        Fewer than ``2 * TAIL_TICKS`` values.
    """
    e = np.asarray(error_bpm, dtype=np.float64).ravel()
    if e.size < 2 * TAIL_TICKS:
        raise InvalidInputError(
            f"the stability verdict needs >= {2 * TAIL_TICKS} ticks of error, got {e.size}"
        )
    last, before = e[-TAIL_TICKS:], e[-2 * TAIL_TICKS : -TAIL_TICKS]
    if not (np.all(np.isfinite(last)) and np.all(np.isfinite(before))):
        return False
    rms_last = float(np.sqrt(np.mean(last**2)))
    rms_before = float(np.sqrt(np.mean(before**2)))
    return bool(np.max(np.abs(last)) < TAIL_MAX_BPM and rms_last <= 2.0 * rms_before + 1.0)


def law_stable_on(
    num: NDArray[np.float64] | Sequence[float],
    den: NDArray[np.float64] | Sequence[float],
    theta: Sequence[float],
) -> bool:
    """Whether the linear law ``den(z) u = num(z) e`` stabilises the ARX(2,2) model ``theta``:
    every closed-loop pole (:func:`cardiopace.science.hinf_loop.closed_loop_poles`) strictly
    inside the unit circle, and the characteristic polynomial finite.

    Parameters
    ----------
    num, den : array_like
        The law's coefficients in powers of ``z``, highest first (``len(num) <= len(den)``).
    theta : sequence of 4 float
        ``(a1, a2, b1, b2)``.
    """
    from cardiopace.science.hinf_loop import closed_loop_poles

    n = np.asarray(num, dtype=np.float64)
    d = np.asarray(den, dtype=np.float64)
    th = np.asarray(theta, dtype=np.float64)
    if not (np.all(np.isfinite(n)) and np.all(np.isfinite(d)) and np.all(np.isfinite(th))):
        return False
    poles = closed_loop_poles(th, n, d)
    return bool(poles.size == 0 or np.max(np.abs(poles)) < 1.0)


COHORT_EXERCISES: tuple[str, ...] = ("walking", "cycling", "rowing")


def bench_cohorts(n: int, seed: int = 0) -> dict[str, list[ArxSubject]]:
    """The cohort bench's subjects: ``n`` per exercise, human and noisy.

    Each exercise draws its own subjects, from seed ``3 seed + j`` for the ``j``-th of
    :data:`COHORT_EXERCISES`: walking and cycling have the same band, so one seed would
    give them the same subjects, and the ``3 n`` runs of a controller would be ``2 n``
    subjects.
    """
    return {
        ex: sample_cohort(n, seed=3 * seed + j, exercise=ex, noise=True)
        for j, ex in enumerate(COHORT_EXERCISES)
    }


def run_cohort(
    n: int,
    *,
    controllers: Sequence[str] | None = None,
    seed: int = 0,
    progress: Progress | None = None,
    max_step_hz: float | None = None,
    max_fall_hz: float | None = None,
) -> list[dict[str, Any]]:
    """``n`` sampled subjects per exercise, human and noisy, each controller once.

    ``max_step_hz`` and ``max_fall_hz`` rate-limit every cue after the first, as in
    :func:`run_bench` (the safety supervisor's rule in the service); each run reports
    ``largest_step_hz`` and ``largest_fall_hz``, the largest rise and fall of ER_T from
    one tick to the next after the first cue.

    Returns one dict per run: exercise, subject index, the subject's ``theta``
    ``(a1, a2, b1, b2)``, controller, RMSE, overshoot and each segment's excursion
    (:func:`cardiopace.sim.loop.segment_overshoots_pct`: the climb from rest, the step up,
    the step down), ER range, whether ER_T stayed in the band, ``stable``
    (:func:`tail_stable` on the tracking error: a loop that diverges or whose swing grows
    is not stable) and, for a controller with a linear law, ``final_law_stable``: whether
    its last law stabilises the subject's true ARX model (:func:`law_stable_on`; the
    human's lag is left out, so this is a necessary condition for the loop the run had,
    read off the model rather than the noisy trace).
    """
    if n < 1:
        raise InvalidInputError(f"cohort size must be >= 1, got {n}")
    names = list(controllers) if controllers is not None else list(CONTROLLERS)
    cohorts = bench_cohorts(n, seed)
    total = n * len(cohorts) * len(names)
    done = 0
    out: list[dict[str, Any]] = []
    for exercise, subjects in cohorts.items():
        band = exercise_spec(exercise).band
        for i, subj in enumerate(subjects):
            for name in names:
                plant = HumanActuation.for_exercise(subj, exercise, seed=seed + i)
                controller = make_controller(name, executor=WORKER_EXECUTOR)
                r = run_closed_loop(
                    plant,
                    controller,
                    band=band,
                    seed=seed + i,
                    max_step_hz=max_step_hz,
                    max_fall_hz=max_fall_hz,
                )
                moves = np.diff(r.er_target)
                stable = tail_stable(r.hr_true - r.hr_target)
                law = getattr(controller, "law", None)
                law_ok = (
                    None
                    if law is None
                    else law_stable_on(law.num, law.den, tuple(float(v) for v in subj.theta))
                )
                out.append(
                    {
                        "exercise": exercise,
                        "subject": i,
                        "controller": name,
                        "rmse_bpm": r.rmse_bpm,
                        "overshoot_pct": r.overshoot_pct,
                        "segment_overshoot_pct": segment_overshoots_pct(r.hr_true, r.hr_target),
                        "theta": [float(v) for v in subj.theta],
                        "er_min_hz": r.er_min_hz,
                        "er_max_hz": r.er_max_hz,
                        "largest_step_hz": float(np.max(moves, initial=0.0)),
                        "largest_fall_hz": float(np.max(-moves, initial=0.0)),
                        "in_band": bool(band[0] <= r.er_min_hz and r.er_max_hz <= band[1]),
                        "stable": stable,
                        "final_law_stable": law_ok,
                        "rejected_designs": r.rejected_designs,
                        "postponed_designs": r.postponed_designs,
                    }
                )
                done += 1
                if progress:
                    progress(done, total, f"cohort {exercise} #{i} {name}")
    return out


def summarise_cohort(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Median and 95th percentile of RMSE and of overshoot (on the true HR, as
    :func:`cardiopace.sim.loop.profile_overshoot_pct`), unstable and out-of-band counts per
    controller."""
    out = []
    for name in sorted({r["controller"] for r in runs}):
        sel = [r for r in runs if r["controller"] == name]
        rmse = np.array([r["rmse_bpm"] for r in sel])
        over = np.array([r["overshoot_pct"] for r in sel])
        out.append(
            {
                "controller": name,
                "runs": len(sel),
                "rmse_median_bpm": float(np.median(rmse)),
                "rmse_p95_bpm": float(np.percentile(rmse, 95)),
                "overshoot_median_pct": float(np.median(over)),
                "overshoot_p95_pct": float(np.percentile(over, 95)),
                "unstable": sum(1 for r in sel if not r["stable"]),
                # None for a controller without a linear law (the MPC)
                "final_law_unstable": (
                    None
                    if all(r.get("final_law_stable") is None for r in sel)
                    else sum(1 for r in sel if r.get("final_law_stable") is False)
                ),
                "out_of_band": sum(1 for r in sel if not r["in_band"]),
                "rejected_designs": sum(int(r["rejected_designs"]) for r in sel),
                "postponed_designs": sum(int(r.get("postponed_designs", 0)) for r in sel),
            }
        )
    return out


def eta_text(done: int, total: int, started: float) -> str:
    """``"[done/total] ... ETA 12 s"`` for a progress line."""
    elapsed = time.perf_counter() - started
    left = elapsed / done * (total - done) if done else math.nan
    eta = f"{left:.0f} s" if math.isfinite(left) else "?"
    return f"[{done}/{total}] {elapsed:.0f} s elapsed, ETA {eta}"
