// New session: subject, exercise and its band, protocol (a preset or an edited phase
// table), controller, device, HR ceiling; POST /api/sessions, then the live page.

import { EXERCISES, api, el, fmtDuration, initHeader, requireClinician, showError } from "./api.js";

// The presets of backend/cardiopace/runtime/protocols.py, as the server defines them.
const PRESETS = {
  "hr-thesis": [
    { name: "rest", duration_s: 300, target_bpm: null },
    { name: "warm-up", duration_s: 600, target_bpm: 100 },
    { name: "exercise", duration_s: 600, target_bpm: 115 },
    { name: "cool-down", duration_s: 600, target_bpm: 100 },
  ],
  constant: [
    { name: "rest", duration_s: 300, target_bpm: null },
    { name: "exercise", duration_s: 1200, target_bpm: 110 },
  ],
};
const MIN_REST_S = 60;
const DURATION = [10, 7200];
const TARGET = [40, 220];
const MAX_PHASES = 50;
const FAULT_KINDS = ["hr-stop", "hr-flat", "hr-jump", "acc-stop", "resp-stop"];

let subjects = [];
let devices = [];
let phases = [];

const $ = (id) => document.getElementById(id);

function exercise() {
  const checked = document.querySelector('input[name="exercise"]:checked');
  return checked ? checked.value : "cycling";
}

function fail(node, message) {
  if (node) {
    node.setAttribute("aria-invalid", "true");
    node.focus();
  }
  throw new Error(message);
}

function numberIn(node, label, lo, hi, unit) {
  const raw = node.value.trim();
  const v = Number(raw);
  if (!raw || !Number.isFinite(v) || v < lo || v > hi) {
    fail(node, `${label} must be from ${lo} to ${hi} ${unit}${raw ? `, got ${raw}` : ""}.`);
  }
  return v;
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

// -- phases ----------------------------------------------------------------------------

function edited() {
  const preset = PRESETS[$("preset").value];
  return (
    phases.length !== preset.length ||
    phases.some(
      (p, i) =>
        p.name !== preset[i].name ||
        p.duration_s !== preset[i].duration_s ||
        p.target_bpm !== preset[i].target_bpm,
    )
  );
}

function protocolState() {
  $("protocol-state").textContent = edited()
    ? "edited table: sent as “custom” with these phases"
    : `preset “${$("preset").value}”`;
  const total = phases.reduce((s, p) => s + (Number.isFinite(p.duration_s) ? p.duration_s : 0), 0);
  $("phases-total").textContent = `${total} s (${fmtDuration(total)})`;
}

function renderPhases() {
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
      const target = rest
        ? el("span", { class: "muted" }, "rest: no target")
        : el("input", {
            type: "number",
            value: String(p.target_bpm),
            min: TARGET[0],
            max: TARGET[1],
            step: 1,
            "aria-label": `Phase ${i + 1} target HR (bpm)`,
            "data-field": "target_bpm",
          });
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
        target.addEventListener("input", () => {
          p.target_bpm = target.value.trim() === "" ? NaN : Number(target.value);
          protocolState();
        });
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
        el("td", {}, remove),
      );
    }),
  );
  $("add-phase").disabled = phases.length >= MAX_PHASES;
  protocolState();
}

function loadPreset() {
  phases = PRESETS[$("preset").value].map((p) => ({ ...p }));
  renderPhases();
}

function readPhases() {
  const rows = $("phases-body").querySelectorAll("tr");
  for (const input of $("phases-body").querySelectorAll("input")) {
    input.removeAttribute("aria-invalid");
  }
  if (phases.length < 2 || phases.length > MAX_PHASES) {
    fail(null, `The protocol needs a rest phase and 1 to ${MAX_PHASES - 1} control phases.`);
  }
  phases.forEach((p, i) => {
    const cell = (field) => rows[i].querySelector(`[data-field="${field}"]`);
    if (!p.name || p.name.length > 40) fail(cell("name"), `Phase ${i + 1}: the name must be 1 to 40 characters.`);
    const lo = i === 0 ? MIN_REST_S : DURATION[0];
    if (!Number.isFinite(p.duration_s) || p.duration_s < lo || p.duration_s > DURATION[1]) {
      fail(cell("duration_s"), `Phase ${i + 1} (${p.name}): duration must be from ${lo} to ${DURATION[1]} s.`);
    }
    if (i > 0 && (!Number.isFinite(p.target_bpm) || p.target_bpm < TARGET[0] || p.target_bpm > TARGET[1])) {
      fail(cell("target_bpm"), `Phase ${i + 1} (${p.name}): target must be from ${TARGET[0]} to ${TARGET[1]} bpm.`);
    }
  });
  return phases.map((p, i) => ({
    name: p.name,
    duration_s: p.duration_s,
    target_bpm: i === 0 ? null : p.target_bpm,
  }));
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
    $("ceiling-hint").textContent = "Default: 85 % of HRmax (220 − age).";
    return;
  }
  const hmax = 220 - s.age;
  $("subject-hint").textContent = `${s.age} years, ${s.sex}, ${s.mass_kg} kg, ${s.height_cm} cm; HRmax ≈ ${hmax} bpm.`;
  $("ceiling-hint").textContent =
    `Empty: 85 % of HRmax = ${Math.round(0.85 * hmax)} bpm. ` +
    `Allowed: ${Math.ceil(0.5 * hmax)}–${Math.floor(0.95 * hmax)} bpm (50–95 % HRmax).`;
}

function readCeiling() {
  const node = $("hr-ceiling");
  node.removeAttribute("aria-invalid");
  if (!node.value.trim()) return null;
  const s = currentSubject();
  const hmax = s ? 220 - s.age : 220;
  return numberIn(node, "HR ceiling", Math.ceil(0.5 * hmax), Math.floor(0.95 * hmax), "bpm");
}

// -- device --------------------------------------------------------------------------

function deviceSource() {
  return document.querySelector('input[name="device-source"]:checked').value;
}

function showDeviceSource() {
  const sim = deviceSource() === "simulated";
  $("sim-options").hidden = !sim;
  $("registered-options").hidden = sim;
}

function addFault(kind = "hr-stop", start = 600, duration = 60) {
  const n = $("faults-body").children.length + 1;
  const select = el(
    "select",
    { "aria-label": `Fault ${n} kind`, "data-field": "kind" },
    ...FAULT_KINDS.map((k) => el("option", { value: k, selected: k === kind }, k)),
  );
  const row = el(
    "tr",
    {},
    el("td", {}, select),
    el(
      "td",
      {},
      el("input", {
        type: "number",
        min: 0,
        step: 1,
        value: String(start),
        "aria-label": `Fault ${n} start (s)`,
        "data-field": "start_s",
      }),
    ),
    el(
      "td",
      {},
      el("input", {
        type: "number",
        min: 1,
        step: 1,
        value: String(duration),
        "aria-label": `Fault ${n} duration (s)`,
        "data-field": "duration_s",
      }),
    ),
    el(
      "td",
      {},
      el(
        "button",
        {
          type: "button",
          class: "btn small secondary",
          "aria-label": `Remove fault ${n}`,
          onclick: () => row.remove(),
        },
        "Remove",
      ),
    ),
  );
  $("faults-body").append(row);
  select.focus();
}

function readDevice() {
  if (deviceSource() === "registered") {
    const id = Number($("device").value);
    if (!id) fail($("device"), "Choose a registered device, or the simulated subject.");
    return { device_id: id };
  }
  const ts = $("time-scale");
  ts.removeAttribute("aria-invalid");
  const raw = ts.value.trim();
  const scale = Number(raw);
  if (!raw || !Number.isFinite(scale) || scale <= 0 || scale > 1000) {
    fail(ts, `Time scale must be above 0 and at most 1000${raw ? `, got ${raw}` : ""}.`);
  }
  const faults = [...$("faults-body").children].map((row, i) => {
    const get = (f) => row.querySelector(`[data-field="${f}"]`);
    const start = numberIn(get("start_s"), `Fault ${i + 1} start`, 0, 1e6, "s");
    const duration = numberIn(get("duration_s"), `Fault ${i + 1} duration`, 1, 1e6, "s");
    return { kind: get("kind").value, start_s: start, duration_s: duration };
  });
  return {
    device: { kind: "simulated", subject: $("sim-subject").value, time_scale: scale, faults },
  };
}

function renderDevices() {
  const select = $("device");
  select.replaceChildren(
    el("option", { value: "" }, devices.length ? "choose…" : "no registered device"),
    ...devices.map((d) =>
      el("option", { value: d.id }, `${d.name} (${d.kind === "websocket" ? "phone page" : d.kind})`),
    ),
  );
  $("device-hint").textContent = devices.length
    ? "Serial, BLE and phone-page devices registered under /api/devices."
    : "Register devices through /api/devices; until then use the simulated subject.";
}

// -- submit --------------------------------------------------------------------------

async function submit(event) {
  event.preventDefault();
  showError("form-error", null);
  let body;
  try {
    const s = currentSubject();
    if (!s) fail($("subject"), "Choose a subject.");
    body = { subject_id: s.id, exercise: exercise(), controller: $("controller").value };
    const band = readBand();
    if (band) body.band = band;
    const table = readPhases();
    if (edited()) {
      body.protocol = "custom";
      body.phases = table;
    } else {
      body.protocol = $("preset").value;
    }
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
  renderDevices();
  showSubject();
  showBand(true);
  loadPreset();
  showDeviceSource();

  $("subject").addEventListener("change", showSubject);
  for (const r of document.querySelectorAll('input[name="exercise"]')) {
    r.addEventListener("change", () => showBand(true));
  }
  for (const id of ["band-lo", "band-hi"]) $(id).addEventListener("input", bandState);
  $("preset").addEventListener("change", loadPreset);
  $("reset-phases").addEventListener("click", loadPreset);
  $("add-phase").addEventListener("click", () => {
    const last = phases[phases.length - 1];
    phases.push({ name: `phase ${phases.length}`, duration_s: 600, target_bpm: last.target_bpm ?? 100 });
    renderPhases();
  });
  for (const r of document.querySelectorAll('input[name="device-source"]')) {
    r.addEventListener("change", showDeviceSource);
  }
  $("add-fault").addEventListener("click", () => addFault());
  $("session-form").addEventListener("submit", submit);
}

main().catch((exc) => showError("page-error", exc));
