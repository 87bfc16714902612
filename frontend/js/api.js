// Shared helpers of the clinician pages: same-origin fetch with the session cookie, error
// display, small DOM builders and the exercise facts the pages show.
//
// Every page is served with `script-src 'self'; style-src 'self'`, so nothing here writes
// inline styles as markup; user data only ever reaches the page as text nodes.

// The bands, with the safety rules' numbers, come from the service (GET /api/config, read
// at sign-in by loadConfig): the pages keep no copy of them.
export const EXERCISES = {
  walking: { band: null, unit: "steps/min", label: "Walking" },
  cycling: { band: null, unit: "pedals/min", label: "Cycling" },
  rowing: { band: null, unit: "strokes/min", label: "Rowing" },
};

/** The service's rules (max_step_hz, cue_ttl_s, hr_ceiling_fraction, hr_ceiling_range). */
export const CONFIG = {};

/** Read the service's rules into CONFIG and the exercises' bands into EXERCISES. */
export async function loadConfig() {
  const config = await api("/api/config");
  Object.assign(CONFIG, config);
  for (const [name, rules] of Object.entries(config.exercises)) {
    if (EXERCISES[name]) EXERCISES[name].band = rules.band_hz;
  }
  return CONFIG;
}

export const CONTROLLERS = {
  "adaptive-hinf": "Adaptive H∞",
  "adaptive-hinf-2dof": "Adaptive H∞ (2-DOF)",
  "adaptive-hinf-preview": "Adaptive H∞ (2-DOF, preview)",
  "mpc-causal": "MPC (causal)",
  "fixed-hinf": "Fixed H∞",
  pi: "PI",
  mpc: "MPC",
};

/** Why a request failed: the HTTP status and the server's message. */
export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.name = "ApiError";
    this.status = status;
  }
}

function detailText(body, status) {
  const detail = body && body.detail;
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    // FastAPI's 422: one entry per bad field, with where it sits in the body
    return detail
      .map((d) => {
        const loc = Array.isArray(d.loc) ? d.loc.filter((p) => p !== "body").join(".") : "";
        const msg = String(d.msg);
        // the server's message names its field already ("age: Input should be …")
        return loc && !msg.startsWith(`${loc}: `) ? `${loc}: ${msg}` : msg;
      })
      .join("; ");
  }
  return `request failed (HTTP ${status})`;
}

/**
 * Call the API; resolves to the parsed JSON body (null for 204), rejects with ApiError.
 * A 401 on a page that needs a clinician sends the browser to the sign-in page, unless
 * `allow401` is set (the sign-in page's own check).
 */
export async function api(path, { method = "GET", body, allow401 = false } = {}) {
  const init = { method, credentials: "same-origin", headers: { Accept: "application/json" } };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let resp;
  try {
    resp = await fetch(path, init);
  } catch (exc) {
    throw new ApiError(0, `the service cannot be reached (${exc.message})`);
  }
  if (resp.status === 204) return null;
  let data = null;
  const text = await resp.text();
  if (text) {
    try {
      data = JSON.parse(text);
    } catch {
      data = null;
    }
  }
  if (!resp.ok) {
    if (resp.status === 401 && !allow401) {
      goSignIn();
    }
    throw new ApiError(resp.status, detailText(data, resp.status));
  }
  return data;
}

/** Send the browser to the sign-in page, coming back here afterwards. */
export function goSignIn() {
  const here = location.pathname + location.search;
  location.assign(here === "/" ? "/" : `/?next=${encodeURIComponent(here)}`);
}

/** Build an element: el("a", {href: "/x", class: "btn"}, "text", child, ...). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on") && typeof v === "function") node.addEventListener(k.slice(2), v);
    else if (v === true) node.setAttribute(k, "");
    else node.setAttribute(k, String(v));
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

/** Show an error (or clear it with null) in a role="alert" element. */
export function showError(target, err) {
  const box = typeof target === "string" ? document.getElementById(target) : target;
  if (!box) return;
  if (!err) {
    box.textContent = "";
    box.hidden = true;
    return;
  }
  box.textContent = err instanceof Error ? err.message : String(err);
  box.hidden = false;
}

/** A short status message (role="status") that clears itself. */
export function flash(target, message, ms = 4000) {
  const box = typeof target === "string" ? document.getElementById(target) : target;
  if (!box) return;
  box.textContent = message;
  box.hidden = false;
  clearTimeout(box._flashTimer);
  box._flashTimer = setTimeout(() => {
    box.textContent = "";
    box.hidden = true;
  }, ms);
}

/** Seconds as m:ss (or h:mm:ss). */
export function fmtDuration(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "–";
  const s = Math.max(0, Math.round(seconds));
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const ss = String(s % 60).padStart(2, "0");
  return h ? `${h}:${String(m).padStart(2, "0")}:${ss}` : `${m}:${ss}`;
}

/** A number with `digits` decimals, or a dash when missing. */
export function fmt(x, digits = 0) {
  return x === null || x === undefined || !Number.isFinite(x) ? "–" : x.toFixed(digits);
}

/** A cadence in Hz with its per-minute value in the exercise's unit. */
/** A heart rate as the report writes it: whole, or to 0.1 bpm when it is not. */
export function bpmText(bpm) {
  const tenths = Math.round(bpm * 10);
  return tenths % 10 === 0 ? String(tenths / 10) : (tenths / 10).toFixed(1);
}

export function fmtEr(hz, exercise) {
  if (hz === null || hz === undefined || !Number.isFinite(hz)) return "–";
  const unit = (EXERCISES[exercise] || {}).unit || "/min";
  return `${hz.toFixed(2)} Hz (${(hz * 60).toFixed(0)} ${unit})`;
}

/** A date-time string of the API as local text. */
export function fmtDate(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? iso : d.toLocaleString();
}

/** The clinician signed in, or a redirect to the sign-in page. */
export async function requireClinician() {
  const me = await api("/api/auth/me");
  await loadConfig();
  return me;
}

/** Fill the page header (who is signed in) and wire its sign-out button. */
export function initHeader(me) {
  const who = document.getElementById("who");
  if (who) who.textContent = me ? me.email : "";
  for (const id of ["site-nav", "account"]) {
    const node = document.getElementById(id);
    if (node) node.hidden = !me;
  }
  for (const a of document.querySelectorAll("#site-nav a")) {
    if (a.getAttribute("href") === location.pathname) a.setAttribute("aria-current", "page");
  }
  const out = document.getElementById("sign-out");
  if (out && !out._wired) {
    out._wired = true;
    out.addEventListener("click", async () => {
      try {
        await api("/api/auth/logout", { method: "POST", allow401: true });
      } finally {
        location.assign("/");
      }
    });
  }
}

/** The phase a session is in at session time t, and the seconds left in it. */
export function phaseAt(phases, t) {
  let acc = 0;
  for (const p of phases || []) {
    acc += p.duration_s;
    if (t < acc) return { phase: p, left: acc - t };
  }
  const last = (phases || [])[phases.length - 1];
  return { phase: last || null, left: 0 };
}

export const CUE_TEXT = {
  speed_up: "SPEED UP",
  slow_down: "SLOW DOWN",
  maintain: "MAINTAIN",
  stop: "STOP",
  rest: "REST",
  advisory: "ADVISORY",
};

export const STATE_TEXT = {
  created: "created (not started)",
  running: "running",
  finished: "finished",
  interrupted: "interrupted",
  stopped: "stopped",
};
