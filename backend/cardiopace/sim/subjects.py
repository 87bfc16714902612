"""Virtual subjects: the ``Plant`` protocol and the thesis's switch models.

A plant takes the exercise rate the subject actually performs and returns the heart rate.
The switch model of the thesis (section "Simulation Study") is an ARX(2,2,1) model of ΔHR
whose parameters switch between the three intensity rows of Table "2nd-order LTI model"
according to the most recently applied ER (``docs/thesis.md``): row 1 if ER <= lo,
row 2 if lo < ER <= hi, row 3 if ER > hi. It runs at Ts = 10 s; ``step`` accepts any
``dt`` and advances the discrete model once per whole sample time, applying the mean ER
over that sample (so a caller at 1 s resolution sees a zero-order-held HR).

The benchmark's measurement options (``docs/thesis.md``, "The switch-model benchmark"):
noise-free, or HR measured with a 1-bpm-amplitude sinusoid of period 120 s plus Gaussian
noise of SD 1 bpm (fixed seed). ``step`` returns the *measured* HR; ``true_hr`` is always
the noise-free one, on which RMSE is scored.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from cardiopace.science._checks import check_positive
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import TS, Exercise, exercise_spec, thesis_model

__all__ = [
    "MeasurementNoise",
    "Plant",
    "SampledHrPlant",
    "SwitchModelPlant",
    "advance_periods",
    "switch_model",
]


@runtime_checkable
class Plant(Protocol):
    """A virtual subject, as the closed-loop runner and ``--plant`` factories provide it.

    ``reset`` returns the initial HR (bpm); ``step(er_hz, dt)`` applies ER (Hz) for ``dt``
    seconds and returns the HR (bpm) at the end, as measured. A plant may also expose
    ``true_hr`` (the noise-free HR); where it does not, the measured HR is scored.
    """

    @property
    def hr_rest(self) -> float:
        """Resting HR of the subject, bpm."""
        ...

    def reset(self, seed: int | None = None) -> float: ...

    def step(self, er_hz: float, dt: float) -> float: ...


@dataclass(slots=True)
class MeasurementNoise:
    """The benchmark's HR measurement noise: a sinusoid plus Gaussian noise.

    Attributes
    ----------
    amplitude : float, bpm
    period_s : float, s
    sd : float, bpm
    seed : int
    """

    amplitude: float = 1.0
    period_s: float = 120.0
    sd: float = 1.0
    seed: int = 12345
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise sequence (from ``seed`` if given)."""
        self._rng = np.random.default_rng(self.seed if seed is None else seed)

    def sample(self, t: float) -> float:
        """Noise at time ``t`` (s)."""
        sin = self.amplitude * math.sin(2.0 * math.pi * t / self.period_s)
        return sin + float(self._rng.normal(0.0, self.sd))


class SampledHrPlant:
    """What the discrete-time virtual subjects share: a ΔHR model advanced once per sample
    time ``ts`` (:func:`advance_periods`), its noise-free HR, and the measured one.

    A subclass (a dataclass with the fields annotated here) implements ``_advance(er)``:
    one sample of its model with the ER applied over it, updating ``_y = [y[t], y[t-1]]``
    and ``_u = [u[t], u[t-1]]``.
    """

    if not TYPE_CHECKING:
        # no __dict__ under the subclasses' slots; hidden from mypy, which would take the
        # empty tuple for the slots of the attributes the methods below assign
        __slots__ = ()
    hr_rest: float
    noise: MeasurementNoise | None
    ts: float
    t: float
    _y: list[float]
    _u: list[float]
    _acc_er: float
    _acc_dt: float

    @property
    def true_hr(self) -> float:
        """Noise-free HR now, bpm."""
        return self.hr_rest + self._y[0]

    def _rest(self, seed: int | None) -> float:
        """Back to rest (ΔHR = 0, ER = 0, the noise restarted); the measured HR."""
        self.t = 0.0
        self._y = [0.0, 0.0]
        self._u = [0.0, 0.0]
        self._acc_er = 0.0
        self._acc_dt = 0.0
        if self.noise is not None:
            self.noise.reset(seed)
        return self._measure()

    def _measure(self) -> float:
        hr = self.true_hr
        return hr + self.noise.sample(self.t) if self.noise is not None else hr

    def _advance(self, er: float) -> None:
        raise NotImplementedError

    def step(self, er_hz: float, dt: float) -> float:
        """Apply ``er_hz`` (Hz, >= 0) for ``dt`` s (> 0); return the measured HR (bpm)."""
        self.t, self._acc_er, self._acc_dt = advance_periods(
            er_hz, dt, self.ts, self.t, self._acc_er, self._acc_dt, self._advance
        )
        return self._measure()


@dataclass(slots=True)
class SwitchModelPlant(SampledHrPlant):
    """The thesis's switch model of one subject and exercise.

    Parameters
    ----------
    theta_rows : array_like, shape (3, 4)
        ``[a1, a2, b1, b2]`` of the three intensity rows.
    switch_lo, switch_hi : float, Hz
        Row thresholds.
    hr_rest : float, bpm
        Resting HR (the benchmark uses 70).
    noise : MeasurementNoise or None
        Measurement noise; None for noise-free.
    ts : float, s
        Model sample time.
    """

    theta_rows: np.ndarray
    switch_lo: float
    switch_hi: float
    hr_rest: float = 70.0
    noise: MeasurementNoise | None = None
    ts: float = TS
    name: str = "switch"
    t: float = 0.0
    _y: list[float] = field(default_factory=lambda: [0.0, 0.0])
    _u: list[float] = field(default_factory=lambda: [0.0, 0.0])
    _acc_er: float = 0.0
    _acc_dt: float = 0.0

    def __post_init__(self) -> None:
        rows = np.asarray(self.theta_rows, dtype=np.float64)
        if rows.shape != (3, 4) or not np.all(np.isfinite(rows)):
            raise InvalidInputError(f"theta_rows must be a finite 3 x 4 array, got {rows.shape}")
        self.theta_rows = rows
        if not (0 < self.switch_lo < self.switch_hi):
            raise InvalidInputError(
                f"switch thresholds must satisfy 0 < lo < hi, got ({self.switch_lo}, "
                f"{self.switch_hi})"
            )
        check_positive(self.hr_rest, "hr_rest", unit="bpm")
        check_positive(self.ts, "ts", unit="s")

    def row(self, er_hz: float) -> int:
        """Row index 0, 1 or 2 selected by ``er_hz``."""
        if er_hz <= self.switch_lo:
            return 0
        return 1 if er_hz <= self.switch_hi else 2

    def reset(self, seed: int | None = None) -> float:
        """Back to rest: ΔHR = 0, ER = 0; returns the measured initial HR."""
        return self._rest(seed)

    def _advance(self, er: float) -> None:
        u1, u2 = er, self._u[0]
        a1, a2, b1, b2 = self.theta_rows[self.row(u1)]
        y = -a1 * self._y[0] - a2 * self._y[1] + b1 * u1 + b2 * u2
        self._y = [float(y), self._y[0]]
        self._u = [u1, u2]


def advance_periods(
    er_hz: float,
    dt: float,
    ts: float,
    t: float,
    acc_er: float,
    acc_dt: float,
    advance: Callable[[float], None],
) -> tuple[float, float, float]:
    """Feed ``er_hz`` for ``dt`` seconds to a model that advances once per period ``ts``.

    The ER applied over each period is its time-weighted mean; ``advance(er)`` is called
    at each period's end. Returns the new ``(t, acc_er, acc_dt)`` (time, and the
    part-period accumulated so far). Shared by every discrete-time virtual subject.
    """
    if not (math.isfinite(er_hz) and er_hz >= 0):
        raise InvalidInputError(f"er_hz must be finite and >= 0, got {er_hz}")
    if not (math.isfinite(dt) and dt > 0):
        raise InvalidInputError(f"dt must be > 0 s, got {dt}")
    remaining = dt
    eps = 1e-9 * ts
    while remaining > eps:
        take = min(remaining, ts - acc_dt)
        acc_er += er_hz * take
        acc_dt += take
        remaining -= take
        t += take
        if acc_dt >= ts - eps:
            # one ER over the whole period is applied as given: its mean would be rounded
            # (0.42 * 10 / 10 = 0.42000000000000004) and could cross a row's threshold
            # that the ER itself sits exactly on
            whole = take >= ts - eps
            advance(er_hz if whole else acc_er / acc_dt)
            acc_er = 0.0
            acc_dt = 0.0
    return t, acc_er, acc_dt


def switch_model(
    subject: str,
    exercise: str | Exercise,
    *,
    hr_rest: float = 70.0,
    noise: bool | MeasurementNoise = False,
) -> SwitchModelPlant:
    """The switch model of thesis subject ``S1`` or ``S2`` for an exercise.

    Parameters are the rows of the thesis's Table "2nd-order LTI model" (as corrected in
    ``docs/thesis.md``), thresholds from the switch tables.
    """
    spec = exercise_spec(exercise)
    rows = np.array([thesis_model(subject, spec.exercise, lvl).theta for lvl in (1, 2, 3)])
    meas = MeasurementNoise() if noise is True else (noise or None)
    return SwitchModelPlant(
        rows,
        spec.switch_lo,
        spec.switch_hi,
        hr_rest=hr_rest,
        noise=meas,
        name=f"{subject}-{spec.exercise.value}",
    )
