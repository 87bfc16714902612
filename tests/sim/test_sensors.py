"""Sensor-level mode (cardiopace.sim.sensors).

References used below: the wrapped plant's true HR (``true_hr``, noise-free), the true
cadence performed (``er_true``), the breathing-rate model's own rate (``resp_true_bpm``),
and for continuity the same session synthesised in one step.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cardiopace.science.controllers import PiController
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import exercise_spec
from cardiopace.sim.human import HumanActuation
from cardiopace.sim.loop import run_closed_loop
from cardiopace.sim.sensors import RespParams, SensorLevelPlant
from cardiopace.sim.subjects import switch_model

TS = 10.0


def _run(plant: SensorLevelPlant, cues: list[float], dt: float = TS) -> dict[str, np.ndarray]:
    keys = ("hr", "true", "er_true", "er_est", "resp", "resp_true")
    out: dict[str, list[float]] = {k: [] for k in keys}
    for u in cues:
        out["hr"].append(plant.step(u, dt))
        out["true"].append(plant.true_hr)
        out["er_true"].append(plant.er_true)
        out["er_est"].append(plant.er_est)
        out["resp"].append(plant.resp_bpm)
        out["resp_true"].append(plant.resp_true_bpm)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize(
    ("subject", "exercise", "er"), [("S1", "cycling", 1.0), ("S2", "rowing", 0.45)]
)
def test_measured_hr_matches_true_hr(subject: str, exercise: str, er: float) -> None:
    plant = SensorLevelPlant(switch_model(subject, exercise), exercise, seed=2)
    plant.reset()
    n_rest, n_ex = 6, 42
    r = _run(plant, [0.0] * n_rest + [er] * n_ex)
    assert not np.any(np.isnan(r["hr"]))  # no missing sample, even in the first period
    # expected: the plant's true HR (reference), within 2 bpm wherever the HR is steady:
    # at rest after the first period, and once the exercise HR has settled (the last
    # 12 periods; the slowest pole of these rows is 0.92, so 30 periods in it has
    # moved by less than 0.3 bpm per period)
    rest = slice(1, n_rest)
    settled = slice(n_rest + 30, None)
    assert np.max(np.abs(r["hr"][rest] - r["true"][rest])) < 2.0
    assert np.max(np.abs(r["hr"][settled] - r["true"][settled])) < 2.0
    # During the rise the sensor measures the mean over the period, and the switch model
    # holds its previous sample over the period (it steps at the period's end): so the
    # reference for period k is the true HR at the end of period k-1.
    k = np.arange(n_rest + 1, n_rest + n_ex)
    assert np.max(np.abs(r["hr"][k] - r["true"][k - 1])) < 2.0


@pytest.mark.parametrize("exercise", ["walking", "cycling", "rowing"])
def test_er_estimate_tracks_true_cadence(exercise: str) -> None:
    lo, hi = exercise_spec(exercise).band
    rel: list[float] = []
    for seed, frac in enumerate((0.15, 0.5, 0.85)):
        er = lo + frac * (hi - lo)
        plant = SensorLevelPlant(switch_model("S1", exercise), exercise, seed=seed)
        plant.reset()
        r = _run(plant, [0.0] * 3 + [er] * 20)
        assert np.all(r["er_est"][:3] == 0.0)  # rest: never locked
        assert np.allclose(r["er_true"][3:], er)  # expected: the cue, performed exactly
        rel.extend(np.abs(r["er_est"][4:] / r["er_true"][4:] - 1.0))  # after lock
        assert plant.last is not None
        locked = [e.er_hz for e in plant.last.er_estimates if e.locked]
        assert plant.er_est == pytest.approx(float(np.mean(locked)), rel=1e-12)
    errs = np.array(rel)
    # expected: the true cadence (reference), within 2 %. The estimator's own acceptance
    # tests allow octave errors in up to 0.5 % of its 0.2-s outputs; a burst of four of
    # them moves a 10-s mean by about 4 %. Measured over 1950 periods (10 seeds, 5
    # cadences): one period above 2 %, none above 5 %.
    assert np.median(errs) < 0.005
    assert np.mean(errs < 0.02) >= 0.98
    assert np.max(errs) < 0.05


def test_resp_estimate_in_steady_state() -> None:
    spec = exercise_spec("cycling")
    er = 1.0
    plant = SensorLevelPlant(switch_model("S1", "cycling"), "cycling", seed=5)
    plant.reset()
    r = _run(plant, [0.0] * 18 + [er] * 36)
    # no estimate before the 30-s window is full
    assert np.all(np.isnan(r["resp"][:2]))
    # expected: the model's own rate, whose steady states are 12 breaths/min at rest and
    # rest + (top - rest) ER / hi in exercise (module docstring)
    p = RespParams()
    assert r["resp_true"][17] == pytest.approx(p.rest_bpm, abs=1e-9)
    ss = p.rest_bpm + (p.top_bpm - p.rest_bpm) * er / spec.band[1]
    assert r["resp_true"][-1] == pytest.approx(ss, abs=0.05)  # 6 time constants later
    # steady state: rest after the window fills, exercise after 5 time constants (200 s)
    steady = np.r_[4:18, 18 + 20 : 18 + 36]
    assert np.max(np.abs(r["resp"][steady] - r["resp_true"][steady])) <= 1.0


def test_accelerometer_phase_is_continuous_across_steps() -> None:
    def session(dts: list[float]) -> tuple[np.ndarray, list[int]]:
        p = SensorLevelPlant(switch_model("S1", "cycling"), "cycling", seed=3, acc_snr_db=None)
        p.reset()
        parts, edges = [], []
        for dt in dts:
            p.step(0.93, dt)
            parts.append(p.last_acc)
            edges.append(sum(x.shape[0] for x in parts))
        return np.concatenate(parts), edges[:-1]

    chunked, edges = session([10.0, 10.0, 3.7, 6.3, 10.0, 20.0])
    whole, _ = session([60.0])
    # expected: the same session synthesised in one step (a phase restart or a new
    # rotation at a boundary would break this)
    assert chunked.shape == whole.shape == (3000, 3)
    assert np.allclose(chunked, whole, atol=1e-9)
    # and no jump at the boundaries larger than the largest within-step sample-to-sample
    # change
    jumps = np.linalg.norm(np.diff(chunked, axis=0), axis=1)
    boundary = jumps[np.array(edges) - 1]
    inside = np.delete(jumps, np.array(edges) - 1)
    assert np.max(boundary) <= np.max(inside)


def test_belt_is_continuous_across_steps() -> None:
    resp = RespParams(snr_db=None)

    def belt(dts: list[float]) -> np.ndarray:
        p = SensorLevelPlant(switch_model("S1", "rowing"), "rowing", seed=4, resp=resp)
        p.reset()
        parts = []
        for dt in dts:
            p.step(0.4, dt)
            parts.append(p.last_belt)
        return np.concatenate(parts)

    assert np.allclose(belt([10.0] * 6), belt([60.0]), atol=1e-9)


def test_reproducible_with_a_seed() -> None:
    def session(seed: int) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        p = SensorLevelPlant(switch_model("S2", "walking"), "walking", seed=seed)
        p.reset()
        r = _run(p, [0.0] * 3 + [1.1] * 6)
        assert p.last is not None
        return r, p.last.acc, p.last.beat_times

    a, acc_a, beats_a = session(11)
    b, acc_b, beats_b = session(11)
    _, acc_c, _ = session(12)
    for key in a:
        assert np.array_equal(a[key], b[key], equal_nan=True)
    assert np.array_equal(acc_a, acc_b)
    assert np.array_equal(beats_a, beats_b)
    assert not np.allclose(acc_a, acc_c)
    # reset(seed) starts the same session again
    p = SensorLevelPlant(switch_model("S2", "walking"), "walking", seed=0)
    p.reset(11)
    r = _run(p, [0.0] * 3 + [1.1] * 6)
    assert np.array_equal(r["hr"], a["hr"])


def test_raw_data_of_the_last_step() -> None:
    p = SensorLevelPlant(switch_model("S1", "cycling"), "cycling", seed=1)
    p.reset()
    p.step(0.0, 10.0)
    first = p.last
    assert first is not None
    assert first.rr_s.size == first.beat_times.size - 1  # the first beat has no interval
    p.step(0.9, 10.0)
    f = p.last
    assert f is not None
    assert (f.t_start, f.t_end) == (10.0, 20.0)
    assert f.acc.shape == (500, 3) and f.belt.shape == (250,)
    assert f.acc_t0 == 10.0 and f.belt_t0 == 10.0
    assert f.rr_s.size == f.beat_times.size
    assert f.rr_s[0] == pytest.approx(f.beat_times[0] - first.beat_times[-1])
    assert np.allclose(60.0 / f.rr_s, p.true_hr, rtol=0.1)  # HRV: a few % around the HR
    assert np.array_equal(f.hr_t, np.arange(11.0, 21.0))
    assert p.last_rr is f.rr_s and p.last_acc is f.acc and p.last_belt is f.belt


def test_any_dt() -> None:
    p = SensorLevelPlant(switch_model("S1", "cycling"), "cycling", seed=1)
    p.reset()
    for _ in range(8):
        p.step(0.9, 3.7)
    assert p.t == pytest.approx(29.6)
    hr = [p.step(0.9, 0.4) for _ in range(10)]
    assert all(math.isfinite(h) for h in hr)
    assert abs(hr[-1] - p.true_hr) < 5.0
    assert abs(p.er_est - 0.9) < 0.05


def test_human_wrapped_plant_reports_the_cadence_performed() -> None:
    human = HumanActuation.for_exercise(switch_model("S1", "cycling"), "cycling", seed=2)
    p = SensorLevelPlant(human, "cycling", seed=2)
    p.reset()
    r = _run(p, [0.6] * 12 + [1.0] * 12)
    # the cadence performed lags the cue (reference: the human model's er_true)
    assert r["er_true"][12] < 0.95
    assert np.max(np.abs(r["er_true"][14:] / 1.0 - 1.0)) < 0.1
    rel = np.abs(r["er_est"][2:] / r["er_true"][2:] - 1.0)
    assert np.median(rel) < 0.01


@pytest.mark.parametrize(("subject", "exercise"), [("S1", "cycling"), ("S2", "rowing")])
def test_closed_loop_pi_in_sensor_mode(subject: str, exercise: str) -> None:
    band = exercise_spec(exercise).band
    ideal = run_closed_loop(switch_model(subject, exercise), PiController(), band=band)
    sensed = run_closed_loop(
        SensorLevelPlant(switch_model(subject, exercise), exercise, seed=3),
        PiController(),
        band=band,
    )
    assert np.all((sensed.er_target >= band[0]) & (sensed.er_target <= band[1]))
    assert np.all(np.isfinite(sensed.hr_meas))
    assert abs(sensed.hr_rest - 70.0) < 1.0  # expected: the plant's HR_rest
    # stable: the last 2 minutes of each 10-minute segment are near the target on average
    for seg in range(3):
        tail = slice(seg * 60 + 48, seg * 60 + 60)
        assert abs(np.mean(sensed.hr_true[tail] - sensed.hr_target[tail])) < 3.0
    # expected: the same run with exact measurements, within a few bpm of RMSE
    assert abs(sensed.rmse_bpm - ideal.rmse_bpm) < 3.0
    assert sensed.wall_s < 10.0


def test_rejects_bad_arguments() -> None:
    plant = switch_model("S1", "cycling")
    with pytest.raises(InvalidInputError, match="exercise"):
        SensorLevelPlant(plant, "swimming")
    with pytest.raises(InvalidInputError, match="acc_snr_db"):
        SensorLevelPlant(plant, "cycling", acc_snr_db=500.0)
    with pytest.raises(InvalidInputError, match="top_bpm"):
        RespParams(rest_bpm=20.0, top_bpm=15.0)
    p = SensorLevelPlant(plant, "cycling")
    with pytest.raises(InvalidInputError, match="dt"):
        p.step(1.0, 0.0)
    with pytest.raises(InvalidInputError, match="er_hz"):
        p.step(-1.0, 10.0)
