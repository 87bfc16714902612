"""The closed-loop runner: a virtual subject, a controller, a profile.

Timing (the benchmark's convention, ``docs/thesis.md``): a rest phase of ``rest_s`` at
ER = 0 (HR_rest is the mean of its measured samples, as the service measures it); then at
each tick ``k = 0 .. N-1`` (``t = k ts`` from the profile start) the controller sees the
HR measured at ``t`` and the cadence estimated over the last period, returns ER_T, and the
subject performs it for ``ts`` seconds. The HR at ``t`` is scored against HR_T(t), so the
N scored samples start with the HR at the end of the rest (an error no controller can
avoid) and the HR after the last cue is not scored. This is the convention of
the floor table of docs/thesis.md: the project's floor search reproduces four of its six values
within 3 % under it, where pairing the HR at ``t + ts`` with HR_T(t) gave floors 1 to
2.1 bpm lower than the table's. RMSE is always scored on the plant's true HR.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cardiopace.science._checks import check_band, check_positive, finite_or_none
from cardiopace.science.controllers import ControlContext, Controller
from cardiopace.science.cues import Cue, has_cue
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.metrics import d_er_rms, e_rms, er_correlation
from cardiopace.science.presets import TS
from cardiopace.science.profile import THESIS_PROFILE, THESIS_REST_S, HrProfile
from cardiopace.sim.subjects import Plant

__all__ = ["LoopResult", "profile_overshoot_pct", "run_closed_loop", "segment_overshoots_pct"]


@dataclass(frozen=True, slots=True)
class LoopResult:
    """Time series and metrics of one closed-loop run.

    Series (one value per tick, ``N`` ticks): ``t`` (s from the profile start),
    ``hr_true`` and ``hr_meas`` (bpm, at ``t``: what the controller was given at the tick),
    ``hr_target`` (HR_T(t)), ``er_target`` (ER_T cued at ``t``), ``er_applied`` (mean
    cadence performed over the period that follows, ``(t, t + ts]``), ``er_est`` (its
    estimate), ``theta`` (N x 4, the controller's model estimate after the tick, NaN if it
    has none), ``redesign`` (bool: a new design took over at this tick), ``cue``.
    """

    t: NDArray[np.float64]
    hr_true: NDArray[np.float64]
    hr_meas: NDArray[np.float64]
    hr_target: NDArray[np.float64]
    er_target: NDArray[np.float64]
    er_applied: NDArray[np.float64]
    er_est: NDArray[np.float64]
    theta: NDArray[np.float64]
    redesign: NDArray[np.bool_]
    cue: tuple[str, ...]
    hr_rest: float
    rmse_bpm: float
    overshoot_pct: float
    d_er_rms: float
    r_er: float
    er_min_hz: float
    er_max_hz: float
    rejected_designs: int
    wall_s: float
    metrics: dict[str, Any] = field(default_factory=dict)
    postponed_designs: int = 0

    def summary(self) -> dict[str, Any]:
        """The metrics as a JSON-ready dict (NaN as None)."""

        f = finite_or_none
        return {
            "rmse_bpm": f(self.rmse_bpm),
            "overshoot_pct": f(self.overshoot_pct),
            "d_er_rms": f(self.d_er_rms),
            "r_er": f(self.r_er),
            "er_min_hz": f(self.er_min_hz),
            "er_max_hz": f(self.er_max_hz),
            "rejected_designs": self.rejected_designs,
            "postponed_designs": self.postponed_designs,
            "wall_s": self.wall_s,
            "hr_rest": self.hr_rest,
        }

    def series(self) -> dict[str, list[Any]]:
        """The time series as JSON-ready lists."""
        return {
            "t": self.t.tolist(),
            "hr_true": self.hr_true.tolist(),
            "hr_meas": self.hr_meas.tolist(),
            "hr_target": self.hr_target.tolist(),
            "er_target": self.er_target.tolist(),
            "er_applied": self.er_applied.tolist(),
            "er_est": self.er_est.tolist(),
            "theta": [[None if math.isnan(v) else v for v in row] for row in self.theta.tolist()],
            "redesign": self.redesign.tolist(),
            "cue": list(self.cue),
        }


def segment_overshoots_pct(hr: NDArray[np.float64], hr_target: NDArray[np.float64]) -> list[float]:
    """Each segment's excursion past its target, in % of that target, in profile order.

    A segment is a run of ticks with one target. For a rising target (the first segment
    rises from rest) the excursion is how far HR goes above it, for a falling one how far
    below (an undershoot); it is negative when HR stays on the near side throughout. The
    percentage is of the target HR, as the thesis reports it ("an overshoot of 1.6 %" at
    115 bpm, "an undershoot of 3 %" in recovery; section "Simulation Study"); a percentage
    of the step would make ±1 bpm of ripple at 115 bpm a 7 % "overshoot". A segment
    without a finite HR gives NaN.
    """
    out: list[float] = []
    edges = [0, *[i for i in range(1, hr_target.size) if hr_target[i] != hr_target[i - 1]]]
    edges.append(hr_target.size)
    prev = -math.inf
    for a, b in itertools.pairwise(edges):
        tgt = float(hr_target[a])
        seg = hr[a:b]
        seg = seg[np.isfinite(seg)]
        if seg.size:
            excess = float(np.max(seg) - tgt) if tgt >= prev else float(tgt - np.min(seg))
            out.append(excess / tgt * 100.0)
        else:
            out.append(math.nan)
        prev = tgt
    return out


def profile_overshoot_pct(hr: NDArray[np.float64], hr_target: NDArray[np.float64]) -> float:
    """Largest excursion past a segment's target, in % of that target (0 if HR never
    passes one): the largest of :func:`segment_overshoots_pct`."""
    return max([0.0, *(v for v in segment_overshoots_pct(hr, hr_target) if math.isfinite(v))])


def run_closed_loop(
    plant: Plant,
    controller: Controller,
    profile: HrProfile = THESIS_PROFILE,
    band: tuple[float, float] = (0.36, 1.4),
    ts: float = TS,
    rest_s: float = THESIS_REST_S,
    *,
    seed: int | None = None,
    max_step_hz: float | None = None,
    dead_band: float | None = None,
    max_fall_hz: float | None = None,
) -> LoopResult:
    """Run ``controller`` on ``plant`` through ``rest_s`` of rest and ``profile``.

    Parameters
    ----------
    plant : Plant
        May be wrapped in :class:`cardiopace.sim.human.HumanActuation` (then the cadence
        performed and its estimate come from the human model; otherwise the subject
        performs ER_T exactly and ER_est = ER_T, the thesis's assumption).
    controller : Controller
    profile : HrProfile
    band : tuple of float, Hz
    ts : float, s
    rest_s : float, s
        >= 2 ts (HR_rest needs samples).
    seed : int, optional
        Passed to ``plant.reset``.
    max_step_hz : float, optional
        Rate limit of ER_T per tick, passed to the controller.
    dead_band : float, optional
        HAS dead band (default: :data:`cardiopace.science.cues.HAS_DEAD_BAND`).
    max_fall_hz : float, optional
        Largest fall of ER_T per tick, where it differs from ``max_step_hz`` (the
        service's HR protocols: 0.5 Hz), passed to the controller.
    """
    lo, hi = check_band(band, "band")
    check_positive(ts, "ts", unit="s")
    if not (math.isfinite(rest_s) and rest_s >= 2 * ts):
        raise InvalidInputError(f"rest_s must be >= 2 ts = {2 * ts} s, got {rest_s}")
    n = round(profile.duration_s / ts)
    n_rest = round(rest_s / ts)
    start = time.perf_counter()
    hr, hr_rest = _rest_phase(plant, seed, n_rest, ts)
    ctx = ControlContext(
        (lo, hi),
        hr_rest,
        ts,
        target=profile.target,
        max_step_hz=max_step_hz,
        max_fall_hz=max_fall_hz,
    )
    controller.reset(ctx)
    t = np.arange(n, dtype=np.float64) * ts
    trace = _run_ticks(plant, controller, hr, t, (lo, hi), band, ts, dead_band)
    wall = time.perf_counter() - start
    return _loop_result(trace, t, profile, controller, hr_rest, wall)


def _rest_phase(plant: Plant, seed: int | None, n_rest: int, ts: float) -> tuple[float, float]:
    """Reset the plant and run ``n_rest`` ticks at ER = 0; the last HR and the mean HR."""
    hr = plant.reset(seed)
    rest = []
    for _ in range(n_rest):
        hr = plant.step(0.0, ts)
        rest.append(hr)
    return hr, float(np.mean(rest))


@dataclass(slots=True)
class _Trace:
    """The series of one run, one row per tick."""

    out: dict[str, NDArray[np.float64]]
    thetas: NDArray[np.float64]
    redesign: NDArray[np.bool_]
    cues: list[str]


def _run_ticks(
    plant: Plant,
    controller: Controller,
    hr: float,
    t: NDArray[np.float64],
    limits: tuple[float, float],
    band: tuple[float, float],
    ts: float,
    dead_band: float | None,
) -> _Trace:
    """Run the controlled ticks from the HR at the end of rest; the series of the run."""
    lo, hi = limits
    n = t.size
    out = {k: np.full(n, np.nan) for k in ("hr_true", "hr_meas", "er_t", "er_a", "er_e")}
    thetas = np.full((n, 4), np.nan)
    redesign = np.zeros(n, dtype=bool)
    cues: list[str] = []
    er_est = 0.0
    cue: Cue | None = None
    n_events = 0
    cue_kw = {} if dead_band is None else {"dead_band": dead_band, "release_band": dead_band / 2}
    for k in range(n):
        out["hr_meas"][k] = hr
        out["hr_true"][k] = float(getattr(plant, "true_hr", hr))
        u = controller.update(hr, er_est, float(t[k]))
        if not (lo <= u <= hi):
            raise InvalidInputError(f"{controller.name} cued ER_T = {u} Hz outside {band}")
        hr = plant.step(u, ts)
        er_applied = float(getattr(plant, "er_true", u))
        er_est = float(getattr(plant, "er_est", u))
        out["er_t"][k] = u
        out["er_a"][k] = er_applied
        out["er_e"][k] = er_est
        th = getattr(controller, "theta", None)
        if th is not None:
            thetas[k] = th
        events = getattr(controller, "events", None)
        if events is not None:
            accepted = sum(1 for ev in events if ev.accepted)
            redesign[k] = accepted > n_events
            n_events = accepted
        cue = has_cue(u, er_est, cue, **cue_kw)
        cues.append(cue.value)
    return _Trace(out, thetas, redesign, cues)


def _loop_result(
    trace: _Trace,
    t: NDArray[np.float64],
    profile: HrProfile,
    controller: Controller,
    hr_rest: float,
    wall: float,
) -> LoopResult:
    """The run's series and metrics."""
    out = trace.out
    hr_target = np.array([profile.target(float(x)) for x in t])
    er_t = out["er_t"]
    return LoopResult(
        t=t,
        hr_true=out["hr_true"],
        hr_meas=out["hr_meas"],
        hr_target=hr_target,
        er_target=er_t,
        er_applied=out["er_a"],
        er_est=out["er_e"],
        theta=trace.thetas,
        redesign=trace.redesign,
        cue=tuple(trace.cues),
        hr_rest=hr_rest,
        rmse_bpm=e_rms(hr_target, out["hr_true"]),
        overshoot_pct=profile_overshoot_pct(out["hr_true"], hr_target),
        d_er_rms=d_er_rms(er_t),
        r_er=er_correlation(er_t, out["er_e"]),
        er_min_hz=float(np.min(er_t)),
        er_max_hz=float(np.max(er_t)),
        rejected_designs=int(getattr(controller, "rejected_designs", 0)),
        wall_s=wall,
        postponed_designs=int(getattr(controller, "postponed_designs", 0)),
    )
