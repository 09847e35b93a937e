// The dashboard's HTTP client: only the public API (openapi.json), so it doubles as a reference client.
// - Bearer key from sessionStorage (this tab only), sent on every request.
// - Errors are RFC 9457 problem documents, thrown as ApiError with status, detail and errors[].
// - Server-sent events are read with fetch (EventSource cannot send Authorization), resuming with
//   Last-Event-ID after a dropped stream.

const KEY = 'isac-uav.api-key';

export class ApiError extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
  get fieldErrors() { return Array.isArray(this.problem.errors) ? this.problem.errors : []; }
}

export function getKey() { return sessionStorage.getItem(KEY) || ''; }
export function setKey(key) { if (key) sessionStorage.setItem(KEY, key); else sessionStorage.removeItem(KEY); }

let authHandler = null;
/** Called with the ApiError of every 401 (the dashboard opens its key prompt). */
export function onUnauthorized(fn) { authHandler = fn; }

function headers(extra) {
  const h = { ...extra };
  const key = getKey();
  if (key) h.Authorization = `Bearer ${key}`;
  return h;
}

async function problemOf(res) {
  const text = await res.text();
  try {
    const p = JSON.parse(text);
    if (p && typeof p === 'object') return { status: res.status, ...p };
  } catch (_) { /* not JSON */ }
  return { status: res.status, title: res.statusText || `HTTP ${res.status}`, detail: text.slice(0, 500) };
}

/** `fetch` against the API. Returns parsed JSON (or text for non-JSON); throws ApiError. */
export async function api(path, { method = 'GET', body, accept = 'application/json', extraHeaders = {}, signal } = {}) {
  const h = headers({ Accept: accept, ...extraHeaders });
  let payload;
  if (body !== undefined) {
    h['Content-Type'] = 'application/json';
    payload = typeof body === 'string' ? body : JSON.stringify(body);
  }
  let res;
  try {
    res = await fetch(path, { method, headers: h, body: payload, signal, cache: 'no-store' });
  } catch (e) {
    if (e.name === 'AbortError') throw e;
    throw new ApiError(0, { title: 'Network error', detail: `cannot reach the server (${e.message})` });
  }
  if (!res.ok) {
    const err = new ApiError(res.status, await problemOf(res));
    if (res.status === 401 && authHandler) authHandler(err);
    throw err;
  }
  const type = res.headers.get('content-type') || '';
  if (type.includes('json')) return res.json();
  return res.text();
}

/**
 * Read `path` as text/event-stream until the server closes it or `signal` aborts.
 * Calls onEvent({id, event, data}) per event. Resolves when the stream ends; rejects on errors.
 */
export async function readEvents(path, { lastEventId = 0, onEvent, signal }) {
  const h = headers({ Accept: 'text/event-stream' });
  if (lastEventId > 0) h['Last-Event-ID'] = String(lastEventId);
  const res = await fetch(path, { headers: h, signal, cache: 'no-store' });
  if (!res.ok) {
    const err = new ApiError(res.status, await problemOf(res));
    if (res.status === 401 && authHandler) authHandler(err);
    throw err;
  }
  const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = '';
  let ev = { data: [] };
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buf += value;
    const lines = buf.split(/\r\n|\r|\n/);
    buf = lines.pop();
    for (const line of lines) {
      if (line === '') {
        if (ev.data.length) onEvent({ id: ev.id, event: ev.event || 'message', data: ev.data.join('\n') });
        ev = { data: [] };
        continue;
      }
      if (line.startsWith(':')) continue; // keep-alive comment
      const i = line.indexOf(':');
      const field = i < 0 ? line : line.slice(0, i);
      let v = i < 0 ? '' : line.slice(i + 1);
      if (v.startsWith(' ')) v = v.slice(1);
      if (field === 'data') ev.data.push(v);
      else if (field === 'id') ev.id = v;
      else if (field === 'event') ev.event = v;
    }
  }
}
