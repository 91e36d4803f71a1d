// This month's energy bill and savings against the previous controller, from
// GET …/savings (homeowner and operator). A daemon without that endpoint answers 404:
// the card then says that savings are not available yet.

import { ApiError, api, buildingPath } from "./api.js";
import { el, fmt } from "./dom.js";
import { deltaToUnit, getUnit } from "./units.js";

// "+01:00" for ``timeZone`` at ``date`` (Intl's longOffset is "GMT+01:00", or "GMT").
function offsetOf(timeZone, date) {
  const part = new Intl.DateTimeFormat("en-US", { timeZone, timeZoneName: "longOffset" })
    .formatToParts(date).find((x) => x.type === "timeZoneName");
  const text = part ? part.value.replace("GMT", "") : "";
  return text || "+00:00";
}

// The start of this month in the building's zone, as ISO 8601 with its offset.
export function monthStart(timeZone, now = new Date()) {
  const parts = Object.fromEntries(new Intl.DateTimeFormat("en-CA", {
    timeZone, year: "numeric", month: "2-digit",
  }).formatToParts(now).map((x) => [x.type, x.value]));
  const noonFirst = new Date(`${parts.year}-${parts.month}-01T12:00:00Z`);
  return `${parts.year}-${parts.month}-01T00:00:00${offsetOf(timeZone, noonFirst)}`;
}

const PHASE_WORDS = {
  baseline_history: "bldgctl was not in control yet: this is your previous thermostat's record",
  controlled: "bldgctl was in control",
  mixed: "bldgctl took over during this period",
};

function line(label, value, note) {
  return el("div", { class: "kpi-line" },
    el("span", { class: "kpi-label" }, label), el("span", { class: "kpi-value" }, value),
    note ? el("span", { class: "small muted" }, note) : null);
}

function pct(v) {
  return v === null || v === undefined ? "–" : `${fmt(v, 1)} %`;
}

export function savingsView(s) {
  const periods = s.periods || [];
  const p = periods.length ? periods[periods.length - 1] : null;
  if (!p) return [el("p", { class: "notice", id: "savings-none" }, "No data for this month yet.")];
  const unit = getUnit();
  const b = p.baseline;
  const band = p.savings_pct_band;
  const saved = p.savings_usd;
  const headline = saved === null || saved === undefined
    ? el("p", { class: "big", id: "savings-headline" }, `Bill so far: $${fmt(p.bill_usd, 2)}`)
    : el("p", { class: "big", id: "savings-headline" },
      saved >= 0
        ? `You saved $${fmt(saved, 2)} (${pct(p.savings_pct)})`
        : `You paid $${fmt(-saved, 2)} more (${pct(-p.savings_pct)})`,
      band ? el("span", { class: "small muted" }, ` likely between ${fmt(band[0], 1)} and ${fmt(band[1], 1)} %`) : null);
  return [
    headline,
    el("p", { class: "small muted", id: "savings-phase" }, PHASE_WORDS[p.phase] || p.phase),
    el("div", { class: "kpi", id: "savings-table" },
      line("bill", `$${fmt(p.bill_usd, 2)}`, b ? `without bldgctl: $${fmt(b.bill_usd, 2)}` : null),
      line("energy", fmt(p.energy_kwh, 1, "kWh"), b ? `without bldgctl: ${fmt(b.energy_kwh, 1)} kWh` : null),
      line("backup heat", fmt(p.backup_kwh, 1, "kWh"), b ? `without bldgctl: ${fmt(b.backup_kwh, 1)} kWh` : null),
      line("discomfort", fmt(deltaToUnit(p.discomfort_degc_h), 1, `${unit}·h`),
        b ? `without bldgctl: ${fmt(deltaToUnit(b.discomfort_degc_h), 1)} ${unit}·h` : null)),
    s.method ? el("p", { class: "small muted" }, `How this is estimated: ${s.method}`) : null,
  ].filter((x) => x !== null);
}

export async function loadSavings(box, id, timeZone) {
  const from = monthStart(timeZone);
  const to = new Date().toISOString();
  const query = `?from=${encodeURIComponent(from)}&to=${encodeURIComponent(to)}&period=month`;
  try {
    const s = await api(buildingPath(id, `/savings${query}`));
    box.replaceChildren(...savingsView(s));
  } catch (err) {
    if (err instanceof ApiError && err.status === 404) {
      box.replaceChildren(el("p", { class: "notice", id: "savings-unavailable" },
        "Savings not available yet: this daemon does not report them."));
    } else {
      box.replaceChildren(el("p", { class: "notice error" }, `Could not load the savings: ${err.message}`));
    }
  }
}
