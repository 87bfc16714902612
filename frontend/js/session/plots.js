// The session's plotly charts: HR, ER, RespR, VO2 and the identified parameters, drawn
// once (newPlot), then extended as data arrive (`push`, and `flush` every FLUSH_MS).
// The traces live in the plot divs' `.data`, so a test can read what the page shows.

import { CONFIG, bpmText } from "../api.js";
import { markerShapes } from "./events.js";
import { $, view } from "./state.js";

const Plotly = window.Plotly;

const WINDOW_MIN = 10;

const pending = { hr: null, er: null, resp: null, vo2: null, params: null };
const TRACE_COUNT = { hr: 4, er: 4, resp: 2, vo2: 2, params: 4 };
const PLOT_IDS = { hr: "hr-plot", er: "er-plot", resp: "resp-plot", vo2: "vo2-plot", params: "params-plot" };

export function push(plot, trace, t, y) {
  if (!pending[plot]) {
    const n = TRACE_COUNT[plot];
    pending[plot] = { x: Array.from({ length: n }, () => []), y: Array.from({ length: n }, () => []) };
  }
  pending[plot].x[trace].push(t / 60);
  pending[plot].y[trace].push(y === undefined ? null : y);
}

function baseLayout(ytitle, extra = {}) {
  return {
    margin: { l: 52, r: 16, t: 26, b: 36 },
    showlegend: true,
    legend: { orientation: "h", x: 0, xanchor: "left", y: 1, yanchor: "bottom", font: { size: 11 } },
    xaxis: { title: { text: "session time (min)", font: { size: 11 } }, range: [0, WINDOW_MIN], zeroline: false },
    yaxis: { title: { text: ytitle, font: { size: 11 } }, zeroline: false },
    font: { family: "system-ui, sans-serif", size: 11 },
    paper_bgcolor: "#ffffff",
    plot_bgcolor: "#ffffff",
    ...extra,
  };
}

// no mode bar: its hover styles are injected per plot as inline <style>, which the CSP
// refuses; drag still zooms and a double click resets
const PLOT_CONFIG = { displayModeBar: false, displaylogo: false, responsive: true };

function line(name, color, extra = {}) {
  return { x: [], y: [], name, type: "scatter", mode: "lines", line: { color, width: 2 }, ...extra };
}

function ceilingInfo() {
  const s = view.session;
  const age = view.subject ? view.subject.age : null;
  const dflt = age !== null ? CONFIG.hr_ceiling_fraction * (220 - age) : null;
  // the session's own ceiling when the API reports it; otherwise the rules' default
  if (s && Object.prototype.hasOwnProperty.call(s, "hr_ceiling_bpm") && s.hr_ceiling_bpm !== null) {
    return { bpm: s.hr_ceiling_bpm, note: "" };
  }
  const pct = Math.round(100 * CONFIG.hr_ceiling_fraction);
  return dflt === null ? null : { bpm: dflt, note: `· ceiling: default ${pct} % HRmax` };
}

export async function makePlots() {
  const totalMin = view.phases.reduce((a, p) => a + p.duration_s, 0) / 60;
  const ceil = ceilingInfo();
  $("ceiling-note").textContent = ceil ? ceil.note : "(ceiling unknown)";
  const [lo, hi] = view.session.band;
  await Plotly.newPlot(
    "hr-plot",
    [
      line("HR", "#b31b1b"),
      line("HR_T", "#1b1f24", { line: { color: "#1b1f24", width: 2, dash: "dash", shape: "vh" } }),
      line("10-s mean", "#8c959f", { mode: "markers", marker: { size: 4, color: "#8c959f" } }),
      line(ceil ? `ceiling ${bpmText(ceil.bpm)}` : "ceiling", "#d1242f", {
        x: ceil ? [0, totalMin] : [],
        y: ceil ? [ceil.bpm, ceil.bpm] : [],
        line: { color: "#d1242f", width: 1.5, dash: "dot" },
      }),
    ],
    baseLayout("bpm", { shapes: markerShapes() }),
    PLOT_CONFIG,
  );
  await Plotly.newPlot(
    "er-plot",
    [
      line("ER_T", "#0b5cad", { line: { color: "#0b5cad", width: 2, shape: "hv" } }),
      line("ER_est", "#e36209", { mode: "lines+markers", marker: { size: 4 } }),
      line("band", "#8c959f", {
        x: [0, totalMin],
        y: [lo, lo],
        line: { color: "#8c959f", width: 1, dash: "dot" },
      }),
      line("band high", "#8c959f", {
        x: [0, totalMin],
        y: [hi, hi],
        showlegend: false,
        line: { color: "#8c959f", width: 1, dash: "dot" },
      }),
    ],
    baseLayout("Hz"),
    PLOT_CONFIG,
  );
  await Plotly.newPlot(
    "resp-plot",
    [
      line("RespR", "#2da44e"),
      line("at ticks", "#116329", { mode: "markers", marker: { size: 4, color: "#116329" } }),
    ],
    baseLayout("breaths/min"),
    PLOT_CONFIG,
  );
  await Plotly.newPlot(
    "params-plot",
    [
      line("a1", "#0b5cad"),
      line("a2", "#54aeff"),
      line("b1", "#8250df", { yaxis: "y2" }),
      line("b2", "#c297ff", { yaxis: "y2" }),
    ],
    baseLayout("a1, a2", {
      margin: { l: 52, r: 48, t: 26, b: 36 },
      yaxis2: { title: { text: "b1, b2", font: { size: 11 } }, overlaying: "y", side: "right", zeroline: false },
      shapes: [],
    }),
    PLOT_CONFIG,
  );
}

// drawn only once shown: plotly sizes a plot from its card, which has no size while hidden
export async function makeVo2Plot() {
  await Plotly.newPlot(
    "vo2-plot",
    [
      line("VO2_est", "#bf3989", { mode: "lines+markers", marker: { size: 4 } }),
      line("VO2 target", "#1b1f24", { line: { color: "#1b1f24", width: 2, dash: "dash", shape: "hv" } }),
    ],
    baseLayout("ml/min/kg"),
    PLOT_CONFIG,
  );
  view.vo2Ready = true;
  flush();
}

function xRange() {
  const now = (view.sessionT ?? 0) / 60;
  return [Math.max(0, now - WINDOW_MIN), Math.max(WINDOW_MIN, now + 0.2)];
}

export function flush() {
  if (!view.plotsReady) return;
  for (const [plot, data] of Object.entries(pending)) {
    if (!data || (plot === "vo2" && !view.vo2Ready)) continue;
    pending[plot] = null;
    const idx = [];
    const xs = [];
    const ys = [];
    data.x.forEach((x, i) => {
      if (x.length) {
        idx.push(i);
        xs.push(x);
        ys.push(data.y[i]);
      }
    });
    if (idx.length) Plotly.extendTraces(PLOT_IDS[plot], { x: xs, y: ys }, idx);
  }
  const range = xRange();
  for (const [plot, id] of Object.entries(PLOT_IDS)) {
    if (plot === "vo2" && !view.vo2Ready) continue;
    const div = $(id);
    if (view.wholeSession) {
      if (!div.layout.xaxis.autorange) Plotly.relayout(div, { "xaxis.autorange": true });
    } else {
      const cur = div.layout.xaxis.range || [];
      if (Math.abs((cur[0] ?? -1) - range[0]) > 0.005 || Math.abs((cur[1] ?? -1) - range[1]) > 0.005) {
        Plotly.relayout(div, { "xaxis.range": range });
      }
    }
  }
}

export function redesignShapes() {
  return view.redesigns.map((t) => ({
    type: "line",
    xref: "x",
    yref: "paper",
    x0: t / 60,
    x1: t / 60,
    y0: 0,
    y1: 1,
    line: { color: "#6e40c9", width: 1, dash: "dot" },
  }));
}
