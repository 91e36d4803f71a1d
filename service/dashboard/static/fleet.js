// The fleet page: every building the operator key may see, with its state.

import { api } from "./api.js";
import { el, fmt, fmtAge, fmtTime, notice } from "./dom.js";

function badge(ok, yes, no, title) {
  return el("span", { class: `badge ${ok ? "ok" : "bad"}`, title }, ok ? yes : no);
}

function plausibilityCell(row) {
  if (row.plausible === null) return el("span", { class: "muted" }, "no parameters yet");
  const parts = [badge(row.plausible, `v${row.param_version} within bounds`,
    `v${row.param_version} out of bounds`, row.violations.join("; "))];
  if (row.at_bound.length) parts.push(el("span", { class: "small warn" }, ` at bound: ${row.at_bound.join(", ")}`));
  if (row.not_identified.length) {
    parts.push(el("span", { class: "small warn" }, ` not identified: ${row.not_identified.join(", ")}`));
  }
  return el("span", {}, parts);
}

function row(b, freshAfter) {
  const cycle = b.last_cycle;
  return el("tr", { "data-building": b.id },
    el("td", {}, el("a", { href: `#/b/${encodeURIComponent(b.id)}` }, b.id), el("div", { class: "small muted" }, b.name)),
    el("td", {},
      badge(b.fresh, "fresh", b.last_sample_at ? "stale" : "no data",
        `fresh while the newest sample is at most ${freshAfter / 60} min old`),
      el("div", { class: "small muted" }, fmtAge(b.data_age_s))),
    el("td", {}, cycle ? fmtTime(cycle.generated_at, b.timezone) : el("span", { class: "muted" }, "never"),
      cycle ? el("div", { class: "small muted" }, `${cycle.source}, hour ${fmtTime(cycle.hour, b.timezone)}`) : null),
    el("td", {}, badge(b.source_now === "mpc", "mpc", "fallback", b.reason_now),
      b.source_now === "mpc" ? null : el("div", { class: "small muted reason" }, b.reason_now)),
    el("td", {}, plausibilityCell(b)),
    el("td", { class: "num" }, fmt(b.w_c_usd_per_degc_h, 2),
      b.calibration_needed ? el("div", { class: "small warn" }, "recalibration pending") : null),
  );
}

export async function renderFleet(main) {
  main.replaceChildren(el("h1", {}, "Fleet"), el("p", { class: "muted" }, "Loading…"));
  let data;
  try {
    data = await api("v1/dashboard/fleet");
  } catch (err) {
    main.replaceChildren(el("h1", {}, "Fleet"), notice(err, "the fleet"));
    return;
  }
  const body = el("tbody", {}, data.buildings.map((b) => row(b, data.fresh_after_s)));
  const table = el("table", { class: "data fleet", id: "fleet-table" },
    el("thead", {}, el("tr", {},
      ["building", "data", "last cycle", "now serving", "θ_state", "w_c ($/°C·h)"].map((h) => el("th", {}, h)))),
    body);
  const count = el("p", { class: "muted", id: "fleet-count" });
  let shown = data.buildings.length;
  let next = data.next;
  const more = el("button", { type: "button", id: "fleet-more" }, "More buildings");
  const update = () => {
    count.textContent = `${shown} building(s)${next ? " so far" : ""}. Data are fresh while the newest sample is at most ${data.fresh_after_s / 60} minutes old.`;
    more.hidden = !next;
  };
  // The fleet is paged: each click loads the next page (the server's relative `next`).
  more.addEventListener("click", async () => {
    more.disabled = true;
    try {
      const page = await api(next.replace(/^\//, ""));
      page.buildings.forEach((b) => body.append(row(b, page.fresh_after_s)));
      shown += page.buildings.length;
      next = page.next;
    } catch (err) {
      more.replaceWith(notice(err, "the next page of the fleet"));
    }
    more.disabled = false;
    update();
  });
  update();
  main.replaceChildren(
    el("h1", {}, "Fleet"),
    count,
    data.buildings.length ? el("div", { class: "card scroll" }, table, more)
      : el("p", { class: "notice" }, "No buildings yet: create one with POST /v1/buildings."),
  );
}
