// A client of isac-uav written as a new TypeScript user would: types generated from the
// committed openapi/openapi.json by openapi-typescript, requests through openapi-fetch, no
// casts. `tsc --strict` proves the document precise enough (the `@ts-expect-error` lines must
// be errors); running it against a started server proves the types true:
//
//   node dist/client.js http://127.0.0.1:PORT
//
// It drives a job (its event stream parsed by event name, the long-poll, the result, an
// idempotent replay), a job with the dedicated sensing stream (MODEL.md §10), a 3 × 2 sweep
// (JSON, CSV and a plot), a multi-device solve and problem documents. Any failed check throws,
// so the process exits non-zero.
//
// openapi-fetch is pinned at 0.16: 0.17's `Readable<T>` turns tuples (`[x, y]`, `[re, im]`)
// back into plain arrays, so its response data no longer matches the generated schemas
// (openapi-ts/openapi-typescript pull request 2842, open).

import createClient from "openapi-fetch";
import type { components, paths } from "./generated/api.js";

type Schemas = components["schemas"];
type SolveResult = Schemas["SolveResult"];
/** An event as the document declares it: `data` is JSON text. */
type WireEvent = Schemas["JobEvent"];
/** The schema of each event's `data` (the `contentSchema` of its JSON text), by event name. */
type Payloads = {
  progress: Schemas["Progress"];
  state: Schemas["StateEventData"];
  done: Schemas["DoneEventData"];
  error: Schemas["Problem"];
};
/** An event with `data` decoded; `Payloads` must name every event the document has. */
type JobEvent = { [E in WireEvent["event"]]: { id?: string; event: E; data: Payloads[E] } }[WireEvent["event"]];
type JobState = Schemas["JobState"];
type Complex = Schemas["Complex"];

const baseUrl = process.argv[2];
if (!baseUrl) throw new Error("usage: node dist/client.js BASE_URL");
const client = createClient<paths>({ baseUrl });

function check(ok: boolean, what: string): asserts ok {
  if (!ok) throw new Error(`check failed: ${what}`);
}

// ---- Narrowing: one field tells the two result shapes apart -------------------------------

/** The transmit beam of device `k` in slot `s`: `kind` narrows the beams' nesting. */
export function beam(r: SolveResult, s: number, k: number): Complex[] {
  if (r.kind === "single") {
    check(k === 0, "a one-device result has one beam per slot");
    return r.transmit_beamformers[s];
  }
  return r.transmit_beamformers[s][k];
}

/** The real part of the first weight: `tb[0][0][0]` compiles for the narrowed one-device shape. */
export function firstWeightRe(r: SolveResult): number {
  switch (r.kind) {
    case "single":
      return r.transmit_beamformers[0][0][0];
    case "devices":
      return r.transmit_beamformers[0][0][0][0];
  }
}

/** Each device's share of the slots: only the multi-device shape has a schedule. */
export function meanShares(r: SolveResult): number[] {
  if (r.kind === "single") {
    // @ts-expect-error a one-device result has no schedule
    r.schedule;
    return [1];
  }
  const k = r.metrics.per_device.length; // required once narrowed, no `?.`
  return Array.from({ length: k }, (_, i) => r.schedule.reduce((sum, row) => sum + row[i], 0) / r.schedule.length);
}

// ---- The sensing stream (MODEL.md §10) ----------------------------------------------------

/** One slot's stream: vectors `r_i` with `R = Σ_i r_i r_iᴴ` (`[]` for `R = 0`). */
type SlotStream = Complex[][];

function isComplex(v: unknown): v is Complex {
  return Array.isArray(v) && v.length === 2 && typeof v[0] === "number" && typeof v[1] === "number";
}

/**
 * `SensingStreams` is one of two nestings (per slot; per slot and device), and the document does
 * not tie them to `kind`: tell the one-device shape by its leaves.
 */
function isOneDeviceStreams(v: unknown): v is SlotStream[] {
  return Array.isArray(v) && v.every((slot) => Array.isArray(slot) && slot.every((r) => Array.isArray(r) && r.every(isComplex)));
}

/** `tr R = Σ_i ||r_i||²`, W. */
export function streamPower(stream: SlotStream): number {
  return stream.reduce((sum, r) => sum + r.reduce((s, [re, im]) => s + re * re + im * im, 0), 0);
}

/** Never called: the stream's power is `null` where `R = 0`, so it is not a plain number. */
export function streamMistakes(ps: Schemas["PerSlot"]): void {
  const powers = ps.sensing_stream_power_dbm;
  if (!powers) return;
  // @ts-expect-error an entry is null in a slot without the stream
  const first: number = powers[0];
  // @ts-expect-error `sensing_stream` is a boolean switch
  const on: Schemas["UavInput"] = { sensing_stream: "yes" };
  void first;
  void on;
}

// ---- What must not compile ----------------------------------------------------------------

/** Never called: each marked line must be a compile error (`tsc` fails if one is not). */
export function mistakes(id: string): void {
  // @ts-expect-error a misspelt state filter
  void client.GET("/v1/jobs", { params: { query: { state: "succeded" } } });
  // @ts-expect-error a misspelt state filter on sweeps
  void client.GET("/v1/sweeps", { params: { query: { state: "done" } } });
  // @ts-expect-error a metric the sweep plot does not know
  void client.GET("/v1/sweeps/{id}/plots/{metric}.svg", { params: { path: { id, metric: "secrecy" } } });
  // @ts-expect-error a position has two coordinates, not three
  const bad: Schemas["ScenarioInput"] = { device: { position_m: [10, 20, 30] } };
  // @ts-expect-error a beam weight is `[re, im]`
  const weight: Complex = [1, 0, 0];
  // @ts-expect-error health `status` is one of ok, ready, not_ready
  const status: Schemas["Health"]["status"] = "healthy";
  void bad;
  void weight;
  void status;
}

// ---- The event stream ---------------------------------------------------------------------

function isObject(v: unknown): v is Record<string, unknown> {
  return typeof v === "object" && v !== null && !Array.isArray(v);
}

const STATES: readonly JobState[] = ["queued", "running", "succeeded", "failed", "cancelled"];

function isJobState(v: unknown): v is JobState {
  return STATES.some((s) => s === v);
}

function isProgress(v: unknown): v is Schemas["Progress"] {
  return isObject(v) && typeof v.iteration === "number" && typeof v.objective_bps_hz === "number" && typeof v.elapsed_ms === "number";
}

function isProblem(v: unknown): v is Schemas["Problem"] {
  return isObject(v) && typeof v.type === "string" && typeof v.title === "string" && typeof v.status === "number" && typeof v.detail === "string";
}

/** One parsed SSE event, its `data` decoded by the schema its event name picks. */
function toJobEvent(id: string | undefined, event: string, text: string): JobEvent {
  const data: unknown = JSON.parse(text);
  switch (event) {
    case "progress":
      if (id !== undefined && isProgress(data)) return { id, event, data };
      break;
    case "state":
      if (id !== undefined && isObject(data) && isJobState(data.state) && typeof data.at === "string") {
        return { id, event, data: { state: data.state, at: data.at } };
      }
      break;
    case "done":
      if (id !== undefined && isObject(data) && isJobState(data.state)) return { id, event, data: { state: data.state } };
      break;
    case "error":
      if (isProblem(data)) return { event, data };
      break;
  }
  throw new Error(`event ${id ?? "-"} \`${event}\` does not match its schema: ${text}`);
}

/** Read a job's event stream to its end (`done` or `error`), parsed by event name. */
async function readEvents(id: string): Promise<JobEvent[]> {
  const { response } = await client.GET("/v1/jobs/{id}/events", { params: { path: { id } }, parseAs: "stream" });
  check(response.status === 200, `events: HTTP ${response.status}`);
  check((response.headers.get("content-type") ?? "").startsWith("text/event-stream"), "events are text/event-stream");
  const body = response.body;
  check(body !== null, "events have a body");
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  const events: JobEvent[] = [];
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buffer += value;
    let end: number;
    while ((end = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      let id: string | undefined;
      let event = "message";
      const data: string[] = [];
      for (const line of block.split("\n")) {
        if (line.startsWith(":")) continue; // keep-alive comment
        const colon = line.indexOf(":");
        const field = colon < 0 ? line : line.slice(0, colon);
        const value = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
        if (field === "id") id = value;
        else if (field === "event") event = value;
        else if (field === "data") data.push(value);
      }
      if (data.length === 0) continue;
      const parsed = toJobEvent(id, event, data.join("\n"));
      events.push(parsed);
      if (parsed.event === "done" || parsed.event === "error") {
        await reader.cancel();
        return events;
      }
    }
  }
  return events;
}

// ---- The run ------------------------------------------------------------------------------

const TERMINAL: readonly JobState[] = ["succeeded", "failed", "cancelled"];
const small: Schemas["ScenarioInput"] = {
  channel: { model: "los" },
  time: { slots: 10 },
  solver: { upper_bound: false },
};

async function waitJob(id: string): Promise<Schemas["JobRecord"]> {
  const deadline = Date.now() + 120_000;
  for (;;) {
    const { data, error } = await client.GET("/v1/jobs/{id}", { params: { path: { id }, query: { wait_ms: 10_000 } } });
    if (error) throw new Error(`job ${id}: ${error.detail}`);
    if (TERMINAL.includes(data.state)) return data;
    check(Date.now() < deadline, `job ${id} finished within 120 s`);
  }
}

async function main(): Promise<void> {
  const health = await client.GET("/healthz");
  check(health.data?.status === "ok", "healthz answers ok");
  check(health.response.headers.get("x-request-id") !== null, "responses carry x-request-id");

  // A job: submit, its events, the long-poll, the result, an idempotent replay.
  const key = `ts-client-${Date.now()}`;
  const submitted = await client.POST("/v1/jobs", { body: small, params: { header: { "Idempotency-Key": key } } });
  check(submitted.response.status === 202 && submitted.data !== undefined, `submit: HTTP ${submitted.response.status}`);
  const job = submitted.data;
  check(job.attempts === 0 && job.cancel_requested === false, "attempts and cancel_requested are always sent");

  const events = await readEvents(job.id);
  events.forEach((e, i) => {
    if (e.event !== "error") check(Number(e.id) === i + 1, `event ids count 1, 2, ... (got ${e.id} at ${i})`);
  });
  const progress = events.flatMap((e) => (e.event === "progress" ? [e.data.iteration] : []));
  check(progress.length > 0, "progress events arrive");
  check(progress.every((it, i) => i === 0 || it > progress[i - 1]), "iterations increase");
  const last = events[events.length - 1];
  check(last.event === "done" && last.data.state === "succeeded", `the stream ends with done: ${JSON.stringify(last)}`);
  check(events.some((e) => e.event === "state" && e.data.state === "running"), "a state event says running");

  const finished = await waitJob(job.id);
  check(finished.state === "succeeded", `job state ${finished.state}`);
  const got = await client.GET("/v1/jobs/{id}/result", { params: { path: { id: job.id } } });
  check(got.data !== undefined, `result: HTTP ${got.response.status}`);
  const result = got.data;
  check(result.kind === "single", `a one-device scenario gives kind single, got ${result.kind}`);
  check(result.trajectory_m.length === 10, "10 slots");
  check(result.transmit_beamformers.every((w) => w.length === 16 && w.every((z) => z.length === 2)), "Nt = 16 pairs per slot");
  check(beam(result, 9, 0).length === 16 && Number.isFinite(firstWeightRe(result)), "the beams read through the union");
  check(result.metrics.avg_secrecy_rate_bps_hz > 0, "a positive secrecy rate");
  check(meanShares(result)[0] === 1, "one device holds every slot");

  const replay = await client.POST("/v1/jobs", { body: small, params: { header: { "Idempotency-Key": key } } });
  check(replay.response.status === 200 && replay.data?.id === job.id, "the same key replays the job");

  const listed = await client.GET("/v1/jobs", { params: { query: { state: "succeeded", limit: 100 } } });
  check(listed.data?.jobs.some((j) => j.id === job.id) === true, "the job is listed under succeeded");

  // Problem documents, typed.
  const missing = await client.GET("/v1/jobs/{id}", { params: { path: { id: "00000000-0000-4000-8000-000000000000" } } });
  check(missing.response.status === 404 && missing.error?.status === 404, "an unknown job is a 404 problem");
  const invalid = await client.POST("/v1/scenarios/validate", { body: { uav: { tx_antennas: 0 } } });
  check(invalid.response.status === 422 && invalid.error?.errors?.[0]?.path === "uav.tx_antennas", "422 names the field");

  // The dedicated sensing stream: its vectors, its power and fact 12's capacity, typed.
  const withStream: Schemas["ScenarioInput"] = { channel: { model: "los" }, time: { slots: 10 }, uav: { sensing_stream: true } };
  const refused = await client.POST("/v1/scenarios/validate", { body: { ...withStream, solver: { algorithm: "mrt", beamforming: "sca" } } });
  const paths = refused.error?.errors?.map((e) => e.path) ?? [];
  check(refused.response.status === 422 && paths.join() === "solver.algorithm,solver.beamforming", `mrt and sca are refused by path: ${paths.join()}`);
  const streamJob = await client.POST("/v1/jobs", { body: withStream });
  check(streamJob.response.status === 202 && streamJob.data !== undefined, `stream submit: HTTP ${streamJob.response.status}`);
  const streamDone = await waitJob(streamJob.data.id);
  check(streamDone.state === "succeeded" && streamDone.scenario?.uav.sensing_stream === true, `stream job ${streamDone.state}, the switch kept`);
  const streamGot = await client.GET("/v1/jobs/{id}/result", { params: { path: { id: streamDone.id } } });
  check(streamGot.data !== undefined, `stream result: HTTP ${streamGot.response.status}`);
  const streamed = streamGot.data;
  if (streamed.kind !== "single") throw new Error(`one device gives kind single, got ${streamed.kind}`);
  const slots = streamed.trajectory_m.length;
  check(slots === 10, "10 slots with the stream");
  const streams = streamed.sensing_streams;
  if (!isOneDeviceStreams(streams)) throw new Error("sensing_streams: per slot a list of Nt-vectors");
  check(streams.length === slots, `sensing_streams has ${streams.length} slots`);
  check(streams.every((slot) => slot.every((r) => r.length === 16)), "each stream vector has Nt = 16 weights");
  const ps = streamed.metrics.per_slot;
  const capacity = ps.secrecy_capacity_bps_hz;
  const power = ps.sensing_stream_power_dbm;
  const total = ps.tx_power_dbm;
  if (!capacity || !power || !total) throw new Error("secrecy_capacity_bps_hz, sensing_stream_power_dbm and tx_power_dbm are reported");
  check(capacity.length === slots && power.length === slots && total.length === slots, "one capacity, stream power and total per slot");
  ps.secrecy_rate_bps_hz.forEach((rate, s) => {
    check(rate <= capacity[s] + 1e-9 * Math.abs(capacity[s]), `slot ${s + 1}: secrecy ${rate} within its capacity ${capacity[s]}`);
    const p = power[s];
    if (p === null) {
      check(streams[s].length === 0, `slot ${s + 1}: no power, no stream vectors`);
    } else {
      const dbm = 10 * Math.log10(streamPower(streams[s])) + 30;
      check(Math.abs(dbm - p) < 1e-9 * Math.max(1, Math.abs(p)), `slot ${s + 1}: tr R ${dbm} dBm vs ${p} dBm`);
      check(p < total[s] && total[s] <= 30 + 1e-6, `slot ${s + 1}: the stream within the total ${total[s]} dBm`);
    }
  });
  const on = power.filter((p) => p !== null).length;

  // A 3 × 2 sweep: JSON, CSV, a plot.
  const sweep = await client.POST("/v1/sweeps", {
    body: { parameter: "sensing.min_rate_bps_hz", values: [5, 10, 15], algorithms: ["joint", "straight"], base: small },
  });
  check(sweep.response.status === 202 && sweep.data !== undefined, `sweep: HTTP ${sweep.response.status}`);
  const sweepId = sweep.data.id;
  let record = sweep.data;
  const deadline = Date.now() + 300_000;
  while (!TERMINAL.includes(record.state)) {
    check(Date.now() < deadline, "the sweep finished within 300 s");
    const next = await client.GET("/v1/sweeps/{id}", { params: { path: { id: sweepId }, query: { wait_ms: 10_000 } } });
    if (next.error) throw new Error(`sweep: ${next.error.detail}`);
    // The 200 is JSON or, asked with `Accept: text/csv`, CSV: the type says both.
    if (typeof next.data === "string") throw new Error("JSON was asked for, CSV came");
    record = next.data;
  }
  check(record.state === "succeeded", `sweep state ${record.state}`);
  check(record.points?.length === 6 && record.progress.done === 6, "six points");
  const csv = await client.GET("/v1/sweeps/{id}", {
    params: { path: { id: sweepId } },
    headers: { Accept: "text/csv" },
    parseAs: "text",
  });
  check(typeof csv.data === "string" && csv.data.trim().split("\n").length === 7, "a CSV header and six rows");
  const plot = await client.GET("/v1/sweeps/{id}/plots/{metric}.svg", {
    params: { path: { id: sweepId, metric: "avg_secrecy_rate_bps_hz" } },
    parseAs: "text",
  });
  check(plot.response.status === 200 && (plot.data ?? "").includes("<svg"), "the sweep plot is SVG");

  // A multi-device solve: the other shape.
  const solved = await client.POST("/v1/solve", {
    body: { ...small, devices: [{ position_m: [10, 20] }, { position_m: [40, -10], weight: 2 }], objective: "max_min" },
  });
  check(solved.data !== undefined, `solve: HTTP ${solved.response.status}`);
  const multi = solved.data;
  if (multi.kind !== "devices") throw new Error(`two devices give kind devices, got ${multi.kind}`);
  check(multi.schedule.length === 10 && multi.schedule.every((row) => Math.abs(row[0] + row[1] - 1) < 1e-6), "schedule rows sum to 1");
  check(multi.transmit_beamformers.every((slot) => slot.length === 2), "K = 2 beams per slot");
  check(multi.metrics.per_device.length === 2 && multi.objective === "max_min", "per-device metrics and the objective");
  check(beam(multi, 0, 1).length === 16, "a sub-slot beam reads through the union");
  const shares = meanShares(multi);
  check(Math.abs(shares[0] + shares[1] - 1) < 1e-6, "the devices share the slots");

  console.log(
    `typescript client: job ${job.id} (${events.length} events), stream job ${streamDone.id} (stream on in ${on} of ${slots} slots), sweep ${sweepId} (6 points), ` +
      `multi-device solve (objective ${multi.metrics.objective_bps_hz.toFixed(3)} bps/Hz) ok`,
  );
}

await main();
