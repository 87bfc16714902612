"""The report's figures, as plotly figure specifications (``data`` and ``layout`` dicts).

The look is the live session page's (``frontend/js/session/plots.js``): the same traces, names,
colours and axes, drawn over the whole session with the time in minutes. Phase boundaries
are light grey lines, markers dash-dotted green lines (as on the live HR plot), redesigns
dotted purple lines on the parameter plot, and an interruption a red line on every plot.
Missing values are ``None`` (plotly leaves a gap).

Figures:

- ``hr``: HR (1-Hz samples), HR_T (step), the 10-s means at the ticks, the HR ceiling;
- ``er``: ER_T (step), ER_est at the ticks, the band's edges;
- ``resp``: RespR at the ticks;
- ``vo2`` (when the session logged VO2_est or has measured VO2): VO2_est, VO2 target,
  measured VO2 (10-s averages of the breaths);
- ``params`` (when the RLS logged a model): a1, a2 (left axis), b1, b2 (right axis), with
  the redesigns.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cardiopace.reports.metrics import bpm_text
from cardiopace.reports.model import Report

__all__ = [
    "FIGURE_HEIGHT_PX",
    "FIGURE_WIDTH_PX",
    "MAX_LINE_POINTS",
    "Figure",
    "decimate_min_max",
    "report_figures",
]

FIGURE_WIDTH_PX = 700
"""Figure width: fits the A4 page's text width (186 mm at 96 px/in)."""
FIGURE_HEIGHT_PX = 250
MAX_LINE_POINTS = 6000
"""Most points of one line: a 1-Hz trace longer than that (100 min) is drawn from each
bucket's lowest and highest value (:func:`decimate_min_max`)."""


@dataclass(frozen=True, slots=True)
class Figure:
    """One plotly figure: ``key`` (``hr`` ...), a title and its JSON-ready spec."""

    key: str
    title: str
    data: list[dict[str, Any]]
    layout: dict[str, Any]


def decimate_min_max(
    t: NDArray[np.float64], y: NDArray[np.float64], max_points: int = MAX_LINE_POINTS
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A long trace thinned for display, keeping its peaks and troughs.

    The samples are cut into ``max_points // 2`` buckets of consecutive samples, and each
    bucket gives its lowest and its highest sample, in time order. A figure is at most
    ``FIGURE_WIDTH_PX`` wide, so each bucket is under a pixel, and the line drawn looks
    the same. A bucket with no finite value gives one NaN, so a gap stays a gap. Written
    here: the two libraries that do this (plotly-resampler, tsdownsample) need a server
    or compiled code for what is a few lines of numpy.

    Parameters
    ----------
    t, y : ndarray
        Times (increasing) and values, of one length.
    max_points : int
        At least 2.

    Returns
    -------
    t, y : ndarray
        Unchanged if at most ``max_points`` long, else at most ``max_points``.

    Examples
    --------
    >>> t = np.arange(10.0)
    >>> decimate_min_max(t, np.sin(t), max_points=4)[0].tolist()
    [2.0, 4.0, 5.0, 8.0]
    """
    if max_points < 2:
        raise ValueError(f"max_points must be at least 2, got {max_points}")
    n = t.size
    if n <= max_points:
        return t, y
    edges = np.linspace(0, n, max_points // 2 + 1).astype(np.int64)
    keep: list[int] = []
    gaps: list[int] = []
    for a, b in itertools.pairwise(edges):
        seg = y[a:b]
        if not np.isfinite(seg).any():
            gaps.append(int(a))
            keep.append(int(a))
            continue
        lo, hi = a + int(np.nanargmin(seg)), a + int(np.nanargmax(seg))
        keep.extend(sorted({int(lo), int(hi)}))
    idx = np.asarray(keep, dtype=np.int64)
    out_y = y[idx].copy()
    out_y[np.isin(idx, gaps)] = math.nan
    return t[idx].copy(), out_y


def _xs(t: NDArray[np.float64]) -> list[float]:
    return [float(x) / 60.0 for x in t]


def _ys(v: Iterable[float]) -> list[float | None]:
    return [float(x) if math.isfinite(x) else None for x in v]


def _line(name: str, color: str, x: list[float], y: list[Any], **extra: Any) -> dict[str, Any]:
    trace: dict[str, Any] = {
        "x": x,
        "y": y,
        "name": name,
        "type": "scatter",
        "mode": "lines",
        "line": {"color": color, "width": 2},
    }
    trace.update(extra)
    return trace


def _vline(t_min: float, color: str, dash: str, width: float = 1.0) -> dict[str, Any]:
    return {
        "type": "line",
        "xref": "x",
        "yref": "paper",
        "x0": t_min,
        "x1": t_min,
        "y0": 0,
        "y1": 1,
        "line": {"color": color, "width": width, "dash": dash},
    }


def _layout(
    ytitle: str, report: Report, shapes: list[dict[str, Any]], **extra: Any
) -> dict[str, Any]:
    end_min = max(report.end_t, sum(p.duration_s for p in report.phases if p.reached)) / 60.0
    layout: dict[str, Any] = {
        "width": FIGURE_WIDTH_PX,
        "height": FIGURE_HEIGHT_PX,
        "margin": {"l": 52, "r": 16, "t": 26, "b": 36},
        "showlegend": True,
        "legend": {
            "orientation": "h",
            "x": 0,
            "xanchor": "left",
            "y": 1,
            "yanchor": "bottom",
            "font": {"size": 11},
        },
        "xaxis": {
            "title": {"text": "session time (min)", "font": {"size": 11}},
            "range": [0, max(end_min, 0.5)],
            "zeroline": False,
        },
        "yaxis": {"title": {"text": ytitle, "font": {"size": 11}}, "zeroline": False},
        "font": {"family": "system-ui, sans-serif", "size": 11},
        "paper_bgcolor": "#ffffff",
        "plot_bgcolor": "#ffffff",
        "shapes": [*_phase_shapes(report), *shapes, *_interruption(report)],
    }
    if report.interrupted_at_t is not None:
        layout["annotations"] = [
            {
                "x": report.interrupted_at_t / 60.0,
                "y": 1,
                "xref": "x",
                "yref": "paper",
                "text": "interrupted",
                "showarrow": False,
                "xanchor": "left",
                "yanchor": "top",
                "font": {"color": "#d1242f", "size": 11},
            }
        ]
    layout.update(extra)
    return layout


def _phase_shapes(report: Report) -> list[dict[str, Any]]:
    return [_vline(p.start_s / 60.0, "#d0d7de", "solid") for p in report.phases[1:] if p.reached]


def _interruption(report: Report) -> list[dict[str, Any]]:
    if report.interrupted_at_t is None:
        return []
    return [_vline(report.interrupted_at_t / 60.0, "#d1242f", "solid", 2.0)]


def _hr(report: Report) -> Figure:
    s = report.series
    end_min = max(report.end_t / 60.0, 0.5)
    ceil = report.hr_ceiling_bpm
    hr_t, hr = decimate_min_max(s.hr_1hz_t, s.hr_1hz)
    data = [
        _line("HR", "#b31b1b", _xs(hr_t), _ys(hr)),
        _line(
            "HR_T",
            "#1b1f24",
            _xs(s.t),
            _ys(s.hr_target),
            line={"color": "#1b1f24", "width": 2, "dash": "dash", "shape": "vh"},
        ),
        _line(
            "10-s mean",
            "#8c959f",
            _xs(s.t),
            _ys(s.hr),
            mode="markers",
            marker={"size": 4, "color": "#8c959f"},
        ),
        _line(
            f"ceiling {bpm_text(ceil)}",
            "#d1242f",
            [0.0, end_min],
            [ceil, ceil],
            line={"color": "#d1242f", "width": 1.5, "dash": "dot"},
        ),
    ]
    markers = [_vline(k.t / 60.0, "#116329", "dashdot", 1.5) for k in report.markers]
    return Figure("hr", "Heart rate", data, _layout("bpm", report, markers))


def _er(report: Report) -> Figure:
    s = report.series
    lo, hi = report.band
    end_min = max(report.end_t / 60.0, 0.5)
    data = [
        _line(
            "ER_T",
            "#0b5cad",
            _xs(s.t),
            _ys(s.er_target),
            line={"color": "#0b5cad", "width": 2, "shape": "hv"},
        ),
        _line(
            "ER_est", "#e36209", _xs(s.t), _ys(s.er_est), mode="lines+markers", marker={"size": 4}
        ),
        _line(
            "band",
            "#8c959f",
            [0.0, end_min],
            [lo, lo],
            line={"color": "#8c959f", "width": 1, "dash": "dot"},
        ),
        _line(
            "band high",
            "#8c959f",
            [0.0, end_min],
            [hi, hi],
            showlegend=False,
            line={"color": "#8c959f", "width": 1, "dash": "dot"},
        ),
    ]
    return Figure("er", "Exercise rate: target and estimate", data, _layout("Hz", report, []))


def _resp(report: Report) -> Figure:
    s = report.series
    data = [
        _line(
            "RespR",
            "#2da44e",
            _xs(s.t),
            _ys(s.resp_rate),
            mode="lines+markers",
            marker={"size": 4, "color": "#116329"},
        )
    ]
    return Figure("resp", "Respiration rate", data, _layout("breaths/min", report, []))


def _vo2(report: Report) -> Figure | None:
    s = report.series
    has = (
        np.isfinite(s.vo2_est).any()
        or np.isfinite(s.vo2_target).any()
        or np.isfinite(s.vo2_measured).any()
    )
    if not has:
        return None
    data = [
        _line(
            "VO2_est", "#bf3989", _xs(s.t), _ys(s.vo2_est), mode="lines+markers", marker={"size": 4}
        ),
        _line(
            "VO2 target",
            "#1b1f24",
            _xs(s.t),
            _ys(s.vo2_target),
            line={"color": "#1b1f24", "width": 2, "dash": "dash", "shape": "hv"},
        ),
    ]
    if np.isfinite(s.vo2_measured).any():
        data.append(
            _line(
                "VO2 measured (10-s)",
                "#0969da",
                _xs(s.t),
                _ys(s.vo2_measured),
                mode="markers",
                marker={"size": 5, "color": "#0969da", "symbol": "diamond"},
            )
        )
    return Figure("vo2", "Oxygen consumption", data, _layout("ml/min/kg", report, []))


def _params(report: Report) -> Figure | None:
    s = report.series
    if not any(np.isfinite(x).any() for x in (s.a1, s.a2, s.b1, s.b2)):
        return None  # no HR model identified (open-loop or VO2 protocols): no empty plot
    data = [
        _line("a1", "#0b5cad", _xs(s.t), _ys(s.a1)),
        _line("a2", "#54aeff", _xs(s.t), _ys(s.a2)),
        _line("b1", "#8250df", _xs(s.t), _ys(s.b1), yaxis="y2"),
        _line("b2", "#c297ff", _xs(s.t), _ys(s.b2), yaxis="y2"),
    ]
    marks = [_vline(float(t) / 60.0, "#6e40c9", "dot") for t in s.redesign_t]
    layout = _layout(
        "a1, a2",
        report,
        marks,
        margin={"l": 52, "r": 48, "t": 26, "b": 36},
        yaxis2={
            "title": {"text": "b1, b2", "font": {"size": 11}},
            "overlaying": "y",
            "side": "right",
            "zeroline": False,
            "showgrid": False,
            "tickmode": "auto",
        },
    )
    return Figure(
        "params", "Identified model parameters (dotted: controller redesigns)", data, layout
    )


def report_figures(report: Report) -> list[Figure]:
    """The report's figures in page order (see the module docstring)."""
    figs = [_hr(report), _er(report), _resp(report)]
    vo2 = _vo2(report)
    if vo2 is not None:
        figs.append(vo2)
    params = _params(report)
    if params is not None:
        figs.append(params)
    return figs
