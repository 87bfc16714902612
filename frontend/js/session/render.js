// What the session page shows each frame: the stale-data banner, the state and loop
// chips, the facts, the latest values against their targets, the cue as the subject sees
// it, the PRBS bit, and which controls and reports are available.

import { CONFIG, CUE_TEXT, EXERCISES, STATE_TEXT, fmt, fmtDuration, fmtEr, phaseAt } from "../api.js";
import { $, ENDED, STALE_MS, sid, view } from "./state.js";

const IN_RANGE_BPM = 5;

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

export function render() {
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
