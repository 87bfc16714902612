"""The simulated device (cardiopace.devices.simulated).

Most runs use an injected fake clock (``FakeTime``): its ``sleep`` advances the clock
instantly, so pacing is checked exactly and a simulated hour costs only the model's CPU.
One test runs on the real clock with generous bounds.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from collections.abc import Sequence

import numpy as np
import pytest

from cardiopace.devices.base import DeviceFault, DeviceKind
from cardiopace.devices.factory import DeviceConfigError
from cardiopace.devices.samples import AccSample, RespSample, RrSample, Sample
from cardiopace.devices.simulated import (
    CATCH_UP_SLICE_S,
    JUMP_RR_S,
    SimFault,
    SimulatedDevice,
)


class Sink:
    """Collects what the device delivers, with the fake clock at each delivery."""

    def __init__(self, clock: FakeTime | None = None) -> None:
        self.batches: list[list[Sample]] = []
        self.faults: list[DeviceFault] = []
        self.delivered_at: list[float] = []
        self.clock = clock

    def on_samples(self, samples: Sequence[Sample]) -> None:
        self.batches.append(list(samples))
        if self.clock is not None:
            self.delivered_at.append(self.clock.now)

    def on_fault(self, fault: DeviceFault) -> None:
        self.faults.append(fault)

    def of(self, cls: type) -> list[Sample]:
        return [s for b in self.batches for s in b if isinstance(s, cls)]


class FakeTime:
    """A monotonic clock that ``sleep`` advances (optionally oversleeping)."""

    def __init__(self, oversleep: float = 0.0) -> None:
        self.now = 100.0
        self.oversleep = oversleep
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    async def sleep(self, delay: float) -> None:
        self.sleeps.append(delay)
        self.now += delay + self.oversleep
        await asyncio.sleep(0)


def _run(dev: SimulatedDevice, sink: Sink | None = None) -> Sink:
    sink = Sink() if sink is None else sink
    asyncio.run(dev.run(sink))
    return sink


def _fake(**kw: object) -> tuple[SimulatedDevice, FakeTime]:
    ft = FakeTime()
    dev = SimulatedDevice(sleep=ft.sleep, clock=ft.clock, **kw)  # type: ignore[arg-type]
    return dev, ft


def test_a_simulated_minute_has_plausible_streams() -> None:
    dev = SimulatedDevice("S1", "cycling", time_scale=1000, duration_s=60, seed=3)
    sink = _run(dev)
    assert dev.kind is DeviceKind.SIMULATED
    assert sink.faults == []
    rr = sink.of(RrSample)
    acc = sink.of(AccSample)
    resp = sink.of(RespSample)
    # 50 Hz accelerometer and 25 Hz belt over exactly 60 s, stamped on i / fs
    assert len(acc) == 60 * 50
    assert len(resp) == 60 * 25
    np.testing.assert_allclose([s.t for s in acc], np.arange(3000) / 50.0, atol=1e-9)
    np.testing.assert_allclose([s.t for s in resp], np.arange(1500) / 25.0, atol=1e-9)
    # a resting heart: 55-100 beats in a minute, every interval plausible
    assert 55 <= len(rr) <= 100
    rr_s = np.array([s.rr_s for s in rr])
    rr_t = np.array([s.t for s in rr])
    assert np.all((rr_s > 0.3) & (rr_s < 1.5))
    assert np.all(np.diff(rr_t) > 0) and rr_t[0] > 0 and rr_t[-1] <= 60.0
    # each interval ends at its beat: consecutive beat times differ by the interval
    np.testing.assert_allclose(np.diff(rr_t), rr_s[1:], atol=1e-9)
    # gravity is in the accelerometer signal, whatever the device's orientation
    mag = np.linalg.norm([[s.ax, s.ay, s.az] for s in acc], axis=1)
    assert 7.0 < float(np.mean(mag)) < 12.5
    # the counters are what the sink received
    assert dev.emitted == {"rr": len(rr), "acc": len(acc), "resp": len(resp)}
    assert sum(len(b) for b in sink.batches) == sum(dev.emitted.values())
    assert len(sink.batches) == 60  # one per 1-s chunk
    assert dev.t == pytest.approx(60.0)
    assert dev.true_er == 0.0 and 60.0 < dev.true_hr < 80.0  # nobody told it to move


def test_same_seed_same_session_other_seed_other_session() -> None:
    def rr(seed: int) -> list[float]:
        dev, _ = _fake(time_scale=60, duration_s=20, seed=seed)
        return [s.rr_s for s in _run(dev).of(RrSample)]

    assert rr(1) == rr(1)
    assert rr(1) != rr(2)


def test_commanded_cadence_raises_true_hr_and_stop_rests() -> None:
    dev, _ = _fake(subject="S1", exercise="cycling", time_scale=60, duration_s=480)
    hr_at: dict[int, float] = {}

    class Commanding(Sink):
        def on_samples(self, samples: Sequence[Sample]) -> None:
            super().on_samples(samples)
            t = round(dev.t)
            hr_at[t] = dev.true_hr
            if t == 60:
                dev.command(1.0, "speed_up")
            elif t == 300:
                dev.command(1.0, "stop")  # the cue wins over the target

    _run(dev, Commanding())
    assert hr_at[60] == pytest.approx(70.0, abs=3.0)  # still resting (70 bpm) at 1 min
    assert hr_at[300] > hr_at[60] + 20.0  # 4 min at 1 Hz
    assert hr_at[300] > hr_at[120] > hr_at[60]
    assert hr_at[480] < hr_at[300] - 10.0  # recovering after "stop"
    assert dev.true_er == pytest.approx(0.0, abs=0.05)


def test_without_the_human_the_cadence_is_exact() -> None:
    dev, _ = _fake(time_scale=60, duration_s=5, human=False)
    dev.command(0.8, "maintain")  # before run: applies from the start
    _run(dev)
    assert dev.true_er == pytest.approx(0.8)
    dev.command(None, "maintain")
    _run(dev)
    assert dev.true_er == 0.0


def test_command_validates() -> None:
    dev = SimulatedDevice()
    for bad in (-0.1, math.nan, math.inf, 5.5):
        with pytest.raises(ValueError, match="er_target_hz must satisfy"):
            dev.command(bad, "maintain")
    with pytest.raises(ValueError, match="er_target_hz must be a number"):
        dev.command("fast", "maintain")  # type: ignore[arg-type]


def _in(ts: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return ts[(ts >= lo) & (ts < hi)]


def test_each_fault_acts_in_its_window_only() -> None:
    faults = [
        SimFault("hr-stop", 10.0, 10.0),
        SimFault("acc-stop", 15.0, 10.0),
        SimFault("hr-flat", 30.0, 10.0),
        SimFault("resp-stop", 30.0, 10.0),
        SimFault("hr-jump", 45.5, 5.0),
    ]
    dev, _ = _fake(time_scale=1000, duration_s=60, faults=faults, seed=5)
    sink = _run(dev)
    assert sink.faults == []
    rr = sink.of(RrSample)
    rr_t = np.array([s.t for s in rr])
    rr_s = np.array([s.rr_s for s in rr])
    acc_t = np.array([s.t for s in sink.of(AccSample)])
    resp_t = np.array([s.t for s in sink.of(RespSample)])

    # hr-stop: no beats in [10, 20), beats just before and after
    assert _in(rr_t, 10.0, 20.0).size == 0
    assert _in(rr_t, 8.0, 10.0).size >= 1 and _in(rr_t, 20.0, 22.0).size >= 1
    # hr-flat: stuck at the last good interval, beats spaced by it
    before = rr_s[rr_t < 30.0][-1]
    flat = (rr_t >= 30.0) & (rr_t < 40.0)
    assert flat.sum() >= 8
    assert np.all(rr_s[flat] == before)
    np.testing.assert_allclose(np.diff(rr_t[flat]), before, atol=1e-9)
    # hr-jump: 250 bpm in [45.5, 50.5)
    jump = (rr_t >= 45.5) & (rr_t < 50.5)
    assert jump.sum() >= 19
    assert np.all(rr_s[jump] == JUMP_RR_S)
    np.testing.assert_allclose(np.diff(rr_t[jump]), JUMP_RR_S, atol=1e-9)
    # outside the windows the heart beats as usual
    normal = ~(flat | jump)
    assert np.all((rr_s[normal] > 0.3) & (rr_s[normal] < 1.5))
    assert np.unique(rr_s[(rr_t >= 20.0) & (rr_t < 30.0)]).size > 3
    assert np.unique(rr_s[rr_t >= 51.0]).size > 3
    assert np.all(np.diff(rr_t) > 0)
    # acc-stop and resp-stop: exactly the samples of their windows are missing
    assert acc_t.size == 3000 - 500 and _in(acc_t, 15.0, 25.0).size == 0
    assert _in(acc_t, 14.0, 15.0).size == 50 and _in(acc_t, 25.0, 26.0).size == 50
    assert resp_t.size == 1500 - 250 and _in(resp_t, 30.0, 40.0).size == 0
    assert _in(resp_t, 29.0, 30.0).size == 25 and _in(resp_t, 40.0, 41.0).size == 25
    assert dev.emitted == {"rr": rr_t.size, "acc": acc_t.size, "resp": resp_t.size}


def test_fault_window_spanning_chunks_and_starting_mid_chunk() -> None:
    # 10-s chunks: the jump window starts inside one chunk and ends inside the next
    dev, _ = _fake(
        time_scale=1000, duration_s=40, chunk_s=10.0, faults=[SimFault("hr-jump", 15.3, 10.0)]
    )
    rr = _run(dev).of(RrSample)
    rr_t = np.array([s.t for s in rr])
    rr_s = np.array([s.rr_s for s in rr])
    jump = (rr_t >= 15.3) & (rr_t < 25.3)
    assert jump.sum() in (41, 42)
    np.testing.assert_allclose(np.diff(rr_t[jump]), JUMP_RR_S, atol=1e-9)
    assert np.all(rr_s[~jump] > 0.3)


def test_pacing_follows_the_start_time_without_drift() -> None:
    # every sleep oversleeps by 2 ms; deadlines from the start time absorb it
    ft = FakeTime(oversleep=0.002)
    dev = SimulatedDevice(time_scale=100, duration_s=100, sleep=ft.sleep, clock=ft.clock)
    start = ft.now
    sink = _run(dev, Sink(ft))
    deadlines = start + np.arange(1, 101) / 100.0
    got = np.array(sink.delivered_at)
    assert got.size == 100
    assert np.all(got >= deadlines - 1e-9)  # never early
    assert np.all(got <= deadlines + 0.002 + 1e-9)  # late by one oversleep at most
    # accumulating sleeps would end 100 x 2 ms = 0.2 s late
    assert ft.now - start == pytest.approx(1.0 + 0.002, abs=1e-6)


class Stalling(Sink):
    """A sink whose ``stall_at``-th batch holds the process up ``stall_s`` of real time,
    and each batch costs ``work_s`` of real time; it notes the sleeps made before each."""

    def __init__(self, ft: FakeTime, stall_at: int, stall_s: float, work_s: float = 0.0) -> None:
        super().__init__(ft)
        self.ft = ft
        self.stall_at = stall_at
        self.stall_s = stall_s
        self.work_s = work_s
        self.sleeps_before: list[int] = []

    def on_samples(self, samples: Sequence[Sample]) -> None:
        super().on_samples(samples)
        self.sleeps_before.append(len(self.ft.sleeps))
        self.ft.now += self.work_s
        if len(self.batches) == self.stall_at:
            self.ft.now += self.stall_s


def test_a_device_held_up_delivers_its_backlog_at_once() -> None:
    # held up 4 s at x60 after the 30th chunk: 240 chunks are due at once. Like a real
    # belt's buffered records they come without waiting (on a fake clock, which does not
    # move while the device works, with no yield at all), where the device used to take
    # one chunk per turn of the event loop
    ft = FakeTime()
    dev = SimulatedDevice(time_scale=60, duration_s=400, sleep=ft.sleep, clock=ft.clock)
    sink = Stalling(ft, stall_at=30, stall_s=4.0)
    start = ft.now
    _run(dev, sink)
    assert len(sink.batches) == 400
    backlog = sink.sleeps_before[30:270]  # chunks 31 to 270, due by the stall's end
    assert backlog[0] == backlog[-1]  # no sleep, not even a yield, between them
    assert all(d == pytest.approx(start + 0.5 + 4.0) for d in sink.delivered_at[30:270])
    # then on schedule again, the start's: each later chunk waits for its deadline
    assert sink.sleeps_before[-1] - sink.sleeps_before[270] == 400 - 271
    assert all(x > 0.0 for x in ft.sleeps[-100:])
    np.testing.assert_allclose(sink.delivered_at[270:], start + np.arange(271, 401) / 60)


def test_a_device_catching_up_still_lets_the_event_loop_turn() -> None:
    # each chunk costs 1 ms of real time: catching up from a 2-s stall at x60 (120
    # chunks due), the device yields (sleep(0)) at the first chunk after
    # CATCH_UP_SLICE_S of work, never later
    work = 0.001
    ft = FakeTime()
    dev = SimulatedDevice(time_scale=60, duration_s=300, sleep=ft.sleep, clock=ft.clock)
    sink = Stalling(ft, stall_at=10, stall_s=2.0, work_s=work)
    _run(dev, sink)
    assert len(sink.batches) == 300
    per = math.ceil(CATCH_UP_SLICE_S / work) + 1  # chunks in one run of work, at most
    # the sleeps from the stall on: yields (0 s) while behind, then waits again
    after = ft.sleeps[10:]
    caught_up = next(i for i, d in enumerate(after) if d > 0.0)
    yields = after[:caught_up]
    assert yields and all(d == 0.0 for d in yields)
    # never more than `per` chunks between two sleeps; the backlog of 120 chunks (and
    # the chunks that fell due while it was delivered) took that many yields at least
    chunks_per_sleep = collections.Counter(sink.sleeps_before[10:]).values()
    assert max(chunks_per_sleep) <= per
    assert len(yields) >= 120 // per


def test_pacing_on_the_real_clock() -> None:
    dev = SimulatedDevice(time_scale=100, duration_s=10)
    t0 = time.monotonic()
    sink = _run(dev)
    elapsed = time.monotonic() - t0
    assert len(sink.batches) == 10
    # 10 simulated seconds at x100 is 0.1 s; the device cannot be early, and the upper
    # bound only guards against gross errors (seconds instead of tenths: 10 s), with room
    # for a loaded machine (a CI run took 2.0 s)
    assert 0.099 <= elapsed < 5.0


def test_close_interrupts_a_real_time_run_promptly() -> None:
    dev = SimulatedDevice(time_scale=1)  # real time: each chunk waits a whole second

    async def main() -> float:
        sink = Sink()
        task = asyncio.create_task(dev.run(sink))
        await asyncio.sleep(0.05)
        t0 = time.monotonic()
        await dev.close()
        await asyncio.wait_for(task, 2.0)
        assert sink.batches == []  # the first chunk was not due yet
        return time.monotonic() - t0

    assert asyncio.run(main()) < 0.5
    # a closed device does not run again
    sink = _run(dev)
    assert sink.batches == []


def test_from_config_builds_the_documented_example() -> None:
    dev = SimulatedDevice.from_config(
        {
            "kind": "simulated",
            "subject": "S2",
            "exercise": "rowing",
            "time_scale": 60,
            "seed": 4,
            "human": True,
            "faults": [{"kind": "hr-stop", "start_s": 900, "duration_s": 60}],
        }
    )
    assert (dev.subject, dev.exercise, dev.time_scale, dev.seed, dev.human) == (
        "S2",
        "rowing",
        60.0,
        4,
        True,
    )
    assert dev.faults == (SimFault("hr-stop", 900.0, 60.0),)
    assert dev.chunk_s == 1.0 and dev.duration_s is None


@pytest.mark.parametrize(
    ("patch", "match"),
    [
        ({"subject": "S3"}, r"subject: Input should be 'S1' or 'S2'"),
        ({"exercise": "swimming"}, r"exercise: Input should be 'walking', 'cycling' or 'rowing'"),
        ({"time_scale": 0}, r"time_scale: Input should be greater than 0"),
        ({"time_scale": 1001}, r"time_scale: Input should be less than or equal to 1000"),
        ({"time_scale": "60"}, r"time_scale: Input should be a valid number"),
        ({"seed": -1}, r"seed: Input should be greater than or equal to 0"),
        ({"human": "yes"}, r"human: Input should be a valid boolean"),
        ({"chunk_s": 11}, r"chunk_s: Input should be less than or equal to 10"),
        ({"colour": "red"}, r"colour: Extra inputs are not permitted"),
        ({"faults": [{"kind": "hr-drop", "start_s": 1, "duration_s": 1}]}, r"faults\[0\]\.kind"),
        (
            {"faults": [{"kind": "hr-stop", "start_s": -1, "duration_s": 1}]},
            r"faults\[0\]\.start_s",
        ),
        (
            {"faults": [{"kind": "hr-stop", "start_s": 1, "duration_s": 0}]},
            r"faults\[0\]\.duration_s",
        ),
        (
            {
                "faults": [
                    {"kind": "hr-stop", "start_s": 10, "duration_s": 10},
                    {"kind": "hr-jump", "start_s": 15, "duration_s": 10},
                ]
            },
            r"faults on the rr stream must not overlap",
        ),
    ],
)
def test_from_config_rejects_bad_values(patch: dict[str, object], match: str) -> None:
    config: dict[str, object] = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}
    config.update(patch)
    with pytest.raises(DeviceConfigError, match=r"^simulated device config: .*" + match):
        SimulatedDevice.from_config(config)


def test_from_config_lists_every_problem_and_needs_the_subject() -> None:
    with pytest.raises(DeviceConfigError) as info:
        SimulatedDevice.from_config({"kind": "simulated", "time_scale": -1})
    msg = str(info.value)
    assert "subject: Field required" in msg and "exercise: Field required" in msg
    assert "time_scale: Input should be greater than 0" in msg
    with pytest.raises(DeviceConfigError, match="must be a JSON object"):
        SimulatedDevice.from_config(["simulated"])  # type: ignore[arg-type]


def test_constructor_and_fault_validation() -> None:
    with pytest.raises(ValueError, match="subject must be one of S1, S2"):
        SimulatedDevice("S9")
    with pytest.raises(ValueError, match="exercise must be one of"):
        SimulatedDevice("S1", "skiing")
    with pytest.raises(ValueError, match=r"time_scale must be finite and satisfy 0 < time_scale"):
        SimulatedDevice(time_scale=0)
    with pytest.raises(ValueError, match=r"time_scale .* <= 1000"):
        SimulatedDevice(time_scale=2000)
    with pytest.raises(ValueError, match="chunk_s"):
        SimulatedDevice(chunk_s=math.nan)
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        SimulatedDevice(seed=-2)
    with pytest.raises(ValueError, match="fault kind must be one of hr-stop"):
        SimFault("hr-gone", 0.0, 1.0)
    with pytest.raises(ValueError, match="fault start_s must be >= 0 s"):
        SimFault("hr-stop", -1.0, 1.0)
    with pytest.raises(ValueError, match="fault duration_s must be > 0 s"):
        SimFault("hr-stop", 0.0, 0.0)
    with pytest.raises(ValueError, match="must not overlap"):
        SimulatedDevice(faults=[SimFault("acc-stop", 0, 10), SimFault("acc-stop", 9, 1)])
    # different streams may overlap; windows that only touch may too
    SimulatedDevice(faults=[SimFault("acc-stop", 0, 10), SimFault("hr-stop", 5, 10)])
    SimulatedDevice(faults=[SimFault("hr-stop", 0, 10), SimFault("hr-flat", 10, 10)])
