"""Cues to the exerciser: the Human Actuating System (HAS) and VO2 self-biofeedback (SBF).

HAS (thesis, section "Real-time Implementation of Heart Rate Regulation System"): a beep
whose period is ``1 / ER_T`` and a visual command, *speed up*, *slow down* or *maintain*,
from comparing the target ER_T with the estimated cadence ER_est.

The HAS dead band is not given by the thesis. This module uses ±5 % of ER_T, with
hysteresis (a command, once given, holds until the error is back inside ±2.5 %):

- it is wider than the ER estimator's error (median 1 %, 95th percentile <= 3 %, the
  acceptance of :mod:`cardiopace.science.exercise_rate`) plus a person's stride-to-stride
  cadence variability (2-3 % in steady cycling and walking), so a subject who is on
  target is told *maintain* rather than chattered at;
- it is narrow enough for the loop: 5 % of a 1-Hz cadence on the mean model's gain of
  53.5 bpm/Hz is a steady-state HR offset of about 2.7 bpm, below the thesis's reported
  real-time tracking error (~3 bpm);
- the hysteresis removes flicker when the error sits at the edge.

SBF (thesis, section "Real-time Implementation of Estimation based Self Biofeedback
Control of VO2"): speed up if VO2_est < 0.95 target, slow down if > 1.05 target,
maintain otherwise.
"""

from __future__ import annotations

import math
from enum import StrEnum

from cardiopace.science._checks import check_positive, check_range
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "HAS_DEAD_BAND",
    "HAS_RELEASE_BAND",
    "SBF_BAND",
    "Cue",
    "beep_period_s",
    "has_cue",
    "sbf_cue",
]

HAS_DEAD_BAND = 0.05
"""Relative cadence error beyond which HAS asks for a change."""
HAS_RELEASE_BAND = 0.025
"""Relative cadence error inside which a standing speed-up / slow-down is released."""
SBF_BAND = 0.05
"""Relative VO2 error of the thesis's SBF rule."""


class Cue(StrEnum):
    """The command shown to the exerciser."""

    SPEED_UP = "speed_up"
    SLOW_DOWN = "slow_down"
    MAINTAIN = "maintain"
    STOP = "stop"


def beep_period_s(er_target: float) -> float:
    """Metronome period ``1 / ER_T`` in seconds.

    Parameters
    ----------
    er_target : float, Hz
        Must be > 0.
    """
    return 1.0 / check_positive(er_target, "er_target", unit="Hz")


def has_cue(
    er_target: float,
    er_est: float | None,
    previous: Cue | None = None,
    *,
    dead_band: float = HAS_DEAD_BAND,
    release_band: float = HAS_RELEASE_BAND,
) -> Cue:
    """HAS command from target and estimated cadence.

    Parameters
    ----------
    er_target : float, Hz
        Target cadence ER_T, > 0.
    er_est : float or None, Hz
        Estimated cadence; None or NaN when unknown (then MAINTAIN: no speed-up is ever
        cued on missing data).
    previous : Cue, optional
        The last command, for the hysteresis.
    dead_band, release_band : float
        Relative thresholds, ``0 <= release_band <= dead_band < 1``.

    Returns
    -------
    Cue
    """
    target = check_positive(er_target, "er_target", unit="Hz")
    db = check_range(dead_band, "dead_band", 0.0, 1.0)
    rb = check_range(release_band, "release_band", 0.0, db)
    if er_est is None or not math.isfinite(er_est):
        return Cue.MAINTAIN
    if er_est < 0:
        raise InvalidInputError(f"er_est must be >= 0 Hz, got {er_est}")
    rel = (er_est - target) / target
    if previous is Cue.SPEED_UP and rel < -rb:
        return Cue.SPEED_UP
    if previous is Cue.SLOW_DOWN and rel > rb:
        return Cue.SLOW_DOWN
    if rel < -db:
        return Cue.SPEED_UP
    if rel > db:
        return Cue.SLOW_DOWN
    return Cue.MAINTAIN


def sbf_cue(vo2_est: float | None, vo2_target: float, *, band: float = SBF_BAND) -> Cue:
    """The thesis's VO2 self-biofeedback rule (±5 % by default).

    Parameters
    ----------
    vo2_est : float or None, ml/min/kg
        Estimated VO2; None or NaN gives MAINTAIN.
    vo2_target : float, ml/min/kg
        > 0.
    """
    target = check_positive(vo2_target, "vo2_target", unit="ml/min/kg")
    b = check_range(band, "band", 0.0, 1.0)
    if vo2_est is None or not math.isfinite(vo2_est):
        return Cue.MAINTAIN
    if vo2_est < (1.0 - b) * target:
        return Cue.SPEED_UP
    if vo2_est > (1.0 + b) * target:
        return Cue.SLOW_DOWN
    return Cue.MAINTAIN
