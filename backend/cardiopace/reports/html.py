"""The self-contained HTML report: one file, plotly.js embedded, no network.

The page holds a header (subject, session, state: an interrupted or stopped session says so
at the top, with the time), the subject and session tables, the protocol, the metrics per
phase and for the whole session, the controller's redesigns, data completeness, measured
VO2 when attached, the alarm and marker timeline, the figures and the metric definitions.
Print CSS lays it out on A4 (:mod:`cardiopace.reports.pdf` prints it).

plotly.js comes from the installed ``plotly`` package (:func:`plotly.offline.get_plotlyjs`);
the figures are drawn in the page from their JSON, as SVG, and the body gets
``data-plots-ready="1"`` once every figure is drawn (the PDF printer waits for it).
"""

from __future__ import annotations

import datetime as dt
import functools
import json
import math
from collections.abc import Sequence
from html import escape
from typing import Any

from cardiopace.reports.figures import Figure, report_figures
from cardiopace.reports.metrics import (
    HR_TOL_BPM,
    NOMINAL_RATE_HZ,
    VO2_TOL_FRACTION,
    BlockMetrics,
    bpm_text,
)
from cardiopace.reports.model import Report
from cardiopace.runtime.clock import mmss
from cardiopace.science.safety_types import CEILING_FRACTION

__all__ = ["BASE_CSS", "fmt", "mmss", "page_html", "report_html", "utc"]

BASE_CSS = """
:root { color-scheme: light; }
* { box-sizing: border-box; }
body { font: 13px/1.4 system-ui, sans-serif; color: #1b1f24; margin: 0 auto; max-width: 860px;
  padding: 16px; background: #fff; }
h1 { font-size: 20px; margin: 0 0 4px; }
h2 { font-size: 15px; margin: 18px 0 6px; border-bottom: 1px solid #d0d7de; padding-bottom: 2px; }
h3 { font-size: 13px; margin: 10px 0 4px; }
p { margin: 4px 0; }
.sub { color: #57606a; }
table { border-collapse: collapse; width: 100%; margin: 4px 0 8px; font-size: 12px; }
th, td { border: 1px solid #d0d7de; padding: 2px 5px; text-align: left; vertical-align: top; }
th { background: #f6f8fa; font-weight: 600; }
td.n, th.n { text-align: right; font-variant-numeric: tabular-nums; }
td.n { white-space: nowrap; }
table.kv th { width: 32%; }
.grid { display: grid; grid-template-columns: 1fr 1fr; gap: 0 14px; }
.banner { border: 2px solid #d1242f; background: #ffebe9; color: #82071e; padding: 6px 10px;
  margin: 8px 0; font-weight: 600; }
.banner.stopped { border-color: #9a6700; background: #fff8c5; color: #4d2d00; }
.badge { display: inline-block; padding: 0 6px; border-radius: 8px; font-size: 12px;
  border: 1px solid #8c959f; }
.prio-high { color: #82071e; font-weight: 600; }
.prio-medium { color: #9a6700; }
.fig { margin: 6px 0 10px; break-inside: avoid; page-break-inside: avoid; }
.fig h3 { margin-bottom: 0; }
.plot { width: 700px; height: 250px; }
.defs { font-size: 11px; color: #3d444d; }
.defs dt { font-weight: 600; }
.defs dd { margin: 0 0 3px 12px; }
@page { size: A4; }
@media print {
  body { max-width: none; padding: 0; font-size: 10.5px; }
  h2 { break-after: avoid; page-break-after: avoid; }
  table { font-size: 9.5px; break-inside: auto; }
  tr { break-inside: avoid; page-break-inside: avoid; }
  thead { display: table-header-group; }
  section { break-inside: auto; }
}
"""
"""The report pages' shared style (screen and print)."""

_DRAW = """
(function () {
  const figs = JSON.parse(document.getElementById("figures-json").textContent);
  const config = { displayModeBar: false, displaylogo: false, responsive: false };
  Promise.all(figs.map((f) => Plotly.newPlot(f.key + "-plot", f.data, f.layout, config)))
    .then(() => { document.body.dataset.plotsReady = "1"; })
    .catch((err) => { console.error("plot failed: " + err); });
})();
"""


@functools.cache
def _plotly_js() -> str:
    from plotly.offline import get_plotlyjs

    js: str = get_plotlyjs()
    return js


def fmt(x: float | None, digits: int = 2, unit: str = "") -> str:
    """``x`` with ``digits`` decimals (and `` unit``); an em dash for None or NaN."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    if isinstance(x, float) and math.isinf(x):
        return "not reached"
    s = f"{x:.{digits}f}"
    return f"{s} {unit}" if unit else s


def utc(x: dt.datetime | None) -> str:
    """A UTC timestamp as ``YYYY-MM-DD HH:MM:SS UTC``."""
    if x is None:
        return "—"
    return x.astimezone(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _json_for_script(obj: Any) -> str:
    text = json.dumps(obj, allow_nan=False, separators=(",", ":"))
    # inside <script>: no "</script>", no "<!--"
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _figures_html(figs: Sequence[Figure]) -> str:
    parts = []
    for f in figs:
        parts.append(
            f'<div class="fig"><h3>{escape(f.title)}</h3>'
            f'<div class="plot" id="{escape(f.key)}-plot"></div></div>'
        )
    spec = [{"key": f.key, "data": f.data, "layout": f.layout} for f in figs]
    return (
        "".join(parts)
        + f'<script type="application/json" id="figures-json">{_json_for_script(spec)}</script>'
    )


def page_html(title: str, body: str, figs: Sequence[Figure] = (), css: str = "") -> str:
    """A complete self-contained page: ``body`` (HTML), the figures and plotly.js inline.

    Parameters
    ----------
    title : str
        Plain text (escaped here).
    body : str
        HTML of the page's content; the figures' divs go where ``body`` holds
        ``<!--figures-->``, else at its end.
    figs : sequence of Figure
    css : str
        Extra style.
    """
    fig_html = _figures_html(figs) if figs else ""
    body = body.replace("<!--figures-->", fig_html) if "<!--figures-->" in body else body + fig_html
    scripts = f"<script>{_plotly_js()}</script><script>{_DRAW}</script>" if figs else ""
    body_tag = "<body>" if figs else '<body data-plots-ready="1">'
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{escape(title)}</title><style>{BASE_CSS}{css}</style></head>"
        f"{body_tag}{body}{scripts}</body></html>"
    )


def _kv(rows: Sequence[tuple[str, str]]) -> str:
    cells = "".join(f"<tr><th>{escape(k)}</th><td>{v}</td></tr>" for k, v in rows)
    return f'<table class="kv"><tbody>{cells}</tbody></table>'


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], numeric: set[int]) -> str:
    def cls(i: int) -> str:
        return ' class="n"' if i in numeric else ""

    th = "".join(f"<th{cls(i)}>{h}</th>" for i, h in enumerate(head))
    body = "".join(
        "<tr>" + "".join(f"<td{cls(i)}>{c}</td>" for i, c in enumerate(r)) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _state_banner(r: Report) -> str:
    if r.state == "interrupted":
        t = r.interrupted_at_t
        missed = [p.name for p in r.phases if not p.reached or p.run_s < p.duration_s]
        rest = f" Phases cut short or not run: {escape(', '.join(missed))}." if missed else ""
        return (
            f'<div class="banner">INTERRUPTED at session time {mmss(t)} '
            f"({utc(r.interrupted_at)}): the session ended without finishing or being stopped "
            f"(server shutdown or crash); no data after this time.{rest}</div>"
        )
    if r.state == "stopped":
        who = f" by {escape(r.stopped_by)}" if r.stopped_by else ""
        return (
            f'<div class="banner stopped">STOPPED{who} at session time {mmss(r.end_t)} '
            f"before the protocol's end.</div>"
        )
    if r.state not in ("finished",):
        return f'<div class="banner stopped">Session state: {escape(r.state)}.</div>'
    return ""


def _target_text(r: Report, target: float | None, unit: str) -> str:
    if target is None:
        return "—"
    digits = 3 if unit == "Hz" else 0 if unit == "bpm" else 1
    return escape(fmt(target, digits, unit))


def _metric_rows(r: Report, blocks: Sequence[BlockMetrics]) -> list[list[str]]:
    unit = r.metrics.unit
    rows = []
    for b in blocks:
        target = "—" if b.target is None else _target_text(r, b.target, r.phases[1].target_unit)
        zone = (
            "—"
            if math.isnan(b.zone_fraction)
            else f"{mmss(b.time_in_zone_s)} ({b.zone_fraction * 100:.0f} %)"
        )
        er_range = "—" if math.isnan(b.er_t_min) else f"{b.er_t_min:.3f}–{b.er_t_max:.3f}"
        limits = "—" if math.isnan(b.at_limits_fraction) else f"{b.at_limits_fraction * 100:.0f} %"
        reach = b.time_to_target_s
        rows.append(
            [
                escape(b.label),
                target,
                escape(fmt(b.e_rms, 2, unit if not math.isnan(b.e_rms) else "")),
                fmt(b.d_er_rms, 4),
                fmt(b.r_er, 2),
                fmt(b.overshoot_pct, 1),
                "not reached"
                if math.isinf(reach)
                else mmss(reach)
                if not math.isnan(reach)
                else "—",
                zone,
                er_range,
                limits,
            ]
        )
    return rows


def _metrics_html(r: Report) -> str:
    ms = r.metrics
    head = [
        "Phase",
        "Target",
        f"e<sub>rms</sub> ({escape(ms.tracked)})",
        "ΔER<sub>T,rms</sub> (Hz)",
        "R(ER<sub>T</sub>, ER<sub>est</sub>)",
        "Over&shy;shoot (%)",
        "Time to target",
        "Time in zone",
        "ER<sub>T</sub> range (Hz)",
        "At band limits",
    ]
    rows = _metric_rows(r, [*ms.phases, ms.whole])
    if rows:
        rows[-1] = [f"<b>{c}</b>" for c in rows[-1]]
    tol = (
        f"±{HR_TOL_BPM:g} bpm"
        if ms.tracked == "HR"
        else f"±{VO2_TOL_FRACTION * 100:g} % of the target"
        if ms.tracked == "VO2"
        else "no target (open loop)"
    )
    out = [
        _table(head, rows, numeric=set(range(2, 10))),
        f'<p class="sub">Target zone: {escape(tol)}. Whole session: every control phase '
        "(the rest excluded); its overshoot is the largest of the phases'.</p>",
        "<h3>Controller</h3>",
        _kv(
            [
                ("Controller", escape(r.controller)),
                ("Redesigns", str(ms.redesigns)),
                ("Rejected designs", str(ms.rejected_designs)),
            ]
        ),
    ]
    if ms.vo2_attached:
        w = ms.whole
        vo2_rows = [
            [escape(b.label), fmt(b.vo2_rmse, 2), fmt(b.vo2_fit_pct, 1), str(b.vo2_n)]
            for b in [*ms.phases, w]
        ]
        out += [
            "<h3>Measured VO2 (gas analyser) against VO2<sub>est</sub></h3>",
            _table(["Phase", "RMSE (ml/min/kg)", "Fit (%)", "10-s ticks"], vo2_rows, {1, 2, 3}),
        ]
    return "".join(out)


def _completeness_html(r: Report) -> str:
    names = {
        "hr": "HR (1 Hz)",
        "rr": "R-R intervals",
        "acc": "Accelerometer",
        "resp": "Respiratory belt",
        "er": "ER estimate",
    }
    rows = [
        [
            escape(names.get(c.stream, c.stream)),
            str(c.received),
            "—" if c.expected is None else f"{c.expected:.0f}",
            "—" if math.isnan(c.ratio) else f"{c.ratio * 100:.1f} %",
            escape(c.basis),
        ]
        for c in r.metrics.completeness
    ]
    return _table(
        ["Stream", "Received", "Expected", "Completeness", "Expected from"], rows, {1, 2, 3}
    ) + (
        f'<p class="sub">Duration {mmss(r.end_t)} (last logged time). Nominal rates: '
        + escape(", ".join(f"{k} {v:g} Hz" for k, v in NOMINAL_RATE_HZ.items()))
        + "; R-R: one per beat.</p>"
    )


def _timeline_html(r: Report) -> str:
    items: list[tuple[float, list[str]]] = []
    for a in r.alarms:
        cleared = mmss(a.cleared_t) if a.cleared_t is not None else "—"
        items.append(
            (
                a.t,
                [
                    mmss(a.t),
                    f'<span class="prio-{escape(a.priority)}">alarm ({escape(a.priority)})</span>',
                    escape(a.kind),
                    escape(a.message),
                    cleared,
                ],
            )
        )
    for k in r.markers:
        items.append((k.t, [mmss(k.t), "marker", escape(k.author), escape(k.note), "—"]))
    for act in r.actions:
        what = "loop switched on" if act.kind == "loop_on" else "loop switched off: advisory"
        items.append((act.t, [mmss(act.t), "loop", escape(act.who), what, "—"]))
    if r.interrupted_at_t is not None:
        items.append(
            (
                r.interrupted_at_t,
                [
                    mmss(r.interrupted_at_t),
                    '<span class="prio-high">interruption</span>',
                    "interrupted",
                    "no data after this time",
                    "—",
                ],
            )
        )
    cues = _cues_text(r)
    if not items:
        return f"{cues}<p>No alarms and no markers.</p>"
    items.sort(key=lambda x: x[0])
    return cues + _table(
        ["Time", "Type", "Kind / author", "Message", "Cleared"], [i[1] for i in items], {0}
    )


def _cues_text(r: Report) -> str:
    """How many control ticks cued the subject: a session run in advisory mode (the loop
    off) reads very differently from one the subject followed."""
    n, k = r.cues_logged, r.cues_delivered
    if n == 0:
        return ""
    if k == 0:
        return (
            '<p class="banner stopped">The loop was never on: none of the '
            f"{n} control ticks cued the subject (advisory only). The tracking figures "
            "describe the subject's own pacing, not the controller's.</p>"
        )
    if k == n:
        return f"<p>Every one of the {n} control ticks cued the subject (the loop on).</p>"
    return (
        f"<p>{k} of the {n} control ticks cued the subject; the other {n - k} were "
        "advisory (the loop off) or held back.</p>"
    )


def _protocol_html(r: Report) -> str:
    rows = []
    for i, p in enumerate(r.phases):
        target = "rest" if i == 0 else _target_text(r, p.target, p.target_unit)
        if p.bit is not None:
            target += f" (bit {p.bit})"
        ran = "not reached" if not p.reached else mmss(p.run_s)
        rows.append([str(i), escape(p.name), mmss(p.start_s), mmss(p.duration_s), target, ran])
    return _table(["#", "Phase", "Start", "Duration", "Target", "Ran"], rows, {0, 2, 3, 5})


def _definitions() -> str:
    defs = [
        (
            "e_rms",
            "√mean((target − value)²) over the phase's 10-s ticks: HR against HR_T (bpm) "
            "in an HR protocol, VO2_est against VO2_T (ml/min/kg) in a VO2 protocol.",
        ),
        ("ΔER_T,rms", "√(Σ(ER_T[t] − ER_T[t−1])² / (N − 1)): the cue's smoothness (thesis)."),
        (
            "R(ER_T, ER_est)",
            "Pearson correlation of the cue and the measured exercise rate: "
            "how well the subject followed the cue (thesis).",
        ),
        (
            "Overshoot",
            "Largest excursion past the phase's target in the step's direction, in % "
            "of the step from the value at the phase's start.",
        ),
        ("Time to target", "From the phase's start to the first tick inside the target zone."),
        ("Time in zone", "Ticks inside the target zone × 10 s (and their share of the ticks)."),
        ("At band limits", "Share of the ticks whose ER_T is within 0.001 Hz of a band edge."),
        ("Completeness", "Samples received over expected (duration × nominal rate)."),
        (
            "VO2 fit",
            "(1 − ‖y − ŷ‖ / ‖y − mean y‖) × 100 % of measured VO2 (10-s means) y "
            "against VO2_est ŷ.",
        ),
    ]
    items = "".join(f"<dt>{escape(k)}</dt><dd>{escape(v)}</dd>" for k, v in defs)
    return f'<dl class="defs">{items}</dl>'


def report_html(report: Report) -> str:
    """The session report as one self-contained HTML page (see the module docstring).

    Parameters
    ----------
    report : Report
        From :func:`cardiopace.reports.model.build_report`.

    Returns
    -------
    str
        The page, UTF-8 text.
    """
    r = report
    s = r.subject
    ceiling = f"{bpm_text(r.hr_ceiling_bpm)} bpm" + (
        f" (default {round(100 * CEILING_FRACTION)} % HRmax)" if r.ceiling_is_default else ""
    )
    subject = _kv(
        [
            ("Name", escape(str(s["name"]))),
            ("Age", f"{s['age']} years"),
            ("Sex", escape(str(s["sex"]))),
            ("Mass / height", f"{fmt(s['mass_kg'], 1)} kg / {fmt(s['height_cm'], 0)} cm"),
            ("HR_rest (this session)", escape(fmt(r.hr_rest, 1, "bpm"))),
            ("RespR_rest (this session)", escape(fmt(r.resp_rest, 1, "breaths/min"))),
            ("HR ceiling", escape(ceiling)),
        ]
    )
    dev_cfg = ", ".join(f"{k}={v}" for k, v in sorted(r.device.config.items()))
    session = _kv(
        [
            ("Session", f"#{r.session_id}"),
            ("State", f'<span class="badge">{escape(r.state)}</span>'),
            ("Exercise", f"{escape(r.exercise)} (band {r.band[0]:g}–{r.band[1]:g} Hz)"),
            ("Protocol", f"{escape(r.protocol)} ({escape(r.mode)})"),
            ("Controller", escape(r.controller)),
            (
                "Device",
                escape(r.device.name)
                + (f' <span class="sub">{escape(dev_cfg)}</span>' if dev_cfg else ""),
            ),
            ("Started", utc(r.started_at)),
            ("Ended", utc(r.ended_at)),
            (
                "Duration (session time)",
                mmss(r.end_t)
                + (f" (simulated at {r.time_scale:g}× speed)" if r.time_scale != 1.0 else ""),
            ),
        ]
    )
    title = f"Session {r.session_id} · {s['name']}"
    body = (
        f"<header><h1>{escape(title)}</h1>"
        f'<p class="sub">cardiopace session report · {escape(r.exercise)} · '
        f"{escape(r.protocol)} · started {utc(r.started_at)}</p></header>"
        f"{_state_banner(r)}"
        f'<section><div class="grid"><div><h2>Subject</h2>{subject}</div>'
        f"<div><h2>Session</h2>{session}</div></div></section>"
        f"<section><h2>Protocol</h2>{_protocol_html(r)}</section>"
        f"<section><h2>Metrics</h2>{_metrics_html(r)}</section>"
        f"<section><h2>Data completeness</h2>{_completeness_html(r)}</section>"
        f"<section><h2>Alarms, markers and the loop</h2>{_timeline_html(r)}</section>"
        '<section class="figures"><h2>Figures</h2>'
        '<p class="sub">Time in minutes of session time; grey lines: phase changes'
        + (", red line: the interruption" if r.interrupted_at_t is not None else "")
        + "; dash-dotted green lines: markers.</p><!--figures--></section>"
        f"<section><h2>Definitions</h2>{_definitions()}</section>"
    )
    return page_html(f"cardiopace · {title}", body, report_figures(r))
