"""The CSV export: a zip of the control log, every raw stream, alarms and markers.

Files (UTF-8, comma-separated, a header row, ``.`` as decimal point, empty cells for
missing values, rows in time order):

- ``control_log.csv``: the 10-s control log;
- ``hr_samples.csv``, ``rr_samples.csv``, ``acc_samples.csv``, ``resp_samples.csv``,
  ``er_samples.csv``: the raw streams as stored;
- ``vo2_measured.csv``: the gas analyser's breaths, when a file is attached;
- ``alarms.csv``, ``markers.csv``;
- ``README.txt``: every column with its unit (:data:`COLUMNS`).

Text that a spreadsheet would run as a formula (a cell starting with ``=``, ``+``, ``-``,
``@``, a tab or a carriage return: a marker note ``=HYPERLINK(...)``, say) is written with a
leading ``'``, as OWASP advises against CSV injection; the apostrophe makes the spreadsheet
show the text as text. Numbers are never changed (``-1.5`` stays a number), nor is text that
is a plain decimal number.

Rows are read from the store in batches, so an hour of 50 Hz data does not sit in memory
as ORM objects.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import zipfile
from collections.abc import Iterator, Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.reports.model import ReportNotFoundError
from cardiopace.store import models as m

__all__ = ["COLUMNS", "session_csv_zip"]

COLUMNS: dict[str, list[tuple[str, str]]] = {
    "control_log.csv": [
        ("tick", "control tick number (0, 1, ...), one per 10 s"),
        ("t", "s since the session start; the row holds the period (t - 10, t]"),
        ("phase", "protocol phase"),
        ("hr", "beats/min, mean HR of the period"),
        ("d_hr", "beats/min, HR - HR_rest"),
        ("hr_target", "beats/min, HR_T (HR protocols)"),
        ("vo2_target", "ml/min/kg, VO2 target (VO2 protocols)"),
        ("er_target", "Hz, ER_T chosen at t (the cue for the next 10 s)"),
        ("er_est", "Hz, ER_est of the period"),
        ("resp_rate", "breaths/min, RespR"),
        ("vo2_est", "ml/min/kg, VO2 estimated from HR, ER and RespR"),
        ("prbs_bit", "0 or 1, the PRBS bit (identification protocols)"),
        ("a1", "ARX parameter a1 (RLS estimate; A(q) y = B(q) u, y = dHR bpm, u = ER Hz)"),
        ("a2", "ARX parameter a2"),
        ("b1", "ARX parameter b1, bpm/Hz"),
        ("b2", "ARX parameter b2, bpm/Hz"),
        ("p11", "RLS covariance diagonal, a1"),
        ("p22", "RLS covariance diagonal, a2"),
        ("p33", "RLS covariance diagonal, b1"),
        ("p44", "RLS covariance diagonal, b2"),
        ("gamma", "H-infinity level of a redesign (set only on a redesign tick)"),
        ("controller_num", "JSON list, controller numerator (redesign ticks)"),
        ("controller_den", "JSON list, controller denominator (redesign ticks)"),
        ("cue", "cue shown: speed_up, slow_down, maintain, stop, ..."),
        (
            "delivered",
            "true if the cue reached the subject as a command (loop on); false if advisory "
            "or held back",
        ),
        (
            "sent",
            "false if the cue was held back, not even shown as advisory (the session "
            "stopped, or shut down, before its row was stored); empty before this column",
        ),
        ("reason", "which rule chose the cue (control, hr_ceiling, ...)"),
    ],
    "hr_samples.csv": [("t", "s since the session start"), ("bpm", "beats/min, 1-Hz HR")],
    "rr_samples.csv": [("t", "s since the session start"), ("rr_s", "s, R-R interval")],
    "acc_samples.csv": [
        ("t", "s since the session start"),
        ("ax", "m/s², accelerometer x (50 Hz)"),
        ("ay", "m/s², accelerometer y"),
        ("az", "m/s², accelerometer z"),
    ],
    "resp_samples.csv": [
        ("t", "s since the session start"),
        ("value", "respiratory belt signal, arbitrary units"),
    ],
    "er_samples.csv": [("t", "s since the session start"), ("er_hz", "Hz, ER_est")],
    "vo2_measured.csv": [
        ("t", "s since the session start (the import's time offset applied)"),
        ("vo2", "ml/min/kg, one breath of the gas analyser"),
    ],
    "alarms.csv": [
        ("t", "s since the session start, raised"),
        ("priority", "high, medium or low"),
        ("kind", "alarm kind"),
        ("message", "text shown to the clinician"),
        ("cleared_t", "s since the session start, when the condition ended"),
        ("acknowledged_by", "clinician id who acknowledged it"),
        ("acknowledged_at", "UTC time of the acknowledgement (ISO 8601)"),
    ],
    "markers.csv": [
        ("t", "s since the session start"),
        ("note", "text"),
        ("author", "who placed it, e.g. clinician:3"),
    ],
}
"""The columns of every file, with their units, as written in ``README.txt``."""

_STREAMS: dict[str, type[m.Base]] = {
    "hr_samples.csv": m.HrSample,
    "rr_samples.csv": m.RrSample,
    "acc_samples.csv": m.AccSample,
    "resp_samples.csv": m.RespSample,
    "er_samples.csv": m.ErSample,
}
_BATCH = 20_000
# what spreadsheets (Excel, LibreOffice, Sheets) take as the start of a formula (OWASP)
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def _text(v: str) -> str:
    """``v`` made inert for spreadsheets: a leading ``'`` when it would start a formula."""
    if v.startswith(_FORMULA_START) and not _DECIMAL.fullmatch(v):
        return "'" + v
    return v


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    if isinstance(v, list | dict):
        return json.dumps(v)
    if hasattr(v, "isoformat"):
        return v.isoformat()
    if isinstance(v, str):
        # only text from the store gets here: numbers took the branches above
        return _text(v)
    return v


def _write(
    zf: zipfile.ZipFile, name: str, header: Sequence[str], rows: Iterator[Sequence[Any]]
) -> int:
    n = 0
    with zf.open(name, "w") as raw, io.TextIOWrapper(raw, encoding="utf-8", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        # csv quotes a field for the characters of its line terminator only, so a note
        # holding a CR would come out unquoted and split its row for a reader; a row with
        # one goes through a writer whose terminator holds CR (the row ends in CRLF, which
        # every reader takes)
        w_cr = csv.writer(fh, lineterminator="\r\n")
        w.writerow(header)
        for r in rows:
            cells = [_cell(v) for v in r]
            has_cr = any(isinstance(c, str) and "\r" in c for c in cells)
            (w_cr if has_cr else w).writerow(cells)
            n += 1
    return n


def _rows(db: Session, stmt: Any) -> Iterator[Sequence[Any]]:
    for part in db.execute(stmt.execution_options(yield_per=_BATCH)).partitions():
        yield from part


def _readme(session: m.ExerciseSession, counts: dict[str, int]) -> str:
    lines = [
        f"cardiopace session {session.id}: {session.exercise}, protocol {session.protocol}, "
        f"controller {session.controller}, state {session.state}",
        f"started {session.started_at.isoformat() if session.started_at else '-'}, "
        f"ended {session.ended_at.isoformat() if session.ended_at else '-'} (UTC)",
        "",
        "CSV files: UTF-8, comma-separated, one header row, '.' decimal point, empty cell =",
        "missing value, rows in time order. Times t are seconds of session time since the",
        "session's start.",
        "",
    ]
    for name, cols in COLUMNS.items():
        if name not in counts:
            continue
        lines.append(f"{name} ({counts[name]} rows)")
        lines.extend(f"  {c}: {u}" for c, u in cols)
        lines.append("")
    return "\n".join(lines)


def _tables(db: Session, session_id: int) -> list[tuple[str, list[str], Any]]:
    """Each CSV file of the zip, in the zip's order: its name, header and query (the
    measured VO2 only when some was attached)."""
    cl = [c for c, _ in COLUMNS["control_log.csv"]]
    tables: list[tuple[str, list[str], Any]] = [
        (
            "control_log.csv",
            cl,
            sa.select(*[getattr(m.ControlLogEntry, c) for c in cl])
            .where(m.ControlLogEntry.session_id == session_id)
            .order_by(m.ControlLogEntry.tick),
        )
    ]
    for name, model in _STREAMS.items():
        names = [c for c, _ in COLUMNS[name]]
        query = (
            sa.select(*[getattr(model, c) for c in names])
            .where(model.session_id == session_id)  # type: ignore[attr-defined]
            .order_by(model.t, model.id)  # type: ignore[attr-defined]
        )
        tables.append((name, names, query))
    has_vo2 = db.scalar(sa.select(sa.func.count()).where(m.Vo2Measurement.session_id == session_id))
    if has_vo2:
        tables.append(
            (
                "vo2_measured.csv",
                ["t", "vo2"],
                sa.select(m.Vo2Measurement.t, m.Vo2Measurement.vo2)
                .where(m.Vo2Measurement.session_id == session_id)
                .order_by(m.Vo2Measurement.t, m.Vo2Measurement.id),
            )
        )
    alarm_names = [c for c, _ in COLUMNS["alarms.csv"]]
    tables.append(
        (
            "alarms.csv",
            alarm_names,
            sa.select(*[getattr(m.Alarm, c) for c in alarm_names])
            .where(m.Alarm.session_id == session_id)
            .order_by(m.Alarm.t, m.Alarm.id),
        )
    )
    tables.append(
        (
            "markers.csv",
            ["t", "note", "author"],
            sa.select(m.Marker.t, m.Marker.note, m.Marker.author)
            .where(m.Marker.session_id == session_id)
            .order_by(m.Marker.t, m.Marker.id),
        )
    )
    return tables


def session_csv_zip(db: Session, session_id: int) -> bytes:
    """The session's data as a zip of CSV files (see the module docstring).

    Parameters
    ----------
    db : Session
        Read only.
    session_id : int

    Returns
    -------
    bytes
        The zip archive.

    Raises
    ------
    ReportNotFoundError
        No such session.
    """
    row = db.get(m.ExerciseSession, session_id)
    if row is None:
        raise ReportNotFoundError(f"session_id {session_id} does not exist")
    buf = io.BytesIO()
    counts: dict[str, int] = {}
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, header, query in _tables(db, session_id):
            counts[name] = _write(zf, name, header, _rows(db, query))
        zf.writestr("README.txt", _readme(row, counts))
    return buf.getvalue()
