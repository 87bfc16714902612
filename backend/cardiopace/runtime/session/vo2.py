"""The VO2 estimate of a live session, whatever its protocol.

Once the rest phase has given HR_rest and RespR_rest, a streaming Hammerstein estimator
(:class:`~cardiopace.science.vo2.Vo2Estimator`: the exercise's thesis preset as printed,
the model the thesis ran in real time, or the subject's personal model) turns each tick's
HR, ER_est and RespR into VO2_est, logged beside the HR log in every protocol (walking has
no thesis preset: no VO2_est without a personal model).

The logged VO2_est is floored at VO2rest: the printed rowing preset reads Δ%VO2 = -0.134
at rest inputs (outside its exercise-only identification data), which would give a VO2
below rest, or below zero, in the first ticks of exercise. Zeroing the preset's rest output
instead would shift every exercising value up by 0.134 VO2max and put the thesis's 10
ml/min/kg low target out of the band's reach, which the thesis's own rowing sessions
contradict.
"""

from __future__ import annotations

import logging
import math

from cardiopace.runtime.session.alarms import Alarms
from cardiopace.runtime.session.config import RESP_REST_DEFAULT, RunnerConfig, finite_or_none
from cardiopace.science.vo2 import Vo2Baseline, Vo2Estimator, vo2_baseline
from cardiopace.science.vo2_presets import vo2_preset

__all__ = ["Vo2Branch"]

_log = logging.getLogger(__name__)


class Vo2Branch:
    """The session's VO2 estimator (none without a subject, an HR_rest or a model).

    Parameters
    ----------
    config : RunnerConfig
    alarms : Alarms

    Attributes
    ----------
    baseline : Vo2Baseline or None
    estimator : Vo2Estimator or None
    last : float or None, ml/min/kg
        The last VO2_est.
    """

    def __init__(self, config: RunnerConfig, alarms: Alarms) -> None:
        self.config = config
        self.alarms = alarms
        self.baseline: Vo2Baseline | None = None
        self.estimator: Vo2Estimator | None = None
        self.last: float | None = None

    def start(self, t: float, hr_rest: float | None, resp_rest: float | None) -> None:
        """Build the estimator once HR_rest is known (no subject, no model: none)."""
        info = self.config.subject
        if info is None or hr_rest is None:
            return
        model = self.config.vo2_model
        if model is None:
            try:
                model = vo2_preset(self.config.exercise)
            except Exception:
                return  # walking: the thesis has no VO2 model
        try:
            self.baseline = vo2_baseline(
                age=info.age,
                sex=info.sex,
                mass_kg=info.mass_kg,
                height_cm=info.height_cm,
                hr_rest=hr_rest,
                resp_rest=resp_rest if resp_rest is not None else RESP_REST_DEFAULT,
                vo2max_measured=info.vo2max,
                vo2rest_measured=info.vo2rest,
            )
            self.estimator = Vo2Estimator(model, self.baseline)
        except Exception as exc:
            _log.warning("session %s: no VO2 estimator: %s", self.config.session_id, exc)
            self.alarms.raise_("vo2_unavailable", "low", f"no VO2 estimate: {exc}", t)

    def update(self, hr: float, er: float, resp: float) -> float | None:
        """VO2_est (ml/min/kg, floored at VO2rest) from a tick's HR (bpm), ER_est (Hz) and
        RespR (breaths/min); None without an estimator."""
        if self.estimator is None:
            return None
        try:
            v = self.estimator.update(
                hr=hr if math.isfinite(hr) else None,
                er_hz=er if math.isfinite(er) else None,
                resp=resp if math.isfinite(resp) else None,
            )
        except Exception:
            _log.exception("session %s: the VO2 estimator failed", self.config.session_id)
            return None
        if self.baseline is not None and math.isfinite(v):
            v = max(v, self.baseline.vo2_rest)  # see the module docstring
        self.last = finite_or_none(v)
        return self.last
