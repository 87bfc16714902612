"""Garbage on the serial line of a live session: a technical alarm, and the session goes on.

A test-side gateway writes the line protocol of a virtual subject into a real pty pair and,
every 50 records, a burst of garbage bytes (binary noise, a cut line, a line with a bad
number). The service logs each bad line, raises a low-priority ``device_fault`` alarm (at
most one per 10 s), and the good lines keep the control loop running.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import tty
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from cardiopace.devices.base import DeviceFault
from cardiopace.devices.line_protocol import format_record
from cardiopace.devices.samples import Sample
from cardiopace.devices.simulated import SimulatedDevice
from tests.runtime.conftest import run_session

pytestmark = pytest.mark.slow

GARBAGE = b"\x00\xff\xfe garbage \x81\r\nACC,12.5,1.0\r\nHR,abc,70\r\n"


class _Writer:
    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.records = 0
        self.bursts = 0

    def on_samples(self, samples: Sequence[Sample]) -> None:
        out = bytearray()
        for s in samples:
            out += format_record(s)  # type: ignore[arg-type]
            self.records += 1
            if self.records % 50 == 0:
                out += GARBAGE
                self.bursts += 1
        view = memoryview(bytes(out))
        while view:
            view = view[os.write(self.fd, view) :]

    def on_fault(self, fault: DeviceFault) -> None:
        raise AssertionError(fault)


def test_garbage_on_the_serial_line_alarms_and_the_session_goes_on(tmp_path: Path) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    writer = _Writer(master)
    device = SimulatedDevice("S1", "cycling", time_scale=50, seed=1)
    loop = asyncio.new_event_loop()
    feeder = threading.Thread(
        target=lambda: loop.run_until_complete(device.run(writer)), daemon=True
    )

    async def during(_runner: Any) -> None:
        feeder.start()

    try:
        run = run_session(
            tmp_path,
            {"kind": "serial-line", "url": os.ttyname(slave), "baudrate": 115200},
            during=during,
        )
    finally:
        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(device.close(), loop).result(5)
        feeder.join(5)
        os.close(master)
        os.close(slave)
    assert writer.bursts > 100
    assert run.final == "finished"
    faults = [a for a in run.alarms if a["kind"] == "device_fault"]
    assert faults and all(a["priority"] == "low" for a in faults)
    assert len(faults) <= 360 / 10 + 1  # rate-limited: at most one per 10 s
    assert run.snapshot["device_faults"] >= writer.bursts  # every bad line was counted
    # the good lines kept HR and control going. At time_scale 50 the event loop, parsing
    # 2,500 lines a second, can stall for a second or two (50 to 100 session s): the
    # ticks it could not start in time are logged as missed, not replayed in a burst
    control = [r for r in run.log if r["reason"] == "control"]
    missed = [r for r in run.log if r["reason"] == "tick_missed"]
    assert len(control) >= 10 and len(control) + len(missed) >= 20, (len(control), len(missed))
    assert sum(r["hr"] is not None for r in run.log) >= 30
