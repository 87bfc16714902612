"""A human who follows cadence cues imperfectly, wrapped around any plant.

The thesis's simulations assume the subject performs ER_T exactly (ER_T = ER_est). A real
exerciser hears the metronome, reacts after a delay, settles on the new cadence with a
lag, and wanders around it; the accelerometer's estimate adds its own error. This model:

- **reaction delay** ``delay_s``: the cue takes effect after this time;
- **first-order lag** ``tau_s``: the cadence approaches the (delayed) cue as
  ``dc/dt = (cue - c) / tau``;
- **cadence wander**: a first-order autoregressive (Ornstein-Uhlenbeck) deviation with
  relative SD ``wander_frac`` and correlation time ``wander_tau_s``;
- **estimator error**: ER_est = mean cadence over the period x (1 + N(0, est_frac)).

The model runs at 1-s steps inside each control period, so the plant receives the mean
cadence actually performed.

Defaults (cycling): delay 2 s, lag 8 s, wander 3 % with 30-s correlation, estimator 1 %
(the ER estimator's median error). With the adaptive H∞ loop on the thesis's cycling
switch models they give R(ER_T, ER_est) of about 0.9, near the thesis's 0.914 measured on
six cyclists. Rowing (:meth:`HumanActuation.for_exercise`): a stroke takes 2-3 s, so the
reaction delay is longer (4 s), the lag slower (15 s) and the stroke-rate wander larger
(5 %), which brings R down towards the thesis's 0.8425.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cardiopace.science._checks import check_positive
from cardiopace.science.errors import InvalidInputError
from cardiopace.sim.subjects import Plant

__all__ = ["HumanActuation", "HumanParams"]


@dataclass(frozen=True, slots=True)
class HumanParams:
    """Parameters of the human actuation model (see the module docstring).

    Attributes
    ----------
    delay_s : float, s
    tau_s : float, s
    wander_frac : float
    wander_tau_s : float, s
    est_frac : float
    """

    delay_s: float = 2.0
    tau_s: float = 8.0
    wander_frac: float = 0.03
    wander_tau_s: float = 30.0
    est_frac: float = 0.01

    def __post_init__(self) -> None:
        for name in ("delay_s", "wander_frac", "est_frac"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InvalidInputError(f"{name} must be >= 0, got {v}")
        check_positive(self.tau_s, "tau_s", unit="s")
        check_positive(self.wander_tau_s, "wander_tau_s", unit="s")


_ROWING = HumanParams(delay_s=4.0, tau_s=15.0, wander_frac=0.05, wander_tau_s=30.0)


@dataclass(slots=True)
class HumanActuation:
    """Wrap ``plant`` so that ``step(er_target, dt)`` goes through a human.

    After each step, ``er_true`` is the mean cadence performed over the step and
    ``er_est`` what the accelerometer estimator reported.
    """

    plant: Plant
    params: HumanParams = field(default_factory=HumanParams)
    seed: int = 0
    er_true: float = 0.0
    er_est: float = 0.0
    _rng: np.random.Generator = field(init=False, repr=False)
    _c: float = 0.0
    _w: float = 0.0
    _queue: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    @classmethod
    def for_exercise(cls, plant: Plant, exercise: str, seed: int = 0) -> HumanActuation:
        """The default parameters of ``exercise`` (rowing differs; see the module)."""
        return cls(plant, _ROWING if exercise == "rowing" else HumanParams(), seed)

    @property
    def hr_rest(self) -> float:
        return self.plant.hr_rest

    @property
    def true_hr(self) -> float:
        """The wrapped plant's true HR (its measured HR if it has no ``true_hr``)."""
        return float(getattr(self.plant, "true_hr", math.nan))

    def reset(self, seed: int | None = None) -> float:
        self._rng = np.random.default_rng(self.seed if seed is None else seed)
        self._c = 0.0
        self._w = 0.0
        self._queue = []
        self.er_true = 0.0
        self.er_est = 0.0
        return self.plant.reset(seed)

    def step(self, er_hz: float, dt: float) -> float:
        """The subject hears cue ``er_hz`` for ``dt`` s; returns the measured HR."""
        if not (math.isfinite(er_hz) and er_hz >= 0):
            raise InvalidInputError(f"er_hz must be finite and >= 0, got {er_hz}")
        p = self.params
        n = max(1, round(dt))
        h = dt / n
        delay_n = round(p.delay_s / h)
        a_lag = math.exp(-h / p.tau_s)
        a_w = math.exp(-h / p.wander_tau_s)
        sd_w = p.wander_frac * math.sqrt(1.0 - a_w * a_w)
        total = 0.0
        hr = math.nan
        for _ in range(n):
            self._queue.append(er_hz)
            cue = self._queue.pop(0) if len(self._queue) > delay_n else self._c
            self._c = a_lag * self._c + (1.0 - a_lag) * cue
            if er_hz > 0:
                self._w = a_w * self._w + sd_w * float(self._rng.normal())
            c = max(0.0, self._c * (1.0 + self._w))
            total += c
            hr = self.plant.step(c, h)
        self.er_true = total / n
        self.er_est = max(0.0, self.er_true * (1.0 + p.est_frac * float(self._rng.normal())))
        return hr
