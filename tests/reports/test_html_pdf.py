"""The HTML report in headless chromium, and the PDF through pdftoppm and pdftotext.

Every request the page makes other than the page itself is refused and recorded (the
report must need none); console errors fail the test. The figures' data are read from the
page (``.js-plotly-plot`` elements' ``.data``) and compared with the database's rows
(sqlite3). Screenshots and the PDF pages (PNG, 80 dpi) go to ``artifacts/reports/``.
"""

from __future__ import annotations

import math
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from cardiopace.reports import build_report, report_html, report_pdf
from cardiopace.reports.html import fmt
from cardiopace.reports.model import ReportError
from cardiopace.reports.pdf import find_chromium
from tests.reports.conftest import ARTIFACTS, MARKER, NAME, Case, require_browser


def _report(c: Case) -> Any:
    with c.db() as db:
        return build_report(db, 1)


def _open(browser: Any, html: str, path: Path) -> tuple[Any, list[str], list[str]]:
    path.write_text(html, encoding="utf-8")
    url = path.as_uri()
    page = browser.new_page(viewport={"width": 900, "height": 1200})
    errors: list[str] = []
    foreign: list[str] = []

    def route(r: Any) -> None:
        if r.request.url == url:
            r.continue_()
        else:
            foreign.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(url)
    page.wait_for_selector('body[data-plots-ready="1"]', state="attached", timeout=30_000)
    return page, errors, foreign


def _plots(page: Any) -> list[dict[str, Any]]:
    return page.evaluate(
        """() => [...document.querySelectorAll('.js-plotly-plot')].map((d) => ({
            id: d.id,
            traces: d.data.map((t) => ({ name: t.name, x: t.x, y: t.y })),
            svg: d.querySelectorAll('svg.main-svg').length,
        }))"""
    )


def _nan_none(v: float | None) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


@pytest.mark.slow
def test_html_opens_offline_without_errors_and_its_figures_hold_the_data(
    cases: dict[str, Case], browser: Any, tmp_path: Path
) -> None:
    c = cases["hr"]
    page, errors, foreign = _open(browser, report_html(_report(c)), tmp_path / "hr.html")
    assert not errors, errors
    assert not foreign, foreign
    plots = {p["id"]: p for p in _plots(page)}
    assert list(plots) == ["hr-plot", "er-plot", "resp-plot", "vo2-plot", "params-plot"]
    assert all(p["svg"] >= 1 for p in plots.values())  # drawn as SVG
    hr = {t["name"]: t for t in plots["hr-plot"]["traces"]}
    rows = c.rows("SELECT t, bpm FROM hr_samples ORDER BY t, id")
    assert hr["HR"]["y"] == pytest.approx([b for _, b in rows])
    assert hr["HR"]["x"] == pytest.approx([t / 60 for t, _ in rows])
    log = c.rows("SELECT t, hr_target, er_target, er_est, a1 FROM control_log ORDER BY tick")
    assert hr["HR_T"]["y"] == [_nan_none(r[1]) for r in log]
    er = {t["name"]: t for t in plots["er-plot"]["traces"]}
    assert er["ER_T"]["y"] == [r[2] for r in log]
    assert er["ER_est"]["y"] == pytest.approx([r[3] for r in log])
    params = {t["name"]: t for t in plots["params-plot"]["traces"]}
    assert params["a1"]["y"] == [r[4] for r in log]
    # one dotted line per redesign on the parameter plot
    n_gamma = c.rows("SELECT count(*) FROM control_log WHERE gamma IS NOT NULL")[0][0]
    shapes = page.evaluate(
        "() => document.getElementById('params-plot').layout.shapes"
        ".filter((s) => s.line.dash === 'dot').length"
    )
    assert shapes == n_gamma >= 1
    text = page.inner_text("body")
    assert NAME in text and MARKER in text
    for (kind,) in c.rows("SELECT kind FROM alarms"):
        assert kind in text
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "report_hr_html.png"), full_page=True)
    page.close()


@pytest.mark.slow
def test_vo2_report_figure_holds_the_measured_vo2(
    cases: dict[str, Case], browser: Any, tmp_path: Path
) -> None:
    c = cases["vo2"]
    report = _report(c)
    page, errors, foreign = _open(browser, report_html(report), tmp_path / "vo2.html")
    assert not errors and not foreign, (errors, foreign)
    plots = {p["id"]: p for p in _plots(page)}
    vo2 = {t["name"]: t for t in plots["vo2-plot"]["traces"]}
    assert set(vo2) == {"VO2_est", "VO2 target", "VO2 measured (10-s)"}
    est = c.rows("SELECT vo2_est FROM control_log ORDER BY tick")
    assert vo2["VO2_est"]["y"] == [r[0] for r in est]
    measured = [y for y in vo2["VO2 measured (10-s)"]["y"] if y is not None]
    assert len(measured) == report.metrics.whole.vo2_n
    text = page.inner_text("body")
    assert "Measured VO2 (gas analyser)" in text
    assert fmt(report.metrics.whole.vo2_rmse, 2) in text
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "report_vo2_html.png"), full_page=True)
    page.close()


def _pdf_pages(pdf: bytes, stem: str) -> tuple[list[Path], str]:
    if shutil.which("pdftoppm") is None or shutil.which("pdftotext") is None:
        pytest.fail("pdftoppm and pdftotext are needed (Debian: apt-get install poppler-utils)")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{stem}.pdf"
    path.write_bytes(pdf)
    for old in ARTIFACTS.glob(f"{stem}-*.png"):
        old.unlink()
    subprocess.run(["pdftoppm", "-r", "80", "-png", str(path), str(ARTIFACTS / stem)], check=True)
    text = subprocess.run(
        ["pdftotext", "-layout", str(path), "-"], check=True, capture_output=True, text=True
    ).stdout
    return sorted(ARTIFACTS.glob(f"{stem}-*.png")), text


@pytest.mark.slow
def test_pdf_renders_and_its_text_holds_subject_metrics_and_protocol(
    cases: dict[str, Case],
) -> None:
    require_browser()
    report = _report(cases["hr"])
    pdf = report_pdf(report)
    assert pdf.startswith(b"%PDF")
    pages, text = _pdf_pages(pdf, "report_hr")
    assert len(pages) >= 2
    assert all(p.stat().st_size > 5_000 for p in pages)
    n = len(pages)
    # header (subject and session) and footer (page X of Y) on every page
    assert text.count(f"{NAME} · session 1") == n
    assert all(f"page {i} of {n}" in text for i in range(1, n + 1))
    ph = report.metrics.phases[0]
    for value in (fmt(ph.e_rms, 2), fmt(ph.d_er_rms, 4), fmt(ph.r_er, 2)):
        assert value in text, value
    for phase in report.phases:
        assert phase.name in text
    assert "105 bpm" in text and MARKER in text
    # the figures are vector: no raster image in the PDF for them
    assert b"/Subtype /Image" not in pdf and b"/Subtype/Image" not in pdf


@pytest.mark.slow
def test_interrupted_session_pdf_shows_the_interruption(cases: dict[str, Case]) -> None:
    require_browser()
    report = _report(cases["interrupted"])
    pages, text = _pdf_pages(report_pdf(report), "report_interrupted")
    assert pages
    assert "INTERRUPTED at session time" in text
    assert "interrupted" in text.split("\n", 1)[0]  # the page header says so


@pytest.mark.slow
def test_vo2_session_pdf(cases: dict[str, Case]) -> None:
    require_browser()
    report = _report(cases["vo2"])
    pages, text = _pdf_pages(report_pdf(report), "report_vo2")
    assert pages and "vo2-sbf" in text and "20.0 ml/min/kg" in text


def test_no_chromium_is_a_clear_report_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import cardiopace.reports.pdf as pdf_mod

    monkeypatch.setenv("CARDIOPACE_CHROMIUM", "/nonexistent/chromium")
    monkeypatch.setattr(pdf_mod.shutil, "which", lambda _name: None)
    monkeypatch.setattr(pdf_mod, "Path", lambda _p: Path("/nonexistent/x"))
    with pytest.raises(ReportError, match="needs chromium"):
        find_chromium()
