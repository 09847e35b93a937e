// Small SVG charts: labelled axes with units, distinct tick labels, legends outside the plot area.

const NS = 'http://www.w3.org/2000/svg';

/** Colour-blind-safe, pairwise distinct series colours (Okabe–Ito plus extras). */
export const PALETTE = ['#0072B2', '#D55E00', '#009E73', '#CC79A7', '#E69F00', '#56B4E9', '#7A5195', '#000000', '#8C564B', '#B8860B'];

export function el(name, attrs = {}, text) {
  const e = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) e.setAttribute(k, String(v));
  if (text !== undefined) e.textContent = text;
  return e;
}

/** Nice ticks over [lo, hi]; labels are distinct (decimals follow the step). */
export function ticks(lo, hi, count = 5) {
  if (!(hi > lo)) { const pad = Math.abs(lo) * 0.05 || 1; lo -= pad; hi += pad; }
  const raw = (hi - lo) / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const f = raw / mag;
  const step = (f >= 5 ? 10 : f >= 2 ? 5 : f >= 1 ? 2 : 1) * mag;
  const start = Math.ceil(lo / step - 1e-9) * step;
  const decimals = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
  const out = [];
  for (let v = start; v <= hi + step * 1e-9; v += step) out.push(v);
  return { values: out, step, decimals, fmt: (v) => fmtTick(v, decimals) };
}

function fmtTick(v, decimals) {
  if (Math.abs(v) < 1e-12) v = 0;
  if (decimals > 6) return v.toExponential(2);
  return v.toFixed(decimals);
}

/** Extent of numbers, padded, with a minimum span so flat data still gets an axis. */
export function extent(values, { pad = 0.05, include = [] } = {}) {
  let lo = Infinity, hi = -Infinity;
  for (const v of values.concat(include)) if (Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!Number.isFinite(lo)) return [0, 1];
  let span = hi - lo;
  const minSpan = Math.max(Math.abs(hi), Math.abs(lo)) * 1e-3 || 1e-3;
  if (span < minSpan) { const mid = (lo + hi) / 2; lo = mid - minSpan / 2; hi = mid + minSpan / 2; span = minSpan; }
  return [lo - span * pad, hi + span * pad];
}

/**
 * Labels of vertical lines that never overlap: left to right, each goes on the first row where
 * it clears the previous label of that row (text width estimated at 11 px per 1.7 characters),
 * right of its line, or left of it at the plot's right edge.
 */
function placeLabels(vlines, sx, right) {
  const charW = 6.4, gap = 6;
  const rowsEnd = [];
  return [...vlines].sort((a, b) => a.x - b.x).map((v) => {
    const w = v.label.length * charW;
    const x = sx(v.x);
    const anchor = x + 4 + w > right ? 'end' : 'start';
    const [from, to] = anchor === 'start' ? [x + 4, x + 4 + w] : [x - 4 - w, x - 4];
    let row = rowsEnd.findIndex((end) => from >= end + gap);
    if (row < 0) { row = rowsEnd.length; rowsEnd.push(to); } else rowsEnd[row] = to;
    return { ...v, x: anchor === 'start' ? x + 4 : x - 4, anchor, row };
  });
}

/**
 * Line chart.
 * opts: {series: [{name, color, points: [[x, y]] (y null: a gap), dash, width, markers, cls}], xLabel, yLabel, xDomain, yDomain,
 *        hlines: [{y, label, color, cls, top (drawn over the series)}], vlines: [{x, label, color}], width, height, integerX, title,
 *        xCategories: [labels] (x values are indices)}
 */
export function lineChart(box, opts) {
  box._redraw = () => lineChart(box, opts);
  const W = opts.width || Math.max(300, Math.round(box.clientWidth || 760));
  const H = opts.height || 300;
  const narrow = W < 520;
  // A point whose y is not a number (null) is a gap: its series' line breaks there.
  const series = opts.series.filter((s) => s.points.some((p) => Number.isFinite(p[1])));
  const legendItems = opts.series.concat(opts.hlines || []).filter((s) => s.name || s.label);
  // Columns as wide as the longest label (about 6.6 px a character at 12 px), never narrower
  // than 150 / 175 px: a long label never runs into the next one.
  const longest = Math.max(0, ...legendItems.map((s) => (s.name || s.label).length));
  const colW = Math.min(Math.max(narrow ? 150 : 175, Math.ceil(longest * 6.6 + 36)), Math.max(150, W - 80));
  const perRow = Math.max(1, Math.floor((W - 80) / colW));
  const legendRows = legendItems.length ? Math.ceil(legendItems.length / perRow) : 0;
  const m = { l: 66, r: 18, t: 14 + legendRows * 18, b: 50 };
  const svg = el('svg', { viewBox: `0 0 ${W} ${H}`, role: 'img', 'aria-label': opts.title || `${opts.yLabel} against ${opts.xLabel}` });
  const pw = W - m.l - m.r, ph = H - m.t - m.b;
  const xs = series.flatMap((s) => s.points.filter((p) => Number.isFinite(p[1])).map((p) => p[0]));
  const ys = series.flatMap((s) => s.points.map((p) => p[1]));
  const [x0, x1] = opts.xDomain || extent(xs, { pad: 0 });
  const [y0, y1] = opts.yDomain || extent(ys, { include: (opts.hlines || []).map((h) => h.y) });
  const xt = ticks(x0, x1, Math.max(2, Math.floor(pw / 90)));
  const yt = ticks(y0, y1, Math.max(2, Math.floor(ph / 45)));
  const sx = (x) => m.l + ((x - x0) / (x1 - x0 || 1)) * pw;
  const sy = (y) => m.t + ph - ((y - y0) / (y1 - y0 || 1)) * ph;
  const grid = el('g', { class: 'grid' });
  const axes = el('g', { 'font-size': 12 });
  const xTickValues = opts.xCategories ? opts.xCategories.map((_, i) => i)
    : opts.integerX ? xt.values.filter((v) => Math.abs(v - Math.round(v)) < 1e-9) : xt.values;
  for (const v of xTickValues) {
    if (v < x0 - 1e-9 || v > x1 + 1e-9) continue;
    const x = sx(v);
    grid.append(el('line', { x1: x, x2: x, y1: m.t, y2: m.t + ph }));
    axes.append(el('line', { x1: x, x2: x, y1: m.t + ph, y2: m.t + ph + 5, stroke: '#556' }));
    const label = opts.xCategories ? opts.xCategories[v] : opts.integerX ? String(Math.round(v)) : xt.fmt(v);
    axes.append(el('text', { x, y: m.t + ph + 19, 'text-anchor': 'middle' }, label));
  }
  for (const v of yt.values) {
    if (v < y0 - 1e-12 || v > y1 + 1e-12) continue;
    const y = sy(v);
    grid.append(el('line', { x1: m.l, x2: m.l + pw, y1: y, y2: y }));
    axes.append(el('line', { x1: m.l - 5, x2: m.l, y1: y, y2: y, stroke: '#556' }));
    axes.append(el('text', { x: m.l - 8, y: y + 4, 'text-anchor': 'end' }, yt.fmt(v)));
  }
  axes.append(el('rect', { x: m.l, y: m.t, width: pw, height: ph, fill: 'none', stroke: '#8a94a3' }));
  axes.append(el('text', { class: 'axis-title', x: m.l + pw / 2, y: H - 10, 'text-anchor': 'middle', 'font-size': 13 }, opts.xLabel));
  axes.append(el('text', { class: 'axis-title', transform: `translate(16 ${m.t + ph / 2}) rotate(-90)`, 'text-anchor': 'middle', 'font-size': 13 }, opts.yLabel));
  svg.append(grid, axes);
  const clipId = `clip${Math.random().toString(36).slice(2)}`;
  const clip = el('clipPath', { id: clipId });
  clip.append(el('rect', { x: m.l, y: m.t, width: pw, height: ph }));
  svg.append(clip);
  const plot = el('g', { 'clip-path': `url(#${clipId})` });
  // class and data-y name the line and its value (a limit's), which its pixels alone do not.
  const hline = (h) => el('line', { x1: m.l, x2: m.l + pw, y1: sy(h.y), y2: sy(h.y), stroke: h.color || '#444', 'stroke-dasharray': '6 4', 'stroke-width': 1.5, class: h.cls ? `hline ${h.cls}` : 'hline', 'data-y': h.y });
  for (const h of (opts.hlines || []).filter((l) => !l.top)) plot.append(hline(h));
  for (const v of opts.vlines || []) {
    plot.append(el('line', { x1: sx(v.x), x2: sx(v.x), y1: m.t, y2: m.t + ph, stroke: v.color || '#444', 'stroke-dasharray': v.dash || '4 3', 'stroke-width': 1.5 }));
  }
  for (const l of placeLabels((opts.vlines || []).filter((v) => v.label), sx, m.l + pw)) {
    plot.append(el('text', { class: 'vline-label', x: l.x, y: m.t + 14 + l.row * 14, 'text-anchor': l.anchor, 'font-size': 11, fill: l.color || '#444' }, l.label));
  }
  series.forEach((s) => {
    // One subpath per run of numbers; a run of one point gets a marker, or it would not show.
    let d = '';
    const runs = [];
    for (const p of s.points) {
      if (!Number.isFinite(p[1])) { if (runs.length && runs[runs.length - 1].length) runs.push([]); continue; }
      if (!runs.length) runs.push([]);
      runs[runs.length - 1].push(p);
    }
    for (const run of runs) d += run.map((p, i) => `${i ? 'L' : 'M'}${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join('');
    plot.append(el('path', { d, fill: 'none', stroke: s.color, 'stroke-width': s.width || 2, 'stroke-dasharray': s.dash, class: s.cls ? `series ${s.cls}` : 'series', 'data-series': s.name }));
    for (const run of runs) {
      if (!(s.markers || run.length === 1)) continue;
      for (const p of run) plot.append(el('circle', { cx: sx(p[0]), cy: sy(p[1]), r: 3.2, fill: s.color, class: s.cls ? `pt ${s.cls}` : 'pt' }));
    }
  });
  // A limit the data sits on (a design held at it) stays visible drawn over the series.
  for (const h of (opts.hlines || []).filter((l) => l.top)) plot.append(hline(h));
  svg.append(plot);
  // Legend above the plot area, never over the data.
  if (legendItems.length) {
    const lg = el('g', { class: 'legend', 'font-size': 12 });
    legendItems.forEach((s, i) => {
      const x = m.l + (i % perRow) * colW, y = 10 + Math.floor(i / perRow) * 18;
      const color = s.color || '#444';
      lg.append(el('line', { x1: x, x2: x + 22, y1: y, y2: y, stroke: color, 'stroke-width': s.label !== undefined && s.y !== undefined ? 1.5 : 2.5, 'stroke-dasharray': s.y !== undefined ? '6 4' : s.dash }));
      lg.append(el('text', { x: x + 28, y: y + 4 }, s.name || s.label));
    });
    svg.append(lg);
  }
  if (!series.length) {
    svg.append(el('text', { class: 'nodata', x: m.l + pw / 2, y: m.t + ph / 2, 'text-anchor': 'middle', 'font-size': 14 }, opts.noData || 'no data'));
  }
  box.replaceChildren(svg);
  return { svg, sx, sy };
}

/** Redraw every chart at its container's new width (text stays at its CSS pixel size). */
let resizeTimer = 0;
window.addEventListener('resize', () => {
  clearTimeout(resizeTimer);
  resizeTimer = setTimeout(() => {
    for (const box of document.querySelectorAll('.chart-box')) if (box._redraw && box.clientWidth) box._redraw();
  }, 150);
});
