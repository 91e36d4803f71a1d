// °C or °F on the page: the choice is kept in localStorage; the API is always °C.

const STORAGE_KEY = "bldgctl.unit";
export const UNITS = ["°C", "°F"];

export function getUnit() {
  const stored = localStorage.getItem(STORAGE_KEY);
  return UNITS.includes(stored) ? stored : "°C";
}

export function setUnit(unit) {
  if (UNITS.includes(unit)) localStorage.setItem(STORAGE_KEY, unit);
}

// A temperature (°C) in the display unit; null stays null.
export function toUnit(c, unit = getUnit()) {
  if (c === null || c === undefined) return null;
  return unit === "°F" ? c * 1.8 + 32 : c;
}

// A displayed temperature back to °C.
export function fromUnit(v, unit = getUnit()) {
  return unit === "°F" ? (v - 32) / 1.8 : v;
}

// A temperature difference (°C) in the display unit (a band, a °C·h total).
export function deltaToUnit(dc, unit = getUnit()) {
  if (dc === null || dc === undefined) return null;
  return unit === "°F" ? dc * 1.8 : dc;
}

export function deltaFromUnit(dv, unit = getUnit()) {
  return unit === "°F" ? dv / 1.8 : dv;
}

// "20.5 °C" or "68.9 °F".
export function fmtTemp(c, digits = 1, unit = getUnit()) {
  const v = toUnit(c, unit);
  return v === null || Number.isNaN(v) ? "–" : `${v.toFixed(digits)} ${unit}`;
}
