// isac-uav dashboard. Plain ES modules, no build step; only the public HTTP API.
import { api, ApiError, readEvents, getKey, setKey, onUnauthorized } from './api.js';
import { lineChart, el, extent, ticks, PALETTE } from './charts.js';

const $ = (sel) => document.querySelector(sel);
const $$ = (sel) => Array.from(document.querySelectorAll(sel));
const TERMINAL = new Set(['succeeded', 'failed', 'cancelled']);
const ALG_COLOR = { joint: PALETTE[0], ao: PALETTE[1], straight: PALETTE[2], mrt: PALETTE[3], hover: PALETTE[4] };

// ---------------------------------------------------------------- errors

window.__isacErrors = [];
function reportError(err) {
  if (err && err.name === 'AbortError') return;
  window.__isacErrors.push(String(err && (err.stack || err.message) || err));
  showBanner(err);
}
window.addEventListener('error', (e) => reportError(e.error || e.message));
window.addEventListener('unhandledrejection', (e) => { e.preventDefault(); reportError(e.reason); });

function problemNode(err) {
  const frag = document.createDocumentFragment();
  const p = err instanceof ApiError ? err.problem : { title: 'Error', detail: String(err && err.message || err) };
  const head = document.createElement('div');
  const strong = document.createElement('strong');
  strong.textContent = p.status ? `${p.status} ${p.title || ''}`.trim() : (p.title || 'Error');
  head.append(strong);
  if (p.detail) head.append(`: ${p.detail}`);
  frag.append(head);
  const fe = err instanceof ApiError ? err.fieldErrors : [];
  if (fe.length) {
    const ul = document.createElement('ul');
    for (const e of fe) {
      const li = document.createElement('li');
      const code = document.createElement('code');
      code.textContent = e.path || '(document)';
      li.append(code, ` ${e.message}`);
      ul.append(li);
    }
    frag.append(ul);
  }
  return frag;
}

function showBanner(err) {
  const b = $('#banner');
  b.replaceChildren(problemNode(err));
  const close = document.createElement('button');
  close.type = 'button';
  close.textContent = 'Dismiss';
  close.addEventListener('click', () => { b.hidden = true; });
  b.append(close);
  b.hidden = false;
}
function clearBanner() { $('#banner').hidden = true; }

// ---------------------------------------------------------------- formatting

const fmt = (v, d = 3) => (Number.isFinite(v) ? v.toFixed(d) : '–');
const fmtMs = (ms) => (ms >= 1000 ? `${(ms / 1000).toFixed(2)} s` : `${ms.toFixed(0)} ms`);
const shortId = (id) => id.slice(0, 8);

const UNIT_SUFFIX = [['_bps_hz', 'bps/Hz'], ['_dbm', 'dBm'], ['_db', 'dB'], ['_mps', 'm/s'], ['_ms', 'ms'], ['_m', 'm'], ['_s', 's'], ['_wavelengths', 'λ']];
function unitOf(name) {
  for (const [suf, unit] of UNIT_SUFFIX) if (name.endsWith(suf)) return unit;
  return '';
}
function labelWithUnit(name) {
  const u = unitOf(name);
  const last = name.split('.').pop();
  const nice = { tx_antennas: 'transmit antennas Nt', rx_antennas: 'receive antennas Nr', slots: 'slots S', iterations: 'iterations', model: 'channel model' }[last];
  return `${nice || name}${u ? ` (${u})` : nice && !u ? ' (count)' : ''}`;
}

function download(name, text, type) {
  const url = URL.createObjectURL(new Blob([text], { type }));
  const a = document.createElement('a');
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 5000);
}

// ---------------------------------------------------------------- auth

const keyDialog = $('#key-dialog');
let keyRequired = false;
let afterKey = null;

function askKey(detail) {
  keyRequired = true;
  $('#key-button').hidden = false;
  $('#key-error').textContent = detail || '';
  if (!keyDialog.open) {
    $('#key-input').value = '';
    keyDialog.showModal();
  }
}
onUnauthorized((err) => askKey(getKey() ? err.problem.detail : ''));
$('#key-button').addEventListener('click', () => askKey(''));
$('#key-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  setKey($('#key-input').value.trim());
  try {
    await api('/v1/jobs?limit=1');
    $('#key-error').textContent = '';
    keyDialog.close();
    if (afterKey) afterKey();
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) {
      setKey('');
      $('#key-error').textContent = err.problem.detail || 'the key was refused';
      if (!keyDialog.open) keyDialog.showModal();
    } else {
      $('#key-error').textContent = err.message;
    }
  }
});
keyDialog.addEventListener('cancel', (e) => { if (keyRequired && !getKey()) e.preventDefault(); });

// ---------------------------------------------------------------- scenario editor

let preset = null;
const raw = $('#raw-json');
const formFields = $$('#scenario-form [data-path]');

function getPath(obj, path) {
  return path.split('.').reduce((o, k) => (o && typeof o === 'object' ? o[k] : undefined), obj);
}
function setPath(obj, path, value) {
  const keys = path.split('.');
  let o = obj;
  for (const k of keys.slice(0, -1)) {
    if (!o[k] || typeof o[k] !== 'object' || Array.isArray(o[k])) o[k] = {};
    o = o[k];
  }
  const last = keys[keys.length - 1];
  if (value === undefined) delete o[last]; else o[last] = value;
}

/** JSON with short arrays of numbers kept on one line (a preset is ~60 lines, not 600). */
export function prettyJson(v) {
  return JSON.stringify(v, null, 2).replace(/\[\s+([^[\]{}]*?)\s+\]/g, (_, inner) => `[${inner.split(/,\s*/).join(', ')}]`);
}

function parseRaw() {
  try {
    const v = JSON.parse(raw.value || '{}');
    if (!v || typeof v !== 'object' || Array.isArray(v)) throw new Error('a scenario is a JSON object');
    $('#raw-error').textContent = '';
    raw.removeAttribute('aria-invalid');
    return v;
  } catch (e) {
    $('#raw-error').textContent = `JSON: ${e.message}`;
    raw.setAttribute('aria-invalid', 'true');
    return null;
  }
}

function fieldValue(input) {
  if (input.type === 'checkbox') return input.checked;
  const v = input.value.trim();
  if (input.tagName === 'SELECT') return v;
  if (v === '') return undefined;
  // Numbers stay numbers; anything else goes to the server as typed, which names the problem.
  return /^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$/.test(v) ? Number(v) : v;
}

function formToJson(input) {
  const doc = parseRaw();
  if (!doc) return;
  const path = input.dataset.path;
  const v = fieldValue(input);
  if (input.dataset.index !== undefined) {
    let arr = getPath(doc, path);
    if (!Array.isArray(arr)) arr = (getPath(preset, path) || [0, 0]).slice();
    arr = arr.slice();
    arr[Number(input.dataset.index)] = v === undefined ? 0 : v;
    setPath(doc, path, arr);
    if (path.endsWith('position_m')) setPath(doc, path.replace('position_m', 'track_m'), undefined);
  } else {
    setPath(doc, path, v);
  }
  // A scenario gives at most one sensing requirement (MODEL.md §11): the form's value is the
  // one, so the others go, whatever the raw JSON held.
  if (input === sensingValue) for (const k of REQUIREMENTS) if (`sensing.${k}` !== path) setPath(doc, `sensing.${k}`, undefined);
  raw.value = prettyJson(doc);
  syncStreamChoices(doc);
  scheduleValidate();
}

// ---- the sensing requirement: a rate, an SNR or an angle CRB, exactly one in the JSON

/** The scenario's requirement keys under `sensing`, in the order the server takes them. */
const REQUIREMENTS = ['min_rate_bps_hz', 'min_snr_db', 'max_angle_crb_deg'];
const REQUIREMENT_LABEL = { min_rate_bps_hz: 'Sensing Γ (bps/Hz)', min_snr_db: 'Min echo SNR (dB)', max_angle_crb_deg: 'Max root CRB of θ (°)' };
/** Where a value cannot be converted (e.g. a CRB with one receive antenna): a plain start. */
const REQUIREMENT_DEFAULT = { min_rate_bps_hz: 5, min_snr_db: 15, max_angle_crb_deg: 0.05 };
const sensingKind = $('#f-sensing-kind');
const sensingValue = $('#f-sensing-value');

/** The requirement a scenario states (the first the server would take), or null: the default. */
function requirementOf(sensing) {
  return REQUIREMENTS.find((k) => sensing && sensing[k] !== undefined && sensing[k] !== null) || null;
}

/** The value input names the chosen key, so that edits and the server's errors land there. */
function setRequirementKind(kind) {
  sensingKind.value = kind;
  sensingValue.dataset.path = `sensing.${kind}`;
  $('#f-sensing-label').textContent = REQUIREMENT_LABEL[kind];
}

/**
 * MODEL.md §11: `Q = ||ḃ||² − |bᴴḃ|²/Nr` of the receive array, `(2πδ)²·Nr(Nr²−1)/12`
 * (src/channel.rs `angle_curvature`).
 */
function angleCurvature(nr, delta) {
  return (2 * Math.PI * delta) ** 2 * nr * (nr * nr - 1) / 12;
}

/**
 * The echo SNR (linear) a requirement asks for, as the server's `Sensing::min_snr_linear`: `2^Γ − 1`,
 * `10^(dB/10)`, or for a CRB the SNR that meets it with the target broadside (`sin²θ = 1`, MODEL.md
 * fact 16): `Nr / (2Lε·Q)`, ε in rad². `sensing`, `uav`: the scenario's (validated) sections.
 */
function requiredSnr(kind, value, sensing, uav) {
  if (kind === 'min_snr_db') return dbToLin(value);
  if (kind === 'max_angle_crb_deg') {
    const eps = ((value * Math.PI) / 180) ** 2;
    return uav.rx_antennas / (2 * sensing.snapshots * eps * angleCurvature(uav.rx_antennas, uav.antenna_spacing_wavelengths));
  }
  return 2 ** value - 1;
}

/** The inverse of requiredSnr: the value of `kind` that asks for the echo SNR `snr` (linear). */
function requirementForSnr(kind, snr, sensing, uav) {
  if (kind === 'min_snr_db') return 10 * Math.log10(snr);
  if (kind === 'max_angle_crb_deg') {
    const eps = uav.rx_antennas / (2 * sensing.snapshots * snr * angleCurvature(uav.rx_antennas, uav.antenna_spacing_wavelengths));
    return (Math.sqrt(eps) * 180) / Math.PI;
  }
  return Math.log2(1 + snr);
}

/**
 * Another kind of requirement picked: the JSON gets that key alone, its value the one asking the
 * same echo SNR with the target broadside (what fact 16 equates), to 6 digits: switching back and
 * forth moves it by a few units of the last digit at most.
 */
sensingKind.addEventListener('change', () => {
  const doc = parseRaw();
  if (!doc) { setRequirementKind(sensingValue.dataset.path.split('.')[1]); return; } // the raw JSON's error shows
  const from = requirementOf(doc.sensing) || 'min_rate_bps_hz';
  const to = sensingKind.value;
  const pick = (path) => { const v = getPath(doc, path); return v === undefined ? getPath(preset, path) : v; };
  const sensing = { snapshots: Number(pick('sensing.snapshots')) };
  const uav = { rx_antennas: Number(pick('uav.rx_antennas')), antenna_spacing_wavelengths: Number(pick('uav.antenna_spacing_wavelengths')) };
  const was = Number(getPath(doc, `sensing.${from}`) ?? getPath(preset, `sensing.${from}`));
  let value = from === to ? was : requirementForSnr(to, requiredSnr(from, was, sensing, uav), sensing, uav);
  if (to === 'max_angle_crb_deg' && !(value > 0 && value <= 90)) value = NaN; // outside (0, 90]: no angle to keep
  value = Number.isFinite(value) ? Number(value.toPrecision(6)) : REQUIREMENT_DEFAULT[to];
  setRequirementKind(to);
  sensingValue.value = String(value);
  formToJson(sensingValue);
});

const SINGLE_STREAM_ONLY = [['#f-alg', 'mrt', 'solver.algorithm'], ['#f-beam', 'sca', 'solver.beamforming']];

/**
 * MODEL.md §10: with the dedicated sensing stream on, the single-stream baselines (the mrt
 * algorithm, the sca beam step) cannot be picked. A scenario that already holds one keeps it,
 * and the server's path-named 422 shows at the field.
 */
function syncStreamChoices(doc) {
  const on = getPath(doc, 'uav.sensing_stream') === true;
  for (const [sel, value] of SINGLE_STREAM_ONLY) {
    const opt = $(`${sel} option[value="${value}"]`);
    opt.disabled = on;
    opt.textContent = on ? `${value} (single stream only)` : value;
  }
}

function jsonToForm() {
  const doc = parseRaw();
  if (!doc) return;
  // The value field shows the requirement the JSON states; with none, the preset's (the server's default).
  setRequirementKind(requirementOf(doc.sensing) || requirementOf(preset?.sensing) || 'min_rate_bps_hz');
  for (const input of formFields) {
    const path = input.dataset.path;
    let v = getPath(doc, path);
    if (v === undefined && preset) v = getPath(preset, path);
    if (input.dataset.index !== undefined) v = Array.isArray(v) ? v[Number(input.dataset.index)] : '';
    if (input.type === 'checkbox') input.checked = v === undefined ? input.dataset.default !== 'false' : Boolean(v);
    else input.value = v === undefined || v === null ? '' : String(v);
  }
  const multi = Array.isArray(doc.devices);
  for (const id of ['#f-dev-x', '#f-dev-y']) $(id).disabled = multi;
  syncStreamChoices(doc);
}

/** Add or remove one id of an input's aria-describedby, keeping the others (e.g. a hint's). */
function describedBy(input, id, add) {
  const ids = (input.getAttribute('aria-describedby') || '').split(/\s+/).filter((t) => t && t !== id);
  if (add) ids.push(id);
  if (ids.length) input.setAttribute('aria-describedby', ids.join(' ')); else input.removeAttribute('aria-describedby');
}

function clearFieldErrors() {
  for (const e of $$('#scenario-form .field-error')) e.remove();
  for (const f of formFields) describedBy(f, `${f.id}-error`, false);
  for (const i of $$('#scenario-form [aria-invalid]')) i.removeAttribute('aria-invalid');
  $('#other-errors').replaceChildren();
}

function showFieldErrors(errors) {
  clearFieldErrors();
  const other = [];
  for (const e of errors) {
    const m = /^(.*?)(?:\[(\d+)\])?$/.exec(e.path || '');
    const matches = formFields.filter((f) => f.dataset.path === m[1] && (m[2] === undefined || f.dataset.index === m[2]));
    if (!matches.length) { other.push(e); continue; }
    matches.forEach((f) => f.setAttribute('aria-invalid', 'true'));
    const first = matches[0];
    const msg = document.createElement('div');
    msg.className = 'field-error';
    msg.id = `${first.id}-error`;
    msg.dataset.errorPath = e.path;
    msg.textContent = `${e.path}: ${e.message}`;
    describedBy(first, msg.id, true);
    (first.closest('.field') || first.parentElement).append(msg);
  }
  if (other.length) {
    const ul = document.createElement('ul');
    for (const e of other) {
      const li = document.createElement('li');
      li.dataset.errorPath = e.path;
      const code = document.createElement('code');
      code.textContent = e.path || '(scenario)';
      li.append(code, `: ${e.message}`);
      ul.append(li);
    }
    $('#other-errors').replaceChildren(ul);
  }
}

let validateTimer = 0;
let validateSeq = 0;
function scheduleValidate() {
  clearTimeout(validateTimer);
  $('#validate-status').textContent = 'validating…';
  validateTimer = setTimeout(validateNow, 350);
}
async function validateNow() {
  const seq = ++validateSeq;
  if (!parseRaw()) { $('#validate-status').textContent = 'the raw JSON does not parse'; return false; }
  try {
    const s = await api('/v1/scenarios/validate', { method: 'POST', body: raw.value });
    if (seq !== validateSeq) return false;
    clearFieldErrors();
    $('#validate-status').textContent = `valid: ${s.time.slots} slots, Nt = ${s.uav.tx_antennas}, ${s.solver.algorithm}, ${s.channel.model}${s.uav.sensing_stream ? ', with sensing stream' : ''}`;
    return true;
  } catch (err) {
    if (seq !== validateSeq) return false;
    if (err instanceof ApiError && (err.status === 422 || err.status === 400)) {
      const errors = err.fieldErrors.length ? err.fieldErrors : [{ path: '', message: err.problem.detail }];
      showFieldErrors(errors);
      $('#validate-status').textContent = `${errors.length} problem${errors.length > 1 ? 's' : ''}`;
    } else if (!(err instanceof ApiError && err.status === 401)) {
      $('#validate-status').textContent = err.message;
    }
    return false;
  }
}

async function loadPreset() {
  preset = await api('/v1/scenarios/preset');
  raw.value = prettyJson(preset);
  jsonToForm();
  scheduleValidate();
}

for (const f of formFields) f.addEventListener(f.tagName === 'SELECT' || f.type === 'checkbox' ? 'change' : 'input', () => formToJson(f));
raw.addEventListener('input', () => { jsonToForm(); scheduleValidate(); });
$('#btn-preset').addEventListener('click', () => loadPreset().catch(reportError));
$('#file-input').addEventListener('change', async (e) => {
  const file = e.target.files[0];
  if (!file) return;
  raw.value = await file.text();
  const doc = parseRaw();
  if (doc) raw.value = prettyJson(doc);
  jsonToForm();
  scheduleValidate();
  e.target.value = '';
});
$('#scenario-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  if (!parseRaw()) return;
  const btn = $('#btn-submit');
  btn.disabled = true;
  try {
    const job = await api('/v1/jobs', { method: 'POST', body: raw.value });
    clearBanner();
    location.hash = `#/job/${job.id}`;
  } catch (err) {
    if (err instanceof ApiError && err.status === 422) showFieldErrors(err.fieldErrors.length ? err.fieldErrors : [{ path: '', message: err.problem.detail }]);
    if (!(err instanceof ApiError && err.status === 401)) showBanner(err);
  } finally {
    btn.disabled = false;
  }
});

// ---------------------------------------------------------------- job view

let jobCtl = null; // AbortController of the open job's watchers
const dash = { reconnects: 0, events: 0, lastEventId: 0, iterations: [], dropStream: null };
window.isacDashboard = dash; // read by the browser tests; dropStream() simulates a dropped connection

function setState(badge, state) {
  badge.textContent = state;
  badge.dataset.state = state;
}

async function openJob(id) {
  if (jobCtl) jobCtl.abort();
  const ctl = new AbortController();
  jobCtl = ctl;
  $('#job-id').textContent = id;
  $('#job-result').hidden = true;
  $('#job-error').replaceChildren();
  $('#job-conn').textContent = '';
  Object.assign(dash, { reconnects: 0, events: 0, lastEventId: 0, iterations: [] });
  const conv = [];
  const drawConv = () => lineChart($('#chart-convergence'), {
    series: [{ name: 'objective (average secrecy rate)', color: PALETTE[0], points: conv, markers: conv.length < 40 }],
    xLabel: 'outer iteration (count)', yLabel: 'objective (bps/Hz)', integerX: true, height: 260,
    noData: 'waiting for the first iteration…',
  });
  drawConv();
  let record;
  try {
    record = await api(`/v1/jobs/${id}`, { signal: ctl.signal });
  } catch (err) {
    if (err.name !== 'AbortError') { $('#job-error').replaceChildren(problemNode(err)); setState($('#job-state'), 'unknown'); }
    return;
  }
  const maxIter = record.scenario?.solver?.max_iterations || 100;
  const prog = $('#job-progress');
  prog.max = maxIter;
  const showProgress = (p, state) => {
    if (!p) { $('#job-progress-text').textContent = state === 'queued' ? 'waiting for a worker' : ''; return; }
    prog.value = Math.min(p.iteration, maxIter);
    $('#job-progress-text').textContent = `iteration ${p.iteration} / ${maxIter} · ${fmtMs(p.elapsed_ms)} · ${fmt(p.objective_bps_hz, 4)} bps/Hz`;
  };
  // A finished job's line says how it ended, not how far a budget it never needed was used.
  const showOutcome = (rec) => {
    const r = rec.result;
    if (rec.state !== 'succeeded' || !r) return;
    const n = r.iterations, its = `${n} iteration${n === 1 ? '' : 's'}`;
    const how = {
      converged: `converged after ${its}`,
      max_iterations: `stopped at the iteration limit after ${its}`,
      time_limit: `stopped at the time limit after ${its}`,
      cancelled: `cancelled after ${its}`,
      infeasible: 'infeasible: no trajectory meets the sensing requirement',
    }[r.status] || `${r.status} after ${its}`;
    $('#job-progress-text').textContent = `complete · ${how} · ${fmtMs(r.solve_ms)} · ${fmt(r.metrics.objective_bps_hz, 4)} bps/Hz`;
  };
  const update = (rec) => {
    setState($('#job-state'), rec.state);
    $('#btn-cancel').hidden = TERMINAL.has(rec.state);
    showProgress(rec.progress, rec.state);
    if (TERMINAL.has(rec.state) && rec.state !== 'succeeded') prog.value = prog.value || 0;
    if (rec.state === 'succeeded') prog.value = maxIter;
    showOutcome(rec);
    if (rec.error) $('#job-error').textContent = `failed: ${rec.error}`;
  };
  update(record);
  const finish = (rec) => {
    update(rec);
    if (rec.result) {
      conv.splice(0, conv.length, ...rec.result.convergence.map((c) => [c.iteration, c.objective_bps_hz]));
      drawConv();
      renderResult(rec);
    }
  };
  if (TERMINAL.has(record.state)) { finish(record); $('#job-conn').textContent = 'finished'; return; }

  // Live: SSE via fetch, resumed with Last-Event-ID after a drop.
  let lastId = 0;
  let done = false;
  let frame = 0;
  let lastState = record.state;
  for (let attempt = 0; !done && !ctl.signal.aborted; attempt++) {
    const streamCtl = new AbortController();
    const onAbort = () => streamCtl.abort();
    ctl.signal.addEventListener('abort', onAbort);
    dash.dropStream = () => streamCtl.abort();
    $('#job-conn').textContent = attempt ? `reconnected (Last-Event-ID: ${lastId})` : 'live';
    try {
      await readEvents(`/v1/jobs/${id}/events`, {
        lastEventId: lastId,
        signal: streamCtl.signal,
        onEvent: (ev) => {
          if (ev.id) { lastId = Number(ev.id); dash.lastEventId = lastId; }
          dash.events++;
          const data = JSON.parse(ev.data);
          if (ev.event === 'progress') {
            if (conv.length && data.iteration <= conv[conv.length - 1][0]) conv.length = 0; // re-run from scratch
            conv.push([data.iteration, data.objective_bps_hz]);
            dash.iterations.push(data.iteration);
            showProgress(data, 'running');
            if (!frame) frame = requestAnimationFrame(() => { frame = 0; drawConv(); });
          } else if (ev.event === 'state') {
            lastState = data.state;
            setState($('#job-state'), data.state);
            $('#btn-cancel').hidden = TERMINAL.has(data.state);
          } else if (ev.event === 'done') {
            done = true;
          }
        },
      });
    } catch (err) {
      if (ctl.signal.aborted) return;
      if (err instanceof ApiError && err.status !== 0 && err.status !== 503) { $('#job-error').replaceChildren(problemNode(err)); return; }
    } finally {
      ctl.signal.removeEventListener('abort', onAbort);
    }
    if (ctl.signal.aborted) return;
    if (!done) {
      dash.reconnects++;
      $('#job-conn').textContent = `stream dropped; reconnecting with Last-Event-ID: ${lastId}…`;
      await new Promise((r) => setTimeout(r, Math.min(500 * 2 ** Math.min(attempt, 3), 4000)));
    }
  }
  if (ctl.signal.aborted) return;
  dash.dropStream = null;
  $('#job-conn').textContent = 'finished';
  try {
    finish(await api(`/v1/jobs/${id}`, { signal: ctl.signal }));
  } catch (err) {
    if (err.name !== 'AbortError') $('#job-error').replaceChildren(problemNode(err));
  }
  void lastState;
}

$('#btn-cancel').addEventListener('click', async () => {
  const id = $('#job-id').textContent;
  try {
    const rec = await api(`/v1/jobs/${id}`, { method: 'DELETE' });
    setState($('#job-state'), rec.state);
    $('#job-conn').textContent = 'cancellation requested';
  } catch (err) { showBanner(err); }
});

// ---------------------------------------------------------------- result rendering

function viridis(t) {
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  t = Math.max(0, Math.min(1, t)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(t)), f = t - i;
  const c = stops[i].map((v, k) => Math.round(v + (stops[i + 1][k] - v) * f));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

const dbToLin = (db) => 10 ** (db / 10);
const dbmToW = (dbm) => 10 ** ((dbm - 30) / 10);

/**
 * Horizontal radius of MODEL.md fact 5's sensing disc at full power with mean channel gains
 * (||h||² = N). Under a CRB requirement the SNR it asks for grows as 1/sin²θ (fact 16), so the
 * region where it is reachable is no disc: this is the disc of its smallest SNR (the target
 * broadside), which holds that region.
 */
function sensingRadius(sc) {
  const ref = dbToLin(sc.channel.ref_path_loss_db);
  const refl = dbToLin(sc.sensing.reflection_gain_db);
  const kind = requirementOf(sc.sensing);
  if (!kind) return Infinity; // a validated scenario always states one; a stored oddity draws no disc
  const need = requiredSnr(kind, sc.sensing[kind], sc.sensing, sc.uav);
  if (!(need > 0) || !Number.isFinite(need)) return Infinity;
  // With the sensing stream a CRB limit reaches farther: the most angle information per watt is
  // max(Q_r·Nt, Nr·Q_t) instead of Q_r·Nt (MODEL.md fact 17, src/model/system.rs `sensing_reach_factor`).
  const delta = sc.uav.antenna_spacing_wavelengths;
  const reach = kind === 'max_angle_crb_deg' && sc.uav.sensing_stream
    ? Math.max(1, (sc.uav.rx_antennas * angleCurvature(sc.uav.tx_antennas, delta)) / (sc.uav.tx_antennas * angleCurvature(sc.uav.rx_antennas, delta)))
    : 1;
  const Y = ((refl * ref * ref * sc.uav.rx_antennas * sc.uav.tx_antennas * reach * dbmToW(sc.uav.tx_power_dbm)) / (dbmToW(sc.sensing.noise_dbm) * need)) ** (1 / sc.sensing.path_loss_exponent);
  const h2 = sc.uav.altitude_m ** 2;
  return Y > h2 ? Math.sqrt(Y - h2) : 0;
}

function nodeAt(node, s) {
  if (!node) return null;
  if (Array.isArray(node.track_m) && node.track_m.length) return node.track_m[Math.min(s, node.track_m.length - 1)];
  return node.position_m || null;
}

function devicesOf(sc) {
  if (Array.isArray(sc.devices)) return sc.devices;
  return sc.device ? [sc.device] : [];
}

const EAVESDROPPER_COLOR = '#882255'; // in no palette slot: never a device's or the target's colour

/**
 * The listeners a robust result holds against (MODEL.md §9), by Eve index: 0 is the target,
 * j + 1 is eavesdroppers[j]; `radius_m` is its uncertainty disc (0: a point).
 */
function evesOf(sc) {
  const eves = [{ eve: 0, node: sc.target, radius_m: sc.target.uncertainty_m || 0, color: '#D55E00', label: 'target/Eve' }];
  (sc.eavesdroppers || []).forEach((n, j) => eves.push({ eve: j + 1, node: n, radius_m: n.uncertainty_m || 0, color: EAVESDROPPER_COLOR, label: `eavesdropper ${j + 1}` }));
  return eves;
}

let current = null; // {record, slot}

function renderResult(rec) {
  const r = rec.result;
  const sc = rec.scenario;
  current = { rec, slot: 0 };
  $('#job-result').hidden = false;
  const S = r.trajectory_m.length;
  // The sensing rate's floor on the rate chart: Γ, or the rate an SNR requirement amounts to
  // (log2(1 + SNR)); a CRB's floor moves with sin²θ (MODEL.md fact 16): no line, its own view.
  const snr = sc.sensing.min_snr_db;
  const gamma = Number.isFinite(sc.sensing.min_rate_bps_hz) ? { y: sc.sensing.min_rate_bps_hz, label: `Γ = ${sc.sensing.min_rate_bps_hz} bps/Hz` }
    : Number.isFinite(snr) ? { y: Math.log2(1 + dbToLin(snr)), label: `Γ = log2(1 + SNR) = ${fmt(Math.log2(1 + dbToLin(snr)), 3)} bps/Hz (SNR ${snr} dB)` } : null;
  const worst = r.robust ? ' (worst case)' : '';
  const items = [
    ['status', r.status], ['algorithm', `${r.algorithm}${r.algorithm === 'ao' ? ` (${r.beamforming})` : ''}${hasStream(r) ? ' · with sensing stream' : ''}`],
    [`${Array.isArray(r.schedule) ? 'sum of device rates' : 'avg secrecy rate'}${worst}`, `${fmt(r.metrics.avg_secrecy_rate_bps_hz, 4)} bps/Hz`],
    [`min sensing rate${worst}`, `${fmt(r.metrics.min_sensing_rate_bps_hz, 3)} bps/Hz`],
    [Array.isArray(r.schedule) ? 'upper bound (fact 8)' : 'hover upper bound', r.upper_bound_bps_hz !== undefined ? `${fmt(r.upper_bound_bps_hz, 4)} bps/Hz` : 'not computed'],
    ['gap to bound', r.gap_bps_hz !== undefined ? `${fmt(r.gap_bps_hz, 4)} bps/Hz` : '–'],
    ['iterations', String(r.iterations)], ['solve time', fmtMs(r.solve_ms)],
  ];
  // MODEL.md fact 12: how far the slots are from the physical limit, on average.
  const capacity = capacityOf(r);
  if (capacity) {
    const sec = r.metrics.per_slot.secrecy_rate_bps_hz;
    const gap = capacity.reduce((sum, c, s) => sum + (c - sec[s]), 0) / capacity.length;
    items.splice(items.findIndex(([k]) => k === 'gap to bound') + 1, 0, ['gap to capacity', `${fmt(gap, 4)} bps/Hz`]);
  }
  if (hasStream(r)) items.splice(items.findIndex(([k]) => k === 'gap to capacity') + 1 || items.length, 0, ['sensing stream power', streamSummary(r)]);
  // Several devices: the objective (max–min or weighted sum) differs from the summed rate.
  if (Array.isArray(r.schedule)) items.splice(2, 0, [`objective (${r.objective || 'max_min'})`, `${fmt(r.metrics.objective_bps_hz, 4)} bps/Hz`]);
  if (r.robust) robustItems(r, items);
  // MODEL.md §11: under a CRB requirement, the largest root CRB over the slots beside its limit.
  const limit = sc.sensing.max_angle_crb_deg;
  if (limit !== undefined) {
    const worstCrb = Math.max(...crbSeries(r).flatMap((c) => c.values).filter(Number.isFinite));
    items.splice(items.findLastIndex(([k]) => k.startsWith('min sensing rate')) + 1, 0, [`max root CRB of θ${worst}`, `${fmt(worstCrb, 4)}° (limit ${limit}°)`]);
  }
  const sum = $('#result-summary');
  sum.replaceChildren(...items.map(([k, v]) => {
    const d = document.createElement('div');
    if (SUMMARY_HINTS[k]) d.title = SUMMARY_HINTS[k];
    const a = document.createElement('span'); a.className = 'k'; a.textContent = k;
    const b = document.createElement('span'); b.className = 'v'; b.textContent = v; b.dataset.key = k;
    d.append(a, b);
    return d;
  }));
  if (r.infeasibility) {
    const d = document.createElement('div');
    d.className = 'errors';
    d.textContent = `infeasible: ${r.infeasibility.reason} (slots ${r.infeasibility.slots.join(', ')})`;
    sum.append(d);
  }
  const slider = $('#slot-slider');
  slider.max = String(S);
  slider.value = '1';
  renderMap();
  renderRates(gamma);
  renderCrb();
  renderPower();
  renderSchedule();
  selectSlot(0);
  $('#dl-traj-svg').href = `/v1/jobs/${rec.id}/plots/trajectory.svg`;
  $('#dl-traj-svg').hidden = Boolean(getKey()); // a plain link cannot send the bearer key
}

const SUMMARY_HINTS = {
  'max root CRB of θ': 'the largest over the slots of the root Cramér–Rao bound of the target\'s angle (metrics.per_slot.angle_crb_deg, MODEL.md §11), beside sensing.max_angle_crb_deg',
  'gap to capacity': 'mean over the slots of the secrecy capacity (MODEL.md fact 12) minus the secrecy rate: 0 means every slot is at the physical limit',
  'sensing stream power': 'tr R of the dedicated sensing stream (MODEL.md §10): in how many slots it is on, and its mean power there',
};
const STREAM_COLOR = PALETTE[6];
const CAPACITY_DASH = '7 3 2 3';
/** Per-device series are drawn up to this many devices; beyond, the slot-level ones only. */
const DEVICE_SERIES_MAX = 4;

/** MODEL.md §10: the result carries a dedicated sensing stream (`sensing_streams`). */
function hasStream(r) {
  return Array.isArray(r.sensing_streams);
}

/**
 * Per slot, the secrecy capacity (MODEL.md fact 12) that bounds the slot's reported secrecy:
 * `metrics.per_slot.secrecy_capacity_bps_hz` with one device; with several, the capacity at the
 * schedule, `Σ_k a[k,s]·C_k[s]` (each device's from `per_device[k].per_slot`), which bounds
 * `Σ_k a[k,s]·R[k,s]`. `null` for a result stored before capacities were reported.
 */
function capacityOf(r) {
  const c = r.metrics.per_slot.secrecy_capacity_bps_hz;
  if (Array.isArray(c)) return c;
  const per = r.metrics.per_device;
  if (!Array.isArray(r.schedule) || !Array.isArray(per) || !per.every((d) => Array.isArray(d.per_slot.secrecy_capacity_bps_hz))) return null;
  return r.schedule.map((row, s) => row.reduce((sum, a, k) => sum + a * per[k].per_slot.secrecy_capacity_bps_hz[s], 0));
}

/** The stream's power, dBm, per slot (one device) or per device and slot (several); null: off. */
function streamPowers(r) {
  const per = r.metrics.per_device;
  if (Array.isArray(r.schedule) && Array.isArray(per)) return per.map((d) => d.per_slot.sensing_stream_power_dbm || []);
  return [r.metrics.per_slot.sensing_stream_power_dbm || []];
}

const dbmOfW = (w) => 10 * Math.log10(w) + 30;

function streamSummary(r) {
  const all = streamPowers(r).flat();
  const on = all.filter((v) => Number.isFinite(v));
  const where = Array.isArray(r.schedule) ? 'sub-slots' : 'slots';
  if (!on.length) return `off in every ${where.slice(0, -1)} (R = 0)`;
  const meanW = on.reduce((sum, v) => sum + dbmToW(v), 0) / on.length;
  return `${on.length} of ${all.length} ${where} · mean ${fmt(dbmOfW(meanW), 2)} dBm`;
}

/**
 * Adds a robust result's entries to the summary (MODEL.md §9): its metrics are the worst case
 * over every disc and eavesdropper; `metrics.nominal` is the same design judged at the
 * estimates alone, shown after each worst-case entry.
 */
function robustItems(r, items) {
  const rob = r.metrics, nom = r.metrics.nominal || {};
  const cost = nom.objective_bps_hz - rob.objective_bps_hz;
  items.splice(2, 0,
    ['robust objective (worst case)', `${fmt(rob.objective_bps_hz, 4)} bps/Hz`],
    ['nominal objective (at the estimates)', `${fmt(nom.objective_bps_hz, 4)} bps/Hz`],
    ['cost of robustness', Number.isFinite(cost) ? `${fmt(cost, 4)} bps/Hz` : '–']);
  const avg = `${fmt(nom.avg_secrecy_rate_bps_hz, 4)} bps/Hz`;
  const nominalOf = { 'avg secrecy rate (worst case)': avg, 'sum of device rates (worst case)': avg, 'min sensing rate (worst case)': `${fmt(nom.min_sensing_rate_bps_hz, 3)} bps/Hz` };
  for (const [key, value] of Object.entries(nominalOf)) {
    const i = items.findIndex(([k]) => k === key);
    if (i >= 0) items.splice(i + 1, 0, [key.replace('(worst case)', '(nominal)'), value]);
  }
  items.push(
    ['target uncertainty', `${fmt(r.robust.target_uncertainty_m, 2)} m`],
    ['eavesdroppers', String(r.robust.eavesdroppers)],
    ['exchange points', String(r.robust.exchange_points)]);
}

function renderMap() {
  const { rec } = current;
  const r = rec.result, sc = rec.scenario;
  const S = r.trajectory_m.length;
  const devs = devicesOf(sc);
  const radius = sensingRadius(sc);
  const tgt = nodeAt(sc.target, 0);
  const pts = [...r.trajectory_m, sc.uav.start_m, sc.uav.end_m];
  devs.forEach((d) => { for (let s = 0; s < S; s++) { const p = nodeAt(d, s); if (p) pts.push(p); if (!d.track_m) break; } });
  if (sc.target.track_m) pts.push(...sc.target.track_m); else if (tgt) pts.push(tgt);
  const eves = r.robust ? evesOf(sc) : [];
  for (const e of eves) { // every disc whole: its centre's every slot, widened by the radius
    const centres = e.node.track_m || [e.node.position_m];
    for (const c of centres) for (const [dx, dy] of [[-1, -1], [1, 1]]) pts.push([c[0] + dx * e.radius_m, c[1] + dy * e.radius_m]);
  }
  let [x0, x1] = extent(pts.map((p) => p[0]), { pad: 0.08 });
  let [y0, y1] = extent(pts.map((p) => p[1]), { pad: 0.08 });
  const span = Math.max(x1 - x0, y1 - y0);
  if (tgt && radius < span * 1.5) { // show the whole disc when it is not much larger than the scene
    x0 = Math.min(x0, tgt[0] - radius); x1 = Math.max(x1, tgt[0] + radius);
    y0 = Math.min(y0, tgt[1] - radius); y1 = Math.max(y1, tgt[1] + radius);
  }
  const box = $('#chart-map');
  box._redraw = () => { renderMap(); if (current) selectSlot(current.slot); };
  const W = Math.max(300, Math.round(box.clientWidth || 560)), H = Math.round(Math.min(W * 0.95, 560));
  const m = { l: 56, r: 16, t: r.robust ? 88 : 50, b: 48 }; // robust: two more legend lines
  const pw = W - m.l - m.r, ph = H - m.t - m.b;
  const k = Math.min(pw / (x1 - x0), ph / (y1 - y0)); // equal aspect
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const sx = (x) => m.l + pw / 2 + (x - cx) * k;
  const sy = (y) => m.t + ph / 2 - (y - cy) * k;
  const svg = el('svg', { viewBox: `0 0 ${W} ${H}`, role: 'img', 'aria-label': 'trajectory map', id: 'map-svg' });
  const grid = el('g', { class: 'grid' });
  const axes = el('g', { 'font-size': 12 });
  const vx0 = cx - pw / 2 / k, vx1 = cx + pw / 2 / k, vy0 = cy - ph / 2 / k, vy1 = cy + ph / 2 / k;
  const xt = ticks(vx0, vx1, 6), yt = ticks(vy0, vy1, 6);
  for (const v of xt.values) {
    grid.append(el('line', { x1: sx(v), x2: sx(v), y1: m.t, y2: m.t + ph }));
    axes.append(el('text', { x: sx(v), y: m.t + ph + 17, 'text-anchor': 'middle' }, xt.fmt(v)));
  }
  for (const v of yt.values) {
    grid.append(el('line', { x1: m.l, x2: m.l + pw, y1: sy(v), y2: sy(v) }));
    axes.append(el('text', { x: m.l - 6, y: sy(v) + 4, 'text-anchor': 'end' }, yt.fmt(v)));
  }
  axes.append(el('rect', { x: m.l, y: m.t, width: pw, height: ph, fill: 'none', stroke: '#8a94a3' }));
  axes.append(el('text', { class: 'axis-title', x: m.l + pw / 2, y: H - 8, 'text-anchor': 'middle', 'font-size': 13 }, 'x (m)'));
  axes.append(el('text', { class: 'axis-title', transform: `translate(15 ${m.t + ph / 2}) rotate(-90)`, 'text-anchor': 'middle', 'font-size': 13 }, 'y (m)'));
  svg.append(grid, axes);
  const clip = el('clipPath', { id: 'map-clip' });
  clip.append(el('rect', { x: m.l, y: m.t, width: pw, height: ph }));
  svg.append(clip);
  const g = el('g', { 'clip-path': 'url(#map-clip)' });
  if (tgt && Number.isFinite(radius) && radius > 0) {
    g.append(el('circle', { cx: sx(tgt[0]), cy: sy(tgt[1]), r: radius * k, fill: '#D55E00', 'fill-opacity': 0.07, stroke: '#D55E00', 'stroke-dasharray': '5 4', class: 'sensing-disc' }));
  }
  // The path: start, every slot, end (the last leg to the end marker is drawn too).
  const path = [sc.uav.start_m, ...r.trajectory_m, sc.uav.end_m];
  g.append(el('polyline', { points: path.map((p) => `${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join(' '), fill: 'none', stroke: '#8a94a3', 'stroke-width': 1.5 }));
  const sec = r.metrics.per_slot.secrecy_rate_bps_hz;
  const [s0, s1] = extent(sec, { pad: 0 });
  const dots = el('g', { class: 'traj-points' });
  r.trajectory_m.forEach((p, i) => {
    const c = el('circle', { cx: sx(p[0]), cy: sy(p[1]), r: 4.2, fill: viridis((sec[i] - s0) / (s1 - s0 || 1)), stroke: '#fff', 'stroke-width': 0.8, 'data-slot': i + 1 });
    c.append(el('title', {}, `slot ${i + 1}: (${fmt(p[0], 1)}, ${fmt(p[1], 1)}) m, secrecy ${fmt(sec[i], 3)} bps/Hz`));
    dots.append(c);
  });
  g.append(dots);
  const mark = (p, shape, color, label) => {
    if (!p) return;
    const x = sx(p[0]), y = sy(p[1]);
    if (shape === 'square') g.append(el('rect', { x: x - 6, y: y - 6, width: 12, height: 12, fill: color }));
    else if (shape === 'diamond') g.append(el('path', { d: `M${x},${y - 8}L${x + 8},${y}L${x},${y + 8}L${x - 8},${y}Z`, fill: color }));
    else if (shape === 'triangle') g.append(el('path', { d: `M${x},${y - 8}L${x + 7},${y + 6}L${x - 7},${y + 6}Z`, fill: color }));
    else if (shape === 'cross') g.append(el('path', { d: `M${x - 6},${y - 6}L${x + 6},${y + 6}M${x - 6},${y + 6}L${x + 6},${y - 6}`, stroke: color, 'stroke-width': 3, class: 'eavesdropper' }));
    else g.append(el('circle', { cx: x, cy: y, r: 6, fill: 'none', stroke: color, 'stroke-width': 3 }));
    const right = x > m.l + pw - 80;
    g.append(el('text', { x: right ? x - 9 : x + 9, y: y - 9, 'font-size': 12, fill: color, 'font-weight': 600, 'text-anchor': right ? 'end' : 'start' }, label));
  };
  mark(sc.uav.start_m, 'ring', '#1b2430', 'start');
  mark(sc.uav.end_m, 'square', '#1b2430', 'end');
  devs.forEach((d, i) => {
    if (d.track_m) g.append(el('polyline', { points: d.track_m.map((p) => `${sx(p[0])},${sy(p[1])}`).join(' '), fill: 'none', stroke: devs.length > 1 ? deviceColor(i) : PALETTE[2], 'stroke-dasharray': '2 3' }));
    mark(nodeAt(d, 0), 'triangle', devs.length > 1 ? deviceColor(i) : PALETTE[2], devs.length > 1 ? `device ${i + 1}` : 'device');
  });
  if (sc.target.track_m) g.append(el('polyline', { points: sc.target.track_m.map((p) => `${sx(p[0])},${sy(p[1])}`).join(' '), fill: 'none', stroke: '#D55E00', 'stroke-dasharray': '2 3' }));
  mark(tgt, 'diamond', '#D55E00', 'target/Eve');
  // Robust: each listener's uncertainty disc (moved by selectSlot where the node has a track),
  // the eavesdroppers as crosses, and the worst point of the slot under the slider.
  const discs = [];
  for (const e of eves) {
    if (e.eve > 0) {
      if (e.node.track_m) g.append(el('polyline', { points: e.node.track_m.map((p) => `${sx(p[0])},${sy(p[1])}`).join(' '), fill: 'none', stroke: e.color, 'stroke-dasharray': '2 3' }));
      mark(nodeAt(e.node, 0), 'cross', e.color, e.label);
    }
    if (e.radius_m > 0) {
      const c = nodeAt(e.node, 0);
      const disc = el('circle', { cx: sx(c[0]), cy: sy(c[1]), r: e.radius_m * k, fill: e.color, 'fill-opacity': 0.16, stroke: e.color, 'stroke-width': 1.5, class: 'uncertainty-disc', 'data-eve': e.eve });
      disc.append(el('title', {}, `${e.label}: uncertainty disc, r = ${fmt(e.radius_m, 2)} m`));
      g.append(disc);
      discs.push({ disc, node: e.node });
    }
  }
  const marker = el('circle', { id: 'slot-marker', r: 9, fill: 'none', stroke: '#CC0000', 'stroke-width': 2.5 });
  g.append(marker);
  if (r.robust) {
    const worst = el('g', { id: 'worst-eve' });
    worst.append(el('line', { class: 'worst-ray', stroke: '#CC0000', 'stroke-width': 1.2, 'stroke-dasharray': '4 3' }));
    worst.append(el('circle', { class: 'worst-point', r: 4.5, fill: '#CC0000', stroke: '#fff', 'stroke-width': 1.2 }));
    worst.append(el('title'));
    g.append(worst);
  }
  svg.append(g);
  // Legend + colour bar above the plot.
  const lg = el('g', { 'font-size': 12 });
  const gradId = 'sec-grad';
  const grad = el('linearGradient', { id: gradId });
  for (let i = 0; i <= 4; i++) grad.append(el('stop', { offset: `${i * 25}%`, 'stop-color': viridis(i / 4) }));
  const defs = el('defs');
  defs.append(grad);
  svg.append(defs);
  lg.append(el('text', { x: m.l, y: 16 }, 'secrecy rate per slot (bps/Hz):'));
  lg.append(el('text', { x: m.l + 236, y: 16, 'text-anchor': 'end' }, fmt(s0, 2)));
  lg.append(el('rect', { x: m.l + 240, y: 6, width: 110, height: 12, fill: `url(#${gradId})` }));
  lg.append(el('text', { x: m.l + 354, y: 16 }, fmt(s1, 2)));
  lg.append(el('circle', { cx: m.l + 6, cy: 32, r: 6, fill: '#D55E00', 'fill-opacity': 0.15, stroke: '#D55E00', 'stroke-dasharray': '3 2' }));
  const crbDisc = sc.sensing.max_angle_crb_deg !== undefined;
  lg.append(el('text', { x: m.l + 16, y: 36 }, !Number.isFinite(radius) ? 'no sensing demand'
    : crbDisc ? `the angle CRB is reachable only inside (target broadside, full power${sc.uav.sensing_stream ? ', with the stream' : ''}), r = ${fmt(radius, 0)} m`
      : `sensing-reachable disc around the target (full power), r = ${fmt(radius, 0)} m`));
  if (r.robust) {
    const n = eves.length - 1;
    lg.append(el('circle', { cx: m.l + 6, cy: 52, r: 6, fill: '#D55E00', 'fill-opacity': 0.16, stroke: '#D55E00', 'stroke-width': 1.5 }));
    lg.append(el('text', { x: m.l + 16, y: 56 }, `uncertainty disc of the target (r = ${fmt(eves[0].radius_m, 2)} m)${n ? ` and of each eavesdropper (✕, ${n})` : ''}`));
    lg.append(el('circle', { cx: m.l + 6, cy: 72, r: 4.5, fill: '#CC0000', stroke: '#fff', 'stroke-width': 1.2 }));
    lg.append(el('text', { x: m.l + 16, y: 76 }, 'worst point of the slot: where the highest Eve rate is heard'));
  }
  svg.append(lg);
  current.map = { sx, sy, discs };
  $('#chart-map').replaceChildren(svg);
}

function renderRates(gamma) {
  const r = current.rec.result;
  const ps = r.metrics.per_slot;
  const worst = r.robust ? ' (worst)' : ''; // short: the legend's columns are 175 px
  const series = [
    ['secrecy', ps.secrecy_rate_bps_hz, PALETTE[0]], ['device', ps.device_rate_bps_hz, PALETTE[2]],
    ['Eve', ps.eve_rate_bps_hz, PALETTE[1]], ['sensing', ps.sensing_rate_bps_hz, PALETTE[3]],
  ].filter(([, v]) => Array.isArray(v)).map(([name, v, color]) => ({ name: `${name} rate${name === 'device' ? '' : worst}`, color, points: v.map((y, i) => [i + 1, y]) }));
  // A robust design judged at the estimates alone (dashed), and the slots' SDR bounds (dotted).
  const nps = r.robust ? r.metrics.nominal?.per_slot : null;
  if (nps) {
    for (const [name, v, color] of [['secrecy', nps.secrecy_rate_bps_hz, PALETTE[0]], ['Eve', nps.eve_rate_bps_hz, PALETTE[1]]]) {
      if (Array.isArray(v)) series.push({ name: `${name} rate (nominal)`, color, dash: '6 3', points: v.map((y, i) => [i + 1, y]) });
    }
  }
  if ((r.robust || hasStream(r)) && Array.isArray(r.beam_bounds_bps_hz) && r.beam_bounds_bps_hz.every((b) => b === null || typeof b === 'number')) {
    const pts = r.beam_bounds_bps_hz.map((y, i) => [i + 1, y]).filter(([, y]) => Number.isFinite(y));
    if (pts.length) series.push({ name: r.robust ? 'slot bound (SDR)' : 'slot bound (fact 13/14)', color: '#444', dash: '2 3', width: 1.5, points: pts, cls: 'slot-bound' });
  }
  // MODEL.md fact 12: the secrecy capacity of each slot, the most any transmission keeps secret.
  const capacity = capacityOf(r);
  const several = Array.isArray(r.schedule);
  const caption = [];
  if (capacity) {
    series.push({ name: several ? 'scheduled capacity' : 'secrecy capacity', color: '#000000', dash: CAPACITY_DASH, width: 1.6, points: capacity.map((y, i) => [i + 1, y]), cls: 'capacity' });
    const gap = capacity.reduce((sum, c, s) => sum + (c - ps.secrecy_rate_bps_hz[s]), 0) / capacity.length;
    caption.push(`Dash-dot: the secrecy capacity of each slot (MODEL.md fact 12), the most any transmission keeps secret there; mean gap to it ${fmt(gap, 4)} bps/Hz.`);
  }
  const per = r.metrics.per_device;
  if (several && Array.isArray(per) && capacity) {
    if (per.length <= DEVICE_SERIES_MAX) {
      per.forEach((d, k) => {
        const dps = d.per_slot;
        // R[k,s] during device k's sub-slot (per_slot.secrecy_rate_bps_hz is a[k,s]·R[k,s]).
        // Drawn where the device is served (a[k,s] > 1e-3), as in the beam pattern.
        const during = dps.device_rate_bps_hz.map((v, s) => (r.schedule[s][k] > 1e-3 ? Math.max(0, v - dps.eve_rate_bps_hz[s]) : null));
        series.push({ name: `device ${k + 1} secrecy`, color: deviceColor(k), width: 1.3, points: during.map((y, i) => [i + 1, y]), cls: 'device-secrecy' });
        series.push({ name: `device ${k + 1} capacity`, color: deviceColor(k), dash: CAPACITY_DASH, width: 1.3, points: dps.secrecy_capacity_bps_hz.map((y, i) => [i + 1, y]), cls: 'capacity device-capacity' });
      });
      caption.push('Device k: its secrecy during its sub-slot where it is served, beside its capacity; the scheduled capacity Σₖ a[k,s]·Cₖ[s] bounds the slot\'s secrecy rate.');
    } else {
      caption.push(`The scheduled capacity Σₖ a[k,s]·Cₖ[s] bounds the slot's secrecy rate (per-device curves for up to ${DEVICE_SERIES_MAX} devices).`);
    }
  }
  current.ratesCaption = caption.join(' ');
  current.ratesOpts = {
    series, xLabel: `slot (index; ${current.rec.scenario.time.slot_duration_s} s each)`, yLabel: 'rate (bps/Hz)', integerX: true, height: 300,
    xDomain: [1, Math.max(2, ps.secrecy_rate_bps_hz.length)],
    hlines: gamma ? [{ ...gamma, color: '#444', cls: 'gamma' }] : [],
    title: 'per-slot rates and secrecy capacity',
  };
}

/**
 * MODEL.md §11: the root CRB of the target's angle θ per slot (degrees; null where the echo
 * carries no angle information): `metrics.per_slot.angle_crb_deg` with one device; with several,
 * each device's sub-slot's (`per_device[k].per_slot`) where it is served (a[k,s] > 1e-3, as in
 * the rate chart), or for more than DEVICE_SERIES_MAX devices the slot's largest sub-slot's.
 * `blind`: how many slots are gaps for lack of angle information (an idle sub-slot's gap is not
 * counted). `[]` for a result stored before §11 (no angle_crb_deg).
 */
function crbSeries(r) {
  const per = r.metrics.per_device;
  const clean = (v) => (Number.isFinite(v) ? v : null);
  if (Array.isArray(r.schedule) && Array.isArray(per)) {
    if (!per.every((d) => Array.isArray(d.per_slot.angle_crb_deg))) return [];
    if (per.length <= DEVICE_SERIES_MAX) {
      return per.map((d, k) => {
        const served = (s) => r.schedule[s][k] > 1e-3;
        const v = d.per_slot.angle_crb_deg;
        return { name: `device ${k + 1} sub-slot`, color: deviceColor(k), values: v.map((c, s) => (served(s) ? clean(c) : null)), blind: v.filter((c, s) => served(s) && !Number.isFinite(c)).length };
      });
    }
    const big = r.schedule.map((row) => row.indexOf(Math.max(...row)));
    const values = big.map((k, s) => clean(per[k].per_slot.angle_crb_deg[s]));
    return [{ name: 'root CRB (largest sub-slot)', color: PALETTE[3], values, blind: values.filter((c) => c === null).length }];
  }
  const v = r.metrics.per_slot.angle_crb_deg;
  if (!Array.isArray(v)) return [];
  const values = v.map(clean);
  return [{ name: `root CRB of θ${r.robust ? ' (worst over the disc)' : ''}`, color: PALETTE[3], values, blind: values.filter((c) => c === null).length }];
}

/**
 * The per-slot chart's CRB view (#rates-view "crb"): the root CRB per slot on its own axis in
 * degrees, gaps at nulls, and the limit `sensing.max_angle_crb_deg` as a dashed line when the
 * scenario sets one.
 */
function renderCrb() {
  const { rec } = current;
  const r = rec.result, sc = rec.scenario;
  const S = r.trajectory_m.length;
  const curves = crbSeries(r);
  const limit = sc.sensing.max_angle_crb_deg;
  const series = curves.map((c) => ({ name: c.name, color: c.color, markers: S <= 60, width: 1.8, points: c.values.map((y, i) => [i + 1, y]), cls: 'angle-crb' }));
  // From 0°: a design held at its limit has a flat CRB, which an axis fitted to the data would
  // blow up to its rounding; from 0 the chart reads how far below the limit each slot is.
  const top = Math.max(...curves.flatMap((c) => c.values).filter(Number.isFinite), Number.isFinite(limit) ? limit : -Infinity);
  current.crbOpts = {
    series, xLabel: `slot (index; ${sc.time.slot_duration_s} s each)`, yLabel: 'root CRB of θ (°)', integerX: true, height: 300,
    xDomain: [1, Math.max(2, S)], yDomain: top > 0 && Number.isFinite(top) ? [0, top * 1.1] : undefined,
    hlines: Number.isFinite(limit) ? [{ y: limit, label: `limit ${limit}° (max_angle_crb_deg)`, color: '#1b2430', cls: 'crb-limit', top: true }] : [],
    title: 'per-slot root CRB of the target angle θ',
    noData: curves.length ? 'no slot carries angle information' : 'this result has no angle_crb_deg (stored before MODEL.md §11)',
  };
  const all = curves.flatMap((c) => c.values);
  const parts = [`Root Cramér–Rao bound of the target's angle θ from the array axis (MODEL.md §11), L = ${sc.sensing.snapshots ?? 256} snapshots per slot${r.robust ? ', the worst over the target\'s disc' : ''}.`];
  if (Array.isArray(r.schedule)) parts.push('Device k: the CRB of its sub-slot\'s beam, where it is served.');
  if (curves.some((c) => c.blind)) parts.push('A gap is a slot whose echo carries no angle information.');
  if (Number.isFinite(limit)) {
    // The server holds the limit to 1e-6 (MODEL.md §11's check); beyond that a slot misses it.
    const over = all.filter((v) => v !== null && v > limit * (1 + 1e-6)).length;
    parts.push(`Dashed: the limit ${limit}°; ${over ? `${over} slot${over > 1 ? 's' : ''} above it` : 'every slot within it'}.`);
  } else {
    parts.push('The scenario sets no CRB limit (its sensing requirement is a rate or an SNR).');
  }
  current.crbCaption = parts.join(' ');
}

/** The per-slot chart in the view the select names: rates (the default) or the angle CRB. */
function drawSlotChart(vlines) {
  const crb = $('#rates-view').value === 'crb';
  const box = $('#chart-rates');
  lineChart(box, { ...(crb ? current.crbOpts : current.ratesOpts), vlines });
  box.dataset.view = crb ? 'crb' : 'rates';
  $('#rates-title').textContent = crb ? 'Per-slot angle CRB' : 'Per-slot rates';
  $('#rates-caption').textContent = crb ? current.crbCaption : current.ratesCaption;
}
$('#rates-view').addEventListener('change', () => { if (current) drawSlotChart([{ x: current.slot + 1, label: `slot ${current.slot + 1}`, color: '#CC0000' }]); });

/**
 * MODEL.md §10: the sensing stream's power tr R per slot (gaps where R = 0) beside the total
 * ‖w‖² + tr R; with several devices each sub-slot's (per device, up to DEVICE_SERIES_MAX).
 */
function renderPower() {
  const r = current.rec.result;
  const card = $('#power-card');
  current.powerOpts = null;
  card.hidden = !hasStream(r);
  if (card.hidden) return;
  const sc = current.rec.scenario;
  const pts = (v) => (v || []).map((y, i) => [i + 1, Number.isFinite(y) ? y : null]);
  const series = [];
  const per = r.metrics.per_device;
  const S = r.trajectory_m.length;
  if (Array.isArray(r.schedule) && Array.isArray(per)) {
    if (per.length <= DEVICE_SERIES_MAX) {
      per.forEach((d, k) => {
        series.push({ name: `device ${k + 1} stream`, color: deviceColor(k), markers: S <= 60, points: pts(d.per_slot.sensing_stream_power_dbm), cls: 'stream-power' });
        series.push({ name: `device ${k + 1} total`, color: deviceColor(k), dash: '6 3', width: 1.3, points: pts(d.per_slot.tx_power_dbm), cls: 'total-power' });
      });
    } else { // each slot's largest sub-slot
      const big = r.schedule.map((row) => row.indexOf(Math.max(...row)));
      series.push({ name: 'stream (largest sub-slot)', color: STREAM_COLOR, markers: S <= 60, points: pts(big.map((k, s) => per[k].per_slot.sensing_stream_power_dbm?.[s])), cls: 'stream-power' });
      series.push({ name: 'total (largest sub-slot)', color: PALETTE[0], points: pts(big.map((k, s) => per[k].per_slot.tx_power_dbm?.[s])), cls: 'total-power' });
    }
  } else {
    const ps = r.metrics.per_slot;
    series.push({ name: 'total ‖w‖² + tr R', color: PALETTE[0], points: pts(ps.tx_power_dbm), cls: 'total-power' });
    series.push({ name: 'sensing stream tr R', color: STREAM_COLOR, markers: S <= 60, points: pts(ps.sensing_stream_power_dbm), cls: 'stream-power' });
  }
  const budget = sc.uav.tx_power_dbm;
  current.powerOpts = {
    series, xLabel: `slot (index; ${sc.time.slot_duration_s} s each)`, yLabel: 'power (dBm)', integerX: true, height: 240,
    xDomain: [1, Math.max(2, S)],
    hlines: Number.isFinite(budget) ? [{ y: budget, label: `budget P = ${budget} dBm`, color: '#444' }] : [],
    title: 'per-slot transmit power: total and sensing stream', noData: 'no power reported',
  };
  const gaps = streamPowers(r).flat().some((v) => !Number.isFinite(v));
  $('#power-caption').textContent = `Sensing stream: ${streamSummary(r)}${gaps ? '; a gap is a slot where R = 0 (the information beam alone senses)' : ''}. `
    + 'The stream carries no data; the total stays within the budget P.';
}

function renderSchedule() {
  const r = current.rec.result;
  const box = $('#schedule');
  if (!Array.isArray(r.schedule)) { box.hidden = true; return; }
  box.hidden = false;
  const K = r.schedule[0]?.length || 0;
  const series = Array.from({ length: K }, (_, k) => ({
    name: `device ${k + 1}`, color: deviceColor(k), markers: true,
    points: r.schedule.map((row, s) => [s + 1, row[k]]),
  }));
  lineChart(box, { series, xLabel: 'slot (index)', yLabel: 'time fraction a[k,s] (–)', integerX: true, yDomain: [0, 1.05], height: 200, title: 'schedule per slot' });
}

/** The colour of device k, the same on the map, in the schedule and in the beam pattern (never Eve's). */
function deviceColor(k) {
  return PALETTE[2 + (k % (PALETTE.length - 2))];
}

/**
 * The transmit beams of slot s: one, or with several devices (`kind: "devices"`) one per
 * device's sub-slot with its share a[k,s]; a device with no share in the slot has no beam.
 */
function beamsOf(r, s) {
  if (r.kind === 'devices' || (r.kind === undefined && Array.isArray(r.transmit_beamformers[s][0]?.[0]))) {
    return r.transmit_beamformers[s].map((w, k) => ({ w, k, share: r.schedule[s][k] })).filter((b) => b.share > 1e-3);
  }
  return [{ w: r.transmit_beamformers[s], k: 0, share: 1 }];
}

function selectSlot(s) {
  const { rec } = current;
  const r = rec.result, sc = rec.scenario;
  current.slot = s;
  $('#slot-value').textContent = String(s + 1);
  const q = r.trajectory_m[s];
  const mk = $('#slot-marker');
  if (mk) { mk.setAttribute('cx', current.map.sx(q[0])); mk.setAttribute('cy', current.map.sy(q[1])); }
  const ps = r.metrics.per_slot;
  const capacity = capacityOf(r);
  const stream = hasStream(r) && !Array.isArray(r.schedule) ? ps.sensing_stream_power_dbm?.[s] : undefined;
  $('#slot-info').textContent = `slot ${s + 1}: q = (${fmt(q[0], 2)}, ${fmt(q[1], 2)}) m · secrecy ${fmt(ps.secrecy_rate_bps_hz[s], 3)}`
    + (capacity ? ` (capacity ${fmt(capacity[s], 3)})` : '')
    + ` · sensing ${fmt(ps.sensing_rate_bps_hz[s], 3)} bps/Hz${ps.tx_power_dbm ? ` · ${fmt(ps.tx_power_dbm[s], 2)} dBm` : ''}`
    + (stream !== undefined ? ` · stream ${Number.isFinite(stream) ? `${fmt(stream, 2)} dBm` : 'off (R = 0)'}` : '')
    + (Array.isArray(ps.angle_crb_deg) ? ` · root CRB ${Number.isFinite(ps.angle_crb_deg[s]) ? `${fmt(ps.angle_crb_deg[s], 4)}°` : '– (no angle information)'}` : '');
  selectRobustSlot(s, q);
  const here = [{ x: s + 1, label: `slot ${s + 1}`, color: '#CC0000' }];
  drawSlotChart(here);
  if (current.powerOpts) lineChart($('#chart-power'), { ...current.powerOpts, vlines: here });
  // Beam pattern |a(θ)^H w|², θ from the array (x) axis, c = cos θ; with the sensing stream
  // (MODEL.md §10) also the stream's Σ_i |a(θ)^H r_i|² (its covariance R = Σ_i r_i r_iᴴ).
  const box = $('#chart-beam');
  if (!r.transmit_beamformers?.[s]?.length) { box.replaceChildren(); $('#beam-caption').textContent = 'no beam in this slot'; return; }
  const beams = beamsOf(r, s);
  const delta = sc.uav.antenna_spacing_wavelengths;
  const H = r.altitude_m;
  const gain = (vs, c) => { // Σ_i |a^H v_i|² (W), a^H v = Σ_n e^{-j2πδnc} v_n
    let g = 0;
    for (const v of vs) {
      let re = 0, im = 0;
      for (let n = 0; n < v.length; n++) {
        const ph = -2 * Math.PI * delta * n * c, cr = Math.cos(ph), ci = Math.sin(ph);
        re += cr * v[n][0] - ci * v[n][1];
        im += cr * v[n][1] + ci * v[n][0];
      }
      g += re * re + im * im;
    }
    return g;
  };
  const dbw = (g) => 10 * Math.log10(g + 1e-30);
  const pattern = (vs) => { // in dBW over θ = 0..180° in steps of 0.5°
    const pts = [];
    for (let i = 0; i <= 360; i++) pts.push([i / 2, dbw(gain(vs, Math.cos((i / 2 * Math.PI) / 180)))]);
    return pts;
  };
  const curves = beams.map((b) => ({ ...b, pts: pattern([b.w]) }));
  const streams = hasStream(r) ? beams.map((b) => ({ ...b, vs: streamOf(r, s, b.k) })).filter((t) => t.vs.length).map((t) => ({ ...t, pts: pattern(t.vs) })) : [];
  const top = (cs) => Math.max(...cs.flatMap((c) => c.pts.map((p) => p[1])));
  const beamPeak = top(curves);
  const streamPeak = streams.length ? top(streams) : -Infinity;
  // 40 dB below the beam's peak, or deeper so that a weak stream shows (down to 100 dB).
  const floor = Math.min(beamPeak - 40, Math.max(streamPeak - 20, beamPeak - 100));
  const peak = Math.max(beamPeak, streamPeak);
  const cosine = (p) => (p[0] - q[0]) / Math.hypot(p[0] - q[0], p[1] - q[1], H);
  const angle = (p) => (Math.acos(cosine(p)) * 180) / Math.PI;
  const devs = devicesOf(sc);
  const several = devs.length > 1 || r.kind === 'devices';
  const color = (k) => (several ? deviceColor(k) : PALETTE[0]);
  const vlines = devs.map((d, i) => ({ x: angle(nodeAt(d, s)), color: several ? deviceColor(i) : PALETTE[2], label: several ? `device ${i + 1}` : 'device' }));
  const tgt = nodeAt(sc.target, s);
  vlines.push({ x: angle(tgt), color: PALETTE[1], label: 'Eve' });
  // Robust: where the eavesdroppers' estimates and the slot's worst point lie in the pattern.
  const listeners = r.robust ? evesOf(sc).slice(1).map((e) => ({ x: angle(nodeAt(e.node, s)), color: e.color, label: e.label })) : [];
  const wp = r.robust ? r.metrics.per_slot.worst_eve?.[s] : null;
  if (wp && Array.isArray(wp.position_m)) listeners.push({ x: angle(wp.position_m), color: '#CC0000', label: 'worst point', dash: '1 2' });
  const clip = (pts) => pts.map(([x, y]) => [x, Math.max(y, floor)]);
  lineChart(box, {
    series: curves.map((c) => ({
      name: several ? `device ${c.k + 1} sub-slot (a = ${fmt(c.share, 2)})` : `slot ${s + 1} beam${hasStream(r) ? ' |aᴴw|²' : ''}`,
      color: color(c.k),
      points: clip(c.pts),
      cls: 'beam-pattern',
    })).concat(streams.map((t) => ({
      name: several ? `device ${t.k + 1} stream` : 'sensing stream Σᵢ|aᴴrᵢ|²',
      color: several ? deviceColor(t.k) : STREAM_COLOR,
      dash: '6 3',
      width: 1.8,
      points: clip(t.pts),
      cls: 'stream-pattern',
    }))),
    xLabel: 'angle θ from the array axis (°)', yLabel: hasStream(r) ? 'gain toward θ (dBW)' : '|a(θ)ᴴw|² (dBW)',
    xDomain: [0, 180], yDomain: [floor, peak + 3], height: 270, vlines: vlines.concat(listeners),
    title: (several ? 'transmit beam pattern of each sub-slot' : 'transmit beam pattern') + (hasStream(r) ? ' and of the sensing stream' : ''),
  });
  box.dataset.slot = String(s + 1);
  box.dataset.beams = String(curves.length);
  box.dataset.streams = String(streams.length);
  if (streams.length) {
    const at = streams[0].pts.reduce((best, p) => (p[1] > best[1] ? p : best));
    box.dataset.streamPeakDbw = String(at[1]);
    box.dataset.streamPeakDeg = String(at[0]);
    box.dataset.streamEveDbw = String(dbw(gain(streams[0].vs, cosine(tgt))));
  } else {
    for (const k of ['streamPeakDbw', 'streamPeakDeg', 'streamEveDbw']) delete box.dataset[k];
  }
  const where = vlines.slice(0, -1).map((v) => `${v.label} at ${fmt(v.x, 1)}°`).join(', ');
  const idle = several ? devs.map((_, k) => k).filter((k) => !beams.some((b) => b.k === k)).map((k) => `device ${k + 1}`) : [];
  const heard = listeners.map((v) => `, ${v.label} at ${fmt(v.x, 1)}°`).join('');
  // The stream's gain toward the Eve (what jams her) and toward the device (what it costs).
  const level = (g) => (dbw(g) < beamPeak - 150 ? 'a null' : `${fmt(dbw(g), 1)} dBW`);
  const streamText = !hasStream(r) ? ''
    : streams.length ? ' · dashed: the sensing stream' + streams.map((t) => `${several ? ` of device ${t.k + 1}` : ''}, ${level(gain(t.vs, cosine(tgt)))} toward Eve, ${level(gain(t.vs, cosine(nodeAt(devs[t.k], s))))} toward ${several ? 'its device' : 'the device'}`).join(';')
      : ' · no sensing stream in this slot (R = 0)';
  $('#beam-caption').textContent = `slot ${s + 1}: ${where}, Eve at ${fmt(angle(tgt), 1)}°${heard}, Nt = ${curves[0].w.length}`
    + (idle.length ? ` · not served in this slot: ${idle.join(', ')}` : '') + streamText;
}

/** The sensing-stream vectors of slot s (device k's sub-slot with several devices); [] for R = 0. */
function streamOf(r, s, k) {
  const slot = r.sensing_streams?.[s];
  if (!Array.isArray(slot)) return [];
  return (Array.isArray(r.schedule) ? slot[k] : slot) || [];
}

/** A robust result's slot: the discs of moving listeners, the worst point, the slot's numbers. */
function selectRobustSlot(s, q) {
  const r = current.rec.result;
  const box = $('#slot-robust');
  box.hidden = !r.robust;
  if (!r.robust) { box.textContent = ''; return; }
  const { sx, sy, discs } = current.map;
  for (const { disc, node } of discs) {
    const c = nodeAt(node, s);
    disc.setAttribute('cx', sx(c[0])); disc.setAttribute('cy', sy(c[1]));
  }
  const eves = evesOf(current.rec.scenario);
  const wp = r.metrics.per_slot.worst_eve?.[s];
  const worst = $('#worst-eve');
  const parts = [];
  if (wp && Array.isArray(wp.position_m)) {
    const [x, y] = wp.position_m;
    const who = eves[wp.eve]?.label || `Eve ${wp.eve}`;
    worst.removeAttribute('visibility');
    worst.dataset.eve = String(wp.eve);
    worst.dataset.slot = String(s + 1);
    const ray = worst.querySelector('.worst-ray');
    ray.setAttribute('x1', sx(q[0])); ray.setAttribute('y1', sy(q[1])); ray.setAttribute('x2', sx(x)); ray.setAttribute('y2', sy(y));
    const pt = worst.querySelector('.worst-point');
    pt.setAttribute('cx', sx(x)); pt.setAttribute('cy', sy(y));
    worst.querySelector('title').textContent = `slot ${s + 1}: worst point (${fmt(x, 2)}, ${fmt(y, 2)}) m, ${who}`;
    // Several devices: the slot's worst point is its largest sub-slot's; its rate is that device's.
    const owner = r.metrics.per_device?.find((d) => d.per_slot.worst_eve?.[s]?.position_m?.every((v, i) => v === wp.position_m[i]));
    const rate = r.metrics.per_slot.eve_rate_bps_hz?.[s] ?? owner?.per_slot.eve_rate_bps_hz?.[s];
    parts.push(`worst Eve: ${who} at (${fmt(x, 2)}, ${fmt(y, 2)}) m, ${fmt(rate, 3)} bps/Hz`);
  } else {
    worst.setAttribute('visibility', 'hidden');
    delete worst.dataset.eve;
  }
  const nps = r.metrics.nominal?.per_slot;
  if (nps) parts.push(`nominal secrecy ${fmt(nps.secrecy_rate_bps_hz?.[s], 3)} bps/Hz`);
  const bound = r.beam_bounds_bps_hz?.[s];
  if (bound !== undefined) {
    const one = (b) => (Number.isFinite(b) ? `${fmt(b, 3)} bps/Hz` : 'not certified');
    parts.push(Array.isArray(bound)
      ? `slot bounds (SDR): ${bound.map((b, k) => `device ${k + 1} ${one(b)}`).join(', ')}`
      : `slot bound (SDR) ${one(bound)}`);
  }
  box.textContent = `slot ${s + 1}: ${parts.join(' · ')}`;
}

$('#slot-slider').addEventListener('input', (e) => { if (current) selectSlot(Number(e.target.value) - 1); });

$('#dl-json').addEventListener('click', () => {
  if (current) download(`result-${shortId(current.rec.id)}.json`, JSON.stringify(current.rec.result, null, 1), 'application/json');
});
$('#dl-csv').addEventListener('click', () => {
  if (!current) return;
  const r = current.rec.result, ps = r.metrics.per_slot;
  // Numeric columns; a null (the sensing stream off in that slot) is an empty cell.
  const cols = Object.keys(ps).filter((k) => Array.isArray(ps[k]) && ps[k].some((v) => typeof v === 'number'));
  const lines = [['slot', 'x_m', 'y_m', ...cols].join(',')];
  r.trajectory_m.forEach((p, i) => lines.push([i + 1, p[0], p[1], ...cols.map((c) => ps[c][i] ?? '')].join(',')));
  download(`result-${shortId(current.rec.id)}.csv`, `${lines.join('\n')}\n`, 'text/csv');
});

// ---------------------------------------------------------------- jobs list

const jobsNav = { cursor: '', next: null };
let jobsTimer = 0;

async function loadJobs() {
  clearTimeout(jobsTimer);
  const q = new URLSearchParams({ limit: $('#jobs-limit').value });
  const st = $('#jobs-filter').value;
  if (st) q.set('state', st);
  if (jobsNav.cursor) q.set('cursor', jobsNav.cursor);
  try {
    const page = await api(`/v1/jobs?${q}`);
    const tbody = $('#jobs-table tbody');
    tbody.replaceChildren(...page.jobs.map((j) => {
      const tr = document.createElement('tr');
      tr.dataset.id = j.id;
      const a = document.createElement('a'); a.href = `#/job/${j.id}`; a.textContent = shortId(j.id); a.title = j.id;
      const badge = document.createElement('span'); badge.className = 'badge'; setState(badge, j.state);
      const cells = [a, badge, new Date(j.created_at).toLocaleString(), j.progress ? String(j.progress.iteration) : '–', j.progress ? fmt(j.progress.objective_bps_hz, 4) : '–'];
      for (const c of cells) { const td = document.createElement('td'); td.append(c); tr.append(td); }
      return tr;
    }));
    if (!page.jobs.length) {
      const tr = document.createElement('tr'); const td = document.createElement('td'); td.colSpan = 5; td.textContent = 'no jobs'; tr.append(td); tbody.append(tr);
    }
    jobsNav.next = page.next_cursor;
    $('#jobs-next').disabled = !page.next_cursor;
    $('#jobs-status').textContent = `${page.jobs.length} shown${jobsNav.cursor ? ' (later page)' : ''} · live`;
  } catch (err) {
    if (!(err instanceof ApiError && err.status === 401)) $('#jobs-status').textContent = err.message;
  }
  clearTimeout(jobsTimer);
  if (route().view === 'jobs') jobsTimer = setTimeout(loadJobs, 2000);
}
$('#jobs-filter').addEventListener('change', () => { jobsNav.cursor = ''; loadJobs(); });
$('#jobs-limit').addEventListener('change', () => { jobsNav.cursor = ''; loadJobs(); });
$('#jobs-first').addEventListener('click', () => { jobsNav.cursor = ''; loadJobs(); });
$('#jobs-next').addEventListener('click', () => { if (jobsNav.next) { jobsNav.cursor = jobsNav.next; loadJobs(); } });

// ---------------------------------------------------------------- sweeps

let sweepsTimer = 0;
let sweepCtl = null;
let sweepRecord = null;

async function loadSweeps() {
  clearTimeout(sweepsTimer);
  try {
    const page = await api('/v1/sweeps?limit=10');
    $('#sweeps-table tbody').replaceChildren(...page.sweeps.map((s) => {
      const tr = document.createElement('tr');
      const a = document.createElement('a'); a.href = `#/sweep/${s.id}`; a.textContent = shortId(s.id); a.title = s.id;
      const badge = document.createElement('span'); badge.className = 'badge'; setState(badge, s.state);
      for (const c of [a, s.parameter, badge, `${s.progress.done} / ${s.progress.total}`]) { const td = document.createElement('td'); td.append(c); tr.append(td); }
      return tr;
    }));
  } catch (err) { if (!(err instanceof ApiError && err.status === 401)) reportError(err); }
  clearTimeout(sweepsTimer);
  if (route().view === 'sweeps' || route().view === 'sweep') sweepsTimer = setTimeout(loadSweeps, 3000);
}

export function parseValues(text) {
  return text.split(',').map((t) => t.trim()).filter((t) => t !== '').map((t) => { try { return JSON.parse(t); } catch (_) { return t; } });
}

$('#sweep-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  const errBox = $('#sweep-errors');
  errBox.replaceChildren();
  for (const i of $$('#sweep-form [aria-invalid]')) i.removeAttribute('aria-invalid');
  const base = parseRaw();
  if (!base) { errBox.textContent = 'the scenario editor holds invalid JSON'; return; }
  const body = {
    base, parameter: $('#sw-param').value.trim(), values: parseValues($('#sw-values').value),
    algorithms: $$('#sweep-form input[name=alg]:checked').map((c) => c.value),
  };
  try {
    const rec = await api('/v1/sweeps', { method: 'POST', body });
    location.hash = `#/sweep/${rec.id}`;
  } catch (err) {
    errBox.replaceChildren(problemNode(err));
    for (const fe of err.fieldErrors || []) {
      const top = fe.path.split(/[.[]/)[0];
      const input = $(`#sweep-form [data-sweep-path="${top}"]`);
      if (input) input.setAttribute('aria-invalid', 'true');
    }
  }
});

/** The sweep's base is the editor's scenario: with its sensing stream on, mrt is no choice (MODEL.md §10). */
function syncSweepChoices() {
  let doc = null;
  try { doc = JSON.parse(raw.value || '{}'); } catch (_) { /* the editor shows it */ }
  const on = getPath(doc, 'uav.sensing_stream') === true;
  const box = $('#sweep-form input[name=alg][value=mrt]');
  box.disabled = on;
  if (on) box.checked = false;
  box.nextElementSibling.textContent = on ? 'mrt (single stream only)' : 'mrt';
}

async function openSweep(id) {
  if (sweepCtl) sweepCtl.abort();
  const ctl = new AbortController();
  sweepCtl = ctl;
  $('#sweep-detail').hidden = false;
  $('#sweep-id').textContent = id;
  sweepRecord = null;
  for (let first = true; !ctl.signal.aborted; first = false) {
    try {
      const rec = await api(`/v1/sweeps/${id}${first ? '' : '?wait_ms=10000'}`, { signal: ctl.signal });
      sweepRecord = rec;
      renderSweep();
      if (first || TERMINAL.has(rec.state)) loadSweeps();
      if (TERMINAL.has(rec.state)) return;
    } catch (err) {
      if (err.name === 'AbortError') return;
      $('#sweep-detail').hidden = false;
      showBanner(err);
      return;
    }
  }
}

function renderSweep() {
  const rec = sweepRecord;
  if (!rec) return;
  setState($('#sweep-state'), rec.state);
  $('#btn-sweep-cancel').hidden = TERMINAL.has(rec.state);
  const prog = $('#sweep-progress');
  prog.max = rec.progress.total || 1;
  prog.value = rec.progress.done;
  $('#sweep-progress-text').textContent = `${rec.progress.done} / ${rec.progress.total} points`;
  const metric = $('#sweep-metric').value;
  const points = rec.points || [];
  const numeric = points.every((p) => typeof p.value === 'number');
  const cats = numeric ? null : [...new Set(points.map((p) => JSON.stringify(p.value)))];
  const byAlg = new Map();
  for (const p of points) {
    const y = p[metric];
    if (!Number.isFinite(y)) continue;
    const x = numeric ? p.value : cats.indexOf(JSON.stringify(p.value));
    if (!byAlg.has(p.algorithm)) byAlg.set(p.algorithm, []);
    byAlg.get(p.algorithm).push([x, y]);
  }
  const series = [...byAlg.entries()].map(([alg, pts]) => ({ name: alg, color: ALG_COLOR[alg] || '#444', points: pts.sort((a, b) => a[0] - b[0]), markers: true }));
  const metricLabel = { objective_bps_hz: 'objective (bps/Hz)', min_device_secrecy_rate_bps_hz: 'worst device secrecy rate (bps/Hz)', avg_secrecy_rate_bps_hz: 'average secrecy rate (bps/Hz)', min_sensing_rate_bps_hz: 'minimum sensing rate (bps/Hz)', upper_bound_bps_hz: 'hover upper bound (bps/Hz)', iterations: 'outer iterations (count)', solve_ms: 'solve time (ms)' }[metric];
  const noData = points.length
    ? (metric === 'upper_bound_bps_hz' ? 'no data: the bound was not computed (solver.upper_bound is false)' : `no data for ${metric}`)
    : 'no point has finished yet';
  lineChart($('#chart-sweep'), {
    series, xLabel: labelWithUnit(rec.parameter), yLabel: metricLabel, height: 320, noData,
    xCategories: cats ? cats.map((c) => JSON.parse(c)).map(String) : undefined,
    xDomain: cats ? [-0.5, cats.length - 0.5] : extent(points.map((p) => p.value), { pad: 0.04 }),
    title: `${metricLabel} against ${rec.parameter}`,
  });
  $('#chart-sweep').dataset.series = String(series.length);
}

$('#sweep-metric').addEventListener('change', renderSweep);
$('#btn-sweep-cancel').addEventListener('click', async () => {
  try { await api(`/v1/sweeps/${$('#sweep-id').textContent}`, { method: 'DELETE' }); } catch (err) { showBanner(err); }
});
$('#dl-sweep-csv').addEventListener('click', async () => {
  try {
    const csv = await api(`/v1/sweeps/${$('#sweep-id').textContent}`, { accept: 'text/csv' });
    download(`sweep-${shortId($('#sweep-id').textContent)}.csv`, csv, 'text/csv');
  } catch (err) { showBanner(err); }
});

// ---------------------------------------------------------------- routing

function route() {
  const parts = location.hash.replace(/^#\/?/, '').split('/');
  return { view: parts[0] || 'new', id: parts[1] };
}

function show() {
  const { view, id } = route();
  const section = { new: 'new', job: 'job', jobs: 'jobs', sweeps: 'sweeps', sweep: 'sweeps' }[view] || 'new';
  for (const s of $$('.view')) s.hidden = s.id !== `view-${section}`;
  for (const a of $$('[data-nav]')) {
    const active = a.dataset.nav === section || (section === 'job' && a.dataset.nav === 'jobs');
    a.classList.toggle('active', active);
    if (active) a.setAttribute('aria-current', 'page'); else a.removeAttribute('aria-current');
  }
  if (view !== 'job' && jobCtl) { jobCtl.abort(); jobCtl = null; }
  if (view !== 'sweep' && sweepCtl) { sweepCtl.abort(); sweepCtl = null; $('#sweep-detail').hidden = true; }
  if (section === 'new' && !preset) loadPreset().catch((e) => { if (!(e instanceof ApiError && e.status === 401)) reportError(e); });
  if (view === 'job' && id) openJob(id);
  if (section === 'jobs') loadJobs();
  if (section === 'sweeps') { syncSweepChoices(); loadSweeps(); }
  if (view === 'sweep' && id) openSweep(id);
}
window.addEventListener('hashchange', show);

async function start() {
  afterKey = show;
  // Probe once: a server with --api-key answers 401 here, which opens the key prompt.
  try {
    await api('/v1/jobs?limit=1');
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) { askKey(getKey() ? err.problem.detail : ''); return; }
  }
  show();
}
start();
