// A recipient's page: advice in plain words, the drift chart, the
// calibration timeline (with activation), sessions and recalibration requests.

import { api, token } from "./api.js";
import { el, date, dateTime, driftBadge, rmse, csv, download, say, DRIFT } from "./ui.js";
import { chartSvg } from "./svg.js";
import { compareSection } from "./compare.js";

// Okabe–Ito colours (distinguishable with colour-blindness), with a dash
// pattern per sensor as well, so lines differ by more than hue.
const COLOURS = ["#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000", "#F0E442"];
const DASHES = [[], [6, 3], [2, 2], [8, 3, 2, 3], [1, 3], [10, 4]];

function made(e) {
  if (e.merged_base_version) return `merged: v${e.merged_base_version} with ${e.merged_sensors.join(", ")} from v${e.merged_candidate_version}`;
  if (e.reweighted_from_version) return `re-weighted from v${e.reweighted_from_version} without ${e.excluded_sensors.join(", ")}`;
  const m = { CALIBRATION_METHOD_MOCAP: "motion capture", CALIBRATION_METHOD_GONIOMETER: "goniometer" }[e.method] || e.method;
  const s = { SOLVER_EXACT: "exact", SOLVER_PAPER: "paper" }[e.solver] || e.solver;
  return `fit (${m}, ${s} solver)${leaned(e.own_prior)}`;
}

// What a goniometer fit leaned on: "; leaned on v3 (s1, s2; s4 moved 10.2°,
// fitted alone)", or why it leaned on nothing.
function leaned(u) {
  if (!u) return "";
  if (!u.version) return `; leaned on nothing (${u.reason})`;
  const on = u.sensors.filter((s) => s.leaned).map((s) => s.name);
  const alone = u.sensors
    .filter((s) => !s.leaned)
    .map((s) => (s.rotation_change_deg == null ? `${s.name} not in v${u.version}` : `${s.name} moved ${s.rotation_change_deg.toFixed(1)}°`));
  const parts = [on.join(", "), alone.length ? `${alone.join(", ")}, fitted alone` : ""].filter(Boolean);
  return `; leaned on v${u.version}${parts.length ? ` (${parts.join("; ")})` : ""}`;
}

function periods(e) {
  if (!e.active_periods.length) return "never active";
  return e.active_periods
    .map((p) => `${dateTime(p.start_time)} – ${p.end_time ? dateTime(p.end_time) : "now"}, activated by ${p.actor}${p.reason ? `: ${p.reason}` : ""}`)
    .join("; ");
}

function historyCsv(code, entries) {
  const rows = [["version", "made", "created", "training rmse", "test rmse", "active", "active periods"]];
  for (const e of entries) rows.push([e.version, made(e), e.create_time, rmse(e.training_metrics), rmse(e.test_metrics), e.active, periods(e)]);
  download(`${code}-calibration-history.csv`, new Blob([csv(rows)], { type: "text/csv" }));
}

// The chart as drawn (the zoom on screen), on white, with its title: uPlot
// draws the axes and lines on its canvas; the legend is the page's.
function chartPng(u, code) {
  const src = u.ctx.canvas;
  const c = document.createElement("canvas");
  const top = 40;
  c.width = src.width;
  c.height = src.height + top;
  const g = c.getContext("2d");
  g.fillStyle = "#fff";
  g.fillRect(0, 0, c.width, c.height);
  g.fillStyle = "#000";
  g.font = `${Math.round(16 * devicePixelRatio)}px sans-serif`;
  g.fillText(`${code}: ${CHART_TITLE}`, 10, top - 12);
  g.drawImage(src, 0, top);
  c.toBlob((blob) => download(`${code}-drift.png`, blob), "image/png");
}

const CHART_TITLE = "disagreement of each sensor with the fusion of the others (degrees)";

// The advice's reason without the server's own verdict prefix: the page
// states the verdict in words before it.
function adviceReason(a) {
  const r = a.reason.replace(/^recalibrate:\s*/i, "");
  return r.charAt(0).toUpperCase() + r.slice(1);
}

function driftChart(box, report, code) {
  const times = [...new Set(report.sensors.flatMap((s) => s.points.map((p) => p.time)))].sort();
  const xs = times.map((t) => new Date(t).getTime() / 1000);
  const index = new Map(times.map((t, i) => [t, i]));
  const data = [xs];
  const series = [{ label: "date", value: (u, v) => (v == null ? "—" : new Date(v * 1000).toISOString().slice(0, 10)) }];
  let points = 0;
  const styles = [];
  report.sensors.forEach((s, i) => {
    const ys = new Array(xs.length).fill(null);
    for (const p of s.points) {
      ys[index.get(p.time)] = p.median_deg;
      if (p.median_deg !== null) points++;
    }
    const colour = COLOURS[i % COLOURS.length];
    styles.push({ colour, dash: DASHES[i % DASHES.length] });
    data.push(ys);
    series.push({ label: `${s.sensor} (°)`, stroke: colour, width: 2, dash: DASHES[i % DASHES.length], spanGaps: true,
      points: { show: true, size: 5 }, value: (u, v) => (v == null ? "—" : `${v.toFixed(2)}°`) });
  });
  box.dataset.points = String(points);
  box.replaceChildren();
  if (!xs.length) {
    box.append(el("p", {}, "No wear recordings since the active version yet."));
    return null;
  }
  const width = Math.max(320, Math.min(box.clientWidth || 900, 1100));
  const u = new uPlot({
    width, height: 340,
    title: "Disagreement of each sensor with the fusion of the others",
    cursor: { drag: { x: true, y: false } },
    scales: { x: { time: true } },
    axes: [
      { label: "recording date (UTC)" },
      { label: "median disagreement (degrees)", values: (u, vals) => vals.map((v) => `${v}°`), size: 60 },
    ],
    series,
  }, data, box);
  box.append(el("p", { class: "help" }, "Drag across the chart to zoom into a period; double-click to show all. Hover for the values of each recording. "
    + "A sensor is flagged when its rotation since its baseline (the table) stays above its threshold over recordings; "
    + "the chart shows what that rotation is estimated from: its disagreement with the others."));
  box.append(el("p", { class: "buttons" },
    el("button", { type: "button", id: "export-chart", onclick: () => chartPng(u, code) }, "Export chart (PNG)"), " ",
    el("button", { type: "button", id: "export-chart-svg", class: "secondary",
      onclick: () => download(`${code}-drift.svg`, new Blob([chartSvg(u, `${code}: ${CHART_TITLE}`, styles)], { type: "image/svg+xml" })) },
    "Export chart (SVG)")));
  return u;
}

// A confirmation dialog; resolves to the text entered, or null if cancelled.
// Without a label, no text is asked for and confirming resolves to "".
function confirmAction(title, label, detail) {
  return new Promise((resolve) => {
    const input = el("input", { id: "confirm-text", type: "text", maxlength: "500", required: true });
    if (!label) input.hidden = true, input.required = false;
    const d = el("dialog", { id: "confirm", "aria-labelledby": "confirm-title" },
      el("form", { method: "dialog" },
        el("h2", { id: "confirm-title" }, title),
        el("p", {}, detail),
        label ? el("label", { for: "confirm-text" }, label) : null, input,
        el("div", { class: "buttons" },
          el("button", { value: "cancel", type: "submit", formnovalidate: true, id: "confirm-cancel" }, "Cancel"),
          el("button", { value: "ok", type: "submit", id: "confirm-ok" }, "Confirm"))));
    d.addEventListener("close", () => {
      const v = d.returnValue === "ok" ? input.value.trim() : null;
      d.remove();
      resolve(v);
    });
    document.body.append(d);
    d.showModal();
    (label ? input : d.querySelector("#confirm-ok")).focus();
  });
}

export async function recipientPage(app, id) {
  app.replaceChildren(el("p", {}, "Loading…"));
  const enc = encodeURIComponent(id);
  const r = await api(`recipients/${enc}`);
  const [history, sessions, requests] = await Promise.all([
    api(`recipients/${enc}/history?page_size=1000`),
    api(`recipients/${enc}/sessions?page_size=200`),
    api(`recipients/${enc}/requests?page_size=100`),
  ]);
  // Without an active version there is nothing to judge drift against.
  let report = null, advice = null, driftError = null;
  if (r.active_calibration_version) {
    try {
      [report, advice] = await Promise.all([api(`recipients/${enc}/drift`), api(`recipients/${enc}/advice`)]);
    } catch (e) {
      driftError = e.message;
    }
  }
  const result = el("div", { id: "action-result", "aria-live": "polite" });
  const drifted = report ? report.sensors.filter((s) => s.state === "DRIFT_STATE_DRIFTED").map((s) => s.sensor) : [];

  // After an action: the page again, with the action's result on top.
  async function done(text) {
    await recipientPage(app, id);
    say(document.getElementById("action-result"), text, false);
  }

  async function reweight() {
    const v = r.active_calibration_version;
    const ok = await confirmAction(`Re-weight version ${v} without ${drifted.join(", ")}?`, null,
      `A new version is made from version ${v} with ${drifted.join(", ")} left out of the fusion. It is not activated: review it, then activate it.`);
    if (ok === null) return;
    try {
      let job = await api(`recipients/${enc}/calibrations/${v}/reweight`, { method: "POST", body: { exclude_sensors: drifted } });
      say(result, "Re-weighting…", false);
      const jobId = job.name.split("/")[1];
      const until = Date.now() + 120000;
      while (!job.done && Date.now() < until) {
        await new Promise((res) => setTimeout(res, 500));
        job = await api(`jobs/${encodeURIComponent(jobId)}`);
        // Cancelled elsewhere (CLI or API): it stops at its next progress report.
        if (job.cancel_requested && !job.done) say(result, "Re-weighting… cancel requested, stopping.", true);
      }
      if (!job.done) return say(result, "The re-weighting is still running; reload the page later.", true);
      if (job.state === "JOB_STATE_CANCELLED") return say(result, "The re-weighting was cancelled; no version was made.", true);
      if (job.state !== "JOB_STATE_SUCCEEDED") return say(result, `Re-weighting failed: ${job.error}`, true);
      const late = job.cancel_requested ? " (it was cancelled too late)" : "";
      await done(`Version ${job.calibration.split("/").pop()} made${late}, not active: review it, then activate it.`);
    } catch (err) {
      say(result, `Refused: ${err.message}`, true);
    }
  }

  async function review(e) {
    const box = document.getElementById(`review-${e.version}`);
    try {
      const rv = await api(`recipients/${enc}/calibrations/${e.version}/review`);
      const verdict = { REVIEW_VERDICT_BETTER: "better", REVIEW_VERDICT_SIMILAR: "similar", REVIEW_VERDICT_WORSE: "worse", REVIEW_VERDICT_NO_ACTIVE: "no active version to compare" }[rv.verdict] || rv.verdict;
      box.replaceChildren(
        el("p", { role: "status" }, `Review of version ${e.version} against the active one: ${verdict}. ${rv.summary}`),
        el("table", { class: "data" },
          el("thead", {}, el("tr", {}, ["Sensor", "Rotation change", "Moved"].map((h) => el("th", { scope: "col" }, h)))),
          el("tbody", {}, rv.sensors.map((s) => el("tr", {},
            el("th", { scope: "row" }, s.sensor),
            el("td", { class: "num" }, s.in_both && s.rotation_change_deg != null ? `${s.rotation_change_deg.toFixed(1)}°` : "—"),
            el("td", {}, rv.moved_sensors.includes(s.sensor) ? "yes" : "no"))))));
    } catch (err) {
      say(box, `Refused: ${err.message}`, true);
    }
  }

  async function resolve(q) {
    const what = await confirmAction("Resolve this recalibration request?", "What was done (recorded with the request)",
      `Requested by ${q.requested_by}: ${q.reason}`);
    if (what === null) return;
    try {
      await api(`recipients/${enc}/requests/${encodeURIComponent(q.name.split("/").pop())}/resolve`, { method: "POST", body: { resolution: what } });
      await done("Request resolved.");
    } catch (err) {
      say(result, `Refused: ${err.message}`, true);
    }
  }

  const adviceBox = el("section", { id: "advice", class: `card ${advice && advice.recommended ? "attention" : ""}`, "aria-labelledby": "advice-h" },
    el("h2", { id: "advice-h" }, "Advice"),
    advice
      ? [el("p", { class: "advice" }, advice.recommended ? "⚑ Recalibration recommended: " : "No recalibration needed: ", adviceReason(advice)),
         advice.interim_reweight_possible && drifted.length
           ? el("p", {}, "Meanwhile a version re-weighted without the drifted sensors can serve. ",
               el("button", { type: "button", id: "reweight", onclick: reweight },
                 `Re-weight version ${r.active_calibration_version} without ${drifted.join(", ")}`))
           : null]
      : el("p", {}, driftError || "No active calibration version yet."));

  const chartBox = el("div", { id: "drift-chart", class: "chart" });
  const driftSection = el("section", { id: "drift", "aria-labelledby": "drift-h" },
    el("h2", { id: "drift-h" }, "Drift over time"),
    report ? el("p", { class: "badges", id: "drift-badges" }, report.sensors.map((s) => driftBadge(s.sensor, s.state))) : null,
    report ? el("div", { class: "scroll" }, el("table", { class: "data", id: "drift-table" },
      el("thead", {}, el("tr", {}, ["Sensor", "State", "Latest disagreement", "Rotation since baseline", "Threshold (on the rotation)", "Trend", "Onset", "Flagged", "Estimated rotation change"].map((h) => el("th", { scope: "col" }, h)))),
      el("tbody", {}, report.sensors.map((s) => el("tr", {},
        el("th", { scope: "row" }, s.sensor),
        el("td", {}, (DRIFT[s.state] || DRIFT.DRIFT_STATE_UNSPECIFIED).word),
        el("td", { class: "num" }, s.latest_deg == null ? "—" : `${s.latest_deg.toFixed(2)}°`),
        el("td", { class: "num" }, s.rotation_since_baseline_deg == null ? "—" : `${s.rotation_since_baseline_deg.toFixed(2)}°`),
        el("td", { class: "num" }, s.threshold_deg == null ? "—" : `${s.threshold_deg.toFixed(2)}°`),
        el("td", { class: "num" }, s.trend_deg_per_day == null ? "—" : `${s.trend_deg_per_day.toFixed(3)}°/day`),
        el("td", {}, s.since ? date(s.since) : "—"),
        el("td", {}, s.flagged ? date(s.flagged) : "—"),
        el("td", { class: "num" }, s.estimated_rotation_change_deg == null ? "—" : `${s.estimated_rotation_change_deg.toFixed(1)}°`)))))) : null,
    chartBox);

  const activeVersion = r.active_calibration_version;
  const timeline = el("ol", { id: "timeline", class: "timeline" }, history.entries.slice().reverse().map((e) =>
    el("li", { class: e.active ? "active" : "", "data-version": String(e.version) },
      el("h3", {}, `Version ${e.version}`, e.active ? el("span", { class: "badge ok" }, "✓ active") : null),
      el("p", {}, `${made(e)}, created ${dateTime(e.create_time)}`),
      el("p", {}, `Training error: ${rmse(e.training_metrics)}. Test error: ${rmse(e.test_metrics)}.`),
      el("p", { class: "sub" }, `Active: ${periods(e)}`),
      e.active ? null : el("p", { class: "buttons" },
        el("button", { type: "button", class: "activate", "data-version": String(e.version),
          onclick: () => activate(e) }, `${activeVersion && e.version < activeVersion ? "Roll back to" : "Activate"} version ${e.version}`),
        " ",
        activeVersion ? el("button", { type: "button", class: "review secondary", "data-version": String(e.version),
          onclick: () => review(e) }, `Review against version ${activeVersion}`) : null),
      el("div", { id: `review-${e.version}`, class: "review-result" }))));

  async function activate(e) {
    const verb = activeVersion && e.version < activeVersion ? "Roll back to" : "Activate";
    const why = await confirmAction(`${verb} version ${e.version}?`, "Reason (recorded in the audit trail and the history)",
      `Fuse will use version ${e.version} for ${r.external_code} from now on, instead of version ${activeVersion || "none"}. `
      + (token.name() ? `Recorded as activated by ${token.name()}.` : "Recorded under your token's name."));
    if (why === null) return;
    try {
      const c = await api(`recipients/${enc}/calibrations/${e.version}/activate`, { method: "POST", body: { actor: token.name(), reason: why } });
      await done(`Version ${c.version} is now active (${why}).`);
    } catch (err) {
      say(result, `Refused: ${err.message}`, true);
    }
  }

  const sessionRows = sessions.sessions.map((s) => el("tr", {},
    el("td", {}, { SESSION_KIND_MOCAP: "motion capture", SESSION_KIND_GONIOMETER: "goniometer", SESSION_KIND_WEAR: "wear" }[s.kind] || s.kind),
    el("td", {}, dateTime(s.recorded_at)),
    el("td", { class: "num" }, s.stats ? String(s.stats.frames) : "—"),
    el("td", { class: "num" }, s.stats && s.stats.duration_s != null ? `${s.stats.duration_s.toFixed(0)} s` : "—"),
    el("td", { class: "num" }, s.stats ? String(s.stats.trials) : "—"),
    el("td", { class: "num" }, s.stats && s.stats.reference_coverage != null ? `${(100 * s.stats.reference_coverage).toFixed(0)} %` : "—")));

  const requestItems = requests.requests.map((q) => el("li", { "data-request": q.name },
    `${q.state.replace("RECALIBRATION_REQUEST_STATE_", "").toLowerCase()}: ${q.reason} (by ${q.requested_by}, ${dateTime(q.create_time)})`,
    q.resolution ? ` — resolved by ${q.resolved_by}: ${q.resolution}` : "",
    q.state === "RECALIBRATION_REQUEST_STATE_RESOLVED" ? null
      : el("span", {}, " ", el("button", { type: "button", class: "resolve secondary", onclick: () => resolve(q) }, "Resolve"))));

  app.replaceChildren(
    el("p", {}, el("a", { href: "/" }, "← Recipients")),
    el("h1", {}, `${r.external_code}`, el("span", { class: "sub" }, ` ${r.display_name}`)),
    el("p", {}, `Sensors: ${r.sensors.map((s) => (s.site ? `${s.name} (${s.site})` : s.name)).join(", ")}. `,
      activeVersion ? `Active version ${activeVersion}.` : "No active version."),
    result,
    adviceBox,
    driftSection,
    el("section", { id: "history", "aria-labelledby": "history-h" },
      el("h2", { id: "history-h" }, "Calibration history"),
      el("button", { type: "button", id: "export-history", onclick: () => historyCsv(r.external_code, history.entries) }, "Export history (CSV)"),
      timeline),
    compareSection(enc, history.entries.map((e) => e.version).sort((a, b) => a - b), activeVersion),
    el("section", { id: "requests", "aria-labelledby": "requests-h" },
      el("h2", { id: "requests-h" }, "Recalibration requests"),
      requestItems.length ? el("ul", {}, requestItems) : el("p", {}, "None.")),
    el("section", { id: "sessions", "aria-labelledby": "sessions-h" },
      el("h2", { id: "sessions-h" }, "Sessions"),
      el("div", { class: "scroll" }, el("table", { class: "data", id: "sessions-table" },
        el("thead", {}, el("tr", {}, ["Kind", "Recorded", "Frames", "Duration", "Trials", "Reference coverage"].map((h) => el("th", { scope: "col" }, h)))),
        el("tbody", {}, sessionRows))),
      sessions.next_page_token ? el("p", { class: "sub" }, "Showing the newest 200 sessions.") : null),
  );
  if (report) driftChart(chartBox, report, r.external_code);
  app.focus();
}
