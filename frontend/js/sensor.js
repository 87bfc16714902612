// The phone sensor page, /sensor/{device-token}: the phone in a thigh pocket streams its
// accelerometer (and, where the browser has Web Bluetooth, a chest belt's heart rate and
// R-R intervals) to /ws/ingest?token=… as {"type": "samples", "acc": [[t, ax, ay, az], …],
// "hr": [[t, bpm], …], "rr": [[t, rr_s], …]}, t in seconds from Start on the page clock
// (performance.now), increasing.
//
// The accelerometer goes out resampled onto a regular 50-Hz grid (linear interpolation
// between events, t = k × 20 ms): the server's cadence estimator counts samples as a 50-Hz
// series, and phones fire devicemotion at 50, 60 or 100 Hz, or irregularly. A gap of more
// than 0.5 s (the page hidden, the phone asleep) is not bridged: the grid restarts after it,
// as the server's estimator does.
//
// Every 200 ms the new records become one batch in a queue. Batches leave in order, one
// message at a time: the next goes when the server has answered the last, and takes every
// batch queued meanwhile (at most MAX_RECORDS records; at most MAX_SENDS_PER_S messages a
// second: the server allows 5000 and 20, and 500 records a second after a burst of 20,000,
// several times what the sensors here send). Waiting for each answer keeps the order without
// sequence numbers. The server answers once the records are committed to its store:
// {"type": "accepted"} removes the message's batches (the few it "refused", out of order,
// count as dropped); a "rate-limited", "busy" or "not-stored" error puts them back at the
// head and pauses; another error drops them (their records could never be accepted). When the socket drops, the message in flight goes back
// to the head of the queue and the page reconnects with a growing delay; the queue keeps at
// most MAX_BUFFER_S seconds of data, the oldest dropped first. A message in flight at a
// drop may reach the server twice; the server skips the records it already has (its reply
// counts them as "duplicates", not "accepted") without raising a device fault.
//
// For tests, window.cardiopaceSensor = {parseHeartRate, stats(), simulateDrop(ms)}.

import { Resampler, parseHeartRate } from "./sensor/signals.js";

const BATCH_MS = 200;
const MAX_RECORDS = 4000;
const MAX_SENDS_PER_S = 10;
const MAX_IN_FLIGHT = 1;
const MAX_BUFFER_S = 60;
const PAUSE_MS = 1000;
// a socket whose answer is this late is taken as dead (a phone changing networks can leave
// one half-open, with no close event for minutes)
const REPLY_TIMEOUT_MS = 10000;
const FIRST_BACKOFF_MS = 500;
const MAX_BACKOFF_MS = 8000;
const FAILURES_BEFORE_WARNING = 3;
const NO_MOTION_WARNING_MS = 3000;
// the server's sample ranges: a record outside makes it refuse the whole message
const MAX_ACC = 16 * 9.80665;
const RR_RANGE_S = [0.2, 3.0];
const HR_RANGE_BPM = [0, 300];

const $ = (id) => document.getElementById(id);

const els = {
  root: $("sensor"),
  mark: $("connection-mark"),
  connection: $("connection-text"),
  message: $("message"),
  start: $("start"),
  belt: $("belt"),
  beltNote: $("belt-note"),
  accRate: $("acc-rate"),
  accLast: $("acc-last"),
  beltState: $("belt-state"),
  hrLast: $("hr-last"),
  rrLast: $("rr-last"),
  accepted: $("accepted"),
  queued: $("queued"),
  dropped: $("dropped"),
};

const CONNECTION = {
  idle: ["○", "Not started"],
  connecting: ["◐", "Connecting…"],
  open: ["●", "Connected · sending"],
  paused: ["●", "Connected · paused"],
  reconnecting: ["◐", "Connection lost · reconnecting"],
  unreachable: ["✕", "Cannot reach a live session for this device · retrying"],
  "no-session": ["○", "No live session uses this device yet · waiting for one"],
  ended: ["■", "The session has ended · waiting for the next one"],
  replaced: ["✕", "This link is no longer valid: open the phone page link from the session again"],
};

// close codes of the server (api/ws.py): the token is not (or no longer) valid; no live
// session uses this device
const CLOSE_TOKEN = 4401;
const CLOSE_NO_SESSION = 4404;

const state = {
  running: false,
  t0Ms: null,
  connection: "idle",
  ws: null,
  opened: false,
  failures: 0,
  backoffMs: FIRST_BACKOFF_MS,
  reconnectTimer: null,
  blockedUntilMs: 0,
  pausedUntilMs: 0,
  sends: [],
  sentAtMs: 0,
  queue: [],
  inFlight: [],
  pending: { acc: [], hr: [], rr: [] },
  motionEvents: 0,
  sentAcc: [],
  last: { acc: null, hr: null, rr: null },
  generated: { acc: 0, hr: 0, rr: 0 },
  accepted: 0,
  dropped: 0,
  rejected: 0,
  flushTimer: null,
  uiTimer: null,
  startedAtMs: null,
};

function token() {
  const parts = location.pathname.split("/").filter(Boolean);
  return decodeURIComponent(parts[parts.length - 1] || "");
}

function seconds(ms) {
  return (ms - state.t0Ms) / 1000;
}

function round(x, digits) {
  const f = 10 ** digits;
  return Math.round(x * f) / f;
}

// -- accelerometer: resampled onto the 50-Hz grid (sensor/signals.js) ----------------------

const clip = (a) => Math.max(-MAX_ACC, Math.min(MAX_ACC, a));

const resampler = new Resampler((t, [x, y, z]) => {
  const rec = [round(t, 3), clip(round(x, 4)), clip(round(y, 4)), clip(round(z, 4))];
  state.pending.acc.push(rec);
  state.generated.acc += 1;
  state.sentAcc.push(performance.now());
  state.last.acc = rec;
});

function onMotion(event) {
  if (!state.running) {
    return;
  }
  const a = event.accelerationIncludingGravity;
  if (!a || ![a.x, a.y, a.z].every((v) => typeof v === "number" && Number.isFinite(v))) {
    return;
  }
  state.motionEvents += 1;
  // an event's timeStamp is on the performance.now() clock (some old engines: epoch ms)
  const ms = event.timeStamp > 0 && event.timeStamp < 1e12 ? event.timeStamp : performance.now();
  const t = seconds(ms);
  if (t < 0) {
    return;
  }
  resampler.push(t, a.x, a.y, a.z);
}

// -- heart-rate belt (Bluetooth Heart Rate Measurement, 0x2A37; sensor/signals.js) ---------

const belt = { device: null, lastBeat: null, retries: 0 };

function onHeartRate(dv) {
  if (!state.running) {
    return;
  }
  let m;
  try {
    m = parseHeartRate(dv);
  } catch (err) {
    showMessage(`Belt: unreadable measurement (${err.message})`);
    return;
  }
  const t = seconds(performance.now());
  if (m.contact === false) {
    els.beltState.textContent = "connected · no skin contact";
    return;
  }
  els.beltState.textContent = "connected";
  if (m.bpm >= HR_RANGE_BPM[0] && m.bpm <= HR_RANGE_BPM[1]) {
    const rec = [round(t, 3), m.bpm];
    state.pending.hr.push(rec);
    state.generated.hr += 1;
    state.last.hr = rec;
  }
  // Beat times: the server derives HR from the beats' times, so they follow the R-R
  // values one after the other, anchored to the notification (the last beat is about
  // now); re-anchored when they drift by more than a second (beats the belt missed).
  const total = m.rr.reduce((s, x) => s + x, 0);
  let beat = t - total;
  if (belt.lastBeat !== null && Math.abs(belt.lastBeat - beat) < 1.0) {
    beat = belt.lastBeat;
  }
  for (const rr of m.rr) {
    beat += rr;
    if (rr < RR_RANGE_S[0] || rr > RR_RANGE_S[1] || beat < 0) {
      continue;
    }
    if (belt.lastBeat !== null && beat <= belt.lastBeat) {
      continue;
    }
    const rec = [round(beat, 4), round(rr, 4)];
    state.pending.rr.push(rec);
    state.generated.rr += 1;
    state.last.rr = rec;
    belt.lastBeat = beat;
  }
}

async function attachBelt() {
  const server = await belt.device.gatt.connect();
  const service = await server.getPrimaryService("heart_rate");
  const ch = await service.getCharacteristic("heart_rate_measurement");
  ch.addEventListener("characteristicvaluechanged", (e) => onHeartRate(e.target.value));
  await ch.startNotifications();
  belt.retries = 0;
  els.beltState.textContent = "connected";
}

function onBeltLost() {
  els.beltState.textContent = "lost · reconnecting";
  belt.lastBeat = null;
  if (belt.retries >= 5) {
    els.beltState.textContent = "lost · tap “Connect heart-rate belt” again";
    return;
  }
  const wait = 1000 * 2 ** belt.retries;
  belt.retries += 1;
  setTimeout(() => {
    attachBelt().catch(() => onBeltLost());
  }, wait);
}

async function connectBelt() {
  try {
    const device = await navigator.bluetooth.requestDevice({ filters: [{ services: ["heart_rate"] }] });
    if (belt.device !== null && belt.device !== device) {
      belt.device.removeEventListener("gattserverdisconnected", onBeltLost);
    }
    belt.device = device;
    belt.retries = 0;
    device.addEventListener("gattserverdisconnected", onBeltLost);
    els.beltState.textContent = "connecting…";
    await attachBelt();
    showMessage("");
  } catch (err) {
    if (err && err.name === "NotFoundError") {
      showMessage("No belt chosen.");
    } else {
      showMessage(`Belt: ${err && err.message ? err.message : err}`);
    }
    if (belt.device === null) {
      els.beltState.textContent = "not connected";
    }
  }
}

// -- the queue ---------------------------------------------------------------------------

function recordCount(b) {
  return b.acc.length + b.hr.length + b.rr.length;
}

function span(b) {
  const ts = [b.acc, b.hr, b.rr].filter((l) => l.length > 0).flatMap((l) => [l[0][0], l[l.length - 1][0]]);
  return [Math.min(...ts), Math.max(...ts)];
}

function flush() {
  const p = state.pending;
  if (p.acc.length + p.hr.length + p.rr.length > 0) {
    const batch = { acc: p.acc, hr: p.hr, rr: p.rr };
    [batch.t0, batch.t1] = span(batch);
    batch.n = recordCount(batch);
    state.queue.push(batch);
    state.pending = { acc: [], hr: [], rr: [] };
  }
  trim();
  const ws = state.ws;
  if (ws !== null && state.inFlight.length > 0 && performance.now() - state.sentAtMs > REPLY_TIMEOUT_MS) {
    dropSocket(ws);
    ws.close(4000, "no answer");
    return;
  }
  pump();
}

function trim() {
  const q = state.queue;
  if (q.length === 0) {
    return;
  }
  const newest = q[q.length - 1].t1;
  while (q.length > 1 && newest - q[0].t0 > MAX_BUFFER_S) {
    state.dropped += q.shift().n;
  }
}

function merged() {
  const out = { acc: [], hr: [], rr: [], n: 0 };
  while (state.queue.length > 0) {
    const b = state.queue[0];
    if (out.n > 0 && out.n + b.n > MAX_RECORDS) {
      break;
    }
    state.queue.shift();
    out.acc.push(...b.acc);
    out.hr.push(...b.hr);
    out.rr.push(...b.rr);
    out.n += b.n;
  }
  [out.t0, out.t1] = span(out);
  return out;
}

function pump() {
  const ws = state.ws;
  if (ws === null || ws.readyState !== WebSocket.OPEN) {
    return;
  }
  const now = performance.now();
  if (now < state.pausedUntilMs) {
    return;
  }
  state.sends = state.sends.filter((t) => now - t < 1000);
  while (state.queue.length > 0 && state.inFlight.length < MAX_IN_FLIGHT && state.sends.length < MAX_SENDS_PER_S) {
    const batch = merged();
    const msg = { type: "samples" };
    for (const key of ["acc", "hr", "rr"]) {
      if (batch[key].length > 0) {
        msg[key] = batch[key];
      }
    }
    ws.send(JSON.stringify(msg));
    state.inFlight.push(batch);
    state.sends.push(now);
    state.sentAtMs = now;
  }
}

function onReply(event) {
  let msg;
  try {
    msg = JSON.parse(event.data);
  } catch {
    return;
  }
  if (msg === null || typeof msg !== "object") {
    return;
  }
  if (msg.type === "accepted") {
    const b = state.inFlight.shift();
    if (b !== undefined) {
      state.accepted += Number.isFinite(msg.accepted) ? msg.accepted : b.n;
      if (Number.isFinite(msg.refused) && msg.refused > 0) {
        state.rejected += msg.refused;
        state.dropped += msg.refused;
      }
    }
    pump();
  } else if (msg.type === "error") {
    const b = state.inFlight.shift();
    if (msg.code === "rate-limited" || msg.code === "busy" || msg.code === "not-stored") {
      if (b !== undefined) {
        state.queue.unshift(b);
      }
      state.pausedUntilMs = performance.now() + PAUSE_MS;
      setTimeout(pump, PAUSE_MS);
    } else if (msg.code === "closed") {
      // the session that used this device is over; a new one may start later
      if (b !== undefined) {
        state.dropped += b.n;
      }
      endOfSession();
    } else {
      if (b !== undefined) {
        state.rejected += b.n;
        state.dropped += b.n;
      }
      showMessage(`The server refused a batch: ${msg.message || msg.code}`);
    }
  }
}

// -- the socket --------------------------------------------------------------------------

function setConnection(name) {
  state.connection = name;
  const [mark, text] = CONNECTION[name];
  els.root.dataset.connection = name;
  els.mark.textContent = mark;
  els.connection.textContent = text;
}

function showMessage(text) {
  els.message.textContent = text;
}

function connect() {
  state.reconnectTimer = null;
  if (!state.running && state.queue.length === 0) {
    return;
  }
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${scheme}://${location.host}/ws/ingest?token=${encodeURIComponent(token())}`);
  state.ws = ws;
  if (!["unreachable", "ended", "no-session"].includes(state.connection)) {
    setConnection(state.opened ? "reconnecting" : "connecting");
  }
  let opened = false;
  ws.addEventListener("open", () => {
    opened = true;
    state.opened = true;
    state.failures = 0;
    state.backoffMs = FIRST_BACKOFF_MS;
    setConnection(state.running ? "open" : "paused");
    showMessage("");
    pump();
    render();
  });
  ws.addEventListener("message", (event) => {
    // a late answer on a socket already given up must not settle the new one's message
    if (state.ws === ws) {
      onReply(event);
    }
  });
  ws.addEventListener("close", (event) => {
    if (state.ws !== ws) {
      return;
    }
    if (!opened) {
      state.failures += 1;
    }
    if (event.code === CLOSE_TOKEN) {
      // the device's token was replaced (a new phone link) or the device deleted: nothing
      // this page holds can be sent any more
      state.ws = null;
      stop();
      state.queue = [];
      state.inFlight = [];
      setConnection("replaced");
      return;
    }
    const ended = state.connection === "ended";
    dropSocket(ws);
    if (event.code === CLOSE_NO_SESSION) {
      setConnection(ended ? "ended" : "no-session");
    }
  });
}

/** Forget a closed (or dead) socket: what was in flight goes first on the next one. */
function dropSocket(ws) {
  if (state.ws !== ws) {
    return;
  }
  state.ws = null;
  state.queue = [...state.inFlight.splice(0), ...state.queue];
  if (state.connection !== "ended" && state.connection !== "no-session") {
    const stuck = state.failures >= FAILURES_BEFORE_WARNING;
    setConnection(stuck ? "unreachable" : "reconnecting");
  }
  scheduleReconnect();
}

function scheduleReconnect(minMs = 0) {
  if (state.reconnectTimer !== null) {
    return;
  }
  const wait = Math.max(state.backoffMs, minMs, state.blockedUntilMs - performance.now());
  state.backoffMs = Math.min(MAX_BACKOFF_MS, state.backoffMs * 2);
  state.reconnectTimer = setTimeout(connect, wait);
}

function endOfSession() {
  setConnection("ended");
  state.queue = [];
  state.inFlight = [];
  if (state.ws !== null) {
    state.ws.close(1000, "session ended");
  }
  state.backoffMs = MAX_BACKOFF_MS;
}

// -- start / stop ------------------------------------------------------------------------

async function askMotionPermission() {
  // iOS asks the user, once, from a gesture; elsewhere there is nothing to ask
  if (typeof DeviceMotionEvent !== "undefined" && typeof DeviceMotionEvent.requestPermission === "function") {
    const answer = await DeviceMotionEvent.requestPermission();
    return answer === "granted";
  }
  return true;
}

async function keepAwake() {
  try {
    if (navigator.wakeLock && document.visibilityState === "visible") {
      await navigator.wakeLock.request("screen");
    }
  } catch {
    // no wake lock: keep the screen on by hand
  }
}

async function start() {
  let granted;
  try {
    granted = await askMotionPermission();
  } catch (err) {
    granted = false;
    showMessage(`Motion sensors: ${err && err.message ? err.message : err}`);
  }
  if (!granted) {
    showMessage("Motion sensors are not allowed: allow them in the browser's settings and tap Start again.");
    return;
  }
  if (typeof DeviceMotionEvent === "undefined") {
    showMessage("This browser gives no motion data; only a heart-rate belt can be streamed.");
  }
  if (state.t0Ms === null) {
    state.t0Ms = performance.now();
  }
  state.running = true;
  state.startedAtMs = performance.now();
  state.motionEvents = 0;
  resampler.reset();
  window.addEventListener("devicemotion", onMotion);
  if (state.flushTimer === null) {
    state.flushTimer = setInterval(flush, BATCH_MS);
  }
  if (state.ws === null && state.reconnectTimer === null) {
    connect();
  } else if (state.connection === "paused") {
    setConnection("open");
  }
  els.start.textContent = "Stop";
  els.root.dataset.running = "true";
  els.belt.disabled = false;
  keepAwake();
}

function stop() {
  state.running = false;
  window.removeEventListener("devicemotion", onMotion);
  resampler.reset();
  els.start.textContent = "Start";
  els.root.dataset.running = "false";
  if (state.connection === "open") {
    setConnection("paused");
  }
  // what is queued still goes out
  flush();
}

// -- the display -------------------------------------------------------------------------

function fmt(x, digits) {
  return Number.isFinite(x) ? x.toFixed(digits) : "–";
}

function render() {
  const now = performance.now();
  state.sentAcc = state.sentAcc.filter((t) => now - t < 1000);
  els.accRate.textContent = String(state.sentAcc.length);
  const a = state.last.acc;
  els.accLast.textContent = a === null ? "–" : `${fmt(a[1], 2)}, ${fmt(a[2], 2)}, ${fmt(a[3], 2)}`;
  els.hrLast.textContent = state.last.hr === null ? "–" : `${state.last.hr[1]} bpm`;
  els.rrLast.textContent = state.last.rr === null ? "–" : `${fmt(state.last.rr[1], 3)} s`;
  els.accepted.textContent = String(state.accepted);
  const waiting = [...state.inFlight, ...state.queue];
  const secondsQueued = waiting.length === 0 ? 0 : waiting[waiting.length - 1].t1 - waiting[0].t0;
  els.queued.textContent = `${fmt(Math.max(0, secondsQueued), 1)} s of data`;
  els.dropped.textContent = `${state.dropped} records`;
  if (
    state.running &&
    state.motionEvents === 0 &&
    state.startedAtMs !== null &&
    now - state.startedAtMs > NO_MOTION_WARNING_MS &&
    els.message.textContent === ""
  ) {
    showMessage("No motion data yet: this device may have no accelerometer, or the browser blocks it.");
  }
  if (state.motionEvents > 0 && els.message.textContent.startsWith("No motion data")) {
    showMessage("");
  }
}

// -- wiring ------------------------------------------------------------------------------

els.start.addEventListener("click", () => {
  if (state.running) {
    stop();
  } else {
    start();
  }
});

if (navigator.bluetooth && typeof navigator.bluetooth.requestDevice === "function") {
  els.belt.hidden = false;
  els.belt.disabled = true;
  els.beltNote.textContent = "Start first, then connect the belt.";
  els.belt.addEventListener("click", connectBelt);
} else {
  els.beltState.textContent = "not available in this browser";
}

document.addEventListener("visibilitychange", () => {
  if (document.visibilityState === "visible" && state.running) {
    keepAwake();
  }
});

window.cardiopaceSensor = {
  parseHeartRate,
  stats: () => ({
    running: state.running,
    connection: state.connection,
    generated: { ...state.generated },
    accepted: state.accepted,
    dropped: state.dropped,
    rejected: state.rejected,
    queued: state.queue.reduce((s, b) => s + b.n, 0),
    inFlight: state.inFlight.reduce((s, b) => s + b.n, 0),
    pending: recordCount(state.pending),
    motionEvents: state.motionEvents,
  }),
  // a network drop, for tests: the socket closes and stays away for `ms`
  simulateDrop: (ms) => {
    state.blockedUntilMs = performance.now() + ms;
    if (state.ws !== null) {
      state.ws.close(4000, "simulated network drop");
    }
  },
};

state.uiTimer = setInterval(render, 500);
render();
