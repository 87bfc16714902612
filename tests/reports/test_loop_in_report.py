"""The report says when the loop was off and how many ticks cued the subject.

Found by an exploratory review: a session with the loop off for six minutes, or one run in
advisory mode throughout, read like any other (e_rms 30 bpm, "not reached") with nothing
saying the subject was not cued; only the CSV's ``delivered`` column held it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from cardiopace.reports import build_report, report_html
from cardiopace.reports.model import ActionItem
from cardiopace.store import models as m
from cardiopace.store.db import make_engine, make_sessionmaker
from tests.reports.conftest import Case


def _copy(c: Case, tmp_path: Path) -> str:
    path = tmp_path / "copy.db"
    shutil.copy(c.path, path)
    return f"sqlite:///{path}"


def _build(url: str, edit: object) -> tuple[object, str]:
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as db:
            edit(db)  # type: ignore[operator]
            db.commit()
            report = build_report(db, 1)
            return report, report_html(report)
    finally:
        engine.dispose()


def test_a_loop_switched_off_and_on_is_on_the_timeline(
    cases: dict[str, Case], tmp_path: Path
) -> None:
    c = cases["hr"]
    (n_cued,) = c.rows("SELECT count(*) FROM control_log WHERE cue IS NOT NULL AND cue != 'stop'")[
        0
    ]
    assert n_cued > 20
    # the cued ticks among 21-30, which the edit marks undelivered (a tick the loaded
    # machine missed cued nothing)
    (n_off,) = c.rows(
        "SELECT count(*) FROM control_log WHERE cue IS NOT NULL AND cue != 'stop'"
        " AND tick BETWEEN 21 AND 30"
    )[0]
    assert n_off >= 8

    def edit(db: object) -> None:
        for t, kind in ((200.0, "loop_off"), (300.0, "loop_on")):
            db.add(  # type: ignore[attr-defined]
                m.AuditLogEntry(
                    who="clinician:1",
                    clinician_id=None,
                    action=f"session.{kind}",
                    object_type="session",
                    object_id="1",
                    detail={"t": t, "message": kind},
                )
            )
        db.execute(  # type: ignore[attr-defined]
            m.ControlLogEntry.__table__.update()
            .where(m.ControlLogEntry.tick.between(21, 30))
            .values(delivered=False)
        )

    report, html = _build(_copy(c, tmp_path), edit)
    assert report.actions == (  # type: ignore[attr-defined]
        ActionItem(200.0, "loop_off", "clinician:1"),
        ActionItem(300.0, "loop_on", "clinician:1"),
    )
    assert (report.cues_logged, report.cues_delivered) == (n_cued, n_cued - n_off)  # type: ignore[attr-defined]
    assert "loop switched off: advisory" in html and "loop switched on" in html
    assert f"{n_cued - n_off} of the {n_cued} control ticks cued the subject" in html


def test_a_session_never_cued_says_so(cases: dict[str, Case], tmp_path: Path) -> None:
    def edit(db: object) -> None:
        db.execute(m.ControlLogEntry.__table__.update().values(delivered=False))  # type: ignore[attr-defined]

    _, html = _build(_copy(cases["hr"], tmp_path), edit)
    assert "The loop was never on" in html
    # and the recorded session as it ran (the loop on throughout) says that instead
    with cases["hr"].db() as db:
        assert "Every one of the" in report_html(build_report(db, 1))
