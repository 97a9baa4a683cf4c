// MPC Studio's tuning page. Pick a library problem (and variant) or open/paste a TOML or JSON
// one; edit it in a form generated from the Problem JSON Schema; run it and watch the closed
// loop stream into the plots; retune weights and bounds of the running controller or restart
// from t = 0 as a child run; overlay runs with a metrics table; batches, analyses and the
// 3-D view live in their own modules. Plain ES modules, no build step; plotly comes from the
// server (/vendor/plotly.min.js).
//
// For tests and benchmarks the page exposes `window.studio` (see expose()); `?points=N` sets
// the display decimation (default 1500 points per trace), `?points=0` turns it off.

import { $, api, postJSON, el, fmt, PLOT_CONFIG, COLORS } from "./api.js";
import { ProblemForm, signalNames } from "./form.js";
import { decimate } from "./decimate.js";
import { mountBatches } from "./batches.js";
import { mountAnalyses } from "./analyses.js";

const query = new URLSearchParams(location.search);
const POINTS = query.get("points") === "0" ? Infinity : Number(query.get("points") || 1500);
// row height of the stacked plots: shorter rows when a problem has many signals
const rowPx = (n) => (n <= 4 ? 150 : n <= 8 ? 120 : 95);
const DONE = new Set(["succeeded", "failed", "cancelled", "interrupted", "timeout"]);

const state = {
  problems: [],
  schema: null,
  ref: null, // "name" or "name:variant", or null for an inline problem
  inline: null, // the inline problem (opened or pasted)
  base: null, // the problem JSON the form shows (variant applied)
  overrides: {},
  form: null,
  current: null, // the run shown (a RunView)
  overlays: [], // further runs drawn in the same plots
  hoverK: null,
  redraws: [],
  listeners: { problem: [], run: [] },
};

// ---------------------------------------------------------------- small helpers

function setStatus(text, kind) {
  $("status").textContent = text;
  $("status").dataset.state = kind;
}

function getPath(doc, path) {
  let cur = doc;
  for (const p of path.split(".")) {
    if (cur === null || cur === undefined) return undefined;
    cur = Array.isArray(cur) ? cur[Number(p)] : cur[p];
  }
  return cur;
}

function setPath(doc, path, value) {
  const parts = path.split(".");
  let cur = doc;
  parts.forEach((p, i) => {
    const last = i === parts.length - 1;
    if (Array.isArray(cur)) {
      if (last) cur[Number(p)] = value;
      else cur = cur[Number(p)];
    } else if (last) cur[p] = value;
    else {
      if (cur[p] === null || cur[p] === undefined || typeof cur[p] !== "object") cur[p] = {};
      cur = cur[p];
    }
  });
}

const clone = (x) => JSON.parse(JSON.stringify(x));
const problemRef = () => (state.inline ? state.inline : state.ref);
const fire = (kind, ...args) => state.listeners[kind].forEach((cb) => { try { cb(...args); } catch (err) { console.error(err); } });

// ---------------------------------------------------------------- runs

class RunView {
  constructor(id, problem) {
    this.id = id;
    this.problem = problem; // the problem as run (null until known)
    this.names = null;
    this.units = null;
    this.ts = null;
    this.samples = [];
    this.seen = new Set();
    this.changes = [];
    this.status = "queued";
    this.metrics = null;
    this.parent = null;
    this.ws = null;
  }

  get label() {
    const p = this.problem ? this.problem.name : "run";
    const solver = solverOf(this.problem);
    return `${p}${solver ? ` (${solver})` : ""} · ${this.id.slice(0, 6)}`;
  }

  absorb(run) {
    if (run.problem) this.problem = run.problem;
    if (run.info) {
      this.names = run.info.names || this.names;
      this.units = run.info.units || this.units;
      this.ts = run.info.ts || this.ts;
    }
    this.status = run.status || this.status;
    this.metrics = run.metrics || this.metrics;
    this.parent = run.parent ?? this.parent;
    if (run.changes) this.changes = run.changes;
  }

  add(samples) {
    for (const s of samples) if (!this.seen.has(s.k)) { this.seen.add(s.k); this.samples.push(s); }
  }
}

// a finished (or running) run from the store: record + trajectory as samples
async function loadRun(id) {
  const run = await api(`/runs/${id}`);
  const view = new RunView(id, run.problem);
  view.absorb(run);
  const traj = await api(`/runs/${id}/trajectory`);
  view.names = traj.names || view.names;
  view.units = traj.units || view.units;
  view.ts = traj.ts || view.ts;
  view.changes = traj.changes || view.changes;
  const n = traj.t.length;
  const samples = [];
  for (let i = 0; i < n; i++) {
    samples.push({
      k: traj.k[i], t: traj.t[i], x: traj.x[i], y: traj.y[i], u: traj.u[i], ref: traj.ref[i],
      solve_time_s: traj.solve_time_s[i], iterations: traj.iterations[i], status: traj.status[i],
      info: Object.fromEntries(Object.entries(traj.info).map(([key, v]) => [key, v[i]])),
      predicted_x: traj.predicted_x ? traj.predicted_x[i] : null,
      predicted_u: traj.predicted_u ? traj.predicted_u[i] : null,
    });
  }
  view.add(samples);
  if (!DONE.has(view.status)) follow(view);
  return view;
}

// subscribe to a run's stream; messages are handled one after the other, so a late
// "samples" handler can never overwrite the final status
function follow(view) {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/runs/${view.id}/stream`);
  view.ws = ws;
  let chain = Promise.resolve();
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    chain = chain.then(() => handle(view, msg)).catch((err) => setStatus(`stream error: ${err.message}`, "error"));
  };
  ws.onerror = () => { if (!DONE.has(view.status)) setStatus("the stream broke off; reload the run from the Runs tab", "error"); };
}

async function handle(view, msg) {
  if (msg.type === "samples") {
    view.add(msg.samples);
    if (!view.names) view.absorb(await api(`/runs/${view.id}`));
    view.status = "running";
    if (view === state.current) setStatus(`running: ${view.samples.length} samples`, "running");
  } else if (msg.type === "change") {
    view.changes.push({ k: msg.k, t: msg.t, overrides: msg.overrides });
    if (view === state.current) liveLog(`applied at t = ${fmt(msg.t)} s: ${describeOverrides(msg.overrides)}`);
  } else if (msg.type === "update_error") {
    if (view === state.current) {
      const rest = state.form ? state.form.markErrors(msg.errors) : msg.errors;
      liveLog(`refused by the controller: ${(rest.length ? rest : msg.errors).map((e) => `${e.path}: ${e.message}`).join("; ")}`, true);
    }
  } else if (msg.type === "end") {
    view.absorb(await api(`/runs/${view.id}`));
    view.status = msg.status;
    view.metrics = msg.metrics || view.metrics;
    if (view === state.current) {
      setStatus(msg.error ? `${msg.status}: ${msg.error}` : msg.status, msg.status === "succeeded" ? "succeeded" : "failed");
      buttons();
    }
    refreshRuns();
  }
  scheduleRedraw();
}

function describeOverrides(o) {
  return Object.entries(o).map(([k, v]) => `${k.replace(/^controller\./, "")} = ${JSON.stringify(v)}`).join(", ");
}

function liveLog(text, bad = false) {
  const log = $("live-log");
  log.textContent = text;
  log.classList.toggle("bad", bad);
}

async function startRun(parent = null) {
  if (state.form) state.form.clearErrors();
  $("form-errors").replaceChildren();
  setStatus("starting", "running");
  let created;
  try {
    const body = { problem: problemRef(), overrides: state.overrides, parent };
    if ($("pace").value !== "") body.pace = Number($("pace").value); // the API names a bad one
    created = await postJSON("/runs", body);
  } catch (err) {
    showErrors(err);
    setStatus(err.status === 422 ? "invalid problem: see the marked fields" : err.message, "error");
    return null;
  }
  const previous = state.current;
  const view = new RunView(created.id, null);
  view.parent = parent;
  view.absorb(await api(`/runs/${created.id}`));
  if (parent && previous) state.overlays = [previous, ...state.overlays.filter((v) => v.id !== previous.id)];
  else if (previous && previous.ws && !DONE.has(previous.status)) previous.ws.close();
  state.current = view;
  state.hoverK = null;
  follow(view);
  buttons();
  fire("run", view.id);
  scheduleRedraw();
  refreshRuns();
  return view;
}

function showErrors(err) {
  const detail = err.detail || [];
  const rest = state.form ? state.form.markErrors(detail) : detail;
  const box = $("form-errors");
  box.replaceChildren(...(detail.length ? rest : [{ path: "", message: err.message }]).map((d) => el("div", { class: "error" }, d.path ? `${d.path}: ${d.message}` : d.message)));
}

function buttons() {
  const cur = state.current;
  const running = cur && !DONE.has(cur.status);
  $("run").disabled = !state.base;
  $("restart").disabled = !cur;
  $("cancel").disabled = !running;
}

// a form field changed: keep it as an override; while a run streams (and live is on) send
// it to the running controller too
async function onFieldChange(path, value) {
  const baseValue = getPath(state.base, path);
  if (JSON.stringify(baseValue) === JSON.stringify(value)) delete state.overrides[path];
  else state.overrides[path] = value;
  // a longer path set before is superseded by this one
  for (const p of Object.keys(state.overrides)) if (p.startsWith(`${path}.`)) delete state.overrides[p];
  fire("problem");
  const cur = state.current;
  if (cur && !DONE.has(cur.status) && $("live").checked) {
    try {
      await postJSON(`/runs/${cur.id}/parameters`, { overrides: { [path]: value } }, "PATCH");
      liveLog(`sent ${describeOverrides({ [path]: value })}; applies from the next step`);
    } catch (err) {
      if (state.form) state.form.markErrors(err.detail || []);
      liveLog(`not applied: ${err.message}`, true);
    }
  }
}

// ---------------------------------------------------------------- problems and the form

async function loadLibrary() {
  [state.problems, state.schema] = await Promise.all([api("/problems"), api("/schema")]);
  const sel = $("problem");
  for (const p of state.problems) sel.append(el("option", { value: p.name }, `${p.name} (${p.kind})`));
  sel.addEventListener("change", () => pickLibrary(sel.value, ""));
  $("variant").addEventListener("change", () => pickLibrary(sel.value, $("variant").value));
  const first = state.problems.find((p) => p.name === (query.get("problem") || "dc_servo")) || state.problems[0];
  sel.value = first.name;
  await pickLibrary(first.name, "");
  document.body.dataset.ready = "1";
}

let picking = 0;
async function pickLibrary(name, variant) {
  const ref = variant ? `${name}:${variant}` : name;
  if (ref === state.ref && !state.inline) return; // already shown (a select fires change on the same value only when scripted)
  const token = ++picking;
  const entry = state.problems.find((p) => p.name === name);
  const vsel = $("variant");
  if (!variant) {
    vsel.replaceChildren(el("option", { value: "" }, "(base)"), ...(entry ? entry.variants : []).map((v) => el("option", { value: v }, v)));
  }
  vsel.value = variant;
  vsel.disabled = !entry || !entry.variants.length;
  const problem = await api(`/problems/${encodeURIComponent(name)}`);
  if (token !== picking) return; // a later pick won
  if (variant) for (const [path, value] of Object.entries(problem.variants[variant] || {})) setPath(problem, path, clone(value));
  state.ref = ref;
  state.inline = null;
  setProblem(problem);
}

function setProblem(problem) {
  state.base = problem;
  state.overrides = {};
  const desc = $("description");
  desc.classList.remove("open");
  const more = el("button", { type: "button", class: "more", onclick: () => { desc.classList.toggle("open"); more.textContent = desc.classList.contains("open") ? "less" : "more"; } }, "more");
  desc.replaceChildren(el("strong", {}, problem.title || problem.name), el("span", { class: "text" }, problem.description || ""), (problem.description || "").length > 220 ? more : null, problem.source ? el("small", { class: "source" }, `Source: ${problem.source}`) : null);
  state.form = new ProblemForm($("form"), state.schema, problem, onFieldChange);
  $("form-errors").replaceChildren();
  buttons();
  fire("problem");
  if (!state.current) scheduleRedraw();
}

async function openText(text, filename) {
  $("form-errors").replaceChildren();
  try {
    let doc;
    const t = text.trim();
    if (/\.json$/i.test(filename) || t.startsWith("{")) {
      try { doc = JSON.parse(t); } catch (err) { throw Object.assign(new Error(`not valid JSON: ${err.message}`), { detail: [] }); }
    } else {
      doc = await postJSON("/problems/parse", { toml: text });
    }
    const problem = await postJSON("/problems/validate", doc);
    state.inline = doc;
    state.ref = null;
    $("problem").value = "";
    $("variant").replaceChildren(el("option", { value: "" }, "(inline)"));
    $("variant").disabled = true;
    setProblem(problem);
    setStatus(`opened ${problem.name}${filename ? ` from ${filename}` : ""}`, "idle");
  } catch (err) {
    showErrors(err);
    setStatus("the problem has errors", "error");
  }
}

// ---------------------------------------------------------------- plots

// the rows of the main figure (outputs, inputs) and of the detail figures, from the names
// and units of the run (or the problem before a run)
function layoutSpec(view) {
  const problem = (view && view.problem) || state.base || {};
  const fromProblem = signalNames(problem);
  const names = (view && view.names) || fromProblem;
  const unitsOf = (group) => {
    if (view && view.units && view.units[group]) return view.units[group];
    const m = problem.model || {};
    const list = group === "inputs" ? (m.inputs || []).filter((x) => !x.kind || x.kind === "manipulated") : m[group] || [];
    return list.map((x) => (x && x.unit) || "");
  };
  const ctrl = problem.controller || {};
  const bounds = ctrl.bounds || {};
  const refs = (problem.simulation && problem.simulation.references) || {};
  const refKeys = Object.keys(refs);
  const withUnit = (name, unit) => (unit ? `${name} [${unit}]` : name);
  const uo = unitsOf("outputs"), ui = unitsOf("inputs"), us = unitsOf("states");
  const main = [
    ...(names.outputs || []).map((name, i) => ({ kind: "y", i, name, signal: name, title: withUnit(name, uo[i]), bound: (bounds.outputs || {})[name], ref: refKeys.length === 0 || refKeys.includes(name) })),
    ...(names.inputs || []).map((name, i) => ({ kind: "u", i, name, signal: name, title: withUnit(name, ui[i]), bound: (bounds.inputs || {})[name] })),
  ];
  const detail = [
    ...(names.inputs || []).map((name, i) => ({ kind: "du", i, name: `Δ${name}`, signal: name, title: withUnit(`Δ${name}`, ui[i] ? `${ui[i]}/step` : ""), bound: (bounds.input_rates || {})[name] })),
    { kind: "violation", name: "violation", title: "bound violation / slack" },
    { kind: "solve", name: "solve time", title: "solve time [ms]" },
    { kind: "iterations", name: "iterations", title: "iterations" },
  ];
  const states = (names.states || []).map((name, i) => ({ kind: "x", i, name, signal: name, title: withUnit(name, us[i]) }));
  return { main, detail, states, problem, stateNames: names.states || [] };
}

// per-step bound violation of the outputs and inputs (display only)
function violationOf(s, spec, view) {
  let v = 0;
  for (const row of spec.main) {
    const b = row.bound;
    if (!b) continue;
    const i = indexIn(view, row);
    if (i < 0) continue;
    const val = row.kind === "y" ? s.y[i] : s.u[i];
    if (val === null || val === undefined) continue;
    if (b.max !== null && b.max !== undefined) v = Math.max(v, val - b.max);
    if (b.min !== null && b.min !== undefined) v = Math.max(v, b.min - val);
  }
  return v;
}

// a row's signal in a run: by name, so runs of different problems (a linearized model and
// its nonlinear origin) overlay signal by signal; -1 when the run has no such signal
const GROUP = { y: "outputs", u: "inputs", du: "inputs", x: "states" };
function indexIn(view, row) {
  const names = view.names && view.names[GROUP[row.kind]];
  return names ? names.indexOf(row.signal) : row.i;
}

function seriesOf(view, row, spec) {
  const s = view.samples;
  const t = s.map((x) => x.t);
  const i = GROUP[row.kind] ? indexIn(view, row) : -1;
  if (GROUP[row.kind] && i < 0) return { t: [], v: [] };
  switch (row.kind) {
    case "y": return { t, v: s.map((x) => x.y[i]) };
    case "u": return { t, v: s.map((x) => x.u[i]) };
    case "x": return { t, v: s.map((x) => x.x[i]) };
    case "du": return { t, v: s.map((x, j) => (j === 0 ? null : x.u[i] - s[j - 1].u[i])) };
    case "violation": return { t, v: s.map((x) => violationOf(x, spec, view)) };
    case "solve": return { t, v: s.map((x) => (x.solve_time_s === null ? null : 1e3 * x.solve_time_s)) };
    case "iterations": return { t, v: s.map((x) => x.iterations) };
    default: return { t, v: [] };
  }
}

// the predictions of the sample at index j of a run, as (time, value) per row
function predictionOf(view, j, row, spec) {
  const s = view.samples[j];
  if (!s) return null;
  const c = spec.problem.controller || {};
  // the prediction's step: the horizon time over N when the problem sets one, else ts
  const ts = c.horizon_time && c.horizon ? c.horizon_time / c.horizon : view.ts || c.ts || 1;
  if (row.kind === "u" && s.predicted_u) return { t: s.predicted_u.map((_, i) => s.t + i * ts), v: s.predicted_u.map((u) => u[row.i]) };
  if (row.kind === "x" && s.predicted_x) return { t: s.predicted_x.map((_, i) => s.t + i * ts), v: s.predicted_x.map((x) => x[row.i]) };
  const si = row.kind === "y" && s.predicted_x ? spec.stateNames.indexOf(row.name) : -1;
  if (si >= 0 && spec.problem.kind !== "linear") return { t: s.predicted_x.map((_, i) => s.t + i * ts), v: s.predicted_x.map((x) => x[si]) };
  const C = spec.problem.kind === "linear" && spec.problem.model && spec.problem.model.C;
  if (row.kind === "y" && s.predicted_x && C && C[row.i] && C[row.i].length === s.predicted_x[0].length) {
    return { t: s.predicted_x.map((_, i) => s.t + i * ts), v: s.predicted_x.map((x) => C[row.i].reduce((a, c, n) => a + c * x[n], 0)) };
  }
  return null;
}

// where each figure keeps its prediction traces: a hover restyles only those
const predicted = new Map();

function predictionTraces(cur, rows, spec) {
  const j = state.hoverK !== null ? Math.min(state.hoverK, cur.samples.length - 1) : cur.samples.length - 1;
  const out = [];
  rows.forEach((row, r) => {
    const p = predictionOf(cur, j, row, spec);
    if (!p) return;
    out.push({
      x: p.t, y: p.v, yaxis: axisName(r), type: "scatter", mode: "lines+markers", name: `prediction at t = ${fmt(cur.samples[j].t)} s`,
      legendgroup: "prediction", showlegend: out.length === 0,
      line: { color: "#ff7f0e", width: 1.5, shape: row.kind === "u" ? "hv" : "linear" }, marker: { size: 3 }, meta: { run: cur.id, signal: row.name, kind: "prediction", k: cur.samples[j].k },
      hoverinfo: "skip",
    });
  });
  return out;
}

// a hover moved to another step: restyle the prediction traces in place when nothing else
// changed since the last full redraw (else redraw everything)
function redrawPredictions() {
  const cur = state.current;
  const views = [cur, ...state.overlays].filter(Boolean);
  const spec = layoutSpec(cur);
  const rowsOf = { "plot-main": spec.main, "plot-detail": spec.detail, "plot-states": spec.states };
  const jobs = [];
  for (const [div, rows] of Object.entries(rowsOf)) {
    if (div === "plot-states" && !$("states-box").open) continue;
    const p = predicted.get(div);
    if (!p || !cur || p.samples !== cur.samples.length || p.runs !== views.map((v) => v.id).join(",")) return redraw();
    const tr = predictionTraces(cur, rows, spec);
    if (tr.length !== p.count) return redraw();
    if (!tr.length) continue;
    const idx = tr.map((_, i) => p.first + i);
    jobs.push(Plotly.restyle(div, { x: tr.map((t) => t.x), y: tr.map((t) => t.y), name: tr.map((t) => t.name), meta: tr.map((t) => t.meta) }, idx));
  }
  expose();
  return Promise.all(jobs);
}

function axisName(i) { return i === 0 ? "y" : `y${i + 1}`; }
function axisKey(i) { return i === 0 ? "yaxis" : `yaxis${i + 1}`; }

// one plotly figure: rows stacked on a shared time axis
function figure(div, rows, views, spec, title) {
  const n = rows.length;
  const gap = n > 1 ? 0.035 : 0;
  const h = (1 - gap * (n - 1)) / Math.max(n, 1);
  const layout = {
    title: { text: title, font: { size: 14 }, x: 0, xanchor: "left" },
    height: Math.max(220, rowPx(n) * n + 90),
    margin: { t: 40, r: 24, b: 40, l: 72 },
    xaxis: { title: { text: "t [s]" }, anchor: axisName(n - 1), showspikes: true, spikemode: "across", spikethickness: 1 },
    hovermode: "x",
    legend: { orientation: "h", y: 1.0, yanchor: "bottom", x: 1, xanchor: "right", font: { size: 11 } },
    shapes: [],
    annotations: [],
    uirevision: title,
  };
  const traces = [];
  rows.forEach((row, r) => {
    const y0 = 1 - (r + 1) * h - r * gap;
    layout[axisKey(r)] = { domain: [Math.max(0, y0), Math.min(1, y0 + h)], title: { text: row.title, font: { size: 11 } }, zeroline: false, automargin: true };
    const b = row.bound;
    const yref = axisName(r);
    if (b && (b.min !== null && b.min !== undefined) && (b.max !== null && b.max !== undefined)) {
      layout.shapes.push({ type: "rect", xref: "paper", x0: 0, x1: 1, yref, y0: b.min, y1: b.max, fillcolor: "rgba(44,160,44,0.07)", line: { width: 0 }, layer: "below" });
    }
    for (const side of ["min", "max"]) {
      if (b && b[side] !== null && b[side] !== undefined) {
        layout.shapes.push({ type: "line", xref: "paper", x0: 0, x1: 1, yref, y0: b[side], y1: b[side], line: { color: "rgba(44,120,44,0.6)", width: 1, dash: "dash" } });
      }
    }
  });
  views.forEach((view, vi) => {
    const color = COLORS[vi % COLORS.length];
    const dash = vi === 0 ? "solid" : "dash";
    rows.forEach((row, r) => {
      const { t, v } = seriesOf(view, row, spec);
      const d = decimate(t, v, POINTS);
      const step = row.kind === "u" || row.kind === "du";
      traces.push({
        x: d.x, y: d.y, yaxis: axisName(r), type: "scatter", mode: "lines", name: view.label, legendgroup: view.id, showlegend: r === 0,
        line: { color, width: vi === 0 ? 1.8 : 1.4, dash, shape: step ? "hv" : "linear" },
        meta: { run: view.id, signal: row.name, kind: row.kind, decimated: d.decimated },
        hovertemplate: `${row.name}: %{y:.4g}<extra>${view.label}</extra>`,
      });
      if (row.kind === "y" && row.ref && view.samples.length && view.samples[0].ref && indexIn(view, row) >= 0) {
        const ri = indexIn(view, row);
        const rv = view.samples.map((s) => s.ref[ri]);
        const dr = decimate(t, rv, POINTS);
        traces.push({
          x: dr.x, y: dr.y, yaxis: axisName(r), type: "scatter", mode: "lines", name: "reference", legendgroup: "ref", showlegend: vi === 0 && r === 0,
          line: { color: "#555", width: 1, dash: "dot" }, meta: { run: view.id, signal: row.name, kind: "ref" }, hovertemplate: `ref: %{y:.4g}<extra></extra>`,
        });
      }
      if (row.kind === "violation" && view.samples.length && view.samples[0].info && "slack_max" in view.samples[0].info) {
        const sv = view.samples.map((s) => s.info.slack_max);
        const ds = decimate(t, sv, POINTS);
        traces.push({ x: ds.x, y: ds.y, yaxis: axisName(r), type: "scatter", mode: "lines", name: "max slack", showlegend: false, line: { color, width: 1, dash: "dot" }, meta: { run: view.id, signal: "slack_max", kind: "slack" }, hovertemplate: `slack: %{y:.3g}<extra>${view.label}</extra>` });
      }
    });
  });
  // the predictions at the hovered (or latest) step of the run shown
  const cur = views[0];
  if (cur && cur.samples.length) {
    const first = traces.length;
    traces.push(...predictionTraces(cur, rows, spec));
    predicted.set(div, { first, count: traces.length - first, runs: views.map((v) => v.id).join(","), samples: cur.samples.length });
    for (const ch of cur.changes || []) {
      layout.shapes.push({ type: "line", xref: "x", x0: ch.t, x1: ch.t, yref: "paper", y0: 0, y1: 1, line: { color: "#9467bd", width: 1.5, dash: "dot" } });
      layout.annotations.push({ x: ch.t, xref: "x", y: 1, yref: "paper", yanchor: "bottom", text: "retuned", showarrow: false, font: { size: 10, color: "#9467bd" }, hovertext: describeOverrides(ch.overrides) });
    }
  }
  const done = Plotly.react(div, traces, layout, PLOT_CONFIG);
  return { traces, done };
}

let pendingHover = false;
function schedulePredictions() {
  if (pendingHover) return;
  pendingHover = true;
  requestAnimationFrame(() => {
    pendingHover = false;
    if (pending) return; // a full redraw is coming anyway
    redrawPredictions();
  });
}

let pending = false;
function scheduleRedraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => {
    pending = false;
    redraw();
  });
}

function redraw() {
  const t0 = performance.now();
  const views = [state.current, ...state.overlays].filter(Boolean);
  const spec = layoutSpec(state.current);
  const figs = [
    figure("plot-main", spec.main, views, spec, "Outputs and inputs"),
    figure("plot-detail", spec.detail, views, spec, "Input rates, constraints and solver"),
    $("states-box").open ? figure("plot-states", spec.states, views, spec, "States (with the prediction at the hovered step)") : (predicted.delete("plot-states"), { traces: [], done: null }),
  ];
  const ms = performance.now() - t0;
  const n = state.current ? state.current.samples.length : 0;
  state.redraws.push({ samples: n, ms, points: figs[0].traces.reduce((a, tr) => a + tr.x.length, 0) });
  if (state.redraws.length > 500) state.redraws.shift();
  metricsTable(views);
  downloads();
  expose();
  return Promise.all(figs.map((f) => f.done).filter(Boolean));
}

// for benchmarks (benchmarks/studio_plot.py): the time of one full redraw of the figures,
// until the browser has painted it, and of a hover that redraws the predictions
window.studioDebug = {
  showRun,
  async timeRedraw(hoverK = null) {
    const t0 = performance.now();
    if (hoverK !== null) {
      state.hoverK = hoverK;
      await redrawPredictions();
    } else await redraw();
    await new Promise((res) => requestAnimationFrame(() => setTimeout(res, 0)));
    return performance.now() - t0;
  },
};

function expose() {
  const cur = state.current;
  const pick = (kind) => (cur ? layoutSpec(cur).main.filter((r) => r.kind === kind).map((r) => ({ name: r.name, ...(() => { const s = seriesOf(cur, r, layoutSpec(cur)); return { x: s.t, y: s.v }; })() })) : []);
  window.studio = {
    run: cur ? cur.id : null,
    status: cur ? cur.status : null,
    samples: cur ? cur.samples.length : 0,
    outputs: pick("y"),
    inputs: pick("u"),
    changes: cur ? cur.changes : [],
    overlays: state.overlays.map((v) => ({ id: v.id, samples: v.samples.length, status: v.status })),
    overrides: { ...state.overrides },
    hoverK: state.hoverK,
    redraws: state.redraws,
  };
}

function hover(ev) {
  const cur = state.current;
  if (!cur || !ev.points || !ev.points.length) return;
  const t = ev.points[0].x;
  const s = cur.samples;
  let lo = 0, hi = s.length - 1;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (s[mid].t < t) lo = mid + 1;
    else hi = mid;
  }
  if (lo > 0 && Math.abs(s[lo - 1].t - t) < Math.abs(s[lo].t - t)) lo -= 1;
  if (state.hoverK !== lo) {
    state.hoverK = lo;
    schedulePredictions();
  }
}

// ---------------------------------------------------------------- metrics, downloads, runs list

const METRICS = [
  ["cost", "closed-loop cost"],
  ["max_violation", "max violation"],
  ["settling_time_s", "settling time [s]"],
  ["steady_state_error", "steady-state error"],
  ["solve_time_p50_s", "solve p50 [ms]", 1e3],
  ["solve_time_p95_s", "solve p95 [ms]", 1e3],
  ["iterations_mean", "iterations (mean)"],
];

function solverOf(problem) {
  return problem && problem.controller ? problem.controller.solver || "" : "";
}

function metricsTable(views) {
  const table = $("metrics");
  if (!views.length) { table.replaceChildren(); return; }
  const head = el("tr", {}, el("th", {}, "run"), el("th", {}, "solver"), el("th", {}, "status"), el("th", {}, "steps"), ...METRICS.map(([, title]) => el("th", {}, title)));
  const rows = views.map((v, i) => el("tr", { dataset: { run: v.id } },
    el("td", {}, el("span", { class: "swatch", style: `background:${COLORS[i % COLORS.length]}` }), v.label, v.parent ? el("small", { class: "hint" }, ` ← ${v.parent.slice(0, 6)}`) : null),
    el("td", {}, solverOf(v.problem)),
    el("td", { class: `st-${v.status}` }, v.status),
    el("td", {}, String(v.samples.length)),
    ...METRICS.map(([key, , scale]) => el("td", { dataset: { metric: key } }, v.metrics && v.metrics[key] !== undefined && v.metrics[key] !== null ? fmt(v.metrics[key] * (scale || 1)) : "—"))));
  table.replaceChildren(el("thead", {}, head), el("tbody", {}, rows));
}

function downloads() {
  const cur = state.current;
  const box = $("downloads");
  if (!cur) { box.replaceChildren(); return; }
  const base = `/api/runs/${cur.id}`;
  const links = [
    el("a", { href: `${base}/trajectory?format=csv`, download: `${cur.id}.csv`, id: "dl-csv" }, "trajectory CSV"),
    el("a", { href: `${base}/trajectory?format=parquet`, download: `${cur.id}.parquet`, id: "dl-parquet" }, "Parquet"),
    el("a", { href: `${base}/trajectory`, download: `${cur.id}.json`, id: "dl-json" }, "JSON"),
    el("a", { href: "#", id: "dl-problem", onclick: (e) => { e.preventDefault(); saveProblem(cur); } }, "problem as run"),
    el("a", { href: `${base}/recording.rrd`, download: `${cur.id}.rrd`, id: "dl-rrd" }, "rerun recording (.rrd)"),
  ];
  // the C bundle, for the controllers solvers.codegen exports (EXPORTERS there)
  const p = cur.problem || {};
  const exportable = { linear: ["osqp"], nonlinear: ["sqp_rti", "cgmres"] }[p.kind] || [];
  if (DONE.has(cur.status) && cur.samples.length && exportable.includes(solverOf(p)) && (p.controller || {}).mode !== "ocp") {
    links.push(el("a", { href: `${base}/export.zip`, download: "", id: "dl-c" }, "C code bundle (.zip)"));
  }
  box.replaceChildren(el("span", {}, "Download: "), ...links.flatMap((a, i) => (i ? [" · ", a] : [a])));
}

function saveProblem(view) {
  const blob = new Blob([JSON.stringify(view.problem, null, 2)], { type: "application/json" });
  const a = el("a", { href: URL.createObjectURL(blob), download: `${(view.problem && view.problem.name) || "problem"}-${view.id}.json` });
  document.body.append(a);
  a.click();
  a.remove();
}

async function refreshRuns() {
  let data;
  try { data = await api("/runs?limit=100"); } catch { return; }
  const table = $("runs-table");
  const head = el("tr", {}, el("th", {}, ""), el("th", {}, "run"), el("th", {}, "problem"), el("th", {}, "status"), el("th", {}, "created"), el("th", {}, "parent"), el("th", {}, "batch"), el("th", {}, "steps"), el("th", {}, "cost"), el("th", {}, "solve p95 [ms]"), el("th", {}, ""));
  const shown = new Set([state.current && state.current.id, ...state.overlays.map((v) => v.id)]);
  const rows = data.runs.map((r) => el("tr", { dataset: { run: r.id } },
    el("td", {}, el("input", { type: "checkbox", class: "pick", value: r.id, checked: shown.has(r.id) })),
    el("td", { class: "mono" }, r.id.slice(0, 8)),
    el("td", {}, r.problem_ref || r.problem_name),
    el("td", { class: `st-${r.status}` }, r.status),
    el("td", {}, (r.created_at || "").replace("T", " ").slice(0, 19)),
    el("td", { class: "mono" }, r.parent ? r.parent.slice(0, 8) : ""),
    el("td", { class: "mono" }, r.batch_id ? `${r.batch_id.slice(0, 6)} #${r.batch_index}` : ""),
    el("td", {}, String(r.n_samples ?? "")),
    el("td", {}, r.metrics ? fmt(r.metrics.cost) : "—"),
    el("td", {}, r.metrics && r.metrics.solve_time_p95_s !== undefined ? fmt(1e3 * r.metrics.solve_time_p95_s) : "—"),
    el("td", {}, el("button", { type: "button", class: "show", onclick: () => showRun(r.id) }, "show"))));
  table.replaceChildren(el("thead", {}, head), el("tbody", {}, rows));
  $("runs-count").textContent = `${data.total} runs`;
}

async function showRun(id) {
  const view = await loadRun(id);
  if (state.current && state.current.ws && !DONE.has(state.current.status)) state.current.ws.close();
  state.current = view;
  state.overlays = state.overlays.filter((v) => v.id !== id);
  state.hoverK = null;
  setStatus(view.status, view.status === "succeeded" ? "succeeded" : DONE.has(view.status) ? "failed" : "running");
  buttons();
  fire("run", id);
  tab("tune");
  scheduleRedraw();
}

async function overlay(ids) {
  const keep = ids.filter((id) => !state.current || id !== state.current.id);
  if (!state.current && ids.length) {
    await showRun(ids[0]);
    return overlay(ids.slice(1));
  }
  const have = new Map(state.overlays.map((v) => [v.id, v]));
  state.overlays = await Promise.all(keep.map((id) => have.get(id) || loadRun(id)));
  tab("tune");
  scheduleRedraw();
  refreshRuns();
}

// ---------------------------------------------------------------- tabs and wiring

function tab(name) {
  for (const b of document.querySelectorAll("#tabs button")) b.classList.toggle("active", b.dataset.tab === name);
  for (const s of document.querySelectorAll("main > .tab")) s.classList.toggle("active", s.id === `tab-${name}`);
  if (name === "runs") refreshRuns();
  // plotly sizes hidden plots at zero width: resize after the tab shows
  requestAnimationFrame(() => { for (const d of document.querySelectorAll(`#tab-${name} .js-plotly-plot`)) Plotly.Plots.resize(d); });
}

// set override values in the Tune form (a search's best settings): the form shows them, the
// next run uses them
function applyOverrides(values) {
  const merged = { ...state.overrides, ...values };
  const shown = clone(state.base);
  for (const [path, value] of Object.entries(merged)) setPath(shown, path, clone(value));
  state.form = new ProblemForm($("form"), state.schema, shown, onFieldChange);
  state.overrides = merged;
  buttons();
  fire("problem");
  expose();
  tab("tune");
  setStatus(`applied ${Object.keys(values).length} setting${Object.keys(values).length === 1 ? "" : "s"}: ${Object.entries(values).map(([p, v]) => `${p} = ${typeof v === "number" ? Number(v.toPrecision(4)) : JSON.stringify(v)}`).join(", ")}`, "idle");
}

const ctx = {
  problemRef,
  applyOverrides,
  overrides: () => ({ ...state.overrides }),
  problem: () => state.base,
  onProblemChange: (cb) => state.listeners.problem.push(cb),
  currentRun: () => (state.current ? state.current.id : null),
  onRunChange: (cb) => state.listeners.run.push(cb),
  overlay,
  showRun,
};

function wire() {
  $("plots").append(el("div", { id: "plot-main", class: "plot" }), el("div", { id: "plot-detail", class: "plot" }), el("details", { id: "states-box" }, el("summary", {}, "States and predicted states"), el("div", { id: "plot-states", class: "plot" })));
  $("run").addEventListener("click", () => startRun(null));
  $("restart").addEventListener("click", () => startRun(state.current ? state.current.id : null));
  $("cancel").addEventListener("click", async () => {
    if (!state.current) return;
    try { await api(`/runs/${state.current.id}`, { method: "DELETE" }); } catch (err) { setStatus(err.message, "error"); }
  });
  $("upload").addEventListener("change", async (e) => {
    const f = e.target.files[0];
    if (f) openText(await f.text(), f.name);
    e.target.value = "";
  });
  $("load-source").addEventListener("click", () => openText($("source").value, ""));
  for (const b of document.querySelectorAll("#tabs button")) b.addEventListener("click", () => tab(b.dataset.tab));
  $("runs-refresh").addEventListener("click", refreshRuns);
  $("runs-overlay").addEventListener("click", () => overlay([...document.querySelectorAll("#runs-table input.pick:checked")].map((c) => c.value)));
  $("runs-clear").addEventListener("click", () => { state.overlays = []; scheduleRedraw(); refreshRuns(); });
  for (const id of ["plot-main", "plot-detail", "plot-states"]) {
    const div = $(id);
    Plotly.newPlot(div, [], { height: 200 }, PLOT_CONFIG).then(() => div.on("plotly_hover", hover));
  }
  $("states-box").addEventListener("toggle", () => { if ($("states-box").open) redraw(); });
  mountBatches($("batches"), ctx);
  mountAnalyses($("analyses"), ctx);
  import("./view3d.js")
    .then((m) => m.mountView3d($("view3d"), ctx))
    .catch((err) => { $("view3d").textContent = `The 3-D view is not available: ${err.message}`; });
}

wire();
loadLibrary().catch((err) => { console.error(err.stack); setStatus(`cannot load the library: ${err.message}`, "error"); });
