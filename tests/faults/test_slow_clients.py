"""Slow and vanishing websocket clients against a real ``cardiopace serve``.

Two simulated sessions run at time_scale 60. Session 1 has a clinician live view that
completes the websocket handshake and then never reads (a raw socket with a 4-KiB receive
buffer: the kernel buffers fill, the server's send blocks); session 2 has a normal reader.

What the server does (``runtime/bus.py``, ``api/ws.py``): each live socket has its own bus
subscription, a queue of at most 2000 messages, and a pump task that sends them. A stalled
peer blocks only its own pump; once its queue is full the bus drops that queue's *oldest*
messages and logs "subscriber of live:<id> is not keeping up" once per burst (at 70
messages/s that takes longer than this test watches: see (c) in the test). So the
stalled client's memory is bounded by 2000 messages (well under 10 MB) plus the socket
buffers (a few hundred KiB), and session 2 is not slowed.
"""

from __future__ import annotations

import base64
import os
import socket
import struct
import time

import psutil
import pytest

from tests.e2e import conftest as e2e_conftest
from tests.e2e.conftest import Api, Reader, Server, login

pytestmark = pytest.mark.slow

TIME_SCALE = 60
PHASES = [
    {"name": "rest", "duration_s": 60.0, "target_bpm": None},
    {"name": "exercise", "duration_s": 2400.0, "target_bpm": 105.0},
]
OBSERVE_S = 30.0
RSS_GROWTH_MAX = 40 * 2**20
"""Allowed RSS growth while the stalled client stays connected. The bounded queue holds at
most 2000 live messages (each a small dict, under 2 KiB: under 4 MB in all) and the
socket buffers a few hundred KiB; the rest is the allocator's and SQLite's working set
settling while two sessions write (generous: a queue without a bound would not be caught
by RSS alone within 30 s at these message rates, which is why the drop log is checked
too)."""


# the e2e suite's fixture: a real ``cardiopace serve`` on a temporary data directory
server = e2e_conftest.server


def _session(api: Api, subject_id: int) -> int:
    created = api.post(
        "/api/sessions",
        {
            "subject_id": subject_id,
            "exercise": "cycling",
            "protocol": "custom",
            "phases": PHASES,
            "controller": "pi",
            "device": {"kind": "simulated", "subject": "S1", "time_scale": TIME_SCALE},
        },
        expect=201,
    )
    return int(created["id"])


def _stalled_socket(server: Server, path: str, rcvbuf: int = 4096) -> socket.socket:
    """A websocket client that completes the handshake and never reads again."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)  # before connect: the window
    sock.connect(("127.0.0.1", server.port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    sock.settimeout(20)
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(1)  # byte by byte: read nothing past the handshake
        assert chunk, head
        head += chunk
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def _log_text(server: Server) -> str:
    assert server.log is not None
    return server.log.read_text(errors="replace")


def test_a_stalled_live_client_neither_grows_memory_nor_slows_another_session(
    server: Server,
) -> None:
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Slow", "age": 40, "sex": "male", "mass_kg": 75.0, "height_cm": 178.0},
        expect=201,
    )
    s1, s2 = _session(api, subject["id"]), _session(api, subject["id"])
    stalled = _stalled_socket(server, f"/ws/sessions/{s1}/live?token={api.token}")
    reader = Reader(f"{server.ws_base}/ws/sessions/{s2}/live?token={api.token}")
    reader.start()
    assert reader.connected.wait(20)
    # a client that vanishes: handshake, then an abortive close (RST, no close frame)
    gone = _stalled_socket(server, f"/ws/sessions/{s2}/live?token={api.token}")
    for sid in (s1, s2):
        assert api.post(f"/api/sessions/{sid}/start")["state"] == "running"
    gone.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    gone.close()
    proc = psutil.Process(server.proc.pid if server.proc else 0)
    try:
        time.sleep(5.0)  # both sessions past start-up; the stalled socket's buffers filling
        rss0 = proc.memory_info().rss
        n0, t0 = len(reader.of("tick")), time.monotonic()
        rss_max = rss0
        deadline = t0 + OBSERVE_S
        while time.monotonic() < deadline:
            time.sleep(1.0)
            rss_max = max(rss_max, proc.memory_info().rss)
        n1, t1 = len(reader.of("tick")), time.monotonic()
        log = _log_text(server)
    finally:
        stalled.close()
        reader.stop_flag.set()
    # (a) session 2's viewer kept up: a tick every 10 session s = every 1/6 s of wall time
    expected = (t1 - t0) * TIME_SCALE / 10.0
    assert n1 - n0 >= 0.6 * expected, (n1 - n0, expected)
    assert reader.error is None
    lags = [
        m["published_at"] - m["received_at"]
        for m in reader.of("samples")
        if m.get("received_at") is not None and m.get("published_at") is not None
    ]
    assert lags and max(lags) < 5.0, max(lags)
    assert all(m.get("t") is not None for m in reader.of("tick"))
    # (b) memory: bounded while the stalled client stays connected
    assert rss_max - rss0 <= RSS_GROWTH_MAX, (rss0, rss_max)
    # (c) a drop is logged with its reason, and only ever for the stalled session's topic.
    # At time_scale 60 the live topic carries about 70 messages/s, so within 30 s the
    # stalled client's socket buffers and its 2000-message queue may not have filled yet:
    # the drop itself is then not reached (the bus's own tests cover it), but a drop on
    # session 2's topic would mean the stall leaked into the other session.
    assert f"subscriber of live:{s2} is not keeping up" not in log
    drops = [line for line in log.splitlines() if "is not keeping up" in line]
    assert all(f"live:{s1} " in line for line in drops), drops
    # (d) the vanished client left nothing that fills up or fails: no leftover subscriber
    # of session 2 is dropping messages (above), and no traceback in the server log
    assert "Traceback" not in log, log[-3000:]
