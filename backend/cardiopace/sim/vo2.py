"""The VO2 virtual subject, the two humans and the thesis's VO2 protocol.

Virtual subject (:class:`Vo2Subject`, a :class:`~cardiopace.sim.subjects.Plant`):

- **HR** from a cohort ARX subject of :func:`cardiopace.sim.cohort.sample_cohort` (the
  thesis's parameter statistics, accepted for the exercise's band), driven by the cadence
  actually performed; measured with Gaussian noise of SD 1 bpm.
- **RespR**: first order in the cadence, ``tau dR/dt = RespR_rest + g ER - RespR``.
  RespR_rest ~ N(13, 2) breaths/min clipped to [9, 18]; gain ``g`` = 13 breaths/min per Hz
  for cycling (12 -> 25 breaths/min at 60 pedals/min, the ventilation of moderate
  ergometer work) and 26 for rowing (a stroke takes twice as long: at 30 strokes/min it is
  again +13, near one breath per stroke, as rowers entrain breathing to the stroke), times
  a lognormal individual factor (SD 15 %); ``tau`` ~ U(30, 60) s, the time constant of
  the ventilatory response to moderate exercise. Measured with SD 1 breath/min (a belt's
  breath count over 10 s).
- **True VO2**: the exercise's Hammerstein preset on the subject's TRUE inputs (mean
  cadence over the 10-s period, true RespR and HR at its end, the subject's true rest
  values and HRmax = 220 - age), ``VO2 = VO2rest + VO2max (Δ%VO2 + o) + n``: ``o`` an
  individual offset ~ N(0, 0.03) (a constant fraction of VO2max: what no estimator
  without a gas analyser knows), ``n`` white noise of SD 0.5 ml/min/kg (a 10-s average of
  breath-by-breath data). The estimator in the loop sees only measured HR, RespR and
  ER_est and the baseline from the measured rest phase, so VO2_est differs from true VO2.
  (The rowing preset gives a negative Δ%VO2 at rest; rest is not scored.)
- Subject data: male (as the thesis's six), age ~ U(20, 40) years, mass ~ N(75, 8) kg,
  height ~ N(177, 6) cm.

Humans:

- :class:`SbfHuman` for SBF: sees the SBF word (via the HAS cue of ``(ER_T, ER_est)``),
  and per word changes the cadence they aim at by one step: 3 pedal revolutions/min
  (cycling; about 5 % of a 60-/min cadence, the smallest change a rider makes on purpose
  and notices) or 2 strokes/min (rowing; the coach's "up two"); they start at a
  self-selected cadence (60 /min cycling, the thesis's middle intensity and a common
  self-selected ergometer cadence; 24 /min rowing, a steady-state rowing rate) and keep it
  on *maintain*. The aimed cadence goes through the same reaction delay, lag and cadence
  wander as :class:`~cardiopace.sim.human.HumanActuation` (2 s / 8 s / 3 % cycling;
  4 s / 15 s / 5 % rowing).
- For model-based control, :class:`~cardiopace.sim.human.HumanActuation` following ER_T.

Protocol (:data:`~cardiopace.science.vo2_control.THESIS_VO2_PROFILE`): 5 min rest, 10 min at
20 ml/min/kg, 10 min at 10 ml/min/kg, Ts = 10 s, rate limit 0.1 Hz per tick (the safety
supervisor's default).

Metrics, as Table "Steady state error and transient time" (``table11a``): RMSE1 (high)
and RMSE2 (low) of VO2_est against the target in the *steady state*, defined as the second
half of each phase (its last 5 min: later than every TS and T_HL of the table, 90-280 s);
TS, the time from the start of the high phase until VO2_est enters the ±5 % band of the
target (the SBF rule's band) and stays in it for 60 s (6 ticks); T_HL the same after the
high-to-low switch; the same RMSEs for the true VO2. A time never reached is ``inf``.
The benchmark over seeded subjects is :mod:`cardiopace.bench.vo2`.

References
----------
Thesis, section "Real-time Implementation of Estimation based Self Biofeedback Control of
VO2", Table ``table11a``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cardiopace.science._checks import finite_or_none
from cardiopace.science.cues import Cue, has_cue
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hammerstein import HammersteinModel
from cardiopace.science.physiology import hr_max, vo2_max, vo2_rest
from cardiopace.science.presets import TS, exercise_spec
from cardiopace.science.safety_types import MAX_STEP_HZ
from cardiopace.science.vo2 import (
    Vo2Baseline,
    Vo2Estimator,
    Vo2EstimatorState,
    vo2_baseline,
    vo2_estimator_init,
    vo2_estimator_step,
)
from cardiopace.science.vo2_control import (
    THESIS_VO2_PROFILE,
    SbfController,
    Vo2ControlContext,
    Vo2ModelController,
    Vo2Profile,
)
from cardiopace.science.vo2_presets import vo2_preset
from cardiopace.sim.cohort import ArxSubject, sample_cohort
from cardiopace.sim.human import HumanActuation
from cardiopace.sim.subjects import advance_periods

__all__ = [
    "PROTOCOLS",
    "REST_S",
    "SbfHuman",
    "Vo2Result",
    "Vo2Subject",
    "Vo2SubjectParams",
    "draw_vo2_subject",
    "run_vo2",
    "settle_time",
]

PROTOCOLS: tuple[str, ...] = ("vo2-sbf", "vo2-control")
REST_S = 300.0
"""Rest phase, s."""
_RESP_GAIN = {"cycling": 13.0, "rowing": 26.0}
_SELF_SELECTED = {"cycling": 60.0 / 60.0, "rowing": 24.0 / 60.0}
_SBF_STEP = {"cycling": 3.0 / 60.0, "rowing": 2.0 / 60.0}
_SETTLE_BAND = 0.05
_SETTLE_HOLD_S = 60.0


@dataclass(frozen=True, slots=True)
class Vo2SubjectParams:
    """One virtual subject's data (see the module docstring for the distributions)."""

    age: float
    mass_kg: float
    height_cm: float
    resp_rest: float
    resp_gain: float
    resp_tau_s: float
    offset_frac: float
    sex: str = "male"
    vo2_noise_sd: float = 0.5
    hr_noise_sd: float = 1.0
    resp_noise_sd: float = 1.0


def draw_vo2_subject(exercise: str, seed: int) -> tuple[Vo2SubjectParams, ArxSubject]:
    """The subject of ``seed`` for ``exercise``: its data and its HR subject."""
    if exercise not in _RESP_GAIN:
        raise InvalidInputError(f"exercise must be cycling or rowing, got {exercise!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InvalidInputError(f"seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng([seed, 7106])
    params = Vo2SubjectParams(
        age=float(rng.uniform(20.0, 40.0)),
        mass_kg=float(np.clip(rng.normal(75.0, 8.0), 55.0, 100.0)),
        height_cm=float(np.clip(rng.normal(177.0, 6.0), 160.0, 195.0)),
        resp_rest=float(np.clip(rng.normal(13.0, 2.0), 9.0, 18.0)),
        resp_gain=_RESP_GAIN[exercise] * float(rng.lognormal(0.0, 0.15)),
        resp_tau_s=float(rng.uniform(30.0, 60.0)),
        offset_frac=float(rng.normal(0.0, 0.03)),
    )
    hr_subject = sample_cohort(1, seed=seed, exercise=exercise)[0]
    return params, hr_subject


@dataclass(slots=True)
class Vo2Subject:
    """The VO2 virtual subject (a Plant): ``step(er_hz, dt)`` returns the measured HR.

    After a step, ``true_hr``, ``true_resp``, ``true_vo2`` (at the last 10-s boundary) and
    ``resp_meas`` (measured now) are available.
    """

    hr_subject: ArxSubject
    params: Vo2SubjectParams
    model: HammersteinModel
    seed: int = 0
    ts: float = TS
    true_resp: float = 0.0
    true_vo2: float = 0.0
    resp_meas: float = 0.0
    t: float = 0.0
    _rng: np.random.Generator = field(init=False, repr=False)
    _true_base: Vo2Baseline = field(init=False, repr=False)
    _state: Vo2EstimatorState = field(init=False, repr=False)
    _acc_er: float = 0.0
    _acc_dt: float = 0.0

    def __post_init__(self) -> None:
        p = self.params
        self._true_base = Vo2Baseline(
            hr_rest=self.hr_subject.hr_rest,
            resp_rest=p.resp_rest,
            hr_max=hr_max(p.age),
            vo2_rest=vo2_rest(p.sex, p.age, p.mass_kg, p.height_cm),
            vo2_max=vo2_max(p.age, self.hr_subject.hr_rest),
        )
        self.reset(self.seed)

    @property
    def hr_rest(self) -> float:
        return self.hr_subject.hr_rest

    @property
    def true_hr(self) -> float:
        return self.hr_subject.true_hr

    @property
    def true_baseline(self) -> Vo2Baseline:
        """The subject's true rest values, HRmax, VO2rest and VO2max."""
        return self._true_base

    def reset(self, seed: int | None = None) -> float:
        self._rng = np.random.default_rng([self.seed if seed is None else seed, 4711])
        self.hr_subject.reset()
        self.t = 0.0
        self._acc_er = 0.0
        self._acc_dt = 0.0
        self.true_resp = self.params.resp_rest
        self._state = vo2_estimator_init(self.model, self._true_base)
        self.true_vo2 = self._vo2_from(self._true_base.vo2_rest)
        self.resp_meas = self._measure_resp()
        return self._measure_hr()

    def _vo2_from(self, vo2_model: float) -> float:
        b = self._true_base
        noise = float(self._rng.normal(0.0, self.params.vo2_noise_sd))
        return vo2_model + b.vo2_max * self.params.offset_frac + noise

    def _measure_hr(self) -> float:
        return self.true_hr + float(self._rng.normal(0.0, self.params.hr_noise_sd))

    def _measure_resp(self) -> float:
        noise = float(self._rng.normal(0.0, self.params.resp_noise_sd))
        return max(0.0, self.true_resp + noise)

    def _advance(self, er_mean: float) -> None:
        self._state, v = vo2_estimator_step(
            self.model,
            self._true_base,
            self._state,
            hr=self.true_hr,
            er_hz=er_mean,
            resp=self.true_resp,
        )
        self.true_vo2 = self._vo2_from(v)

    def step(self, er_hz: float, dt: float) -> float:
        """Perform ``er_hz`` (Hz) for ``dt`` s; returns the measured HR (bpm)."""
        if not (math.isfinite(dt) and dt > 0):
            raise InvalidInputError(f"dt must be > 0 s, got {dt}")
        p = self.params
        a = math.exp(-dt / p.resp_tau_s)
        self.true_resp = a * self.true_resp + (1.0 - a) * (p.resp_rest + p.resp_gain * er_hz)
        self.hr_subject.step(er_hz, dt)
        self.t, self._acc_er, self._acc_dt = advance_periods(
            er_hz, dt, self.ts, self.t, self._acc_er, self._acc_dt, self._advance
        )
        self.resp_meas = self._measure_resp()
        return self._measure_hr()


@dataclass(slots=True)
class SbfHuman:
    """A subject who reacts to the SBF word by steps of the cadence they aim at.

    ``step(cue, dt)``: SPEED_UP raises the aimed cadence by ``step_hz``, SLOW_DOWN lowers
    it, MAINTAIN keeps it (within the band); the aimed cadence is then performed through
    ``actuation`` (reaction delay, lag, wander, estimator error). ``start()`` sets the
    self-selected cadence at the start of exercise. See the module docstring.
    """

    actuation: HumanActuation
    band: tuple[float, float]
    step_hz: float
    start_hz: float
    aim_hz: float = 0.0

    def start(self) -> None:
        self.aim_hz = min(max(self.start_hz, self.band[0]), self.band[1])

    def step(self, cue: Cue, dt: float) -> float:
        lo, hi = self.band
        if cue is Cue.SPEED_UP:
            self.aim_hz = min(hi, self.aim_hz + self.step_hz)
        elif cue is Cue.SLOW_DOWN:
            self.aim_hz = max(lo, self.aim_hz - self.step_hz)
        return self.actuation.step(self.aim_hz, dt)


def settle_time(
    t: NDArray[np.float64],
    y: NDArray[np.float64],
    target: float,
    *,
    band: float = _SETTLE_BAND,
    hold_s: float = _SETTLE_HOLD_S,
) -> float:
    """First time ``t[k]`` from which ``y`` stays within ``±band·target`` for ``hold_s``.

    ``t`` are the sample times from the phase start (s), equally spaced; ``inf`` if never.
    """
    if t.size < 2:
        return math.inf
    dt = float(t[1] - t[0])
    need = max(1, round(hold_s / dt))
    inside = np.abs(y - target) <= band * target
    run = 0
    for k in range(inside.size):
        run = run + 1 if inside[k] else 0
        if run >= need:
            return float(t[k - need + 1])
    return math.inf


def _rmse(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2))) if a.size else math.nan


@dataclass(frozen=True, slots=True)
class Vo2Result:
    """Series and metrics of one VO2 run.

    Series (one per tick, ``t`` s since the end of rest; values observed at ``t + ts``):
    ``vo2_target`` (at ``t``), ``vo2_est``, ``vo2_true``, ``er_target``, ``er_true``,
    ``er_est``, ``hr``, ``resp``, ``cue``.
    """

    protocol: str
    exercise: str
    seed: int
    t: NDArray[np.float64]
    vo2_target: NDArray[np.float64]
    vo2_est: NDArray[np.float64]
    vo2_true: NDArray[np.float64]
    er_target: NDArray[np.float64]
    er_true: NDArray[np.float64]
    er_est: NDArray[np.float64]
    hr: NDArray[np.float64]
    resp: NDArray[np.float64]
    cue: tuple[str, ...]
    baseline: Vo2Baseline
    rmse_high: float
    rmse_low: float
    rmse_true_high: float
    rmse_true_low: float
    ts_s: float
    thl_s: float
    er_min_hz: float
    er_max_hz: float
    wall_s: float

    def summary(self) -> dict[str, Any]:
        """The metrics as a JSON-ready dict (NaN and inf as None)."""
        f = finite_or_none
        return {
            "protocol": self.protocol,
            "exercise": self.exercise,
            "seed": self.seed,
            "rmse_high": f(self.rmse_high),
            "rmse_low": f(self.rmse_low),
            "rmse_true_high": f(self.rmse_true_high),
            "rmse_true_low": f(self.rmse_true_low),
            "ts_s": f(self.ts_s),
            "thl_s": f(self.thl_s),
            "er_min_hz": f(self.er_min_hz),
            "er_max_hz": f(self.er_max_hz),
            "hr_rest": self.baseline.hr_rest,
            "resp_rest": self.baseline.resp_rest,
            "vo2_rest": self.baseline.vo2_rest,
            "vo2_max": self.baseline.vo2_max,
            "wall_s": self.wall_s,
        }


def _rest_phase(
    actuation: HumanActuation, subject: Vo2Subject, rest_s: float, ts: float, seed: int
) -> tuple[float, Vo2Baseline]:
    """Reset the subject, run the rest phase at ER = 0; the last HR and the measured baseline."""
    params = subject.params
    hr = actuation.reset(seed)
    rest_hr, rest_resp = [], []
    for _ in range(round(rest_s / ts)):
        hr = actuation.step(0.0, ts)
        rest_hr.append(hr)
        rest_resp.append(subject.resp_meas)
    baseline = vo2_baseline(
        age=params.age,
        sex=params.sex,
        mass_kg=params.mass_kg,
        height_cm=params.height_cm,
        hr_rest=float(np.mean(rest_hr)),
        resp_rest=float(np.mean(rest_resp)),
    )
    return hr, baseline


@dataclass(slots=True)
class _Loop:
    """One VO2 run's parts: the subject, its human, the estimator and the controller."""

    subject: Vo2Subject
    actuation: HumanActuation
    estimator: Vo2Estimator
    controller: SbfController | Vo2ModelController
    sbf_human: SbfHuman | None


def _control_phase(
    loop: _Loop, hr: float, profile: Vo2Profile, ts: float
) -> tuple[NDArray[np.float64], dict[str, NDArray[np.float64]], list[str]]:
    """Run the controlled phases tick by tick; the tick times, the series and the cues."""
    actuation, subject, estimator, controller = (
        loop.actuation,
        loop.subject,
        loop.estimator,
        loop.controller,
    )
    n = round(profile.duration_s / ts)
    t = np.arange(n, dtype=np.float64) * ts
    cols = ("target", "est", "true", "er_t", "er_a", "er_e", "hr", "resp")
    out = {c: np.full(n, np.nan) for c in cols}
    cues: list[str] = []
    er_est = actuation.er_est
    vo2_est = estimator.update(hr=hr, er_hz=er_est, resp=subject.resp_meas)
    cue: Cue | None = None
    for k in range(n):
        tk = float(t[k])
        u = controller.update(vo2_est, er_est, tk, inputs=estimator.last_inputs)
        if loop.sbf_human is not None:
            cue = has_cue(u, er_est, cue) if k > 0 else Cue.MAINTAIN
            hr = loop.sbf_human.step(cue, ts)
        else:
            cue = has_cue(u, er_est, cue)
            hr = actuation.step(u, ts)
        er_est = actuation.er_est
        vo2_est = estimator.update(hr=hr, er_hz=er_est, resp=subject.resp_meas)
        out["target"][k] = profile.target(tk)
        out["est"][k] = vo2_est
        out["true"][k] = subject.true_vo2
        out["er_t"][k] = u
        out["er_a"][k] = actuation.er_true
        out["er_e"][k] = er_est
        out["hr"][k] = hr
        out["resp"][k] = subject.resp_meas
        cues.append(cue.value)
    return t, out, cues


def _phase_metrics(
    profile: Vo2Profile, t: NDArray[np.float64], out: dict[str, NDArray[np.float64]], ts: float
) -> list[tuple[float, float, float]]:
    """RMSE of VO2_est and of true VO2 in each scored phase's steady state, and its TS."""
    starts = profile.starts()
    phases = profile.phases
    metrics: list[tuple[float, float, float]] = []
    for i in range(min(2, len(phases))):
        a, dur = starts[i], phases[i].duration_s
        in_phase = (t >= a) & (t < a + dur)
        steady = (t >= a + dur / 2.0) & (t < a + dur)
        tgt = phases[i].vo2_target
        rm = _rmse(out["est"][steady], out["target"][steady])
        rt = _rmse(out["true"][steady], out["target"][steady])
        # a sample at index k is observed at t + ts: time since the phase start
        st = settle_time(t[in_phase] - a + ts, out["est"][in_phase], tgt)
        metrics.append((rm, rt, st))
    while len(metrics) < 2:
        metrics.append((math.nan, math.nan, math.nan))
    return metrics


def run_vo2(
    protocol: str,
    exercise: str,
    seed: int = 0,
    *,
    profile: Vo2Profile = THESIS_VO2_PROFILE,
    rest_s: float = REST_S,
    ts: float = TS,
    max_step_hz: float = MAX_STEP_HZ,
) -> Vo2Result:
    """Run one VO2 protocol on the virtual subject of ``seed``.

    Parameters
    ----------
    protocol : {'vo2-sbf', 'vo2-control'}
    exercise : {'cycling', 'rowing'}
    seed : int
        Selects the subject (:func:`draw_vo2_subject`) and every noise sequence.
    profile : Vo2Profile
        Targets after the rest phase (scored phases: the first two).
    rest_s, ts : float, s
    max_step_hz : float, Hz

    Returns
    -------
    Vo2Result
    """
    if protocol not in PROTOCOLS:
        raise InvalidInputError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    start = time.perf_counter()
    params, hr_subject = draw_vo2_subject(exercise, seed)
    model = vo2_preset(exercise)
    band = exercise_spec(exercise).band
    subject = Vo2Subject(hr_subject, params, model, seed=seed, ts=ts)
    actuation = HumanActuation.for_exercise(subject, exercise, seed=seed)
    hr, baseline = _rest_phase(actuation, subject, rest_s, ts, seed)
    estimator = Vo2Estimator(model, baseline)
    ctx = Vo2ControlContext(band, baseline, model, profile.target, ts, max_step_hz)
    controller: SbfController | Vo2ModelController
    sbf_human = None
    if protocol == "vo2-sbf":
        controller = SbfController()
        sbf_human = SbfHuman(actuation, band, _SBF_STEP[exercise], _SELF_SELECTED[exercise])
        sbf_human.start()
    else:
        controller = Vo2ModelController()
    controller.reset(ctx)
    loop = _Loop(subject, actuation, estimator, controller, sbf_human)
    t, out, cues = _control_phase(loop, hr, profile, ts)
    metrics = _phase_metrics(profile, t, out, ts)
    return Vo2Result(
        protocol=protocol,
        exercise=exercise,
        seed=seed,
        t=t,
        vo2_target=out["target"],
        vo2_est=out["est"],
        vo2_true=out["true"],
        er_target=out["er_t"],
        er_true=out["er_a"],
        er_est=out["er_e"],
        hr=out["hr"],
        resp=out["resp"],
        cue=tuple(cues),
        baseline=baseline,
        rmse_high=metrics[0][0],
        rmse_low=metrics[1][0],
        rmse_true_high=metrics[0][1],
        rmse_true_low=metrics[1][1],
        ts_s=metrics[0][2],
        thl_s=metrics[1][2],
        er_min_hz=float(np.min(out["er_t"])),
        er_max_hz=float(np.max(out["er_t"])),
        wall_s=time.perf_counter() - start,
    )
