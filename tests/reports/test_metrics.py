"""The report's metrics.

Pure functions against hand calculations; then the report built from a real simulated
session against the same metrics recomputed here with numpy from the raw control-log rows
(read with sqlite3, not through the report code).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cardiopace.reports import metrics as rm
from cardiopace.reports.model import ReportNotFoundError, build_report
from cardiopace.science.errors import InvalidInputError
from tests.reports.conftest import Case

BAND = (0.36, 1.4)


def test_phase_mask_takes_rows_whose_period_lies_in_the_phase() -> None:
    t = np.array([110.0, 120.0, 130.0, 360.0, 370.0])
    # expected by the definition t0 < t <= t1: the row at 120 logs (110, 120], the rest
    assert rm.phase_mask(t, 120.0, 360.0).tolist() == [False, False, True, True, False]
    with pytest.raises(InvalidInputError, match="t0 < t1"):
        rm.phase_mask(t, 5.0, 5.0)


def test_time_to_reach_and_time_in_zone_by_hand() -> None:
    t = np.array([130.0, 140.0, 150.0, 160.0, 170.0])
    hr = np.array([80.0, 95.0, 101.0, 110.5, np.nan])
    target = np.full(5, 105.0)
    # |HR - 105| <= 5 first at t = 150 (101): 150 - 120 = 30 s
    assert rm.time_to_reach(t, hr, target, 120.0, 5.0) == 30.0
    # in zone: 101 only (110.5 is 5.5 off); 4 rows with both values: 10 s, 1/4
    assert rm.time_in_zone(hr, target, 5.0) == (10.0, 0.25)
    assert rm.time_to_reach(t, hr - 50.0, target, 120.0, 5.0) == math.inf
    assert math.isnan(rm.time_in_zone(np.full(2, np.nan), np.ones(2), 5.0)[1])


def test_at_limits_fraction_by_hand() -> None:
    u = np.array([0.36, 0.3605, 0.8, 1.4, np.nan, 1.39])
    # 0.36, 0.3605 (within 1e-3) and 1.4 of the 5 logged values
    assert rm.at_limits_fraction(u, BAND) == pytest.approx(3 / 5)
    with pytest.raises(InvalidInputError, match="band must satisfy"):
        rm.at_limits_fraction(u, (1.4, 0.36))


def test_vo2_fit_by_hand() -> None:
    y = np.array([10.0, 12.0, 14.0, np.nan, 20.0])
    yh = np.array([11.0, 12.0, 13.0, 15.0, 19.0])
    # pairs (10,11) (12,12) (14,13) (20,19): errors 1,0,1,1 -> RMSE sqrt(3/4);
    # ||y - mean y|| with mean 14: sqrt(16+4+0+36) = sqrt(56); fit = (1 - sqrt(3)/sqrt(56))*100
    rmse, fit, n = rm.vo2_fit(y, yh)
    assert n == 4
    assert rmse == pytest.approx(math.sqrt(0.75))
    assert fit == pytest.approx((1 - math.sqrt(3.0) / math.sqrt(56.0)) * 100)
    assert math.isnan(rm.vo2_fit(y[:1], yh[:1])[0])


def test_completeness_by_hand() -> None:
    out = {c.stream: c for c in rm.completeness({"hr": 90, "rr": 150, "acc": 4000}, 100.0, 96.0)}
    assert out["hr"].ratio == pytest.approx(0.9)  # 100 s at 1 Hz
    assert out["rr"].expected == pytest.approx(160.0)  # 100 s x 96/60 beats/s
    assert out["acc"].ratio == pytest.approx(0.8)  # 100 s at 50 Hz
    only_hr = {c.stream: c for c in rm.completeness({"hr": 10, "rr": 0}, 10.0, 70.0)}
    assert only_hr["rr"].expected is None and "HR, not R-R" in only_hr["rr"].basis
    with pytest.raises(InvalidInputError, match="stream must be one of"):
        rm.expected_samples("ecg", 10.0)


def test_block_metrics_on_a_known_step() -> None:
    t = np.array([130.0, 140.0, 150.0, 160.0])
    hr = np.array([70.0, 90.0, 110.0, 104.0])
    target = np.full(4, 105.0)
    u = np.array([1.0, 1.2, 1.4, 1.3])
    v = np.array([0.9, 1.1, 1.3, 1.35])
    b = rm.block_metrics(
        "ex", t, hr, target, u, v, t0=120.0, t1=160.0, band=BAND, phase_target=105.0, y0=70.0
    )
    # e_rms: errors 35, 15, -5, 1
    assert b.e_rms == pytest.approx(math.sqrt((35**2 + 15**2 + 5**2 + 1) / 4))
    # overshoot: 110 - 105 = 5 past the target, step 105 - 70 = 35
    assert b.overshoot_pct == pytest.approx(5 / 35 * 100)
    # ΔER_T,rms: diffs 0.2, 0.2, -0.1 over N - 1 = 3
    assert b.d_er_rms == pytest.approx(math.sqrt((0.04 + 0.04 + 0.01) / 3))
    assert b.r_er == pytest.approx(np.corrcoef(u, v)[0, 1])  # numpy's Pearson R
    assert b.time_to_target_s == 30.0  # 110 at t = 150 is within 5 bpm
    assert b.time_in_zone_s == 20.0 and b.zone_fraction == 0.5
    assert (b.er_t_min, b.er_t_max) == (1.0, 1.4)
    assert b.at_limits_fraction == pytest.approx(0.25)
    # a step smaller than the zone has no overshoot
    small = rm.block_metrics(
        "ex", t, hr, target, u, v, t0=120.0, t1=160.0, band=BAND, phase_target=105.0, y0=102.0
    )
    assert math.isnan(small.overshoot_pct)


def _independent_hr_metrics(c: Case) -> dict[str, float]:
    rows = c.rows(
        "SELECT t, hr, hr_target, er_target, er_est FROM control_log "
        "WHERE session_id = 1 AND t > 120 AND t <= 360 ORDER BY tick"
    )
    a = np.array([[np.nan if x is None else x for x in r] for r in rows], dtype=float)
    t, hr, tgt, u, v = a.T
    both = np.isfinite(hr) & np.isfinite(tgt)
    uu = u[np.isfinite(u)]
    pair = np.isfinite(u) & np.isfinite(v)
    inside = both & (np.abs(np.nan_to_num(hr - tgt, nan=1e9)) <= 5.0)
    first = t[inside][0] - 120.0 if inside.any() else math.inf
    before = c.rows(
        "SELECT hr FROM control_log WHERE session_id = 1 AND t <= 120 AND hr IS NOT NULL "
        "ORDER BY tick DESC LIMIT 1"
    )[0][0]
    hr_ok = hr[np.isfinite(hr)]
    over = max(0.0, float(np.max(hr_ok - 105.0))) / (105.0 - before) * 100
    lo, hi = BAND
    return {
        "e_rms": float(np.sqrt(np.mean((tgt[both] - hr[both]) ** 2))),
        "d_er_rms": float(np.sqrt(np.sum(np.diff(uu) ** 2) / (uu.size - 1))),
        "r_er": float(np.corrcoef(u[pair], v[pair])[0, 1]),
        "time_to_target_s": first,
        "time_in_zone_s": 10.0 * inside.sum(),
        "zone_fraction": inside.sum() / both.sum(),
        "er_t_min": float(uu.min()),
        "er_t_max": float(uu.max()),
        "at_limits_fraction": float(np.mean((np.abs(uu - lo) <= 1e-3) | (np.abs(uu - hi) <= 1e-3))),
        "overshoot_pct": over,
    }


@pytest.mark.slow
def test_report_metrics_equal_an_independent_recomputation(cases: dict[str, Case]) -> None:
    c = cases["hr"]
    with c.db() as db:
        report = build_report(db, 1)
    expected = _independent_hr_metrics(c)
    (phase,) = report.metrics.phases
    assert phase.label == "exercise" and phase.target == 105.0
    for key, value in expected.items():
        got = getattr(phase, key)
        assert got == pytest.approx(value, rel=1e-9, abs=1e-12), key
        # the whole session is the one control phase here
        if key not in ("time_to_target_s",):
            assert getattr(report.metrics.whole, key) == pytest.approx(value, rel=1e-9), key
    assert math.isnan(report.metrics.whole.time_to_target_s)
    # redesigns: ticks with gamma; rejected designs: design_rejected alarms
    (n_gamma,) = c.rows("SELECT count(*) FROM control_log WHERE gamma IS NOT NULL")[0]
    (n_rej,) = c.rows("SELECT count(*) FROM alarms WHERE kind = 'design_rejected'")[0]
    assert report.metrics.redesigns == n_gamma >= 1
    assert report.metrics.rejected_designs == n_rej
    # completeness: stored counts over duration x nominal rate (duration: the last time)
    ends = [
        c.rows(f"SELECT max(t) FROM {tbl}")[0][0]
        for tbl in (
            "control_log",
            "hr_samples",
            "rr_samples",
            "acc_samples",
            "resp_samples",
            "er_samples",
        )
    ]
    duration = max(x for x in ends if x is not None)
    (mean_hr,) = c.rows("SELECT avg(hr) FROM control_log WHERE hr IS NOT NULL")[0]
    nominal = {"hr": 1.0, "acc": 50.0, "resp": 25.0, "er": 5.0}
    got = {x.stream: x for x in report.metrics.completeness}
    for stream, rate in nominal.items():
        (n,) = c.rows(f"SELECT count(*) FROM {stream}_samples")[0]
        assert got[stream].received == n
        assert got[stream].ratio == pytest.approx(n / (duration * rate))
    (n_rr,) = c.rows("SELECT count(*) FROM rr_samples")[0]
    assert got["rr"].ratio == pytest.approx(n_rr / (duration * mean_hr / 60.0))
    # a healthy simulated session is nearly complete on every stream
    assert all(0.9 < x.ratio < 1.1 for x in got.values()), got


def _grid_mean(t_breath: np.ndarray, v: np.ndarray, tick_t: np.ndarray) -> np.ndarray:
    """Mean of the breaths in (t - 10, t] per tick (the runtime's 10-s view, by hand)."""
    out = np.full(tick_t.shape, np.nan)
    for i, tt in enumerate(tick_t):
        sel = (t_breath > tt - 10.0) & (t_breath <= tt)
        if sel.any():
            out[i] = v[sel].mean()
    return out


@pytest.mark.slow
def test_vo2_metrics_equal_an_independent_recomputation(cases: dict[str, Case]) -> None:
    c = cases["vo2"]
    with c.db() as db:
        report = build_report(db, 1)
    ms = report.metrics
    assert ms.tracked == "VO2" and ms.unit == "ml/min/kg" and ms.vo2_attached
    assert [b.label for b in ms.phases] == ["high", "low"]
    breaths = np.array(c.rows("SELECT t, vo2 FROM vo2_measurements ORDER BY t"), dtype=float)
    log = c.rows(
        "SELECT t, vo2_est, vo2_target FROM control_log WHERE t > 120 AND t <= 600 ORDER BY tick"
    )
    a = np.array([[np.nan if x is None else x for x in r] for r in log], dtype=float)
    t, est, tgt = a.T
    meas = _grid_mean(breaths[:, 0], breaths[:, 1], t)
    both = np.isfinite(meas) & np.isfinite(est)
    rmse = np.sqrt(np.mean((meas[both] - est[both]) ** 2))
    y = meas[both]
    fit = (1 - np.linalg.norm(y - est[both]) / np.linalg.norm(y - y.mean())) * 100
    assert ms.whole.vo2_rmse == pytest.approx(rmse, rel=1e-9)
    assert ms.whole.vo2_fit_pct == pytest.approx(fit, rel=1e-9)
    assert ms.whole.vo2_n == both.sum()
    # the ripple added to the gas file (1.5 sin) is what separates them: RMSE near 1.5/sqrt(2)
    # less the 10-s averaging; well under the ripple's amplitude
    assert 0.1 < ms.whole.vo2_rmse < 1.5
    # VO2 tracking: e_rms of VO2_est against VO2_T over the control phases
    ok = np.isfinite(est) & np.isfinite(tgt)
    assert ms.whole.e_rms == pytest.approx(np.sqrt(np.mean((tgt[ok] - est[ok]) ** 2)), rel=1e-9)
    # zone: ±5 % of the target
    inside = ok & (np.abs(np.nan_to_num(est - tgt, nan=1e9)) <= 0.05 * np.abs(np.nan_to_num(tgt)))
    assert ms.whole.time_in_zone_s == pytest.approx(10.0 * inside.sum())


@pytest.mark.slow
def test_build_report_of_a_missing_session_names_it(cases: dict[str, Case]) -> None:
    with cases["hr"].db() as db, pytest.raises(ReportNotFoundError, match="session_id 99"):
        build_report(db, 99)
