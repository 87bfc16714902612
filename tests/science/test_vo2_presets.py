"""Tests of the thesis's Δ%VO2 Hammerstein presets (cycling, rowing).

The independent reference is the printed tables themselves: the hand calculations below
use the numbers of Tables "Estimated coefficient f(u)" and "Estimated G(z)" typed in
again here, not the module's data.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hammerstein import LinearBlock
from cardiopace.science.physiology import vo2_max, vo2_rest
from cardiopace.science.presets import exercise_spec
from cardiopace.science.vo2_presets import (
    VO2_INPUTS,
    rest_output,
    steady_state_table,
    vo2_arx_init,
    vo2_preset,
    vo2_preset_names,
)

TYPICAL_D_RESP = 8.0  # breaths/min above rest
TYPICAL_D_PCT_HRMAX = 0.25  # e.g. HR 70 -> 118 bpm with HRmax 194


def _s(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def _pw(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    k = 0 if x < xs[1] else 1  # three breakpoints: two segments, extrapolated
    return ys[k] + (ys[k + 1] - ys[k]) / (xs[k + 1] - xs[k]) * (x - xs[k])


def test_names_and_inputs() -> None:
    assert vo2_preset_names() == ("cycling", "rowing")
    assert VO2_INPUTS == ("er_hz", "d_resp", "d_pct_hrmax")
    assert vo2_preset("rowing").input_names == VO2_INPUTS
    assert vo2_preset("cycling").ts == 10.0
    with pytest.raises(InvalidInputError, match="walking"):
        vo2_preset("walking")


@pytest.mark.parametrize("exercise", ["cycling", "rowing"])
def test_every_f_is_stable(exercise: str) -> None:
    m = vo2_preset(exercise)
    for blk in m.blocks:
        # expected: numpy's roots of the printed F_i all inside the unit circle
        assert np.max(np.abs(np.roots(blk.f))) < 1.0
    radii = [float(np.max(np.abs(np.roots(b.f)))) for b in m.blocks]
    print(exercise, "pole radii", radii, "dc gains", m.dc_gains())


def test_dc_gains_by_hand() -> None:
    # expected: B_i(1) / F_i(1) summed by hand from Table "Estimated G(z)"
    cyc = vo2_preset("cycling").dc_gains()
    assert cyc[0] == pytest.approx((1 - 0.4828 + 0.322) / (1 - 1.091 + 0.545 - 0.2335 + 0.01524))
    assert cyc[1] == pytest.approx((1 - 0.7866 - 0.2077) / (1 - 1.033 + 0.3887 - 0.3396))
    assert cyc[2] == pytest.approx(1 / (1 - 0.3598 + 0.1091 - 0.09779))
    row = vo2_preset("rowing").dc_gains()
    assert row[0] == pytest.approx((0.4753 + 1 - 1.448) / (1 - 1.823 + 1.295 - 0.6901 + 0.2226))
    assert row[1] == pytest.approx((1 - 0.0004589 - 0.893) / (1 - 0.09835 - 0.7398 + 0.01827))
    assert row[2] == pytest.approx(1 / (1 - 0.1031 - 0.08355 - 0.05281))


def test_cycling_steady_state_matches_hand_calculation() -> None:
    er, dr, dh = 0.9, 10.0, 0.3
    # expected: sum_i G_i(1) f_i(u_i) from the printed numbers (sigmoidnet formula of
    # MathWorks with the translation added)
    x = er - 0.3583
    f1 = (
        x * -0.0231
        + 0.02 * _s(x * 368.64 + 132.08)
        + 0.02 * _s(x * 368.64 + 132.08)
        + 0.12 * _s(x * 3.19 - 0.17)
        + 0.04 * _s(x * 15.21 - 7.66)
        - 0.0573
    )
    f2 = _pw(dr, (5.4216, 10.7831, 16.2103), (0.1205, 0.1292, 0.1544))
    f3 = _pw(dh, (0.1133, 0.1702, 0.5731), (-0.0032, 0.0147, 0.0288))
    g1 = (1 - 0.4828 + 0.322) / (1 - 1.091 + 0.545 - 0.2335 + 0.01524)
    g2 = (1 - 0.7866 - 0.2077) / (1 - 1.033 + 0.3887 - 0.3396)
    g3 = 1 / (1 - 0.3598 + 0.1091 - 0.09779)
    hand = g1 * f1 + g2 * f2 + g3 * f3
    assert vo2_preset("cycling").steady_state([er, dr, dh]) == pytest.approx(hand, rel=1e-12)


def test_rowing_steady_state_matches_hand_calculation() -> None:
    er, dr, dh = 0.45, 10.0, 0.3
    x = er - 0.2808
    f1 = (
        x * 0.0256
        + 0.01 * _s(x * 372.48 + 104.59)
        + 0.01 * _s(x * 372.48 + 104.59)
        - 0.013 * _s(x * 0.22 - 0.44)
        - 0.02 * _s(x * 168.81 - 94.94)
        - 0.0357
    )
    f2 = _pw(dr, (12.5411, 12.9880, 38.6236), (0.1925, 0.1955, 0.4031))
    f3 = _pw(dh, (0.1082, 0.3057, 0.3254), (0.1213, 0.2989, 0.3133))
    g1 = (0.4753 + 1 - 1.448) / (1 - 1.823 + 1.295 - 0.6901 + 0.2226)
    g2 = (1 - 0.0004589 - 0.893) / (1 - 0.09835 - 0.7398 + 0.01827)
    g3 = 1 / (1 - 0.1031 - 0.08355 - 0.05281)
    hand = g1 * f1 + g2 * f2 + g3 * f3
    assert vo2_preset("rowing").steady_state([er, dr, dh]) == pytest.approx(hand, rel=1e-12)


@pytest.mark.parametrize("exercise", ["cycling", "rowing"])
def test_map_over_the_band_is_a_fraction_and_rises(exercise: str) -> None:
    m = vo2_preset(exercise)
    lo, hi = exercise_spec(exercise).band
    er = np.linspace(lo, hi, 200)
    u = np.column_stack(
        [er, np.full(er.size, TYPICAL_D_RESP), np.full(er.size, TYPICAL_D_PCT_HRMAX)]
    )
    y = np.asarray(m.steady_state(u))
    print(exercise, "map", y[0], y[-1], "max at", er[np.argmax(y)])
    assert np.all((y > 0.0) & (y < 1.0))
    if exercise == "rowing":
        # rises over the whole band (slowly: ER adds only ~0.06 over it)
        assert np.all(np.diff(y) > 0.0)
    else:
        # Finding: the printed cycling model rises up to ~1.27 Hz, where the sigmoid units
        # saturate and the negative linear coefficient (-0.0231) takes over; it then falls
        # by 0.002 to the band's top (1.4 Hz). The thesis identified up to 72 pedals/min =
        # 1.2 Hz, so the test asks for a rise there and near-flatness beyond.
        inside = er <= 1.2
        assert np.all(np.diff(y[inside]) > 0.0)
        assert np.ptp(y[~inside]) < 0.01


def test_rest_inputs_findings() -> None:
    """At rest inputs (0, 0, 0) Δ%VO2 should be ~0 by its definition.

    Finding, from the printed tables (hand values: cycling f(0) = (-0.0036, 0.1117,
    -0.0388), rowing (-0.0378, 0.1083, 0.0240)): cycling reads -0.033 (near 0), rowing
    -0.134 (implausible: VO2_est below zero for a typical subject). ``rest_zeroed=True``
    is the documented correction; it moves every output by the same constant.
    """
    cyc, row = rest_output(vo2_preset("cycling")), rest_output(vo2_preset("rowing"))
    # expected: hand values from the extrapolated end segments and the sigmoid at ER = 0
    g = vo2_preset("cycling").dc_gains()
    f1 = (
        -0.3583 * -0.0231
        + 0.04 * _s(-0.3583 * 368.64 + 132.08)
        + 0.12 * _s(-0.3583 * 3.19 - 0.17)
        + 0.04 * _s(-0.3583 * 15.21 - 7.66)
        - 0.0573
    )
    f2 = _pw(0.0, (5.4216, 10.7831, 16.2103), (0.1205, 0.1292, 0.1544))
    f3 = _pw(0.0, (0.1133, 0.1702, 0.5731), (-0.0032, 0.0147, 0.0288))
    assert cyc == pytest.approx(g[0] * f1 + g[1] * f2 + g[2] * f3, rel=1e-12)
    assert abs(cyc) < 0.05
    assert row < -0.1  # the finding stated above: the printed rowing model is not 0 at rest
    for ex in ("cycling", "rowing"):
        zeroed = vo2_preset(ex, rest_zeroed=True)
        assert rest_output(zeroed) == pytest.approx(0.0, abs=1e-12)
        u = np.array([[0.5, 6.0, 0.2], [0.6, 9.0, 0.3]])
        shift = np.asarray(zeroed.steady_state(u)) - np.asarray(vo2_preset(ex).steady_state(u))
        np.testing.assert_allclose(shift, -rest_output(vo2_preset(ex)), rtol=1e-10)


def test_steady_state_table_rows() -> None:
    rows = steady_state_table("cycling", [0.8, 1.0])
    # expected: the reference subject's VO2 from physiology, and VO2rest + VO2max Δ%VO2
    v_rest, v_max = vo2_rest("male", 26, 70, 170), vo2_max(26, 70)
    m = vo2_preset("cycling")
    for r in rows:
        d = m.steady_state([r["er_hz"], TYPICAL_D_RESP, TYPICAL_D_PCT_HRMAX])
        assert r["d_pct_vo2"] == pytest.approx(d)
        assert r["vo2_ml_min_kg"] == pytest.approx(v_rest + v_max * d)
        assert r["er_per_min"] == pytest.approx(r["er_hz"] * 60)
    assert len(steady_state_table("rowing")) == 5
    with pytest.raises(InvalidInputError, match="er_values_hz"):
        steady_state_table("rowing", [float("nan")])


def test_arx_initial_guess_table() -> None:
    arx = vo2_arx_init("cycling")
    assert arx.a == (1.0, -1.349, 0.7379, -0.2106)
    blocks = arx.as_blocks()
    # the delays of Table "Estimated ARX model" equal those of Table "Estimated G(z)"
    assert [b.nk for b in blocks] == [b.nk for b in vo2_preset("cycling").blocks] == [2, 1, 3]
    assert [b.nk for b in vo2_arx_init("rowing").as_blocks()] == [2, 1, 3]
    assert all(isinstance(b, LinearBlock) and b.is_stable() for b in blocks)
