"""The benchmark page: its table against the rows it was given (hand-made BenchRows with
round numbers), its figures' data (the JSON the page draws), and one real tiny benchmark
run (``run_bench``) rendered and opened in headless chromium."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from cardiopace.bench.closed_loop import BenchRow, run_bench
from cardiopace.bench.html import bench_report_html
from cardiopace.science.errors import InvalidInputError
from tests.reports.conftest import ARTIFACTS


def _row(subject: str, exercise: str, variant: str, controller: str, rmse: float) -> BenchRow:
    return BenchRow(
        subject, exercise, variant, controller, rmse, 2.0, 2.5, 1.0, 0.01, 0.9, 0.4, 1.3, 0, 0.1
    )


ROWS = [
    _row("S1", "cycling", "clean", "pi", 3.0),
    _row("S1", "cycling", "clean", "adaptive-hinf", 2.5),
    _row("S1", "cycling", "noisy", "pi", 4.0),
    _row("S2", "rowing", "clean", "pi", 5.0),
]


def _figures(html: str) -> list[dict[str, Any]]:
    m = re.search(r'<script type="application/json" id="figures-json">(.*?)</script>', html)
    assert m is not None
    return json.loads(m.group(1))  # type: ignore[no-any-return]


def test_bench_table_and_figures_hold_the_rows() -> None:
    html = bench_report_html(ROWS, note="seed 0")
    # RMSE and RMSE/floor (floor 2.0 bpm): 3.0 -> 1.50x, 2.5 -> 1.25x
    assert "3.00 (1.50×)" in html and "2.50 (1.25×)" in html and "4.00 (2.00×)" in html
    # S2 rowing has no adaptive-hinf run: an empty cell, not a made-up number
    assert '<td class="n">—</td>' in html
    assert "<h2>Variant: clean</h2>" in html and "<h2>Variant: noisy</h2>" in html
    figs = _figures(html)
    assert [f["key"] for f in figs] == ["case0", "case1"]
    bars = {t["name"]: t for t in figs[0]["data"]}
    assert bars["clean"]["x"] == ["pi", "adaptive-hinf"]
    assert bars["clean"]["y"] == [3.0, 2.5]
    assert bars["noisy"]["y"] == [4.0, None]
    assert figs[0]["layout"]["shapes"][0]["y0"] == 2.0  # the floor line
    # the --json shape (as_dict) gives the same page
    assert bench_report_html([r.as_dict() for r in ROWS], note="seed 0") == html


def test_bench_page_refuses_empty_or_foreign_rows() -> None:
    with pytest.raises(InvalidInputError, match="at least one"):
        bench_report_html([])
    with pytest.raises(InvalidInputError, match="missing"):
        bench_report_html([{"subject": "S1"}])


@pytest.mark.slow
def test_a_real_bench_run_renders_and_opens_offline(browser: Any, tmp_path: Path) -> None:
    rows = run_bench(
        controllers=["pi"], variants=["clean"], cases=[("S1", "cycling")], oracle=False
    )
    cohort = [
        {
            "controller": "pi",
            "runs": 3,
            "rmse_median_bpm": 3.2,
            "rmse_p95_bpm": 4.1,
            "overshoot_median_pct": 2.5,
            "overshoot_p95_pct": 7.4,
            "unstable": 0,
            "out_of_band": 0,
            "rejected_designs": 0,
        }
    ]
    html = bench_report_html(rows, cohort_summary=cohort)
    path = tmp_path / "bench.html"
    path.write_text(html, encoding="utf-8")
    page = browser.new_page(viewport={"width": 900, "height": 1000})
    errors: list[str] = []
    foreign: list[str] = []

    def route(r: Any) -> None:
        if r.request.url == path.as_uri():
            r.continue_()
        else:
            foreign.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(path.as_uri())
    page.wait_for_selector('body[data-plots-ready="1"]', state="attached", timeout=30_000)
    assert not errors and not foreign, (errors, foreign)
    ys = page.evaluate("() => document.querySelector('.js-plotly-plot').data[0].y")
    assert ys == pytest.approx([rows[0].rmse_bpm])
    text = page.inner_text("body")
    assert "3.20" in text  # the cohort table
    assert "Overshoot p95 (%)" in text and "\t7.4\t" in text
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "bench_html.png"), full_page=True)
    page.close()
