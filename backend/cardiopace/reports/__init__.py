"""Session reports and exports: the report model and its renderers.

- :func:`build_report` reads a session into a frozen :class:`Report`;
- :func:`report_html` (self-contained HTML), :func:`report_pdf` (A4 PDF through chromium),
  :func:`report_tcx` (Training Center XML v2) render it;
- :func:`session_csv_zip` exports the session's rows as CSV files in a zip.
"""

from __future__ import annotations

from cardiopace.reports.csv_export import session_csv_zip
from cardiopace.reports.html import report_html
from cardiopace.reports.model import Report, ReportError, ReportNotFoundError, build_report
from cardiopace.reports.pdf import report_pdf
from cardiopace.reports.tcx import report_tcx

__all__ = [
    "Report",
    "ReportError",
    "ReportNotFoundError",
    "build_report",
    "report_html",
    "report_pdf",
    "report_tcx",
    "session_csv_zip",
]
