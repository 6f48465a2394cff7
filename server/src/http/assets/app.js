// The dashboard: sign-in, the recipients table, and routing to a
// recipient's page (/recipients/{id}, the same page served by the server).

import { api, token, ApiFailure } from "./api.js";
import { el, date, age, driftBadge, say } from "./ui.js";
import { recipientPage } from "./recipient.js";

const app = document.getElementById("app");
const who = document.getElementById("who");

function signOut() {
  token.clear();
  location.href = "/";
}

function signIn(message) {
  who.replaceChildren();
  const msg = el("div", { id: "signin-message" });
  if (message) say(msg, message, true);
  const input = el("input", { id: "token", type: "password", autocomplete: "off", required: true, "aria-describedby": "token-help" });
  const name = el("input", { id: "your-name", type: "text", autocomplete: "name", maxlength: "120" });
  const form = el(
    "form",
    { id: "signin", class: "card narrow" },
    el("h1", {}, "Sign in"),
    el("label", { for: "token" }, "Token"),
    input,
    el("p", { id: "token-help", class: "help" }, "A clinician or admin token (tcal_…). It is kept for this tab only."),
    el("label", { for: "your-name" }, "Your name (recorded with what you do)"),
    name,
    el("button", { type: "submit", id: "signin-button" }, "Sign in"),
    msg,
  );
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    token.set(input.value.trim(), name.value.trim());
    try {
      await api("me");
      route();
    } catch (e) {
      token.clear();
      say(msg, e.status === 401 ? `Sign-in failed: ${e.message}` : e.message, true);
    }
  });
  app.replaceChildren(form);
  input.focus();
}

async function header() {
  const me = await api("me");
  const role = me.role === "ROLE_ADMIN" ? "admin" : `clinician, ${me.clinic}`;
  who.replaceChildren(
    el("span", { id: "signed-in" }, `${token.name() || me.actor} (${role})`),
    el("button", { type: "button", class: "link", onclick: signOut }, "Sign out"),
  );
  return me;
}

const COLUMNS = [
  { key: "code", label: "Code", get: (r) => r.recipient.external_code },
  { key: "name", label: "Name", get: (r) => r.recipient.display_name },
  { key: "sensors", label: "Sensors", get: (r) => r.recipient.sensors.length },
  { key: "active", label: "Active version", get: (r) => (r.active && r.active.version) || 0 },
  { key: "drift", label: "Drift", get: (r) => (needsRecalibration(r) ? 0 : 1) },
  { key: "requests", label: "Open requests", get: (r) => (typeof r.open_requests === "number" ? r.open_requests : -1) },
  { key: "wear", label: "Last wear upload", get: (r) => r.last_wear || "" },
];

function needsRecalibration(r) {
  return !!(r.drift && r.drift.recommend_recalibration);
}

function row(r) {
  const id = r.recipient.name.split("/")[1];
  const flag = needsRecalibration(r);
  const active = r.active && !r.active.error
    ? el("span", {}, `v${r.active.version}`, el("span", { class: "sub" }, ` activated ${age(r.active.activate_time)}`))
    : r.active && r.active.error ? r.active.error : "none yet";
  let drift;
  if (!r.drift) drift = el("span", { class: "sub" }, "no active version");
  else if (r.drift.error) drift = el("span", { class: "error" }, r.drift.error);
  else drift = el("span", { class: "badges" }, r.drift.sensors.map((s) => driftBadge(s.sensor, s.state)));
  return el(
    "tr",
    { class: flag ? "attention" : "", "data-recipient": r.recipient.name },
    el("th", { scope: "row" }, el("a", { href: `/recipients/${encodeURIComponent(id)}` }, r.recipient.external_code),
      flag ? el("span", { class: "flag", title: r.drift.reason }, " ⚑ recalibrate") : null),
    el("td", {}, r.recipient.display_name || "—"),
    el("td", {}, r.recipient.sensors.map((s) => s.name).join(", ")),
    el("td", {}, active),
    el("td", {}, drift),
    el("td", { class: "num" }, typeof r.open_requests === "number" ? String(r.open_requests) : r.open_requests.error),
    el("td", {}, r.last_wear && !r.last_wear.error ? `${date(r.last_wear)} (${age(r.last_wear)})` : "—"),
  );
}

async function recipientsPage() {
  app.replaceChildren(el("p", {}, "Loading recipients…"));
  let rows = [];
  let next = "";
  do {
    const page = await api(`recipients?page_size=100${next ? `&page_token=${encodeURIComponent(next)}` : ""}`);
    rows = rows.concat(page.recipients);
    next = page.next_page_token;
  } while (next);
  let sort = { key: "drift", dir: 1 };
  const filter = el("input", { id: "filter", type: "search", placeholder: "code or name" });
  const onlyFlagged = el("input", { id: "only-flagged", type: "checkbox" });
  const body = el("tbody");
  const heads = COLUMNS.map((c) => {
    const b = el("button", { type: "button", class: "sort", "data-key": c.key }, c.label);
    const th = el("th", { scope: "col", "aria-sort": "none" }, b);
    b.addEventListener("click", () => {
      sort = { key: c.key, dir: sort.key === c.key ? -sort.dir : 1 };
      draw();
    });
    return th;
  });
  const count = el("p", { id: "count", role: "status" });
  function draw() {
    const q = filter.value.trim().toLowerCase();
    const col = COLUMNS.find((c) => c.key === sort.key);
    const shown = rows
      .filter((r) => !onlyFlagged.checked || needsRecalibration(r))
      .filter((r) => !q || `${r.recipient.external_code} ${r.recipient.display_name}`.toLowerCase().includes(q))
      .sort((a, b) => {
        const x = col.get(a), y = col.get(b);
        return (x < y ? -1 : x > y ? 1 : 0) * sort.dir || a.recipient.external_code.localeCompare(b.recipient.external_code);
      });
    heads.forEach((th, i) =>
      th.setAttribute("aria-sort", COLUMNS[i].key === sort.key ? (sort.dir > 0 ? "ascending" : "descending") : "none"));
    body.replaceChildren(...shown.map(row));
    const flagged = rows.filter(needsRecalibration).length;
    count.textContent = `${shown.length} of ${rows.length} recipients shown; ${flagged} need recalibration.`;
  }
  filter.addEventListener("input", draw);
  onlyFlagged.addEventListener("change", draw);
  app.replaceChildren(
    el("h1", {}, "Recipients"),
    el("div", { class: "controls" },
      el("label", { for: "filter" }, "Filter "), filter,
      el("label", { class: "check" }, onlyFlagged, " only those needing recalibration")),
    count,
    el("div", { class: "scroll" },
      el("table", { id: "recipients", class: "data" },
        el("caption", { class: "sr-only" }, "Recipients of the clinic; column headers sort"),
        el("thead", {}, el("tr", {}, heads)),
        body)),
  );
  draw();
}

export async function route() {
  if (!token.get()) return signIn();
  try {
    await header();
    const m = location.pathname.match(/^\/recipients\/([^/]+)$/);
    if (m) await recipientPage(app, decodeURIComponent(m[1]));
    else await recipientsPage();
  } catch (e) {
    if (e instanceof ApiFailure && (e.status === 401 || (e.status === 403 && e.code === "PERMISSION_DENIED" && /device token/.test(e.message)))) {
      token.clear();
      return signIn(`Sign-in failed: ${e.message}`);
    }
    const region = el("div", { id: "page-error" });
    say(region, e.message, true);
    app.replaceChildren(el("h1", {}, e.status === 404 ? "Not found" : "Something went wrong"), region,
      el("p", {}, el("a", { href: "/" }, "Back to the recipients")));
  }
}

route();
