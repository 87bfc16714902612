// The live session: /ws/sessions/{id}/live (backfill, then samples, ticks, alarms, ...)
// drawn with plotly (newPlot once, extendTraces as data arrive), the cue as the subject
// sees it, alarms with acknowledgement, a stale-data banner, the session controls, a
// marker, and the links of the subject screen and the phone page.
//
// The traces live in the plot divs' `.data`, so a test can read what the page shows.
// The VO2 plot (VO2_est and its target, ml/min/kg) shows once a tick carries either; a
// PRBS session's current bit shows in the facts line.

import {
  ApiError,
  CONFIG,
  CONTROLLERS,
  CUE_TEXT,
  EXERCISES,
  STATE_TEXT,
  api,
  bpmText,
  el,
  flash,
  fmt,
  fmtDuration,
  fmtEr,
  initHeader,
  phaseAt,
  requireClinician,
  showError,
} from "./api.js";

const Plotly = window.Plotly;
const $ = (id) => document.getElementById(id);

const STALE_MS = 3000;
const FLUSH_MS = 250;
const WINDOW_MIN = 10;
const IN_RANGE_BPM = 5;
const REFUSED = new Set([4401, 4403, 4404]);
const PRIORITY_RANK = { high: 0, medium: 1, low: 2 };
const ENDED = new Set(["finished", "stopped"]);

const sid = Number((location.pathname.match(/^\/sessions\/(\d+)/) || [])[1]);

const view = {
  session: null,
  subject: null,
  state: null,
  loopOn: false,
  exercise: "cycling",
  phases: [],
  sessionT: null, // latest session time seen, s
  lastTick: null,
  lastHr: null,
  lastResp: null,
  hasVo2: false, // a tick carried vo2_est or vo2_target: the VO2 plot is shown
  vo2Ready: false, // the VO2 plot is drawn (its points wait in `pending` until then)
  prbs: false, // a PRBS session (by its protocol, or a tick carrying prbs_bit)
  wholeSession: false,
  ticksSeen: new Set(),
  hrLastT: -Infinity,
  respLastT: -Infinity,
  redesigns: [],
  markers: [],
  stored: new Map(), // alarm id -> stored alarm (GET /api/sessions/{id})
  active: new Map(), // kind -> live alarm
  liveClears: new Map(), // clearKey(kind, raised t) -> session time it was cleared
  plotsReady: false,
  inbox: [],
  lastMsgWall: performance.now(),
  ended: false,
  gone: false,
};

// -- plots ---------------------------------------------------------------------------

const pending = { hr: null, er: null, resp: null, vo2: null, params: null };
const TRACE_COUNT = { hr: 4, er: 4, resp: 2, vo2: 2, params: 4 };
const PLOT_IDS = { hr: "hr-plot", er: "er-plot", resp: "resp-plot", vo2: "vo2-plot", params: "params-plot" };
// the controllers the server names in the modes without an HR controller
const MODE_CONTROLLERS = {
  "prbs-open-loop": "none (PRBS, open loop)",
  "vo2-sbf": "VO2 self-biofeedback (±5 %)",
  "vo2-model": "VO2 model-based control",
};

function push(plot, trace, t, y) {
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

async function makePlots() {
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
async function makeVo2Plot() {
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

function flush() {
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

function redesignShapes() {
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

// one marker on the list and the HR plot, once: it can come from the page's own POST,
// from the socket (another tab's, or the runtime's on a resume) and from the session's load
function showMarker(m) {
  if (view.markers.some((x) => x.id === m.id)) return;
  view.markers.push({ id: m.id, t: m.t, note: m.note });
  const who = m.author === "system" ? " (system)" : "";
  $("marker-list").prepend(el("li", {}, `${fmtDuration(m.t)}: ${m.note}${who}`));
  if (view.plotsReady) Plotly.relayout("hr-plot", { shapes: markerShapes() });
}

function markerShapes() {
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

// -- messages ------------------------------------------------------------------------

function onTick(row) {
  if (row.tick !== undefined && row.tick !== null) {
    if (view.ticksSeen.has(row.tick)) return;
    view.ticksSeen.add(row.tick);
  }
  const t = row.t;
  push("hr", 1, t, row.hr_target);
  push("hr", 2, t, row.hr);
  push("er", 0, t, row.er_target);
  push("er", 1, t, row.er_est);
  push("resp", 1, t, row.resp_rate);
  if (!view.hasVo2 && (Number.isFinite(row.vo2_est) || Number.isFinite(row.vo2_target))) showVo2();
  if (view.hasVo2) {
    push("vo2", 0, t, row.vo2_est);
    push("vo2", 1, t, row.vo2_target);
  }
  if (row.prbs_bit === 0 || row.prbs_bit === 1) view.prbs = true;
  if (row.a1 !== undefined && row.a1 !== null) {
    push("params", 0, t, row.a1);
    push("params", 1, t, row.a2);
    push("params", 2, t, row.b1);
    push("params", 3, t, row.b2);
  }
  if (row.gamma !== null && row.gamma !== undefined) {
    view.redesigns.push(t);
    $("redesigns").textContent = String(view.redesigns.length);
    if (view.plotsReady) Plotly.relayout("params-plot", { shapes: redesignShapes() });
  }
  if (!view.lastTick || t >= view.lastTick.t) view.lastTick = row;
  if (view.sessionT === null || t > view.sessionT) view.sessionT = t;
  if (row.loop_on !== undefined) view.loopOn = row.loop_on;
}

function showVo2() {
  view.hasVo2 = true;
  $("vo2-card").hidden = false;
  $("n-vo2-label").hidden = false;
  $("n-vo2").hidden = false;
  if (view.plotsReady) makeVo2Plot();
}

function onSamples(msg) {
  for (const [t, v] of msg.hr || []) {
    if (t <= view.hrLastT) continue; // a reconnect may repeat what we have
    view.hrLastT = t;
    push("hr", 0, t, v);
    // a second without a valid HR is shown as such, never as the last good value
    view.lastHr = v;
  }
  for (const [t, v] of msg.resp || []) {
    if (t <= view.respLastT) continue;
    view.respLastT = t;
    push("resp", 0, t, v);
    view.lastResp = v;
  }
  if (Number.isFinite(msg.t) && (view.sessionT === null || msg.t > view.sessionT)) view.sessionT = msg.t;
}

function setState(state) {
  if (!state || state === view.state) return;
  const wasRunning = view.state === "running";
  view.state = state;
  // a session that just started has not had time to send anything yet
  if (state === "running" && !wasRunning) view.lastMsgWall = performance.now();
  if (ENDED.has(state)) {
    view.ended = true;
    if (ws && ws.readyState === WebSocket.OPEN) connStatus("session ended: no live data");
  }
}

function onAlarm(msg) {
  if (msg.action === "raised") {
    view.active.set(msg.kind, msg);
  } else if (msg.action === "cleared") {
    const cur = view.active.get(msg.kind);
    if (cur) view.liveClears.set(clearKey(msg.kind, cur.t), msg.t);
    view.active.delete(msg.kind);
  }
  renderAlarms();
  scheduleAlarmRefresh(300);
}

function logEvent(text) {
  const list = $("event-list");
  list.prepend(el("li", {}, text));
  while (list.children.length > 12) list.lastChild.remove();
}

function handle(msg) {
  switch (msg.type) {
    case "backfill": {
      const snap = msg.session;
      setState(snap ? snap.state : msg.state);
      for (const row of msg.log || []) onTick(row);
      // the markers stored while the socket was away (a resume's, another tab's)
      for (const m of msg.markers || []) showMarker(m);
      if (snap) {
        view.loopOn = snap.loop_on;
        if (Number.isFinite(snap.t) && (view.sessionT === null || snap.t > view.sessionT)) view.sessionT = snap.t;
        view.active = new Map((snap.alarms || []).map((a) => [a.kind, a]));
        if (snap.latest) onTick(snap.latest);
      }
      renderAlarms();
      scheduleAlarmRefresh(0);
      break;
    }
    case "samples":
      onSamples(msg);
      break;
    case "tick":
      onTick(msg);
      break;
    case "alarm":
      onAlarm(msg);
      break;
    case "stored": {
      const n = Object.values(msg.acknowledged || {}).reduce((a, b) => a + b, 0);
      $("f-stored").textContent = n.toLocaleString();
      break;
    }
    case "state":
      setState(msg.state);
      if (msg.loop_on !== undefined) view.loopOn = msg.loop_on;
      break;
    case "action":
      logEvent(`${fmtDuration(msg.t)} ${msg.kind.replace("_", " ")} by ${msg.who}`);
      if (msg.kind === "loop_on") view.loopOn = true;
      if (msg.kind === "loop_off") view.loopOn = false;
      break;
    case "marker":
      showMarker(msg);
      break;
    case "end":
      setState(msg.state);
      view.ended = true;
      logEvent(`session ${msg.state}`);
      scheduleAlarmRefresh(200);
      break;
    default:
      break;
  }
}

// -- the socket ----------------------------------------------------------------------

let ws = null;
let retryMs = 1000;

function connStatus(text) {
  $("conn-status").textContent = text;
}

function connect() {
  if (view.gone) return;
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  let opened = false;
  connStatus("connecting…");
  ws = new WebSocket(`${proto}//${location.host}/ws/sessions/${sid}/live`);
  ws.addEventListener("open", () => {
    opened = true;
    retryMs = 1000;
    connStatus(view.ended ? "session ended: no live data" : "live: connected");
  });
  ws.addEventListener("message", (ev) => {
    view.lastMsgWall = performance.now();
    let msg;
    try {
      msg = JSON.parse(ev.data);
    } catch {
      return;
    }
    if (view.plotsReady) handle(msg);
    else view.inbox.push(msg);
  });
  ws.addEventListener("close", async (ev) => {
    ws = null;
    if (view.gone) {
      if (!opened || REFUSED.has(ev.code)) {
        $("nf-socket").textContent = "The live connection was refused.";
      }
      return;
    }
    if (REFUSED.has(ev.code) || !opened) {
      // the server refuses a handshake by accepting it and closing at once with 4401,
      // 4403 or 4404; a server that cannot be reached gives 1006: ask the API either way
      try {
        const s = await api(`/api/sessions/${sid}`);
        setState(s.state);
      } catch (exc) {
        if (exc instanceof ApiError && exc.status === 404) {
          notFound("The live connection was refused.");
          return;
        }
      }
    }
    if (view.ended) {
      connStatus("session ended: no live data");
      return;
    }
    connStatus(`live: disconnected, retrying in ${Math.round(retryMs / 1000)} s`);
    setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, 10000);
  });
}

function notFound(socketNote) {
  view.gone = true;
  $("session-view").hidden = true;
  $("not-found").hidden = false;
  if (socketNote) $("nf-socket").textContent = socketNote;
  // closing a socket that is still connecting makes the browser log an error
  if (ws && ws.readyState === WebSocket.OPEN) ws.close();
  document.title = "cardiopace · session not found";
}

// -- alarms --------------------------------------------------------------------------

let alarmTimer = null;
let alarmRetries = 0;

function scheduleAlarmRefresh(ms) {
  clearTimeout(alarmTimer);
  alarmTimer = setTimeout(refreshAlarms, ms);
}

async function refreshAlarms() {
  try {
    const s = await api(`/api/sessions/${sid}`);
    view.stored = mergeStored(s.alarms);
    setState(s.state);
    view.loopOn = s.loop_on;
    renderAlarms();
    // an alarm is stored a moment after it is raised: look again until each has its row
    const missing = [...view.active.values()].some((a) => !storedFor(a));
    if (missing && alarmRetries < 10) {
      alarmRetries += 1;
      scheduleAlarmRefresh(700);
    } else {
      alarmRetries = 0;
    }
  } catch (exc) {
    if (!(exc instanceof ApiError && exc.status === 404)) showError("page-error", exc);
  }
}

// A live alarm and its stored row carry the same raise time: that pairs them.
const sameT = (a, b) => Math.abs(a - b) < 1e-3;
const clearKey = (kind, t) => `${kind}@${Number(t).toFixed(3)}`;

function storedFor(live) {
  for (const a of view.stored.values()) {
    if (a.kind === live.kind && sameT(a.t, live.t)) return a;
  }
  return null;
}

function clearedTime(a) {
  if (a.cleared_t !== null && a.cleared_t !== undefined) return a.cleared_t;
  return view.liveClears.get(clearKey(a.kind, a.t)) ?? null;
}

function isCleared(a) {
  if (clearedTime(a) !== null) return true;
  // only the running session's live alarms are up; a stored row without its clearing
  // time (stored late, or the session ended) is not one of them
  if (view.state !== "running") return true;
  const live = view.active.get(a.kind);
  return !(live && sameT(live.t, a.t));
}

// A stored alarm's acknowledgement and clearing time are written once: a read that was on
// its way before an acknowledge (or a clear) answered must not take them back off the page.
function mergeStored(rows) {
  return new Map(
    rows.map((a) => {
      const old = view.stored.get(a.id);
      if (!old) return [a.id, a];
      return [
        a.id,
        { ...a, acknowledged_at: a.acknowledged_at ?? old.acknowledged_at, cleared_t: a.cleared_t ?? old.cleared_t },
      ];
    }),
  );
}

async function ack(alarm, button) {
  button.disabled = true;
  try {
    const out = await api(`/api/sessions/${sid}/alarms/${alarm.id}/ack`, { method: "POST" });
    view.stored.set(out.id, out);
    renderAlarms();
    const next = document.querySelector("#alarm-list button.ack");
    (next || $("alarms-title")).focus();
  } catch (exc) {
    button.disabled = false;
    showError("page-error", exc);
  }
}

function renderAlarms() {
  const items = [];
  for (const a of view.stored.values()) {
    items.push({ ...a, cleared: isCleared(a), clearedT: clearedTime(a) });
  }
  for (const a of view.active.values()) {
    if (!storedFor(a)) items.push({ ...a, id: null, cleared: false, clearedT: null, acknowledged_at: null });
  }
  items.sort((x, y) => {
    if (x.cleared !== y.cleared) return x.cleared ? 1 : -1;
    const p = (PRIORITY_RANK[x.priority] ?? 3) - (PRIORITY_RANK[y.priority] ?? 3);
    return x.cleared || p === 0 ? y.t - x.t : p;
  });
  const shown = items.slice(0, 30);
  $("alarm-list").replaceChildren(
    ...shown.map((a) => {
      const prio = String(a.priority).toLowerCase();
      let status = "ACTIVE";
      if (a.cleared) status = a.clearedT !== null ? `cleared at ${fmtDuration(a.clearedT)}` : "no longer active";
      let ackPart;
      if (a.acknowledged_at) ackPart = el("span", { class: "chip ok" }, "ACKNOWLEDGED");
      else if (a.id === null) ackPart = el("span", { class: "muted" }, "saving…");
      else {
        const b = el(
          "button",
          { type: "button", class: "btn small ack", "aria-label": `Acknowledge ${prio} alarm ${a.kind}` },
          "Acknowledge",
        );
        const alarm = a;
        b.addEventListener("click", () => ack(alarm, b));
        ackPart = b;
      }
      return el(
        "li",
        {
          class: `prio-${prio}${a.cleared ? " cleared" : ""}`,
          "data-kind": a.kind,
          "data-alarm-id": a.id ?? "",
          "data-priority": prio,
          "data-t": a.t,
          "data-state": a.cleared ? "cleared" : "active",
          "data-cleared-t": a.clearedT ?? "",
        },
        el(
          "div",
          { class: "alarm-head" },
          el("span", { class: `chip prio-${prio}` }, prio.toUpperCase()),
          el("strong", {}, a.kind),
          el("span", { class: a.cleared ? "muted" : "" }, status),
        ),
        el("p", { class: "alarm-msg" }, `${fmtDuration(a.t)}: ${a.message}`),
        ackPart,
      );
    }),
  );
  $("no-alarms").hidden = shown.length > 0;
}

// -- what the page shows each frame --------------------------------------------------

function hrChip(hr, target, running) {
  const chip = $("n-hr-chip");
  if (running && view.hrLastT > -Infinity && (hr === null || hr === undefined)) {
    chip.hidden = false;
    chip.className = "chip warn";
    chip.textContent = "NO HR";
    return;
  }
  if (target === null || target === undefined || hr === null || hr === undefined) {
    chip.hidden = true;
    return;
  }
  const d = hr - target;
  chip.hidden = false;
  if (Math.abs(d) <= IN_RANGE_BPM) {
    chip.className = "chip ok";
    chip.textContent = "IN RANGE (±5)";
  } else {
    chip.className = "chip warn";
    chip.textContent = `${d > 0 ? "ABOVE +" : "BELOW −"}${Math.abs(d).toFixed(0)}`;
  }
}

function renderCue(stale) {
  const box = $("cue-box");
  const tick = view.lastTick;
  const unit = (EXERCISES[view.exercise] || {}).unit || "/min";
  let cls = "none";
  let word = "–";
  let rate = "";
  let note = "";
  if (view.state === "created") {
    word = "NOT STARTED";
  } else if (view.state === "stopped" || (tick && tick.cue === "stop")) {
    cls = "stop";
    word = "STOP";
    note = view.state === "stopped" ? "the session was stopped" : "";
  } else if (ENDED.has(view.state) || view.state === "interrupted") {
    word = view.state === "finished" ? "FINISHED" : "INTERRUPTED";
  } else if (!tick) {
    word = "WAITING FOR DATA";
  } else if (stale || (view.sessionT !== null && view.sessionT - tick.t > CONFIG.cue_ttl_s)) {
    word = "WAITING FOR DATA";
    note = "the last cue has expired";
  } else if (!tick.cue) {
    cls = "maintain";
    word = "REST";
    note = "rest phase: HR_rest is being measured";
  } else if (!tick.delivered) {
    cls = "advisory";
    word = "NO COMMAND";
    note = `Advisory mode: the subject sees no cue. Advised: ${CUE_TEXT[tick.cue] || tick.cue}${
      Number.isFinite(tick.er_target) ? ` at ${(tick.er_target * 60).toFixed(0)} ${unit}` : ""
    }`;
  } else {
    cls = tick.cue;
    word = CUE_TEXT[tick.cue] || tick.cue;
    rate = Number.isFinite(tick.er_target) ? `${(tick.er_target * 60).toFixed(0)} ${unit}` : "";
    note = tick.reason && tick.reason !== "control" ? `rule: ${tick.reason.replace("_", " ")}` : "";
  }
  box.className = `cue-box cue-${cls}`;
  $("cue-word").textContent = word;
  $("cue-rate").textContent = rate;
  $("cue-note").textContent = note;
}

function renderBit(tick) {
  $("f-bit-wrap").hidden = !view.prbs;
  if (!view.prbs) return;
  const bit = tick.prbs_bit;
  const node = $("f-bit");
  const text = bit === 1 ? "1 · high" : bit === 0 ? "0 · low" : "–";
  if (node.textContent !== text) node.textContent = text;
  node.dataset.bit = bit === 0 || bit === 1 ? String(bit) : "";
  node.className = `chip bit-chip${bit === 1 ? " bit-on" : ""}`;
}

function renderControls() {
  const st = view.state;
  $("btn-start").disabled = st !== "created";
  $("btn-resume").hidden = st !== "interrupted";
  $("btn-resume").disabled = st !== "interrupted";
  $("btn-loop-on").disabled = st !== "running" || view.loopOn;
  $("btn-loop-off").disabled = st !== "running" || !view.loopOn;
  $("btn-stop").disabled = !(st === "created" || st === "running" || st === "interrupted");
  renderReports(st);
}

// the exports exist once the session has ended (finished, stopped or interrupted)
function renderReports(st) {
  const ready = ENDED.has(st) || st === "interrupted";
  const nav = $("reports");
  if (nav.hidden === !ready) return;
  nav.hidden = !ready;
  if (!ready) return;
  const base = `/api/sessions/${sid}/report`;
  $("report-html").href = `${base}.html`;
  $("report-pdf").href = `${base}.pdf`;
  $("report-csv").href = `${base}.csv.zip`;
  $("report-tcx").href = `${base}.tcx`;
}

function render() {
  const stale =
    view.state === "running" && !view.gone && performance.now() - view.lastMsgWall > STALE_MS;
  const banner = $("stale-banner");
  if (stale) {
    const s = Math.floor((performance.now() - view.lastMsgWall) / 1000);
    banner.textContent = `DATA STALE: no live update for ${s} s. The values below are old.`;
  }
  if (banner.hidden === stale) banner.hidden = !stale;

  const st = view.state;
  const stateChip = $("state-chip");
  stateChip.className = `chip state-${st}`;
  stateChip.textContent = (STATE_TEXT[st] || st || "…").toUpperCase();
  const loop = $("loop-chip");
  loop.className = `chip ${view.loopOn ? "loop-on" : "advisory"}`;
  loop.textContent = view.loopOn ? "LOOP ON: cues to the subject" : "ADVISORY: cues to you only";

  const t = view.sessionT;
  if (t !== null && st === "running") {
    const { phase, left } = phaseAt(view.phases, t);
    $("f-phase").textContent = phase ? phase.name : "–";
    $("f-left").textContent = fmtDuration(left);
  } else {
    $("f-phase").textContent = (view.session && view.session.phase) || (view.lastTick && view.lastTick.phase) || "–";
    $("f-left").textContent = "–";
  }
  $("f-time").textContent = t === null ? "–" : fmtDuration(t);

  const tick = view.lastTick || {};
  const running = st === "running";
  // while it runs: the latest 1-Hz HR against the phase's target; after: the last tick's
  let target = tick.hr_target ?? null;
  if (running && t !== null) {
    const { phase } = phaseAt(view.phases, t);
    target = phase ? phase.target_bpm : null;
  }
  const hr = running && view.hrLastT > -Infinity ? view.lastHr : (tick.hr ?? null);
  $("now-title").textContent = running ? "Now" : "Last values";
  $("n-hr").textContent = fmt(hr, 0);
  $("n-hrt").textContent = fmt(target, 0);
  hrChip(hr, target, running);
  $("n-ert").textContent = fmtEr(tick.er_target, view.exercise);
  $("n-ere").textContent = fmtEr(tick.er_est, view.exercise);
  $("n-resp").textContent = Number.isFinite(view.lastResp) ? `${view.lastResp.toFixed(1)} /min` : "–";
  if (view.hasVo2) $("n-vo2").textContent = `${fmt(tick.vo2_est, 1)} / ${fmt(tick.vo2_target, 1)} ml/min/kg`;
  renderBit(tick);

  renderCue(stale);
  renderControls();
}

// -- actions -------------------------------------------------------------------------

async function act(action, button) {
  button.disabled = true;
  showError("page-error", null);
  try {
    const s = await api(`/api/sessions/${sid}/${action}`, { method: "POST" });
    setState(s.state);
    view.loopOn = s.loop_on;
    flash("action-status", `${button.textContent}: done (${STATE_TEXT[s.state] || s.state})`);
    if (action === "start" || action === "resume") {
      view.ended = false;
      if (!ws) connect();
    }
    if (action === "stop") scheduleAlarmRefresh(300);
  } catch (exc) {
    showError("page-error", exc);
  } finally {
    render();
  }
}

async function addMarker(event) {
  event.preventDefault();
  const input = $("marker-note");
  const note = input.value.trim();
  if (!note) {
    showError("page-error", "A marker needs a note (1 to 2000 characters).");
    input.focus();
    return;
  }
  try {
    const m = await api(`/api/sessions/${sid}/markers`, { method: "POST", body: { note } });
    showMarker(m);
    input.value = "";
    showError("page-error", null);
  } catch (exc) {
    showError("page-error", exc);
  }
}

async function share() {
  try {
    const out = await api(`/api/sessions/${sid}/share-token`, { method: "POST" });
    const link = $("share-link");
    link.href = out.cue_url;
    link.textContent = out.cue_url;
    // the SVG is the server's own (segno); parse it as SVG rather than as HTML
    const doc = new DOMParser().parseFromString(out.qr_svg, "image/svg+xml");
    const svg = doc.documentElement;
    if (svg && svg.nodeName.toLowerCase() === "svg") {
      $("share-qr").replaceChildren(document.importNode(svg, true));
    }
    $("share").hidden = false;
  } catch (exc) {
    showError("page-error", exc);
  }
}

async function setupPhone() {
  const s = view.session;
  let devices;
  try {
    devices = (await api("/api/devices")).filter((d) => d.kind === "websocket");
  } catch {
    return;
  }
  let chosen = null;
  if (Object.prototype.hasOwnProperty.call(s, "device_id")) {
    chosen = devices.find((d) => d.id === s.device_id) || null;
    if (!chosen) return; // not a phone-page session
  } else if (!devices.length) {
    return;
  } else {
    // the API does not say which device the session reads: let the clinician pick
    $("phone-pick").hidden = false;
    $("phone-device").replaceChildren(...devices.map((d) => el("option", { value: d.id }, d.name)));
  }
  $("phone-card").hidden = false;
  $("btn-phone").addEventListener("click", async () => {
    const id = chosen ? chosen.id : Number($("phone-device").value);
    try {
      const out = await api(`/api/devices/${id}/token`, { method: "POST" });
      const link = $("phone-link");
      link.href = `/sensor/${encodeURIComponent(out.token)}`;
      link.textContent = `${location.origin}/sensor/${out.token}`;
      link.hidden = false;
    } catch (exc) {
      showError("page-error", exc);
    }
  });
}

function toggleWindow() {
  view.wholeSession = !view.wholeSession;
  const b = $("btn-window");
  b.setAttribute("aria-pressed", String(view.wholeSession));
  b.textContent = view.wholeSession ? "Show last 10 min" : "Show whole session";
  flush();
}

function phaseText(p) {
  let target = "";
  if (Number.isFinite(p.target_bpm)) target = ` @${p.target_bpm}`;
  else if (Number.isFinite(p.target_vo2)) target = ` @${p.target_vo2} ml/min/kg`;
  else if (Number.isFinite(p.er_hz)) target = ` @${(p.er_hz * 60).toFixed(0)}/min bit ${p.bit ?? "–"}`;
  return `${p.name} ${fmtDuration(p.duration_s)}${target}`;
}

function protocolText(s) {
  const bits = s.phases.slice(1).filter((p) => Number.isFinite(p.er_hz));
  if (bits.length > 4) {
    // a PRBS table is long: the rest, then the bits in one summary
    const levels = [...new Set(bits.map((p) => (p.er_hz * 60).toFixed(0)))].join("/");
    const total = bits.reduce((a, p) => a + p.duration_s, 0);
    return `${s.protocol}: ${phaseText(s.phases[0])}, ${bits.length} bits (${fmtDuration(total)}) at ${levels} /min`;
  }
  return `${s.protocol}: ${s.phases.map(phaseText).join(", ")}`;
}

// -- start ---------------------------------------------------------------------------

async function main() {
  if (!Number.isInteger(sid) || sid < 1) {
    notFound("");
    return;
  }
  const me = await requireClinician();
  initHeader(me);
  connect();
  let s;
  try {
    s = await api(`/api/sessions/${sid}`);
  } catch (exc) {
    if (exc instanceof ApiError && exc.status === 404) {
      notFound("");
      return;
    }
    throw exc;
  }
  view.session = s;
  view.exercise = s.exercise;
  view.phases = s.phases;
  setState(s.state);
  view.loopOn = s.loop_on;
  view.stored = new Map(s.alarms.map((a) => [a.id, a]));
  // the notes already on the timeline (a clinician's, or the runtime's on a resume)
  for (const m of s.markers || []) showMarker(m);
  try {
    view.subject = await api(`/api/subjects/${s.subject_id}`);
  } catch {
    view.subject = null;
  }
  const ex = EXERCISES[s.exercise];
  const name = view.subject ? view.subject.name : `subject ${s.subject_id}`;
  $("title").textContent = `Session ${s.id}: ${name}`;
  document.title = `cardiopace · session ${s.id} · ${name}`;
  $("f-exercise").textContent = `${ex ? ex.label : s.exercise} (${s.band[0]}–${s.band[1]} Hz)`;
  $("f-controller").textContent = CONTROLLERS[s.controller] || MODE_CONTROLLERS[s.controller] || s.controller;
  view.prbs = s.protocol === "prbs" || s.phases.some((p) => p.bit === 0 || p.bit === 1);
  $("f-protocol").textContent = protocolText(s);

  await makePlots();
  view.plotsReady = true;
  for (const msg of view.inbox.splice(0)) handle(msg);
  renderAlarms();
  flush();
  render();

  $("btn-start").addEventListener("click", (e) => act("start", e.currentTarget));
  $("btn-resume").addEventListener("click", (e) => act("resume", e.currentTarget));
  $("btn-loop-on").addEventListener("click", (e) => act("loop-on", e.currentTarget));
  $("btn-loop-off").addEventListener("click", (e) => act("loop-off", e.currentTarget));
  $("btn-stop").addEventListener("click", (e) => act("stop", e.currentTarget));
  $("btn-window").addEventListener("click", toggleWindow);
  $("btn-share").addEventListener("click", share);
  $("marker-form").addEventListener("submit", addMarker);
  setupPhone();

  setInterval(flush, FLUSH_MS);
  setInterval(render, FLUSH_MS);
}

main().catch((exc) => showError("page-error", exc));
