"""``cardiopace bench-load --flood``: one device at the ingest limits beside a live session.

One server (a ``cardiopace serve`` subprocess on a fresh SQLite data directory) runs two
sessions at real time:

- the *other* session: a simulated subject on adaptive H∞, 60 s of rest then exercise, its
  cue screen watched on ``/ws/sessions/{id}/cues`` as the subject's screen would;
- the *flooded* session: a websocket device that, once the other session exercises, sends
  messages of :data:`~cardiopace.devices.websocket.MAX_RECORDS` accelerometer records at
  just under :data:`~cardiopace.devices.websocket.MAX_MESSAGES_PER_S`, each answered
  before the next (what a client at the documented limits can do).

Meanwhile a clinician's client reads ``GET /api/sessions/{other}`` (an audited read, so a
write) and the session list every 100 ms. Reported: every status code of those reads (a 5xx
is a failure), their latency, the other session's missed ticks and its longest wait
between cues (a cue expires 15 s after it is issued), the flood's accepted and refused
messages, and the server's memory.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

from cardiopace.bench.service import (
    REST_S,
    LoadBenchError,
    create_clinician,
    free_port,
    pct,
    post,
    start_server,
    stop_server,
)
from cardiopace.devices.websocket import MAX_MESSAGES_PER_S, MAX_RECORDS

__all__ = ["FLOOD_GET_P99_BUDGET_MS", "run_flood"]

FLOOD_GET_P99_BUDGET_MS = 250.0
"""The ``GET /api/sessions/{id}`` p99 the flood may leave, ms."""
_READ_PERIOD_S = 0.1
_CUE_EXPIRY_S = 15.0


async def _flood(ws_url: str, stop: asyncio.Event, out: Counter[str]) -> None:
    """Send at the message limit until ``stop``; a socket the server closes (after 20
    refused messages in a row) is opened again at once, as an attacker's client would."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    period = 1.0 / (MAX_MESSAGES_PER_S - 1)
    t = 0.0
    while not stop.is_set():
        try:
            async with connect(ws_url, max_size=2**22, open_timeout=30) as ws:
                out["connections"] += 1
                while not stop.is_set():
                    started = time.monotonic()
                    # densely stamped, so that nothing is refused for running ahead
                    acc = [[round(t + i * 1e-5, 6), 0.3, 9.7, 0.4] for i in range(MAX_RECORDS)]
                    t += period
                    await ws.send(json.dumps({"type": "samples", "acc": acc}))
                    reply = json.loads(await ws.recv())
                    kind = reply["type"]
                    out[kind if kind != "error" else f"error:{reply.get('code')}"] += 1
                    out["records accepted"] += int(reply.get("accepted", 0))
                    await asyncio.sleep(max(0.0, period - (time.monotonic() - started)))
        except ConnectionClosed:
            continue


async def _read(
    http: Any, paths: list[str], headers: dict[str, str], stop: asyncio.Event
) -> tuple[Counter[int], dict[str, list[float]]]:
    codes: Counter[int] = Counter()
    latency: dict[str, list[float]] = {p: [] for p in paths}
    while not stop.is_set():
        for path in paths:
            t0 = time.perf_counter()
            r = await http.get(path, headers=headers)
            latency[path].append((time.perf_counter() - t0) * 1000.0)
            codes[r.status_code] += 1
        await asyncio.sleep(_READ_PERIOD_S)
    return codes, latency


async def _cues(ws_url: str, stop: asyncio.Event, gaps: list[float]) -> None:
    from websockets.asyncio.client import connect

    last: float | None = None
    async with connect(ws_url, open_timeout=30) as ws:
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=1.0))
                if msg.get("type") == "cue":
                    now = time.monotonic()
                    if last is not None:
                        gaps.append(now - last)
                    last = now


async def _two_sessions(
    http: Any, headers: dict[str, str], flood_s: float
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Create and start the other and the flooded session; the other, the device, the flooded."""
    subject = {"name": "Flood", "age": 40, "sex": "male", "mass_kg": 75.0, "height_cm": 178.0}
    subject_id = (await post(http, "/api/subjects", subject, headers, 201))["id"]
    phases = [
        {"name": "rest", "duration_s": REST_S, "target_bpm": None},
        {"name": "exercise", "duration_s": flood_s + 60.0, "target_bpm": 110.0},
    ]
    other = await post(
        http,
        "/api/sessions",
        {
            "subject_id": subject_id,
            "exercise": "cycling",
            "protocol": "constant",
            "phases": phases,
            "controller": "adaptive-hinf",
            "device": {"kind": "simulated", "subject": "S1"},
            "loop_on_at_start": True,
        },
        headers,
        201,
    )
    device = await post(http, "/api/devices", {"name": "flood", "kind": "websocket"}, headers, 201)
    flooded = await post(
        http,
        "/api/sessions",
        {"subject_id": subject_id, "exercise": "cycling", "device_id": device["id"]},
        headers,
        201,
    )
    for sid in (other["id"], flooded["id"]):
        await post(http, f"/api/sessions/{sid}/start", None, headers, 200)
    return other, device, flooded


async def _drive(base: str, email: str, password: str, flood_s: float) -> dict[str, Any]:
    import httpx2

    async with httpx2.AsyncClient(base_url=base, timeout=60.0) as http:
        login = {"email": email, "password": password}
        token = (await post(http, "/api/auth/login", login, {}, 200))["access_token"]
        headers = {"Authorization": f"Bearer {token}"}
        other, device, flooded = await _two_sessions(http, headers, flood_s)
        ws_base = base.replace("http://", "ws://", 1)
        stop = asyncio.Event()
        gaps: list[float] = []
        cues = asyncio.ensure_future(
            _cues(
                f"{ws_base}/ws/sessions/{other['id']}/cues?token={other['share_token']}", stop, gaps
            )
        )
        await asyncio.sleep(REST_S + 5.0)  # the other session exercises, cued
        paths = [f"/api/sessions/{other['id']}", "/api/sessions"]
        baseline_stop = asyncio.Event()
        baseline = asyncio.ensure_future(_read(http, paths, headers, baseline_stop))
        await asyncio.sleep(10.0)
        baseline_stop.set()
        base_codes, base_latency = await baseline
        flood: Counter[str] = Counter()
        reads = asyncio.ensure_future(_read(http, paths, headers, stop))
        flooding = asyncio.ensure_future(
            _flood(f"{ws_base}/ws/ingest?token={device['token']}", stop, flood)
        )
        t_flood = time.monotonic()
        await asyncio.sleep(flood_s)
        stop.set()
        codes, latency = await reads
        await asyncio.gather(flooding, cues, return_exceptions=True)
        flood_wall = time.monotonic() - t_flood
        log = (
            await http.get(f"/api/sessions/{other['id']}/log?limit=5000", headers=headers)
        ).json()
        for sid in (other["id"], flooded["id"]):
            await post(http, f"/api/sessions/{sid}/stop", None, headers, 200)
    missed = sum(1 for r in log["items"] if r.get("reason") == "tick_missed")
    get_other = paths[0]
    return {
        "flood_s": round(flood_wall, 1),
        "flood_replies": dict(flood),
        "records_per_s_accepted": round(flood["records accepted"] / flood_wall, 1),
        "reads_before": {str(k): v for k, v in base_codes.items()},
        "reads": {str(k): v for k, v in codes.items()},
        "server_errors": sum(v for k, v in codes.items() if k >= 500),
        "get_session_ms_before": [pct(base_latency[get_other], q) for q in (50, 99)],
        "get_session_ms": [pct(latency[get_other], q) for q in (50, 99)],
        "list_sessions_ms": [pct(latency[paths[1]], q) for q in (50, 99)],
        "other_ticks_missed": missed,
        "other_longest_cue_gap_s": round(max(gaps), 2) if gaps else None,
        "cue_expired": bool(gaps) and max(gaps) > _CUE_EXPIRY_S,
    }


def run_flood(flood_s: float = 60.0) -> dict[str, Any]:
    """Run the flood for ``flood_s`` seconds (10 to 600) and return the figures.

    Raises
    ------
    ValueError
        If ``flood_s`` is out of range.
    LoadBenchError
        If the server did not start or a request was refused.
    """
    if not 10.0 <= flood_s <= 600.0:
        raise ValueError(f"flood_s must satisfy 10 <= flood_s <= 600, got {flood_s}")
    import psutil  # type: ignore[import-untyped]  # no stubs installed

    email, password = "flood@example.org", secrets.token_urlsafe(18)
    with tempfile.TemporaryDirectory(prefix="cardiopace-flood-") as tmp:
        data_dir = Path(tmp)
        create_clinician(data_dir, email, password)
        server = start_server(data_dir, free_port())
        try:
            proc = psutil.Process(server.proc.pid)
            rss0 = proc.memory_info().rss
            report = asyncio.run(_drive(server.base_url, email, password, flood_s))
            report["rss_mb"] = [round(rss0 / 2**20), round(proc.memory_info().rss / 2**20)]
        except (OSError, psutil.Error) as exc:
            raise LoadBenchError(f"the flood could not run: {exc}") from exc
        finally:
            stop_server(server)
    return report


def flood_table(r: dict[str, Any]) -> str:
    """The figures as a few readable lines."""

    def ms(pair: list[float | None]) -> str:
        return " / ".join("–" if v is None else f"{v:.0f}" for v in pair)

    return "\n".join(
        [
            f"flood: {r['flood_s']} s, replies {r['flood_replies']}, "
            f"{r['records_per_s_accepted']} records/s accepted",
            f"reads during the flood: {r['reads']} ({r['server_errors']} server errors)",
            f"GET /api/sessions/{{id}} p50 / p99 ms: {ms(r['get_session_ms_before'])} before, "
            f"{ms(r['get_session_ms'])} during (budget p99 {FLOOD_GET_P99_BUDGET_MS:.0f})",
            f"GET /api/sessions p50 / p99 ms during: {ms(r['list_sessions_ms'])}",
            f"other session: {r['other_ticks_missed']} ticks missed, longest wait between "
            f"cues {r['other_longest_cue_gap_s']} s (expired: {r['cue_expired']})",
            f"server RSS MB: {r['rss_mb'][0]} → {r['rss_mb'][1]}",
        ]
    )
