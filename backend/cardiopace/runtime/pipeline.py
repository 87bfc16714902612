"""From raw device records to the signals the control tick needs.

:class:`SignalPipeline` holds the science core's streaming estimators for one session and
feeds them records already mapped to session time:

- R-R intervals → :class:`~cardiopace.science.heart_rate.HeartRateStream` (beat rejection,
  1-Hz HR with the 2-s moving average). A beat whose instantaneous rate is outside the
  plausible range (30-230 bpm) is also reported as such to the safety rules, so that a
  belt that reports 250 bpm raises ``hr_implausible`` rather than looking like a silence.
  Devices that send HR values only (CSAFE ergometers, some gateways) give the 1-Hz HR
  directly, the last value of each second.
- 3-axis accelerometer → :class:`~cardiopace.science.exercise_rate.ErEstimator`; a gap of
  more than ``acc_gap_s`` restarts the estimator, since it assumes a regular 50 Hz series.
  Ergometer cadence records are taken as ER estimates as they are.
- respiratory belt → :class:`~cardiopace.science.respiration.RespRateEstimator`.

Records that go back in time on their stream are dropped from processing (they are still
stored) and counted in :attr:`SignalPipeline.out_of_order`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from cardiopace.devices.samples import (
    AccSample,
    CadenceSample,
    HrSample,
    RespSample,
    RrSample,
    Sample,
)
from cardiopace.science.exercise_rate import ErEstimator
from cardiopace.science.heart_rate import HeartRateStream
from cardiopace.science.respiration import RespRateEstimator
from cardiopace.science.safety import HR_VALID_RANGE

__all__ = ["PipelineOutput", "SignalPipeline"]

_HISTORY_S = 120.0


@dataclass(slots=True)
class PipelineOutput:
    """What one :meth:`SignalPipeline.advance` produced.

    Attributes
    ----------
    hr : list of (t, bpm)
        New 1-Hz HR samples (NaN where missing).
    implausible : list of (t, bpm)
        Beats whose instantaneous rate is outside the plausible range.
    er : list of (t, Hz)
        New ER estimates (0 when not locked).
    resp : list of (t, breaths/min)
        New valid respiratory-rate estimates.
    """

    hr: list[tuple[float, float]] = field(default_factory=list)
    implausible: list[tuple[float, float]] = field(default_factory=list)
    er: list[tuple[float, float]] = field(default_factory=list)
    resp: list[tuple[float, float]] = field(default_factory=list)


class SignalPipeline:
    """Streaming estimators for one session.

    Parameters
    ----------
    exercise : str
        Picks the ER estimator's band.
    t0 : float, s
        Session time of the pipeline's start (1-Hz HR samples fall on ``t0 + k``).
    acc_fs : float, Hz
        Accelerometer rate the estimator assumes (50).
    resp_fs : float, Hz
        Belt rate (25).
    hr_latency_s : float, s
        How long after a beat the 1-Hz HR of its second is emitted: records arrive in
        batches, so the stream waits this long for late beats.
    acc_gap_s : float, s
        A longer gap between accelerometer records restarts the ER estimator.
    """

    def __init__(
        self,
        exercise: str,
        t0: float = 0.0,
        *,
        acc_fs: float = 50.0,
        resp_fs: float = 25.0,
        hr_latency_s: float = 1.5,
        acc_gap_s: float = 0.5,
    ) -> None:
        self.exercise = exercise
        self.acc_fs = acc_fs
        self.resp_fs = resp_fs
        self.hr_latency_s = hr_latency_s
        self.acc_gap_s = acc_gap_s
        self._hr_stream = HeartRateStream(t0=math.floor(t0))
        self._er = ErEstimator.for_exercise(exercise, fs=acc_fs)
        self._resp = RespRateEstimator(fs=resp_fs)
        self._acc_buf: list[tuple[float, float, float]] = []
        self._acc_t_start: float | None = None
        self._acc_last: float | None = None
        self._acc_n = 0
        self._resp_buf: list[float] = []
        self._resp_t_start: float | None = None
        self._resp_last: float | None = None
        self._resp_n = 0
        self._last_beat: float | None = None
        self._direct_hr: dict[int, float] = {}
        self._direct_next: int = math.floor(t0) + 1
        self._implausible: list[tuple[float, float]] = []
        self._cadence: list[tuple[float, float]] = []
        self._er_pending: list[tuple[float, float]] = []
        self._last_cad: float | None = None
        self.out_of_order = 0
        # recent outputs, for 10-s control samples
        self.hr_hist: deque[tuple[float, float]] = deque()
        self.er_hist: deque[tuple[float, float]] = deque()
        self.resp_hist: deque[tuple[float, float]] = deque()
        self.last_acc_t: float | None = None
        self.last_rr_t: float | None = None

    # -- input -------------------------------------------------------------------------

    def add(self, samples: Iterable[Sample], offset: float = 0.0) -> None:
        """Take records stamped on a device clock; ``offset`` (s) maps them to session
        time (``t + offset``)."""
        beats: list[float] = []
        for s in samples:
            t = s.t + offset
            if isinstance(s, RrSample):
                if self._last_beat is not None and t <= self._last_beat:
                    self.out_of_order += 1
                    continue
                self._last_beat = t
                self.last_rr_t = t
                bpm = 60.0 / s.rr_s
                if not HR_VALID_RANGE[0] <= bpm <= HR_VALID_RANGE[1]:
                    self._implausible.append((t, bpm))
                beats.append(t)
            elif isinstance(s, AccSample):
                if self._acc_last is not None and t <= self._acc_last:
                    self.out_of_order += 1
                    continue
                if self._acc_last is not None and t - self._acc_last > self.acc_gap_s:
                    self._er_pending.extend(self._flush_acc())
                    self._er.reset()
                    self._acc_t_start = None
                if self._acc_t_start is None:
                    self._acc_t_start = t
                    self._acc_n = 0
                self._acc_last = t
                self.last_acc_t = t
                self._acc_buf.append((s.ax, s.ay, s.az))
            elif isinstance(s, RespSample):
                if self._resp_last is not None and t <= self._resp_last:
                    self.out_of_order += 1
                    continue
                if self._resp_t_start is None:
                    self._resp_t_start = t
                self._resp_last = t
                self._resp_buf.append(s.value)
            elif isinstance(s, HrSample):
                sec = math.ceil(t)
                if sec < self._direct_next:
                    self.out_of_order += 1
                    continue
                self._direct_hr[sec] = s.bpm
                if s.bpm > 0 and not HR_VALID_RANGE[0] <= s.bpm <= HR_VALID_RANGE[1]:
                    self._implausible.append((t, s.bpm))
            elif isinstance(s, CadenceSample):
                if self._last_cad is not None and t <= self._last_cad:
                    self.out_of_order += 1
                    continue
                self._last_cad = t
                self._cadence.append((t, s.hz))
        if beats:
            self._hr_stream.push_beats(beats)

    def _flush_acc(self) -> list[tuple[float, float]]:
        if not self._acc_buf or self._acc_t_start is None:
            return []
        arr = np.asarray(self._acc_buf, dtype=np.float64)
        self._acc_buf = []
        start = self._acc_t_start
        out = []
        for est in self._er.push(arr):
            out.append((start + est.t, est.er_hz if est.locked else 0.0))
        return out

    # -- output ------------------------------------------------------------------------

    def advance(self, now: float) -> PipelineOutput:
        """Run the estimators on what arrived and return what is new at session time ``now``."""
        out = PipelineOutput()
        # HR: from beats when a belt sends R-R, else the direct values
        if self._last_beat is not None:
            t, hr = self._hr_stream.advance(now - self.hr_latency_s)
            out.hr = list(zip(t.tolist(), hr.tolist(), strict=True))
            self._direct_hr.clear()
        else:
            limit = math.floor(now - self.hr_latency_s)
            while self._direct_next <= limit:
                k = self._direct_next
                v = self._direct_hr.pop(k, math.nan)
                # 0 bpm is a sensor's "no contact": missing
                out.hr.append((float(k), v if v > 0 else math.nan))
                self._direct_next += 1
        out.implausible, self._implausible = self._implausible, []
        out.er, self._er_pending = self._er_pending, []
        out.er += self._flush_acc()
        out.er += self._cadence
        self._cadence = []
        if self._resp_buf and self._resp_t_start is not None:
            arr = np.asarray(self._resp_buf, dtype=np.float64)
            self._resp_buf = []
            start = self._resp_t_start
            for est in self._resp.push(arr):
                if est.valid:
                    out.resp.append((start + est.t, est.breaths_per_min))
        for hist, new in (
            (self.hr_hist, out.hr),
            (self.er_hist, out.er),
            (self.resp_hist, out.resp),
        ):
            hist.extend(new)
            while hist and hist[0][0] < now - _HISTORY_S:
                hist.popleft()
        return out

    @property
    def last_er_input_t(self) -> float | None:
        """Session time of the latest accelerometer or cadence record (None if none)."""
        times = [x for x in (self.last_acc_t, self._last_cad) if x is not None]
        return max(times) if times else None

    # -- control samples ---------------------------------------------------------------

    @staticmethod
    def _window_mean(hist: Iterable[tuple[float, float]], t0: float, t1: float) -> float:
        vals = [v for t, v in hist if t0 < t <= t1 and math.isfinite(v)]
        return float(np.mean(vals)) if vals else math.nan

    def hr_mean(self, t_end: float, window_s: float = 10.0, min_fraction: float = 0.5) -> float:
        """Mean 1-Hz HR over ``(t_end - window_s, t_end]``; NaN when fewer than
        ``min_fraction`` of the samples are present (the thesis's 10-s control sample)."""
        vals = [v for t, v in self.hr_hist if t_end - window_s < t <= t_end and math.isfinite(v)]
        if len(vals) < min_fraction * window_s:
            return math.nan
        return float(np.mean(vals))

    def er_mean(self, t_end: float, window_s: float = 10.0) -> float:
        """Mean ER estimate over the window (0 when no rhythm locked); NaN when no
        accelerometer or cadence record came in it (ER unknown)."""
        return self._window_mean(self.er_hist, t_end - window_s, t_end)

    def resp_last(self) -> float:
        """The latest valid respiratory rate, breaths/min (NaN if none yet)."""
        return self.resp_hist[-1][1] if self.resp_hist else math.nan
