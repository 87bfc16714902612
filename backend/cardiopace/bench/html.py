"""The controller benchmark as a self-contained page (``cardiopace bench --html FILE``).

For each variant (clean, noisy, human, ...) a table of the cases (subject × exercise) by
controller with the RMSE (bpm) and its ratio to the floor of docs/thesis.md; then, per
case, a bar chart of the RMSE of each controller in each variant with the floor as a dashed
line; and, when given, the cohort summary (median and 95th percentile RMSE per controller).
Rows are :class:`cardiopace.bench.closed_loop.BenchRow` objects or their ``as_dict()`` form (the
``cases`` list of ``cardiopace bench --json``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from html import escape
from typing import Any

from cardiopace.reports.figures import FIGURE_WIDTH_PX, Figure
from cardiopace.reports.html import fmt, page_html
from cardiopace.science.errors import InvalidInputError

__all__ = ["bench_report_html"]

_COLORS = ["#0b5cad", "#e36209", "#2da44e", "#8250df", "#bf3989", "#8c959f"]
_NEEDED = ("subject", "exercise", "variant", "controller", "rmse_bpm", "floor_bpm")


def _as_dict(row: Any) -> dict[str, Any]:
    d = row.as_dict() if hasattr(row, "as_dict") else dict(row)
    missing = [k for k in _NEEDED if k not in d]
    if missing:
        raise InvalidInputError(f"rows must hold {', '.join(_NEEDED)}; missing {missing}")
    return dict(d)


def _num(x: Any) -> float:
    return math.nan if x is None else float(x)


def _case(d: Mapping[str, Any]) -> str:
    return f"{d['subject']} {d['exercise']}"


def _ordered(values: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(values))


def bench_report_html(
    rows: Sequence[Any],
    *,
    cohort_summary: Sequence[Mapping[str, Any]] | None = None,
    title: str = "cardiopace controller benchmark",
    note: str = "",
) -> str:
    """The benchmark page (see the module docstring).

    Parameters
    ----------
    rows : sequence of BenchRow or dict
        At least one.
    cohort_summary : sequence of dict, optional
        :func:`cardiopace.bench.closed_loop.summarise_cohort` output.
    title : str
    note : str
        Plain text under the title (e.g. the command line and seed).

    Returns
    -------
    str
        The page.

    Raises
    ------
    InvalidInputError
        No rows, or rows without the benchmark's fields.
    """
    if not rows:
        raise InvalidInputError("rows must hold at least one benchmark row, got none")
    t = _Table([_as_dict(r) for r in rows])
    parts = [f"<header><h1>{escape(title)}</h1>"]
    if note:
        parts.append(f'<p class="sub">{escape(note)}</p>')
    parts.append(
        '<p class="sub">RMSE of HR against HR_T over the whole run, bpm; in brackets the ratio '
        "to the floor (the noise-free RMSE of the best-known open-loop ER sequence, with full "
        "knowledge of plant and profile; docs/thesis.md). Lower is better; 1.00× is the floor."
        "</p></header>"
    )
    parts += [_variant_table(t, v) for v in t.variants]
    if cohort_summary:
        parts.append(_cohort_table(cohort_summary))
    figs = [_case_figure(t, i, case) for i, case in enumerate(t.cases)]
    parts.append('<section class="figures"><h2>Cases</h2><!--figures--></section>')
    return page_html(title, "".join(parts), figs)


class _Table:
    """The rows by (case, variant, controller), in the order they first appear."""

    def __init__(self, ds: Sequence[dict[str, Any]]) -> None:
        self.cases = _ordered([_case(d) for d in ds])
        self.variants = _ordered([str(d["variant"]) for d in ds])
        self.ctrls = _ordered([str(d["controller"]) for d in ds])
        self.by = {(_case(d), str(d["variant"]), str(d["controller"])): d for d in ds}
        self.floor = {_case(d): _num(d["floor_bpm"]) for d in ds}


def _variant_table(t: _Table, v: str) -> str:
    """One variant's table: RMSE and ratio to the floor, case by controller."""
    head = "".join(f'<th class="n">{escape(c)}</th>' for c in t.ctrls)
    body = []
    for case in t.cases:
        cells = []
        for c in t.ctrls:
            d = t.by.get((case, v, c))
            if d is None:
                cells.append('<td class="n">—</td>')
                continue
            rmse = _num(d["rmse_bpm"])
            ratio = rmse / t.floor[case] if t.floor[case] else math.nan
            cells.append(f'<td class="n">{fmt(rmse, 2)} ({fmt(ratio, 2)}×)</td>')
        body.append(
            f"<tr><td>{escape(case)}</td><td class='n'>{fmt(t.floor[case], 2)}</td>"
            + "".join(cells)
            + "</tr>"
        )
    return (
        f"<section><h2>Variant: {escape(v)}</h2><table><thead><tr><th>Case</th>"
        f'<th class="n">Floor (bpm)</th>{head}</tr></thead><tbody>{"".join(body)}'
        "</tbody></table></section>"
    )


def _cohort_table(cohort_summary: Sequence[Mapping[str, Any]]) -> str:
    """The cohort summary's table, one row per controller."""
    crow = "".join(
        f"<tr><td>{escape(str(c['controller']))}</td><td class='n'>{c.get('runs', '—')}</td>"
        f"<td class='n'>{fmt(_num(c.get('rmse_median_bpm')), 2)}</td>"
        f"<td class='n'>{fmt(_num(c.get('rmse_p95_bpm')), 2)}</td>"
        f"<td class='n'>{fmt(_num(c.get('overshoot_median_pct')), 1)}</td>"
        f"<td class='n'>{fmt(_num(c.get('overshoot_p95_pct')), 1)}</td>"
        f"<td class='n'>{c.get('unstable', '—')}</td>"
        f"<td class='n'>{c.get('out_of_band', '—')}</td>"
        f"<td class='n'>{c.get('rejected_designs', '—')}</td></tr>"
        for c in cohort_summary
    )
    return (
        "<section><h2>Cohort</h2><table><thead><tr><th>Controller</th>"
        '<th class="n">Runs</th><th class="n">RMSE median (bpm)</th>'
        '<th class="n">RMSE p95 (bpm)</th><th class="n">Overshoot median (%)</th>'
        '<th class="n">Overshoot p95 (%)</th><th class="n">Unstable</th>'
        '<th class="n">Out of band</th><th class="n">Rejected designs</th></tr></thead>'
        f"<tbody>{crow}</tbody></table></section>"
    )


def _case_figure(t: _Table, i: int, case: str) -> Figure:
    """One case's bar chart: RMSE of each controller in each variant, the floor dashed."""
    data: list[dict[str, Any]] = []
    for j, v in enumerate(t.variants):
        ys = []
        for c in t.ctrls:
            d = t.by.get((case, v, c))
            r = _num(d["rmse_bpm"]) if d is not None else math.nan
            ys.append(r if math.isfinite(r) else None)
        data.append(
            {
                "type": "bar",
                "name": v,
                "x": t.ctrls,
                "y": ys,
                "marker": {"color": _COLORS[j % len(_COLORS)]},
            }
        )
    fl = t.floor[case]
    layout = {
        "width": FIGURE_WIDTH_PX,
        "height": 260,
        "barmode": "group",
        "margin": {"l": 52, "r": 16, "t": 26, "b": 60},
        "legend": {"orientation": "h", "x": 0, "y": 1, "yanchor": "bottom"},
        "yaxis": {"title": {"text": "RMSE (bpm)"}, "rangemode": "tozero"},
        "font": {"family": "system-ui, sans-serif", "size": 11},
        "paper_bgcolor": "#ffffff",
        "plot_bgcolor": "#ffffff",
        "shapes": (
            [
                {
                    "type": "line",
                    "xref": "paper",
                    "x0": 0,
                    "x1": 1,
                    "y0": fl,
                    "y1": fl,
                    "line": {"color": "#d1242f", "dash": "dash", "width": 1.5},
                }
            ]
            if math.isfinite(fl)
            else []
        ),
    }
    return Figure(
        f"case{i}", f"{case}: RMSE by controller (dashed: floor {fl:.2f} bpm)", data, layout
    )
