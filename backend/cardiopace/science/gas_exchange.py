"""Import of breath-by-breath VO2 from a gas analyser's export, and its 10-s averaging.

The thesis validates its VO2 estimator against a portable COSMED analyser (K4b2, "Kb4"),
breath by breath, "averaged every 10 seconds" (chapter "Estimation and Control of Oxygen
Consumption"). This module reads such an export from its text (no file I/O: the caller
reads the file) and averages it onto the session's 10-s ticks.

Accepted layouts
----------------
The COSMED software (Omnia; the older K4b2 software) writes a spreadsheet whose
subject data (ID, name, gender, age, height, weight, test date...) are key/value pairs in
the first columns and whose breath-by-breath table starts further right, with a
column-name row (``t``, ``Rf``, ``VT``, ``VE``, ``VO2``, ``VCO2``, ..., ``VO2/Kg``,
``HR``) followed by a units row (``hh:mm:ss``, ``ml/min``, ``ml/min/Kg``...). Saved as
text, that gives either

- **block layout**: the key/value lines first, then the column-name row, an optional
  units row, and one row per breath; or
- **side-by-side layout**: the column-name row is the file's first line, and the
  key/value pairs share the first rows with the breath table (in columns 0 and 1).

The exact COSMED files were not available here: the fixtures in ``tests/data/gas/`` are
written after the layout that public COSMED readers describe (subject block in columns
1-2, breath table from column 10, names in row 1 and units in row 2), not copied from a
device. Also accepted: a plain two-column CSV ``t_s,vo2_ml_min_kg``.

Parsing rules
-------------
- The column-name row is the first of the first 60 lines that, split on tab, semicolon
  or comma (tried in this order; CSV quoting is honoured), has a time column (``t``,
  ``time``, ``t_s``, ``t (s)``...) and a VO2 column (``VO2/Kg``, ``VO2/kg``,
  ``vo2_ml_min_kg``: ml/min/kg; or ``VO2``, ``vo2_ml_min``: ml/min; ``VO2 (l/min)``:
  l/min). A per-kg column wins over an absolute one. The units row, where present,
  overrides the unit of the VO2 column.
- A semicolon-delimited file uses the decimal comma (``0,85``); the others the point.
- Time: ``hh:mm:ss``, ``mm:ss`` (either with a fractional second) or seconds.
- Absolute VO2 (ml/min, l/min) needs the subject's mass to become ml/min/kg: the
  ``mass_kg`` argument wins, else a ``Weight``/``Mass`` key/value line (kg; ``lb``
  converted).
- Blank lines and rows whose time and VO2 cells are both empty are skipped; every other
  problem is a :class:`GasImportError` naming the line (1-based) and what is wrong.

References
----------
Thesis, chapter "Estimation and Control of Oxygen Consumption" (COSMED analyser, 10-s
averaging) and chapter "Materials and Methods" (section "COSMED KB4 Analyzer").
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import check_positive
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.metrics import quality_of_fit

__all__ = [
    "HEADER_SEARCH_LINES",
    "MIN_BREATHS",
    "BreathSeries",
    "GasImportError",
    "average_to_grid",
    "compare",
    "parse_breath_by_breath",
]

HEADER_SEARCH_LINES = 60
"""The column-name row must be within the first this many lines."""
MIN_BREATHS = 3
"""Fewest breath rows a file must hold."""

_LB_KG = 0.45359237
_MASS_RANGE_KG = (20.0, 300.0)
_DELIMITERS = ("\t", ";", ",")
_DELIM_NAMES = {"\t": "tab", ";": "semicolon", ",": "comma"}

_TIME_NAMES = frozenset(
    {"t", "time", "t_s", "time_s", "t(s)", "t[s]", "time(s)", "time[s]", "t(hh:mm:ss)"}
)
_VO2_KG_NAMES = frozenset(
    {
        "vo2/kg",
        "vo2/kg(ml/min/kg)",
        "vo2/kg(ml/kg/min)",
        "vo2_ml_min_kg",
        "vo2_ml_kg_min",
        "vo2(ml/min/kg)",
        "vo2(ml/kg/min)",
    }
)
_VO2_ABS_NAMES = {
    "vo2": "ml/min",
    "vo2(ml/min)": "ml/min",
    "vo2[ml/min]": "ml/min",
    "vo2_ml_min": "ml/min",
    "vo2(l/min)": "l/min",
    "vo2[l/min]": "l/min",
    "vo2_l_min": "l/min",
}
_UNIT_TOKENS = {
    "ml/min": "ml/min",
    "ml/min/kg": "ml/min/kg",
    "ml/kg/min": "ml/min/kg",
    "l/min": "l/min",
    "---": "",
    "": "",
}
_MASS_KEY = re.compile(r"^(body\s*)?(weight|mass)\b", re.IGNORECASE)


class GasImportError(InvalidInputError):
    """A gas-analyser export could not be read; the message names the line and the fault."""


@dataclass(frozen=True, slots=True, eq=False)
class BreathSeries:
    """Breath-by-breath VO2 of one test.

    Attributes
    ----------
    t_s : ndarray, s
        Gas-analyser time of each breath (from the analyser's start), non-decreasing.
    vo2_ml_min_kg : ndarray, ml/min/kg
        VO2 of each breath per kg of body mass.
    mass_kg : float or None, kg
        Subject mass used (or found in the file); None if neither was needed nor found.
    vo2_unit : str
        Unit of the VO2 column as read: 'ml/min/kg', 'ml/min' or 'l/min'.
    header_line : int
        1-based line of the column-name row.
    delimiter : str
        'tab', 'semicolon' or 'comma'.
    subject : tuple of (str, str)
        Key/value pairs of the subject block, as written.
    """

    t_s: NDArray[np.float64]
    vo2_ml_min_kg: NDArray[np.float64]
    mass_kg: float | None
    vo2_unit: str
    header_line: int
    delimiter: str
    subject: tuple[tuple[str, str], ...]

    @property
    def n(self) -> int:
        """Number of breaths."""
        return int(self.t_s.size)


def _norm(cell: str) -> str:
    return re.sub(r"\s+", "", cell).lower()


def _split(line: str, delimiter: str) -> list[str]:
    row = next(csv.reader([line], delimiter=delimiter), [])
    return [c.strip() for c in row]


def _find_columns(cells: list[str]) -> tuple[int, int, str] | None:
    """``(time column, VO2 column, unit)`` if ``cells`` is a column-name row."""
    names = [_norm(c) for c in cells]
    t_col = next((i for i, n in enumerate(names) if n in _TIME_NAMES), None)
    if t_col is None:
        return None
    kg_col = next((i for i, n in enumerate(names) if n in _VO2_KG_NAMES), None)
    if kg_col is not None:
        return t_col, kg_col, "ml/min/kg"
    for i, n in enumerate(names):
        if n in _VO2_ABS_NAMES:
            return t_col, i, _VO2_ABS_NAMES[n]
    return None


def _number(cell: str, decimal_comma: bool) -> float | None:
    s = cell.strip()
    if decimal_comma:
        if "." in s:
            return None  # a point in a decimal-comma file: ambiguous, reject
        s = s.replace(",", ".")
    try:
        v = float(s)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _time_s(cell: str, decimal_comma: bool) -> float | None:
    s = cell.strip()
    if ":" not in s:
        v = _number(s, decimal_comma)
        return v if v is not None and v >= 0 else None
    parts = s.split(":")
    if len(parts) not in (2, 3):
        return None
    if not all(p.isdigit() for p in parts[:-1]):
        return None
    sec = _number(parts[-1], decimal_comma)
    if sec is None or not (0 <= sec < 60) or not parts[-1][:1].isdigit():
        return None
    whole = [int(p) for p in parts[:-1]]
    if len(whole) == 2 and whole[1] >= 60:
        return None  # hh:mm:ss with mm >= 60
    h, m = (whole[0], whole[1]) if len(whole) == 2 else (0, whole[0])
    return h * 3600.0 + m * 60.0 + sec


def _mass_from_lines(
    rows: list[tuple[int, list[str]]], decimal_comma: bool
) -> tuple[float | None, int]:
    """Mass (kg) from the first ``Weight``/``Mass`` key/value row, and its line (0: none)."""
    for lineno, cells in rows:
        if len(cells) < 2 or not _MASS_KEY.match(cells[0]):
            continue
        value = next((c for c in cells[1:] if c), "")
        v = _number(value, decimal_comma)
        if v is None:
            raise GasImportError(f"line {lineno}: {cells[0]} {value!r} is not a number")
        rest = " ".join([cells[0], *cells[2:3]]).lower()
        if re.search(r"\blbs?\b", rest):
            v *= _LB_KG
        lo, hi = _MASS_RANGE_KG
        if not (lo <= v <= hi):
            raise GasImportError(f"line {lineno}: {cells[0]} {v:g} kg is outside {lo:g}-{hi:g} kg")
        return v, lineno
    return None, 0


def _subject_pairs(rows: list[tuple[int, list[str]]]) -> tuple[tuple[str, str], ...]:
    out = []
    for _, cells in rows:
        if cells and cells[0] and _number(cells[0], False) is None and ":" not in cells[0]:
            value = cells[1] if len(cells) > 1 else ""
            out.append((cells[0], value))
    return tuple(out)


def parse_breath_by_breath(text: str, *, mass_kg: float | None = None) -> BreathSeries:
    """Read breath-by-breath VO2 from the text of a gas-analyser export.

    Parameters
    ----------
    text : str
        The whole file (COSMED K4b2 / K5 style export, or ``t_s,vo2_ml_min_kg``).
    mass_kg : float, optional, kg
        Subject mass in ``[20, 300]`` kg, needed when VO2 is absolute (ml/min or l/min);
        wins over a ``Weight``/``Mass`` line of the file.

    Returns
    -------
    BreathSeries

    Raises
    ------
    GasImportError
        Empty file; no column-name row in the first 60 lines; a time or VO2 cell that is
        not a number; time going backwards; negative VO2; fewer than
        :data:`MIN_BREATHS` breaths; absolute VO2 without a mass. The message names the
        1-based line.

    References
    ----------
    Thesis, chapter "Materials and Methods", section "COSMED KB4 Analyzer".

    Examples
    --------
    >>> s = parse_breath_by_breath("t_s,vo2_ml_min_kg\\n1.5,4.0\\n3.0,4.2\\n5.1,4.1\\n")
    >>> s.t_s.tolist(), s.vo2_ml_min_kg.tolist()
    ([1.5, 3.0, 5.1], [4.0, 4.2, 4.1])
    """
    if not isinstance(text, str):
        raise GasImportError(f"text must be a str (the file's content), got {type(text).__name__}")
    if mass_kg is not None:
        lo, hi = _MASS_RANGE_KG
        m = check_positive(mass_kg, "mass_kg", unit="kg")
        if not (lo <= m <= hi):
            raise GasImportError(f"mass_kg must satisfy {lo:g} <= mass_kg <= {hi:g} kg, got {m}")
    lines = text.lstrip("\ufeff").splitlines()
    if not any(line.strip() for line in lines):
        raise GasImportError("the file is empty")
    header = _find_header(lines)
    times, vo2, unit = _breath_rows(lines, header)
    split_rows = _key_value_rows(lines, header)
    mass, arr = _per_kg(np.asarray(vo2, dtype=np.float64), unit, mass_kg, split_rows, header)
    return BreathSeries(
        t_s=np.asarray(times, dtype=np.float64),
        vo2_ml_min_kg=arr,
        mass_kg=mass,
        vo2_unit=unit,
        header_line=header.index + 1,
        delimiter=_DELIM_NAMES[header.delimiter],
        subject=_subject_pairs(split_rows),
    )


@dataclass(frozen=True, slots=True)
class _Header:
    """The column-name row: its 0-based line, the delimiter, the columns and VO2's unit."""

    index: int
    delimiter: str
    t_col: int
    v_col: int
    unit: str

    @property
    def decimal_comma(self) -> bool:
        """Semicolon-delimited files write decimals with a comma."""
        return self.delimiter == ";"


def _find_header(lines: list[str]) -> _Header:
    """The first row in :data:`HEADER_SEARCH_LINES` that names a time and a VO2 column."""
    for idx, line in enumerate(lines[:HEADER_SEARCH_LINES]):
        for d in _DELIMITERS:
            if d not in line:
                continue
            cols = _find_columns(_split(line, d))
            if cols is not None:
                return _Header(idx, d, *cols)
    raise GasImportError(
        f"no column header with t and VO2 found in the first {HEADER_SEARCH_LINES} lines"
    )


def _breath_rows(lines: list[str], header: _Header) -> tuple[list[float], list[float], str]:
    """The breaths' times (s) and VO2 (the column's unit), and that unit (a units row
    under the header may override it)."""
    h_idx, delim, t_col, v_col = header.index, header.delimiter, header.t_col, header.v_col
    dec_comma, unit = header.decimal_comma, header.unit
    need = max(t_col, v_col) + 1
    times: list[float] = []
    vo2: list[float] = []
    prev_line = 0
    first_data = True
    for idx in range(h_idx + 1, len(lines)):
        lineno = idx + 1
        if not lines[idx].strip():
            continue
        cells = _split(lines[idx], delim)
        t_cell = cells[t_col] if len(cells) > t_col else ""
        v_cell = cells[v_col] if len(cells) > v_col else ""
        if not t_cell and not v_cell:
            continue
        if first_data:
            first_data = False
            units = _UNIT_TOKENS.get(_norm(v_cell))
            if units is not None and _time_s(t_cell, dec_comma) is None:
                if units and unit != "ml/min/kg":
                    unit = units  # the units row overrides an absolute column's unit
                continue
        if len(cells) < need:
            raise GasImportError(
                f"line {lineno}: has {len(cells)} fields, the header (line {h_idx + 1}) "
                f"needs {need}"
            )
        t, v = _breath(lineno, t_cell, v_cell, dec_comma)
        if times and t < times[-1]:
            raise GasImportError(
                f"line {lineno}: time goes backwards ({t_cell} = {t:g} s after "
                f"{times[-1]:g} s on line {prev_line})"
            )
        times.append(t)
        vo2.append(v)
        prev_line = lineno
    if len(times) < MIN_BREATHS:
        raise GasImportError(
            f"too few rows: {len(times)} breath rows after the header (line {h_idx + 1}), "
            f"need at least {MIN_BREATHS}"
        )
    return times, vo2, unit


def _breath(lineno: int, t_cell: str, v_cell: str, dec_comma: bool) -> tuple[float, float]:
    """One breath's time (s) and VO2, or GasImportError naming the line."""
    if not t_cell:
        raise GasImportError(f"line {lineno}: time is empty")
    if not v_cell:
        raise GasImportError(f"line {lineno}: VO2 is empty")
    t = _time_s(t_cell, dec_comma)
    if t is None:
        raise GasImportError(
            f"line {lineno}: time {t_cell!r} is not a time (hh:mm:ss, mm:ss or seconds)"
        )
    v = _number(v_cell, dec_comma)
    if v is None:
        raise GasImportError(f"line {lineno}: VO2 {v_cell!r} is not a number")
    if v < 0:
        raise GasImportError(f"line {lineno}: VO2 {v_cell} is negative")
    return t, v


def _key_value_rows(lines: list[str], header: _Header) -> list[tuple[int, list[str]]]:
    """Key/value rows: before the header (block layout) or in columns 0-1 beside the table."""
    h_idx, delim = header.index, header.delimiter
    split_rows = [(i + 1, _split(lines[i], delim)) for i in range(len(lines[:h_idx]))]
    if min(header.t_col, header.v_col) >= 2:
        split_rows += [
            (i + 1, _split(lines[i], delim)[:2])
            for i in range(h_idx, min(len(lines), h_idx + HEADER_SEARCH_LINES))
        ]
    return split_rows


def _per_kg(
    arr: NDArray[np.float64],
    unit: str,
    mass_kg: float | None,
    split_rows: list[tuple[int, list[str]]],
    header: _Header,
) -> tuple[float | None, NDArray[np.float64]]:
    """The mass used (given, or the file's) and VO2 in ml/min/kg."""
    absolute = unit != "ml/min/kg"
    mass: float | None = float(mass_kg) if mass_kg is not None else None
    if mass is None:
        try:
            mass, _ = _mass_from_lines(split_rows, header.decimal_comma)
        except GasImportError:
            if absolute:
                raise
            mass = None  # a bad Weight line does not matter when VO2 is already per kg
    if absolute:
        if mass is None:
            raise GasImportError(
                f"VO2 is in {unit} (line {header.index + 1}, column {header.v_col + 1}) and "
                "the subject's mass is unknown: pass mass_kg or add a 'Weight' line to the file"
            )
        arr = arr * (1000.0 if unit == "l/min" else 1.0) / mass
    return mass, arr


def average_to_grid(
    series: BreathSeries,
    ts: float = 10.0,
    *,
    t_offset: float = 0.0,
    t_end: float | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Average breath-by-breath VO2 onto the session's ticks.

    The session's tick at ``t = k ts`` logs the period ``(t - ts, t]``, so the value at
    ``t`` is the arithmetic mean of the breaths whose session time ``t_gas - t_offset``
    lies in ``(t - ts, t]`` (the thesis's "averaged every 10 seconds"; each breath counts
    once, whatever its duration). A bin without a breath is NaN.

    Parameters
    ----------
    series : BreathSeries
    ts : float, s
        Tick period (> 0).
    t_offset : float, s
        Gas-analyser time at session ``t = 0``.
    t_end : float, optional, s
        Last tick time (session time, >= 0); default: the tick that holds the last
        breath. Breaths after it, and breaths at or before ``-ts``, are dropped.

    Returns
    -------
    t_grid : ndarray, s
        ``0, ts, 2 ts, ...`` up to ``t_end``.
    vo2 : ndarray, ml/min/kg
        Mean VO2 per bin, NaN where empty.

    References
    ----------
    Thesis, section "SBF control of VO2" results ("averaged every 10 seconds").
    """
    step = check_positive(ts, "ts", unit="s")
    off = float(t_offset)
    if not math.isfinite(off):
        raise InvalidInputError(f"t_offset must be finite, got {t_offset}")
    s = series.t_s - off
    # ceil with a rounding guard, so a breath at exactly k ts lands in bin k
    k = np.ceil(np.round(s / step, 9)).astype(np.int64)
    if t_end is None:
        k_end = int(k.max())
        if k_end < 0:
            raise InvalidInputError(
                f"every breath is before the session's start (t_offset = {off} s)"
            )
    else:
        end = float(t_end)
        if not (math.isfinite(end) and end >= 0):
            raise InvalidInputError(f"t_end must be >= 0 s, got {t_end}")
        k_end = math.floor(round(end / step, 9))
    keep = (k >= 0) & (k <= k_end)
    counts = np.bincount(k[keep], minlength=k_end + 1).astype(np.float64)
    sums = np.bincount(k[keep], weights=series.vo2_ml_min_kg[keep], minlength=k_end + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(counts > 0, sums / np.where(counts > 0, counts, 1.0), np.nan)
    t_grid = np.arange(k_end + 1, dtype=np.float64) * step
    return t_grid, mean.astype(np.float64)


def compare(measured: ArrayLike, estimated: ArrayLike) -> dict[str, float | int]:
    """RMSE and quality of fit of an estimate against the measured 10-s VO2.

    Parameters
    ----------
    measured : array_like, ml/min/kg
        Averaged measurement (NaN in bins without a breath).
    estimated : array_like, ml/min/kg
        Estimate on the same grid (NaN where missing).

    Returns
    -------
    dict
        ``{"rmse": ml/min/kg, "fit_pct": %, "n": bins used}`` over the bins where both
        are finite; ``fit_pct`` is NaN if the measured bins are constant.

    References
    ----------
    Thesis, Table "RMSE of VO2" (chapter "Estimation and Control of Oxygen
    Consumption"); :func:`cardiopace.science.metrics.quality_of_fit`.
    """
    try:
        y = np.asarray(measured, dtype=np.float64)
        yh = np.asarray(estimated, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError("measured and estimated must be numeric arrays") from exc
    if y.ndim != 1 or yh.ndim != 1 or y.shape != yh.shape:
        raise InvalidInputError(
            f"measured and estimated must be 1-D of the same length, got shapes "
            f"{y.shape} and {yh.shape}"
        )
    mask = np.isfinite(y) & np.isfinite(yh)
    n = int(mask.sum())
    if n < 2:
        raise InvalidInputError(
            f"measured and estimated need at least 2 bins where both are finite, got {n}"
        )
    ym, ye = y[mask], yh[mask]
    rmse = float(np.sqrt(np.mean((ym - ye) ** 2)))
    try:
        fit = quality_of_fit(ym, ye)
    except InvalidInputError:
        fit = math.nan
    return {"rmse": rmse, "fit_pct": fit, "n": n}
