"""From raw device records to the signals the control tick needs.

:class:`SignalPipeline` holds the science core's streaming estimators for one session and
feeds them records already mapped to session time:

- R-R intervals → :class:`~cardiopace.science.heart_rate.HeartRateStream` (beat rejection,
  1-Hz HR with the 2-s moving average). A beat whose instantaneous rate is outside the
  plausible range (30-230 bpm) is also reported as such to the safety rules, so that a
  belt that reports 250 bpm raises ``hr_implausible`` rather than looking like a silence.
  Each beat keeps the belt's own interval (``rr_s``), so a record lost on the way leaves a
  gap, not one long interval read as half the heart rate.
  Devices that send HR values only (CSAFE ergometers, some gateways) give the 1-Hz HR
  directly, the last value of each second. A value outside the plausible range is
  reported to the safety rules (``hr_implausible``) and counted in
  :attr:`SignalPipeline.implausible_hr`, and its second is missing in the 1-Hz HR (NaN):
  a belt glitching to 20 bpm must not pull the control tick's 10-s mean down, nor count
  as one of the samples that make the mean valid. The runtime stores the value as it came.
- 3-axis accelerometer → :class:`~cardiopace.science.exercise_rate.ErEstimator`; a gap of
  more than ``acc_gap_s`` restarts the estimator, since it assumes a regular 50 Hz series
  and stamps its outputs by sample count; so do records more than 2 s behind (lost
  records) or ahead of that count (else the ER would be stamped late, and read as none).
  Ergometer cadence records are taken as ER estimates as they are.
- respiratory belt → :class:`~cardiopace.science.respiration.RespRateEstimator`; a gap of
  more than 1 s, or a count 2 s off the records' times, restarts it (it too assumes a
  regular series), and a rate older than 25 s
  (2.5 of its 10-s updates) is no rate (:meth:`SignalPipeline.resp_last`).

Records that go back in time on their stream (a repeated time stamp included) are dropped
from processing and counted in :attr:`SignalPipeline.out_of_order`; belt values beyond what
the respiration estimator takes (``|v| > 1e100``) are dropped and counted in
:attr:`SignalPipeline.out_of_range`. :meth:`SignalPipeline.add` says which records it
dropped, and why, so that the runtime neither stores them as good values nor drops them
silently.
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

__all__ = ["OUT_OF_ORDER", "OUT_OF_RANGE", "PipelineOutput", "SignalPipeline"]

_HISTORY_S = 120.0
_RESP_MAX_ABS = 1e100  # RespRateEstimator.push refuses larger belt values
_RESP_GAP_S = 1.0  # a longer gap between belt records restarts the estimator
_DRIFT_S = 2.0  # an estimator's sample count this far off the records' times restarts it
_RESP_MAX_AGE_S = 25.0  # an estimate older than this is no respiratory rate (10-s updates)

OUT_OF_ORDER = "out-of-order"
OUT_OF_RANGE = "out-of-range"


def _plausible(bpm: float) -> bool:
    return HR_VALID_RANGE[0] <= bpm <= HR_VALID_RANGE[1]  # False for NaN


@dataclass(slots=True)
class PipelineOutput:
    """What one :meth:`SignalPipeline.advance` produced.

    Attributes
    ----------
    hr : list of (t, bpm)
        New 1-Hz HR samples (NaN where missing or implausible).
    implausible : list of (t, bpm)
        Beats whose instantaneous rate is outside the plausible range.
    er : list of (t, Hz)
        New ER estimates (0 when not locked): those of the accelerometer, then the
        ergometer's cadence records.
    resp : list of (t, breaths/min)
        New valid respiratory-rate estimates.
    cadence : int
        How many of ``er``, at its end, are cadence records taken as they came (the
        runtime stores those when they arrive).
    """

    hr: list[tuple[float, float]] = field(default_factory=list)
    implausible: list[tuple[float, float]] = field(default_factory=list)
    er: list[tuple[float, float]] = field(default_factory=list)
    resp: list[tuple[float, float]] = field(default_factory=list)
    cadence: int = 0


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
        self._resp_pending: list[tuple[float, float]] = []
        self._resp_t_start: float | None = None
        self._resp_last: float | None = None
        self._resp_n = 0
        self._last_beat: float | None = None
        self._direct_hr: dict[int, float] = {}
        self._direct_next: int = math.floor(t0) + 1
        self._direct_last: float | None = None
        self.late_hr = 0
        """Direct HR records taken after their second's 1-Hz HR was emitted (stored only)."""
        self._implausible: list[tuple[float, float]] = []
        self._cadence: list[tuple[float, float]] = []
        self._er_pending: list[tuple[float, float]] = []
        self._last_cad: float | None = None
        self.out_of_order = 0
        self.out_of_range = 0
        self.implausible_hr = 0
        self.estimator_errors = 0
        # recent outputs, for 10-s control samples
        self.hr_hist: deque[tuple[float, float]] = deque()
        self.er_hist: deque[tuple[float, float]] = deque()
        self.resp_hist: deque[tuple[float, float]] = deque()
        self.last_acc_t: float | None = None
        self.last_rr_t: float | None = None

    # -- input -------------------------------------------------------------------------

    def add(self, samples: Iterable[Sample], offset: float = 0.0) -> list[str | None]:
        """Take records stamped on a device clock; ``offset`` (s) maps them to session
        time (``t + offset``).

        Returns
        -------
        list of str or None
            Per record, None if it was taken, else why it was dropped:
            :data:`OUT_OF_ORDER` (not after the stream's previous record) or
            :data:`OUT_OF_RANGE` (a belt value the estimator cannot take).
        """
        beats: list[tuple[float, float]] = []
        verdicts: list[str | None] = []
        for s in samples:
            verdicts.append(self._add_one(s, s.t + offset, beats))
        if beats:
            # each beat with the belt's own R-R interval: a record lost on the way must not
            # join two intervals into one (half the heart rate)
            times, rrs = zip(*beats, strict=True)
            self._hr_stream.push_timed_rr(times, rrs)
        return verdicts

    def _add_one(self, s: Sample, t: float, beats: list[tuple[float, float]]) -> str | None:
        if isinstance(s, RrSample):
            if self._last_beat is not None and t <= self._last_beat:
                self.out_of_order += 1
                return OUT_OF_ORDER
            self._last_beat = t
            self.last_rr_t = t
            bpm = 60.0 / s.rr_s
            if not HR_VALID_RANGE[0] <= bpm <= HR_VALID_RANGE[1]:
                self._implausible.append((t, bpm))
            beats.append((t, s.rr_s))
        elif isinstance(s, AccSample):
            if self._acc_last is not None and t <= self._acc_last:
                self.out_of_order += 1
                return OUT_OF_ORDER
            # the estimator stamps its outputs by sample count: a gap, or lost samples
            # that put the count behind the clock, restart it (else its ER would lag)
            lag = 0.0
            if self._acc_t_start is not None:
                lag = t - (self._acc_t_start + self._acc_n / self.acc_fs)
            if self._acc_last is not None and (
                t - self._acc_last > self.acc_gap_s or abs(lag) > _DRIFT_S
            ):
                self._er_pending.extend(self._flush_acc())
                self._er.reset()
                self._acc_t_start = None
            if self._acc_t_start is None:
                self._acc_t_start = t
                self._acc_n = 0
            self._acc_last = t
            self.last_acc_t = t
            self._acc_n += 1
            self._acc_buf.append((s.ax, s.ay, s.az))
        elif isinstance(s, RespSample):
            if self._resp_last is not None and t <= self._resp_last:
                self.out_of_order += 1
                return OUT_OF_ORDER
            if abs(s.value) > _RESP_MAX_ABS:
                self.out_of_range += 1
                return OUT_OF_RANGE
            lag = 0.0
            if self._resp_t_start is not None:
                lag = t - (self._resp_t_start + self._resp_n / self.resp_fs)
            if self._resp_last is not None and (
                t - self._resp_last > _RESP_GAP_S or abs(lag) > _DRIFT_S
            ):
                # the estimator assumes a regular series: after a gap its times would lag
                self._resp_pending.extend(self._flush_resp())
                self._resp = RespRateEstimator(fs=self.resp_fs)
                self._resp_t_start = None
            if self._resp_t_start is None:
                self._resp_t_start = t
                self._resp_n = 0
            self._resp_n += 1
            self._resp_last = t
            self._resp_buf.append(s.value)
        elif isinstance(s, HrSample):
            if self._direct_last is not None and t <= self._direct_last:
                self.out_of_order += 1
                return OUT_OF_ORDER
            self._direct_last = t
            sec = math.ceil(t)
            if sec >= self._direct_next:
                self._direct_hr[sec] = s.bpm
            else:
                # in order, but after its second's 1-Hz HR went out (missing): a device
                # that buffered it across a lost connection. Taken (so stored), counted,
                # too late for the estimate
                self.late_hr += 1
            if s.bpm > 0 and not _plausible(s.bpm):
                self.implausible_hr += 1
                self._implausible.append((t, s.bpm))
        elif isinstance(s, CadenceSample):
            if self._last_cad is not None and t <= self._last_cad:
                self.out_of_order += 1
                return OUT_OF_ORDER
            self._last_cad = t
            self._cadence.append((t, s.hz))
        return None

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

    def _flush_resp(self) -> list[tuple[float, float]]:
        if not self._resp_buf or self._resp_t_start is None:
            return []
        arr = np.asarray(self._resp_buf, dtype=np.float64)
        self._resp_buf = []
        start = self._resp_t_start
        try:
            ests = self._resp.push(arr)
        except ValueError:  # never lose the HR and ER of this call to the belt
            self.estimator_errors += 1
            self._resp = RespRateEstimator(fs=self.resp_fs)
            self._resp_t_start = None
            return []
        return [(start + e.t, e.breaths_per_min) for e in ests if e.valid]

    # -- output ------------------------------------------------------------------------

    def advance(self, now: float) -> PipelineOutput:
        """Run the estimators on what arrived and return what is new at session time ``now``."""
        out = PipelineOutput()
        # HR: from beats when a belt sends R-R, else the direct values
        if self._last_beat is not None:
            t, hr = self._hr_stream.advance(now - self.hr_latency_s)
            out.hr = [
                (tt, v if _plausible(v) else math.nan)
                for tt, v in zip(t.tolist(), hr.tolist(), strict=True)
            ]
            self._direct_hr.clear()
        else:
            limit = math.floor(now - self.hr_latency_s)
            while self._direct_next <= limit:
                k = self._direct_next
                v = self._direct_hr.pop(k, math.nan)
                # 0 bpm is a sensor's "no contact", an implausible value is reported apart
                # (out.implausible): both are missing here
                out.hr.append((float(k), v if _plausible(v) else math.nan))
                self._direct_next += 1
        out.implausible, self._implausible = self._implausible, []
        out.er, self._er_pending = self._er_pending, []
        out.er += self._flush_acc()
        out.er += self._cadence
        out.cadence = len(self._cadence)
        self._cadence = []
        out.resp, self._resp_pending = self._resp_pending, []
        out.resp += self._flush_resp()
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
        ``min_fraction`` of the samples are present (the thesis's 10-s control sample).
        Implausible seconds are missing (see the module docstring)."""
        vals = [v for t, v in self.hr_hist if t_end - window_s < t <= t_end and math.isfinite(v)]
        if len(vals) < min_fraction * window_s:
            return math.nan
        return float(np.mean(vals))

    def er_mean(self, t_end: float, window_s: float = 10.0) -> float:
        """Mean ER estimate over the window (0 when no rhythm locked); NaN when no
        accelerometer or cadence record came in it (ER unknown)."""
        return self._window_mean(self.er_hist, t_end - window_s, t_end)

    def resp_last(self, t_now: float | None = None, max_age_s: float = _RESP_MAX_AGE_S) -> float:
        """The latest valid respiratory rate, breaths/min (NaN if none yet, or, given
        ``t_now``, if it is older than ``max_age_s``: a belt that stopped has no rate)."""
        if not self.resp_hist:
            return math.nan
        t, v = self.resp_hist[-1]
        if t_now is not None and t_now - t > max_age_s:
            return math.nan
        return v
