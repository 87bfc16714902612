// The live socket, /ws/sessions/{id}/live: a backfill, then samples, ticks, alarms,
// states, actions, markers and the end; it reconnects with a growing delay until the
// session has ended. A refused handshake asks the API whether the session exists.

import { ApiError, api, fmtDuration } from "../api.js";
import { onAlarm, renderAlarms, scheduleAlarmRefresh } from "./alarms.js";
import { logEvent, showMarker } from "./events.js";
import { makeVo2Plot, push, redesignShapes } from "./plots.js";
import { $, conn, connStatus, setState, sid, view } from "./state.js";

const Plotly = window.Plotly;

const REFUSED = new Set([4401, 4403, 4404]);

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

export function handle(msg) {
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

let retryMs = 1000;

export function connect() {
  if (view.gone) return;
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  let opened = false;
  connStatus("connecting…");
  conn.ws = new WebSocket(`${proto}//${location.host}/ws/sessions/${sid}/live`);
  conn.ws.addEventListener("open", () => {
    opened = true;
    retryMs = 1000;
    connStatus(view.ended ? "session ended: no live data" : "live: connected");
  });
  conn.ws.addEventListener("message", (ev) => {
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
  conn.ws.addEventListener("close", async (ev) => {
    conn.ws = null;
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

export function notFound(socketNote) {
  view.gone = true;
  $("session-view").hidden = true;
  $("not-found").hidden = false;
  if (socketNote) $("nf-socket").textContent = socketNote;
  // closing a socket that is still connecting makes the browser log an error
  if (conn.ws && conn.ws.readyState === WebSocket.OPEN) conn.ws.close();
  document.title = "cardiopace · session not found";
}
