// The session's alarms: the live ones from the socket, paired with their stored rows
// (GET /api/sessions/{id}) by their raise time, listed by priority, each with an
// acknowledge button.

import { ApiError, api, el, fmtDuration, showError } from "../api.js";
import { $, setState, sid, view } from "./state.js";

const PRIORITY_RANK = { high: 0, medium: 1, low: 2 };

let alarmTimer = null;
let alarmRetries = 0;

export function scheduleAlarmRefresh(ms) {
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

export function onAlarm(msg) {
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

export function renderAlarms() {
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
