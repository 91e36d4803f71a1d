// The homeowner's page: now (indoor, setpoint and why), the next 24 hours, this month's
// bill and savings, and the controls a homeowner key may use: the price of discomfort,
// a hold, away periods, the comfort band, the comfort floor and the comfort schedule.
// It calls no operator-only endpoint. Temperatures show in °C or °F (chosen here, kept in
// localStorage); the API is always °C.

import { ApiError, api, buildingPath, dashboardPath } from "./api.js";
import { destroyCharts, planChart } from "./charts.js";
import { el, fmt, fmtAge, fmtTime, notice } from "./dom.js";
import { priceSection } from "./price.js";
import { loadSavings } from "./savings.js";
import {
  UNITS, deltaFromUnit, deltaToUnit, fmtTemp, fromUnit, getUnit, setUnit, toUnit,
} from "./units.js";

const SOURCE_WORDS = {
  mpc: "bldgctl's plan: it weighs your comfort against the price of electricity",
  fallback: "your comfort schedule: bldgctl has no plan for this hour, so the thermostat follows the schedule",
  hold: "your hold: the thermostat keeps the temperature you asked for",
};

function card(id, title, ...body) {
  return el("section", { class: "card", id }, el("h2", {}, title), ...body);
}

// Temperatures inside the API's sentences ("21 °C", "20.4 °C") in the display unit.
export function unitText(text, unit = getUnit()) {
  if (!text || unit === "°C") return text || "";
  return text.replace(/(-?\d+(?:\.\d+)?) °C(?!·)/g, (_, v) => `${toUnit(Number(v), unit).toFixed(1)} ${unit}`);
}

// The first field rule of a refused request, else its detail.
function why(err) {
  if (err instanceof ApiError && err.errors.length) {
    return err.errors.map((e) => (/extra inputs are not permitted/i.test(e.rule)
      ? `this daemon does not have the setting ${e.field} yet`
      : `${e.field}: ${e.rule}`)).join("; ");
  }
  return err.message;
}

// step "any": a browser validates a step from the min or the initial value, which would
// refuse 22.5 next to an initial 20.2; the API checks the ranges.
const numberInput = (id, value, { min, max } = {}) => el("input", {
  id, type: "number", step: "any", min, max,
  value: value === null || value === undefined ? "" : String(value),
});

function nowView(p) {
  const unit = getUnit();
  const mode = p.hvac_mode === "off" ? "heating off" : `heating to ${fmtTemp(p.setpoint_c, 1, unit)}`;
  return [
    el("div", { class: "now-grid" },
      el("div", {}, el("div", { class: "small muted" }, "Indoors"),
        el("div", { class: "big", id: "now-indoor" }, fmtTemp(p.t_in_now_c, 1, unit))),
      el("div", {}, el("div", { class: "small muted" }, "Setpoint"),
        el("div", { class: "big", id: "now-setpoint" }, fmtTemp(p.setpoint_c, 1, unit))),
      el("div", {}, el("div", { class: "small muted" }, "Outdoors"),
        el("div", { class: "big", id: "now-outdoor" }, fmtTemp(p.t_out_now_c, 1, unit)))),
    el("p", { class: "small muted" }, p.sample_at
      ? `Last reading ${fmtAge(Math.max(0, Math.round((Date.now() - Date.parse(p.sample_at)) / 1000)))}.`
      : "No reading from the thermostat yet."),
    el("p", { id: "now-mode" }, `Now: ${mode}, following ${SOURCE_WORDS[p.source] || p.source}.`),
    el("p", { id: "now-reason", class: "reason" }, el("strong", {}, "Why: "), unitText(p.reason, unit)),
    p.calibration_needed
      ? el("p", { class: "small warn" },
        "Recalibration pending: the next hourly cycle adapts the plan to your new price of discomfort.")
      : null,
  ];
}

function holdSection(ctx) {
  const box = el("div", { id: "hold-state" }, el("p", { class: "muted" }, "Loading…"));
  const status = el("p", { id: "hold-status", class: "status", role: "status" });
  const unit = getUnit();
  const setpoint = numberInput("hold-setpoint", toUnit(ctx.plan.setpoint_c)?.toFixed(1));
  const until = el("input", { id: "hold-until", type: "datetime-local" });
  const refresh = async () => {
    try {
      const h = await api(buildingPath(ctx.id, "/hold"));
      const end = el("button", { type: "button", class: "secondary", id: "hold-end" }, "End the hold");
      end.addEventListener("click", async () => {
        try {
          await api(buildingPath(ctx.id, "/hold"), { method: "DELETE" });
          status.textContent = "The hold has ended.";
        } catch (err) {
          status.textContent = `Not ended: ${why(err)}`;
        }
        await refresh();
        await ctx.reloadPlan();
      });
      box.replaceChildren(el("p", { id: "hold-active" },
        `Holding ${fmtTemp(h.setpoint_c)} until ${fmtTime(h.end, ctx.plan.timezone)}. `), end);
    } catch (err) {
      box.replaceChildren(err instanceof ApiError && err.status === 404
        ? el("p", { class: "muted", id: "hold-none" }, "No hold: bldgctl follows your comfort schedule.")
        : notice(err, "the hold", { operatorOnly: false }));
    }
  };
  const form = el("form", { id: "hold-form", class: "inline", method: "post" },
    el("label", { for: "hold-setpoint" }, `Hold at (${unit})`), setpoint,
    el("label", { for: "hold-until" }, "until"), until,
    el("button", { type: "submit", id: "hold-save" }, "Hold"));
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const body = { setpoint_c: Math.round(fromUnit(Number(setpoint.value)) * 100) / 100 };
    if (until.value) body.end = new Date(until.value).toISOString();
    status.textContent = "Saving…";
    try {
      const h = await api(buildingPath(ctx.id, "/hold"), { method: "POST", body });
      status.textContent = `Holding ${fmtTemp(h.setpoint_c)} until ${fmtTime(h.end, ctx.plan.timezone)}.`;
    } catch (err) {
      status.textContent = `Not saved: ${why(err)}`;
    }
    await refresh();
    await ctx.reloadPlan();
  });
  refresh();
  return card("hold", "Hold a temperature", box, form,
    el("p", { class: "small muted" },
      "Without an end time the hold lasts until the next change of your comfort schedule " +
      "(at most 7 days). Times are your browser's local time."), status);
}

function awaySection(ctx) {
  const list = el("div", { id: "away-list" }, el("p", { class: "muted" }, "Loading…"));
  const status = el("p", { id: "away-status", class: "status", role: "status" });
  const unit = getUnit();
  const start = el("input", { id: "away-start", type: "datetime-local", required: true });
  const end = el("input", { id: "away-end", type: "datetime-local", required: true });
  const setpoint = numberInput("away-setpoint", toUnit(16).toFixed(0));
  const refresh = async () => {
    try {
      const rows = await api(buildingPath(ctx.id, "/away"));
      if (!rows.length) {
        list.replaceChildren(el("p", { class: "muted", id: "away-none" }, "No away period planned."));
        return;
      }
      list.replaceChildren(el("table", { class: "data", id: "away-table" },
        el("thead", {}, el("tr", {}, ["leaving", "back", "while away", ""].map((x) => el("th", {}, x)))),
        el("tbody", {}, rows.map((a) => {
          const cancel = el("button", { type: "button", class: "secondary", "data-away": a.id }, "Cancel");
          cancel.addEventListener("click", async () => {
            try {
              await api(buildingPath(ctx.id, `/away/${a.id}`), { method: "DELETE" });
              status.textContent = "The away period was cancelled.";
            } catch (err) {
              status.textContent = `Not cancelled: ${why(err)}`;
            }
            await refresh();
            await ctx.reloadPlan();
          });
          return el("tr", {}, el("td", {}, fmtTime(a.start, ctx.plan.timezone)),
            el("td", {}, fmtTime(a.end, ctx.plan.timezone)), el("td", {}, fmtTemp(a.setpoint_c)),
            el("td", {}, cancel));
        }))));
    } catch (err) {
      list.replaceChildren(notice(err, "the away periods", { operatorOnly: false }));
    }
  };
  const form = el("form", { id: "away-form", class: "inline", method: "post" },
    el("label", { for: "away-start" }, "leaving"), start,
    el("label", { for: "away-end" }, "back"), end,
    el("label", { for: "away-setpoint" }, `keep (${unit})`), setpoint,
    el("button", { type: "submit", id: "away-save" }, "Add"));
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    if (!start.value || !end.value) {
      status.textContent = "Enter when you leave and when you are back.";
      return;
    }
    const body = {
      start: new Date(start.value).toISOString(),
      end: new Date(end.value).toISOString(),
      setpoint_c: Math.round(fromUnit(Number(setpoint.value)) * 100) / 100,
    };
    status.textContent = "Saving…";
    try {
      await api(buildingPath(ctx.id, "/away"), { method: "POST", body });
      status.textContent = "Saved: the house is back at your comfort temperature when you return.";
    } catch (err) {
      status.textContent = `Not saved: ${why(err)}`;
    }
    await refresh();
    await ctx.reloadPlan();
  });
  refresh();
  return card("away", "Away", list, form,
    el("p", { class: "small muted" },
      "While you are away the house is kept at the lower temperature; bldgctl pre-heats so " +
      "that it is comfortable again when you are back. Times are your browser's local time."),
    status);
}

// One PATCH /v1/buildings/{id} field with its own form: the comfort band and the floor.
function settingForm(ctx, { id, label, help, value, toBody, describe }) {
  const input = numberInput(`${id}-input`, value);
  const status = el("p", { id: `${id}-status`, class: "status", role: "status" });
  const form = el("form", { id: `${id}-form`, class: "inline", method: "post" },
    el("label", { for: `${id}-input` }, label), input,
    el("button", { type: "submit", id: `${id}-save` }, "Save"));
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const text = input.value.trim();
    status.textContent = "Saving…";
    try {
      const saved = await api(`v1/buildings/${encodeURIComponent(ctx.id)}`, {
        method: "PATCH", body: toBody(text === "" ? null : Number(text)),
      });
      status.textContent = `Saved: ${describe(saved)}.`;
      await ctx.reloadPlan();
    } catch (err) {
      status.textContent = `Not saved: ${why(err)}`;
    }
  });
  return el("div", { class: "setting", id }, form, el("p", { class: "small muted" }, help), status);
}

function comfortSection(ctx) {
  const p = ctx.plan;
  const unit = getUnit();
  const band = settingForm(ctx, {
    id: "band",
    label: `Comfort band, ± ${unit}`,
    help: "How far the temperature may stray from your schedule before it counts as " +
      "discomfort. A wider band saves energy; 0 means every tenth of a degree counts.",
    value: fmt(deltaToUnit(p.comfort_band_c), 1),
    toBody: (v) => ({ comfort_band_c: v === null ? null : Math.round(deltaFromUnit(v) * 100) / 100 }),
    describe: (b) => `± ${fmt(deltaToUnit(b.comfort_band_c), 1)} ${unit}`,
  });
  const floor = settingForm(ctx, {
    id: "floor",
    label: `Never below (${unit})`,
    help: "The comfort floor: bldgctl never plans the house colder than this, whatever the " +
      "price of electricity. Leave empty for no floor." +
      (p.min_indoor_c === undefined ? " (This daemon may not have this setting yet.)" : ""),
    value: p.min_indoor_c === null || p.min_indoor_c === undefined ? "" : toUnit(p.min_indoor_c).toFixed(1),
    toBody: (v) => ({ min_indoor_c: v === null ? null : Math.round(fromUnit(v) * 100) / 100 }),
    describe: (b) => (b.min_indoor_c === null || b.min_indoor_c === undefined
      ? "no comfort floor" : `never below ${fmtTemp(b.min_indoor_c)}`),
  });
  return card("comfort", "Comfort settings", band, floor);
}

function scheduleSection(ctx) {
  const unit = getUnit();
  const schedule = ctx.plan.comfort_schedule_c || [];
  const inputs = schedule.map((c, h) => el("input", {
    type: "number", step: "any", value: toUnit(c).toFixed(1),
    "data-hour": h, "aria-label": `${String(h).padStart(2, "0")}:00`, class: "hour",
  }));
  const grid = el("div", { class: "schedule-grid", id: "schedule-grid" },
    inputs.map((input, h) => el("label", { class: "hour-cell" },
      el("span", { class: "small muted" }, `${String(h).padStart(2, "0")}:00`), input)));
  const status = el("p", { id: "schedule-status", class: "status", role: "status" });
  const form = el("form", { id: "schedule-form", method: "post" }, grid,
    el("button", { type: "submit", id: "schedule-save" }, "Save the schedule"));
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const values = inputs.map((i) => Math.round(fromUnit(Number(i.value)) * 100) / 100);
    status.textContent = "Saving…";
    try {
      await api(`v1/buildings/${encodeURIComponent(ctx.id)}`, {
        method: "PATCH", body: { comfort_schedule_c: values },
      });
      status.textContent = "Saved: the plan follows the new schedule from the next hour.";
      await ctx.reloadPlan();
    } catch (err) {
      status.textContent = `Not saved: ${why(err)}`;
    }
  });
  return card("schedule", `Comfort schedule (${unit}, by hour of the day, ${ctx.plan.timezone})`,
    schedule.length === 24 ? form : el("p", { class: "muted" }, "No schedule to show."), status);
}

function unitPicker(onChange) {
  const select = el("select", { id: "unit-select", "aria-label": "temperature unit" },
    UNITS.map((u) => el("option", { value: u, selected: u === getUnit() }, u)));
  select.addEventListener("change", () => {
    setUnit(select.value);
    onChange();
  });
  return el("label", { class: "unit-picker small" }, "Show temperatures in ", select);
}

export async function renderHome(main, id, me) {
  const title = el("h1", {}, "My home");
  main.replaceChildren(title, el("p", { class: "muted" }, "Loading…"));
  let plan;
  try {
    plan = await api(dashboardPath(id, "/plan"));
  } catch (err) {
    main.replaceChildren(title, notice(err, "this building", { operatorOnly: false }));
    document.body.dataset.loaded = "home";
    return;
  }
  const nowBox = el("div", { id: "now-box" });
  const planBox = el("div", { class: "chart", id: "chart-plan" });
  const monthBox = el("div", { id: "savings-box" }, el("p", { class: "muted" }, "Loading…"));
  const showPlan = () => {
    nowBox.replaceChildren(...nowView(plan));
    planChart(planBox, plan, { unit: getUnit(), toUnit: (c) => toUnit(c) });
  };
  const ctx = {
    id,
    plan,
    reloadPlan: async () => {
      try {
        const fresh = await api(dashboardPath(id, "/plan"));
        Object.assign(plan, fresh);
        showPlan();
        return fresh;
      } catch (err) {
        nowBox.replaceChildren(notice(err, "the plan", { operatorOnly: false }));
        return null;
      }
    },
  };
  const render = () => {
    destroyCharts();
    title.replaceChildren(`${plan.name} `, el("span", { class: "muted small" }, id));
    main.replaceChildren(
      el("div", { class: "title-row" }, title, unitPicker(render)),
      el("div", { class: "two" }, card("now", "Now", nowBox), card("month", "This month", monthBox)),
      card("plan", "Next 24 hours", planBox),
      el("div", { class: "two" },
        priceSection({ buildingId: id, plan, role: me.role, reloadPlan: ctx.reloadPlan }),
        holdSection(ctx)),
      el("div", { class: "two" }, awaySection(ctx), comfortSection(ctx)),
      scheduleSection(ctx));
    showPlan();
    return loadSavings(monthBox, id, plan.timezone);
  };
  await render();
  document.body.dataset.loaded = "home";
}
