"""Property tests of the science core, beyond those in test_rls.py,
test_safety.py and test_exercise_rate.py: extreme magnitudes, no excitation, long runs,
the forgetting variant; the safety supervisor fed every kind of HR reading and controller
output at once; the ER estimator streamed in arbitrary chunks of rails, constants, spikes
and NaN gaps."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.exercise_rate import ErEstimator
from cardiopace.science.rls import RlsConfig, rls_init, rls_update
from cardiopace.science.safety import (
    CueReason,
    SafetyConfig,
    check,
    on_hr_sample,
    safety_init,
    supervise,
)

# finite floats of every magnitude: huge, tiny (subnormal included), zero, either sign
_mag = st.one_of(
    st.floats(-1e150, 1e150, allow_nan=False, allow_infinity=False),
    st.floats(-1e-150, 1e-150, allow_nan=False, allow_infinity=False),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-300, 1e100, -1e100]),
)
_phi = st.lists(_mag, min_size=4, max_size=4)


def _check_state(theta: np.ndarray, p: np.ndarray) -> None:
    assert np.all(np.isfinite(theta)), theta
    assert np.all(np.isfinite(p)), p
    np.testing.assert_array_equal(p, p.T)
    assert np.min(np.linalg.eigvalsh(p)) >= -1e-9 * max(1.0, float(np.trace(p)))


@settings(max_examples=150, deadline=None)
@given(
    steps=st.lists(st.tuples(_phi, _mag), min_size=1, max_size=30),
    forgetting=st.one_of(st.none(), st.floats(0.5, 1.0)),
)
@example(steps=[([1e150, 1e150, 1e150, 1e150], 1e150)] * 3, forgetting=None)
# found by this test (forgetting variant): P - K φ^T P left an eigenvalue of -2e-14 that
# the division by λ and later steps grew to -1e-9; fixed by clipping in rls_update
@example(
    steps=[([0.0] * 4, 0.0)] * 11
    + [
        ([0.0, 0.0, 15278487.0, 1.0], 0.0),
        ([0.0, 0.0, 6792649.0, 8.0], 83543.0),
        ([81592320.0, 0.0, 0.0, 0.0], 0.0),
    ],
    forgetting=0.9,
)
@example(steps=[([1e-150, 0.0, 1e-150, 5e-324], 1e-300)] * 5, forgetting=0.9)
def test_rls_finite_and_symmetric_psd_at_any_magnitude(
    steps: list[tuple[list[float], float]], forgetting: float | None
) -> None:
    cfg = RlsConfig(forgetting=forgetting)
    s = rls_init()
    for phi, y in steps:
        try:
            s = rls_update(s, phi, y, cfg).state
        except InvalidInputError:
            continue  # a refused input (e.g. an overflowing product) must leave s as it was
        _check_state(s.theta, s.p)


@settings(max_examples=25, deadline=None)
@given(
    phi=_phi,
    y=_mag,
    n=st.integers(200, 600),
    forgetting=st.one_of(st.none(), st.floats(0.9, 1.0)),
)
def test_rls_no_excitation_long_runs_stay_finite(
    phi: list[float], y: float, n: int, forgetting: float | None
) -> None:
    # the same regressor again and again (rank one, no excitation elsewhere)
    cfg = RlsConfig(forgetting=forgetting)
    s = rls_init()
    for _ in range(n):
        try:
            s = rls_update(s, phi, y, cfg).state
        except InvalidInputError:
            break
    _check_state(s.theta, s.p)


_anything = st.one_of(
    st.none(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e308, -1e308, 0.0, -0.0, 5e-324]),
)
_bands = st.tuples(st.floats(0.05, 2.0), st.floats(0.01, 3.0)).map(lambda p: (p[0], p[0] + p[1]))


@settings(max_examples=150, deadline=None)
@given(
    band=_bands,
    age=st.floats(10.0, 100.0),
    max_step=st.floats(0.001, 1.0),
    loop_on=st.booleans(),
    ticks=st.lists(
        st.tuples(
            _anything,  # controller output
            _anything,  # ER estimate
            st.lists(_anything, max_size=12),  # HR readings of the period
            st.booleans(),  # hr_ok
            st.floats(0.0, 30.0),  # gap before the tick, s
        ),
        min_size=1,
        max_size=25,
    ),
)
def test_safety_er_target_always_finite_and_in_band(
    band: tuple[float, float],
    age: float,
    max_step: float,
    loop_on: bool,
    ticks: list[tuple[object, object, list[object], bool, float]],
) -> None:
    cfg = SafetyConfig(band=band, age=age, max_step_hz=max_step, start_in_advisory=not loop_on)
    s = safety_init(cfg, 0.0)
    t = 0.0
    prev: float | None = None
    for u, est, hrs, hr_ok, gap in ticks:
        for i, bpm in enumerate(hrs):
            s, _ = on_hr_sample(s, t + (i + 1) * gap / (len(hrs) + 1), bpm)  # type: ignore[arg-type]
        t += gap
        s, _ = check(s, t)
        s, out = supervise(s, t, u, est, hr_ok)  # type: ignore[arg-type]
        assert out.er_target is not None and math.isfinite(out.er_target)
        assert band[0] <= out.er_target <= band[1], (out.er_target, band)
        assert out.beep_period_s is not None and math.isfinite(out.beep_period_s)
        if prev is not None and out.er_target > prev:
            assert out.reason is CueReason.CONTROL
            assert out.er_target - prev <= max_step * (1 + 1e-12)
        prev = out.er_target


_rail = 16 * 9.80665
_chunks = st.lists(
    st.tuples(
        st.sampled_from(["noise", "const", "rail", "spike", "sine", "nan"]),
        st.integers(0, 300),
        st.floats(0.0, _rail),
    ),
    min_size=1,
    max_size=12,
)


@settings(max_examples=30, deadline=None)
@given(chunks=_chunks, seed=st.integers(0, 2**16), exercise=st.sampled_from(["walking", "rowing"]))
@example(chunks=[("rail", 300, _rail)] * 6, seed=0, exercise="rowing")
@example(
    chunks=[("const", 300, 0.0), ("nan", 10, 1.0), ("sine", 300, 50.0)], seed=1, exercise="walking"
)
def test_er_estimate_in_band_or_zero_streamed_in_any_chunks(
    chunks: list[tuple[str, int, float]], seed: int, exercise: str
) -> None:
    # API contract: a NaN sample is refused (InvalidInputError) and the state is unchanged;
    # every estimate is finite and 0.0 (no rhythm) or inside the band
    est = ErEstimator.for_exercise(exercise)
    lo, hi = est.band
    rng = np.random.default_rng(seed)
    n_done = 0
    for kind, n, amp in chunks:
        i = np.arange(n_done, n_done + n)
        if kind == "noise":
            x = amp * rng.standard_normal((n, 3))
        elif kind == "const":
            x = np.full((n, 3), amp)
        elif kind == "rail":
            x = np.where((i // 7 % 2 == 0)[:, None], _rail, -_rail) * np.ones((n, 3))
        elif kind == "spike":
            x = rng.normal(size=(n, 3))
            x[rng.random((n, 3)) < 0.05] = _rail
        elif kind == "sine":
            x = amp * np.sin(2 * np.pi * 1.0 * i / 50.0)[:, None] * np.array([1.0, 0.5, 0.2])
        else:
            x = rng.normal(size=(max(n, 1), 3))
            x[0, 0] = math.nan
            with pytest.raises(InvalidInputError):
                est.push(x)
            continue
        for o in est.push(x):
            assert math.isfinite(o.er_hz) and math.isfinite(o.er_sd_hz)
            assert o.er_hz == 0.0 or lo <= o.er_hz <= hi, o
            assert o.locked == (o.er_hz != 0.0)
        n_done += n
