"""The PDF report: the HTML report printed by the system chromium through Playwright.

The page is loaded from memory (``page.set_content``) with every network request refused
(the report needs none), plotly draws its figures as SVG (so they stay vector in the PDF),
and the printer waits for ``body[data-plots-ready="1"]`` before ``page.pdf``. Every page
carries the subject and the session in its header and ``page X of Y`` in its footer.

Chromium is ``CARDIOPACE_CHROMIUM`` if set, else ``chromium`` on the ``PATH``, else
``/usr/bin/chromium`` (Debian's package); Playwright's own browser download is never used.
Playwright's sync API cannot run inside a running asyncio loop: call :func:`html_to_pdf`
from a worker thread in an async service.
"""

from __future__ import annotations

import os
import shutil
from html import escape
from pathlib import Path
from typing import Any

from cardiopace.reports.html import report_html, utc
from cardiopace.reports.model import Report, ReportError

__all__ = ["CHROMIUM_ARGS", "find_chromium", "html_to_pdf", "report_pdf"]

CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
"""Arguments for a headless chromium without network chatter."""


def find_chromium() -> str:
    """Path of the chromium executable (see the module docstring).

    Raises
    ------
    ReportError
        If none is installed.
    """
    env = os.environ.get("CARDIOPACE_CHROMIUM")
    for cand in (env, shutil.which("chromium"), "/usr/bin/chromium"):
        if cand and Path(cand).exists():
            return cand
    raise ReportError(
        "the PDF report needs chromium: install Debian's chromium package "
        "or set CARDIOPACE_CHROMIUM to its path"
    )


def html_to_pdf(
    html: str, *, header: str = "", timeout_s: float = 60.0, chromium: str | None = None
) -> bytes:
    """Print ``html`` to A4 PDF bytes in headless chromium.

    Parameters
    ----------
    html : str
        A self-contained page; it must set ``data-plots-ready="1"`` on its body when drawn.
    header : str
        Plain text shown at the top of every page.
    timeout_s : float, s
        How long to wait for the page to be drawn.
    chromium : str, optional
        Executable; default :func:`find_chromium`.

    Raises
    ------
    ReportError
        No chromium or Playwright, or the page did not finish drawing.
    """
    exe = chromium or find_chromium()
    try:
        from playwright.sync_api import Error as PlaywrightError
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise ReportError("the PDF report needs the playwright package") from exc
    header_tpl = (
        '<div style="font-size:8px;width:100%;padding:0 12mm;color:#57606a;'
        f'font-family:system-ui,sans-serif">{escape(header)}</div>'
    )
    footer_tpl = (
        '<div style="font-size:8px;width:100%;padding:0 12mm;text-align:right;color:#57606a;'
        'font-family:system-ui,sans-serif">page <span class="pageNumber"></span> of '
        '<span class="totalPages"></span></div>'
    )
    timeout_ms = timeout_s * 1000.0
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_page()

                def refuse(route: Any) -> None:
                    route.abort()

                page.route("**/*", refuse)
                page.set_content(html, wait_until="load", timeout=timeout_ms)
                page.wait_for_selector(
                    'body[data-plots-ready="1"]', state="attached", timeout=timeout_ms
                )
                page.emulate_media(media="print")
                pdf: bytes = page.pdf(
                    format="A4",
                    display_header_footer=True,
                    header_template=header_tpl,
                    footer_template=footer_tpl,
                    print_background=True,
                    margin={"top": "20mm", "bottom": "16mm", "left": "12mm", "right": "12mm"},
                )
            finally:
                browser.close()
    except PlaywrightError as exc:
        raise ReportError(f"chromium could not print the report: {exc}") from exc
    return pdf


def report_pdf(report: Report, *, timeout_s: float = 60.0) -> bytes:
    """The session report as A4 PDF bytes (see the module docstring).

    Raises
    ------
    ReportError
        No chromium or Playwright available, or the page could not be printed.
    """
    header = (
        f"{report.subject['name']} · session {report.session_id} · {report.exercise} · "
        f"{report.protocol} · {utc(report.started_at)} · {report.state}"
    )
    return html_to_pdf(report_html(report), header=header, timeout_s=timeout_s)
