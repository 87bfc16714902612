"""A simulated chest belt, accelerometer and respiratory belt on a virtual subject.

:class:`SimulatedDevice` streams what :class:`~cardiopace.sim.sensors.SensorLevelPlant`
makes of one of the thesis's switch models: R-R intervals at the beats, a 50 Hz
three-axis accelerometer and a 25 Hz respiratory belt, stamped on the device clock
(simulated seconds since ``run`` started). By default a
:class:`~cardiopace.sim.human.HumanActuation` sits between the cue and the model, so the
virtual subject follows the commanded cadence with a reaction delay, a lag and some
wander, as a person would.

Pacing
------
Each chunk of ``chunk_s`` simulated seconds ``(t, t + chunk_s]`` is computed at once with
the cadence commanded so far, then held back until real time ``(t + chunk_s) /
time_scale`` after the start and delivered in one ``sink.on_samples`` call: no sample
arrives before it happened, and a command takes effect from the next chunk. The
deadline of every chunk is computed from the start time, not by adding up sleeps, so
scheduling jitter never accumulates into drift. A device that is behind its schedule
(the event loop or the whole process was held up, or the machine cannot keep up with a
very high ``time_scale``) catches up as a real sensor's buffered records would arrive:
chunk after chunk without waiting, each delivered at once, yielding to the event loop
once :data:`CATCH_UP_SLICE_S` of real time has gone by since it last did. Before, it
yielded after every chunk, so it caught up by one chunk per turn of the event loop
(after a 4-s stall at ``time_scale`` 60, 240 turns).

Cost: one 1-s chunk takes about 0.5 ms of CPU (the sensor model; its estimators are off,
as the service runs its own), so a session at ``time_scale`` 60 uses about 3 % of one core.

Faults
------
:class:`SimFault` windows ``[start_s, start_s + duration_s)`` on the device clock inject
sensor failures for the safety rules to catch:

- ``"hr-stop"``: no R-R samples (belt lost contact);
- ``"hr-flat"``: R-R stuck at the last good value, beats spaced by it (a frozen reading);
- ``"hr-jump"``: R-R of :data:`JUMP_RR_S` (0.24 s, 250 bpm), beats spaced by it;
- ``"acc-stop"``: no accelerometer samples;
- ``"resp-stop"``: no respiratory-belt samples.

Windows on the same stream must not overlap. The virtual subject is not affected: only
what the sensors report changes.

Examples
--------
>>> import asyncio
>>> class Sink:
...     def __init__(self): self.n = 0
...     def on_samples(self, samples): self.n += len(samples)
...     def on_fault(self, fault): raise AssertionError(fault)
>>> dev = SimulatedDevice("S1", "cycling", time_scale=1000, duration_s=10)
>>> sink = Sink()
>>> asyncio.run(dev.run(sink))
>>> dev.emitted["acc"], dev.emitted["resp"], sink.n == sum(dev.emitted.values())
(500, 250, True)
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pydantic
from numpy.typing import NDArray

from cardiopace.devices.base import DeviceClient, DeviceFault, DeviceKind, SampleSink
from cardiopace.devices.errors import InvalidSampleError
from cardiopace.devices.factory import DeviceConfigError, validate_config
from cardiopace.devices.samples import (
    CADENCE_MAX_HZ,
    RR_MAX_S,
    RR_MIN_S,
    AccSample,
    RespSample,
    RrSample,
    Sample,
)
from cardiopace.sim.human import HumanActuation
from cardiopace.sim.registry import make_plant
from cardiopace.sim.sensors import SensorFrame, SensorLevelPlant
from cardiopace.sim.subjects import Plant

__all__ = [
    "CATCH_UP_SLICE_S",
    "EXERCISES",
    "FAULT_KINDS",
    "JUMP_RR_S",
    "MAX_TIME_SCALE",
    "SUBJECTS",
    "SimFault",
    "SimulatedConfig",
    "SimulatedDevice",
]

SUBJECTS = ("S1", "S2")
"""The thesis subjects whose switch models the simulator can run."""
EXERCISES = ("walking", "cycling", "rowing")
"""The exercises the simulator can run."""
FAULT_KINDS = ("hr-stop", "hr-flat", "hr-jump", "acc-stop", "resp-stop")
"""The injectable sensor faults (see the module docstring)."""
JUMP_RR_S = 0.24
"""R-R interval reported during an ``"hr-jump"`` fault, s (250 bpm)."""
MAX_TIME_SCALE = 1000.0
"""Fastest allowed pacing, simulated seconds per real second."""
MAX_CHUNK_S = 10.0
"""Longest allowed chunk, s (one control period: longer would delay every command)."""
CATCH_UP_SLICE_S = 0.005
"""Real time after which a device behind schedule yields, at its next chunk, s (a run of
work is this plus one chunk, about 1 ms with its sink's work). The slice is per device:
after a stall of the whole process, N devices behind hold one turn of the event loop
about N times as long, so it is kept small (the runtime's tick grace is 150 ms of wall
time at ``time_scale`` 60)."""

_STREAM_OF = {
    "hr-stop": "rr",
    "hr-flat": "rr",
    "hr-jump": "rr",
    "acc-stop": "acc",
    "resp-stop": "resp",
}

Sleep = Callable[[float], Awaitable[None]]
Clock = Callable[[], float]


@dataclass(frozen=True, slots=True)
class SimFault:
    """One injected sensor fault.

    Attributes
    ----------
    kind : str
        One of :data:`FAULT_KINDS`.
    start_s : float, s
        Start on the device clock, >= 0.
    duration_s : float, s
        Length of the window, > 0.
    """

    kind: str
    start_s: float
    duration_s: float

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(
                f"fault kind must be one of {', '.join(FAULT_KINDS)}, got {self.kind!r}"
            )
        if not (isinstance(self.start_s, int | float) and math.isfinite(self.start_s)):
            raise ValueError(f"fault start_s must be a finite number of s, got {self.start_s!r}")
        if self.start_s < 0:
            raise ValueError(f"fault start_s must be >= 0 s, got {self.start_s}")
        if not (isinstance(self.duration_s, int | float) and math.isfinite(self.duration_s)):
            raise ValueError(
                f"fault duration_s must be a finite number of s, got {self.duration_s!r}"
            )
        if self.duration_s <= 0:
            raise ValueError(f"fault duration_s must be > 0 s, got {self.duration_s}")

    @property
    def stream(self) -> str:
        """The stream it affects: ``"rr"``, ``"acc"`` or ``"resp"``."""
        return _STREAM_OF[self.kind]

    @property
    def end_s(self) -> float:
        """End of the window (excluded), s."""
        return self.start_s + self.duration_s

    def active(self, t: float) -> bool:
        """Whether device time ``t`` (s) is inside the window."""
        return self.start_s <= t < self.end_s


class _FaultConfig(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    kind: Literal["hr-stop", "hr-flat", "hr-jump", "acc-stop", "resp-stop"]
    start_s: float = pydantic.Field(ge=0)
    duration_s: float = pydantic.Field(gt=0)


class SimulatedConfig(pydantic.BaseModel):
    """The JSON configuration of a simulated device (see :meth:`SimulatedDevice.from_config`).

    Attributes
    ----------
    kind : "simulated"
    subject : "S1" or "S2"
    exercise : "walking", "cycling" or "rowing"
    time_scale : float
        In ``(0, 1000]``, default 1 (real time).
    seed : int
        >= 0, default 0.
    human : bool
        Default true.
    chunk_s : float, s
        In ``(0, 10]``, default 1.
    duration_s : float or None, s
        > 0, or null (default) to run until closed.
    faults : list of {"kind", "start_s", "duration_s"}
    """

    model_config = pydantic.ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    kind: Literal["simulated"]
    subject: Literal["S1", "S2"]
    exercise: Literal["walking", "cycling", "rowing"]
    time_scale: float = pydantic.Field(1.0, gt=0, le=MAX_TIME_SCALE)
    seed: int = pydantic.Field(0, ge=0)
    human: bool = True
    chunk_s: float = pydantic.Field(1.0, gt=0, le=MAX_CHUNK_S)
    duration_s: float | None = pydantic.Field(None, gt=0)
    faults: list[_FaultConfig] = pydantic.Field(default_factory=list)


def _check_faults(faults: Sequence[SimFault]) -> tuple[SimFault, ...]:
    out = tuple(faults)
    for i, f in enumerate(out):
        if not isinstance(f, SimFault):
            raise TypeError(f"faults[{i}] must be a SimFault, got {type(f).__name__}")
    by_stream: dict[str, list[SimFault]] = {}
    for f in out:
        by_stream.setdefault(f.stream, []).append(f)
    for stream, group in by_stream.items():
        group.sort(key=lambda f: f.start_s)
        for a, b in itertools.pairwise(group):
            if b.start_s < a.end_s:
                raise ValueError(
                    f"faults on the {stream} stream must not overlap: {a.kind} "
                    f"[{a.start_s:g}, {a.end_s:g}) s and {b.kind} [{b.start_s:g}, {b.end_s:g}) s"
                )
    return out


def _outside(t: NDArray[np.float64], faults: Sequence[SimFault]) -> NDArray[np.bool_]:
    """Mask of the times outside every window of ``faults``."""
    keep = np.ones(t.shape, dtype=bool)
    for f in faults:
        keep &= (t < f.start_s) | (t >= f.end_s)
    return keep


class SimulatedDevice(DeviceClient):
    """Sensors on a virtual subject, paced against a real or injected clock.

    Parameters
    ----------
    subject : {"S1", "S2"}
        The thesis subject whose switch model is run.
    exercise : {"walking", "cycling", "rowing"}
    time_scale : float
        Simulated seconds per real second, in ``(0, 1000]``; 1 is real time, 60 runs a
        30-min session in 30 s.
    seed : int
        >= 0; seeds the human model and the sensors (a seed gives the same session for
        the same commands).
    human : bool
        Put :class:`~cardiopace.sim.human.HumanActuation` between the cue and the model
        (default True); False applies the commanded cadence exactly.
    chunk_s : float, s
        Simulated seconds per step, in ``(0, 10]`` (default 1): the delivery granularity
        and the latency of a command.
    faults : sequence of SimFault
        Injected sensor faults; windows on one stream must not overlap.
    duration_s : float or None, s
        Return from ``run`` after this much simulated time (None: until closed).
    sleep : coroutine function, optional
        ``await sleep(seconds)``; default: an :func:`asyncio.sleep` that :meth:`close`
        interrupts. Tests inject one that advances a fake clock.
    clock : callable, optional
        Monotonic real time, s; default :func:`time.monotonic`.

    Attributes
    ----------
    emitted : dict of str to int
        Records delivered per stream (``"rr"``, ``"acc"``, ``"resp"``) by the current or
        last run.
    true_hr : float, bpm
        The model's true HR at the end of the last delivered chunk (NaN before).
    true_er : float, Hz
        Mean cadence performed in the last delivered chunk (NaN before).
    t : float, s
        Device time reached by the last delivered chunk.
    """

    kind = DeviceKind.SIMULATED

    def __init__(
        self,
        subject: str = "S1",
        exercise: str = "cycling",
        *,
        time_scale: float = 1.0,
        seed: int = 0,
        human: bool = True,
        chunk_s: float = 1.0,
        faults: Sequence[SimFault] = (),
        duration_s: float | None = None,
        sleep: Sleep | None = None,
        clock: Clock | None = None,
    ) -> None:
        if subject not in SUBJECTS:
            raise ValueError(f"subject must be one of {', '.join(SUBJECTS)}, got {subject!r}")
        if exercise not in EXERCISES:
            raise ValueError(f"exercise must be one of {', '.join(EXERCISES)}, got {exercise!r}")
        self.time_scale = _positive("time_scale", time_scale, MAX_TIME_SCALE, "")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        if not isinstance(human, bool):
            raise TypeError(f"human must be a bool, got {type(human).__name__}")
        self.chunk_s = _positive("chunk_s", chunk_s, MAX_CHUNK_S, " s")
        self.duration_s = (
            None if duration_s is None else _positive("duration_s", duration_s, math.inf, " s")
        )
        self.subject = subject
        self.exercise = exercise
        self.seed = seed
        self.human = human
        self.faults = _check_faults(faults)
        self._hr_faults = sorted(
            (f for f in self.faults if f.stream == "rr"), key=lambda f: f.start_s
        )
        self._acc_faults = [f for f in self.faults if f.stream == "acc"]
        self._resp_faults = [f for f in self.faults if f.stream == "resp"]
        self._sleep: Sleep = self._interruptible_sleep if sleep is None else sleep
        self._clock: Clock = time.monotonic if clock is None else clock
        self._er = 0.0
        self._closed = False
        self._wake: asyncio.Event | None = None
        self.emitted: dict[str, int] = {"rr": 0, "acc": 0, "resp": 0}
        self.true_hr = math.nan
        self.true_er = math.nan
        self.t = 0.0
        self._last_beat_t: float | None = None
        self._last_real_rr: float | None = None
        self._hr_rest = 70.0

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> SimulatedDevice:
        """Build from a JSON config (validated by :class:`SimulatedConfig`).

        Parameters
        ----------
        config : Mapping
            ``{"kind": "simulated", "subject": "S1", "exercise": "cycling",
            "time_scale": 60, "seed": 0, "human": true, "faults": [{"kind": "hr-stop",
            "start_s": 900, "duration_s": 60}]}``; see :class:`SimulatedConfig` for the
            defaults.

        Raises
        ------
        DeviceConfigError
            Naming every bad field and its allowed values.
        """
        c = validate_config(SimulatedConfig, config, "simulated device config")
        faults = [SimFault(f.kind, f.start_s, f.duration_s) for f in c.faults]
        try:
            return cls(
                c.subject,
                c.exercise,
                time_scale=c.time_scale,
                seed=c.seed,
                human=c.human,
                chunk_s=c.chunk_s,
                faults=faults,
                duration_s=c.duration_s,
            )
        except ValueError as exc:
            # only the cross-field rule (overlapping windows) can get here
            raise DeviceConfigError(f"simulated device config: faults: {exc}") from exc

    # -- DeviceClient ------------------------------------------------------------------

    def command(self, er_target_hz: float | None, cue: str) -> None:
        """Cue the virtual subject: cadence ``er_target_hz`` (Hz), or rest.

        Parameters
        ----------
        er_target_hz : float or None, Hz
            Target cadence in ``[0, CADENCE_MAX_HZ]``; None means rest (ER 0).
        cue : str
            The cue shown; ``"stop"`` means rest whatever the target.
        """
        if er_target_hz is None or cue == "stop":
            self._er = 0.0
            return
        try:
            er = float(er_target_hz)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"er_target_hz must be a number of Hz, got {er_target_hz!r}") from exc
        if not (math.isfinite(er) and 0.0 <= er <= CADENCE_MAX_HZ):
            raise ValueError(
                f"er_target_hz must satisfy 0 <= er_target_hz <= {CADENCE_MAX_HZ:g} Hz, "
                f"got {er_target_hz!r}"
            )
        self._er = er

    async def run(self, sink: SampleSink) -> None:
        """Stream the virtual subject's sensors to ``sink`` until closed (or ``duration_s``).

        Parameters
        ----------
        sink : SampleSink
            Receives one batch per chunk (R-R, then accelerometer, then belt records).
        """
        if self._closed:
            return
        self._wake = asyncio.Event()
        plant = self._build_plant()
        self._hr_rest = float(plant.hr_rest)
        self.emitted = {"rr": 0, "acc": 0, "resp": 0}
        self.true_hr = math.nan
        self.true_er = math.nan
        self.t = 0.0
        self._last_beat_t = None
        self._last_real_rr = None
        start = self._clock()
        slice_start = start
        while not self._closed:
            if self.duration_s is not None and self.t >= self.duration_s - 1e-9:
                return
            dt = self.chunk_s
            if self.duration_s is not None:
                dt = min(dt, self.duration_s - self.t)
            plant.step(self._er, dt)
            frame = plant.last
            assert frame is not None  # step always fills it
            samples, counts, bad = self._samples(frame)
            # deliver no earlier than the chunk's end on the real clock (see the module)
            now = self._clock()
            delay = start + frame.t_end / self.time_scale - now
            if delay > 0.0 or now - slice_start >= CATCH_UP_SLICE_S:
                # due later, or behind for a whole slice: wait, or let the loop turn
                await self._sleep(max(delay, 0.0))
                slice_start = self._clock()
            if self._closed:
                return
            self.t = frame.t_end
            self.true_hr = float(plant.true_hr)
            self.true_er = float(plant.er_true)
            for k, n in counts.items():
                self.emitted[k] += n
            if samples:
                sink.on_samples(samples)
            if bad:
                sink.on_fault(
                    DeviceFault(
                        "invalid-sample",
                        f"simulator dropped {len(bad)} out-of-range record(s) in "
                        f"({frame.t_start:g}, {frame.t_end:g}] s: {bad[0]}",
                    )
                )

    async def close(self) -> None:
        """Make ``run`` return promptly (at its next sleep); safe to call more than once."""
        self._closed = True
        if self._wake is not None:
            self._wake.set()

    # -- internals -----------------------------------------------------------------------

    async def _interruptible_sleep(self, delay: float) -> None:
        if delay <= 0.0 or self._wake is None:
            await asyncio.sleep(0)  # a device behind schedule yields once a slice
            return
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for can lose a cancellation
        # that comes as the wake-up does (see cardiopace.runtime.session.wait_done)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(delay):
                await self._wake.wait()

    def _build_plant(self) -> SensorLevelPlant:
        inner: Plant = make_plant(self.subject, self.exercise)
        if self.human:
            inner = HumanActuation.for_exercise(inner, self.exercise, self.seed)
        # the service estimates ER and RespR itself: stream raw data only
        return SensorLevelPlant(inner, self.exercise, seed=self.seed, estimate=False)

    def _samples(self, frame: SensorFrame) -> tuple[list[Sample], dict[str, int], list[str]]:
        """The records of one chunk, the count per stream, and messages of dropped ones."""
        bad: list[str] = []
        rr = self._rr_samples(frame, bad)
        out: list[Sample] = list(rr)

        n_acc = frame.acc.shape[0]
        acc_t = frame.acc_t0 + np.arange(n_acc, dtype=np.float64) / frame.acc_fs
        keep = _outside(acc_t, self._acc_faults)
        n_out = len(out)
        for t, (ax, ay, az) in zip(acc_t[keep].tolist(), frame.acc[keep].tolist(), strict=True):
            try:
                out.append(AccSample(t, ax, ay, az))
            except InvalidSampleError as exc:
                bad.append(f"acc at {t:g} s: {exc}")
        n_acc_out = len(out) - n_out

        n_belt = frame.belt.shape[0]
        belt_t = frame.belt_t0 + np.arange(n_belt, dtype=np.float64) / frame.belt_fs
        keep = _outside(belt_t, self._resp_faults)
        n_out = len(out)
        for t, v in zip(belt_t[keep].tolist(), frame.belt[keep].tolist(), strict=True):
            try:
                out.append(RespSample(t, v))
            except InvalidSampleError as exc:
                bad.append(f"resp at {t:g} s: {exc}")
        counts = {"rr": len(rr), "acc": n_acc_out, "resp": len(out) - n_out}
        return out, counts, bad

    def _hr_fault_at(self, t: float) -> SimFault | None:
        for f in self._hr_faults:
            if f.active(t):
                return f
        return None

    def _rr_samples(self, frame: SensorFrame, bad: list[str]) -> list[RrSample]:
        """R-R records of a chunk, with the heart-rate faults applied."""
        out: list[RrSample] = []
        t0, t1 = frame.t_start, frame.t_end
        # rr_s is one shorter than beat_times when the chunk holds the first beat
        beat_t = frame.beat_times[frame.beat_times.size - frame.rr_s.size :]
        real = [
            (t, r)
            for t, r in zip(beat_t.tolist(), frame.rr_s.tolist(), strict=True)
            if self._hr_fault_at(t) is None
        ]
        i = 0
        for w in self._hr_faults:
            if w.kind == "hr-stop" or w.start_s >= t1 or w.end_s <= t0:
                continue
            while i < len(real) and real[i][0] < w.start_s:
                self._emit_rr(out, real[i][0], real[i][1], True, bad)
                i += 1
            r = JUMP_RR_S if w.kind == "hr-jump" else self._flat_rr()
            nxt = w.start_s if self._last_beat_t is None else max(self._last_beat_t + r, w.start_s)
            while nxt <= t1 and nxt < w.end_s:
                self._emit_rr(out, nxt, r, False, bad)
                nxt += r
        for t, r in real[i:]:
            self._emit_rr(out, t, r, True, bad)
        return out

    def _flat_rr(self) -> float:
        if self._last_real_rr is not None:
            return self._last_real_rr
        return min(max(60.0 / self._hr_rest, RR_MIN_S), RR_MAX_S)

    def _emit_rr(self, out: list[RrSample], t: float, r: float, real: bool, bad: list[str]) -> None:
        try:
            out.append(RrSample(t, r))
        except InvalidSampleError as exc:
            bad.append(f"rr at {t:g} s: {exc}")
            return
        self._last_beat_t = t
        if real:
            self._last_real_rr = r


def _positive(name: str, value: object, hi: float, unit: str) -> float:
    """``value`` as a finite float in ``(0, hi]``, or a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and 0.0 < v <= hi):
        bound = "" if hi == math.inf else f" <= {hi:g}"
        raise ValueError(
            f"{name} must be finite and satisfy 0 < {name}{bound}{unit}, got {value!r}"
        )
    return v
