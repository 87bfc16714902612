"""The clean bench gives the table it gave before the code was reorganised.

``tests/data/bench/clean-no-oracle.json`` is ``cardiopace bench --variants clean
--no-oracle --json`` as made from the science and simulator code of the commit it names.
Moving code between modules must not change a figure: each row's RMSE and overshoot are
compared as the table prints them (0.01 bpm, 0.1 %), and the cue's smoothness to 1e-4 Hz.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cardiopace.bench.closed_loop import run_bench

pytestmark = pytest.mark.slow

BASELINE = Path(__file__).resolve().parents[1] / "data" / "bench" / "clean-no-oracle.json"


def test_the_clean_bench_gives_the_stored_table() -> None:
    stored = json.loads(BASELINE.read_text())["rows"]
    rows = run_bench(variants=("clean",), oracle=False)
    got = {
        (r.subject, r.exercise, r.variant, r.controller): (
            f"{r.rmse_bpm:.2f}",
            f"{r.overshoot_pct:.1f}",
            f"{r.d_er_rms:.4f}",
        )
        for r in rows
    }
    want = {
        (s["subject"], s["exercise"], s["variant"], s["controller"]): (
            f"{s['rmse_bpm']:.2f}",
            f"{s['overshoot_pct']:.1f}",
            f"{s['d_er_rms']:.4f}",
        )
        for s in stored
    }
    assert len(want) == 42
    assert got == want
