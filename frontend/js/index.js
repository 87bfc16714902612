// The start page: the sign-in form when nobody is signed in, else the overview of the
// clinician's sessions, one tile each, refreshed every 2 s from GET /api/sessions.

import {
  ApiError,
  CONTROLLERS,
  EXERCISES,
  STATE_TEXT,
  api,
  el,
  fmt,
  fmtDate,
  fmtDuration,
  initHeader,
  showError,
} from "./api.js";

const REFRESH_MS = 2000;
const IN_RANGE_BPM = 5;
const LIVE_STATES = new Set(["created", "running", "interrupted"]);
const RECENT_MAX = 12;
const PRIORITY_RANK = { high: 0, medium: 1, low: 2 };

const subjects = new Map();
const tiles = new Map();
let timer = null;

function safeNext() {
  const next = new URLSearchParams(location.search).get("next");
  if (!next || !next.startsWith("/")) return null;
  // Only a page of this site. A prefix test is not enough: a browser reads /\evil.example
  // (a backslash, or a tab or line break it drops, after the first slash) as
  // //evil.example, another host. So the browser's own parser decides: resolved against
  // this page, the target must keep this origin.
  let url;
  try {
    url = new URL(next, location.origin);
  } catch {
    return null;
  }
  if (url.origin !== location.origin || !url.pathname.startsWith("/")) return null;
  return url.pathname + url.search + url.hash;
}

function showSignIn() {
  initHeader(null);
  document.getElementById("loading").hidden = true;
  document.getElementById("overview").hidden = true;
  document.getElementById("signin").hidden = false;
  document.getElementById("email").focus();
}

async function signIn(event) {
  event.preventDefault();
  const email = document.getElementById("email").value.trim();
  const password = document.getElementById("password").value;
  const err = document.getElementById("signin-error");
  if (!email || !password) {
    showError(err, "Enter your email and your password.");
    return;
  }
  const button = document.getElementById("signin-submit");
  button.disabled = true;
  try {
    await api("/api/auth/login", { method: "POST", body: { email, password }, allow401: true });
    const next = safeNext();
    if (next) {
      location.assign(next);
      return;
    }
    const me = await api("/api/auth/me");
    showError(err, null);
    document.getElementById("password").value = "";
    showOverview(me);
    // the form is gone: keyboard focus goes to what replaced it
    document.getElementById("overview-title").focus();
  } catch (exc) {
    showError(err, exc instanceof ApiError && exc.status === 401 ? "Incorrect email or password." : exc);
  } finally {
    button.disabled = false;
  }
}

function showOverview(me) {
  initHeader(me);
  document.getElementById("loading").hidden = true;
  document.getElementById("signin").hidden = true;
  document.getElementById("overview").hidden = false;
  refresh();
  clearInterval(timer);
  timer = setInterval(refresh, REFRESH_MS);
}

async function loadSubjects() {
  const list = await api("/api/subjects");
  for (const s of list) subjects.set(s.id, s);
}

function hrStatus(hr, target) {
  if (target === null || target === undefined) return { cls: "neutral", text: "NO TARGET (rest)" };
  if (hr === null || hr === undefined || !Number.isFinite(hr)) return { cls: "warn", text: "NO HR" };
  const d = hr - target;
  if (Math.abs(d) <= IN_RANGE_BPM) return { cls: "ok", text: "IN RANGE (±5)" };
  const sign = d > 0 ? "+" : "−";
  return {
    cls: "warn",
    text: `${d > 0 ? "ABOVE" : "BELOW"} ${sign}${Math.abs(d).toFixed(0)}`,
  };
}

function buildTile(s) {
  const parts = {};
  parts.link = el("a", { href: `/sessions/${s.id}` });
  parts.state = el("span", { class: "chip" });
  parts.meta = el("p", { class: "meta" });
  parts.phase = el("dd");
  parts.hr = el("span", { class: "big" });
  parts.hrT = el("span");
  parts.hrChip = el("span", { class: "chip" });
  parts.er = el("dd");
  parts.loop = el("span", { class: "chip" });
  parts.alarms = el("dd");
  parts.root = el(
    "article",
    { class: "tile", "data-session-id": s.id },
    el("div", { class: "tile-head" }, el("h3", {}, parts.link), parts.state),
    parts.meta,
    el(
      "dl",
      { class: "facts" },
      el("dt", {}, "Phase"),
      parts.phase,
      el("dt", {}, "HR / HR_T"),
      el("dd", { class: "hr-line" }, parts.hr, " / ", parts.hrT, " bpm ", parts.hrChip),
      el("dt", {}, "ER_T / ER_est"),
      parts.er,
      el("dt", {}, "Loop"),
      el("dd", {}, parts.loop),
      el("dt", {}, "Alarms"),
      parts.alarms,
    ),
  );
  return parts;
}

function setChip(node, cls, text) {
  node.className = `chip ${cls}`;
  node.textContent = text;
}

function updateTile(parts, s) {
  const subject = subjects.get(s.subject_id);
  parts.link.textContent = subject ? subject.name : `Subject ${s.subject_id}`;
  parts.link.setAttribute("aria-label", `${parts.link.textContent}, session ${s.id}: open`);
  setChip(parts.state, `state-${s.state}`, (STATE_TEXT[s.state] || s.state).toUpperCase());
  const ex = EXERCISES[s.exercise];
  parts.meta.textContent = `${ex ? ex.label : s.exercise} · session ${s.id} · ${
    CONTROLLERS[s.controller] || s.controller
  }`;
  const live = s.live;
  const latest = (live && live.latest) || {};
  if (live && s.state === "running") {
    parts.phase.textContent = `${live.phase || "–"} · ${fmtDuration(live.phase_left_s)} left`;
  } else if (s.state === "created") {
    parts.phase.textContent = "waiting to start";
  } else {
    parts.phase.textContent = s.phase ? `${s.phase} (last)` : "–";
  }
  parts.hr.textContent = fmt(latest.hr, 0);
  parts.hrT.textContent = fmt(latest.hr_target, 0);
  if (live) {
    const st = hrStatus(latest.hr, latest.hr_target);
    setChip(parts.hrChip, st.cls, st.text);
    parts.hrChip.hidden = false;
  } else {
    parts.hrChip.hidden = true;
  }
  const unit = ex ? ex.unit : "/min";
  const ert = latest.er_target;
  const ere = latest.er_est;
  parts.er.textContent =
    `${fmt(ert, 2)} / ${fmt(ere, 2)} Hz` +
    (Number.isFinite(ert) || Number.isFinite(ere)
      ? ` (${fmt(Number.isFinite(ert) ? ert * 60 : null, 0)} / ${fmt(
          Number.isFinite(ere) ? ere * 60 : null,
          0,
        )} ${unit})`
      : "");
  const loopOn = live ? live.loop_on : s.loop_on;
  setChip(parts.loop, loopOn ? "loop-on" : "advisory", loopOn ? "LOOP ON" : "ADVISORY");
  const active = (live && live.alarms) || [];
  parts.alarms.replaceChildren();
  let worst = null;
  if (!active.length) {
    parts.alarms.append(el("span", { class: "muted" }, "none"));
  } else {
    const sorted = [...active].sort(
      (a, b) => (PRIORITY_RANK[a.priority] ?? 3) - (PRIORITY_RANK[b.priority] ?? 3),
    );
    worst = sorted[0].priority;
    const ul = el("ul", { class: "alarm-mini" });
    for (const a of sorted) {
      ul.append(
        el(
          "li",
          {},
          el("span", { class: `chip prio-${a.priority}` }, String(a.priority).toUpperCase()),
          " ",
          a.kind,
        ),
      );
    }
    parts.alarms.append(ul);
  }
  parts.root.classList.toggle("tile-alarm-high", worst === "high");
  parts.root.classList.toggle("tile-alarm-medium", worst === "medium");
}

function recentItem(s) {
  const subject = subjects.get(s.subject_id);
  const ex = EXERCISES[s.exercise];
  return el(
    "article",
    { class: "tile small", "data-session-id": s.id },
    el(
      "div",
      { class: "tile-head" },
      el(
        "h3",
        {},
        el("a", { href: `/sessions/${s.id}` }, subject ? subject.name : `Subject ${s.subject_id}`),
      ),
      el("span", { class: `chip state-${s.state}` }, (STATE_TEXT[s.state] || s.state).toUpperCase()),
    ),
    el(
      "p",
      { class: "meta" },
      `${ex ? ex.label : s.exercise} · session ${s.id} · ended ${fmtDate(s.ended_at)}`,
    ),
  );
}

async function refresh() {
  try {
    const sessions = await api("/api/sessions");
    if (sessions.some((s) => !subjects.has(s.subject_id))) await loadSubjects();
    const live = sessions.filter((s) => LIVE_STATES.has(s.state));
    const box = document.getElementById("tiles");
    const seen = new Set();
    for (const s of live) {
      let parts = tiles.get(s.id);
      if (!parts) {
        parts = buildTile(s);
        tiles.set(s.id, parts);
      }
      updateTile(parts, s);
      seen.add(s.id);
    }
    for (const [id, parts] of tiles) {
      if (!seen.has(id)) {
        parts.root.remove();
        tiles.delete(id);
      }
    }
    // append in order without re-creating: a focused link keeps its focus
    live.forEach((s, i) => {
      const node = tiles.get(s.id).root;
      if (box.children[i] !== node) box.insertBefore(node, box.children[i] || null);
    });
    document.getElementById("no-live").hidden = live.length > 0;
    const recent = sessions.filter((s) => !LIVE_STATES.has(s.state)).slice(0, RECENT_MAX);
    const rbox = document.getElementById("recent");
    const key = recent.map((s) => `${s.id}:${s.state}`).join(",");
    if (rbox.dataset.key !== key) {
      rbox.dataset.key = key;
      rbox.replaceChildren(...recent.map(recentItem));
    }
    document.getElementById("no-recent").hidden = recent.length > 0;
    showError("overview-error", null);
  } catch (exc) {
    showError("overview-error", exc);
  }
}

async function main() {
  document.getElementById("signin-form").addEventListener("submit", signIn);
  try {
    const me = await api("/api/auth/me", { allow401: true });
    showOverview(me);
  } catch (exc) {
    if (exc instanceof ApiError && exc.status === 401) {
      showSignIn();
    } else {
      document.getElementById("loading").textContent = `Cannot reach the service: ${exc.message}`;
    }
  }
}

main();
