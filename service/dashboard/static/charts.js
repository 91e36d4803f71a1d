// Charts with the vendored uPlot (a classic script, so it is the global `uPlot`).
// Every chart is registered in window.bldgctlCharts under a name, which tests read back.

const uPlot = window.uPlot;
const registry = (window.bldgctlCharts = window.bldgctlCharts || {});

export const COLORS = {
  indoor: "#c92a2a",
  target: "#495057",
  outdoor: "#1971c2",
  hp: "#2f9e44",
  hpFill: "rgba(47, 158, 68, 0.35)",
  backup: "#e8590c",
  backupFill: "rgba(232, 89, 12, 0.35)",
  bound: "#e03131",
  value: "#5f3dc4",
  weak: "#f08c00",
};

const stepped = uPlot.paths.stepped({ align: 1 });

function widthOf(container) {
  return Math.max(280, Math.floor(container.clientWidth || 600));
}

// Resize every chart with its container (debounced).
let resizeTimer = null;
window.addEventListener("resize", () => {
  clearTimeout(resizeTimer);
  resizeTimer = setTimeout(() => {
    for (const chart of Object.values(registry)) {
      const box = chart.root.parentElement;
      if (box && box.isConnected) chart.setSize({ width: widthOf(box), height: chart.height });
    }
  }, 150);
});

export function destroyCharts() {
  for (const [name, chart] of Object.entries(registry)) {
    chart.destroy();
    delete registry[name];
  }
}

export function makeChart(name, container, opts, data) {
  if (registry[name]) registry[name].destroy();
  const chart = new uPlot(
    { width: widthOf(container), height: opts.height || 240, ...opts },
    data,
    container,
  );
  registry[name] = chart;
  return chart;
}

// Time axes and cursor values in the building's own time zone.
export function timeOptions(timeZone) {
  return { tzDate: (ts) => uPlot.tzDate(new Date(ts * 1e3), timeZone) };
}

const num = (digits, unit) => (u, v) => (v === null || v === undefined ? "–" : `${v.toFixed(digits)} ${unit}`);

function axis(label, unit, extra = {}) {
  return { label: `${label} (${unit})`, labelSize: 18, size: 52, ...extra };
}

// Stacked power: the heat pump from 0, the backup heater on top of it. The drawn series
// are cumulative; the legend shows each heater's own power.
export function stackedPower(hp, bh) {
  const total = hp.map((v, i) => (v === null || bh[i] === null ? null : v + bh[i]));
  const series = [
    {
      label: "heat pump",
      stroke: COLORS.hp,
      fill: COLORS.hpFill,
      paths: stepped,
      scale: "kW",
      value: (u, v, si, i) => (i === null ? "–" : num(2, "kW")(u, hp[i])),
    },
    {
      label: "backup heater",
      stroke: COLORS.backup,
      paths: stepped,
      scale: "kW",
      value: (u, v, si, i) => (i === null ? "–" : num(2, "kW")(u, bh[i])),
    },
  ];
  return { total, series };
}

function maxOf(...arrays) {
  let m = 0;
  for (const a of arrays) for (const v of a) if (v !== null && v > m) m = v;
  return m;
}

// The last days: indoor vs target on their own axis (left), outdoor on another (right),
// so that tracking within a degree stays visible next to a −10…20 °C outdoor swing;
// stacked powers below.
export function historyCharts(tempBox, powerBox, t, timeZone) {
  const temps = makeChart("history-temperature", tempBox, {
    ...timeOptions(timeZone),
    title: "Indoor temperature against the target (left axis), outdoor temperature (right axis)",
    series: [
      {},
      { label: "indoor", stroke: COLORS.indoor, width: 2, value: num(1, "°C"), scale: "in" },
      { label: "target", stroke: COLORS.target, dash: [6, 4], paths: stepped, value: num(1, "°C"),
        scale: "in" },
      { label: "outdoor", stroke: COLORS.outdoor, value: num(1, "°C"), scale: "out" },
    ],
    scales: { in: { auto: true }, out: { auto: true } },
    axes: [
      {},
      axis("indoor and target", "°C", { scale: "in", stroke: COLORS.indoor }),
      axis("outdoor", "°C", { scale: "out", side: 1, grid: { show: false }, stroke: COLORS.outdoor }),
    ],
  }, [t.ts, t.t_in_c, t.target_c, t.t_out_c]);
  const { total, series } = stackedPower(t.p_hp_kw, t.p_bh_kw);
  const top = maxOf(total, t.p_hp_kw) || 1;
  const power = makeChart("history-power", powerBox, {
    ...timeOptions(timeZone),
    title: "Electrical power, stacked: heat pump and backup heater (hourly means)",
    series: [{}, ...series],
    bands: [{ series: [2, 1], fill: COLORS.backupFill }],
    scales: { kW: { range: () => [0, top * 1.1] } },
    axes: [{}, axis("power", "kW", { scale: "kW" })],
  }, [t.ts, t.p_hp_kw, total]);
  return [temps, power];
}

// The next 24 hours: planned temperature and target; planned powers stacked (right axis).
// ``toUnit`` (optional) maps °C to the page's display unit named ``unit``.
export function planChart(box, p, { unit = "°C", toUnit = (c) => c } = {}) {
  const conv = (a) => a.map((v) => (v === null || v === undefined ? null : toUnit(v)));
  const mpc = p.source === "mpc";
  // An MPC plan predicts T_in at the end of each planned hour; a fallback plan lists the
  // schedule's setpoint for each hour, held over it.
  const x = [...p.ts, p.ts.length ? p.ts[p.ts.length - 1] + 3600 : 0];
  const hold = (a) => [...a, a.length ? a[a.length - 1] : null];
  const planned = conv(mpc ? [null, ...p.t_in_c] : hold(p.t_in_c));
  const hp = hold(p.p_hp_kw.map((v) => (v === null ? null : v)));
  const bh = hold(p.p_bh_kw.map((v) => (v === null ? null : v)));
  const { total, series } = stackedPower(hp, bh);
  const top = Math.max(maxOf(total, hp), p.p_hp_max_kw || 1);
  return makeChart("plan", box, {
    ...timeOptions(p.timezone),
    height: 260,
    title: mpc ? "Plan for the next 24 hours (MPC)" : "Next 24 hours: comfort-schedule fallback",
    series: [
      {},
      {
        label: mpc ? "predicted indoor" : "setpoint",
        stroke: COLORS.indoor,
        width: 2,
        paths: mpc ? undefined : stepped,
        value: num(1, unit),
        scale: "°C",
      },
      { label: "target", stroke: COLORS.target, dash: [6, 4], paths: stepped,
        value: num(1, unit), scale: "°C" },
      ...series,
    ],
    bands: [{ series: [4, 3], fill: COLORS.backupFill }],
    scales: { kW: { range: () => [0, top * 1.15] } },
    axes: [
      {},
      axis("temperature", unit, { scale: "°C" }),
      axis("power", "kW", { scale: "kW", side: 1, grid: { show: false } }),
    ],
  }, [x, planned, conv(hold(p.target_c)), hp, total]);
}

// One θ_state parameter over its versions: the value, and its physical bounds where they
// are near enough to show; versions the data did not identify are marked.
export function paramChart(name, box, versionsTs, param, timeZone) {
  const values = param.value;
  const weak = values.map((v, i) => (param.identified[i] === false ? v : null));
  const [lo, hi] = param.bounds;
  const vmin = Math.min(...values);
  const vmax = Math.max(...values);
  const pad = Math.max((vmax - vmin) * 0.15, (hi - lo) * 0.02, 1e-9);
  const yMin = Math.max(lo - pad / 2, vmin - pad);
  const yMax = Math.min(hi + pad / 2, vmax + pad);
  const flat = (v) => values.map(() => v);
  return makeChart(`param-${name}`, box, {
    ...timeOptions(timeZone),
    height: 170,
    legend: { show: false },
    series: [
      {},
      { label: name, stroke: COLORS.value, width: 2, points: { show: true, size: 5 } },
      { label: "lower bound", stroke: COLORS.bound, dash: [4, 4], points: { show: false } },
      { label: "upper bound", stroke: COLORS.bound, dash: [4, 4], points: { show: false } },
      {
        label: "not identified",
        stroke: COLORS.weak,
        width: 0,
        points: { show: true, size: 9, fill: "#fff", stroke: COLORS.weak, width: 2 },
      },
    ],
    scales: {
      x: { range: (u, a, b) => (a === b ? [a - 3600, b + 3600] : [a, b]) },
      y: { range: () => [yMin, yMax] },
    },
    axes: [{}, { size: 60, values: (u, ticks) => ticks.map((v) => Number(v.toPrecision(4))) }],
  }, [versionsTs, values, flat(lo), flat(hi), weak]);
}

export function costChart(box, versionsTs, cost, timeZone) {
  const names = Object.keys(cost);
  const palette = ["#5f3dc4", "#0b7285", "#c2255c"];
  return makeChart("theta-cost", box, {
    ...timeOptions(timeZone),
    height: 200,
    title: "θ_cost over time (log scale)",
    series: [
      {},
      ...names.map((n, i) => ({
        label: `${n} (${cost[n].unit})`,
        stroke: palette[i % palette.length],
        width: 2,
        points: { show: true, size: 5 },
        value: (u, v) => (v === null ? "–" : Number(v).toPrecision(3)),
      })),
    ],
    scales: {
      x: { range: (u, a, b) => (a === b ? [a - 3600, b + 3600] : [a, b]) },
      y: { distr: 3 },
    },
    axes: [{}, { size: 60 }],
  }, [versionsTs, ...names.map((n) => cost[n].value)]);
}
