// The Batches panel: a sweep editor (grid or random over any override path, or a tuning
// search that minimizes a metric under constraints; the current problem's weights are
// suggested), launch (POST /api/batches), a progress bar (polling GET /api/batches/{id}),
// the metrics table, a scatter plot of two chosen columns, the CSV download, cancel, and
// "overlay selected members" in the Tune tab's plots. A search also gets its evidence: the
// best trial against the baseline ("apply to the Tune form"), a convergence plot and the
// table of trials with their objective, constraint metrics and feasibility.
// Plain ES module, no build step; mountBatches is called once by studio.js.

import { api, postJSON, sleep, el, fmt, PLOT_CONFIG, COLORS } from "./api.js";

// ----------------------------------------------------------------- helpers (pure)

// split "0.1, [1, 2], 3" at the commas outside brackets, braces and quotes
export function splitValues(text) {
  const out = [];
  let depth = 0, quote = null, cur = "";
  for (const ch of text) {
    if (quote) { cur += ch; if (ch === quote) quote = null; continue; }
    if (ch === '"' || ch === "'") quote = ch;
    else if (ch === "[" || ch === "{") depth++;
    else if (ch === "]" || ch === "}") depth--;
    if (ch === "," && depth === 0) { out.push(cur); cur = ""; continue; }
    cur += ch;
  }
  out.push(cur);
  return out.map((s) => s.trim()).filter((s) => s !== "");
}

// a typed value: JSON when it parses (numbers, lists, true/false/null), a string otherwise,
// so the server names the field of a bad value
export function parseValue(s) {
  try { return JSON.parse(s); } catch { return s.replace(/^'(.*)'$/, "$1"); }
}

const numberOr = (s) => {
  const t = String(s).trim();
  const v = Number(t);
  return t !== "" && Number.isFinite(v) ? v : t;
};

// the value at a dotted path of a problem JSON (list indices as numbers), undefined if none
export function valueAt(obj, path) {
  let cur = obj;
  for (const part of path.split(".")) {
    if (cur === null || typeof cur !== "object") return undefined;
    cur = Array.isArray(cur) ? cur[Number(part)] : cur[part];
  }
  return cur;
}

// suggested sweep paths of a problem: every numeric weight (list elements one by one, with
// the signal they weigh), then the horizon and the sample time
export function suggestPaths(problem) {
  if (!problem || !problem.controller) return [];
  const model = problem.model || {};
  const outputs = (model.outputs || []).map((s) => s.name);
  const mv = (model.inputs || []).filter((s) => !s.kind || s.kind === "manipulated").map((s) => s.name);
  const states = (model.states || []).map((s) => s.name);
  const names = { outputs, terminal: outputs, inputs: mv, input_rates: mv, states };
  const out = [];
  for (const [key, w] of Object.entries(problem.controller.weights || {})) {
    if (Array.isArray(w)) {
      w.forEach((v, i) => {
        if (typeof v !== "number") return;
        const sig = names[key] && names[key].length === w.length ? names[key][i] : `#${i}`;
        out.push({ path: `controller.weights.${key}.${i}`, label: `${key} weight of ${sig}`, value: v });
      });
    } else if (typeof w === "number") {
      out.push({ path: `controller.weights.${key}`, label: `${key} weight`, value: w });
    }
  }
  for (const key of ["horizon", "control_horizon", "ts"]) {
    const v = problem.controller[key];
    if (typeof v === "number") out.push({ path: `controller.${key}`, label: key.replace("_", " "), value: v });
  }
  return out;
}

// metric names a run of the problem reports (the objective's and constraints' choices)
export function metricNames(problem) {
  const out = ["iae", "settling_time_s", "steady_state_error", "input_tv", "max_violation", "cost", "solve_time_p95_s", "iterations_mean"];
  const model = (problem && problem.model) || {};
  for (const s of model.outputs || []) out.push(`iae.${s.name}`, `settling_time_s.${s.name}`, `steady_state_error.${s.name}`);
  for (const s of model.inputs || []) out.push(`input_tv.${s.name}`);
  return out;
}

// four grid values around a current value v (v/2, v, 2v, 4v; integers for integer fields)
function defaultGrid(v, path) {
  if (typeof v !== "number") return "";
  if (/horizon$/.test(path)) return [Math.max(1, Math.round(v / 2)), v, 2 * v, 4 * v].join(", ");
  if (v === 0) return "0, 0.1, 1, 10";
  return [v / 2, v, 2 * v, 4 * v].map((x) => Number(x.toPrecision(6))).join(", ");
}

const FINISHED = new Set(["succeeded", "failed", "cancelled", "interrupted", "timeout"]);
const NON_METRIC = new Set(["index", "id", "status"]);
const short = (id) => String(id).slice(0, 8);
const cellText = (v) => (v !== null && typeof v === "object" ? JSON.stringify(v) : fmt(v));

// ----------------------------------------------------------------- the panel

export function mountBatches(root, ctx) {
  root.classList.add("panel", "batches-panel");
  const state = {
    mode: "grid",
    rows: [],            // sweep rows: {path, values, low, high, log, errorEl, ...}
    batch: null,         // the last GET /api/batches/{id}
    id: null,
    polling: 0,          // a token: a newer launch stops an older poll
    selected: new Set(), // member run ids
    touched: false,      // the user edited the sweep (do not reset it on problem change)
    picked: false,       // the user chose the scatter's columns (keep them)
  };
  window.studioBatches = { batch: null, table: null, scatter: null };

  // ---- the sweep editor
  const datalist = el("datalist", { id: "batch-paths" });
  const modeSel = el("select", { id: "batch-mode", "aria-label": "sweep type" },
    el("option", { value: "grid" }, "grid (every combination)"),
    el("option", { value: "random" }, "random (uniform samples)"),
    el("option", { value: "search" }, "search (tune: minimize a metric)"));
  const rowsBox = el("div", { id: "batch-rows", class: "sweep-rows" });
  const samples = el("input", { id: "batch-samples", type: "number", min: "1", value: "8", class: "num" });
  const seed = el("input", { id: "batch-seed", type: "number", value: "0", class: "num" });
  const randomOpts = el("div", { class: "sweep-random", hidden: true },
    el("label", {}, "samples ", samples), el("label", {}, "seed ", seed),
    el("span", { class: "field-error", dataset: { for: "sweep.samples sweep.seed sweep.log" } }));
  // ---- search options and the objective
  const trials = el("input", { id: "search-trials", type: "number", min: "1", value: "30", class: "num" });
  const method = el("select", { id: "search-method", "aria-label": "search method" },
    el("option", { value: "tpe" }, "TPE (model-based)"), el("option", { value: "random" }, "random search"));
  const sseed = el("input", { id: "search-seed", type: "number", value: "0", class: "num" });
  const parallel = el("input", { id: "search-parallel", type: "number", min: "1", placeholder: "workers", class: "num" });
  const searchOpts = el("div", { class: "sweep-random search-only" },
    el("label", {}, "trials ", trials), el("label", {}, "method ", method), el("label", {}, "seed ", sseed),
    el("label", { title: "trials per generation; the same seed and parallel give the same proposals" }, "parallel ", parallel),
    el("span", { class: "field-error", id: "search-options-error" }));
  const metrics = el("datalist", { id: "batch-metrics" });
  const objMetric = el("input", { id: "objective-metric", type: "text", list: "batch-metrics", value: "iae", spellcheck: "false", "aria-label": "objective metric" });
  const consBox = el("div", { id: "objective-constraints" });
  const addCons = el("button", { type: "button", id: "objective-add", class: "link" }, "+ add a constraint");
  const objError = el("div", { class: "field-error", id: "objective-error" });
  const objective = el("div", { class: "objective search-only" },
    el("div", { class: "row" }, el("label", {}, "minimize ", objMetric)),
    el("div", { class: "small muted" }, "subject to"), consBox, addCons, objError, metrics);
  const cons = [];
  function addConstraint(metric = "", op = "max", value = "") {
    const c = {};
    c.metric = el("input", { type: "text", class: "path", list: "batch-metrics", value: metric, spellcheck: "false", "aria-label": "constraint metric" });
    c.op = el("select", { "aria-label": "bound" }, el("option", { value: "max" }, "≤"), el("option", { value: "min" }, "≥"));
    c.op.value = op;
    c.value = el("input", { type: "text", class: "num", value, "aria-label": "bound value" });
    c.remove = el("button", { type: "button", class: "icon", title: "remove this constraint", "aria-label": "remove" }, "×");
    c.el = el("div", { class: "constraint-row" }, c.metric, c.op, c.value, c.remove);
    c.remove.addEventListener("click", () => { cons.splice(cons.indexOf(c), 1); c.el.remove(); });
    cons.push(c);
    consBox.append(c.el);
    return c;
  }
  addCons.addEventListener("click", () => addConstraint().metric.focus());

  const addBtn = el("button", { type: "button", id: "batch-add", class: "link" }, "+ add a path");
  const launchBtn = el("button", { type: "button", id: "batch-launch", class: "primary" }, "Launch sweep");
  const cancelBtn = el("button", { type: "button", id: "batch-cancel", disabled: true }, "Cancel");
  const countEl = el("span", { id: "batch-count", class: "muted" });
  const errorsEl = el("ul", { id: "batch-errors", class: "errors", role: "alert" });
  const problemEl = el("div", { id: "batch-problem", class: "muted small" });

  const editor = el("section", { class: "card sweep-editor" },
    el("h3", {}, "Sweep"),
    problemEl,
    el("div", { class: "row" }, el("label", {}, "Type ", modeSel)),
    el("div", { class: "sweep-head", id: "batch-head" }),
    rowsBox, datalist,
    el("div", { class: "row" }, addBtn),
    randomOpts,
    searchOpts,
    objective,
    el("p", { class: "hint small search-only" },
      "Each trial's settings are proposed from the metrics of the trials before it (Optuna's TPE after a random start, or random search), ",
      "one generation of 'parallel' trials at a time. Member 0 is the problem as given, for comparison. ",
      "Metrics: iae, settling_time_s, steady_state_error (per output as name.<output>), input_tv, max_violation, cost, solve_time_p95_s, ..."),
    el("p", { class: "hint small grid-only" },
      "Values are comma-separated; each may be JSON (a list such as [0.1, 0] for a whole weight vector). ",
      "Every combination of the paths' values is one member."),
    el("p", { class: "hint small random-only" },
      "Each member draws every path uniformly from [low, high] (log-uniformly when ticked); the seed makes the draw repeatable."),
    el("p", { class: "hint small" },
      "Paths are the override paths of docs/problem-format.md; the Tune form's edits apply to every member."),
    el("div", { class: "row actions" }, launchBtn, cancelBtn, countEl),
    errorsEl);

  // ---- progress, table, scatter
  const bar = el("div", { class: "bar-fill" });
  const progressText = el("span", { id: "batch-progress-text" }, "no batch yet");
  const progress = el("div", { id: "batch-progress", class: "progress", role: "progressbar", "aria-valuemin": "0", "aria-valuemax": "1", "aria-valuenow": "0" }, bar);
  const csvLink = el("a", { id: "batch-csv", class: "button", download: "batch.csv", hidden: true }, "Download CSV");
  const overlayBtn = el("button", { type: "button", id: "batch-overlay", disabled: true }, "Overlay selected in Tune");
  const selectBest = el("button", { type: "button", id: "batch-select-best", disabled: true, title: "select the member of the lowest cost" }, "Select lowest cost");
  const table = el("table", { id: "batch-table", class: "grid batch-table" });
  const xSel = el("select", { id: "batch-x", "aria-label": "x column" });
  const ySel = el("select", { id: "batch-y", "aria-label": "y column" });
  const scatter = el("div", { id: "batch-scatter", class: "plot scatter" });
  const emptyNote = el("p", { class: "empty muted" }, "Launch a sweep: every member is an ordinary run; its metrics appear here as it finishes.");

  const results = el("section", { class: "card batch-results" },
    el("div", { class: "row spread" },
      el("h3", {}, "Members"),
      el("div", { class: "row" }, selectBest, overlayBtn, csvLink)),
    el("div", { class: "progress-row" }, progress, progressText),
    emptyNote,
    el("div", { class: "table-wrap" }, table));
  const plotCard = el("section", { class: "card batch-plot", hidden: true },
    el("div", { class: "row spread" },
      el("h3", {}, "Scatter"),
      el("div", { class: "row" }, el("label", {}, "x ", xSel), el("label", {}, "y ", ySel))),
    scatter);

  // ---- a search's evidence
  const applyBtn = el("button", { type: "button", id: "search-apply", class: "primary", disabled: true, title: "set the best trial's settings in the Tune form" }, "Apply best to the Tune form");
  const summary = el("p", { id: "search-summary" });
  const bestBox = el("table", { id: "search-best", class: "grid small" });
  const convergence = el("div", { id: "search-convergence", class: "plot convergence" });
  const evidenceTable = el("table", { id: "search-evidence", class: "grid batch-table" });
  const searchCard = el("section", { class: "card search-results", hidden: true },
    el("div", { class: "row spread" }, el("h3", {}, "Search"), applyBtn),
    summary, bestBox, convergence,
    el("h4", {}, "Evidence"), el("div", { class: "table-wrap" }, evidenceTable));

  root.replaceChildren(el("div", { class: "batches-layout" }, editor, el("div", { class: "batches-main" }, searchCard, results, plotCard)));
  new ResizeObserver(() => { if (convergence.offsetWidth && convergence.data) Plotly.Plots.resize(convergence); }).observe(convergence);
  // a plot drawn while its tab was hidden has the wrong size: resize it when it shows
  new ResizeObserver(() => { if (scatter.offsetWidth && scatter.data) Plotly.Plots.resize(scatter); }).observe(scatter);

  // ---- sweep rows
  function addRow(path = "", values = "", low = "", high = "") {
    const r = {};
    r.path = el("input", { type: "text", class: "path", list: "batch-paths", placeholder: "controller.weights.outputs.0", value: path, spellcheck: "false", "aria-label": "override path" });
    r.values = el("input", { type: "text", class: "values", placeholder: "0.05, 0.1, 0.2, 0.4", value: values, spellcheck: "false", "aria-label": "values" });
    r.low = el("input", { type: "text", class: "num low", placeholder: "low", value: low, "aria-label": "low" });
    r.high = el("input", { type: "text", class: "num high", placeholder: "high", value: high, "aria-label": "high" });
    r.log = el("input", { type: "checkbox", class: "log", "aria-label": "log-uniform" });
    r.int = el("input", { type: "checkbox", class: "int", "aria-label": "integer" });
    if (/horizon$/.test(path)) r.int.checked = true;
    r.current = el("span", { class: "current muted small" });
    r.error = el("div", { class: "field-error" });
    r.remove = el("button", { type: "button", class: "icon", title: "remove this path", "aria-label": "remove" }, "×");
    r.grid = el("span", { class: "grid-only" }, r.values);
    r.rand = el("span", { class: "random-only" }, r.low, r.high, el("label", { class: "small" }, r.log, " log"),
      el("label", { class: "small search-only" }, r.int, " int"));
    r.el = el("div", { class: "sweep-row" },
      el("div", { class: "sweep-line" }, r.path, r.grid, r.rand, r.remove),
      r.current, r.error);
    r.path.addEventListener("input", () => {
      state.touched = true;
      showCurrent(r);
      // a suggestion picked into an empty row: values around the current one
      if (suggestions.some((s) => s.path === r.path.value.trim())) prefill(r);
      r.int.checked = /horizon$/.test(r.path.value.trim());
      updateCount();
    });
    for (const i of [r.values, r.low, r.high]) i.addEventListener("input", () => { state.touched = true; updateCount(); });
    r.remove.addEventListener("click", () => {
      state.rows = state.rows.filter((x) => x !== r);
      r.el.remove();
      state.touched = true;
      updateCount();
    });
    state.rows.push(r);
    rowsBox.append(r.el);
    showCurrent(r);
    applyMode();
    return r;
  }

  function currentValue(path) {
    const o = ctx.overrides ? ctx.overrides() || {} : {};
    if (path in o) return o[path];
    return valueAt(ctx.problem ? ctx.problem() : null, path);
  }

  function showCurrent(r) {
    const p = r.path.value.trim();
    const v = p ? currentValue(p) : undefined;
    const sug = suggestions.find((s) => s.path === p);
    r.current.textContent = v === undefined ? (p ? "not in the current problem (the server will say if it is valid)" : "")
      : `${sug ? sug.label + ": " : ""}now ${cellText(v)}`;
  }

  // a suggested path chosen into an empty row: fill in values around the current one
  function prefill(r) {
    const p = r.path.value.trim();
    const v = currentValue(p);
    if (typeof v !== "number") return;
    if (!r.values.value.trim()) r.values.value = defaultGrid(v, p);
    if (!r.low.value.trim() && !r.high.value.trim()) {
      r.low.value = String(v === 0 ? 0 : Number((v / 10).toPrecision(6)));
      r.high.value = String(v === 0 ? 1 : Number((v * 10).toPrecision(6)));
    }
    updateCount();
  }

  function applyMode() {
    state.mode = modeSel.value;
    root.dataset.mode = state.mode;
    randomOpts.hidden = state.mode !== "random";
    root.dataset.search = state.mode === "search" ? "1" : "";
    renderHead();
    updateCount();
  }

  function renderHead() {
    const head = root.querySelector("#batch-head");
    head.replaceChildren(el("span", {}, "path"), state.mode === "grid"
      ? el("span", {}, "values")
      : el("span", {}, "low, high"));
  }

  // the sweep body as the server expects it
  function sweepBody() {
    const rows = state.rows.filter((r) => r.path.value.trim());
    if (state.mode === "grid") {
      const grid = {};
      for (const r of rows) grid[r.path.value.trim()] = splitValues(r.values.value).map(parseValue);
      return { type: "grid", grid };
    }
    const ranges = {}, log = [], integer = [];
    for (const r of rows) {
      const p = r.path.value.trim();
      ranges[p] = [numberOr(r.low.value), numberOr(r.high.value)];
      if (r.log.checked) log.push(p);
      if (r.int.checked) integer.push(p);
    }
    if (state.mode === "search") {
      const out = { type: "search", ranges, log, integer, trials: numberOr(trials.value), method: method.value, seed: numberOr(sseed.value) };
      if (String(parallel.value).trim()) out.parallel = numberOr(parallel.value);
      return out;
    }
    return { type: "random", ranges, samples: numberOr(samples.value), seed: numberOr(seed.value), log };
  }

  function objectiveBody() {
    return {
      metric: objMetric.value.trim(),
      constraints: cons.filter((c) => c.metric.value.trim()).map((c) => ({ metric: c.metric.value.trim(), [c.op.value]: numberOr(c.value.value) })),
    };
  }

  function updateCount() {
    const s = sweepBody();
    const n = s.type === "grid"
      ? (Object.keys(s.grid).length ? Object.values(s.grid).reduce((a, v) => a * v.length, 1) : 0)
      : s.type === "search" ? (Object.keys(s.ranges).length && typeof s.trials === "number" ? s.trials + 1 : 0)
      : (Object.keys(s.ranges).length && typeof s.samples === "number" ? s.samples : 0);
    countEl.textContent = n ? `${n} member${n === 1 ? "" : "s"}` : "no members yet";
  }

  // ---- errors from a 422: next to the row whose path they name, the rest in the list
  function clearErrors() {
    errorsEl.replaceChildren();
    for (const r of state.rows) { r.error.textContent = ""; r.el.classList.remove("invalid"); }
    root.querySelectorAll(".sweep-random .field-error").forEach((e) => { e.textContent = ""; });
    objError.textContent = "";
  }

  function rowFor(path) {
    const rows = state.rows.filter((r) => r.path.value.trim());
    return rows.find((r) => path === r.path.value.trim())
      || rows.find((r) => path.startsWith(r.path.value.trim() + "."))
      || rows.find((r) => r.path.value.trim().startsWith(path + "."));
  }

  function showErrors(err, sweep) {
    clearErrors();
    const detail = err.detail && err.detail.length ? err.detail : [{ path: "", message: err.message }];
    let members = null;
    if (sweep.type === "grid") {
      const paths = Object.keys(sweep.grid);
      members = (i) => {  // member i of the Cartesian product, as the server builds it
        const pick = [];
        let k = i;
        for (let j = paths.length - 1; j >= 0; j--) {
          const vals = sweep.grid[paths[j]];
          pick[j] = vals[k % vals.length];
          k = Math.floor(k / vals.length);
        }
        return Object.fromEntries(paths.map((p, j) => [p, pick[j]]));
      };
    }
    for (const d of detail) {
      const path = d.path || "";
      let m, row = null, text = d.message;
      if ((m = /^sweep\.(?:grid|ranges)\.(.+?)(?:\.(\d+))?$/.exec(path))) {
        row = rowFor(m[1]) || rowFor(path.slice(path.indexOf(".", 6) + 1));
      } else if ((m = /^sweep\.members\.(\d+)(?:\.(.*))?$/.exec(path))) {
        const i = Number(m[1]);
        row = m[2] ? rowFor(m[2]) : null;
        const o = members ? members(i) : null;
        const what = o ? Object.entries(o).map(([p, v]) => `${p} = ${JSON.stringify(v)}`).join(", ") : "";
        text = `member ${i}${what ? ` (${what})` : ""}${m[2] && !row ? ` at ${m[2]}` : ""}: ${d.message}`;
      } else if (/^sweep\.(samples|seed|log|trials|method|parallel|integer|startup)/.test(path)) {
        const slot = sweep.type === "search" ? root.querySelector("#search-options-error") : root.querySelector(".sweep-random .field-error");
        slot.textContent = `${path.slice(6)}: ${d.message}`;
        continue;
      } else if (path.startsWith("objective")) {
        const m2 = /^objective\.constraints\.(\d+)/.exec(path);
        if (m2 && cons.filter((c) => c.metric.value.trim())[Number(m2[1])]) cons.filter((c) => c.metric.value.trim())[Number(m2[1])].el.classList.add("invalid");
        objError.textContent = objError.textContent ? `${objError.textContent}; ${path}: ${d.message}` : `${path}: ${d.message}`;
        continue;
      }
      if (row) {
        row.error.textContent = row.error.textContent ? `${row.error.textContent}; ${text}` : text;
        row.el.classList.add("invalid");
      } else {
        const where = path === "" ? "" : path.startsWith("sweep") || path === "problem" ? `${path}: ` : `${path} (the Tune form): `;
        errorsEl.append(el("li", { dataset: { path } }, where + text));
      }
    }
  }

  // ---- launch, poll, cancel
  async function launch() {
    clearErrors();
    const sweep = sweepBody();
    const body = { problem: ctx.problemRef(), overrides: (ctx.overrides && ctx.overrides()) || {}, sweep };
    if (sweep.type === "search") body.objective = objectiveBody();
    for (const c of cons) c.el.classList.remove("invalid");
    launchBtn.disabled = true;
    let created;
    try {
      created = await postJSON("/batches", body);
    } catch (err) {
      showErrors(err, sweep);
      launchBtn.disabled = false;
      return;
    }
    state.id = created.id;
    state.selected = new Set();
    state.batch = null;
    xSel.dataset.cols = "";
    cancelBtn.disabled = false;
    csvLink.href = `/api/batches/${created.id}?format=csv`;
    csvLink.download = `batch-${short(created.id)}.csv`;
    csvLink.hidden = false;
    root.dataset.batch = created.id;
    setProgress({ finished: 0, size: created.runs.length, counts: { queued: created.runs.length }, status: "running" });
    launchBtn.disabled = false;
    await follow(created.id);
  }

  async function follow(id) {
    const token = ++state.polling;
    for (;;) {
      let b;
      try { b = await api(`/batches/${id}`); } catch (err) {
        progressText.textContent = `cannot read the batch: ${err.message}`;
        await sleep(1500);
        continue;
      }
      if (token !== state.polling) return;
      state.batch = b;
      render(b);
      if (b.status === "finished") { cancelBtn.disabled = true; return; }
      await sleep(400);
    }
  }

  async function cancel() {
    if (!state.id) return;
    cancelBtn.disabled = true;
    try { await api(`/batches/${state.id}`, { method: "DELETE" }); } catch (err) {
      errorsEl.replaceChildren(el("li", {}, `cancel: ${err.message}`));
      cancelBtn.disabled = false;
    }
  }

  function setProgress(b) {
    const frac = b.size ? b.finished / b.size : 0;
    bar.style.width = `${(100 * frac).toFixed(1)}%`;
    progress.setAttribute("aria-valuenow", String(frac));
    progress.dataset.finished = String(b.finished);
    progress.dataset.size = String(b.size);
    progress.dataset.state = b.status === "finished" ? ((b.counts.succeeded || 0) === b.size ? "done" : "partial") : "running";
    const counts = Object.entries(b.counts || {}).map(([k, v]) => `${v} ${k}`).join(", ");
    progressText.textContent = `${b.finished}/${b.size} finished${counts ? ` (${counts})` : ""}`;
  }

  // the table's columns in the order shown: run, the swept paths, the headline metrics, the rest
  const HEADLINE = ["cost", "max_violation", "settling_time_s", "steady_state_error", "solve_time_p50_s", "solve_time_p95_s", "iterations_mean", "unsolved_steps", "fallback_steps"];
  function displayColumns(columns, b) {
    const swept = columns.filter((c) => !NON_METRIC.has(c) && b.members.some((m) => c in (m.overrides || {})));
    const head = HEADLINE.filter((c) => columns.includes(c));
    const rest = columns.filter((c) => !NON_METRIC.has(c) && !swept.includes(c) && !head.includes(c) && c !== "steps");
    return [...["index", "id", "status"].filter((c) => columns.includes(c)), ...swept, ...head, ...rest, ...(columns.includes("steps") ? ["steps"] : [])];
  }

  // ---- the table
  function render(b) {
    setProgress(b);
    const { rows } = b.table;
    const columns = displayColumns(b.table.columns, b);
    window.studioBatches = { batch: b, table: b.table, scatter: window.studioBatches.scatter };
    emptyNote.hidden = rows.length > 0;
    plotCard.hidden = false;
    const allBox = el("input", { type: "checkbox", "aria-label": "select all", title: "select all" });
    const ids = rows.map((r) => r.id);
    allBox.checked = ids.length > 0 && ids.every((id) => state.selected.has(id));
    allBox.addEventListener("change", () => {
      for (const id of ids) if (allBox.checked) state.selected.add(id); else state.selected.delete(id);
      render(state.batch);
    });
    const label = (c) => c.replace(/^controller\.weights\./, "w.").replace(/^controller\./, "");
    const head = el("tr", {}, el("th", { class: "sel" }, allBox),
      ...columns.map((c) => el("th", { title: c, dataset: { col: c }, class: NON_METRIC.has(c) ? "" : "num" }, label(c))));
    const best = bestRow(rows);
    const body = rows.map((row) => {
      const box = el("input", { type: "checkbox", "aria-label": `select member ${row.index}` });
      box.checked = state.selected.has(row.id);
      box.addEventListener("change", () => {
        if (box.checked) state.selected.add(row.id); else state.selected.delete(row.id);
        tr.classList.toggle("selected", box.checked);
        syncSelection();
      });
      const tr = el("tr", { dataset: { id: row.id, index: row.index }, class: [state.selected.has(row.id) ? "selected" : "", row === best ? "best" : ""].join(" ").trim() },
        el("td", { class: "sel" }, box),
        ...columns.map((c) => {
          const v = row[c];
          const attrs = { dataset: { col: c, value: JSON.stringify(v === undefined ? null : v) } };
          if (c === "id") return el("td", { ...attrs, class: "mono", title: v }, short(v));
          if (c === "status") return el("td", { ...attrs, class: `status status-${v}` }, v);
          return el("td", { ...attrs, class: typeof v === "number" ? "num" : "", title: typeof v === "number" ? String(v) : undefined }, cellText(v));
        }));
      return tr;
    });
    table.replaceChildren(el("thead", {}, head), el("tbody", {}, body));
    fillColumnSelects(columns, rows);
    syncSelection();
    if (b.search) renderSearch(b.search); else searchCard.hidden = true;
  }

  function renderSearch(sr) {
    searchCard.hidden = false;
    const obj = sr.objective.metric;
    const cons = sr.objective.constraints.map((c) => `${c.metric} ${c.max !== null && c.max !== undefined ? `≤ ${c.max}` : ""}${c.min !== null && c.min !== undefined ? ` ≥ ${c.min}` : ""}`).join(", ");
    const base = sr.baseline;
    const best = sr.best;
    const baseText = base ? (base.value === null ? `baseline: ${base.reason || base.status}` : `baseline ${fmt(base.value)}${base.feasible ? "" : " (infeasible)"}`) : "no baseline";
    summary.textContent = `${sr.method === "tpe" ? "TPE" : "random search"}, seed ${sr.seed}, ${sr.parallel} per generation: ${sr.done}/${sr.trials} trials, ${sr.feasible} feasible. `
      + `Minimize ${obj}${cons ? ` subject to ${cons}` : ""}. `
      + (best ? `Best: trial ${best.trial}, ${obj} = ${fmt(best.objective)}${best.feasible ? "" : " (no trial is feasible: least violation)"}; ${baseText}.` : `No result yet; ${baseText}.`)
      + (sr.stopped ? ` Stopped: ${sr.stopped}.` : "");
    summary.dataset.best = best ? String(best.objective) : "";
    summary.dataset.baseline = base && base.value !== null ? String(base.value) : "";
    applyBtn.disabled = !best;
    applyBtn.onclick = () => best && ctx.applyOverrides && ctx.applyOverrides(best.settings);
    bestBox.replaceChildren(...(best ? Object.entries(best.settings).map(([p, v]) =>
      el("tr", {}, el("th", { class: "mono" }, p), el("td", { class: "num", dataset: { path: p, value: JSON.stringify(v) } }, cellText(v)),
        el("td", { class: "muted small" }, `now ${cellText(currentValue(p))}`))) : []));
    // convergence: each trial's objective (feasible filled, infeasible open), the best so far, the baseline
    const rows = sr.rows;
    const feas = rows.filter((r) => r.feasible && r.objective !== null);
    const infeas = rows.filter((r) => !r.feasible && r.objective !== null);
    const traces = [
      { x: feas.map((r) => r.trial), y: feas.map((r) => r.objective), mode: "markers", type: "scatter", name: "feasible", marker: { color: COLORS[0], size: 8 } },
      { x: infeas.map((r) => r.trial), y: infeas.map((r) => r.objective), mode: "markers", type: "scatter", name: "infeasible", marker: { color: "#999", size: 8, symbol: "x-open" },
        text: infeas.map((r) => r.reason || ""), hovertemplate: "trial %{x}: %{y}<br>%{text}<extra></extra>" },
      { x: rows.map((r) => r.trial), y: rows.map((r) => r.best_so_far), mode: "lines", type: "scatter", name: "best so far", line: { color: COLORS[1], shape: "hv" }, connectgaps: false },
    ];
    const shapes = base && base.value !== null ? [{ type: "line", xref: "paper", x0: 0, x1: 1, y0: base.value, y1: base.value, line: { dash: "dash", color: "#666" } }] : [];
    const ys = [...feas, ...infeas].map((r) => r.objective).concat(base && base.value !== null ? [base.value] : []);
    const logy = ys.length && ys.every((v) => v > 0) && Math.max(...ys) / Math.min(...ys) > 8;
    Plotly.react(convergence, traces, {
      margin: { t: 12, r: 16, b: 40, l: 64 }, height: 240, showlegend: true, legend: { orientation: "h", y: -0.25 },
      xaxis: { title: { text: "trial" }, zeroline: false }, yaxis: { title: { text: obj }, type: logy ? "log" : "linear", zeroline: false },
      shapes, annotations: shapes.length ? [{ text: "baseline", x: 1, xref: "paper", xanchor: "right", y: base.value, showarrow: false, yshift: 8, font: { color: "#666", size: 10 } }] : [],
    }, PLOT_CONFIG);
    // the evidence table
    const paths = Object.keys(sr.rows[0] ? sr.rows[0].settings : {});
    const consCols = sr.objective.constraints.map((c) => c.metric).filter((c, i, a) => a.indexOf(c) === i);
    const label = (c) => c.replace(/^controller\.weights\./, "w.").replace(/^controller\./, "");
    const head = el("tr", {}, el("th", {}, "trial"), el("th", {}, "status"), ...paths.map((p) => el("th", { class: "num", title: p }, label(p))),
      el("th", { class: "num" }, obj), ...consCols.map((c) => el("th", { class: "num" }, c)), el("th", {}, "feasible"), el("th", {}, "why not"));
    const body = rows.map((r) => el("tr", { dataset: { trial: r.trial, id: r.id }, class: [best && r.trial === best.trial ? "best" : "", r.feasible ? "" : "infeasible"].join(" ").trim() },
      el("td", { class: "num" }, String(r.trial)), el("td", { class: `status status-${r.status}` }, r.status),
      ...paths.map((p) => el("td", { class: "num" }, cellText(r.settings[p]))),
      el("td", { class: "num", dataset: { col: "objective" } }, cellText(r.objective)),
      ...consCols.map((c) => el("td", { class: "num" }, cellText(r.constraints[c]))),
      el("td", {}, r.status === "queued" || r.status === "running" ? "" : r.feasible ? "yes" : "no"),
      el("td", { class: "small muted" }, r.reason || "")));
    evidenceTable.replaceChildren(el("thead", {}, head), el("tbody", {}, body));
    window.studioBatches.search = sr;
  }

  const bestRow = (rows) => {
    let best = null;
    for (const r of rows) if (typeof r.cost === "number" && r.status === "succeeded" && (!best || r.cost < best.cost)) best = r;
    return best;
  };

  function syncSelection() {
    overlayBtn.disabled = state.selected.size === 0;
    overlayBtn.textContent = state.selected.size ? `Overlay ${state.selected.size} selected in Tune` : "Overlay selected in Tune";
    selectBest.disabled = !state.batch || !bestRow(state.batch.table.rows);
    drawScatter();
  }

  // ---- the scatter plot
  function numericColumns(columns, rows) {
    return columns.filter((c) => c !== "id" && c !== "status" && rows.some((r) => typeof r[c] === "number"));
  }

  function fillColumnSelects(columns, rows) {
    const cols = numericColumns(columns, rows);
    const key = cols.join("\n");
    if (xSel.dataset.cols === key) return;
    const keep = state.picked ? [xSel.value, ySel.value] : [];
    const sweepCols = cols.filter((c) => !NON_METRIC.has(c) && state.batch && state.batch.members.some((m) => c in m.overrides));
    const defX = keep[0] && cols.includes(keep[0]) ? keep[0] : sweepCols[0] || cols[0] || "";
    const defY = keep[1] && cols.includes(keep[1]) ? keep[1] : cols.includes("cost") ? "cost" : cols.find((c) => c !== defX) || "";
    for (const [sel, val] of [[xSel, defX], [ySel, defY]]) {
      sel.replaceChildren(...cols.map((c) => el("option", { value: c }, c)));
      sel.value = val;
    }
    xSel.dataset.cols = key;
  }

  function drawScatter() {
    const b = state.batch;
    if (!b || !xSel.value || !ySel.value) {
      Plotly.react(scatter, [], scatterLayout("", ""), PLOT_CONFIG);
      return;
    }
    const rows = b.table.rows;
    const x = rows.map((r) => (typeof r[xSel.value] === "number" ? r[xSel.value] : null));
    const y = rows.map((r) => (typeof r[ySel.value] === "number" ? r[ySel.value] : null));
    const sel = rows.map((r) => state.selected.has(r.id));
    const trace = {
      x, y, mode: "markers", type: "scatter", name: "members",
      customdata: rows.map((r) => r.id),
      text: rows.map((r) => `member ${r.index} (${r.status})`),
      hovertemplate: `%{text}<br>${xSel.value} = %{x}<br>${ySel.value} = %{y}<extra></extra>`,
      marker: {
        size: sel.map((s) => (s ? 13 : 10)),
        color: rows.map((r, i) => (sel[i] ? COLORS[1] : r.status === "succeeded" ? COLORS[0] : "#aaa")),
        line: { width: sel.map((s) => (s ? 2 : 1)), color: "#fff" },
      },
    };
    const logx = x.every((v) => v === null || v > 0) && spread(x) > 50;
    const logy = y.every((v) => v === null || v > 0) && spread(y) > 50;
    Plotly.react(scatter, [trace], scatterLayout(xSel.value, ySel.value, logx, logy), PLOT_CONFIG);
    window.studioBatches.scatter = { x: xSel.value, y: ySel.value };
  }

  const spread = (v) => {
    const f = v.filter((a) => typeof a === "number");
    return f.length ? Math.max(...f) / Math.min(...f) : 1;
  };

  const axis = (title, log) => ({ title: { text: title }, type: log ? "log" : "linear", zeroline: false, visible: !!title, ...(log ? { dtick: "D2" } : {}) });
  const scatterLayout = (xt, yt, logx = false, logy = false) => ({
    margin: { t: 12, r: 16, b: 48, l: 64 },
    xaxis: axis(xt, logx),
    yaxis: axis(yt, logy),
    showlegend: false,
    hovermode: "closest",
    annotations: xt ? [] : [{ text: "the members' metrics appear here", showarrow: false, xref: "paper", yref: "paper", x: 0.5, y: 0.5, font: { color: "#999" } }],
  });

  // ---- the current problem: suggestions
  let suggestions = [];
  function problemChanged() {
    const p = ctx.problem ? ctx.problem() : null;
    suggestions = suggestPaths(p);
    metrics.replaceChildren(...metricNames(p).map((m) => el("option", { value: m })));
    datalist.replaceChildren(...suggestions.map((s) => el("option", { value: s.path, label: s.label })));
    const ref = ctx.problemRef ? ctx.problemRef() : null;
    const o = (ctx.overrides && ctx.overrides()) || {};
    const n = Object.keys(o).length;
    problemEl.textContent = p ? `${typeof ref === "string" ? ref : `${p.name} (inline)`}${n ? `, with ${n} edit${n === 1 ? "" : "s"} from the Tune form` : ""}` : "no problem loaded";
    if (!state.touched) {
      for (const r of state.rows) r.el.remove();
      state.rows = [];
      const first = suggestions.find((s) => s.value) || suggestions[0];
      const r = addRow(first ? first.path : "");
      if (first) prefill(r);
    }
    state.rows.forEach(showCurrent);
    updateCount();
  }

  modeSel.addEventListener("change", () => { state.touched = true; applyMode(); });
  samples.addEventListener("input", updateCount);
  trials.addEventListener("input", updateCount);
  addBtn.addEventListener("click", () => { state.touched = true; addRow().path.focus(); });
  launchBtn.addEventListener("click", launch);
  cancelBtn.addEventListener("click", cancel);
  for (const s of [xSel, ySel]) s.addEventListener("change", () => { state.picked = true; drawScatter(); });
  overlayBtn.addEventListener("click", () => ctx.overlay([...state.selected]));
  selectBest.addEventListener("click", () => {
    const best = state.batch && bestRow(state.batch.table.rows);
    if (best) { state.selected = new Set([best.id]); render(state.batch); }
  });
  if (ctx.onProblemChange) ctx.onProblemChange(problemChanged);
  problemChanged();
  drawScatter();
  scatter.on && scatter.on("plotly_click", (ev) => {
    const id = ev.points && ev.points[0] && ev.points[0].customdata;
    if (!id) return;
    if (state.selected.has(id)) state.selected.delete(id); else state.selected.add(id);
    render(state.batch);
  });

  return { launch, follow, sweepBody, state };
}
