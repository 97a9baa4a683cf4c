// The Analyses panel: three worker jobs on the current (linear) problem, each started with
// POST /api/analyses and followed with GET /api/analyses/{id} (docs/analyses.md):
//   frequency: Bode magnitude and phase of S and T of the unconstrained loop, closed-loop poles
//   review:    the design review's findings, by severity
//   qp:        the condensed QP matrices as heatmaps (and their numbers)
// The last results are exposed as window.studioAnalyses = {frequency, review, qp}.
// Plain ES module, no build step; mountAnalyses is called once by studio.js.

import { postJSON, poll, el, fmt, PLOT_CONFIG, COLORS } from "./api.js";

const KINDS = [
  { key: "frequency", title: "Frequency response", button: "Compute", blurb: "S and T of the unconstrained loop (as_lti) and its closed-loop poles" },
  { key: "review", title: "Design review", button: "Review", blurb: "stability, QP conditioning, scaling, constraint conflicts at the nominal point, horizon vs unstable modes" },
  { key: "qp", title: "Condensed QP", button: "Build", blurb: "J = ½ z'Hz + θ'F'z + ½ θ'Yθ  subject to  Gz ≤ W + Sθ" },
];
const SEVERITY_ORDER = { error: 0, warning: 1, info: 2 };
const DASHES = ["solid", "dot", "dash", "dashdot", "longdash"];
const S_COLOR = COLORS[0], T_COLOR = COLORS[1];

const keyOf = (ref, overrides) => JSON.stringify([ref, overrides]);
const plural = (n, w) => `${n} ${w}${n === 1 ? "" : "s"}`;

export function mountAnalyses(root, ctx) {
  root.classList.add("panel", "analyses-panel");
  window.studioAnalyses = { frequency: null, review: null, qp: null };
  const cards = {};
  const runAll = el("button", { type: "button", id: "an-run-all", class: "primary" }, "Run all three");
  const kindNote = el("p", { id: "an-kind-note", class: "note", hidden: true });
  const problemEl = el("span", { id: "an-problem", class: "muted" });
  const head = el("div", { class: "card an-head" },
    el("div", { class: "row spread" },
      el("div", {}, el("h3", {}, "Analyses"), problemEl),
      el("div", { class: "row" }, runAll)),
    kindNote);

  for (const k of KINDS) {
    const button = el("button", { type: "button", id: `an-run-${k.key}` }, k.button);
    const status = el("span", { id: `an-status-${k.key}`, class: "job-status", dataset: { state: "idle" } }, "not run yet");
    const stale = el("span", { class: "stale-note", hidden: true }, "computed for another problem or settings: run again");
    const body = el("div", { class: "an-body", id: `an-${k.key}` });
    const card = el("section", { class: `card an-card an-card-${k.key}`, dataset: { analysis: k.key } },
      el("div", { class: "row spread" },
        el("div", {}, el("h3", {}, k.title), el("span", { class: "muted small" }, k.blurb)),
        el("div", { class: "row" }, status, button)),
      stale, body);
    cards[k.key] = { button, status, body, card, stale, key: null, token: 0 };
    button.addEventListener("click", () => run(k.key));
  }
  runAll.addEventListener("click", () => KINDS.forEach((k) => run(k.key)));

  // frequency: bode plots and poles; review: the findings; qp: heatmaps
  const bodeMag = el("div", { id: "an-bode-mag", class: "plot bode" });
  const bodePhase = el("div", { id: "an-bode-phase", class: "plot bode" });
  const poles = el("div", { id: "an-poles", class: "plot poles" });
  const freqSummary = el("ul", { id: "an-frequency-summary", class: "summary" });
  const svToggle = el("label", { class: "small", hidden: true }, el("input", { type: "checkbox", id: "an-sv" }), " singular values (MIMO) instead of the diagonal elements");
  cards.frequency.body.append(freqSummary, svToggle,
    el("div", { class: "freq-layout" }, el("div", { class: "bode-stack" }, bodeMag, bodePhase), poles));
  cards.frequency.body.hidden = true;
  svToggle.querySelector("input").addEventListener("change", () => drawFrequency(window.studioAnalyses.frequency));

  const verdict = el("div", { id: "an-review-verdict", class: "verdict" });
  const findings = el("ul", { id: "an-findings", class: "findings" });
  cards.review.body.append(verdict, findings);
  cards.review.body.hidden = true;

  const qpSummary = el("ul", { id: "an-qp-summary", class: "summary" });
  const qpTabs = el("div", { id: "an-qp-tabs", class: "segmented", role: "tablist" });
  const qpLog = el("label", { class: "small" }, el("input", { type: "checkbox", id: "an-qp-log" }), " signed log color scale");
  const heat = el("div", { id: "an-qp-heatmap", class: "plot heatmap" });
  const qpTable = el("table", { id: "an-qp-table", class: "grid matrix" });
  const qpNumbers = el("details", { class: "numbers" }, el("summary", {}, "the numbers"), el("div", { class: "table-wrap" }, qpTable));
  cards.qp.body.append(qpSummary, el("div", { class: "row spread" }, qpTabs, qpLog), heat, qpNumbers);
  cards.qp.body.hidden = true;
  let qpMatrix = "H";

  root.replaceChildren(head, ...KINDS.map((k) => cards[k.key].card));
  // plots drawn while the tab was hidden have the wrong size: resize them when they show
  const ro = new ResizeObserver((entries) => {
    for (const e of entries) if (e.target.offsetWidth && e.target.data) Plotly.Plots.resize(e.target);
  });
  [bodeMag, bodePhase, poles, heat].forEach((d) => ro.observe(d));

  // ---- jobs
  function current() {
    return { ref: ctx.problemRef(), overrides: (ctx.overrides && ctx.overrides()) || {} };
  }

  function setStatus(c, text, state) {
    c.status.textContent = text;
    c.status.dataset.state = state;
  }

  async function run(kind) {
    const c = cards[kind];
    if (c.button.disabled) return;
    const { ref, overrides } = current();
    const token = ++c.token;
    c.button.disabled = true;
    setStatus(c, "submitting…", "queued");
    const t0 = performance.now();
    try {
      const { id } = await postJSON("/analyses", { problem: ref, overrides, analysis: kind });
      c.card.dataset.id = id;
      const rec = await poll(`/analyses/${id}`, (b) => b.status === "succeeded" || b.status === "failed", {
        interval: 250,
        onUpdate: (b) => { if (token === c.token) setStatus(c, b.status === "queued" ? "queued…" : b.status === "running" ? "computing…" : b.status, b.status); },
      });
      if (token !== c.token) return;
      if (rec.status === "failed") {
        setStatus(c, "failed", "failed");
        showError(c, rec.error || "the job failed");
        return;
      }
      setStatus(c, `done in ${((performance.now() - t0) / 1000).toFixed(1)} s`, "succeeded");
      c.key = keyOf(ref, overrides);
      c.label = describe(ref, overrides);
      c.stale.hidden = true;
      c.body.hidden = false;
      c.body.querySelectorAll(":scope > .job-error").forEach((e) => e.remove());
      window.studioAnalyses[kind] = rec.result;
      ({ frequency: drawFrequency, review: drawReview, qp: drawQp })[kind](rec.result);
    } catch (err) {
      if (token !== c.token) return;
      setStatus(c, err.status === 422 ? "refused" : "error", "failed");
      showError(c, err.message);
    } finally {
      if (token === c.token) c.button.disabled = !isLinear();
    }
  }

  function showError(c, text) {
    c.body.hidden = false;
    c.body.querySelectorAll(":scope > .job-error").forEach((e) => e.remove());
    c.body.prepend(el("p", { class: "job-error", role: "alert" }, text));
  }

  // ---- frequency
  const logAxis = (title, extra = {}) => ({ type: "log", title: { text: title }, dtick: 1, exponentformat: "power", ...extra });

  function drawFrequency(res) {
    if (!res) return;
    const w = res.omega_rad_s;
    const sv = svToggle.querySelector("input").checked && res.signals.length > 1;
    svToggle.hidden = res.signals.length <= 1;
    const mag = [], phase = [];
    const series = (key, letter, color) => {
      const part = res[key];
      if (sv) {
        part.singular_values_db.forEach((s, i) => mag.push({
          x: w, y: s, name: `σ${i + 1}(${letter})`, mode: "lines", line: { color, dash: DASHES[i % DASHES.length], width: 2 },
          hovertemplate: `σ${i + 1}(${letter}) %{y:.2f} dB at %{x:.3g} rad/s<extra></extra>`,
        }));
        return;
      }
      part.channels.forEach((ch, i) => {
        const name = `${letter} ${ch.signal}`;
        const line = { color, dash: DASHES[i % DASHES.length], width: 2 };
        mag.push({ x: w, y: ch.magnitude_db, name, legendgroup: name, mode: "lines", line, hovertemplate: `${name} %{y:.2f} dB at %{x:.3g} rad/s<extra></extra>` });
        phase.push({ x: w, y: ch.phase_deg, name, legendgroup: name, showlegend: false, mode: "lines", line, hovertemplate: `${name} %{y:.1f}° at %{x:.3g} rad/s<extra></extra>` });
      });
    };
    series("sensitivity", "S", S_COLOR);
    series("complementary_sensitivity", "T", T_COLOR);
    const nyq = {
      type: "line", xref: "x", yref: "paper", x0: res.nyquist_rad_s, x1: res.nyquist_rad_s, y0: 0, y1: 1,
      line: { color: "#888", dash: "dot", width: 1 },
    };
    const zero = { type: "line", xref: "paper", x0: 0, x1: 1, yref: "y", y0: 0, y1: 0, line: { color: "#bbb", width: 1 } };
    const base = { margin: { t: 28, r: 16, b: 44, l: 60 }, hovermode: "x unified" };
    Plotly.react(bodeMag, mag, {
      ...base,
      title: { text: sv ? "Singular values of S and T" : "Magnitude of S and T", font: { size: 13 }, x: 0.01, xanchor: "left" },
      xaxis: logAxis("ω [rad/s]"),
      yaxis: { title: { text: "magnitude [dB]" }, zeroline: false },
      legend: { orientation: "h", x: 1, xanchor: "right", y: 1.02, yanchor: "bottom" },
      shapes: [nyq, zero],
      annotations: [{ x: Math.log10(res.nyquist_rad_s), y: 1, xref: "x", yref: "paper", text: "Nyquist", showarrow: false, xanchor: "right", yanchor: "top", font: { size: 10, color: "#888" } }],
    }, PLOT_CONFIG);
    bodePhase.hidden = sv;
    if (!sv) {
      Plotly.react(bodePhase, phase, {
        ...base,
        title: { text: "Phase of S and T", font: { size: 13 }, x: 0.01, xanchor: "left" },
        xaxis: logAxis("ω [rad/s]"),
        yaxis: { title: { text: "phase [deg]" }, zeroline: false },
        showlegend: false,
        shapes: [nyq],
      }, PLOT_CONFIG);
    }
    drawPoles(res);
    // the summary: loop point, stability, peaks of S and T
    const peak = (part) => {
      let best = { db: -Infinity, w: 0, sig: "" };
      part.channels.forEach((ch) => ch.magnitude_db.forEach((v, i) => { if (v > best.db) best = { db: v, w: w[i], sig: ch.signal }; }));
      return best;
    };
    const ms = peak(res.sensitivity), mt = peak(res.complementary_sensitivity);
    freqSummary.replaceChildren(
      el("li", { class: res.stable ? "good" : "bad" }, res.stable
        ? `closed loop stable: largest pole magnitude ${fmt(res.max_pole_magnitude)}`
        : `closed loop NOT stable: a pole of magnitude ${fmt(res.max_pole_magnitude)} ≥ 1`),
      el("li", {}, `loop broken at the ${res.loop_point} (${res.signals.join(", ")}); inputs ${res.inputs.join(", ")}`),
      el("li", {}, `peak |S| ${fmt(ms.db)} dB (Ms = ${fmt(10 ** (ms.db / 20))}) at ${fmt(ms.w)} rad/s; peak |T| ${fmt(mt.db)} dB at ${fmt(mt.w)} rad/s`),
      el("li", { class: "muted" }, `ts = ${fmt(res.ts)} s, Nyquist ${fmt(res.nyquist_rad_s)} rad/s; ${res.plant_states} model + ${res.controller_states} controller states`));
  }

  function drawPoles(res) {
    const p = res.closed_loop_poles;
    const circle = Array.from({ length: 241 }, (_, i) => (2 * Math.PI * i) / 240);
    const inside = p.magnitude.map((m) => m < 1 - 1e-9);
    const lim = Math.max(1.15, ...p.magnitude.map((m) => m * 1.1));
    Plotly.react(poles, [
      { x: circle.map(Math.cos), y: circle.map(Math.sin), mode: "lines", name: "unit circle", line: { color: "#999", width: 1 }, hoverinfo: "skip" },
      {
        x: p.real, y: p.imag, mode: "markers", name: "closed-loop poles", type: "scatter",
        marker: { symbol: "x-thin", size: 11, line: { width: 2.5, color: inside.map((ok) => (ok ? COLORS[2] : COLORS[1])) } },
        customdata: p.magnitude,
        hovertemplate: "%{x:.4f} %{y:+.4f}j<br>|z| = %{customdata:.5f}<extra></extra>",
      },
    ], {
      title: { text: "Closed-loop poles (z-plane)", font: { size: 13 }, x: 0.01, xanchor: "left" },
      margin: { t: 28, r: 16, b: 44, l: 52 },
      xaxis: { title: { text: "Re z" }, range: [-lim, lim], zeroline: true, zerolinecolor: "#ddd" },
      yaxis: { title: { text: "Im z" }, range: [-lim, lim], scaleanchor: "x", scaleratio: 1, zeroline: true, zerolinecolor: "#ddd" },
      showlegend: false,
      hovermode: "closest",
    }, PLOT_CONFIG);
  }

  // ---- review
  function drawReview(res) {
    const c = res.counts || {};
    verdict.className = `verdict ${res.ok ? (c.warning ? "warn" : "ok") : "bad"}`;
    verdict.dataset.ok = String(res.ok);
    verdict.textContent = res.ok
      ? (c.warning ? `No errors, but ${plural(c.warning, "warning")} worth a look.` : "No problems found.")
      : `${plural(c.error, "error")}: this design should not be run as is.`;
    verdict.append(el("span", { class: "counts" },
      ...["error", "warning", "info"].map((s) => el("span", { class: `badge sev-${s}` }, `${c[s] || 0} ${s}`))));
    const sorted = [...res.findings].sort((a, b) => SEVERITY_ORDER[a.severity] - SEVERITY_ORDER[b.severity]);
    findings.replaceChildren(...sorted.map((f) => el("li", { class: `finding sev-${f.severity}`, dataset: { code: f.code, severity: f.severity } },
      el("span", { class: `badge sev-${f.severity}` }, f.severity),
      el("div", { class: "finding-text" },
        el("div", { class: "message" }, f.message),
        el("div", { class: "meta" },
          el("code", {}, f.code),
          ...Object.entries(f.data || {}).map(([k, v]) => el("span", { class: "datum" }, k === "path" ? el("code", {}, v) : `${k.replace(/_/g, " ")} ${typeof v === "number" ? fmt(v) : JSON.stringify(v)}`)))))));
  }

  // ---- qp
  const MATRICES = [
    { key: "H", rows: "z", cols: "z", what: "Hessian of the decision variables" },
    { key: "F", rows: "z", cols: "theta", what: "cross term (z × θ)" },
    { key: "Y", rows: "theta", cols: "theta", what: "θ-only cost (constant for the QP)" },
    { key: "G", rows: "c", cols: "z", what: "constraint matrix" },
    { key: "W", rows: "c", cols: "one", what: "constraint right-hand side" },
    { key: "S", rows: "c", cols: "theta", what: "parameter dependence of the constraints" },
  ];

  function drawQp(res, resetTab = true) {
    if (!res) return;
    const present = MATRICES.filter((m) => Array.isArray(res[m.key]));
    if (resetTab || !present.some((m) => m.key === qpMatrix)) qpMatrix = present.length ? present[0].key : "H";
    const dims = (m) => {
      const a = res[m.key];
      return `${a.length}×${a.length && Array.isArray(a[0]) ? a[0].length : 1}`;
    };
    qpTabs.replaceChildren(...present.map((m) => el("button", {
      type: "button", role: "tab", class: m.key === qpMatrix ? "active" : "", dataset: { matrix: m.key }, "aria-selected": String(m.key === qpMatrix),
      title: m.what, onclick: () => { qpMatrix = m.key; drawQp(res, false); },
    }, el("b", {}, m.key), ` ${dims(m)}`)));
    const nc = Array.isArray(res.G) ? res.G.length : 0;
    qpSummary.replaceChildren(
      el("li", {}, `z: ${plural(res.z_names.length, "decision variable")} (${res.z_names.join(", ")})`),
      el("li", {}, `θ: ${plural(res.theta_names.length, "parameter")} (${res.theta_names.join(", ")})`),
      el("li", {}, `${plural(nc, "constraint row")}; ${res.delta_form ? "in input moves Δu (delta form)" : "in absolute inputs u"}; cond(H) = ${res.condition_number === null ? "∞" : fmt(res.condition_number)}`));
    const m = MATRICES.find((x) => x.key === qpMatrix);
    let z = res[m.key];
    if (!Array.isArray(z[0])) z = z.map((v) => [v]);
    const labels = { z: res.z_names, theta: res.theta_names, c: z.map((_, i) => `g${i}`), one: [m.key] };
    const ylab = labels[m.rows].length === z.length ? labels[m.rows] : z.map((_, i) => String(i));
    const xlab = labels[m.cols].length === z[0].length ? labels[m.cols] : z[0].map((_, i) => String(i));
    const nz = z.flat().filter((v) => v !== 0 && v !== null).map(Math.abs);
    const range = nz.length ? Math.max(...nz) / Math.min(...nz) : 1;
    const logBox = qpLog.querySelector("input");
    if (resetTab || !qpLog.dataset.touched) logBox.checked = range > 1e3;
    logBox.onchange = () => { qpLog.dataset.touched = "1"; drawQp(res, false); };
    const floor = nz.length ? Math.min(...nz) : 1;
    const shown = logBox.checked ? z.map((r) => r.map((v) => (v ? Math.sign(v) * Math.log10(1 + Math.abs(v) / floor) : 0))) : z;
    const big = Math.max(1e-300, ...shown.flat().map(Math.abs));
    const cells = z.length * z[0].length;
    Plotly.react(heat, [{
      type: "heatmap", z: shown, x: xlab, y: ylab, customdata: z,
      colorscale: "RdBu", reversescale: false, zmin: -big, zmax: big, zmid: 0,
      xgap: cells <= 400 ? 1 : 0, ygap: cells <= 400 ? 1 : 0,
      text: cells <= 100 ? z.map((r) => r.map(fmt)) : undefined,
      texttemplate: cells <= 100 ? "%{text}" : undefined,
      textfont: { size: 10 },
      hovertemplate: `${m.key}[%{y}, %{x}] = %{customdata:.6g}<extra></extra>`,
      colorbar: { title: { text: logBox.checked ? "sign·log" : "" }, thickness: 12 },
    }], {
      title: { text: `${m.key}: ${m.what}`, font: { size: 13 }, x: 0.01, xanchor: "left" },
      margin: { t: 30, r: 16, b: 90, l: 110 },
      xaxis: { type: "category", tickangle: -40, automargin: true, side: "bottom" },
      yaxis: { type: "category", autorange: "reversed", automargin: true },
      height: Math.min(560, Math.max(220, 110 + 24 * z.length)),
    }, PLOT_CONFIG);
    qpTable.replaceChildren(
      el("thead", {}, el("tr", {}, el("th", {}, m.key), ...xlab.map((x) => el("th", {}, x)))),
      el("tbody", {}, ...z.map((r, i) => el("tr", {}, el("th", {}, ylab[i]), ...r.map((v) => el("td", { class: v === 0 ? "num zero" : "num", title: String(v) }, fmt(v)))))));
  }

  // ---- the current problem
  function describe(ref, overrides) {
    const p = ctx.problem ? ctx.problem() : null;
    const n = Object.keys(overrides).length;
    const name = typeof ref === "string" ? ref : `${(ref && ref.name) || (p && p.name) || "the problem"} (inline)`;
    return `${name}${n ? `, with ${plural(n, "edit")} from the Tune form` : ""}`;
  }

  const isLinear = () => {
    const p = ctx.problem ? ctx.problem() : null;
    return !!p && p.kind === "linear";
  };

  function problemChanged() {
    const p = ctx.problem ? ctx.problem() : null;
    const { ref, overrides } = current();
    problemEl.textContent = p ? `of ${describe(ref, overrides)}` : "no problem loaded";
    const linear = isLinear();
    kindNote.hidden = linear || !p;
    if (p && !linear) {
      kindNote.textContent = `${p.name} is a ${p.kind} problem. The analyses are defined for the linear MPC (the unconstrained loop as an LTI system and its condensed QP), so they are off here; pick a linear problem (dc_servo, double_integrator, afti16, …).`;
    }
    runAll.disabled = !linear;
    root.dataset.linear = String(linear);
    const key = keyOf(ref, overrides);
    for (const k of KINDS) {
      const c = cards[k.key];
      if (c.status.dataset.state !== "queued" && c.status.dataset.state !== "running") c.button.disabled = !linear;
      c.button.title = linear ? "" : "analyses need a linear problem";
      c.stale.hidden = c.key === null || c.key === key;
      c.stale.textContent = `computed for ${c.label}; the problem or its settings changed since: run again`;
      c.card.classList.toggle("stale", c.key !== null && c.key !== key);
    }
  }

  if (ctx.onProblemChange) ctx.onProblemChange(problemChanged);
  problemChanged();
  return { run, cards };
}
