"""The CSV export does not hand a spreadsheet a formula (CSV injection, OWASP).

A marker note, an alarm message or a phase name is free text; written as it is, a cell
starting with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return is run as a formula by
Excel, LibreOffice or Sheets (``=HYPERLINK(...)`` sends data away when clicked). Such text is
written with a leading ``'``; numbers, negative ones included, are left as numbers.
"""

from __future__ import annotations

import csv
import io
import zipfile
from pathlib import Path

import pytest

from cardiopace.reports import session_csv_zip
from cardiopace.store import models as m
from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head

HYPERLINK = '=HYPERLINK("https://evil.example/?d="&A1,"details")'


def _table(zf: zipfile.ZipFile, name: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(zf.read(name).decode("utf-8"), newline="")))


@pytest.fixture
def export(tmp_path: Path) -> zipfile.ZipFile:
    url = f"sqlite:///{tmp_path / 'csv.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as db:
            clinician = m.Clinician(email="c@example.org", password_hash="x")
            db.add(clinician)
            db.flush()
            subject = m.Subject(
                owner_id=clinician.id, name="S", age=40, sex="male", mass_kg=70, height_cm=175
            )
            db.add(subject)
            db.flush()
            row = m.ExerciseSession(
                subject_id=subject.id,
                owner_id=clinician.id,
                exercise="cycling",
                protocol="custom",
                controller="pi",
                state="stopped",
            )
            db.add(row)
            db.flush()
            sid = row.id
            notes = [
                HYPERLINK,
                "+1+cmd|' /C calc'!A0",
                "@SUM(1+1)",
                "\tx",
                "\rx",
                "-2+3",
                "a\rb",
                "ok",
            ]
            for k, note in enumerate(notes):
                db.add(m.Marker(session_id=sid, t=float(k), note=note, author="clinician:1"))
            db.add(m.Alarm(session_id=sid, t=1.0, priority="low", kind="x", message="=1+1"))
            db.add(m.AccSample(session_id=sid, t=0.5, ax=-1.5, ay=0.0, az=-9.81))
            db.add(m.ControlLogEntry(session_id=sid, tick=0, t=10.0, d_hr=-3.25, phase="-rest"))
            db.commit()
            return zipfile.ZipFile(io.BytesIO(session_csv_zip(db, sid)))
    finally:
        engine.dispose()


def test_text_that_starts_a_formula_gets_a_quote(export: zipfile.ZipFile) -> None:
    notes = [r["note"] for r in _table(export, "markers.csv")]
    assert notes == [
        "'" + HYPERLINK,
        "'+1+cmd|' /C calc'!A0",
        "'@SUM(1+1)",
        "'\tx",
        "'\rx",
        "'-2+3",
        "a\rb",  # a CR inside a note no longer splits its row
        "ok",
    ]
    assert _table(export, "alarms.csv")[0]["message"] == "'=1+1"
    assert _table(export, "control_log.csv")[0]["phase"] == "'-rest"


def test_negative_numbers_stay_numbers(export: zipfile.ZipFile) -> None:
    (acc,) = _table(export, "acc_samples.csv")
    assert (acc["ax"], acc["az"]) == ("-1.5", "-9.81")
    assert float(acc["az"]) == -9.81
    assert _table(export, "control_log.csv")[0]["d_hr"] == "-3.25"
