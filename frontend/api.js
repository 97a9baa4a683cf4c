// Shared helpers of the studio's modules: the REST client and error formatting.
// Plain ES module, no build step.

export const $ = (id) => document.getElementById(id);

// fetch /api<path>; a non-2xx answer throws an Error with .status and .body (the JSON error
// body: {error, detail: [{path, message}]})
export async function api(path, init) {
  const r = await fetch(`/api${path}`, init);
  const text = await r.text();
  let body = null;
  try { body = text ? JSON.parse(text) : null; } catch { body = { error: text }; }
  if (!r.ok) {
    const detail = (body && body.detail) || [];
    const msg = detail.length ? detail.map((d) => (d.path ? `${d.path}: ${d.message}` : d.message)).join("; ") : (body && body.error) || r.statusText;
    throw Object.assign(new Error(msg), { body, status: r.status, detail });
  }
  return body;
}

export const postJSON = (path, body, method = "POST") => api(path, {
  method,
  headers: { "content-type": "application/json" },
  body: JSON.stringify(body),
});

export const sleep = (ms) => new Promise((res) => setTimeout(res, ms));

// poll GET /api<path> until done(body) or the timeout; returns the last body
export async function poll(path, done, { interval = 300, timeout = 120_000, onUpdate } = {}) {
  const t0 = performance.now();
  for (;;) {
    const body = await api(path);
    if (onUpdate) onUpdate(body);
    if (done(body)) return body;
    if (performance.now() - t0 > timeout) throw new Error(`timed out waiting for ${path}`);
    await sleep(interval);
  }
}

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "dataset") Object.assign(e.dataset, v);
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (v === true) e.setAttribute(k, "");
    else e.setAttribute(k, v);
  }
  for (const c of children.flat()) if (c !== null && c !== undefined) e.append(c instanceof Node ? c : String(c));
  return e;
}

// numbers for tables: 4 significant digits, null as an em dash
export function fmt(v) {
  if (v === null || v === undefined || Number.isNaN(v)) return "—";
  if (typeof v !== "number") return String(v);
  if (v === 0) return "0";
  const a = Math.abs(v);
  return a >= 1e-3 && a < 1e5 ? String(Number(v.toPrecision(4))) : v.toExponential(3);
}

export const PLOT_CONFIG = { responsive: true, displaylogo: false };
export const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22"];
