// The subject's cue screen, /cue/{share-token}: one large command, the target pace in the
// exercise's unit, the metronome and its beat, the phase and its time left. Never HR: HR
// shown to the subject changes HR.
//
// The socket /ws/cues?token=… sends {"type": "hello", "session_id", "state", "unit"}, then
// each cue ({"type": "cue", "cue", "er_target", "er_target_per_min", "beep_period_s",
// "unit", "phase", "phase_left_s", "expires_in_s", …}) and {"type": "end"} at the end.
// A cue not followed by another within its expires_in_s (wall seconds from its arrival)
// is stale and gives way to a neutral "waiting for data"; a STOP holds until the end.
//
// In a PRBS session each cue also carries prbs_bit (0 or 1; null while the subject gets no
// cue): a lamp, the thesis's LED, is ON for bit 1 (the high level) and OFF for bit 0, in
// words as well as light; it stays hidden in other sessions (no prbs_bit in their cues).
//
// For tests, #cue carries data-state (what is shown), data-cue (the last cue), data-er-target
// (Hz of the cue shown, empty when none), data-prbs-bit (the lamp's bit, empty when it shows
// none) and data-changed-at (Date.now() when the shown
// state last changed).

import { Metronome } from "./metronome.js";

const DEFAULT_TTL_S = 15;
const FIRST_BACKOFF_S = 0.5;
const MAX_BACKOFF_S = 10;
// a browser sees a refused handshake (a wrong token) only as a failed connection: after
// this many failures in a row without ever connecting, say so instead of "Connecting…"
const FAILURES_BEFORE_UNREACHABLE = 3;
const TICK_MS = 250;

const VIEWS = {
  connecting: { symbol: "", text: "Connecting…", detail: "" },
  waiting: { symbol: "", text: "Waiting for data", detail: "Keep a comfortable pace until a new cue shows." },
  rest: { symbol: "", text: "Rest", detail: "Stay still and breathe normally." },
  advisory: { symbol: "", text: "Waiting for the clinician", detail: "Keep a comfortable pace." },
  speed_up: { symbol: "▲", text: "SPEED UP", detail: "Go faster: follow the beat." },
  slow_down: { symbol: "▼", text: "SLOW DOWN", detail: "Go slower: follow the beat." },
  maintain: { symbol: "●", text: "MAINTAIN", detail: "Keep this pace with the beat." },
  stop: { symbol: "■", text: "STOP", detail: "Stop exercising now." },
  ended: { symbol: "", text: "Session ended", detail: "Thank you. You can stop now." },
  invalid: { symbol: "", text: "This link does not work", detail: "Ask the clinician for a new one." },
  unreachable: { symbol: "", text: "Cannot connect", detail: "Check the link, or ask the clinician. Retrying…" },
};

const COMMANDS = new Set(["speed_up", "slow_down", "maintain"]);

const $ = (id) => document.getElementById(id);

const els = {
  root: $("cue"),
  symbol: $("command-symbol"),
  text: $("command-text"),
  detail: $("command-detail"),
  number: $("target-number"),
  unit: $("target-unit"),
  beat: $("beat"),
  sound: $("sound"),
  phaseName: $("phase-name"),
  phaseLeft: $("phase-left"),
  connection: $("connection"),
  lamp: $("lamp"),
  lampText: $("lamp-text"),
};

const LAMP_TEXT = { 1: "ON · high pace", 0: "OFF · low pace" };

const state = {
  shown: "connecting",
  unit: "",
  ended: false,
  invalid: false,
  staleTimer: null,
  ws: null,
  backoffS: FIRST_BACKOFF_S,
  opened: false,
  failures: 0,
  // the phase countdown between cues: phase_left_s at arrival, the arrival (page clock, ms),
  // and the session's time scale (session seconds per wall second)
  phase: null,
  phaseLeftS: null,
  phaseAtMs: null,
  timeScale: 1,
  live: false,
};

const metronome = new Metronome({
  onFlash: (on) => els.beat.classList.toggle("on", on),
  onSound: () => renderSound(),
});

function token() {
  const parts = location.pathname.split("/").filter(Boolean);
  return decodeURIComponent(parts[parts.length - 1] || "");
}

// only what changed is written: a screen reader announces the live command when it changes,
// not at every cue
function setText(el, text) {
  if (el.textContent !== text) {
    el.textContent = text;
  }
}

function show(name, { detail = null, erTarget = null } = {}) {
  const view = VIEWS[name];
  if (name !== state.shown) {
    els.root.dataset.changedAt = String(Date.now());
  }
  state.shown = name;
  els.root.dataset.state = name;
  els.root.dataset.erTarget = erTarget === null ? "" : String(erTarget);
  setText(els.symbol, view.symbol);
  setText(els.text, view.text);
  setText(els.detail, detail === null ? view.detail : detail);
}

function showTarget(perMin) {
  setText(els.number, perMin === null ? "–" : String(Math.round(perMin)));
  setText(els.unit, state.unit);
}

// bit: 0 or 1 (the lamp shows it), null (a PRBS session, no level now), undefined (leave
// the lamp as it is: not a PRBS cue)
function showBit(bit) {
  if (bit === undefined) {
    return;
  }
  const b = bit === 0 || bit === 1 ? bit : null;
  els.lamp.hidden = false;
  els.lamp.dataset.bit = b === null ? "" : String(b);
  els.root.dataset.prbsBit = els.lamp.dataset.bit;
  setText(els.lampText, b === null ? "–" : LAMP_TEXT[b]);
}

function clearBit() {
  if (!els.lamp.hidden) {
    showBit(null);
  }
}

function formatLeft(seconds) {
  const s = Math.max(0, Math.floor(seconds));
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const ss = String(s % 60).padStart(2, "0");
  return h > 0 ? `${h}:${String(m).padStart(2, "0")}:${ss}` : `${m}:${ss}`;
}

function phaseLabel(name) {
  if (!name) {
    return "–";
  }
  return name.charAt(0).toUpperCase() + name.slice(1);
}

function renderPhase() {
  els.phaseName.textContent = phaseLabel(state.phase);
  if (!state.live || state.phaseLeftS === null || state.phaseAtMs === null) {
    els.phaseLeft.textContent = "";
    return;
  }
  const elapsed = ((performance.now() - state.phaseAtMs) / 1000) * state.timeScale;
  els.phaseLeft.textContent = `${formatLeft(state.phaseLeftS - elapsed)} left`;
}

function clearStale() {
  if (state.staleTimer !== null) {
    clearTimeout(state.staleTimer);
    state.staleTimer = null;
  }
}

function goStale() {
  state.staleTimer = null;
  if (state.ended || state.shown === "stop") {
    return;
  }
  metronome.stop();
  state.live = false;
  show("waiting");
  showTarget(null);
  clearBit();
  renderPhase();
}

function onCue(msg) {
  const cue = msg.cue;
  els.root.dataset.cue = cue || "";
  if (msg.unit) {
    state.unit = msg.unit;
  }
  if (msg.phase) {
    state.phase = msg.phase;
  }
  if (Number.isFinite(msg.phase_left_s)) {
    state.phaseLeftS = msg.phase_left_s;
    state.phaseAtMs = performance.now();
  }
  const ttl = Number.isFinite(msg.expires_in_s) && msg.expires_in_s > 0 ? msg.expires_in_s : DEFAULT_TTL_S;
  if (Number.isFinite(msg.expires_at) && Number.isFinite(msg.t) && msg.expires_at > msg.t) {
    state.timeScale = (msg.expires_at - msg.t) / ttl;
  }
  clearStale();
  if (cue === "stop") {
    // a STOP holds: it never goes stale into a neutral screen
    metronome.stop();
    state.live = false;
    show("stop");
    showTarget(null);
    clearBit();
    renderPhase();
    return;
  }
  state.staleTimer = setTimeout(goStale, ttl * 1000);
  state.live = true;
  showBit(Object.prototype.hasOwnProperty.call(msg, "prbs_bit") ? msg.prbs_bit : undefined);
  if (COMMANDS.has(cue) && Number.isFinite(msg.er_target) && msg.er_target > 0) {
    show(cue, { erTarget: msg.er_target });
    const perMin = Number.isFinite(msg.er_target_per_min) ? msg.er_target_per_min : msg.er_target * 60;
    showTarget(perMin);
    const period = Number.isFinite(msg.beep_period_s) && msg.beep_period_s > 0 ? msg.beep_period_s : 1 / msg.er_target;
    metronome.setPeriod(period);
  } else {
    metronome.stop();
    show(cue === "rest" ? "rest" : cue === "advisory" ? "advisory" : "waiting");
    showTarget(null);
  }
  renderPhase();
}

function onEnd(msg) {
  state.ended = true;
  state.live = false;
  clearStale();
  metronome.stop();
  if (state.shown === "stop" || msg.state === "stopped") {
    // the subject keeps seeing STOP; the end is said below it
    show("stop", { detail: "Session ended. Stop exercising now." });
  } else {
    show("ended");
  }
  showTarget(null);
  clearBit();
  renderPhase();
  setConnection("Session ended");
}

function setConnection(text) {
  els.connection.textContent = text;
}

function onMessage(event) {
  let msg;
  try {
    msg = JSON.parse(event.data);
  } catch {
    return;
  }
  if (msg === null || typeof msg !== "object") {
    return;
  }
  if (msg.type === "hello") {
    if (msg.unit) {
      state.unit = msg.unit;
      els.unit.textContent = state.unit;
    }
    if (state.shown === "connecting" || state.shown === "unreachable") {
      show("waiting");
    }
    setConnection(msg.state === "running" ? "Connected" : "Connected · waiting for the session to start");
  } else if (msg.type === "cue") {
    setConnection("Connected");
    onCue(msg);
  } else if (msg.type === "end") {
    onEnd(msg);
  }
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const url = `${scheme}://${location.host}/ws/cues?token=${encodeURIComponent(token())}`;
  const ws = new WebSocket(url);
  state.ws = ws;
  ws.addEventListener("open", () => {
    state.backoffS = FIRST_BACKOFF_S;
    state.opened = true;
    state.failures = 0;
  });
  ws.addEventListener("message", onMessage);
  ws.addEventListener("close", (event) => {
    if (state.ws !== ws) {
      return;
    }
    state.ws = null;
    if (state.ended) {
      return;
    }
    if (event.code === 4401) {
      state.invalid = true;
      clearStale();
      metronome.stop();
      show("invalid");
      showTarget(null);
      setConnection("Not connected: the link is not valid");
      return;
    }
    const wait = state.backoffS;
    state.backoffS = Math.min(MAX_BACKOFF_S, state.backoffS * 2);
    state.failures += 1;
    if (!state.opened && state.failures >= FAILURES_BEFORE_UNREACHABLE && state.shown === "connecting") {
      show("unreachable");
    }
    const lost = state.opened ? "Connection lost" : "Cannot connect";
    setConnection(`${lost} · retrying in ${Math.ceil(wait)} s`);
    setTimeout(connect, wait * 1000);
  });
}

function renderSound() {
  if (metronome.sound) {
    els.sound.textContent = "Sound on · tap to mute";
    els.sound.setAttribute("aria-pressed", "true");
  } else if (metronome.ctx !== null && metronome.muted) {
    els.sound.textContent = "Sound off · tap for sound";
    els.sound.setAttribute("aria-pressed", "false");
  } else {
    els.sound.textContent = "Tap to start sound";
    els.sound.setAttribute("aria-pressed", "false");
  }
  els.sound.classList.toggle("active", metronome.sound);
}

async function keepAwake() {
  // a tablet on the handlebars must not dim mid-session; refused (or absent) is fine
  try {
    if (navigator.wakeLock && document.visibilityState === "visible") {
      await navigator.wakeLock.request("screen");
    }
  } catch {
    // no wake lock: the screen may dim, the cues still come
  }
}

els.sound.addEventListener("click", async () => {
  if (metronome.sound) {
    metronome.mute(true);
    return;
  }
  let on = false;
  try {
    on = await metronome.enableSound();
  } catch {
    // resume() refused: the button stays "Tap to start sound" for another try
  }
  if (metronome.ctx === null) {
    els.sound.textContent = "Sound is not available in this browser";
    els.sound.disabled = true;
    return;
  }
  keepAwake();
  renderSound();
  if (!on && !metronome.sound) {
    // the audio output did not start (no sound device?): the beat light still flashes
    els.sound.textContent = "No sound output · tap to try again";
  }
});

document.addEventListener("visibilitychange", () => {
  if (document.visibilityState === "visible" && metronome.ctx !== null) {
    keepAwake();
  }
});

setInterval(renderPhase, TICK_MS);
show("connecting");
renderSound();
connect();
