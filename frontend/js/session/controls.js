// The session's controls: start, resume, loop on and off, stop, a marker with a note,
// the subject-screen link with its QR code, the phone page's link, and the plots' window.

import { STATE_TEXT, api, el, flash, showError } from "../api.js";
import { scheduleAlarmRefresh } from "./alarms.js";
import { showMarker } from "./events.js";
import { connect } from "./live.js";
import { flush } from "./plots.js";
import { render } from "./render.js";
import { $, conn, setState, sid, view } from "./state.js";

export async function act(action, button) {
  button.disabled = true;
  showError("page-error", null);
  try {
    const s = await api(`/api/sessions/${sid}/${action}`, { method: "POST" });
    setState(s.state);
    view.loopOn = s.loop_on;
    flash("action-status", `${button.textContent}: done (${STATE_TEXT[s.state] || s.state})`);
    if (action === "start" || action === "resume") {
      view.ended = false;
      if (!conn.ws) connect();
    }
    if (action === "stop") scheduleAlarmRefresh(300);
  } catch (exc) {
    showError("page-error", exc);
  } finally {
    render();
  }
}

export async function addMarker(event) {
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

export async function share() {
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

export async function setupPhone() {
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

export function toggleWindow() {
  view.wholeSession = !view.wholeSession;
  const b = $("btn-window");
  b.setAttribute("aria-pressed", String(view.wholeSession));
  b.textContent = view.wholeSession ? "Show last 10 min" : "Show whole session";
  flush();
}
