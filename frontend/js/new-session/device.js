// The new-session form's device: a registered one (serial, BLE, the phone page), or the
// simulated subject with its time scale and the faults to inject.

import { el } from "../api.js";
import { $, fail, numberIn } from "./fields.js";

const FAULT_KINDS = ["hr-stop", "hr-flat", "hr-jump", "acc-stop", "resp-stop"];

function deviceSource() {
  return document.querySelector('input[name="device-source"]:checked').value;
}

export function showDeviceSource() {
  const sim = deviceSource() === "simulated";
  $("sim-options").hidden = !sim;
  $("registered-options").hidden = sim;
}

export function addFault(kind = "hr-stop", start = 600, duration = 60) {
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

export function readDevice() {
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

export function renderDevices(devices) {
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
