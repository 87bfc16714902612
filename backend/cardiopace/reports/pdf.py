"""The PDF report: the HTML report printed by the system chromium through Playwright.

The page is loaded from memory (``page.set_content``) with every network request refused
(the report needs none), plotly draws its figures as SVG (so they stay vector in the PDF),
and the printer waits for ``body[data-plots-ready="1"]`` before ``page.pdf``. Every page
carries the subject and the session in its header and ``page X of Y`` in its footer.

Chromium is ``CARDIOPACE_CHROMIUM`` if set, else ``chromium`` on the ``PATH``, else
``/usr/bin/chromium`` (Debian's package); Playwright's own browser download is never used.
Playwright's sync API cannot run inside a running asyncio loop: call :func:`html_to_pdf`
from a worker thread or process in an async service.

In a report worker (``keep_browser``) one chromium prints every PDF: it is launched at the
first and kept, a new page each time, and launched again only after a failure. A browser
per PDF, closed after it, overlapped the next one's launch, so a pool of one worker
briefly ran two. It is closed when the process exits (a pool worker's finalizers, or
``atexit``).
"""

from __future__ import annotations

import atexit
import multiprocessing.util
import os
import shutil
import threading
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


# this process's playwright and browser, by executable and thread (Playwright's sync
# objects belong to the thread that made them)
_warm: dict[tuple[str, int], Any] = {}
_warm_lock = threading.Lock()


def _close_warm() -> None:
    """Close this process's browser and its playwright driver."""
    for exe, ident in list(_warm):
        if ident == threading.get_ident():
            _forget(exe)
    _warm.clear()  # another thread's: its driver ends with the process


def _browser(exe: str) -> Any:
    """This process's chromium for ``exe``, launched on first use (see the module)."""
    key = (exe, threading.get_ident())
    held = _warm.get(key)
    if held is not None and held[1].is_connected():
        return held[1]
    _forget(exe)
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    try:
        browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
    except BaseException:
        pw.stop()
        raise
    if not _warm:
        atexit.register(_close_warm)
        multiprocessing.util.Finalize(None, _close_warm, exitpriority=10)
    _warm[key] = (pw, browser)
    return browser


def _forget(exe: str) -> None:
    """Drop a browser that failed, so that the next PDF launches a new one."""
    held = _warm.pop((exe, threading.get_ident()), None)
    if held is None:
        return
    pw, browser = held
    try:
        browser.close()
    except Exception:
        pass
    finally:
        pw.stop()


def html_to_pdf(
    html: str,
    *,
    header: str = "",
    timeout_s: float = 60.0,
    chromium: str | None = None,
    keep_browser: bool = False,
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
    keep_browser : bool
        Keep this thread's chromium for the next PDF (the report workers, which do
        nothing else). A kept Playwright holds its event loop in the thread, where
        ``asyncio.run`` then fails: other callers get a browser of their own, closed after.

    Raises
    ------
    ReportError
        No chromium or Playwright, or the page did not finish drawing.
    """
    exe = chromium or find_chromium()
    try:
        from playwright.sync_api import Error as PlaywrightError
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
    if not keep_browser:
        from playwright.sync_api import sync_playwright

        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
                try:
                    return _print(browser.new_page(), html, header_tpl, footer_tpl, timeout_ms)
                finally:
                    browser.close()
        except PlaywrightError as exc:
            raise ReportError(f"chromium could not print the report: {exc}") from exc
    with _warm_lock:
        try:
            return _print(_browser(exe).new_page(), html, header_tpl, footer_tpl, timeout_ms)
        except PlaywrightError as exc:
            _forget(exe)
            raise ReportError(f"chromium could not print the report: {exc}") from exc


def _print(page: Any, html: str, header_tpl: str, footer_tpl: str, timeout_ms: float) -> bytes:
    """Print ``html`` on ``page`` to A4 PDF bytes, then close the page."""

    def refuse(route: Any) -> None:
        route.abort()

    try:
        page.route("**/*", refuse)
        page.set_content(html, wait_until="load", timeout=timeout_ms)
        page.wait_for_selector('body[data-plots-ready="1"]', state="attached", timeout=timeout_ms)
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
        page.close()
    return pdf


def report_pdf(report: Report, *, timeout_s: float = 60.0, keep_browser: bool = False) -> bytes:
    """The session report as A4 PDF bytes (see the module docstring; ``keep_browser`` as
    for :func:`html_to_pdf`).

    Raises
    ------
    ReportError
        No chromium or Playwright available, or the page could not be printed.
    """
    header = (
        f"{report.subject['name']} · session {report.session_id} · {report.exercise} · "
        f"{report.protocol} · {utc(report.started_at)} · {report.state}"
    )
    return html_to_pdf(
        report_html(report), header=header, timeout_s=timeout_s, keep_browser=keep_browser
    )
