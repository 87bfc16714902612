"""End to end: ``cardiopace serve`` as a subprocess, a simulated session at time_scale 40.

The session test runs on SQLite and on PostgreSQL (``any_db_server``).

The test logs in, creates a subject and a session, starts it, switches the loop on, reads
``/ws/sessions/{id}/live`` and ``/ws/sessions/{id}/cues`` until the session ends, and
checks every phase ran, HR followed the profile (within the in-process reference of the
benchmark, see ``reference.py``), ER_T stayed in the band, every emitted raw sample is in
the database, and the 10-s log has one row per tick.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cardiopace.cli.serve import DEMO_EMAIL
from cardiopace.science.presets import exercise_spec
from tests.e2e.conftest import Reader, Server, free_port, login
from tests.e2e.reference import bound

pytestmark = pytest.mark.slow

PROTOCOL_S = 2100.0  # hr-thesis: 5 min rest + 3 x 10 min
TICKS = int(PROTOCOL_S / 10)
TIME_SCALE = 40
"""Session s per wall s. A late event loop is late by time_scale times as many session
seconds, and a tick lacks its HR when over half of its 1-Hz samples come too late: at 60,
a loaded 2-core machine running the suite left 20 of 180 ticks without HR in one run. A
tick that cannot start within about half a tick (225 ms of wall time at 40, with the
slack) is skipped and logged as such."""


def _rmse(items: list[dict[str, object]]) -> float:
    err = [
        float(r["hr"]) - float(r["hr_target"])  # type: ignore[arg-type]
        for r in items
        if r["hr_target"] is not None and r["hr"] is not None
    ]
    # a 10-s HR sample is missing when fewer than half its 1-Hz samples arrived in time (a
    # busy machine can delay a batch; the suite runs two workers): allow 10 of the 180
    assert len(err) >= 170, len(err)
    return float(np.sqrt(np.mean(np.square(err))))


def test_simulated_session_end_to_end(any_db_server: Server) -> None:
    server = any_db_server
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "E2E", "age": 40, "sex": "female", "mass_kg": 65.0, "height_cm": 168.0},
        expect=201,
    )
    created = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "cycling",
            "protocol": "hr-thesis",
            "controller": "adaptive-hinf",
            "device": {"kind": "simulated", "subject": "S1", "time_scale": TIME_SCALE},
        },
        expect=201,
    )
    sid, share = created["id"], created["share_token"]
    assert share.startswith("cps_")
    live = Reader(f"{server.ws_base}/ws/sessions/{sid}/live?token={api.token}")
    cues = Reader(f"{server.ws_base}/ws/sessions/{sid}/cues?token={share}")
    live.start()
    cues.start()
    assert live.connected.wait(20) and cues.connected.wait(20)
    started = api.post(f"/api/sessions/{sid}/start")
    assert started["state"] == "running"
    assert started["loop_on"] is False  # advisory until the clinician switches the loop on
    assert api.post(f"/api/sessions/{sid}/loop-on")["loop_on"] is True
    t0 = time.monotonic()
    live.join(PROTOCOL_S / TIME_SCALE + 60)
    cues.join(10)
    assert not live.is_alive(), "the session did not end in time"
    assert live.error is None and cues.error is None
    wall = time.monotonic() - t0
    assert wall < PROTOCOL_S / TIME_SCALE + 30

    state = api.get(f"/api/sessions/{sid}")
    assert state["state"] == "finished"
    log = api.get(f"/api/sessions/{sid}/log?offset=0&limit=5000")
    items = log["items"]
    # one row per tick, ticks 1..210 at t = 10 k
    assert log["total"] == TICKS == len(items)
    assert [r["tick"] for r in items] == list(range(1, TICKS + 1))
    assert {r["phase"] for r in items} == {"rest", "warm-up", "exercise", "cool-down"}
    lo, hi = exercise_spec("cycling").band
    er_t = [r["er_target"] for r in items if r["er_target"] is not None]
    # a tick the runtime could not start in time is skipped, not replayed, and logged as
    # such (late by more than 9 session seconds, 225 ms of wall time here; a busy machine
    # can be that late, and a CI run missed 32 of 180): every control tick has its ER_T or says it
    # was missed. Their timing is tests/runtime/test_tick_safety.py's subject; here three
    # quarters must run, and the RMSE bound below holds the loop to the in-process one
    control = [r for r in items if r["phase"] != "rest"]
    missed = [r for r in control if r["reason"] == "tick_missed"]
    assert all(r["er_target"] is None for r in missed)
    assert len(er_t) + len(missed) == 180 and len(er_t) >= 135, len(missed)
    assert all(lo <= u <= hi for u in er_t)
    rmse = _rmse(items)
    limit = bound("S1", "cycling", "adaptive-hinf")
    print(
        f"\n{__name__}: RMSE {rmse:.2f} bpm, bound {limit:.2f} bpm, ticks missed at t = "
        f"{[r['t'] for r in missed]} s"
    )
    assert rmse <= limit, rmse
    assert sum(r["hr"] is not None for r in items) >= TICKS - 10

    # the live view saw the ticks, the samples and the end
    ticks = live.of("tick")
    assert len(ticks) >= TICKS - 5  # a slow reader may lose the oldest, never the newest
    assert live.of("backfill") and live.of("samples")
    final = live.of("state")[-1]
    assert final["state"] == "finished"
    emitted = final["device"]
    assert emitted["acc"] > 0.95 * PROTOCOL_S * 50 and emitted["rr"] > 0
    # every emitted raw sample is stored, and was acknowledged
    for stream, table in (
        ("rr", "rr_samples"),
        ("acc", "acc_samples"),
        ("resp", "resp_samples"),
    ):
        [(n,)] = server.sql(f"SELECT count(*) FROM {table} WHERE session_id = :sid", sid=sid)
        assert n == emitted[stream] == final["acknowledged"][stream], stream
    [(n_log,)] = server.sql("SELECT count(*) FROM control_log WHERE session_id = :sid", sid=sid)
    assert n_log == TICKS
    # the subject's screen got cues with an expiry and the beep period 1 / ER_T
    shown = [c for c in cues.of("cue") if c["cue"] in ("speed_up", "slow_down", "maintain")]
    assert len(shown) >= len(er_t) - 5  # a command per tick run (a slow reader: see above)
    for c in shown:
        assert c["expires_in_s"] > 0
        assert c["beep_period_s"] == pytest.approx(1.0 / c["er_target"])
        assert "hr" not in c  # the subject never sees HR
    assert cues.of("end")


def test_demo_prints_credentials_once_and_runs_a_live_session(tmp_path: Path) -> None:
    """``cardiopace serve --demo`` (what ``make run`` starts): a demo clinician whose password
    is printed once, and a live simulated session with the loop on."""
    port = free_port()
    log = tmp_path / "demo.log"
    cmd = [sys.executable, "-m", "cardiopace.cli", "serve", "--demo", "--port", str(port)]
    cmd += ["--data-dir", str(tmp_path)]
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while "Application startup complete" not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        text = log.read_text()
        match = re.search(r"password\s+(\S+)\s+\(shown once", text)
        assert match, text
        srv = Server(tmp_path, port)
        api = login(srv, DEMO_EMAIL, match.group(1))
        sessions = api.get("/api/sessions")
        assert len(sessions) == 1
        live = sessions[0]
        assert live["state"] == "running" and live["loop_on"] is True
        assert "/cue/cps_" in text and f"http://127.0.0.1:{port}/" in text
    finally:
        proc.terminate()
        proc.wait(20)
    # a second start does not print the password again
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while "Application startup complete" not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        assert "shown once" not in log.read_text()
    finally:
        proc.terminate()
        proc.wait(20)


def test_a_second_server_on_the_same_data_directory_refuses_to_start(server: Server) -> None:
    # Found by an exploratory review: a second `serve` on a data directory in use marked
    # the first one's running session interrupted at its start-up (and, on another port,
    # a resume through it ran the session twice). Now it stops first, with the reason.
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Lock", "age": 40, "sex": "female", "mass_kg": 65.0, "height_cm": 168.0},
        expect=201,
    )
    sid = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "cycling",
            "protocol": "hr-thesis",
            "controller": "pi",
            "device": {"kind": "simulated", "subject": "S1", "time_scale": 10},
        },
        expect=201,
    )["id"]
    api.post(f"/api/sessions/{sid}/start", {}, expect=200)
    assert server.proc is not None
    cmd = [sys.executable, "-m", "cardiopace.cli", "serve", "--data-dir", str(server.data_dir)]
    second = subprocess.run(
        [*cmd, "--port", str(free_port())], capture_output=True, text=True, timeout=60
    )
    assert second.returncode == 2, (second.stdout, second.stderr)
    assert f"another cardiopace server (pid {server.proc.pid})" in second.stderr, second.stderr
    assert second.stderr.count("\n") == 1  # one line, no traceback
    assert server.sql("SELECT state FROM sessions WHERE id = :i", i=sid) == [("running",)]
    assert api.get(f"/api/sessions/{sid}")["state"] == "running"
    # a setting out of range is one line with exit status 2 too, not a traceback
    bad = subprocess.run([*cmd, "--port", "99999"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("cardiopace serve: error: port:"), bad
