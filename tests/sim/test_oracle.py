"""Tests of the benchmark's open-loop floor (cardiopace.sim.oracle and its search)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear, minimize

from cardiopace.science.controllers import ControlContext
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hinf_control import FixedHinfController
from cardiopace.science.presets import exercise_spec
from cardiopace.sim.floor_problem import (
    FloorProblem,
    floor_problem,
    mode_sequence,
    simulate_switch,
)
from cardiopace.sim.floor_search import coordinate_sweep, mode_qp
from cardiopace.sim.loop import run_closed_loop
from cardiopace.sim.oracle import OracleController, optimise_floor
from cardiopace.sim.subjects import switch_model

CASES = [(s, e) for s in ("S1", "S2") for e in ("walking", "cycling", "rowing")]

# expected: docs/thesis.md, "The switch-model benchmark", noise-free floor table (bpm)
THESIS_FLOOR = {
    ("S1", "walking"): 2.856,
    ("S1", "cycling"): 3.237,
    ("S1", "rowing"): 2.382,
    ("S2", "walking"): 2.707,
    ("S2", "cycling"): 2.905,
    ("S2", "rowing"): 4.127,
}


# the floor problem's decision length: 180 ticks, of which the last changes no scored HR
N_DECIDE = 179


def _random_sequence(subject: str, exercise: str, seed: int, n: int = N_DECIDE) -> np.ndarray:
    lo, hi = exercise_spec(exercise).band
    rng = np.random.default_rng(seed)
    # blocks of constant ER with jitter: rows switch often, as in the floor's sequences
    u = np.repeat(rng.uniform(lo, hi, 36), 5) + rng.normal(0.0, 0.05, 180)
    return np.clip(u, lo, hi)[:n]


@pytest.fixture(scope="module")
def hinf_runs() -> dict[tuple[str, str], tuple[float, np.ndarray]]:
    """FixedHinfController closed-loop RMSE and ER_T of each case."""
    out = {}
    for s, e in CASES:
        r = run_closed_loop(switch_model(s, e), FixedHinfController(), band=exercise_spec(e).band)
        out[(s, e)] = (r.rmse_bpm, r.er_target)
    return out


@pytest.mark.parametrize(("subject", "exercise"), CASES)
def test_simulate_switch_equals_the_plant_object(subject: str, exercise: str) -> None:
    # reference: SwitchModelPlant.step, after the 5-min rest at ER = 0 as run_closed_loop does
    spec = exercise_spec(exercise)
    plant = switch_model(subject, exercise)
    u = _random_sequence(subject, exercise, 7, n=180)
    # ERs 1e-9 Hz either side of the thresholds. Not the thresholds themselves: the plant
    # applies the mean ER of the period, and (0.42 * 10) / 10 = 0.42000000000000004 puts
    # rowing's u = hi in row 3 where the stated rule (and simulate_switch) says row 2.
    u[10:14] = (
        spec.switch_lo - 1e-9,
        spec.switch_lo + 1e-9,
        spec.switch_hi - 1e-9,
        spec.switch_hi + 1e-9,
    )
    plant.reset()
    for _ in range(30):
        plant.step(0.0, 10.0)
    hr = np.array([plant.step(float(x), 10.0) for x in u])
    y = simulate_switch(plant.theta_rows, spec.switch_lo, spec.switch_hi, u, band=spec.band)
    np.testing.assert_allclose(y + 70.0, hr, rtol=0, atol=1e-12)
    assert mode_sequence(u, spec.switch_lo, spec.switch_hi)[10:14].tolist() == [0, 1, 1, 2]
    at = [spec.switch_lo, spec.switch_hi]
    assert mode_sequence(at, spec.switch_lo, spec.switch_hi).tolist() == [0, 1]


@pytest.mark.parametrize(("subject", "exercise"), CASES)
def test_floor_is_below_the_thesis_floor_and_the_causal_controller(
    subject: str, exercise: str, hinf_runs: dict[tuple[str, str], tuple[float, np.ndarray]]
) -> None:
    band = exercise_spec(exercise).band
    hinf_rmse, hinf_er = hinf_runs[(subject, exercise)]
    res = optimise_floor(subject, exercise, starts=[hinf_er], n_perturb=20, time_budget_s=30.0)
    assert res.er.shape == (180,)
    assert np.all((res.er >= band[0]) & (res.er <= band[1]))
    # expected: within 2 % of the floor of docs/thesis.md, or better
    assert res.rmse_bpm <= THESIS_FLOOR[(subject, exercise)] * 1.02
    # expected: no causal controller beats the floor (its sequence is one of the starts)
    assert res.rmse_bpm <= hinf_rmse + 1e-9
    # reference: the plant object, replaying the sequence through the closed-loop runner
    replay = run_closed_loop(switch_model(subject, exercise), OracleController(res.er), band=band)
    assert replay.rmse_bpm == pytest.approx(res.rmse_bpm, rel=0, abs=1e-9)
    np.testing.assert_allclose(replay.hr_true, res.hr, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(replay.hr_target, res.hr_target)


def test_floor_is_deterministic_given_the_seed() -> None:
    a = optimise_floor("S2", "walking", n_random=1, n_perturb=5, time_budget_s=60.0, seed=3)
    b = optimise_floor("S2", "walking", n_random=1, n_perturb=5, time_budget_s=60.0, seed=3)
    assert not a.stopped_by_time
    np.testing.assert_array_equal(a.er, b.er)
    assert a.rmse_bpm == b.rmse_bpm


@settings(max_examples=15, deadline=None)
@given(case=st.sampled_from(CASES), seed=st.integers(0, 2**32 - 1))
def test_coordinate_sweep_never_increases_the_cost(case: tuple[str, str], seed: int) -> None:
    # reference: the cost evaluated by simulating the sequence before and after
    p = floor_problem(*case)
    u = _random_sequence(*case, seed)
    v = coordinate_sweep(p, u)
    assert np.all((v >= p.band[0]) & (v <= p.band[1]))
    assert p.cost(v) <= p.cost(u) * (1 + 1e-12)
    # the last tick has nothing after it: its ER is the exact minimiser over the sweep's
    # feasible set, the band less 1e-9 Hz around each threshold (FloorProblem.intervals)
    # (reference: a 2e-4 Hz grid over that set, the other ERs fixed)
    grid = np.linspace(*p.band, round((p.band[1] - p.band[0]) / 2e-4) + 1)
    near = np.minimum(np.abs(grid - p.switch_lo), np.abs(grid - p.switch_hi)) < 2e-9
    w = v.copy()
    costs = []
    for x in grid[~near]:
        w[-1] = x
        costs.append(p.cost(w))
    assert p.cost(v) <= min(costs) + 1e-9


@pytest.mark.parametrize(("subject", "exercise"), [("S1", "cycling"), ("S2", "rowing")])
def test_mode_qp_is_the_exact_bounded_least_squares(subject: str, exercise: str) -> None:
    # reference: scipy.optimize.lsq_linear (BVLS) on the same mode-fixed problem, with the
    # matrix M built column by column from simulate_switch's unit responses
    p = floor_problem(subject, exercise)
    u = coordinate_sweep(p, _random_sequence(subject, exercise, 11))
    modes = mode_sequence(u, p.switch_lo, p.switch_hi)
    iv = p.intervals()
    lower, upper = iv[modes, 0], iv[modes, 1]
    # y is linear in u for fixed rows; build M from the plant with the rows forced
    m = np.empty((p.n, p.n))
    for k in range(p.n):
        m[:, k] = _forced_rows_response(p.theta_rows, modes, k)
    ref = lsq_linear(m, p.target, bounds=(lower, upper), method="bvls", tol=1e-14)
    v = mode_qp(p, u)
    np.testing.assert_array_equal(mode_sequence(v, p.switch_lo, p.switch_hi), modes)
    assert p.cost(v) <= p.cost(u)
    assert p.cost(v) == pytest.approx(float(np.sum((m @ ref.x - p.target) ** 2)), rel=1e-8)


def _forced_rows_response(rows: np.ndarray, modes: np.ndarray, k: int) -> np.ndarray:
    y = np.zeros(modes.size)
    u = np.zeros(modes.size)
    u[k] = 1.0
    for t in range(modes.size):
        a1, a2, b1, b2 = rows[modes[t]]
        y[t] = (
            -a1 * (y[t - 1] if t >= 1 else 0.0)
            - a2 * (y[t - 2] if t >= 2 else 0.0)
            + b1 * u[t]
            + b2 * (u[t - 1] if t >= 1 else 0.0)
        )
    return y


def test_oracle_controller_replays_by_tick() -> None:
    er = np.linspace(0.5, 1.0, 180)
    c = OracleController(er)
    with pytest.raises(InvalidInputError, match="reset"):
        c.update(100.0, 0.5, 0.0)
    c.reset(ControlContext((0.36, 1.4), 70.0))
    assert c.update(math.nan, 0.0, 0.0) == 0.5
    assert c.update(120.0, 0.9, 1790.0) == 1.0
    with pytest.raises(InvalidInputError, match="tick"):
        c.update(100.0, 0.5, 1800.0)
    with pytest.raises(InvalidInputError, match="tick"):
        c.update(100.0, 0.5, 15.0)


def test_bad_input_raises() -> None:
    lo, hi = exercise_spec("rowing").band
    with pytest.raises(InvalidInputError, match="subject"):
        optimise_floor("S3", "walking")
    with pytest.raises(InvalidInputError, match="exercise"):
        optimise_floor("S1", "swimming")
    with pytest.raises(InvalidInputError, match="band"):
        optimise_floor("S1", "rowing", starts=[np.full(180, hi + 0.01)])
    with pytest.raises(InvalidInputError, match="180 samples"):
        optimise_floor("S1", "rowing", starts=[np.full(179, lo)])
    with pytest.raises(InvalidInputError, match="time_budget_s"):
        optimise_floor("S1", "rowing", time_budget_s=0.0)
    p = floor_problem("S1", "rowing")
    with pytest.raises(InvalidInputError, match="band"):
        coordinate_sweep(p, np.full(180, lo - 0.01))
    with pytest.raises(InvalidInputError, match=f"{N_DECIDE} samples"):
        mode_qp(p, np.full(180, lo))
    with pytest.raises(InvalidInputError, match=">= 0"):
        simulate_switch(p.theta_rows, p.switch_lo, p.switch_hi, [0.5, -0.1])
    with pytest.raises(InvalidInputError, match="band"):
        simulate_switch(p.theta_rows, p.switch_lo, p.switch_hi, [0.5, 0.7], band=(lo, hi))
    with pytest.raises(InvalidInputError, match="3 x 4"):
        simulate_switch(np.ones((2, 4)), p.switch_lo, p.switch_hi, [0.5])
    with pytest.raises(InvalidInputError, match="thresholds"):
        simulate_switch(p.theta_rows, 0.5, 0.4, [0.5])
    with pytest.raises(InvalidInputError, match="band"):
        OracleController(np.full(180, 0.7)).reset(ControlContext((lo, hi), 70.0))
    with pytest.raises(InvalidInputError, match="finite"):
        OracleController([0.5, math.nan])


# -- the floor under a rate limit (the safety supervisor's 0.1 Hz per tick) -------------

STEP = 0.1


def _short_problem(subject: str, exercise: str, n: int, max_step: float | None = STEP):
    p = floor_problem(subject, exercise, max_step_hz=max_step)
    return FloorProblem(
        p.theta_rows,
        p.switch_lo,
        p.switch_hi,
        p.band,
        p.target[:n],
        p.hr_rest,
        name=p.name,
        max_step=max_step,
    )


def test_projection_is_feasible_and_leaves_feasible_sequences_alone() -> None:
    p = floor_problem("S1", "cycling", max_step_hz=STEP)
    u = _random_sequence("S1", "cycling", 5)
    with pytest.raises(InvalidInputError, match="per tick"):
        p.check_sequence(u)
    v = p.project(u)
    assert np.max(np.abs(np.diff(v))) <= STEP + 1e-12
    assert np.all((v >= p.band[0]) & (v <= p.band[1]))
    assert v[0] == u[0]  # the first ER after rest is free
    np.testing.assert_array_equal(p.project(v), v)
    p.check_sequence(v)


@pytest.mark.parametrize(("subject", "exercise"), [("S1", "walking"), ("S2", "rowing")])
def test_rate_limited_mode_qp_matches_an_independent_solver(subject: str, exercise: str) -> None:
    # reference: scipy.optimize.minimize (SLSQP) on the same mode-fixed least squares with
    # the rows' intervals as bounds and the rate limit as linear inequalities, M built
    # from the forced-row unit responses; 40 ticks keep the reference quick
    n = 40
    p = _short_problem(subject, exercise, n)
    u = p.project(_random_sequence(subject, exercise, 3)[:n])
    u = coordinate_sweep(p, u)
    modes = mode_sequence(u, p.switch_lo, p.switch_hi)
    iv = p.intervals()
    lower, upper = iv[modes, 0], iv[modes, 1]
    m = np.empty((n, n))
    for k in range(n):
        m[:, k] = _forced_rows_response(p.theta_rows, modes, k)
    d = np.eye(n - 1, n, k=1) - np.eye(n - 1, n)
    scale = float(np.sum((m @ u - p.target) ** 2))  # SLSQP converges on a cost of order 1
    ref = minimize(
        lambda x: float(np.sum((m @ x - p.target) ** 2)) / scale,
        u,
        jac=lambda x: 2.0 * m.T @ (m @ x - p.target) / scale,
        bounds=list(zip(lower, upper, strict=True)),
        constraints=[
            {"type": "ineq", "fun": lambda x: STEP - d @ x, "jac": lambda x: -d},
            {"type": "ineq", "fun": lambda x: STEP + d @ x, "jac": lambda x: d},
        ],
        method="SLSQP",
        options={"ftol": 1e-15, "maxiter": 5000},
    )
    assert ref.success
    v = mode_qp(p, u)
    p.check_sequence(v)  # inside the band and the rate limit
    np.testing.assert_array_equal(mode_sequence(v, p.switch_lo, p.switch_hi), modes)
    assert p.cost(v) <= p.cost(u)
    assert p.cost(v) == pytest.approx(float(np.sum((m @ ref.x - p.target) ** 2)), rel=1e-7)


@settings(max_examples=10, deadline=None)
@given(case=st.sampled_from(CASES), seed=st.integers(0, 2**32 - 1))
def test_rate_limited_sweep_stays_feasible_and_never_increases_the_cost(
    case: tuple[str, str], seed: int
) -> None:
    p = floor_problem(*case, max_step_hz=STEP)
    u = p.project(_random_sequence(*case, seed))
    v = coordinate_sweep(p, u)
    p.check_sequence(v)
    assert p.cost(v) <= p.cost(u) * (1 + 1e-12)


@pytest.mark.slow
def test_rate_limited_floor_is_feasible_replays_and_bounds_a_limited_controller() -> None:
    subject, exercise = "S1", "cycling"
    band = exercise_spec(exercise).band
    hinf = run_closed_loop(
        switch_model(subject, exercise), FixedHinfController(), band=band, max_step_hz=STEP
    )
    res = optimise_floor(
        subject,
        exercise,
        starts=[hinf.er_target],
        max_step_hz=STEP,
        n_random=0,
        n_perturb=5,
        time_budget_s=60.0,
    )
    assert "rate limit 0.1 Hz" in res.method
    assert np.max(np.abs(np.diff(res.er))) <= STEP + 1e-9
    # no controller under the same limit beats it (its sequence is one of the starts)
    assert res.rmse_bpm <= hinf.rmse_bpm + 1e-9
    # reference: the plant object, replayed through the runner with the same rate limit
    replay = run_closed_loop(
        switch_model(subject, exercise), OracleController(res.er), band=band, max_step_hz=STEP
    )
    assert replay.rmse_bpm == pytest.approx(res.rmse_bpm, rel=0, abs=1e-9)
    # the limit costs something: started from the limited floor, the unlimited search
    # finds a lower one (the switch model rewards cadence jumps between rows)
    free = optimise_floor(
        subject, exercise, starts=[res.er], n_random=0, n_perturb=5, time_budget_s=60.0
    )
    assert free.rmse_bpm < res.rmse_bpm
