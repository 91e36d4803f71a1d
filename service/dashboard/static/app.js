// Entry point: sign-in, then hash routes #/ (fleet or own building) and #/b/<id>.

import { ApiError, api, clearKey, getKey, setKey } from "./api.js";
import { renderBuilding } from "./building.js";
import { destroyCharts } from "./charts.js";
import { el } from "./dom.js";
import { renderFleet } from "./fleet.js";

const main = document.getElementById("main");
const who = document.getElementById("who");
const nav = document.getElementById("nav");
const signout = document.getElementById("signout");
let me = null;

function showSignIn(message = "") {
  me = null;
  destroyCharts();
  who.textContent = "";
  nav.replaceChildren();
  signout.hidden = true;
  main.replaceChildren(document.getElementById("signin-template").content.cloneNode(true));
  const form = document.getElementById("signin-form");
  const error = document.getElementById("signin-error");
  error.textContent = message;
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const key = form.elements.key.value.trim();
    if (!key) return;
    setKey(key);
    form.reset();
    await start();
  });
  document.body.dataset.loaded = "signin";
}

async function whoami() {
  try {
    return await api("v1/dashboard/whoami");
  } catch (err) {
    clearKey();
    const reason = err instanceof ApiError && err.status === 401
      ? "The daemon does not know this key (or it was revoked)."
      : `Could not sign in: ${err.message}`;
    showSignIn(reason);
    return null;
  }
}

async function route() {
  if (!me) return;
  destroyCharts();
  delete document.body.dataset.loaded;
  const hash = decodeURIComponent(location.hash.replace(/^#\/?/, ""));
  const [page, id] = hash.split("/");
  if (page === "b" && id) {
    await renderBuilding(main, id, me);
  } else if (me.role === "operator" && me.building_id === null) {
    await renderFleet(main);
    document.body.dataset.loaded = "fleet";
  } else if (me.building_id) {
    location.hash = `#/b/${encodeURIComponent(me.building_id)}`;
  }
}

async function start() {
  if (!getKey()) {
    showSignIn();
    return;
  }
  me = await whoami();
  if (!me) return;
  if (me.role === "gateway") {
    clearKey();
    showSignIn("This is a gateway key: the dashboard needs an operator or homeowner key.");
    return;
  }
  who.textContent = `${me.role} key ${me.key_id}${me.building_id ? ` · ${me.building_id}` : ""}`;
  signout.hidden = false;
  nav.replaceChildren(me.role === "operator" && me.building_id === null
    ? el("a", { href: "#/" }, "Fleet")
    : el("a", { href: `#/b/${encodeURIComponent(me.building_id)}` }, me.role === "homeowner" ? "My home" : "My building"));
  await route();
}

signout.addEventListener("click", () => {
  clearKey();
  history.replaceState(null, "", location.pathname);
  showSignIn();
});
window.addEventListener("hashchange", route);
start();
