// The session page's shared state: what it knows of the session (`view`), the session's
// id from the URL, and the live socket (`conn.ws`), with the two things every part sets:
// the session's state and the connection line.

export const $ = (id) => document.getElementById(id);

export const STALE_MS = 3000;
export const FLUSH_MS = 250;
export const ENDED = new Set(["finished", "stopped"]);

export const sid = Number((location.pathname.match(/^\/sessions\/(\d+)/) || [])[1]);

export const view = {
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

// the live socket, null while there is none
export const conn = { ws: null };

export function connStatus(text) {
  $("conn-status").textContent = text;
}

export function setState(state) {
  if (!state || state === view.state) return;
  const wasRunning = view.state === "running";
  view.state = state;
  // a session that just started has not had time to send anything yet
  if (state === "running" && !wasRunning) view.lastMsgWall = performance.now();
  if (ENDED.has(state)) {
    view.ended = true;
    if (conn.ws && conn.ws.readyState === WebSocket.OPEN) connStatus("session ended: no live data");
  }
}
