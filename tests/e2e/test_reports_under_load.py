"""Reports of a large session, built while another subject exercises, hold up no session.

Four PDF and four HTML reports of a session of 2 M stored samples are asked for at once,
while another session runs at real time with its cue screen connected. Reports are built
in the report worker (one process, ``CARDIOPACE_REPORT_WORKERS=1``), so:

- the running session misses no tick, and its cue screen never waits past a cue's 15-s
  expiry (they stalled while four reports built on the server's own process);
- at most one chromium browser runs at a time (ten PDFs at once had started 110 chromium
  processes);
- a request beyond the queue is a 503 with ``Retry-After``, and every other one succeeds.
"""

from __future__ import annotations

import concurrent.futures
import json
import sqlite3
import threading
import time
from typing import Any

import httpx2
import psutil
import pytest
from websockets.sync.client import connect

from tests.e2e.conftest import Server, create_clinician, free_port, login

pytestmark = pytest.mark.slow

N_ACC = 1_940_000
N_HR = 30_000  # 1-Hz HR and ER: about 8 h of each
CUE_EXPIRY_S = 15.0


def _fill(server: Server, sid: int) -> None:
    """2 M samples for session ``sid``, written straight into the store."""
    con = sqlite3.connect(server.db_file)
    try:
        con.executemany(
            "INSERT INTO acc_samples (session_id, t, ax, ay, az) VALUES (?, ?, 0.1, 9.8, 0.2)",
            ((sid, 1000.0 + i / 50.0) for i in range(N_ACC)),
        )
        con.executemany(
            "INSERT INTO hr_samples (session_id, t, bpm) VALUES (?, ?, ?)",
            ((sid, 1000.0 + i, 70.0 + (i % 40)) for i in range(N_HR)),
        )
        con.executemany(
            "INSERT INTO er_samples (session_id, t, er_hz) VALUES (?, ?, ?)",
            ((sid, 1000.0 + i, 0.8 + (i % 10) / 50.0) for i in range(N_HR)),
        )
        con.commit()
    finally:
        con.close()


def _browsers(pid: int) -> int:
    """Chromium browsers (their main processes) among the server's descendants."""
    n = 0
    for p in psutil.Process(pid).children(recursive=True):
        try:
            cmd = p.cmdline()
        except psutil.Error:
            continue
        if cmd and "chrom" in cmd[0] and not any(a.startswith("--type=") for a in cmd):
            n += 1
    return n


def _watch_cues(url: str, stop: threading.Event, gaps: list[float]) -> None:
    last = None
    with connect(url, open_timeout=20) as ws:
        while not stop.is_set():
            try:
                msg = json.loads(ws.recv(timeout=1.0))
            except TimeoutError:
                continue
            if msg.get("type") == "cue":
                now = time.monotonic()
                if last is not None:
                    gaps.append(now - last)
                last = now


def test_eight_reports_of_a_large_session_hold_up_no_running_session(tmp_path: Any) -> None:
    create_clinician(tmp_path)
    server = Server(
        tmp_path,
        free_port(),
        extra_env={"CARDIOPACE_REPORT_WORKERS": "1", "CARDIOPACE_REPORT_QUEUE": "7"},
    )
    server.start()
    try:
        api = login(server)
        subject = api.post(
            "/api/subjects",
            {"name": "Large", "age": 45, "sex": "male", "mass_kg": 80.0, "height_cm": 180.0},
            expect=201,
        )
        sim = {"kind": "simulated", "subject": "S1"}
        large = api.post(
            "/api/sessions",
            {"subject_id": subject["id"], "exercise": "cycling", "device": sim},
            expect=201,
        )["id"]
        api.post(f"/api/sessions/{large}/start")
        time.sleep(1.0)
        api.post(f"/api/sessions/{large}/stop")
        _fill(server, large)

        phases = [
            {"name": "rest", "duration_s": 60, "target_bpm": None},
            {"name": "exercise", "duration_s": 600, "target_bpm": 110},
        ]
        running = api.post(
            "/api/sessions",
            {
                "subject_id": subject["id"],
                "exercise": "cycling",
                "protocol": "constant",
                "phases": phases,
                "device": {**sim, "subject": "S2"},
                "loop_on_at_start": True,
            },
            expect=201,
        )
        stop = threading.Event()
        gaps: list[float] = []
        cues = threading.Thread(
            target=_watch_cues,
            args=(
                f"{server.ws_base}/ws/sessions/{running['id']}/cues?token={running['share_token']}",
                stop,
                gaps,
            ),
            daemon=True,
        )
        cues.start()
        api.post(f"/api/sessions/{running['id']}/start")
        time.sleep(5.0)

        def get(ext: str) -> int:
            r = httpx2.get(
                f"{server.base}/api/sessions/{large}/report.{ext}",
                headers={"Authorization": f"Bearer {api.token}"},
                timeout=600,
            )
            return r.status_code

        assert server.proc is not None
        browsers: list[int] = []
        t0 = time.monotonic()
        with concurrent.futures.ThreadPoolExecutor(9) as pool:
            futures = [pool.submit(get, ext) for ext in ("pdf", "html") * 4]
            time.sleep(0.5)  # the eight are in hand: a ninth is refused at once
            ninth = httpx2.get(
                f"{server.base}/api/sessions/{large}/report.html",
                headers={"Authorization": f"Bearer {api.token}"},
                timeout=60,
            )
            while not all(f.done() for f in futures):
                browsers.append(_browsers(server.proc.pid))
                time.sleep(0.2)
            codes = [f.result() for f in futures]
        built_s = time.monotonic() - t0
        time.sleep(max(0.0, 12.0 - built_s))  # at least one tick after them
        stop.set()
        cues.join(5)
        api.post(f"/api/sessions/{running['id']}/stop")

        assert codes == [200] * 8, codes
        assert ninth.status_code == 503 and ninth.headers["retry-after"], ninth.text
        assert max(browsers) <= 1, max(browsers)
        assert max(browsers) == 1  # the PDFs were rendered while watched
        missed = server.sql(
            "SELECT count(*) FROM control_log WHERE session_id = :s AND reason = 'tick_missed'",
            s=running["id"],
        )[0][0]
        alarms = server.sql(
            "SELECT count(*) FROM alarms WHERE session_id = :s AND kind = 'ticks_missed'",
            s=running["id"],
        )[0][0]
        assert (missed, alarms) == (0, 0)
        assert gaps and max(gaps) < CUE_EXPIRY_S, gaps
        print(
            f"\n8 reports of a 2-M-sample session in {built_s:.1f} s; longest cue gap "
            f"{max(gaps):.1f} s; browsers at most {max(browsers)}"
        )
    finally:
        server.stop()
