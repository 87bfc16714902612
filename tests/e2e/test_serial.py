"""End to end over a serial gateway: a pty pair fed by a test-side virtual subject.

The service reads the gateway line protocol (``RR,<t>,<s>`` / ``ACC,<t>,...`` / ``RESP,...``)
from the slave side of a real pseudo-terminal. The test plays the gateway: a
:class:`~cardiopace.devices.simulated.SimulatedDevice` (the same virtual subject as the
simulated transport) writes its records as protocol lines into the master side, and the
cues the subject screen receives are passed back to it, so the loop is closed through the
serial port, the service and the cue WebSocket.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sqlite3
import threading
import time
import tty
from collections.abc import Sequence
from typing import Any

import pytest

from cardiopace.devices.base import DeviceFault
from cardiopace.devices.line_protocol import format_record
from cardiopace.devices.samples import Sample
from cardiopace.devices.simulated import SimulatedDevice
from cardiopace.science.presets import exercise_spec
from tests.e2e.conftest import Reader, Server, login
from tests.e2e.reference import bound
from tests.e2e.test_serve import PROTOCOL_S, TICKS, TIME_SCALE, _rmse

pytestmark = pytest.mark.slow


class _PtySink:
    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.lines = 0

    def on_samples(self, samples: Sequence[Sample]) -> None:
        data = b"".join(format_record(s) for s in samples)  # type: ignore[arg-type]
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
        self.lines += len(samples)

    def on_fault(self, fault: DeviceFault) -> None:
        raise AssertionError(fault)


class Gateway(threading.Thread):
    """The test's gateway: a virtual subject writing protocol lines into the pty."""

    def __init__(self, fd: int) -> None:
        super().__init__(daemon=True)
        self.sink = _PtySink(fd)
        self.device = SimulatedDevice("S1", "cycling", time_scale=TIME_SCALE, seed=0)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.ready = threading.Event()

    def run(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.ready.set()
        with contextlib.suppress(Exception):
            self.loop.run_until_complete(self.device.run(self.sink))

    def command(self, cue: dict[str, Any]) -> None:
        assert self.loop is not None
        self.loop.call_soon_threadsafe(self.device.command, cue.get("er_target"), cue["cue"])

    def close(self) -> None:
        if self.loop is not None:
            asyncio.run_coroutine_threadsafe(self.device.close(), self.loop)


class CueFollower(Reader):
    """Reads the cue socket and passes every cue to the gateway's virtual subject."""

    def __init__(self, url: str, gateway: Gateway) -> None:
        super().__init__(url)
        self.gateway = gateway
        self._seen = 0

    def run(self) -> None:
        poller = threading.Thread(target=self._follow, daemon=True)
        poller.start()
        super().run()

    def _follow(self) -> None:
        while not self.stop_flag.is_set():
            while self._seen < len(self.messages):
                msg = self.messages[self._seen]
                self._seen += 1
                if msg.get("type") == "cue" and msg["cue"] in (
                    "speed_up",
                    "slow_down",
                    "maintain",
                    "stop",
                ):
                    self.gateway.command(msg)
            time.sleep(0.01)


def test_serial_gateway_session_end_to_end(server: Server) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    gateway = Gateway(master)
    try:
        api = login(server)
        subject = api.post(
            "/api/subjects",
            {"name": "Serial", "age": 40, "sex": "male", "mass_kg": 80.0, "height_cm": 180.0},
            expect=201,
        )
        created = api.post(
            "/api/sessions",
            {
                "subject_id": subject["id"],
                "exercise": "cycling",
                "protocol": "hr-thesis",
                "controller": "adaptive-hinf",
                "device": {"kind": "serial-line", "url": path, "baudrate": 115200},
                "time_scale": TIME_SCALE,
                "loop_on_at_start": True,
            },
            expect=201,
        )
        sid, share = created["id"], created["share_token"]
        live = Reader(f"{server.ws_base}/ws/sessions/{sid}/live?token={api.token}")
        cues = CueFollower(f"{server.ws_base}/ws/sessions/{sid}/cues?token={share}", gateway)
        live.start()
        cues.start()
        assert live.connected.wait(20) and cues.connected.wait(20)
        assert api.post(f"/api/sessions/{sid}/start")["loop_on"] is True
        gateway.start()
        live.join(PROTOCOL_S / TIME_SCALE + 60)
        cues.stop_flag.set()
        assert not live.is_alive() and live.error is None
        items = api.get(f"/api/sessions/{sid}/log?offset=0&limit=5000")["items"]
        assert len(items) == TICKS
        assert {r["phase"] for r in items} == {"rest", "warm-up", "exercise", "cool-down"}
        lo, hi = exercise_spec("cycling").band
        assert all(lo <= r["er_target"] <= hi for r in items if r["er_target"] is not None)
        rmse = _rmse(items)
        limit = bound("S1", "cycling", "adaptive-hinf")
        print(f"\n{__name__}: RMSE {rmse:.2f} bpm, bound {limit:.2f} bpm")
        assert rmse <= limit, rmse
        final = live.of("state")[-1]
        assert final["device_faults"] == 0
        # every line the gateway wrote before the session ended was stored
        with sqlite3.connect(server.db_file) as db:
            stored = sum(
                db.execute(f"SELECT count(*) FROM {t} WHERE session_id = ?", (sid,)).fetchone()[0]
                for t in ("rr_samples", "acc_samples", "resp_samples")
            )
        assert stored == sum(final["received"][k] for k in ("rr", "acc", "resp"))
        # the gateway runs a little past the session's end; the session saw nearly all
        assert stored >= 0.98 * gateway.sink.lines * min(1.0, PROTOCOL_S / (PROTOCOL_S + 60))
    finally:
        gateway.close()
        gateway.join(10)
        os.close(master)
        os.close(slave)
