// The daemon's API from the page: the key lives in sessionStorage and travels only in the
// Authorization header (never in a URL, so it stays out of access logs and history).

const STORAGE_KEY = "bldgctl.apiKey";

// The page is served at <root>/dashboard, so "." of the page is the daemon's root.
export const apiRoot = new URL(".", document.baseURI);

export function getKey() {
  return sessionStorage.getItem(STORAGE_KEY);
}

export function setKey(key) {
  sessionStorage.setItem(STORAGE_KEY, key);
}

export function clearKey() {
  sessionStorage.removeItem(STORAGE_KEY);
}

export class ApiError extends Error {
  constructor(status, detail, errors = []) {
    super(detail);
    this.status = status;
    this.detail = detail;
    this.errors = errors; // the problem document's [{field, rule}], if any
  }
}

export async function api(path, { method = "GET", body } = {}) {
  const headers = { Accept: "application/json" };
  const key = getKey();
  if (key) headers.Authorization = `Bearer ${key}`;
  const init = { method, headers, cache: "no-store", credentials: "omit" };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(new URL(path, apiRoot), init);
  } catch (err) {
    throw new ApiError(0, `the daemon did not answer (${err.message})`);
  }
  if (!response.ok) {
    let detail = response.statusText;
    let errors = [];
    try {
      const problem = await response.json();
      detail = problem.detail || detail;
      errors = Array.isArray(problem.errors) ? problem.errors : [];
    } catch {
      // not a problem document: keep the status text
    }
    throw new ApiError(response.status, detail, errors);
  }
  return response.status === 204 ? null : response.json();
}

export const buildingPath = (id, tail = "") =>
  `v1/buildings/${encodeURIComponent(id)}${tail}`;

export const dashboardPath = (id, tail) =>
  `v1/dashboard/buildings/${encodeURIComponent(id)}${tail}`;
