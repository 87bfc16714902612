// The session's events: the markers (a list, and lines on the HR plot) and the log of
// the clinicians' actions.

import { el, fmtDuration } from "../api.js";
import { $, view } from "./state.js";

const Plotly = window.Plotly;

// one marker on the list and the HR plot, once: it can come from the page's own POST,
// from the socket (another tab's, or the runtime's on a resume) and from the session's load
export function showMarker(m) {
  if (view.markers.some((x) => x.id === m.id)) return;
  view.markers.push({ id: m.id, t: m.t, note: m.note });
  const who = m.author === "system" ? " (system)" : "";
  $("marker-list").prepend(el("li", {}, `${fmtDuration(m.t)}: ${m.note}${who}`));
  if (view.plotsReady) Plotly.relayout("hr-plot", { shapes: markerShapes() });
}

export function markerShapes() {
  return view.markers.map((m) => ({
    type: "line",
    xref: "x",
    yref: "paper",
    x0: m.t / 60,
    x1: m.t / 60,
    y0: 0,
    y1: 1,
    line: { color: "#116329", width: 1.5, dash: "dashdot" },
  }));
}

export function logEvent(text) {
  const list = $("event-list");
  list.prepend(el("li", {}, text));
  while (list.children.length > 12) list.lastChild.remove();
}
