// ctflow dashboard: the stage graph, live states, a stage's details and previews.
// Talks to the JSON API of ctflow/dashboard/server.py; works offline (three.js is vendored).
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/OrbitControls.js';

const $ = (sel, root = document) => root.querySelector(sel);
const el = (tag, attrs = {}, ...children) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === 'class') e.className = v;
    else if (k === 'text') e.textContent = v;
    else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
    else if (v !== undefined && v !== null && v !== false) e.setAttribute(k, v);
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
};
const svg = (tag, attrs = {}) => {
  const e = document.createElementNS('http://www.w3.org/2000/svg', tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
};
const q = (params) => new URLSearchParams(Object.entries(params).filter(([, v]) => v !== undefined && v !== null)).toString();

// the token the server put in the page (it came in the URL that `ctflow dashboard` printed): writes send it
const TOKEN = document.querySelector('meta[name="ctflow-token"]')?.content;

async function api(path, opts) {
  if (opts && opts.method === 'POST' && TOKEN) opts = { ...opts, headers: { ...(opts.headers || {}), 'X-Ctflow-Token': TOKEN } };
  const r = await fetch(path, opts);
  let body;
  try { body = await r.json(); } catch (e) { throw new Error(`${path}: ${r.status} ${r.statusText}`); }
  if (!r.ok) throw new Error(body.error || `${path}: ${r.status}`);
  return body;
}

// matplotlib's tab20 (labels) and viridis (values): the same colours as the server's pictures
const TAB20 = ['#1f77b4', '#aec7e8', '#ff7f0e', '#ffbb78', '#2ca02c', '#98df8a', '#d62728', '#ff9896', '#9467bd', '#c5b0d5',
  '#8c564b', '#c49c94', '#e377c2', '#f7b6d2', '#7f7f7f', '#c7c7c7', '#bcbd22', '#dbdb8d', '#17becf', '#9edae5'];
const VIRIDIS = ['#440154', '#472d7b', '#3b528b', '#2c728e', '#21918c', '#28ae80', '#5ec962', '#addc30', '#fde725'];
const hexRGB = (h) => [1, 3, 5].map((i) => parseInt(h.slice(i, i + 2), 16) / 255);
const TAB20_RGB = TAB20.map(hexRGB);
const VIRIDIS_RGB = VIRIDIS.map(hexRGB);
const labelColour = (lab) => TAB20[((Math.round(lab) % 20) + 20) % 20];
function viridis(t) {
  if (!Number.isFinite(t)) return [0.75, 0.75, 0.75];
  t = Math.min(1, Math.max(0, t)) * (VIRIDIS_RGB.length - 1);
  const i = Math.min(VIRIDIS_RGB.length - 2, Math.floor(t)), f = t - i;
  const a = VIRIDIS_RGB[i], b = VIRIDIS_RGB[i + 1];
  return [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])];
}

const S = { wf: null, status: null, selected: null, version: null, message: null, detailsKey: null, viewers: [] };

// ---------------------------------------------------------------- banner

function banner(text, kind = 'info') {
  const b = $('#banner');
  if (!text) { b.hidden = true; return; }
  $('#banner-text').textContent = text;
  b.className = kind === 'error' ? 'error' : '';
  b.hidden = false;
}

// ---------------------------------------------------------------- graph

// Drawn at one SVG unit per CSS pixel, never scaled down, so that its text keeps its size: stages run
// left to right when the graph fits the pane so, and top to bottom when not (a long chain of stages);
// a graph too wide either way scrolls within its pane.
const NODE_W = 190, NODE_H = 62, GAP_ALONG = 44, GAP_ACROSS = 18, GAP_DOWN = 30, SKIP_BEND = 64, PAD = 8;
const FONT = { name: 15, task: 12, state: 12 };

function graphLayout(stages, width) {
  const maxD = Math.max(0, ...stages.map((s) => s.depth)), maxR = Math.max(0, ...stages.map((s) => s.row));
  const depthOf = Object.fromEntries(stages.map((s) => [s.name, s.depth]));
  const skips = stages.some((s) => Object.values(s.inputs).some((up) => s.depth - depthOf[up] > 1));
  const across = { w: 2 * PAD + maxD * (NODE_W + GAP_ALONG) + NODE_W, h: 2 * PAD + maxR * (NODE_H + GAP_DOWN) + NODE_H + (skips ? SKIP_BEND : 0) };
  const down = { w: 2 * PAD + maxR * (NODE_W + GAP_ACROSS) + NODE_W + (skips ? SKIP_BEND : 0), h: 2 * PAD + maxD * (NODE_H + GAP_DOWN) + NODE_H };
  const vertical = across.w > width && down.w < across.w;
  const pos = {};
  for (const s of stages) {
    pos[s.name] = vertical ? { x: PAD + s.row * (NODE_W + GAP_ACROSS), y: PAD + s.depth * (NODE_H + GAP_DOWN) }
      : { x: PAD + s.depth * (NODE_W + GAP_ALONG), y: PAD + s.row * (NODE_H + GAP_DOWN) };
  }
  return { vertical, pos, ...(vertical ? down : across) };
}

function edgePath(a, b, span, vertical) {
  // an edge that skips a layer bends around the stages between (below them, or to their right)
  if (span > 1 && !vertical) {
    const x0 = a.x + NODE_W / 2, y0 = a.y + NODE_H, x1 = b.x + NODE_W / 2, y1 = b.y + NODE_H, yb = Math.max(y0, y1) + SKIP_BEND;
    return `M ${x0} ${y0} C ${x0} ${yb}, ${x1} ${yb}, ${x1} ${y1 + 2}`;
  }
  if (span > 1) {
    const x0 = a.x + NODE_W, y0 = a.y + NODE_H / 2, x1 = b.x + NODE_W, y1 = b.y + NODE_H / 2, xb = Math.max(x0, x1) + SKIP_BEND;
    return `M ${x0} ${y0} C ${xb} ${y0}, ${xb} ${y1}, ${x1 + 2} ${y1}`;
  }
  if (vertical) {
    const x0 = a.x + NODE_W / 2, y0 = a.y + NODE_H, x1 = b.x + NODE_W / 2, y1 = b.y, my = (y0 + y1) / 2;
    return `M ${x0} ${y0} C ${x0} ${my}, ${x1} ${my}, ${x1} ${y1 - 2}`;
  }
  const x0 = a.x + NODE_W, y0 = a.y + NODE_H / 2, x1 = b.x, y1 = b.y + NODE_H / 2, mx = (x0 + x1) / 2;
  return `M ${x0} ${y0} C ${mx} ${y0}, ${mx} ${y1}, ${x1 - 2} ${y1}`;
}

function fitText(t, text, width = NODE_W - 12) {
  // shortens a node's line with an ellipsis rather than shrinking its type
  t.textContent = text;
  for (let n = text.length - 1; n > 1 && t.getComputedTextLength() > width; n -= 1) t.textContent = `${text.slice(0, n)}…`;
}

function drawGraph() {
  const g = $('#graph');
  g.replaceChildren();
  const wf = S.wf;
  const pane = $('#graph-pane');
  const room = pane.clientWidth - parseFloat(getComputedStyle(pane).paddingLeft) - parseFloat(getComputedStyle(pane).paddingRight);
  const { vertical, pos, w: width, h: height } = graphLayout(wf.stages, room);
  g.setAttribute('viewBox', `0 0 ${width} ${height}`);
  g.setAttribute('width', width); g.setAttribute('height', height);
  g.dataset.layout = vertical ? 'down' : 'across';
  g.dataset.room = pane.clientWidth;
  const defs = svg('defs');
  const marker = svg('marker', { id: 'arrow', viewBox: '0 0 10 10', refX: 9, refY: 5, markerWidth: 7, markerHeight: 7, orient: 'auto-start-reverse' });
  marker.append(svg('path', { d: 'M 0 0 L 10 5 L 0 10 z', fill: '#777' }));
  defs.append(marker);
  g.append(defs);
  const depthOf = Object.fromEntries(wf.stages.map((s) => [s.name, s.depth]));
  for (const s of wf.stages) {
    for (const [slot, up] of Object.entries(s.inputs)) {
      const path = svg('path', { class: 'edge', d: edgePath(pos[up], pos[s.name], s.depth - depthOf[up], vertical), 'marker-end': 'url(#arrow)' });
      const t = svg('title'); t.textContent = `${up} → ${s.name} (${slot})`; path.append(t);
      g.append(path);
    }
  }
  for (const s of wf.stages) {
    const p = pos[s.name];
    const node = svg('g', { class: 'node', 'data-stage': s.name, transform: `translate(${p.x},${p.y})`, tabindex: 0 });
    node.append(svg('rect', { class: 'box', width: NODE_W, height: NODE_H, rx: 7, fill: '#eee' }));
    const name = svg('text', { class: 'name', x: NODE_W / 2, y: 19, 'text-anchor': 'middle', 'font-weight': 'bold', 'font-size': FONT.name });
    const task = svg('text', { class: 'task', x: NODE_W / 2, y: 36, 'text-anchor': 'middle', 'font-size': FONT.task });
    const st = svg('text', { class: 'state', x: NODE_W / 2, y: 52, 'text-anchor': 'middle', 'font-size': FONT.state });
    node.append(name, task, st, svg('rect', { class: 'bar-bg', x: 8, y: NODE_H - 5, width: NODE_W - 16, height: 3, visibility: 'hidden' }),
      svg('rect', { class: 'bar', x: 8, y: NODE_H - 5, width: 0, height: 3, visibility: 'hidden' }), svg('title'));
    node.addEventListener('click', () => select(s.name));
    node.addEventListener('keydown', (e) => { if (e.key === 'Enter') select(s.name); });
    g.append(node);
    fitText(name, s.name);
    fitText(task, `${s.task} · ${s.kind}`);
  }
  const legend = $('#legend');
  legend.replaceChildren(...['cached', 'stale', 'missing', 'running', 'failed'].map((k) =>
    el('span', {}, el('i', { style: `background:${wf.colours[k]}` }), k)));
  paintGraph();
}

function redrawGraphOnResize() {
  // a pane that grows or shrinks may want the other direction
  if (S.wf && $('#graph-pane').clientWidth !== Number($('#graph').dataset.room)) drawGraph();
}

// ---------------------------------------------------------------- links: #stage=NAME opens that stage

function hashParams() {
  return new URLSearchParams(location.hash.replace(/^#/, ''));
}

function stageFromHash() {
  return hashParams().get('stage');
}

function writeStageHash(name) {
  // keeps whatever else the hash holds; replaces the entry, so Back leaves the page rather than the stage
  const h = hashParams();
  if (h.get('stage') === name) return;
  h.set('stage', name);
  history.replaceState(null, '', `${location.pathname}${location.search}#${h.toString()}`);
}

function openStageFromHash() {
  const name = stageFromHash();
  if (!name || !S.wf || name === S.selected) return;
  if (!S.wf.stages.some((s) => s.name === name)) {
    banner(`#stage=${name}: no such stage in this workflow; stages are: ${S.wf.stages.map((s) => s.name).join(', ')}`, 'error');
    return;
  }
  select(name);
}

function paintGraph() {
  if (!S.status || !S.wf) return;
  for (const node of document.querySelectorAll('#graph .node')) {
    const name = node.dataset.stage;
    const st = S.status.stages[name];
    if (!st) continue;
    node.classList.toggle('selected', name === S.selected);
    node.dataset.status = st.status;
    $('rect.box', node).setAttribute('fill', S.wf.colours[st.status] || '#fff');
    let text = `${st.status} ${st.key.slice(0, 8)}`;
    const bar = $('rect.bar', node), bg = $('rect.bar-bg', node);
    if (st.status === 'running' && st.progress && st.progress.total) {
      text = `running ${st.progress.done}/${st.progress.total} ${st.progress.label || ''}`;
      bar.setAttribute('width', (NODE_W - 16) * Math.min(1, st.progress.done / st.progress.total));
      bar.setAttribute('visibility', 'visible'); bg.setAttribute('visibility', 'visible');
    } else {
      bar.setAttribute('visibility', 'hidden'); bg.setAttribute('visibility', 'hidden');
    }
    fitText($('text.state', node), text);
    $('title', node).textContent = st.reason || st.error || `${name}: ${st.status}`;
  }
}

// ---------------------------------------------------------------- polling

async function loadWorkflow() {
  S.wf = await api('/api/workflow');
  S.version = S.wf.version;
  $('#title').textContent = `ctflow · ${S.wf.name}`;
  $('#file').textContent = `${S.wf.file} · store ${S.wf.store}`;
  document.title = `ctflow · ${S.wf.name}`;
  drawGraph();
  if (S.wf.error) banner(S.wf.error, 'error');
  if (S.selected && !S.wf.stages.some((s) => s.name === S.selected)) {
    S.selected = null;
    $('#details').replaceChildren(el('p', { class: 'hint', text: 'The selected stage is gone from the workflow.' }));
  }
}

let pollFailures = 0;
async function poll() {
  try {
    const st = await api('/api/status');
    pollFailures = 0;
    const changed = st.version !== S.version;
    S.status = st;
    if (changed) {
      await loadWorkflow();
      loadSweeps();
      S.detailsKey = null;
    }
    if (st.error) banner(st.error, 'error');
    else if (st.message && st.message !== S.message) banner(st.message);
    else if (changed) banner('The workflow file changed on disk; the page reloaded it.');
    S.message = st.message;
    paintGraph();
    showRuns(st);
    if (S.selected && st.stages[S.selected]) {
      const s = st.stages[S.selected];
      const ident = `${s.key} ${s.status}`;
      if (ident !== S.detailsKey) showDetails(S.selected);
    }
    document.body.dataset.ready = '1';
  } catch (e) {
    pollFailures += 1;
    if (pollFailures > 1) banner(`the dashboard server does not answer: ${e.message}`, 'error');
  }
  setTimeout(poll, 1000 * ((S.wf && S.wf.poll_s) || 1));
}

function showRuns(st) {
  const r = st.last_run;
  $('#runinfo').textContent = st.running ? 'a run is working on this store…'
    : r ? `last run ${r.id}: ${r.finished ? (r.status || 'finished') : 'not finished'}` : 'no runs yet';
  const a = $('#dasklink');
  if (st.dask_dashboard) {
    a.href = st.dask_dashboard.url;
    a.textContent = `dask dashboard (run ${st.dask_dashboard.run}${st.dask_dashboard.finished ? ', finished' : ', running'})`;
    a.hidden = false;
  } else a.hidden = true;
}

// ---------------------------------------------------------------- details

function select(name) {
  S.selected = name;
  writeStageHash(name);
  paintGraph();
  showDetails(name);
}

const fmtBytes = (n) => n == null ? '' : n > 1e9 ? `${(n / 1e9).toFixed(2)} GB` : n > 1e6 ? `${(n / 1e6).toFixed(2)} MB` : n > 1e3 ? `${(n / 1e3).toFixed(1)} kB` : `${n} B`;
const fmt = (v) => typeof v === 'number' ? (Number.isInteger(v) ? String(v) : v.toPrecision(5)) : typeof v === 'object' ? JSON.stringify(v) : String(v);

async function showDetails(name) {
  const box = $('#details');
  const st = S.status && S.status.stages[name];
  S.detailsKey = st ? `${st.key} ${st.status}` : null;
  for (const v of S.viewers) v.dispose && v.dispose();
  S.viewers = [];
  let d;
  try {
    d = await api(`/api/stage?${q({ stage: name })}`);
  } catch (e) {
    box.replaceChildren(el('p', { class: 'error', text: e.message }));
    return;
  }
  if (S.selected !== name) return;
  const status = st ? st.status : (d.cached ? 'cached' : 'missing');
  const colour = S.wf.colours[status] || '#fff';
  const rows = [
    ['key', el('code', { id: 'stage-key', text: d.key })],
    ['task', d.task], ['kind', d.kind],
    ['status', el('span', { class: 'status', style: `background:${colour}`, text: status })],
    ['inputs', Object.keys(d.inputs).length ? el('span', {}, ...Object.entries(d.inputs).map(([slot, up]) =>
      el('a', { href: '#', onclick: (e) => { e.preventDefault(); select(up); }, text: `${slot} ← ${up} ` }))) : 'none'],
    ['code version', el('code', { text: d.code_version || '' })],
  ];
  if (d.meta) {
    rows.push(['seconds', fmt(d.meta.seconds)], ['artifact size', fmtBytes(d.meta.size_bytes)],
      ['computed', `${d.meta.started || ''} on ${d.meta.host || '?'} (run ${d.meta.run || '?'})`]);
  }
  const kv = el('table', { class: 'kv' }, ...rows.map(([k, v]) => el('tr', {}, el('td', { text: k }), el('td', {}, v))));
  const parts = [el('h2', {}, `${name} `, el('small', { class: 'muted', text: d.task })), kv];
  parts.push(el('h3', { text: 'Why' }), el('pre', { class: 'explain', text: d.explain.join('\n') }));
  if (d.failure) {
    parts.push(el('h3', { text: 'Last failure' }), el('p', { class: 'error', text: d.failure.error }),
      el('details', {}, el('summary', { text: 'traceback' }), el('pre', { text: d.failure.traceback || '' })));
  }
  parts.push(el('h3', { text: 'Parameters' }), el('pre', { text: JSON.stringify(d.params, null, 1) }));
  if (d.meta && d.meta.metrics && Object.keys(d.meta.metrics).length) {
    parts.push(el('h3', { text: 'Metrics' }), el('table', { class: 'grid metrics' },
      ...Object.entries(d.meta.metrics).map(([k, v]) => el('tr', {}, el('td', { text: k }), el('td', { text: fmt(v) })))));
  }
  if (!d.cached) parts.push(el('p', { class: 'hint', text: 'No artifact for the current key: run the workflow to compute it.' }));
  if (d.preview_error) parts.push(el('p', { class: 'error', text: d.preview_error }));
  box.replaceChildren(...parts);
  const wfStage = S.wf.stages.find((s) => s.name === name);
  if (d.preview_of) box.append(el('p', { class: 'hint', text: `Previews of ${d.preview_of}.` }));
  for (const p of d.previews) {
    p.key = d.preview_key;
    const sec = el('div', { class: `preview preview-${p.type}` });
    box.append(sec);
    try {
      if (p.type === 'volume' || p.type === 'labels') S.viewers.push(sliceViewer(sec, name, p, wfStage));
      else if (p.type === 'histogram') histogramView(sec, name, p);
      else if (p.type === 'table') tableView(sec, p.table);
      else if (p.type === 'mesh') S.viewers.push(meshView(sec, name, p));
    } catch (e) {
      sec.append(el('p', { class: 'error', text: `cannot show this preview: ${e.message}` }));
    }
  }
}

// ---------------------------------------------------------------- slices

const AXES = ['z', 'y', 'x'];

function sliceViewer(sec, stage, p, wfStage) {
  const labels = p.type === 'labels';
  const key = p.key;
  const under = labels ? p.underlay : { stage, array: p.array, lo: p.lo, hi: p.hi, key };
  sec.append(el('h3', { text: `${labels ? 'Labels' : 'Volume'} ${p.array} ${p.shape.join('×')} ${p.dtype}` +
    (labels ? (under ? ` over ${under.stage}/${under.array}` : ' (no volume of this shape to lay them over)') : '') }));
  const st = { index: p.shape.map((n) => Math.floor(n / 2)), lo: under ? under.lo : 0, hi: under ? under.hi : 1,
    cmap: 'gray', overlay: true, alpha: 0.5, picks: [], corr: null };
  const lo0 = st.lo, hi0 = st.hi, w0 = Math.max(hi0 - lo0, 1e-12);
  const controls = el('div', { class: 'controls' });
  if (under) {
    const winIn = el('input', { type: 'range', min: 1, max: 300, value: 100, class: 'window' });
    const levIn = el('input', { type: 'range', min: -100, max: 200, value: 50, class: 'level' });
    const cmap = el('select', {}, ...['gray', 'bone', 'viridis', 'magma', 'inferno'].map((c) => el('option', { value: c, text: c })));
    const readout = el('span', { class: 'muted' });
    const apply = () => {
      const w = w0 * winIn.value / 100, c = lo0 + w0 * levIn.value / 100;
      st.lo = c - w / 2; st.hi = c + w / 2;
      readout.textContent = `[${st.lo.toPrecision(4)}, ${st.hi.toPrecision(4)}]`;
      refresh();
    };
    winIn.addEventListener('input', apply); levIn.addEventListener('input', apply);
    cmap.addEventListener('change', () => { st.cmap = cmap.value; refresh(); });
    controls.append(el('label', {}, 'window', winIn), el('label', {}, 'level', levIn), el('label', {}, 'colours', cmap), readout);
    readout.textContent = `[${st.lo.toPrecision(4)}, ${st.hi.toPrecision(4)}]`;
  }
  if (labels) {
    const ov = el('input', { type: 'checkbox', checked: 'checked' });
    const op = el('input', { type: 'range', min: 0, max: 100, value: 50 });
    ov.addEventListener('change', () => { st.overlay = ov.checked; refresh(); });
    op.addEventListener('change', () => { st.alpha = op.value / 100; refresh(); });
    controls.append(el('label', {}, ov, 'labels'), el('label', {}, 'opacity', op));
  }
  sec.append(controls);
  const row = el('div', { class: 'slices' });
  sec.append(row);
  const info = el('p', { class: 'pick muted', text: 'Click a slice to read the voxel under the pointer.' });
  sec.append(info);
  const sp = p.spacing || [1, 1, 1];
  const panes = [0, 1, 2].map((axis) => {
    const others = [0, 1, 2].filter((a) => a !== axis);
    const physW = p.shape[others[1]] * sp[others[1]], physH = p.shape[others[0]] * sp[others[0]];
    const W = 230, H = Math.max(40, Math.round(W * physH / physW));
    const base = el('img', { class: 'base', width: W, height: H, alt: `${AXES[axis]} slice`, 'data-axis': axis });
    const over = labels ? el('img', { class: 'overlay', width: W, height: H, alt: `${AXES[axis]} labels`, 'data-axis': axis }) : null;
    if (!under) base.style.visibility = 'hidden';
    const wrap = el('div', { class: 'imgwrap', style: `width:${W}px;height:${H}px` }, base, over);
    const slider = el('input', { type: 'range', min: 0, max: p.shape[axis] - 1, value: st.index[axis], class: `slider-${AXES[axis]}` });
    const cap = el('span', { class: 'muted' });
    slider.addEventListener('input', () => { st.index[axis] = Number(slider.value); refresh(axis); });
    wrap.addEventListener('click', (e) => pick(axis, e, wrap));
    row.append(el('div', { class: 'pane' }, wrap, slider, cap));
    return { axis, base, over, cap };
  });
  let pending = null;
  function refresh(only) {
    if (pending) cancelAnimationFrame(pending);
    pending = requestAnimationFrame(() => {
      pending = null;
      for (const pane of panes) {
        if (only !== undefined && pane.axis !== only) continue;
        const idx = st.index[pane.axis];
        pane.cap.textContent = `${AXES[pane.axis]} = ${idx} / ${p.shape[pane.axis]}`;
        if (under) pane.base.src = `/api/slice.png?${q({ stage: under.stage, key: under.key, array: under.array, axis: pane.axis, index: idx, lo: st.lo, hi: st.hi, cmap: st.cmap })}`;
        if (pane.over) {
          pane.over.style.visibility = st.overlay ? 'visible' : 'hidden';
          const highlight = st.picks.length ? st.picks[st.picks.length - 1] : undefined;
          pane.over.src = `/api/slice.png?${q({ stage, key, array: p.array, axis: pane.axis, index: idx, labels: 1, alpha: st.alpha, highlight })}`;
        }
      }
      if (labels) listLabels();
    });
  }
  async function pick(axis, e, wrap) {
    const r = wrap.getBoundingClientRect();
    const u = (e.clientX - r.left) / r.width, v = (e.clientY - r.top) / r.height;
    const target = { stage, key, array: p.array };
    try {
      const res = await api(`/api/pick?${q({ ...target, axis, index: st.index[axis], u, v })}`);
      info.textContent = `voxel (z, y, x) = (${res.voxel.join(', ')}): ${labels ? 'label ' : ''}${fmt(res.value)}`;
      if (labels) pickLabel(res.value);
    } catch (err) { info.textContent = err.message; }
  }
  // labels in the shown slices, as chips; corrections
  const chipsBox = labels ? el('div', {}, el('span', { class: 'muted', text: 'labels in these slices: ' }), el('span', { class: 'chips labels-present' })) : null;
  if (chipsBox) sec.append(chipsBox);
  let listing = 0;
  async function listLabels() {
    const ticket = ++listing;
    const seen = new Map();
    for (const axis of [0, 1, 2]) {
      try {
        const res = await api(`/api/slice_labels?${q({ stage, key, array: p.array, axis, index: st.index[axis] })}`);
        for (const l of res.labels) seen.set(l.label, (seen.get(l.label) || 0) + l.pixels);
      } catch (e) { /* shown by the images */ }
    }
    if (ticket !== listing) return;
    const box = $('.labels-present', sec);
    box.replaceChildren(...[...seen.keys()].sort((a, b) => a - b).map((lab) =>
      el('button', { class: 'chip', 'data-label': lab, title: `${seen.get(lab)} pixels`, onclick: () => pickLabel(lab) },
        el('i', { style: `background:${labelColour(lab)}` }), String(lab))));
  }
  const corrTable = wfStage && wfStage.corrections;
  if (labels && corrTable) {
    st.corr = { drop: [...corrTable.drop], merge: corrTable.merge.map((g) => [...g]) };
    sec.append(correctionsPanel(stage, st, () => refresh()));
  }
  function pickLabel(lab) {
    if (!labels || lab === 0) { if (labels) info.textContent += ' (air: nothing to pick)'; return; }
    st.picks.push(lab);
    if (st.picks.length > 2) st.picks.shift();
    const picked = $('.picked', sec);
    if (picked) picked.textContent = st.picks.join(', ');
    refresh();
  }
  refresh();
  return { dispose() {} };
}

function correctionsPanel(stage, st, onChange) {
  const accepts = S.wf.stages.find((s) => s.name === stage).corrections.accepts;
  const dropBox = el('span', { class: 'chips drop-list' }), mergeBox = el('span', { class: 'chips merge-list' });
  const msg = el('span', { class: 'msg' });
  const render = () => {
    dropBox.replaceChildren(...st.corr.drop.map((lab, i) => el('button', { class: 'chip marked', title: 'remove', onclick: () => { st.corr.drop.splice(i, 1); render(); } }, `${lab} ×`)));
    mergeBox.replaceChildren(...st.corr.merge.map((g, i) => el('button', { class: 'chip marked', title: 'remove', onclick: () => { st.corr.merge.splice(i, 1); render(); } }, `${g.join('+')} ×`)));
  };
  const last = () => st.picks[st.picks.length - 1];
  const dropBtn = el('button', { class: 'drop', onclick: () => {
    const lab = last();
    if (lab === undefined) { msg.textContent = 'pick a label first (click it in a slice or in the list)'; return; }
    if (!st.corr.drop.includes(lab)) st.corr.drop.push(lab);
    msg.textContent = ''; render(); onChange();
  } }, 'Drop picked label');
  const mergeBtn = el('button', { class: 'merge', onclick: () => {
    if (st.picks.length < 2 || st.picks[0] === st.picks[1]) { msg.textContent = 'pick two different labels to merge'; return; }
    st.corr.merge.push([st.picks[0], st.picks[1]]);
    msg.textContent = ''; render(); onChange();
  } }, 'Merge last two picked');
  const save = el('button', { class: 'save', onclick: async () => {
    msg.className = 'msg'; msg.textContent = 'writing…';
    try {
      const res = await api('/api/corrections', { method: 'POST', headers: { 'Content-Type': 'application/json' },
        body: JSON.stringify({ stage, drop: st.corr.drop, merge: st.corr.merge, version: S.version }) });
      msg.textContent = res.message;
    } catch (e) {
      msg.className = 'msg error'; msg.textContent = e.message;
    }
  } }, 'Write to workflow file');
  const panel = el('div', { class: 'corrections' }, el('h3', { text: `Corrections of ${stage} (${Object.values(S.wf.stages.find((s) => s.name === stage).corrections.keys).map((k) => `stages.${stage}.${k}`).join(', ')})` }),
    el('div', {}, 'picked: ', el('b', { class: 'picked', text: '—' }), ' ', accepts.includes('drop') ? dropBtn : null, ' ', accepts.includes('merge') ? mergeBtn : null),
    el('div', {}, 'drop: ', dropBox), el('div', {}, 'merge: ', mergeBox), el('div', {}, save, msg));
  render();
  return panel;
}

// ---------------------------------------------------------------- histograms and tables

function histogramView(sec, stage, p) {
  sec.append(el('h3', { text: `Histogram ${p.name} (${p.series.join(', ')})` }),
    el('img', { class: 'histogram', alt: `histogram ${p.name}`, src: `/api/histogram.png?${q({ stage, key: p.key, name: p.name })}`, style: 'max-width:100%' }));
}

function tableView(sec, table) {
  sec.append(el('h3', { text: 'Table' }));
  const rows = Array.isArray(table.rows) ? table.rows : null;
  if (rows && rows.length) {
    const cols = [];
    for (const r of rows) for (const k of Object.keys(r)) if (!cols.includes(k)) cols.push(k);
    sec.append(el('table', { class: 'grid' }, el('tr', {}, ...cols.map((c) => el('th', { text: c }))),
      ...rows.map((r) => el('tr', {}, ...cols.map((c) => el('td', { text: r[c] === undefined ? '' : fmt(r[c]) }))))));
  }
  const rest = Object.entries(table).filter(([k]) => k !== 'rows');
  if (rest.length) {
    sec.append(el('table', { class: 'grid' }, ...rest.map(([k, v]) => el('tr', {}, el('td', { text: k }), el('td', { text: fmt(v) })))));
  }
}

// ---------------------------------------------------------------- 3D meshes

function parseMesh(buf) {
  const n = new DataView(buf).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  let off = 4 + n;
  const points = new Float32Array(buf, off, header.n_points * 3); off += points.byteLength;
  const tris = new Uint32Array(buf, off, header.n_triangles * 3); off += tris.byteLength;
  const fields = {};
  for (const f of header.fields) {
    const len = f.assoc === 'cell' ? header.n_triangles : header.n_points;
    fields[f.name] = { ...f, values: new Float32Array(buf, off, len) };
    off += len * 4;
  }
  return { header, points, tris, fields };
}

// FE colour scales: the fields a stage's task declares (stresses, element quality) are drawn by default
// over their 1st to 99th percentile (p1, p99 from the server), with the true range beside the scale
const CLIP_PERCENTILES = [1, 99];

function clipsByDefault(name, p) {
  const low = name.toLowerCase();
  return (p.preferred_fields || []).some((d) => low.includes(d.toLowerCase()));
}

function colourRange(f, clipped) {
  return clipped && Number.isFinite(f.p1) && Number.isFinite(f.p99) && f.p99 > f.p1 ? [f.p1, f.p99] : [f.min, f.max];
}

function colourBar(f, lo, hi, clipped) {
  const range = clipped ? `${CLIP_PERCENTILES[0]}–${CLIP_PERCENTILES[1]}th percentile; true range ` : 'true range ';
  return el('span', { 'data-lo': lo, 'data-hi': hi, 'data-min': f.min, 'data-max': f.max }, el('span', { class: 'scale-lo', text: `${clipped && lo > f.min ? '≤ ' : ''}${fmt(lo)}` }), ' ',
    el('span', { class: 'bar', style: `background:linear-gradient(to right, ${VIRIDIS.join(',')})` }), ' ',
    el('span', { class: 'scale-hi', text: `${clipped && hi < f.max ? '≥ ' : ''}${fmt(hi)}` }),
    el('span', { class: 'true-range muted', text: ` (${range}${fmt(f.min)} – ${fmt(f.max)}, ${f.assoc} data)` }));
}

function meshView(sec, stage, p) {
  const names = p.meshes.map((m) => `${m.name} (${Object.entries(m.cells).map(([t, c]) => `${c} ${t}`).join(', ')})`).join('; ');
  sec.append(el('h3', { text: `Mesh: ${names}` }));
  const fields = p.fields.map((f) => f.name);
  // the stage's task names its stress and quality fields first (Task.stress_fields, Task.quality_fields)
  const preferred = [...(p.preferred_fields || []), 'label'].find((f) => fields.includes(f)) || fields[0];
  const select = el('select', { class: 'colour-by' }, ...fields.map((f) => el('option', { value: f, text: f, selected: f === preferred ? 'selected' : null })));
  const bar = el('div', { class: 'colourbar' });
  const clip = el('input', { type: 'checkbox', class: 'clip', checked: clipsByDefault(preferred, p) ? 'checked' : null });
  const clipLabel = el('label', { title: 'a stress concentration (a clamp, a corner) would otherwise take the whole scale' }, clip,
    `clip to ${CLIP_PERCENTILES[0]}–${CLIP_PERCENTILES[1]}th percentile`);
  sec.append(el('div', { class: 'controls' }, el('label', {}, 'colour by', select), clipLabel, bar, el('span', { class: 'muted', text: 'drag to rotate, wheel to zoom, right-drag to pan' })));
  const box = el('div', { class: 'mesh3d' });
  sec.append(box);
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (e) {
    box.append(el('p', { class: 'error', text: 'WebGL is not available in this browser: no 3D view.' }));
    return { dispose() {} };
  }
  const W = Math.max(300, box.clientWidth || 640), H = box.clientHeight || 420;
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(W, H, false);
  box.append(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf4f5f7);
  const camera = new THREE.PerspectiveCamera(35, W / H, 0.01, 1e7);
  scene.add(new THREE.AmbientLight(0xffffff, 0.55));
  const light = new THREE.DirectionalLight(0xffffff, 1.6);
  camera.add(light); light.position.set(1, 1, 2);
  scene.add(camera);
  const controls = new OrbitControls(camera, renderer.domElement);
  let mesh = null, data = null, disposed = false;
  const render = () => { if (!disposed) { renderer.render(scene, camera); box.dataset.rendered = String(Number(box.dataset.rendered || 0) + 1); } };
  controls.addEventListener('change', render);

  function colour(name) {
    const f = data.fields[name];
    const m = data.header.n_triangles;
    const cols = new Float32Array(m * 9);
    const isLabel = name === 'label';
    const [lo, hi] = colourRange(f, clip.checked);
    const span = hi > lo ? hi - lo : 1;
    for (let t = 0; t < m; t++) {
      for (let c = 0; c < 3; c++) {
        const v = f.assoc === 'cell' ? f.values[t] : f.values[data.tris[t * 3 + c]];
        const rgb = isLabel ? (Number.isFinite(v) ? TAB20_RGB[((Math.round(v) % 20) + 20) % 20] : [0.7, 0.7, 0.7]) : viridis((v - lo) / span);
        cols.set(rgb, t * 9 + c * 3);
      }
    }
    mesh.geometry.setAttribute('color', new THREE.BufferAttribute(cols, 3));
    clipLabel.hidden = isLabel;
    bar.replaceChildren(isLabel ? el('span', { text: 'colour = label number' }) : colourBar(f, lo, hi, clip.checked));
    render();
  }

  fetch(`/api/mesh.bin?${q({ stage, key: p.key })}`).then(async (r) => {
    if (!r.ok) throw new Error((await r.json()).error);
    return r.arrayBuffer();
  }).then((buf) => {
    if (disposed) return;
    data = parseMesh(buf);
    const m = data.header.n_triangles;
    const pos = new Float32Array(m * 9);
    for (let t = 0; t < m; t++) for (let c = 0; c < 3; c++) {
      const v = data.tris[t * 3 + c];
      pos[t * 9 + c * 3] = data.points[v * 3]; pos[t * 9 + c * 3 + 1] = data.points[v * 3 + 1]; pos[t * 9 + c * 3 + 2] = data.points[v * 3 + 2];
    }
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(pos, 3));
    geom.computeVertexNormals();
    mesh = new THREE.Mesh(geom, new THREE.MeshPhongMaterial({ vertexColors: true, flatShading: true, side: THREE.DoubleSide, shininess: 15 }));
    scene.add(mesh);
    const [lo, hi] = data.header.bbox;
    const centre = new THREE.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
    const size = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 1e-9);
    camera.position.set(centre.x + size * 0.9, centre.y - size * 1.25, centre.z + size * 0.85);
    camera.up.set(0, 0, 1);
    camera.near = size / 100; camera.far = size * 100; camera.updateProjectionMatrix();
    controls.target.copy(centre);
    controls.update();
    colour(select.value);
    box.dataset.triangles = String(m);
  }).catch((e) => { box.append(el('p', { class: 'error', text: `cannot load the mesh: ${e.message}` })); });
  select.addEventListener('change', () => { clip.checked = clipsByDefault(select.value, p); if (data) colour(select.value); });
  clip.addEventListener('change', () => data && colour(select.value));
  return { dispose() { disposed = true; controls.dispose(); renderer.dispose(); } };
}

// ---------------------------------------------------------------- sweeps

async function loadSweeps() {
  let res;
  try { res = await api('/api/sweeps'); } catch (e) { return; }
  const sec = $('#sweeps'), list = $('#sweep-list');
  sec.hidden = !res.sweeps.length;
  list.replaceChildren(...res.sweeps.map((s) => {
    const keys = Object.keys(s.doc.sweep);
    const cols = [...keys, 'status', ...s.metrics];
    const table = el('table', { class: 'grid sweep-table' }, el('tr', {}, ...cols.map((c) => el('th', { text: c }))),
      ...s.doc.variants.map((v) => el('tr', {}, ...keys.map((k) => el('td', { text: fmt(v.params[k]) })),
        el('td', { text: v.status }), ...s.metrics.map((m) => el('td', { text: v.metrics[m] === undefined ? '' : fmt(v.metrics[m]) })))));
    const grid = Object.entries(s.doc.sweep).map(([k, v]) => `${k} = ${v.join(', ')}`).join('; ');
    return el('div', { class: 'sweep' }, el('h3', { text: `${grid} (${s.doc.variants.length} variants) · ${s.path}` }), table,
      s.metrics.length ? el('img', { alt: 'sweep plot', src: `/api/sweep.png?${q({ id: s.id })}`, style: 'max-width:100%' }) : null);
  }));
}

// ---------------------------------------------------------------- start

$('#banner-close').addEventListener('click', () => banner(null));
window.addEventListener('unhandledrejection', (e) => { e.preventDefault(); banner(String(e.reason && e.reason.message || e.reason), 'error'); });
(async () => {
  try {
    await loadWorkflow();
  } catch (e) {
    banner(`cannot load the workflow: ${e.message}`, 'error');
  }
  openStageFromHash();
  loadSweeps();
  poll();
})();
window.addEventListener('hashchange', openStageFromHash);
window.addEventListener('resize', redrawGraphOnResize);
