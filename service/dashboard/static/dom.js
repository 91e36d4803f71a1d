// Small DOM and formatting helpers. Text from the API always goes in as textContent.

export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (name === "class") node.className = value;
    else if (name === "text") node.textContent = value;
    else if (name.startsWith("on")) node.addEventListener(name.slice(2), value);
    else node.setAttribute(name, value === true ? "" : value);
  }
  for (const child of children.flat()) {
    if (child === undefined || child === null || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export function fmt(value, digits = 2, unit = "") {
  if (value === null || value === undefined || Number.isNaN(value)) return "–";
  const text = Number(value).toLocaleString("en-US", {
    minimumFractionDigits: digits,
    maximumFractionDigits: digits,
  });
  return unit ? `${text} ${unit}` : text;
}

export function fmtSig(value, unit = "") {
  if (value === null || value === undefined) return "–";
  const text = Math.abs(value) >= 1e4 || (Math.abs(value) < 1e-3 && value !== 0)
    ? Number(value).toExponential(2)
    : Number(value).toPrecision(3);
  return unit ? `${text} ${unit}` : text;
}

// "Mon 14 Jan, 13:00" in the building's own time zone.
export function fmtTime(isoOrSeconds, timeZone) {
  if (isoOrSeconds === null || isoOrSeconds === undefined) return "–";
  const date = typeof isoOrSeconds === "number"
    ? new Date(isoOrSeconds * 1000)
    : new Date(isoOrSeconds);
  return date.toLocaleString("en-GB", {
    timeZone,
    weekday: "short",
    day: "numeric",
    month: "short",
    hour: "2-digit",
    minute: "2-digit",
  });
}

export function fmtAge(seconds) {
  if (seconds === null || seconds === undefined) return "never";
  if (seconds < 120) return `${seconds} s ago`;
  if (seconds < 7200) return `${Math.round(seconds / 60)} min ago`;
  if (seconds < 172800) return `${Math.round(seconds / 3600)} h ago`;
  return `${Math.round(seconds / 86400)} d ago`;
}

// A section body that says why it is empty: a 403 is the API's role check.
export function notice(err, what, { operatorOnly = true } = {}) {
  if (err && err.status === 403) {
    const lead = operatorOnly ? "Operator only: this key may not see" : "This key may not see";
    return el("p", { class: "notice forbidden" },
      `${lead} ${what} (the API answered 403: ${err.detail}).`);
  }
  if (err && err.status === 401) {
    return el("p", { class: "notice error" }, "The key was refused (401). Sign in again.");
  }
  return el("p", { class: "notice error" }, `Could not load ${what}: ${err ? err.message : "?"}`);
}
