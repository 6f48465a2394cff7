// The drift chart as an SVG document: the series, axes and legend drawn as
// vector elements from the chart's data and its current zoom (uPlot's
// scales), so the file stays sharp in a report and its text is searchable.

const NS = "http://www.w3.org/2000/svg";

function node(tag, attrs = {}, text) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) e.setAttribute(k, String(v));
  if (text !== undefined) e.textContent = text;
  return e;
}

// About `count` round steps (1, 2 or 5 × 10^k) across [lo, hi].
export function niceTicks(lo, hi, count) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / Math.max(1, count);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw);
  const ticks = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) ticks.push(Number(v.toFixed(10)));
  return ticks;
}

const DAY = 86400;

// Whole UTC days (a round number of them apart) across [lo, hi] seconds.
function dayTicks(lo, hi, count) {
  const days = Math.max(1, (hi - lo) / DAY / Math.max(1, count));
  const step = [1, 2, 7, 14, 30, 61, 91, 182, 365].find((d) => d >= days) || Math.ceil(days);
  const ticks = [];
  for (let t = Math.ceil(lo / DAY) * DAY; t <= hi; t += step * DAY) ticks.push(t);
  return ticks;
}

// `u`: the uPlot instance (its data, zoom and plot box); `title`; `styles`:
// each plotted series' `{ colour, dash }`, in order (uPlot keeps its stroke
// as a function).
export function chartSvg(u, title, styles) {
  const W = u.width, H = u.height;
  const ratio = u.ctx.canvas.width / W;
  const top = 34, legendH = 22 * Math.ceil((u.series.length - 1) / 3) + 8;
  const plot = { x: u.bbox.left / ratio, y: top + u.bbox.top / ratio, w: u.bbox.width / ratio, h: u.bbox.height / ratio };
  const X = (v) => plot.x + u.valToPos(v, "x", false);
  const Y = (v) => top + u.bbox.top / ratio + u.valToPos(v, "y", false);
  const svg = node("svg", { xmlns: NS, width: W, height: H + top + legendH, viewBox: `0 0 ${W} ${H + top + legendH}`,
    "font-family": "sans-serif", "font-size": 12 });
  svg.append(node("title", {}, title));
  svg.append(node("rect", { x: 0, y: 0, width: W, height: H + top + legendH, fill: "#fff" }));
  svg.append(node("text", { x: 10, y: 22, "font-size": 15, "font-weight": "bold" }, title));

  const xs = u.scales.x, ys = u.scales.y;
  const grid = node("g", { stroke: "#ddd", "stroke-width": 1 });
  const labels = node("g", { fill: "#000" });
  for (const v of niceTicks(ys.min, ys.max, 6)) {
    const y = Y(v);
    grid.append(node("line", { x1: plot.x, x2: plot.x + plot.w, y1: y, y2: y }));
    labels.append(node("text", { x: plot.x - 6, y: y + 4, "text-anchor": "end" }, `${v}°`));
  }
  for (const t of dayTicks(xs.min, xs.max, 6)) {
    const x = X(t);
    grid.append(node("line", { x1: x, x2: x, y1: plot.y, y2: plot.y + plot.h }));
    labels.append(node("text", { x, y: plot.y + plot.h + 16, "text-anchor": "middle" }, new Date(t * 1000).toISOString().slice(0, 10)));
  }
  labels.append(node("text", { x: plot.x + plot.w / 2, y: plot.y + plot.h + 36, "text-anchor": "middle" }, "recording date (UTC)"));
  labels.append(node("text", { x: 14, y: plot.y + plot.h / 2, "text-anchor": "middle",
    transform: `rotate(-90 14 ${plot.y + plot.h / 2})` }, "median disagreement (degrees)"));
  svg.append(grid, labels);
  svg.append(node("rect", { x: plot.x, y: plot.y, width: plot.w, height: plot.h, fill: "none", stroke: "#888" }));

  // Lines are clipped to the plot, as on screen when zoomed in.
  const defs = node("defs");
  const clip = node("clipPath", { id: "plot-area" });
  clip.append(node("rect", { x: plot.x, y: plot.y, width: plot.w, height: plot.h }));
  defs.append(clip);
  svg.append(defs);
  const lines = node("g", { "clip-path": "url(#plot-area)", fill: "none" });
  const legend = node("g", {});
  u.series.forEach((s, i) => {
    if (i === 0 || !s.show) return;
    const { colour, dash: pattern } = styles[i - 1];
    const dash = pattern.join(" ") || undefined;
    const g = node("g", { "data-series": s.label, stroke: colour, "stroke-width": 2 });
    const pts = [];
    u.data[0].forEach((t, j) => {
      const v = u.data[i][j];
      if (v != null && t >= xs.min && t <= xs.max) pts.push([X(t), Y(v)]);
    });
    if (pts.length) g.append(node("polyline", { points: pts.map((p) => p.map((c) => c.toFixed(1)).join(",")).join(" "), "stroke-dasharray": dash }));
    for (const [x, y] of pts) g.append(node("circle", { cx: x.toFixed(1), cy: y.toFixed(1), r: 2.5, fill: "#fff" }));
    lines.append(g);
    const k = legend.childNodes.length;
    const lx = 10 + (k % 3) * Math.floor((W - 20) / 3), ly = H + top + 16 + 22 * Math.floor(k / 3);
    const item = node("g", {});
    item.append(node("line", { x1: lx, x2: lx + 28, y1: ly - 4, y2: ly - 4, stroke: colour, "stroke-width": 2, "stroke-dasharray": dash }));
    item.append(node("text", { x: lx + 34, y: ly }, s.label));
    legend.append(item);
  });
  svg.append(lines, legend);
  return new XMLSerializer().serializeToString(svg);
}
