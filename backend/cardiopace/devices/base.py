"""The one async interface every device transport implements.

Shaped like bleak's backends: an abstract client, one subclass per transport, chosen by a
``str`` enum (:class:`DeviceKind`). A client does not know about sessions, the store or the
bus. It pushes what it reads into a :class:`SampleSink` that the session runtime gives it:

- ``sink.on_samples(samples)``: a batch of validated records
  (:mod:`cardiopace.devices.samples`), stamped on the device's own clock in seconds;
- ``sink.on_fault(fault)``: something went wrong on the transport (garbage bytes, a cut
  frame, a bad checksum, a vanished port). ``fault.fatal`` says the transport has stopped
  (the runtime then raises a technical alarm and treats every stream as missing); a
  non-fatal fault is logged and counted, and the stream goes on.

:meth:`DeviceClient.run` reads until :meth:`DeviceClient.close` is called or the task is
cancelled. It never raises for bad input or a lost port: it reports a fault and returns.
:meth:`DeviceClient.command` passes the current target cadence and cue to the device; only
the simulator uses it (its virtual subject follows the cue), real sensors ignore it.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from cardiopace.devices.samples import Sample

__all__ = [
    "DeviceClient",
    "DeviceFault",
    "DeviceKind",
    "SampleSink",
]


class DeviceKind(StrEnum):
    """The transports."""

    SIMULATED = "simulated"
    SERIAL_LINE = "serial-line"
    SERIAL_CSAFE = "serial-csafe"
    BLE = "ble"
    WEBSOCKET = "websocket"


@dataclass(frozen=True, slots=True)
class DeviceFault:
    """A transport problem, fit for a log line and a technical alarm.

    Attributes
    ----------
    kind : str
        Short machine-readable reason: ``"garbage"``, ``"frame"``, ``"checksum"``,
        ``"invalid-sample"``, ``"port-lost"``, ``"open-failed"``, ``"timeout"``, ...
    message : str
        What happened, in words.
    fatal : bool
        True when the transport has stopped delivering (the port vanished, the
        connection closed); False for one bad record in a stream that goes on.
    """

    kind: str
    message: str
    fatal: bool = False


class SampleSink(Protocol):
    """Where a client delivers what it reads (the session runtime implements it)."""

    def on_samples(self, samples: Sequence[Sample]) -> int | None:
        """Receive a batch of records, in device-clock order per stream; the number of
        them not taken (refused as out of order, say), or None if the sink does not
        count."""

    def on_fault(self, fault: DeviceFault) -> None:
        """Receive a transport fault."""


class DeviceClient(abc.ABC):
    """An abstract device connection.

    Subclasses implement :meth:`run` and :meth:`close`; :meth:`command` is optional.
    """

    kind: DeviceKind

    @abc.abstractmethod
    async def run(self, sink: SampleSink) -> None:
        """Read from the device and deliver to ``sink`` until closed or cancelled.

        Never raises for bad input or a lost connection: reports a :class:`DeviceFault`
        (``fatal=True`` when it stops) and returns.
        """

    @abc.abstractmethod
    async def close(self) -> None:
        """Stop reading and release the transport; safe to call more than once."""

    def command(self, er_target_hz: float | None, cue: str) -> None:  # noqa: B027
        """Pass the current target cadence (Hz; None when none is cued) and cue on.

        The default ignores it: a sensor cannot be told what to do.
        """
