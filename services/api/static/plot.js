// Inline-SVG line plots with no library: axes, ticks, one polyline per series.
"use strict";
const SVG_NS = "http://www.w3.org/2000/svg";
const PALETTE = ["#1565c0", "#c62828", "#2e7d32", "#6a1b9a", "#ef6c00", "#00838f", "#4e342e", "#ad1457"];

function svgEl(name, attrs, parent) {
  const el = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs || {})) el.setAttribute(k, v);
  if (parent) parent.appendChild(el);
  return el;
}

function niceTicks(lo, hi, count) {
  const span = hi - lo || 1;
  const step = Math.pow(10, Math.floor(Math.log10(span / count)));
  const mult = [1, 2, 5, 10].find(m => span / (step * m) <= count) || 10;
  const s = step * mult, out = [];
  for (let v = Math.ceil(lo / s) * s; v <= hi + 1e-9 * span; v += s) out.push(+v.toPrecision(12));
  return out;
}

// series: [{x: [...], y: [...], label, dashed}], null y values break the line.
function linePlot(svg, series, opts) {
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const W = +svg.getAttribute("width"), H = +svg.getAttribute("height");
  const m = {l: 52, r: 110, t: 10, b: 34};
  const xs = series.flatMap(s => s.x), ys = series.flatMap(s => s.y).filter(v => v !== null && isFinite(v));
  if (!xs.length || !ys.length) { svgEl("text", {x: 10, y: 20}, svg).textContent = "no data"; return; }
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const X = v => m.l + (v - x0) / ((x1 - x0) || 1) * (W - m.l - m.r);
  const Y = v => H - m.b - (v - y0) / ((y1 - y0) || 1) * (H - m.t - m.b);
  svgEl("rect", {x: m.l, y: m.t, width: W - m.l - m.r, height: H - m.t - m.b, fill: "none", stroke: "#999"}, svg);
  for (const t of niceTicks(x0, x1, 6)) {
    svgEl("line", {x1: X(t), x2: X(t), y1: H - m.b, y2: H - m.b + 4, stroke: "#999"}, svg);
    svgEl("text", {x: X(t), y: H - m.b + 14, "text-anchor": "middle"}, svg).textContent = t;
  }
  for (const t of niceTicks(y0, y1, 5)) {
    svgEl("line", {x1: m.l - 4, x2: m.l, y1: Y(t), y2: Y(t), stroke: "#999"}, svg);
    svgEl("text", {x: m.l - 6, y: Y(t) + 3, "text-anchor": "end"}, svg).textContent = opts.yTick ? opts.yTick(t) : t;
  }
  svgEl("text", {x: (W - m.r + m.l) / 2, y: H - 4, "text-anchor": "middle"}, svg).textContent = opts.xlabel || "";
  svgEl("text", {x: 12, y: H / 2, transform: `rotate(-90 12 ${H / 2})`, "text-anchor": "middle"}, svg).textContent = opts.ylabel || "";
  series.forEach((s, i) => {
    const colour = s.colour || PALETTE[i % PALETTE.length];
    let d = "", pen = "M";
    s.x.forEach((xv, j) => {
      const yv = s.y[j];
      if (yv === null || !isFinite(yv)) { pen = "M"; return; }
      d += `${pen}${X(xv).toFixed(1)},${Y(yv).toFixed(1)} `; pen = "L";
    });
    svgEl("path", {d, fill: "none", stroke: colour, "stroke-width": 1.2, "stroke-dasharray": s.dashed ? "4 3" : ""}, svg);
    if (i < 12) svgEl("text", {x: W - m.r + 6, y: m.t + 10 + 11 * i, fill: colour}, svg).textContent = s.label || "";
  });
}
