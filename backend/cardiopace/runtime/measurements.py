"""Measured VO2 attached to a session: the gas-analyser import and its 10-s view.

The shell around :mod:`cardiopace.science.gas_exchange`: a breath-by-breath export is
parsed (the subject's stored mass turns ml/min into ml/min/kg), every breath is stored on
the session's clock (``t = t_analyser - t_offset``) in ``vo2_measurements`` (a new import
replaces the previous one, in one transaction), and the 10-s averages are compared with
the session's logged VO2_est.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import sqlalchemy as sa
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from cardiopace.science.gas_exchange import (
    BreathSeries,
    GasImportError,
    average_to_grid,
    compare,
    parse_breath_by_breath,
)
from cardiopace.science.presets import TS
from cardiopace.store import models as m

__all__ = ["GasImportError", "attach_gas_analyser", "measured_vo2_grid", "vo2_comparison"]

_MAX_BREATHS = 50_000


def attach_gas_analyser(
    db: Session, session: m.ExerciseSession, text: str, *, t_offset_s: float = 0.0
) -> dict[str, Any]:
    """Parse ``text`` and store its breaths with ``session`` (replacing earlier ones).

    Parameters
    ----------
    db : Session
        The caller commits.
    session : ExerciseSession
    text : str
        The export's content.
    t_offset_s : float, s
        Analyser time at session ``t = 0``.

    Returns
    -------
    dict
        ``breaths``, ``vo2_unit``, ``header_line``, ``t_first``/``t_last`` (session s) and
        the comparison of :func:`vo2_comparison`.

    Raises
    ------
    GasImportError
        For a malformed file, naming the line; or breaths that all fall outside the session.
    """
    if not math.isfinite(t_offset_s):
        raise GasImportError(f"t_offset_s must be finite, got {t_offset_s}")
    series = parse_breath_by_breath(text, mass_kg=float(session.subject.mass_kg))
    if series.n > _MAX_BREATHS:
        raise GasImportError(f"at most {_MAX_BREATHS} breaths per import, got {series.n}")
    t = series.t_s - t_offset_s
    keep = t >= -TS
    if not keep.any():
        raise GasImportError(
            f"every breath is before the session's start with t_offset_s = {t_offset_s:g} s"
        )
    db.execute(sa.delete(m.Vo2Measurement).where(m.Vo2Measurement.session_id == session.id))
    rows = [
        {"session_id": session.id, "t": float(tt), "vo2": float(v)}
        for tt, v in zip(t[keep], series.vo2_ml_min_kg[keep], strict=True)
    ]
    db.execute(sa.insert(m.Vo2Measurement), rows)
    db.flush()
    return {
        "breaths": len(rows),
        "dropped_before_start": int((~keep).sum()),
        "vo2_unit": series.vo2_unit,
        "header_line": series.header_line,
        "t_first": float(t[keep][0]),
        "t_last": float(t[keep][-1]),
        "comparison": vo2_comparison(db, session.id),
    }


def measured_vo2_grid(
    db: Session, session_id: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The stored breaths averaged on the session's ticks (``t = 10 k`` holds the mean of
    ``(t - 10, t]``; NaN where no breath); empty arrays when none is attached."""
    rows = db.execute(
        sa.select(m.Vo2Measurement.t, m.Vo2Measurement.vo2)
        .where(m.Vo2Measurement.session_id == session_id)
        .order_by(m.Vo2Measurement.t, m.Vo2Measurement.id)
    ).all()
    if not rows:
        return np.empty(0), np.empty(0)
    arr = np.asarray(rows, dtype=np.float64)
    series = BreathSeries(
        t_s=arr[:, 0],
        vo2_ml_min_kg=arr[:, 1],
        mass_kg=None,
        vo2_unit="ml/min/kg",
        header_line=0,
        delimiter="",
        subject=(),
    )
    return average_to_grid(series, TS)


def vo2_comparison(db: Session, session_id: int) -> dict[str, Any]:
    """Measured (10-s) against estimated VO2 over the ticks where both exist:
    ``rmse`` (ml/min/kg), ``fit_pct`` and ``n``; ``None`` values when there is nothing to
    compare."""
    t_grid, measured = measured_vo2_grid(db, session_id)
    logged = dict(
        db.execute(
            sa.select(m.ControlLogEntry.t, m.ControlLogEntry.vo2_est).where(
                m.ControlLogEntry.session_id == session_id,
                m.ControlLogEntry.vo2_est.is_not(None),
            )
        ).all()
    )
    est = np.array([logged.get(float(t), math.nan) for t in t_grid], dtype=np.float64)
    both = np.isfinite(est) & np.isfinite(measured)
    if both.sum() < 2:
        return {"rmse": None, "fit_pct": None, "n": int(both.sum())}
    out = compare(measured[both], est[both])
    fit = float(out["fit_pct"])
    return {
        "rmse": float(out["rmse"]),
        "fit_pct": fit if math.isfinite(fit) else None,
        "n": int(out["n"]),
    }
