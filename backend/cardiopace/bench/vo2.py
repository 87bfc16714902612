"""The VO2 benchmark: SBF against model-based VO2 control on the same virtual subjects.

Both protocols of :func:`cardiopace.sim.vo2.run_vo2` (``vo2-sbf``, ``vo2-control``) run on
the same seeded VO2 virtual subjects of each exercise (cycling, rowing); the metrics are
the thesis's RMSE1, RMSE2, TS and T_HL (see :mod:`cardiopace.sim.vo2`), and
:func:`summarise_vo2_bench` gives their mean per exercise and protocol.

References
----------
Thesis, section "Real-time Implementation of Estimation based Self Biofeedback Control of
VO2", Table ``table11a``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cardiopace.science._checks import finite_or_none
from cardiopace.sim.vo2 import PROTOCOLS, Vo2Result, run_vo2

__all__ = ["Vo2BenchRow", "run_vo2_bench", "summarise_vo2_bench"]


@dataclass(frozen=True, slots=True)
class Vo2BenchRow:
    """One run of the VO2 benchmark (the metrics of :class:`Vo2Result`)."""

    protocol: str
    exercise: str
    seed: int
    rmse_high: float
    rmse_low: float
    rmse_true_high: float
    rmse_true_low: float
    ts_s: float
    thl_s: float

    @classmethod
    def from_result(cls, r: Vo2Result) -> Vo2BenchRow:
        """The benchmark's metrics of one run."""
        return cls(*(getattr(r, f.name) for f in dataclasses.fields(cls)))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN and inf as None)."""
        return {
            f.name: finite_or_none(v) if isinstance(v, float) else v
            for f in dataclasses.fields(self)
            for v in (getattr(self, f.name),)
        }


def run_vo2_bench(
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    exercises: Sequence[str] = ("cycling", "rowing"),
) -> list[Vo2BenchRow]:
    """Both protocols on the same seeded subjects of each exercise."""
    rows: list[Vo2BenchRow] = []
    for ex in exercises:
        for proto in PROTOCOLS:
            for s in seeds:
                rows.append(Vo2BenchRow.from_result(run_vo2(proto, ex, s)))
    return rows


def summarise_vo2_bench(rows: Sequence[Vo2BenchRow]) -> list[dict[str, Any]]:
    """Mean of each metric per (exercise, protocol); times never reached count as
    missing in the mean and are counted in ``not_settled``."""
    out: list[dict[str, Any]] = []
    keys = sorted({(r.exercise, r.protocol) for r in rows})
    for ex, proto in keys:
        sel = [r for r in rows if r.exercise == ex and r.protocol == proto]
        row: dict[str, Any] = {"exercise": ex, "protocol": proto, "n": len(sel)}
        for name in ("rmse_high", "rmse_low", "rmse_true_high", "rmse_true_low", "ts_s", "thl_s"):
            vals = np.array([getattr(r, name) for r in sel], dtype=np.float64)
            fin = vals[np.isfinite(vals)]
            row[name] = float(np.mean(fin)) if fin.size else None
        row["not_settled"] = sum(
            1 for r in sel if not (math.isfinite(r.ts_s) and math.isfinite(r.thl_s))
        )
        out.append(row)
    return out
