// The new-session form's fields: reading a number within its range, and marking a field
// that fails (aria-invalid, focus) with the message thrown for the form's error line.

export const $ = (id) => document.getElementById(id);

export function fail(node, message) {
  if (node) {
    node.setAttribute("aria-invalid", "true");
    node.focus();
  }
  throw new Error(message);
}

export function numberIn(node, label, lo, hi, unit) {
  const raw = node.value.trim();
  const v = Number(raw);
  if (!raw || !Number.isFinite(v) || v < lo || v > hi) {
    fail(node, `${label} must be from ${lo} to ${hi} ${unit}${raw ? `, got ${raw}` : ""}.`);
  }
  return v;
}
