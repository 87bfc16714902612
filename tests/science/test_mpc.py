"""Tests of the constrained MPC (cardiopace.science.mpc).

References: cardiopace.science.arx.simulate (an independent simulation) for the prediction
matrices; the constraints themselves; the mean model for closed-loop properties.
"""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.arx import ArxModel, simulate
from cardiopace.science.controllers import ControlContext
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.mpc import MpcController, prediction_matrices
from cardiopace.science.presets import MEAN_MODEL

BAND = (0.36, 1.4)


def test_prediction_matrices_match_simulation() -> None:
    # reference: arx.simulate on the whole input. In its indexing y[t] depends on u[t-1]:
    # at "now" = index 20, y[20] is known, u[19] was applied, u[20..34] are the decisions
    # and y[21..35] the predictions.
    rng = np.random.default_rng(0)
    m = ArxModel(MEAN_MODEL[:2], MEAN_MODEL[2:])
    u = rng.uniform(0.5, 1.2, 36)
    y = simulate(m, u)
    f, g = prediction_matrices(MEAN_MODEL, y[20], y[19], u[19], 15)
    np.testing.assert_allclose(f @ u[20:35] + g, y[21:36], rtol=1e-10, atol=1e-9)


def _run(ctrl: MpcController, gain_scale: float, targets: list[float], **ctx_kw: object):
    a1, a2, b1, b2 = MEAN_MODEL
    b1, b2 = b1 * gain_scale, b2 * gain_scale
    n = len(targets)
    ctrl.reset(
        ControlContext(
            BAND, 70.0, 10.0, target=lambda t: targets[min(int(t // 10), n - 1)], **ctx_kw
        )  # type: ignore[arg-type]
    )
    y, up = [0.0, 0.0], 0.0
    hr, us = [], []
    for k in range(n):
        u = ctrl.update(70.0 + y[0], up, k * 10.0)
        yn = -a1 * y[0] - a2 * y[1] + b1 * u + b2 * up
        y, up = [yn, y[0]], u
        hr.append(70.0 + yn)
        us.append(u)
    return np.array(hr), np.array(us)


def test_offset_free_under_model_error_without_adaptation() -> None:
    # the plant's gain is 1.5x the model's (80 bpm/Hz); 120 bpm needs ER = 50/80 = 0.62 Hz,
    # inside the band. The output-disturbance estimate removes the steady-state error even
    # with adaptation off.
    hr, us = _run(MpcController(adapt=False), 1.5, [120.0] * 80)
    assert abs(hr[-1] - 120.0) < 0.05
    assert np.all((us >= BAND[0]) & (us <= BAND[1]))


def test_band_and_rate_limit_are_respected() -> None:
    _, us = _run(MpcController(), 1.0, [150.0] * 30 + [90.0] * 30, max_step_hz=0.05)
    assert np.all((us >= BAND[0] - 1e-12) & (us <= BAND[1] + 1e-12))
    assert np.max(np.abs(np.diff(us))) <= 0.05 + 1e-9


def test_a_fall_limit_of_its_own_reaches_the_plan() -> None:
    # from a high HR target to a low one: limited both ways the cue falls 0.05 Hz per tick;
    # with a fall limit of the band's width it may fall further at once, and still rises by
    # at most 0.05 Hz
    targets = [150.0] * 30 + [90.0] * 30
    _, both = _run(MpcController(), 1.0, targets, max_step_hz=0.05)
    _, free = _run(MpcController(), 1.0, targets, max_step_hz=0.05, max_fall_hz=1.04)
    assert np.max(-np.diff(both)) <= 0.05 + 1e-9
    assert np.max(-np.diff(free)) > 0.2
    assert np.max(np.diff(free)) <= 0.05 + 1e-9
    assert np.all((free >= BAND[0] - 1e-12) & (free <= BAND[1] + 1e-12))


@pytest.mark.parametrize(
    "theta0",
    [MEAN_MODEL, (-0.9698, 0.1119, -9.1032, 1.4981)],  # the mean model; one with gain < 0
    ids=["mean", "unusable"],
)
def test_a_session_that_continues_holds_the_cue_in_force_on_target(
    theta0: tuple[float, float, float, float],
) -> None:
    # a resumed session (ControlContext.er_start): HR at the mean model's steady state for
    # the cue in force, HR_rest + K er0 with K = (b1 + b2) / (1 + a1 + a2), and the target
    # there. The internal model starts in that steady state, so the plan is to hold er0;
    # started from rest it would see the whole 48-bpm rise as a disturbance to cancel.
    # Its RLS waits for two of the session's own samples (its regressor's past). A
    # resumed session's theta0 is its last logged estimate, which may be one the MPC
    # cannot use (a negative gain); it then runs on the mean model, and starts from there.
    a1, a2, b1, b2 = MEAN_MODEL
    er0 = 0.9
    hr = 70.0 + (b1 + b2) / (1.0 + a1 + a2) * er0
    ctx = ControlContext(
        BAND,
        70.0,
        target=lambda t: hr,
        max_step_hz=0.1,
        max_fall_hz=0.5,
        er_start=er0,
        theta0=theta0,
    )
    c = MpcController()
    c.reset(ctx)
    for k in range(2):
        assert c.update(hr, er0, 10.0 * k) == pytest.approx(er0, abs=1e-6)
        assert c.theta == theta0  # exactly: not updated
    # far above its target, the first move falls by the fall limit and no more
    c.reset(ctx)
    assert c.update(hr + 60.0, er0, 0.0) == pytest.approx(er0 - 0.5)


def test_preview_moves_before_the_step_and_causal_does_not() -> None:
    targets = [90.0] * 40 + [110.0] * 40
    _, us_prev = _run(MpcController(preview=True), 1.0, targets)
    _, us_caus = _run(MpcController(preview=False), 1.0, targets)
    # settled at the same ER before the step ...
    assert us_caus[35] == pytest.approx(us_caus[30], abs=1e-3)
    # ... but with preview ER_T rises in the ticks before the target changes
    assert us_prev[39] > us_caus[39] + 0.02


def test_errors() -> None:
    with pytest.raises(InvalidInputError, match="horizon"):
        MpcController(horizon=1)
    with pytest.raises(InvalidInputError, match="reset"):
        MpcController().update(80.0, 1.0, 0.0)


def test_missing_hr_never_speeds_up() -> None:
    c = MpcController()
    c.reset(ControlContext(BAND, 70.0, 10.0, target=lambda t: 130.0))
    u1 = c.update(80.0, 1.0, 0.0)
    u2 = c.update(float("nan"), u1, 10.0)
    assert u2 <= u1 and u2 <= 0.5 * (BAND[0] + BAND[1])


def test_first_cue_from_rest_is_not_held_by_the_rate_limit() -> None:
    # From rest (ER = 0, below the band) a 0.1-Hz rate limit cannot be met by any cue in
    # the band; the first cue has no previous cue to be limited against (as the safety
    # supervisor treats it), so a 60-bpm error starts at the band's top, and the limit
    # holds from the second cue on.
    _, us = _run(MpcController(), 1.0, [130.0] * 30, max_step_hz=0.1)
    assert us[0] == pytest.approx(BAND[1], abs=1e-6)
    assert np.max(np.abs(np.diff(us))) <= 0.1 + 1e-9


def test_mpc_moves_from_the_cue_the_rules_gave() -> None:
    # reference: the rate limit, 0.1 Hz from the last cue actually given
    band = (0.36, 1.4)
    c = MpcController()
    c.reset(ControlContext(band, 70.0, 10.0, target=lambda t: 140.0, max_step_hz=0.1))
    first = c.update(72.0, 0.0, 0.0)
    assert first > 0.9  # far below the target: a fast first cue
    c.applied(0.4)  # the rules held it low instead
    assert c.update(75.0, 0.4, 10.0) <= 0.5 + 1e-9
