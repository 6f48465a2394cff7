// Small helpers shared by the pages: elements, dates, badges, CSV.

// An element with attributes and children (strings become text, never HTML).
export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "text") e.textContent = v;
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null || c === false) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

export function date(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  return d.toISOString().slice(0, 10);
}

export function dateTime(iso) {
  if (!iso) return "—";
  return new Date(iso).toISOString().slice(0, 16).replace("T", " ") + " UTC";
}

// "12 days ago", from an RFC 3339 time.
export function age(iso) {
  if (!iso) return "";
  const days = Math.floor((Date.now() - new Date(iso).getTime()) / 86400000);
  if (days < 0) return `in ${-days} d`;
  if (days === 0) return "today";
  return days === 1 ? "1 day ago" : `${days} days ago`;
}

// Each drift state: a word and a symbol, so colour is never the only signal.
export const DRIFT = {
  DRIFT_STATE_STABLE: { word: "stable", mark: "✓", cls: "ok" },
  DRIFT_STATE_DRIFTED: { word: "drifted", mark: "▲", cls: "bad" },
  DRIFT_STATE_AMBIGUOUS: { word: "ambiguous", mark: "?", cls: "warn" },
  DRIFT_STATE_INSUFFICIENT_DATA: { word: "too little data", mark: "…", cls: "none" },
  DRIFT_STATE_UNSPECIFIED: { word: "unknown", mark: "·", cls: "none" },
};

export function driftBadge(sensor, state) {
  const d = DRIFT[state] || DRIFT.DRIFT_STATE_UNSPECIFIED;
  return el(
    "span",
    { class: `badge ${d.cls}`, "data-sensor": sensor, "data-state": state, title: `${sensor}: ${d.word}` },
    `${d.mark} ${sensor} ${d.word}`,
  );
}

export function rmse(m) {
  if (!m) return "—";
  const f = (m.fusions || []).find((x) => x.fusion === m.default_fusion);
  if (!f || !f.metrics) return "—";
  const p = f.metrics.pitch, r = f.metrics.roll;
  const n = (x) => (x && x.rmse_deg !== null ? x.rmse_deg.toFixed(2) : "—");
  return `pitch ${n(p)}°, roll ${n(r)}°`;
}

// RFC 4180: quote every field, double the quotes.
export function csv(rows) {
  return rows
    .map((r) => r.map((c) => `"${String(c ?? "").replaceAll('"', '""')}"`).join(","))
    .join("\r\n") + "\r\n";
}

export function download(name, blob) {
  const a = el("a", { href: URL.createObjectURL(blob), download: name });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

// A message region: errors are alerts (read out at once), results status.
export function say(region, text, isError) {
  region.replaceChildren(el("p", { class: isError ? "error" : "result", role: isError ? "alert" : "status" }, text));
}
