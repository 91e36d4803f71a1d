// The homeowner's one number: the price of discomfort w_c, with its trade-off explained.
// After a change the plan is reloaded, and again when the next cycle has recalibrated.

import { ApiError, api, buildingPath } from "./api.js";
import { el, fmt } from "./dom.js";

const POLL_MS = 20000;
const POLL_TRIES = 30; // about ten minutes; the hourly cycle may take longer: reload then

export function priceSection({ buildingId, plan, role, reloadPlan }) {
  const input = el("input", {
    id: "wc-input", type: "number", min: "0.01", max: "100", step: "0.01", required: true,
    value: String(plan.w_c_usd_per_degc_h), "aria-describedby": "wc-explain",
  });
  const status = el("p", { id: "wc-status", class: "status", role: "status", "aria-live": "polite" });
  const equivalence = el("span", { id: "wc-equivalence" });
  const explain = () => {
    const wc = Number(input.value);
    const we = plan.w_e_usd_per_kwh;
    equivalence.textContent = wc > 0 && we > 0
      ? ` At $${fmt(wc, 2)}, one hour at 1 °C from your comfort target weighs as much as ` +
        `${fmt(wc / we, 1)} kWh of electricity at $${fmt(we, 2)}/kWh.`
      : "";
  };
  input.addEventListener("input", explain);
  explain();

  let timer = null;
  const poll = (before, tries) => {
    clearTimeout(timer);
    if (tries <= 0) return;
    timer = setTimeout(async () => {
      const fresh = await reloadPlan();
      if (fresh && (fresh.generated_at !== before || !fresh.calibration_needed)) {
        status.textContent = `The controller recalibrated: the plan below is the new one (${fresh.source}).`;
        return;
      }
      poll(before, tries - 1);
    }, POLL_MS);
  };

  const cycleButton = el("button", { id: "run-cycle", type: "button", class: "secondary", hidden: role !== "operator" },
    "Run the cycle now");
  cycleButton.addEventListener("click", async () => {
    cycleButton.disabled = true;
    status.textContent = "Running the control cycle…";
    try {
      await api(buildingPath(buildingId, "/cycle"), { method: "POST" });
      const fresh = await reloadPlan();
      status.textContent = `Cycle done: the plan below is the new one (${fresh ? fresh.source : "?"}).`;
    } catch (err) {
      status.textContent = err instanceof ApiError && (err.status === 404 || err.status === 405)
        ? "This daemon has no cycle endpoint; the scheduler replans at the top of the hour."
        : `The cycle failed: ${err.message}`;
    } finally {
      cycleButton.disabled = false;
    }
  });

  const form = el("form", { id: "wc-form", class: "inline", method: "post" },
    el("label", { for: "wc-input" }, "w_c, $ per °C·h"), input,
    el("button", { type: "submit", id: "wc-save" }, "Save"), cycleButton);
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const value = Number(input.value);
    if (!(value > 0 && value <= 100)) {
      status.textContent = "Enter a price above 0 and at most 100.";
      return;
    }
    status.textContent = "Saving…";
    try {
      const saved = await api(buildingPath(buildingId, "/discomfort-price"), {
        method: "PUT", body: { w_c_usd_per_degc_h: value },
      });
      plan.w_c_usd_per_degc_h = saved.w_c_usd_per_degc_h;
      const fresh = await reloadPlan();
      status.textContent = saved.calibration_needed
        ? `Saved: w_c = $${fmt(saved.w_c_usd_per_degc_h, 2)}/°C·h. The controller recalibrates at ` +
          "its next hourly cycle; the plan below updates when it has."
        : `Saved: w_c = $${fmt(saved.w_c_usd_per_degc_h, 2)}/°C·h.`;
      if (saved.calibration_needed && fresh) poll(fresh.generated_at, POLL_TRIES);
    } catch (err) {
      status.textContent = `Not saved: ${err.message}`;
    }
  });

  return el("section", { class: "card", id: "price" },
    el("h2", {}, "Price of discomfort"),
    el("p", { id: "wc-explain" },
      "This is what one degree of discomfort for one hour is worth to you. The controller " +
      "weighs it against the price of electricity. A higher price keeps the house closer to " +
      "your comfort schedule but uses more energy (and sometimes the backup heater), so the " +
      "bill goes up; a lower price saves energy and money by letting the temperature drift " +
      "further from the schedule.", equivalence),
    form, status);
}
