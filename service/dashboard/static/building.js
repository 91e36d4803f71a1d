// One building, the operator's page: plan and w_c, this month's savings, the last days,
// KPIs, learned parameters and fallback events. A homeowner key gets its home's own page
// instead (home.js), which calls none of the operator-only endpoints.

import { api, dashboardPath } from "./api.js";
import { costChart, historyCharts, paramChart, planChart } from "./charts.js";
import { el, fmt, fmtSig, fmtTime, notice } from "./dom.js";
import { renderHome } from "./home.js";
import { priceSection } from "./price.js";
import { loadSavings } from "./savings.js";

// θ_state and θ_cost in plain words (Eq. 3 of the paper and the LQR cost).
export const PARAM_WORDS = {
  C: "heat capacity of the indoor air and furnishings",
  R_m: "resistance between the air and the building's mass",
  R_out: "resistance to the outdoors (insulation)",
  T_m: "temperature of the building's mass",
  eta: "efficiency of the backup heater",
  alpha: "solar aperture (effective window area)",
  O: "weight on temperature error",
  R1: "weight on heat-pump power",
  R2: "weight on backup-heater power",
};

const DAYS = 7;

function section(id, title, ...body) {
  return el("section", { class: "card", id }, el("h2", {}, title), ...body);
}

function planSummary(p) {
  const bits = [
    `Now: setpoint ${fmt(p.setpoint_c, 1)} °C, ${p.hvac_mode}`,
    p.source === "mpc" ? `, heat pump ${fmt(p.p_hp_kw[0], 2)} kW, backup ${fmt(p.p_bh_kw[0], 2)} kW` : "",
    `. Source: ${p.source}`,
    p.param_version ? ` (parameters v${p.param_version})` : "",
    `, generated ${fmtTime(p.generated_at, p.timezone)}.`,
  ];
  return [
    el("p", { id: "plan-summary" }, bits.join("")),
    el("p", { class: "small muted reason", id: "plan-reason" }, `Why: ${p.reason}`),
    p.calibration_needed
      ? el("p", { class: "small warn" },
        "Recalibration pending: the next cycle recalibrates the controller to the current prices.")
      : null,
  ].filter((node) => node !== null);
}

function kpiCard(title, k) {
  if (!k) return el("div", { class: "kpi" }, el("h3", {}, title), el("p", { class: "muted" }, "no covered hours"));
  const line = (label, value, note) => el("div", { class: "kpi-line" },
    el("span", { class: "kpi-label" }, label), el("span", { class: "kpi-value" }, value),
    note ? el("span", { class: "small muted" }, note) : null);
  return el("div", { class: "kpi", "data-kpi": title },
    el("h3", {}, title),
    el("p", { class: "small muted" }, `${k.hours} covered hours (${k.hours_missing} missing)`),
    line("cost", `$${fmt(k.cost_usd, 2)}`,
      `energy $${fmt(k.energy_cost_usd, 2)} + discomfort $${fmt(k.discomfort_cost_usd, 2)} + peaks $${fmt(k.peak_cost_usd, 2)}`),
    line("energy", fmt(k.energy_kwh, 1, "kWh"), `heat pump ${fmt(k.hp_kwh, 1)}, backup ${fmt(k.backup_kwh, 1)}`),
    line("discomfort", fmt(k.discomfort_degch, 1, "°C·h"), `mean PPD ${fmt(k.ppd_mean, 1)} %`),
    line("peak", fmt(k.peak_kw, 2, "kW"), `sum of daily peaks ${fmt(k.daily_peak_sum_kw, 1)} kW`));
}

async function loadKpis(box, id) {
  try {
    const k = await api(dashboardPath(id, `/kpis?days=${DAYS}`));
    const w = (k.all || k.window || {}).weights;
    box.replaceChildren(
      el("div", { class: "kpis" }, kpiCard(`last ${DAYS} days`, k.window), kpiCard("since the first data", k.all)),
      w ? el("p", { class: "small muted" },
        `Eq. 7 from the stored hourly telemetry with the current prices: w_e $${fmt(w.w_e_usd_per_kwh, 3)}/kWh, ` +
        `w_c $${fmt(w.w_c_usd_per_degch, 2)}/°C·h, w_d $${fmt(w.w_d_usd_per_kw, 2)}/kW per day's peak.`) : null);
  } catch (err) {
    box.replaceChildren(notice(err, "cost, energy and discomfort"));
  }
}

async function loadHistory(box, id) {
  try {
    const t = await api(dashboardPath(id, `/telemetry?days=${DAYS}`));
    const temp = el("div", { class: "chart", id: "chart-history-temperature" });
    const power = el("div", { class: "chart", id: "chart-history-power" });
    box.replaceChildren(temp, power);
    if (!t.t_in_c.some((v) => v !== null)) {
      box.prepend(el("p", { class: "notice" }, `No telemetry in the last ${DAYS} days.`));
    }
    historyCharts(temp, power, t, t.timezone);
  } catch (err) {
    box.replaceChildren(notice(err, "the telemetry"));
  }
}

function identText(p, i) {
  const rel = p.rel_se[i];
  const parts = [];
  if (p.identified[i] === true) parts.push("identified");
  else if (p.identified[i] === false) parts.push("not identified");
  else parts.push("identifiability not recorded");
  if (p.identified[i] !== null) parts.push(rel === null ? "rel. s.e. ∞" : `rel. s.e. ${fmt(100 * rel, 0)} %`);
  if (p.at_bound[i]) parts.push("at a bound");
  return parts.join(", ");
}

async function loadParams(box, id, timeZone) {
  try {
    const h = await api(dashboardPath(id, "/params"));
    if (!h.versions.length) {
      box.replaceChildren(el("p", { class: "notice" }, "No parameters have been learned yet."));
      return;
    }
    const ts = h.versions.map((v) => v.ts);
    const last = h.versions.length - 1;
    const grid = el("div", { class: "params" });
    const charts = [];
    for (const [name, p] of Object.entries(h.theta_state)) {
      const chartBox = el("div", { class: "chart small-chart", id: `chart-param-${name}` });
      const weak = p.identified[last] === false || p.at_bound[last];
      grid.append(el("div", { class: `param ${weak ? "weak" : ""}`, "data-param": name },
        el("h3", {}, `${PARAM_WORDS[name] || name} (${name}) = ${fmtSig(p.value[last], p.unit)}`),
        el("p", { class: "small muted" }, `bounds [${fmtSig(p.bounds[0])}, ${fmtSig(p.bounds[1])}] ${p.unit}`),
        el("p", { class: `small ${weak ? "warn" : "ok-text"}` }, identText(p, last)),
        chartBox));
      charts.push([name, chartBox, p]);
    }
    const costBox = el("div", { class: "chart", id: "chart-theta-cost" });
    const hasCost = Object.values(h.theta_cost).some((c) => c.value.some((v) => v !== null));
    const latest = h.versions[last];
    box.replaceChildren(
      el("p", { class: "small muted" },
        `${h.versions.length} version(s); newest v${latest.version}, ${fmtTime(latest.at, timeZone)}: ${latest.reason}`),
      h.identifiability_summary ? el("p", {}, h.identifiability_summary) : null,
      grid,
      el("h3", {}, "θ_cost"),
      hasCost ? costBox : el("p", { class: "muted" }, "No θ_cost yet."));
    for (const [name, chartBox, p] of charts) paramChart(name, chartBox, ts, p, timeZone);
    if (hasCost) costChart(costBox, ts, h.theta_cost, timeZone);
  } catch (err) {
    box.replaceChildren(notice(err, "the learned parameters"));
  }
}

async function loadEvents(box, id, timeZone) {
  try {
    const e = await api(dashboardPath(id, `/events?days=${DAYS}`));
    const summary = el("p", { class: "small muted" },
      `${e.mpc_hours} of ${e.hours} hours with an MPC plan, ${e.fallback_hours} on the fallback.`);
    if (!e.events.length) {
      box.replaceChildren(summary, el("p", {}, "No fallback in this window."));
      return;
    }
    box.replaceChildren(summary, el("table", { class: "data events", id: "events-table" },
      el("thead", {}, el("tr", {}, ["from", "hours", "kind", "reason"].map((x) => el("th", {}, x)))),
      el("tbody", {}, e.events.map((ev) => el("tr", {},
        el("td", {}, fmtTime(ev.from, timeZone)), el("td", { class: "num" }, ev.hours),
        el("td", {}, el("span", { class: `badge ${ev.kind === "fallback" ? "bad" : "neutral"}` }, ev.kind)),
        el("td", { class: "reason" }, ev.reason))))));
  } catch (err) {
    box.replaceChildren(notice(err, "the fallback events"));
  }
}

export async function renderBuilding(main, id, me) {
  if (me.role !== "operator") {
    await renderHome(main, id, me);
    return;
  }
  const title = el("h1", {}, `Building ${id}`);
  main.replaceChildren(title, el("p", { class: "muted" }, "Loading…"));
  let plan;
  try {
    plan = await api(dashboardPath(id, "/plan"));
  } catch (err) {
    main.replaceChildren(title, notice(err, "this building", { operatorOnly: false }));
    return;
  }
  title.replaceChildren(`${plan.name} `, el("span", { class: "muted small" }, id));
  const planBox = el("div", { class: "chart", id: "chart-plan" });
  const planText = el("div", { id: "plan-text" });
  const showPlan = (p) => {
    planText.replaceChildren(...planSummary(p));
    planChart(planBox, p);
  };
  const reloadPlan = async () => {
    try {
      const fresh = await api(dashboardPath(id, "/plan"));
      Object.assign(plan, fresh);
      showPlan(plan);
      return fresh;
    } catch (err) {
      planText.replaceChildren(notice(err, "the plan"));
      return null;
    }
  };
  const kpis = el("div", {}, el("p", { class: "muted" }, "Loading…"));
  const history = el("div", {}, el("p", { class: "muted" }, "Loading…"));
  const params = el("div", {}, el("p", { class: "muted" }, "Loading…"));
  const events = el("div", {}, el("p", { class: "muted" }, "Loading…"));
  const savings = el("div", { id: "savings-box" }, el("p", { class: "muted" }, "Loading…"));
  main.replaceChildren(
    title,
    el("div", { class: "two" },
      section("plan", "Next 24 hours", planText, planBox),
      priceSection({ buildingId: id, plan, role: me.role, reloadPlan })),
    section("month", "This month: bill and savings", savings),
    section("kpis", "Cost, energy and discomfort so far", kpis),
    section("history", `Last ${DAYS} days`, history),
    section("params", "Learned parameters (θ_state with bounds and identifiability, θ_cost)", params),
    section("events", `Fallback events, last ${DAYS} days`, events),
  );
  showPlan(plan);
  await Promise.all([
    loadKpis(kpis, id),
    loadHistory(history, id),
    loadParams(params, id, plan.timezone),
    loadEvents(events, id, plan.timezone),
    loadSavings(savings, id, plan.timezone),
  ]);
  document.body.dataset.loaded = "building";
}
