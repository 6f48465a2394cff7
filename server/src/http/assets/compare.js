// Compare two versions of a recipient: the rotation change of each sensor
// between them and both scored on the newer one's data (the server's
// CompareCalibrations, through /api/v1/recipients/{id}/compare).

import { api } from "./api.js";
import { el, rmse, say } from "./ui.js";

function versionSelect(id, label, versions, selected) {
  return [
    el("label", { for: id }, label),
    el("select", { id }, versions.map((v) => el("option", { value: String(v), selected: v === selected }, `Version ${v}`))),
  ];
}

function sensorsTable(c) {
  const va = c.a.split("/").pop(), vb = c.b.split("/").pop();
  const excluded = (s) => [s.excluded_in_a ? `left out of v${va}` : null, s.excluded_in_b ? `left out of v${vb}` : null].filter(Boolean).join(", ") || "—";
  return el("table", { class: "data", id: "compare-sensors" },
    el("caption", {}, `Rotation change per sensor, version ${va} → version ${vb}`),
    el("thead", {}, el("tr", {}, ["Sensor", "Rotation change", "Re-weighting"].map((h) => el("th", { scope: "col" }, h)))),
    el("tbody", {}, c.sensors.map((s) => el("tr", { "data-sensor": s.sensor },
      el("th", { scope: "row" }, s.sensor),
      el("td", { class: "num" }, s.in_both && s.rotation_change_deg != null ? `${s.rotation_change_deg.toFixed(1)}°` : "only in one version"),
      el("td", {}, excluded(s))))));
}

function crossEvaluation(c) {
  const x = c.cross_evaluation;
  const va = c.a.split("/").pop(), vb = c.b.split("/").pop();
  if (!x) return el("p", { id: "compare-cross" }, "No cross-evaluation: the two versions share no session to score them on.");
  const cost = x.cost_of_not_recalibrating_deg;
  return el("div", { id: "compare-cross" },
    el("p", {}, `Both scored on ${x.session.split("/").pop()}${x.trials ? `, trials ${x.trials}` : ""} (version ${vb}'s data):`),
    el("table", { class: "data" },
      el("thead", {}, el("tr", {}, ["Version", "Error (default fusion)"].map((h) => el("th", { scope: "col" }, h)))),
      el("tbody", {},
        el("tr", {}, el("th", { scope: "row" }, `Version ${va}`), el("td", {}, rmse(x.a_metrics))),
        el("tr", {}, el("th", { scope: "row" }, `Version ${vb}`), el("td", {}, rmse(x.b_metrics))))),
    cost == null ? null : el("p", { class: "result-line" },
      cost > 0 ? `Keeping version ${va} costs ${cost.toFixed(2)}° of error on this data (mean of pitch and roll).`
        : `Version ${va} is no worse on this data (${(-cost).toFixed(2)}° better, mean of pitch and roll).`));
}

// The section; `versions` newest last, `active` 0 when none.
export function compareSection(enc, versions, active) {
  const out = el("div", { id: "compare-result", "aria-live": "polite" });
  if (versions.length < 2) {
    return el("section", { id: "compare", "aria-labelledby": "compare-h" },
      el("h2", { id: "compare-h" }, "Compare two versions"), el("p", {}, "Only one version so far."));
  }
  const newest = versions[versions.length - 1];
  const older = active && active !== newest ? active : versions[versions.length - 2];
  async function run(ev) {
    ev.preventDefault();
    const a = document.getElementById("compare-a").value, b = document.getElementById("compare-b").value;
    if (a === b) return say(out, "Pick two different versions.", true);
    say(out, "Comparing…", false);
    try {
      const c = await api(`recipients/${enc}/compare?a=${encodeURIComponent(a)}&b=${encodeURIComponent(b)}`);
      out.replaceChildren(el("div", { class: "scroll" }, sensorsTable(c)), crossEvaluation(c));
    } catch (err) {
      say(out, `Refused: ${err.message}`, true);
    }
  }
  return el("section", { id: "compare", "aria-labelledby": "compare-h" },
    el("h2", { id: "compare-h" }, "Compare two versions"),
    el("form", { class: "controls", id: "compare-form", onsubmit: run },
      versionSelect("compare-a", "Older (A)", versions, older),
      versionSelect("compare-b", "Newer (B)", versions, newest),
      el("button", { type: "submit", id: "compare-run" }, "Compare")),
    out);
}
