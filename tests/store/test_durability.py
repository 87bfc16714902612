"""A batch acknowledged after its commit survives a kill -9 of the writing process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import sqlalchemy as sa

from cardiopace.store.db import check_integrity, make_engine, upgrade_to_head

WRITER = textwrap.dedent(
    """
    import sys
    from cardiopace.store.db import insert_samples, make_engine, make_sessionmaker
    from cardiopace.store.models import Clinician, ExerciseSession, Subject

    engine = make_engine(sys.argv[1])
    with make_sessionmaker(engine)() as s:
        c = Clinician(email="a@b.c", password_hash="x")
        subj = Subject(owner=c, name="s", age=30, sex="female", mass_kg=60, height_cm=170)
        es = ExerciseSession(subject=subj, owner=c, exercise="rowing", protocol="p",
                             controller="pi")
        s.add(es)
        s.commit()
        n = 0
        while True:
            rows = [{"session_id": es.id, "t": (n + i) * 0.02, "ax": 0.0, "ay": 0.0, "az": 1.0}
                    for i in range(25)]
            insert_samples(s, "acc", rows)
            s.commit()
            n += len(rows)
            print(n, flush=True)  # the acknowledgement
    """
)


def test_acknowledged_samples_survive_kill_9(db_url: str) -> None:
    upgrade_to_head(db_url)
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, db_url], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        acked = 0
        for line in proc.stdout:
            acked = int(line)
            if acked >= 2000:
                break
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    engine = make_engine(db_url)
    try:
        assert check_integrity(engine) == []
        with engine.connect() as conn:
            stored = conn.scalar(sa.text("SELECT count(*) FROM acc_samples"))
    finally:
        engine.dispose()
    assert stored is not None and stored >= acked >= 2000
