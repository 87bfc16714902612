"""Argument checks shared by the science modules (private)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science.errors import InvalidInputError

__all__: list[str] = []


def as_1d_finite(x: ArrayLike, name: str, *, min_len: int = 0) -> NDArray[np.float64]:
    """Return ``x`` as a 1-D float64 array, or raise naming ``name``."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric, got {type(x).__name__}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise InvalidInputError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.size < min_len:
        raise InvalidInputError(f"{name} needs at least {min_len} samples, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise InvalidInputError(f"{name} must be finite, got {arr[bad]} at index {bad}")
    return arr


def as_2d_finite(x: ArrayLike, name: str, *, ncols: int | None = None) -> NDArray[np.float64]:
    """Return ``x`` as a 2-D float64 array (rows are samples), or raise naming ``name``."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric, got {type(x).__name__}") from exc
    if arr.ndim != 2:
        raise InvalidInputError(f"{name} must be 2-D (samples x channels), got shape {arr.shape}")
    if ncols is not None and arr.shape[1] != ncols:
        raise InvalidInputError(f"{name} must have {ncols} columns, got {arr.shape[1]}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite")
    return arr


def check_range(
    value: Any, name: str, lo: float, hi: float, *, unit: str = "", inclusive: bool = True
) -> float:
    """Return ``value`` as float if ``lo <= value <= hi`` (or strict), else raise."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number, got {value!r}") from exc
    ok = (lo <= v <= hi) if inclusive else (lo < v < hi)
    if not math.isfinite(v) or not ok:
        u = f" {unit}" if unit else ""
        op = "<=" if inclusive else "<"
        raise InvalidInputError(f"{name} must satisfy {lo} {op} {name} {op} {hi}{u}, got {v}")
    return v


def check_positive(value: Any, name: str, *, unit: str = "") -> float:
    """Return ``value`` as float if finite and > 0, else raise."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v) or v <= 0:
        u = f" {unit}" if unit else ""
        raise InvalidInputError(f"{name} must be > 0{u}, got {v}")
    return v


def check_band(band: tuple[float, float], name: str = "band") -> tuple[float, float]:
    """Return ``(lo, hi)`` as floats if ``0 < lo < hi`` and finite, else raise."""
    try:
        lo, hi = (float(band[0]), float(band[1]))
    except (TypeError, ValueError, IndexError) as exc:
        raise InvalidInputError(f"{name} must be a pair (lo, hi), got {band!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise InvalidInputError(f"{name} must satisfy 0 < lo < hi, got ({lo}, {hi})")
    return lo, hi


def finite_or_none(x: float) -> float | None:
    """``x`` if finite, else None (JSON has no NaN or infinity)."""
    return x if math.isfinite(x) else None
