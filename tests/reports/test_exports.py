"""CSV zip and TCX exports of real simulated sessions.

References: the database's own row counts (sqlite3), the official TCX v2 schema
(``tests/data/tcx/TrainingCenterDatabasev2.xsd``, validated with lxml), and the stored
1-Hz HR samples for the trackpoints.
"""

from __future__ import annotations

import csv
import io
import math
import zipfile
from pathlib import Path

import pytest

from cardiopace.reports import build_report, report_html, report_tcx, session_csv_zip
from cardiopace.reports.model import ReportError, ReportNotFoundError
from tests.reports.conftest import INTERRUPT_AT_S, MARKER, Case

pytestmark = pytest.mark.slow

XSD = Path(__file__).resolve().parents[1] / "data" / "tcx" / "TrainingCenterDatabasev2.xsd"
NS = {"tc": "http://www.garmin.com/xmlschemas/TrainingCenterDatabase/v2"}
TABLES = {
    "control_log.csv": "control_log",
    "hr_samples.csv": "hr_samples",
    "rr_samples.csv": "rr_samples",
    "acc_samples.csv": "acc_samples",
    "resp_samples.csv": "resp_samples",
    "er_samples.csv": "er_samples",
    "alarms.csv": "alarms",
    "markers.csv": "markers",
}


def _zip(c: Case) -> zipfile.ZipFile:
    with c.db() as db:
        return zipfile.ZipFile(io.BytesIO(session_csv_zip(db, 1)))


def _csv(zf: zipfile.ZipFile, name: str) -> list[list[str]]:
    return list(csv.reader(io.StringIO(zf.read(name).decode("utf-8"))))


@pytest.mark.parametrize("name", ["hr", "vo2", "interrupted"])
def test_csv_zip_row_counts_equal_the_database(cases: dict[str, Case], name: str) -> None:
    c = cases[name]
    zf = _zip(c)
    tables = dict(TABLES)
    if name == "vo2":
        tables["vo2_measured.csv"] = "vo2_measurements"
    assert set(zf.namelist()) == {*tables, "README.txt"}
    readme = zf.read("README.txt").decode("utf-8")
    for fname, table in tables.items():
        rows = _csv(zf, fname)
        (n,) = c.rows(f"SELECT count(*) FROM {table} WHERE session_id = 1")[0]
        assert len(rows) - 1 == n, fname
        header = rows[0]
        # README names every column of every file
        section = readme.split(f"{fname} (", 1)[1].split("\n\n", 1)[0]
        for col in header:
            assert f"  {col}: " in section, (fname, col)
        if n and "t" in header:
            ts = [float(r[header.index("t")]) for r in rows[1:]]
            assert ts == sorted(ts), f"{fname} is not in time order"
    # values survive: the first HR sample equals the database's
    t0, bpm0 = c.rows("SELECT t, bpm FROM hr_samples ORDER BY t, id LIMIT 1")[0]
    first = _csv(zf, "hr_samples.csv")[1]
    assert (float(first[0]), float(first[1])) == (t0, bpm0)
    assert "m/s²" in readme and "breaths/min" in readme


def test_csv_zip_holds_the_marker_and_of_a_missing_session_fails(cases: dict[str, Case]) -> None:
    zf = _zip(cases["hr"])
    markers = _csv(zf, "markers.csv")
    assert markers[1][1] == MARKER
    with cases["hr"].db() as db, pytest.raises(ReportNotFoundError, match="session_id 5"):
        session_csv_zip(db, 5)


def _validate(xml: bytes) -> object:
    from lxml import etree

    schema = etree.XMLSchema(etree.parse(str(XSD)))
    doc = etree.fromstring(xml)
    assert schema.validate(doc), schema.error_log
    return doc


@pytest.mark.parametrize("name", ["hr", "vo2", "interrupted"])
def test_tcx_validates_and_has_a_trackpoint_per_second_with_hr(
    cases: dict[str, Case], name: str
) -> None:
    c = cases[name]
    with c.db() as db:
        report = build_report(db, 1)
    doc = _validate(report_tcx(report))
    # the seconds with HR, from the database: sample at t counts for second ceil(t)
    hr_rows = c.rows("SELECT t, bpm FROM hr_samples WHERE bpm > 0 ORDER BY t")
    seconds: dict[int, list[float]] = {}
    for t, bpm in hr_rows:
        seconds.setdefault(math.ceil(t), []).append(bpm)
    points = doc.findall(".//tc:Trackpoint", NS)  # type: ignore[attr-defined]
    assert len(points) == len(seconds) > 100
    got = [int(p.find("tc:HeartRateBpm/tc:Value", NS).text) for p in points]
    want = [round(sum(v) / len(v)) for _, v in sorted(seconds.items())]
    assert got == want
    act = doc.find(".//tc:Activity", NS)  # type: ignore[attr-defined]
    assert act.get("Sport") == "Biking"  # cycling
    laps = act.findall("tc:Lap", NS)
    ran = [p for p in report.phases if p.reached]
    assert len(laps) == len(ran)
    assert laps[0].find("tc:Intensity", NS).text == "Resting"
    cad = [int(x.text) for x in doc.findall(".//tc:Cadence", NS)]  # type: ignore[attr-defined]
    assert cad and all(0 <= x <= 254 for x in cad)
    # pedalling in the band (0.36-1.4 Hz) gives 21.6-84 rev/min once exercising
    assert max(cad) <= 1.4 * 60 * 1.1 + 1


def test_the_interrupted_session_exports_with_the_interruption_shown(
    cases: dict[str, Case],
) -> None:
    c = cases["interrupted"]
    with c.db() as db:
        report = build_report(db, 1)
    assert report.state == "interrupted"
    last = max(
        c.rows(f"SELECT max(t) FROM {t}")[0][0] or 0.0
        for t in ("control_log", "hr_samples", "acc_samples", "er_samples", "resp_samples")
    )
    assert report.interrupted_at_t == pytest.approx(last)
    assert INTERRUPT_AT_S - 15 < last < INTERRUPT_AT_S + 15
    ex = report.phases[1]
    assert ex.reached and ex.run_s == pytest.approx(last - 120.0)
    html = report_html(report)
    assert "INTERRUPTED at session time" in html
    assert "Phases cut short or not run: exercise" in html
    # the figures mark the interruption: a red line at its time (minutes)
    assert f'"x0":{last / 60.0}' in html.replace(" ", "")
    doc = _validate(report_tcx(report))
    laps = doc.findall(".//tc:Lap", NS)  # type: ignore[attr-defined]
    assert float(laps[-1].find("tc:TotalTimeSeconds", NS).text) == pytest.approx(
        last - 120.0, abs=0.05
    )


def test_tcx_of_a_session_that_never_started_is_refused(cases: dict[str, Case]) -> None:
    import dataclasses

    with cases["hr"].db() as db:
        report = build_report(db, 1)
    with pytest.raises(ReportError, match="never started"):
        report_tcx(dataclasses.replace(report, started_at=None))
