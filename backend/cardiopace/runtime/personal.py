"""Personal models from a recorded session (``cardiopace identify`` and its API route).

The shell around :mod:`cardiopace.science.identify`: the session's 10-s control log gives
the ARX HR model (ΔHR against ER_est over the control phases, orders by AIC, plus the
ARX(2,2) the controllers start from); where a gas analyser's VO2 is attached
(:mod:`cardiopace.runtime.measurements`), the log's ER_est, ΔRespR and Δ%HRmax against the
measured Δ%VO2 give a Hammerstein VO2 model, started from the exercise's thesis preset.
Each model is stored with the subject (``personal_models``) with its fit figures; a next
session created with ``initial_model`` ``auto`` or ``personal`` starts from them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import sqlalchemy as sa
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from cardiopace.runtime.measurements import measured_vo2_grid
from cardiopace.runtime.protocols import get_protocol
from cardiopace.science.errors import InvalidInputError, ScienceError
from cardiopace.science.identify import identify_hr, identify_vo2
from cardiopace.science.vo2 import vo2_baseline
from cardiopace.science.vo2_presets import vo2_preset_names
from cardiopace.store import models as m

__all__ = ["IdentifyError", "identify_session", "model_out"]

_MIN_TICKS = 30
#: Wall time allowed to the VO2 model's fit, s: the fit answers a request. The stall rule
#: of :func:`~cardiopace.science.hammerstein_fit.fit_hammerstein` ends a 20-min session's
#: fit in about 1.5 s; the budget bounds a slow machine or an ill-conditioned session.
FIT_BUDGET_S = 10.0


class IdentifyError(ValueError):
    """The session cannot give a personal model; the message says why."""


def _longest_finite_run(mask: NDArray[np.bool_]) -> slice:
    best, start, best_len = slice(0, 0), None, 0
    for i, ok in enumerate([*mask.tolist(), False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            if i - start > best_len:
                best, best_len = slice(start, i), i - start
            start = None
    return best


def model_out(pm: m.PersonalModel) -> dict[str, Any]:
    """A stored personal model as the API shows it."""
    return {
        "id": pm.id,
        "subject_id": pm.subject_id,
        "source_session_id": pm.source_session_id,
        "kind": pm.kind,
        "exercise": pm.exercise,
        "fit": pm.fit,
        "params": pm.params,
        "created_at": pm.created_at.isoformat(),
    }


def identify_session(db: Session, session: m.ExerciseSession) -> list[m.PersonalModel]:
    """Fit and store the personal models a recorded session supports.

    Parameters
    ----------
    db : Session
        The caller commits.
    session : ExerciseSession
        Finished, stopped or interrupted, with HR_rest measured.

    Returns
    -------
    list of PersonalModel
        The HR model, and the VO2 model when measured VO2 is attached (and the exercise
        has a thesis VO2 preset to start from).

    Raises
    ------
    IdentifyError
        When the session is live or has too few usable ticks, or a fit is rejected.
    """
    if session.state in ("created", "running"):
        raise IdentifyError(f"session {session.id} is {session.state}: identify a recorded one")
    if session.hr_rest is None:
        raise IdentifyError(f"session {session.id} has no measured HR_rest")
    log = _session_log(db, session)
    if int(log.exercising.sum()) < _MIN_TICKS:
        raise IdentifyError(
            f"session {session.id} has {int(log.exercising.sum())} exercising ticks; "
            f"identification needs at least {_MIN_TICKS} (5 minutes)"
        )
    out = [_hr_model(session, log)]
    vo2_model = _vo2_model(db, session, log)
    if vo2_model is not None:
        out.append(vo2_model)
    for pm in out:
        db.add(pm)
    db.flush()
    return out


@dataclass(frozen=True, slots=True)
class _SessionLog:
    """A session's control log as arrays, one entry per tick."""

    t: NDArray[np.float64]
    hr: NDArray[np.float64]
    er: NDArray[np.float64]
    resp: NDArray[np.float64]
    exercising: NDArray[np.bool_]


def _session_log(db: Session, session: m.ExerciseSession) -> _SessionLog:
    """The session's control log: times, HR, ER_est, RespR and whether exercising."""
    rows = db.execute(
        sa.select(
            m.ControlLogEntry.t,
            m.ControlLogEntry.hr,
            m.ControlLogEntry.er_est,
            m.ControlLogEntry.resp_rate,
            m.ControlLogEntry.phase,
        )
        .where(m.ControlLogEntry.session_id == session.id)
        .order_by(m.ControlLogEntry.tick)
    ).all()
    params = session.params or {}
    rest_name = (
        get_protocol(session.protocol, params.get("phases"), exercise=session.exercise)
        .phases[0]
        .name
    )
    return _SessionLog(
        t=np.array([r[0] for r in rows], dtype=np.float64),
        hr=np.array([np.nan if r[1] is None else r[1] for r in rows], dtype=np.float64),
        er=np.array([np.nan if r[2] is None else r[2] for r in rows], dtype=np.float64),
        resp=np.array([np.nan if r[3] is None else r[3] for r in rows], dtype=np.float64),
        exercising=np.array([r[4] is not None and r[4] != rest_name for r in rows], dtype=bool),
    )


def _hr_model(session: m.ExerciseSession, log: _SessionLog) -> m.PersonalModel:
    """The ARX HR model of the session's control phases."""
    assert session.hr_rest is not None
    ex = log.exercising
    try:
        hr_model = identify_hr(
            np.where(ex, log.er, np.nan), np.where(ex, log.hr, np.nan), session.hr_rest
        )
    except (InvalidInputError, ScienceError) as exc:
        raise IdentifyError(f"HR model: {exc}") from exc
    hr_dict = hr_model.to_dict()
    return m.PersonalModel(
        subject_id=session.subject_id,
        source_session_id=session.id,
        kind="hr-arx",
        exercise=session.exercise,
        params=hr_dict,
        fit={
            k: hr_dict[k]
            for k in (
                "theta",
                "static_gain",
                "fit_pct",
                "r2",
                "order",
                "order_aic",
                "order_fit_pct",
                "n_samples",
            )
        },
    )


def _vo2_model(db: Session, session: m.ExerciseSession, log: _SessionLog) -> m.PersonalModel | None:
    """The Hammerstein VO2 model against the measured VO2 attached (None without one, or
    with fewer than ``_MIN_TICKS`` usable ticks in a row)."""
    t_grid, measured = measured_vo2_grid(db, session.id)
    if not t_grid.size or session.exercise not in vo2_preset_names():
        return None
    assert session.hr_rest is not None
    subject = session.subject
    base = vo2_baseline(
        age=float(subject.age),
        sex=subject.sex,
        mass_kg=float(subject.mass_kg),
        height_cm=float(subject.height_cm),
        hr_rest=float(session.hr_rest),
        resp_rest=float(session.resp_rest or 12.0),
        vo2max_measured=subject.vo2max,
        vo2rest_measured=subject.vo2rest,
    )
    by_t = dict(zip(t_grid.tolist(), measured.tolist(), strict=True))
    vo2 = np.array([by_t.get(float(x), np.nan) for x in log.t], dtype=np.float64)
    er0 = np.where(log.exercising, log.er, 0.0)  # at rest the cadence is 0
    u = np.column_stack([er0, log.resp - base.resp_rest, (log.hr - base.hr_rest) / base.hr_max])
    y = (vo2 - base.vo2_rest) / base.vo2_max
    run = _longest_finite_run(np.isfinite(u).all(axis=1) & np.isfinite(y))
    if run.stop - run.start < _MIN_TICKS:
        return None
    try:
        fit_end = time.monotonic() + FIT_BUDGET_S
        vo2_model = identify_vo2(
            u[run],
            y[run],
            exercise=session.exercise,
            should_stop=lambda: time.monotonic() >= fit_end,
        )
    except (InvalidInputError, ScienceError) as exc:
        raise IdentifyError(f"VO2 model: {exc}") from exc
    vd = vo2_model.to_dict()
    return m.PersonalModel(
        subject_id=session.subject_id,
        source_session_id=session.id,
        kind="vo2-hammerstein",
        exercise=session.exercise,
        params=vd,
        fit={k: vd[k] for k in ("fit_pct", "init_fit_pct", "cost", "n_samples")},
    )
