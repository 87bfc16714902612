"""Serial transports (cardiopace.devices.serial) over real pseudo-terminals.

Each test opens a pty pair with ``os.openpty()``: the device opens the slave by its path
(``/dev/pts/N``), and the test plays the gateway or the ergometer on the master fd.
Closing the master is what unplugging a USB adapter looks like to the reader.
"""

from __future__ import annotations

import array
import asyncio
import fcntl
import os
import termios
import time
from collections.abc import Callable, Iterator, Sequence

import pytest

from cardiopace.devices import factory
from cardiopace.devices.base import DeviceClient, DeviceFault, DeviceKind
from cardiopace.devices.csafe import (
    CMD_GETCADENCE,
    CMD_GETHRCUR,
    CsafeDecoder,
    build_request,
    encode_frame,
)
from cardiopace.devices.factory import (
    DeviceConfigError,
    check_serial_url,
    serial_network_allowed,
    set_serial_network_allowed,
)
from cardiopace.devices.samples import (
    AccSample,
    CadenceSample,
    HrSample,
    RespSample,
    RrSample,
    Sample,
)
from cardiopace.devices.serial import SerialCsafeDevice, SerialLineDevice
from tests.support.waiting import until

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs POSIX ptys")

# status 0x05 (in use), GETHRCUR 72 bpm, GETCADENCE 90 rev/min
GOOD_RESPONSE = bytes([0x05, 0xB0, 0x01, 72, 0xA7, 0x03, 90, 0x00, 0x52])


class Sink:
    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self.faults: list[DeviceFault] = []
        self.events: list[object] = []

    def on_samples(self, samples: Sequence[Sample]) -> None:
        self.samples.extend(samples)
        self.events.extend(samples)

    def on_fault(self, fault: DeviceFault) -> None:
        self.faults.append(fault)
        self.events.append(fault)


class Pty:
    """A pty pair: the test keeps the master fd, the device opens the slave's path."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        self.path = os.ttyname(slave)
        os.close(slave)
        self.open = True

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def close(self) -> None:
        # once only: a second close could hit an fd number reused since
        if self.open:
            self.open = False
            os.close(self.master)


@pytest.fixture
def pty_pair() -> Iterator[Pty]:
    pty = Pty()
    yield pty
    pty.close()


async def _start(dev: SerialLineDevice | SerialCsafeDevice, sink: Sink) -> asyncio.Task[None]:
    task = asyncio.create_task(dev.run(sink))
    await until(lambda: dev.is_open or task.done(), 3.0, "the port to open", interval=0.002)
    return task


def _fatal(sink: Sink) -> list[DeviceFault]:
    return [f for f in sink.faults if f.fatal]


# -- line protocol ---------------------------------------------------------------------


def test_good_lines_give_samples_in_order(pty_pair: Pty) -> None:
    pty = pty_pair
    path = pty.path

    async def main() -> Sink:
        dev = SerialLineDevice(path, 115200)
        sink = Sink()
        task = await _start(dev, sink)
        pty.write(b"# gateway v1.2\r\nHR,12.000,72\r\nRR,12.000,0.833\r\nACC,12.02,0.1")
        await asyncio.sleep(0.02)  # the line is cut between two reads
        pty.write(b"2,-9.79,0.40\nRESP,12.04,512\n")
        await until(lambda: len(sink.samples) == 4, 3.0, "4 samples", interval=0.002)
        await dev.close()
        await asyncio.wait_for(task, 2.0)
        return sink

    sink = asyncio.run(main())
    assert sink.samples == [
        HrSample(12.0, 72.0),
        RrSample(12.0, 0.833),
        AccSample(12.02, 0.12, -9.79, 0.40),
        RespSample(12.04, 512.0),
    ]
    assert sink.faults == []  # closing is not a fault


def test_bad_lines_are_non_fatal_and_the_stream_goes_on(pty_pair: Pty) -> None:
    pty = pty_pair
    path = pty.path

    async def main() -> Sink:
        dev = SerialLineDevice(path)
        sink = Sink()
        task = await _start(dev, sink)
        pty.write(b"HR,1,70\n\x00\xff\xfe noise\nHR,2,400\nRR,2\nHR,3,71\n")
        await until(lambda: len(sink.samples) == 2, 3.0, "2 samples", interval=0.002)
        await dev.close()
        await asyncio.wait_for(task, 2.0)
        return sink

    sink = asyncio.run(main())
    kinds = [f.kind for f in sink.faults]
    assert kinds == ["garbage", "invalid-sample", "garbage"]
    assert not any(f.fatal for f in sink.faults)
    assert "b'HR,2,400'" in sink.faults[1].message and "bpm" in sink.faults[1].message
    assert "not valid UTF-8" in sink.faults[0].message
    # faults sit between the samples of the lines around them
    assert sink.events[0] == HrSample(1.0, 70.0)
    assert sink.events[-1] == HrSample(3.0, 71.0)


def test_closing_the_master_is_one_fatal_port_lost(pty_pair: Pty) -> None:
    pty = pty_pair
    path = pty.path

    async def main() -> tuple[Sink, SerialLineDevice]:
        dev = SerialLineDevice(path)
        sink = Sink()
        task = await _start(dev, sink)
        pty.write(b"HR,1,70\nHR,2,7")  # the last line is cut by the loss
        await until(lambda: len(sink.samples) == 1, 3.0, "1 sample", interval=0.002)
        await asyncio.sleep(0.02)
        pty.close()
        await asyncio.wait_for(task, 2.0)  # run returns by itself
        return sink, dev

    sink, dev = asyncio.run(main())
    assert sink.samples == [HrSample(1.0, 70.0)]
    fatal = _fatal(sink)
    assert len(fatal) == 1 and fatal[0].kind == "port-lost" and path in fatal[0].message
    assert sink.faults[-1] is fatal[0]  # nothing after the fatal fault
    assert [f.kind for f in sink.faults[:-1]] == ["garbage"]  # the cut line
    assert "line cut" in sink.faults[0].message
    assert not dev.is_open


@pytest.mark.parametrize("url", ["/dev/ttyUSB-does-not-exist", "/dev/serial/by-id/no-such-port"])
def test_a_port_that_cannot_be_opened_is_open_failed(url: str) -> None:
    sink = Sink()
    asyncio.run(asyncio.wait_for(SerialLineDevice(url).run(sink), 5.0))
    assert len(sink.faults) == 1
    fault = sink.faults[0]
    assert fault.kind == "open-failed" and fault.fatal and url in fault.message
    assert sink.samples == []


def test_cancelling_run_stops_the_reader_and_frees_the_port(pty_pair: Pty) -> None:
    pty = pty_pair
    path = pty.path

    async def main() -> SerialLineDevice:
        dev = SerialLineDevice(path)
        sink = Sink()
        task = await _start(dev, sink)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        await until(
            lambda: not dev.is_open and dev._port is None,
            3.0,
            "the cancelled device to close its port",
            interval=0.002,
        )
        assert sink.faults == []
        return dev

    asyncio.run(main())
    # the port was closed: a new device opens the same pty
    sink = Sink()

    async def again() -> None:
        dev = SerialLineDevice(path)
        task = await _start(dev, sink)
        pty.write(b"HR,5,80\n")
        await until(
            lambda: bool(sink.samples), 3.0, "a sample on the reopened port", interval=0.002
        )
        await dev.close()
        await asyncio.wait_for(task, 2.0)

    asyncio.run(again())
    assert sink.samples == [HrSample(5.0, 80.0)]


def test_close_before_run_means_run_returns_at_once() -> None:
    dev = SerialLineDevice("/dev/ttyUSB-does-not-exist")
    sink = Sink()

    async def main() -> None:
        await dev.close()
        await dev.close()  # twice is fine
        await asyncio.wait_for(dev.run(sink), 1.0)

    asyncio.run(main())
    assert sink.faults == []


# -- CSAFE -----------------------------------------------------------------------------


class Ergometer:
    """Plays the CSAFE server on the pty master: answers each request with ``reply()``."""

    def __init__(self, master: int, reply: Callable[[int], bytes | None]) -> None:
        self.master = master
        self.reply = reply
        self.requests: list[bytes] = []
        self._decoder = CsafeDecoder()

    def on_readable(self) -> None:
        try:
            data = os.read(self.master, 1024)
        except OSError:  # BlockingIOError included: the master fd is non-blocking
            return
        for rec in self._decoder.feed(data):
            assert isinstance(rec, bytes), rec
            self.requests.append(rec)
            out = self.reply(len(self.requests))
            if out:
                os.write(self.master, out)


async def _run_csafe(
    master: int,
    path: str,
    reply: Callable[[int], bytes | None],
    done: Callable[[Sink, Ergometer], bool],
    **kw: float,
) -> tuple[Sink, Ergometer]:
    erg = Ergometer(master, reply)
    loop = asyncio.get_running_loop()
    os.set_blocking(master, False)
    dev = SerialCsafeDevice(path, **kw)  # type: ignore[arg-type]
    sink = Sink()
    task = await _start(dev, sink)
    # only now: a master whose slave is not open yet polls readable (hang-up)
    loop.add_reader(master, erg.on_readable)
    try:
        await until(lambda: done(sink, erg), 3.0, "the exchange to end", interval=0.002)
        await dev.close()
        await asyncio.wait_for(task, 2.0)
    finally:
        loop.remove_reader(master)
    return sink, erg


def test_csafe_polls_and_reads_heart_rate_and_cadence(pty_pair: Pty) -> None:
    pty = pty_pair
    master, path = pty.master, pty.path
    t0 = time.monotonic()
    sink, erg = asyncio.run(
        _run_csafe(
            master,
            path,
            lambda _n: encode_frame(GOOD_RESPONSE),
            lambda s, _e: len(s.samples) >= 8,
            poll_s=0.02,
        )
    )
    elapsed = time.monotonic() - t0
    # one frame per poll carrying both commands
    assert set(erg.requests) == {bytes([CMD_GETHRCUR, CMD_GETCADENCE])}
    assert build_request(CMD_GETHRCUR, CMD_GETCADENCE) == encode_frame(erg.requests[0])
    hr = [s for s in sink.samples if isinstance(s, HrSample)]
    cad = [s for s in sink.samples if isinstance(s, CadenceSample)]
    assert len(hr) >= 4 and len(cad) >= 4
    assert {s.bpm for s in hr} == {72.0} and {s.hz for s in cad} == {1.5}
    t = [s.t for s in hr]
    assert t == sorted(t) and 0.0 <= t[0] < elapsed and t[-1] < elapsed
    assert t[-1] - t[0] >= 0.02  # successive polls, not one burst
    assert sink.faults == []


def test_csafe_bad_frames_are_non_fatal(pty_pair: Pty) -> None:
    pty = pty_pair
    master, path = pty.master, pty.path
    good = encode_frame(GOOD_RESPONSE)
    bad_checksum = good[:-2] + bytes([good[-2] ^ 0x01]) + good[-1:]
    truncated = encode_frame(bytes([0x05, 0xB0, 0x03, 72]))  # announces 3 bytes, has 1
    replies = {
        1: b"\x00\x13" + good,  # garbage, then a good frame
        2: good[:5] + good,  # a frame cut by the next start flag
        3: bad_checksum,
        4: truncated,
        5: encode_frame(bytes([0x05, 0xA7, 0x03, 0xF4, 0x01, 0x52])),  # 500 rpm: > 5 Hz
    }
    sink, _ = asyncio.run(
        _run_csafe(
            master,
            path,
            lambda n: replies.get(n, good),
            lambda s, _e: len(s.faults) >= 5 and len(s.samples) >= 6,
            poll_s=0.02,
        )
    )
    kinds = [f.kind for f in sink.faults]
    assert kinds == ["garbage", "frame", "checksum", "frame", "invalid-sample"]
    assert not any(f.fatal for f in sink.faults)
    assert "checksum mismatch" in sink.faults[2].message
    assert "truncated" in sink.faults[3].message
    # the stream went on: every good frame gave its two samples
    assert {
        (type(x).__name__, getattr(x, "bpm", getattr(x, "hz", None))) for x in sink.samples
    } == {
        ("HrSample", 72.0),
        ("CadenceSample", 1.5),
    }
    assert len(sink.samples) >= 6


def test_csafe_silence_is_one_timeout_fault(pty_pair: Pty) -> None:
    pty = pty_pair
    master, path = pty.master, pty.path
    sink, erg = asyncio.run(
        _run_csafe(
            master,
            path,
            lambda n: encode_frame(GOOD_RESPONSE) if n >= 12 else None,
            lambda s, _e: bool(s.samples),
            poll_s=0.02,
            timeout_s=0.1,
        )
    )
    assert len(erg.requests) >= 12
    assert [f.kind for f in sink.faults] == ["timeout"]
    assert not sink.faults[0].fatal and "no valid CSAFE response" in sink.faults[0].message


def test_csafe_port_lost(pty_pair: Pty) -> None:
    pty = pty_pair
    path = pty.path

    async def main() -> Sink:
        dev = SerialCsafeDevice(path, poll_s=0.02)
        sink = Sink()
        task = await _start(dev, sink)
        await asyncio.sleep(0.05)
        pty.close()
        await asyncio.wait_for(task, 2.0)
        return sink

    sink = asyncio.run(main())
    fatal = _fatal(sink)
    assert len(fatal) == 1 and fatal[0].kind == "port-lost"
    assert sink.faults[-1] is fatal[0]


def test_csafe_peer_that_stops_reading_does_not_stall_the_loop(pty_pair: Pty) -> None:
    # nobody reads the master: the pty's buffer fills up and writes would block
    pty = pty_pair

    async def main() -> tuple[float, int, float]:
        dev = SerialCsafeDevice(pty.path, poll_s=0.0002, timeout_s=60)
        sink = Sink()
        task = await _start(dev, sink)
        t_end = time.monotonic() + 0.8
        last, gap = time.monotonic(), 0.0
        while time.monotonic() < t_end:
            await asyncio.sleep(0.005)
            now = time.monotonic()
            gap, last = max(gap, now - last), now
        buf = array.array("i", [0])
        fcntl.ioctl(pty.master, termios.FIONREAD, buf)
        t0 = time.monotonic()
        await dev.close()
        await asyncio.wait_for(task, 2.0)
        assert sink.faults == []
        return gap, buf[0], time.monotonic() - t0

    gap, pending, closing = asyncio.run(main())
    assert pending > 1000  # the polls piled up unread
    assert gap < 0.3  # yet the event loop kept running
    assert closing < 1.0


# -- configuration ---------------------------------------------------------------------


def test_from_config() -> None:
    line = SerialLineDevice.from_config({"kind": "serial-line", "url": "/dev/pts/3"})
    assert (line.kind, line.url, line.baudrate) == (DeviceKind.SERIAL_LINE, "/dev/pts/3", 115200)
    erg = SerialCsafeDevice.from_config(
        {"kind": "serial-csafe", "url": "/dev/ttyUSB0", "baudrate": 19200, "poll_s": 1}
    )
    assert (erg.kind, erg.baudrate, erg.poll_s, erg.timeout_s) == (
        DeviceKind.SERIAL_CSAFE,
        19200,
        1.0,
        3.0,
    )
    devices: list[DeviceClient] = [line, erg]
    assert all(isinstance(d, DeviceClient) for d in devices)


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ({"kind": "serial-line"}, r"url: Field required"),
        ({"kind": "serial-line", "url": ""}, r"url: String should have at least 1 character"),
        ({"kind": "serial-line", "url": "x", "baudrate": 10}, r"baudrate: Input should be"),
        ({"kind": "serial-line", "url": "x", "baudrate": 9600.5}, r"baudrate: Input should be"),
        ({"kind": "serial-line", "url": "x", "parity": "E"}, r"parity: Extra inputs"),
        ({"kind": "serial-csafe", "url": "x", "poll_s": 0}, r"poll_s: Input should be greater"),
        ({"kind": "serial-csafe", "url": "x", "timeout_s": -1}, r"timeout_s: Input should be"),
    ],
)
def test_from_config_rejects_bad_values(config: dict[str, object], match: str) -> None:
    cls = SerialLineDevice if config["kind"] == "serial-line" else SerialCsafeDevice
    with pytest.raises(DeviceConfigError, match=match):
        cls.from_config(config)


def test_constructor_validation() -> None:
    with pytest.raises(ValueError, match="url must be a non-empty"):
        SerialLineDevice("")
    with pytest.raises(ValueError, match=r"baudrate must be an integer in \[50, 4000000\]"):
        SerialLineDevice("/dev/ttyX", 0)
    with pytest.raises(ValueError, match="poll_s must satisfy 0 < poll_s <= 60 s"):
        SerialCsafeDevice("/dev/ttyX", poll_s=0)


# -- which URLs a serial device may open (no SSRF through pyserial's URL handlers) ---------

LOCAL_URLS = [
    "/dev/ttyUSB0",
    "/dev/ttyACM1",
    "/dev/ttyS0",
    "/dev/serial/by-id/usb-FTDI_FT232R_USB_UART_A50285BI-if00-port0",
    "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0",
    "/dev/pts/7",
    "/dev/cu.usbserial-1410",
    "/dev/rfcomm0",
    "COM3",
    "\\\\.\\COM12",
    "loop://",
]
NETWORK_URLS = ["socket://10.0.0.5:22", "rfc2217://gateway.local:2217", "SOCKET://127.0.0.1:6379"]
REFUSED_URLS = [
    "spy://COM1?file=/tmp/x",
    "spy://socket://10.0.0.5:22",
    "hwgrep://.*",
    "alt:///dev/ttyUSB0?class=PosixPollSerial",
    "cp2110://0001:0002",
    "loop://?logging=debug",
    "/dev/sda",
    "/dev/tty",
    "/etc/passwd",
    "/dev/serial/by-id/../../sda",
    "/dev/pts/../sda",
    "ttyUSB0",
    "/dev/ttyUSB0\x00",
    "http://169.254.169.254/",
]


@pytest.mark.parametrize("url", LOCAL_URLS)
def test_local_serial_devices_and_loop_are_allowed(url: str) -> None:
    assert check_serial_url(url) == url
    assert SerialLineDevice.from_config({"kind": "serial-line", "url": url}).url == url


@pytest.mark.parametrize("url", NETWORK_URLS + REFUSED_URLS)
def test_network_and_other_pyserial_urls_are_refused(url: str) -> None:
    opened: list[str] = []
    for kind, cls in (("serial-line", SerialLineDevice), ("serial-csafe", SerialCsafeDevice)):
        with pytest.raises(DeviceConfigError, match=r"url: .*url must be .*local serial device"):
            cls.from_config({"kind": kind, "url": url})
        with pytest.raises(ValueError, match=r"url must be .*local serial device"):
            cls(url, open_port=lambda u, *a, **k: opened.append(u))
    assert opened == []  # refused before anything is opened


@pytest.mark.parametrize("url", NETWORK_URLS)
def test_network_ports_name_the_setting_that_allows_them(url: str) -> None:
    with pytest.raises(ValueError, match=r"CARDIOPACE_SERIAL_ALLOW_NETWORK=true"):
        check_serial_url(url)


def test_network_ports_only_when_the_operator_allows_them(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(factory, "_network_allowed", False)
    set_serial_network_allowed(True)
    assert serial_network_allowed()
    for url in NETWORK_URLS:
        assert SerialLineDevice.from_config({"kind": "serial-line", "url": url}).url == url
    # still only host:port, and still none of the other handlers
    for url in ["socket://10.0.0.5", "socket://u@h:1", "socket://h:99999", *REFUSED_URLS]:
        with pytest.raises(ValueError, match="url must be"):
            check_serial_url(url)
    set_serial_network_allowed(False)
    with pytest.raises(ValueError, match="CARDIOPACE_SERIAL_ALLOW_NETWORK"):
        check_serial_url(NETWORK_URLS[0])
