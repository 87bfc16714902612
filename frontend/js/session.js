// The live session: /ws/sessions/{id}/live (backfill, then samples, ticks, alarms, ...)
// drawn with plotly (newPlot once, extendTraces as data arrive), the cue as the subject
// sees it, alarms with acknowledgement, a stale-data banner, the session controls, a
// marker, and the links of the subject screen and the phone page.
//
// The traces live in the plot divs' `.data`, so a test can read what the page shows.
// The VO2 plot (VO2_est and its target, ml/min/kg) shows once a tick carries either; a
// PRBS session's current bit shows in the facts line.
//
// The parts, in session/: state.js (what the page knows), plots.js, live.js (the socket
// and its messages), alarms.js, events.js (markers and the action log), render.js (what
// each frame shows) and controls.js (the buttons and links).

import {
  ApiError,
  CONTROLLERS,
  EXERCISES,
  api,
  fmtDuration,
  initHeader,
  requireClinician,
  showError,
} from "./api.js";
import { renderAlarms } from "./session/alarms.js";
import { act, addMarker, setupPhone, share, toggleWindow } from "./session/controls.js";
import { showMarker } from "./session/events.js";
import { connect, handle, notFound } from "./session/live.js";
import { flush, makePlots } from "./session/plots.js";
import { render } from "./session/render.js";
import { $, FLUSH_MS, setState, sid, view } from "./session/state.js";

// the controllers the server names in the modes without an HR controller
const MODE_CONTROLLERS = {
  "prbs-open-loop": "none (PRBS, open loop)",
  "vo2-sbf": "VO2 self-biofeedback (±5 %)",
  "vo2-model": "VO2 model-based control",
};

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
