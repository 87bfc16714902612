"""A long 1-Hz trace is thinned for display without losing its peaks (reports/figures.py)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from cardiopace.reports.figures import MAX_LINE_POINTS, decimate_min_max


def test_a_short_trace_is_unchanged() -> None:
    t = np.arange(100.0)
    y = np.cos(t)
    out_t, out_y = decimate_min_max(t, y)
    assert out_t is t and out_y is y


def test_a_long_trace_keeps_its_extremes_within_the_budget() -> None:
    rng = np.random.default_rng(7)
    t = np.arange(100_000.0)  # about 28 h at 1 Hz
    y = 70 + 10 * np.sin(t / 600) + rng.normal(0, 2, t.size)
    y[54_321] = 190.0  # one beat-to-beat spike a clinician must still see
    y[12_345] = 31.0
    out_t, out_y = decimate_min_max(t, y)
    assert out_t.size <= MAX_LINE_POINTS
    assert np.all(np.diff(out_t) > 0)
    assert 54_321.0 in out_t and 12_345.0 in out_t
    assert out_y.max() == 190.0 and out_y.min() == 31.0
    # every point kept is a sample of the trace, at its own time
    idx = out_t.astype(np.int64)
    assert np.array_equal(out_y, y[idx])
    # each bucket's range is that of the samples it stands for
    edges = np.linspace(0, t.size, MAX_LINE_POINTS // 2 + 1).astype(np.int64)
    for a, b in list(itertools.pairwise(edges))[::97]:
        inside = out_y[(out_t >= a) & (out_t < b)]
        assert inside.min() == y[a:b].min() and inside.max() == y[a:b].max()


def test_a_gap_stays_a_gap() -> None:
    t = np.arange(20_000.0)
    y = np.full(t.size, 75.0)
    y[5_000:9_000] = math.nan  # the belt was off
    out_t, out_y = decimate_min_max(t, y)
    gap = (out_t >= 5_000) & (out_t < 9_000)
    assert gap.any() and np.isnan(out_y[gap]).all()
    assert np.isfinite(out_y[~gap]).all()


def test_too_small_a_budget_is_refused() -> None:
    with pytest.raises(ValueError, match="max_points must be at least 2"):
        decimate_min_max(np.arange(5.0), np.arange(5.0), max_points=1)
