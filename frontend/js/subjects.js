// Subjects: the list, a form to create or edit one (age, sex, mass, height), and the
// selected subject's past sessions.

import {
  CONTROLLERS,
  EXERCISES,
  STATE_TEXT,
  api,
  el,
  flash,
  fmt,
  fmtDate,
  initHeader,
  requireClinician,
  showError,
} from "./api.js";

// the ranges are the inputs' min and max in subjects.html (checked there against the
// server's: tests/api/test_subjects.py), read by limits()
const FIELDS = {
  name: { id: "s-name", label: "Name" },
  age: { id: "s-age", label: "Age", unit: "years", integer: true },
  sex: { id: "s-sex", label: "Sex" },
  mass_kg: { id: "s-mass", label: "Mass", unit: "kg" },
  height_cm: { id: "s-height", label: "Height", unit: "cm" },
  vo2max: { id: "s-vo2max", label: "Measured VO2max", unit: "ml/min/kg", optional: true },
  vo2rest: { id: "s-vo2rest", label: "Measured VO2rest", unit: "ml/min/kg", optional: true },
};

let subjects = [];
let editing = null; // the subject being edited, or null for a new one
let selected = null; // the subject whose sessions are shown

function input(name) {
  return document.getElementById(FIELDS[name].id);
}

/** A field's spec with its range, from its input's min and max. */
function limits(name) {
  const el = input(name);
  return { ...FIELDS[name], min: Number(el.min), max: Number(el.max) };
}

/** The form's values, checked; throws an Error naming the field and its range. */
function readForm() {
  for (const f of Object.keys(FIELDS)) input(f).removeAttribute("aria-invalid");
  const out = {};
  const raw = input("name").value;
  const name = raw.trim();
  if (!name || raw.length > 200) {
    input("name").setAttribute("aria-invalid", "true");
    throw new Error(name ? "Name must be at most 200 characters." : "Name cannot be blank.");
  }
  out.name = name;
  for (const key of ["age", "mass_kg", "height_cm"]) {
    const spec = limits(key);
    const raw = input(key).value.trim();
    const v = Number(raw);
    const bad = !raw || !Number.isFinite(v) || v < spec.min || v > spec.max;
    if (bad || (spec.integer && !Number.isInteger(v))) {
      input(key).setAttribute("aria-invalid", "true");
      input(key).focus();
      throw new Error(
        `${spec.label} must be ${spec.integer ? "a whole number " : ""}from ${spec.min} to ${
          spec.max
        } ${spec.unit}${raw ? `, got ${raw}` : ""}.`,
      );
    }
    out[key] = v;
  }
  // measured by a gas analyser: optional, empty = not measured (the formulas are used)
  for (const key of ["vo2max", "vo2rest"]) {
    const spec = limits(key);
    const raw = input(key).value.trim();
    if (!raw) {
      out[key] = null;
      continue;
    }
    const v = Number(raw);
    if (!Number.isFinite(v) || v < spec.min || v > spec.max) {
      input(key).setAttribute("aria-invalid", "true");
      input(key).focus();
      throw new Error(`${spec.label} must be from ${spec.min} to ${spec.max} ${spec.unit}, got ${raw}.`);
    }
    out[key] = v;
  }
  const sex = input("sex").value;
  if (sex !== "male" && sex !== "female") {
    input("sex").setAttribute("aria-invalid", "true");
    throw new Error("Sex must be female or male.");
  }
  out.sex = sex;
  return out;
}

function setForm(subject) {
  editing = subject;
  input("name").value = subject ? subject.name : "";
  input("age").value = subject ? String(subject.age) : "";
  input("sex").value = subject ? subject.sex : "";
  input("mass_kg").value = subject ? String(subject.mass_kg) : "";
  input("height_cm").value = subject ? String(subject.height_cm) : "";
  input("vo2max").value = subject && subject.vo2max != null ? String(subject.vo2max) : "";
  input("vo2rest").value = subject && subject.vo2rest != null ? String(subject.vo2rest) : "";
  for (const f of Object.keys(FIELDS)) input(f).removeAttribute("aria-invalid");
  document.getElementById("form-title").textContent = subject
    ? `Edit subject: ${subject.name}`
    : "New subject";
  document.getElementById("save-subject").textContent = subject ? "Save changes" : "Create subject";
  document.getElementById("cancel-edit").hidden = !subject;
  showError("form-error", null);
}

function renderList() {
  const body = document.getElementById("subjects-body");
  body.replaceChildren(
    ...subjects.map((s) =>
      el(
        "tr",
        { "data-subject-id": s.id, class: selected && selected.id === s.id ? "selected" : null },
        el("th", { scope: "row" }, s.name),
        el("td", { class: "num" }, String(s.age)),
        el("td", {}, s.sex),
        el("td", { class: "num" }, fmt(s.mass_kg, 1)),
        el("td", { class: "num" }, fmt(s.height_cm, 1)),
        el("td", { class: "num" }, fmt(s.hr_rest, 0)),
        el(
          "td",
          { class: "actions" },
          el(
            "button",
            {
              type: "button",
              class: "btn small secondary",
              "aria-label": `Edit ${s.name}`,
              onclick: () => {
                setForm(s);
                input("name").focus();
              },
            },
            "Edit",
          ),
          " ",
          el(
            "button",
            {
              type: "button",
              class: "btn small secondary",
              "aria-label": `Sessions of ${s.name}`,
              onclick: () => showHistory(s),
            },
            "Sessions",
          ),
        ),
      ),
    ),
  );
  document.getElementById("no-subjects").hidden = subjects.length > 0;
}

async function load() {
  subjects = await api("/api/subjects");
  renderList();
}

const REPORT_READY = new Set(["finished", "stopped", "interrupted"]);

// the exports of an ended session: HTML and PDF open, CSV and TCX download
function reportLinks(r) {
  if (!REPORT_READY.has(r.state)) return el("span", { class: "muted" }, "–");
  const base = `/api/sessions/${r.id}/report`;
  const link = (ext, text, attrs) =>
    el("a", { href: `${base}.${ext}`, "aria-label": `Session ${r.id} report, ${text}`, ...attrs }, text);
  return el(
    "span",
    { class: "report-links" },
    link("html", "HTML", { target: "_blank", rel: "noopener" }),
    " · ",
    link("pdf", "PDF", { target: "_blank", rel: "noopener" }),
    " · ",
    link("csv.zip", "CSV", { download: "" }),
    " · ",
    link("tcx", "TCX", { download: "" }),
  );
}

async function showHistory(subject) {
  selected = subject;
  renderList();
  const card = document.getElementById("history-card");
  document.getElementById("history-title").textContent = `Sessions of ${subject.name}`;
  document.getElementById("history-new").href = `/sessions/new?subject=${subject.id}`;
  card.hidden = false;
  try {
    const rows = await api(`/api/subjects/${subject.id}/sessions`);
    document.getElementById("history-body").replaceChildren(
      ...rows.map((r) =>
        el(
          "tr",
          { "data-session-id": r.id },
          el("td", {}, el("a", { href: `/sessions/${r.id}` }, `Session ${r.id}`)),
          el("td", {}, (EXERCISES[r.exercise] || {}).label || r.exercise),
          el("td", {}, r.protocol),
          el("td", {}, CONTROLLERS[r.controller] || r.controller),
          el("td", {}, el("span", { class: `chip state-${r.state}` }, STATE_TEXT[r.state] || r.state)),
          el("td", {}, fmtDate(r.created_at)),
          el("td", {}, fmtDate(r.ended_at)),
          el("td", {}, reportLinks(r)),
        ),
      ),
    );
    document.getElementById("no-history").hidden = rows.length > 0;
    showError("page-error", null);
  } catch (exc) {
    showError("page-error", exc);
  }
}

async function save(event) {
  event.preventDefault();
  let values;
  try {
    values = readForm();
  } catch (exc) {
    showError("form-error", exc);
    return;
  }
  const button = document.getElementById("save-subject");
  button.disabled = true;
  try {
    if (editing) {
      // send only what changed: the audit log records the names of changed fields
      const changes = {};
      for (const [k, v] of Object.entries(values)) if (editing[k] !== v) changes[k] = v;
      const updated = Object.keys(changes).length
        ? await api(`/api/subjects/${editing.id}`, { method: "PATCH", body: changes })
        : editing;
      flash("form-status", `Saved ${updated.name}.`);
      if (selected && selected.id === updated.id) selected = updated;
    } else {
      const created = await api("/api/subjects", { method: "POST", body: values });
      flash("form-status", `Created ${created.name}.`);
    }
    setForm(null);
    await load();
  } catch (exc) {
    showError("form-error", exc);
  } finally {
    button.disabled = false;
  }
}

async function main() {
  const me = await requireClinician();
  initHeader(me);
  document.getElementById("subject-form").addEventListener("submit", save);
  document.getElementById("cancel-edit").addEventListener("click", () => setForm(null));
  document.getElementById("new-subject").addEventListener("click", () => {
    setForm(null);
    input("name").focus();
  });
  try {
    await load();
  } catch (exc) {
    showError("page-error", exc);
  }
}

main().catch((exc) => showError("page-error", exc));
