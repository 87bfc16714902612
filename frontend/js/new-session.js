// New session: subject, exercise and its band, protocol (a preset or an edited phase
// table), controller, device, HR ceiling; POST /api/sessions, then the live page.

import {
  CONFIG,
  EXERCISES,
  api,
  bpmText,
  el,
  fmtDuration,
  initHeader,
  requireClinician,
  showError,
} from "./api.js";
import { addFault, readDevice, renderDevices, showDeviceSource } from "./new-session/device.js";
import { $, fail, numberIn } from "./new-session/fields.js";

// The presets come from GET /api/protocols?exercise=… (the PRBS levels depend on the
// exercise): [{name, mode, description, band, phases: [{name, duration_s, target_bpm,
// target_vo2, er_hz, bit}]}]. The table's target column follows the preset's mode.
const MIN_REST_S = 60;
const DURATION = [10, 7200];
const TARGET = [40, 220];
const VO2_TARGET = [3, 80];
const MAX_PHASES = 50;

let subjects = [];
let devices = [];
let phases = [];
let presets = []; // of the exercise shown
let presetsFor = null; // the exercise `presets` belong to
let presetsRequest = 0;

// what each mode's target column holds, and how the HR controller figures in it
const MODES = {
  hr: { head: "Target HR (bpm)", note: "" },
  "vo2-sbf": {
    head: "Target VO2 (ml/min/kg)",
    note: "Not used in a VO2 self-biofeedback session: the ±5 % rule on VO2_est chooses the cue.",
  },
  "vo2-control": {
    head: "Target VO2 (ml/min/kg)",
    note: "Not used in a VO2 control session: the model-based VO2 controller chooses ER_T.",
  },
  prbs: {
    head: "Cadence",
    note: "Not used in a PRBS session: open loop, the cadence follows the bits.",
  },
};
const INITIAL_MODEL_HINT = {
  auto: "The subject's identified models for this exercise when there are some, else the thesis's mean models.",
  personal: "The models identified for this subject and exercise (refused if there are none yet).",
  thesis: "The thesis's mean models, whatever this subject has recorded.",
};

function exercise() {
  const checked = document.querySelector('input[name="exercise"]:checked');
  return checked ? checked.value : "cycling";
}

// -- exercise band -------------------------------------------------------------------

function showBand(reset) {
  const ex = EXERCISES[exercise()];
  const [lo, hi] = ex.band;
  $("band-info").textContent =
    `${ex.label} band: ${lo}–${hi} Hz (${(lo * 60).toFixed(1)}–${(hi * 60).toFixed(1)} ${ex.unit}). ` +
    "Narrow it below if this subject should stay inside a smaller range.";
  for (const id of ["band-lo", "band-hi"]) {
    $(id).min = String(lo);
    $(id).max = String(hi);
  }
  if (reset) {
    $("band-lo").value = String(lo);
    $("band-hi").value = String(hi);
  }
  bandState();
}

function readBand() {
  const ex = EXERCISES[exercise()];
  const [lo, hi] = ex.band;
  for (const id of ["band-lo", "band-hi"]) $(id).removeAttribute("aria-invalid");
  const a = numberIn($("band-lo"), "Band low", lo, hi, "Hz");
  const b = numberIn($("band-hi"), "Band high", lo, hi, "Hz");
  if (!(a < b)) fail($("band-hi"), `Band high must exceed band low (${a} Hz).`);
  return a === lo && b === hi ? null : [a, b];
}

function bandState() {
  // a live description only: it names a bad value without moving the focus
  const [lo, hi] = EXERCISES[exercise()].band;
  const a = Number($("band-lo").value);
  const b = Number($("band-hi").value);
  let text;
  if (!(a >= lo && a <= hi && b >= lo && b <= hi)) text = `Both edges must lie within ${lo}–${hi} Hz.`;
  else if (!(a < b)) text = "Band high must exceed band low.";
  else if (a === lo && b === hi) text = "The whole band.";
  else text = `Narrowed to ${a}–${b} Hz.`;
  $("band-state").textContent = text;
}

// -- protocol presets ----------------------------------------------------------------

function currentPreset() {
  return presets.find((p) => p.name === $("preset").value) || null;
}

function mode() {
  const p = currentPreset();
  return p ? p.mode : "hr";
}

// the field a phase row of this mode carries
function targetField(m = mode()) {
  if (m === "prbs") return "er_hz";
  return m === "hr" ? "target_bpm" : "target_vo2";
}

function unit() {
  return EXERCISES[exercise()].unit;
}

// a cadence in Hz as the table shows it: per minute, two decimals at most
const perMin = (hz) => (Number.isFinite(hz) ? Number((hz * 60).toFixed(2)) : NaN);

async function loadPresets() {
  const ex = exercise();
  const request = ++presetsRequest;
  let list;
  try {
    list = await api(`/api/protocols?exercise=${encodeURIComponent(ex)}`);
  } catch (exc) {
    if (request === presetsRequest) {
      showError("page-error", `The protocol presets could not be loaded: ${exc.message}`);
      $("create-session").disabled = true;
    }
    return;
  }
  if (request !== presetsRequest) return; // the exercise changed meanwhile
  showError("page-error", null);
  $("create-session").disabled = false;
  const keep = $("preset").value;
  const wasEdited = presetsFor !== null && phases.length > 0 && edited();
  const oldMode = mode();
  presets = list;
  presetsFor = ex;
  $("preset").replaceChildren(
    ...presets.map((p) => el("option", { value: p.name, selected: p.name === keep }, presetLabel(p))),
  );
  if (!presets.some((p) => p.name === keep) && presets.length) $("preset").value = presets[0].name;
  // an edited HR or VO2 table survives a change of exercise; PRBS levels are the exercise's
  if (wasEdited && mode() === oldMode && mode() !== "prbs") {
    renderPhases();
  } else {
    loadPreset();
  }
}

function presetLabel(p) {
  const total = p.phases.reduce((a, r) => a + r.duration_s, 0);
  return `${p.description} (${fmtDuration(total)})`;
}

// the cadence (Hz) of each bit in the preset: the thesis's two levels
function bitLevels() {
  const levels = { 0: null, 1: null };
  const p = currentPreset();
  for (const r of p ? p.phases : []) {
    if (r.bit === 0 || r.bit === 1) {
      if (levels[r.bit] === null) levels[r.bit] = r.er_hz;
    }
  }
  const [lo, hi] = EXERCISES[exercise()].band;
  if (levels[0] === null) levels[0] = lo + 0.25 * (hi - lo);
  if (levels[1] === null) levels[1] = lo + 0.75 * (hi - lo);
  return levels;
}

// -- phases ----------------------------------------------------------------------------

function edited() {
  const preset = currentPreset();
  if (!preset) return true;
  const rows = preset.phases;
  const same = (a, b) => (a ?? null) === (b ?? null) || (Number.isFinite(a) && Number.isFinite(b) && Math.abs(a - b) < 1e-9);
  return (
    phases.length !== rows.length ||
    phases.some(
      (p, i) =>
        p.name !== rows[i].name ||
        p.duration_s !== rows[i].duration_s ||
        !same(p.target_bpm, rows[i].target_bpm) ||
        !same(p.target_vo2, rows[i].target_vo2) ||
        !same(p.er_hz, rows[i].er_hz) ||
        !same(p.bit, rows[i].bit),
    )
  );
}

function protocolState() {
  const name = $("preset").value;
  if (!currentPreset()) {
    $("protocol-state").textContent = "no preset loaded";
  } else if (edited()) {
    const sent = mode() === "hr" ? "custom" : name;
    $("protocol-state").textContent = `edited table: sent as “${sent}” with these phases`;
  } else {
    $("protocol-state").textContent = `preset “${name}”`;
  }
  const total = phases.reduce((s, p) => s + (Number.isFinite(p.duration_s) ? p.duration_s : 0), 0);
  $("phases-total").textContent = `${total} s (${fmtDuration(total)})`;
}

function showMode() {
  const m = mode();
  const info = MODES[m] || MODES.hr;
  const prbs = m === "prbs";
  $("target-head").textContent = prbs ? `Cadence (${unit()})` : info.head;
  $("bit-head").hidden = !prbs;
  $("phases-total").colSpan = prbs ? 5 : 4;
  $("bit-tools").hidden = !prbs;
  $("controller").disabled = m !== "hr";
  $("controller-note").textContent = info.note;
  const p = currentPreset();
  if (!p) {
    $("preset-hint").textContent = "";
  } else if (prbs) {
    const [lo, hi] = p.band;
    $("preset-hint").textContent =
      `Open loop: each bit holds a fixed cadence, cued by the metronome and an on/off lamp. ` +
      `Cadences must lie in ${perMin(lo)}–${perMin(hi)} ${unit()}.`;
  } else if (m === "hr") {
    $("preset-hint").textContent = "HR targets, 40–220 bpm; the HR controller chooses the cadence.";
  } else {
    $("preset-hint").textContent = `VO2 targets, ${VO2_TARGET[0]}–${VO2_TARGET[1]} ml/min/kg, against VO2_est.`;
  }
}

function targetInput(p, i) {
  const m = mode();
  const n = i + 1;
  if (m === "prbs") {
    const [lo, hi] = EXERCISES[exercise()].band;
    return el("input", {
      type: "number",
      value: Number.isFinite(p.er_hz) ? String(perMin(p.er_hz)) : "",
      min: perMin(lo),
      max: perMin(hi),
      step: "any",
      "aria-label": `Phase ${n} cadence (${unit()})`,
      "data-field": "er_hz",
    });
  }
  const vo2 = m !== "hr";
  const value = vo2 ? p.target_vo2 : p.target_bpm;
  return el("input", {
    type: "number",
    value: Number.isFinite(value) ? String(value) : "",
    min: vo2 ? VO2_TARGET[0] : TARGET[0],
    max: vo2 ? VO2_TARGET[1] : TARGET[1],
    step: vo2 ? "any" : 1,
    "aria-label": vo2 ? `Phase ${n} target VO2 (ml/min/kg)` : `Phase ${n} target HR (bpm)`,
    "data-field": vo2 ? "target_vo2" : "target_bpm",
  });
}

function renderPhases() {
  showMode();
  const m = mode();
  const prbs = m === "prbs";
  const body = $("phases-body");
  body.replaceChildren(
    ...phases.map((p, i) => {
      const rest = i === 0;
      const name = el("input", {
        type: "text",
        value: p.name,
        maxlength: 40,
        "aria-label": `Phase ${i + 1} name`,
        "data-field": "name",
      });
      const dur = el("input", {
        type: "number",
        value: String(p.duration_s),
        min: rest ? MIN_REST_S : DURATION[0],
        max: DURATION[1],
        step: 1,
        "aria-label": `Phase ${i + 1} duration (s)`,
        "data-field": "duration_s",
      });
      const minutes = el("span", { class: "muted" }, fmtDuration(p.duration_s));
      const target = rest ? el("span", { class: "muted" }, "rest: no target") : targetInput(p, i);
      // a corrected value no longer shows as invalid (a submit checks it again)
      for (const input of [name, dur, target]) {
        input.addEventListener("input", () => input.removeAttribute("aria-invalid"));
      }
      name.addEventListener("input", () => {
        p.name = name.value.trim();
        protocolState();
      });
      dur.addEventListener("input", () => {
        p.duration_s = dur.value.trim() === "" ? NaN : Number(dur.value);
        minutes.textContent = fmtDuration(p.duration_s);
        protocolState();
      });
      if (!rest) {
        const field = targetField(m);
        target.addEventListener("input", () => {
          const v = target.value.trim() === "" ? NaN : Number(target.value);
          p[field] = prbs ? v / 60 : v;
          protocolState();
        });
      }
      let bitCell = null;
      if (prbs) {
        if (rest) {
          bitCell = el("span", { class: "muted" }, "–");
        } else {
          bitCell = el(
            "select",
            { "aria-label": `Phase ${i + 1} bit`, "data-field": "bit" },
            ...[0, 1].map((b) => el("option", { value: b, selected: p.bit === b }, String(b))),
          );
          bitCell.addEventListener("change", () => {
            // a bit's cadence is its level: the other bits with that value keep theirs
            p.bit = Number(bitCell.value);
            const same = phases.find((q, j) => j > 0 && q !== p && q.bit === p.bit && Number.isFinite(q.er_hz));
            p.er_hz = same ? same.er_hz : bitLevels()[p.bit];
            target.value = String(perMin(p.er_hz));
            protocolState();
          });
        }
      }
      const remove = el(
        "button",
        {
          type: "button",
          class: "btn small secondary",
          "aria-label": `Remove phase ${i + 1}`,
          disabled: rest || phases.length <= 2,
          onclick: () => {
            phases.splice(i, 1);
            renderPhases();
          },
        },
        "Remove",
      );
      return el(
        "tr",
        {},
        el("td", {}, String(i + 1)),
        el("td", {}, name),
        el("td", {}, dur),
        el("td", {}, minutes),
        el("td", {}, target),
        bitCell ? el("td", {}, bitCell) : null,
        el("td", {}, remove),
      );
    }),
  );
  $("add-phase").disabled = phases.length >= MAX_PHASES;
  if (prbs) {
    const bits = phases.slice(1).map((p) => p.duration_s);
    if (bits.length && bits.every((d) => d === bits[0])) $("bit-duration").value = String(bits[0]);
  }
  protocolState();
}

function loadPreset() {
  const p = currentPreset();
  phases = p
    ? p.phases.map((r) => ({
        name: r.name,
        duration_s: r.duration_s,
        target_bpm: r.target_bpm ?? null,
        target_vo2: r.target_vo2 ?? null,
        er_hz: r.er_hz ?? null,
        bit: r.bit ?? null,
      }))
    : [];
  renderPhases();
}

function addPhase() {
  const m = mode();
  const last = phases[phases.length - 1];
  const row = { name: `phase ${phases.length}`, duration_s: 600, target_bpm: null, target_vo2: null, er_hz: null, bit: null };
  if (m === "prbs") {
    row.name = `bit ${phases.length}`;
    row.duration_s = Number.isFinite(last.duration_s) && phases.length > 1 ? last.duration_s : 60;
    row.bit = last.bit === 1 ? 0 : 1;
    row.er_hz = bitLevels()[row.bit];
  } else if (m === "hr") {
    row.target_bpm = Number.isFinite(last.target_bpm) ? last.target_bpm : 100;
  } else {
    row.target_vo2 = Number.isFinite(last.target_vo2) ? last.target_vo2 : 15;
  }
  phases.push(row);
  renderPhases();
}

function applyBitDuration() {
  const node = $("bit-duration");
  node.removeAttribute("aria-invalid");
  try {
    const d = numberIn(node, "Duration of every bit", DURATION[0], DURATION[1], "s");
    showError("form-error", null);
    for (const p of phases.slice(1)) p.duration_s = d;
    renderPhases();
  } catch (exc) {
    showError("form-error", exc);
  }
}

function readPhases(band) {
  const rows = $("phases-body").querySelectorAll("tr");
  for (const input of $("phases-body").querySelectorAll("input, select")) {
    input.removeAttribute("aria-invalid");
  }
  if (phases.length < 2 || phases.length > MAX_PHASES) {
    fail(null, `The protocol needs a rest phase and 1 to ${MAX_PHASES - 1} control phases.`);
  }
  const m = mode();
  const field = targetField(m);
  const [blo, bhi] = band;
  phases.forEach((p, i) => {
    const cell = (f) => rows[i].querySelector(`[data-field="${f}"]`);
    if (!p.name || p.name.length > 40) fail(cell("name"), `Phase ${i + 1}: the name must be 1 to 40 characters.`);
    const lo = i === 0 ? MIN_REST_S : DURATION[0];
    if (!Number.isFinite(p.duration_s) || p.duration_s < lo || p.duration_s > DURATION[1]) {
      fail(cell("duration_s"), `Phase ${i + 1} (${p.name}): duration must be from ${lo} to ${DURATION[1]} s.`);
    }
    if (i === 0) return;
    const v = p[field];
    if (m === "hr" && (!Number.isFinite(v) || v < TARGET[0] || v > TARGET[1])) {
      fail(cell(field), `Phase ${i + 1} (${p.name}): target must be from ${TARGET[0]} to ${TARGET[1]} bpm.`);
    }
    if (field === "target_vo2" && (!Number.isFinite(v) || v < VO2_TARGET[0] || v > VO2_TARGET[1])) {
      fail(
        cell(field),
        `Phase ${i + 1} (${p.name}): VO2 target must be from ${VO2_TARGET[0]} to ${VO2_TARGET[1]} ml/min/kg.`,
      );
    }
    if (m === "prbs") {
      // a cadence outside the band in force could never be cued: the supervisor clips to it
      const eps = 1e-9;
      if (!Number.isFinite(v) || v < blo - eps || v > bhi + eps) {
        fail(
          cell(field),
          `Phase ${i + 1} (${p.name}): cadence must be from ${perMin(blo)} to ${perMin(bhi)} ${unit()} ` +
            `(the band in force, ${blo}–${bhi} Hz).`,
        );
      }
      if (p.bit !== 0 && p.bit !== 1) fail(cell("bit"), `Phase ${i + 1} (${p.name}): the bit must be 0 or 1.`);
    }
  });
  return phases.map((p, i) => {
    const row = { name: p.name, duration_s: p.duration_s };
    if (i === 0) {
      row[field] = null;
    } else if (m === "prbs") {
      row.er_hz = Math.min(bhi, Math.max(blo, p.er_hz));
      row.bit = p.bit;
    } else {
      row[field] = p[field];
    }
    return row;
  });
}

function showInitialModel() {
  $("initial-model-hint").textContent = INITIAL_MODEL_HINT[$("initial-model").value] || "";
}

// -- subject and ceiling ---------------------------------------------------------------

function currentSubject() {
  const id = Number($("subject").value);
  return subjects.find((s) => s.id === id) || null;
}

function showSubject() {
  const s = currentSubject();
  if (!s) {
    $("subject-hint").textContent = "";
    $("ceiling-hint").textContent = `Default: ${pct(CONFIG.hr_ceiling_fraction)} % of HRmax (220 − age).`;
    return;
  }
  const hmax = 220 - s.age;
  const [lo, hi] = CONFIG.hr_ceiling_range;
  $("subject-hint").textContent = `${s.age} years, ${s.sex}, ${s.mass_kg} kg, ${s.height_cm} cm; HRmax ≈ ${hmax} bpm.`;
  $("ceiling-hint").textContent =
    `Empty: ${pct(CONFIG.hr_ceiling_fraction)} % of HRmax = ${bpmText(CONFIG.hr_ceiling_fraction * hmax)} bpm. ` +
    `Allowed: ${Math.ceil(lo * hmax)}–${Math.floor(hi * hmax)} bpm (${pct(lo)}–${pct(hi)} % HRmax).`;
}

function pct(fraction) {
  return Math.round(100 * fraction);
}

function readCeiling() {
  const node = $("hr-ceiling");
  node.removeAttribute("aria-invalid");
  if (!node.value.trim()) return null;
  const s = currentSubject();
  const hmax = s ? 220 - s.age : 220;
  const [lo, hi] = CONFIG.hr_ceiling_range;
  return numberIn(node, "HR ceiling", Math.ceil(lo * hmax), Math.floor(hi * hmax), "bpm");
}

// -- submit --------------------------------------------------------------------------

async function submit(event) {
  event.preventDefault();
  showError("form-error", null);
  let body;
  try {
    const s = currentSubject();
    if (!s) fail($("subject"), "Choose a subject.");
    if (!currentPreset()) fail($("preset"), "Choose a protocol preset.");
    body = { subject_id: s.id, exercise: exercise() };
    // the server ignores the HR controller outside the hr mode: it is not sent there
    if (mode() === "hr") body.controller = $("controller").value;
    const band = readBand();
    if (band) body.band = band;
    const table = readPhases(band || currentPreset().band);
    if (!edited()) {
      body.protocol = $("preset").value;
    } else {
      body.protocol = mode() === "hr" ? "custom" : $("preset").value;
      body.phases = table;
    }
    body.initial_model = $("initial-model").value;
    const ceiling = readCeiling();
    if (ceiling !== null) body.hr_ceiling_bpm = ceiling;
    body.loop_on_at_start = $("loop-at-start").checked;
    Object.assign(body, readDevice());
  } catch (exc) {
    showError("form-error", exc);
    return;
  }
  const button = $("create-session");
  button.disabled = true;
  try {
    const created = await api("/api/sessions", { method: "POST", body });
    location.assign(`/sessions/${created.id}`);
  } catch (exc) {
    showError("form-error", exc);
    button.disabled = false;
  }
}

async function main() {
  const me = await requireClinician();
  initHeader(me);
  [subjects, devices] = await Promise.all([api("/api/subjects"), api("/api/devices")]);
  const wanted = Number(new URLSearchParams(location.search).get("subject"));
  $("subject").replaceChildren(
    el("option", { value: "" }, subjects.length ? "choose…" : "no subject yet"),
    ...subjects.map((s) => el("option", { value: s.id, selected: s.id === wanted }, s.name)),
  );
  if (!wanted && subjects.length === 1) $("subject").value = String(subjects[0].id);
  $("no-subjects").hidden = subjects.length > 0;
  renderDevices(devices);
  showSubject();
  showBand(true);
  showInitialModel();
  showDeviceSource();

  $("subject").addEventListener("change", showSubject);
  for (const r of document.querySelectorAll('input[name="exercise"]')) {
    r.addEventListener("change", () => {
      showBand(true);
      loadPresets();
    });
  }
  for (const id of ["band-lo", "band-hi"]) $(id).addEventListener("input", bandState);
  $("preset").addEventListener("change", loadPreset);
  $("reset-phases").addEventListener("click", loadPreset);
  $("add-phase").addEventListener("click", addPhase);
  $("apply-bit-duration").addEventListener("click", applyBitDuration);
  $("initial-model").addEventListener("change", showInitialModel);
  for (const r of document.querySelectorAll('input[name="device-source"]')) {
    r.addEventListener("change", showDeviceSource);
  }
  $("add-fault").addEventListener("click", () => addFault());
  $("session-form").addEventListener("submit", submit);
  await loadPresets();
}

main().catch((exc) => showError("page-error", exc));
