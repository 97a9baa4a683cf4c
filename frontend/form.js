// The tuning form, generated from the Problem JSON Schema (GET /api/schema) and filled with a
// problem's values. Every input carries its dotted override path (data-path); a change calls
// onChange(path, value) with the parsed value. Weights get logarithmic sliders next to their
// number boxes; bounds get one row per signal of the problem (set or not); things without a
// natural widget (matrices, expressions lists, free option maps) are JSON text areas.
// Field errors from a 422 (detail paths) are shown on the closest field by path prefix.

import { el } from "./api.js";

// top-level sections of a problem, in display order; open ones first
const SECTIONS = [
  ["controller", true],
  ["simulation", true],
  ["model", false],
];
// the slider of a weight spans this many decades either side of its value
const DECADES = 3;

export function resolve(schema, node) {
  let n = node;
  for (let guard = 0; n && n.$ref && guard < 20; guard++) {
    n = schema.$defs[n.$ref.split("/").pop()];
  }
  return n || {};
}

// the branch of the schema union for a problem kind
export function kindSchema(schema, kind) {
  const ref = schema.discriminator ? schema.discriminator.mapping[kind] : null;
  return ref ? resolve(schema, { $ref: ref }) : resolve(schema, schema);
}

// the display names of a problem's signals (for labels and bounds rows)
export function signalNames(problem) {
  const m = problem.model || {};
  const names = (xs) => (Array.isArray(xs) ? xs.map((x) => (typeof x === "string" ? x : x.name)) : []);
  const inputs = Array.isArray(m.inputs) ? m.inputs : [];
  const manipulated = inputs.filter((x) => typeof x === "string" || !x.kind || x.kind === "manipulated");
  return {
    states: names(m.states),
    inputs: names(manipulated),
    outputs: names(m.outputs),
  };
}

// analyse a schema node: what widget it needs
function classify(schema, raw) {
  const node = resolve(schema, raw);
  if (node.anyOf) {
    const opts = node.anyOf.map((o) => resolve(schema, o)).filter((o) => o.type !== "null");
    const nullable = opts.length < node.anyOf.length;
    const scalar = opts.find((o) => o.type === "number" || o.type === "integer");
    const list = opts.find((o) => o.type === "array" && o.items && ["number", "integer"].includes(resolve(schema, o.items).type));
    const matrix = opts.find((o) => o.type === "array" && o.items && resolve(schema, o.items).type === "array");
    if (opts.length === 1) {
      const inner = classify(schema, opts[0]);
      return { ...inner, nullable, node: { ...inner.node, title: node.title || inner.node.title, description: node.description || inner.node.description } };
    }
    if (scalar && list && opts.length === 2) return { kind: "numlist", integer: scalar.type === "integer", nullable, node };
    if (matrix && opts.length === 1) return { kind: "json", nullable, node };
    return { kind: "json", nullable, node };
  }
  if (node.oneOf && node.discriminator) return { kind: "union", node };
  if (node.oneOf) return { kind: "json", node };
  if (node.enum) return { kind: "enum", node, options: node.enum };
  if (node.const !== undefined) return { kind: "const", node };
  switch (node.type) {
    case "number":
    case "integer":
      return { kind: "number", integer: node.type === "integer", node };
    case "boolean":
      return { kind: "boolean", node };
    case "string":
      return { kind: "string", node };
    case "array": {
      const items = resolve(schema, node.items || {});
      if (["number", "integer"].includes(items.type)) return { kind: "numlist", integer: items.type === "integer", node, listOnly: true };
      if (node.prefixItems) return { kind: "numlist", integer: true, node, listOnly: true };
      return { kind: "json", node };
    }
    case "object":
      if (node.properties) return { kind: "object", node };
      if (node.additionalProperties && typeof node.additionalProperties === "object" && Object.keys(node.additionalProperties).length) {
        return { kind: "map", node, item: node.additionalProperties };
      }
      return { kind: "json", node };
    default:
      return { kind: "json", node };
  }
}

const label = (node, key) => (node && node.title) || key.replace(/_/g, " ");
// groups are named by their key (the schema's titles are class names: LinearController)
const groupLabel = (key) => key.charAt(0).toUpperCase() + key.slice(1).replace(/_/g, " ");
const same = (a, b) => JSON.stringify(a) === JSON.stringify(b);

function parseNumList(text, integer) {
  const t = text.trim();
  if (t === "") return null;
  const parts = t.replace(/^\[|\]$/g, "").split(/[\s,;]+/).filter(Boolean);
  const vals = parts.map(Number);
  if (vals.some((v) => !Number.isFinite(v))) return { error: "expected numbers separated by commas" };
  if (integer && vals.some((v) => !Number.isInteger(v))) return { error: "expected whole numbers" };
  return { value: vals };
}

export class ProblemForm {
  // root: the <form>; schema: GET /api/schema; problem: the problem JSON;
  // onChange(path, value): a field changed (value already parsed)
  constructor(root, schema, problem, onChange) {
    this.root = root;
    this.schema = schema;
    this.problem = problem;
    this.onChange = onChange;
    this.names = signalNames(problem);
    this.fields = new Map(); // path -> wrapper element
    root.replaceChildren();
    const top = kindSchema(schema, problem.kind);
    for (const [key, open] of SECTIONS) {
      const sub = top.properties && top.properties[key];
      if (!sub || problem[key] === undefined) continue;
      const box = el("details", { class: "section", open, dataset: { path: key } }, el("summary", {}, groupLabel(key)));
      this.renderInto(box, sub, problem[key], key, 0);
      root.append(box);
    }
  }

  emit(path, value) {
    this.clearError(path);
    this.onChange(path, value);
  }

  // children of an object node into a container
  renderInto(container, raw, value, path, depth) {
    const c = classify(this.schema, raw);
    if (c.kind === "object") {
      for (const [key, sub] of Object.entries(c.node.properties)) {
        if (path === "" && ["name", "kind", "variants"].includes(key)) continue;
        const v = value ? value[key] : undefined;
        container.append(this.field(sub, v, `${path}.${key}`, key, depth + 1));
      }
    } else if (c.kind === "map") {
      container.append(...this.mapRows(c, value || {}, path, depth + 1));
    } else {
      container.append(this.field(raw, value, path, path.split(".").pop(), depth + 1));
    }
  }

  // the names a bounds/references map offers rows for (in addition to its keys)
  mapNames(path) {
    const tail = path.split(".").slice(-2).join(".");
    const n = this.names;
    const table = {
      "bounds.inputs": n.inputs,
      "bounds.input_rates": n.inputs,
      "bounds.outputs": n.outputs,
      "bounds.states": n.states,
      "simulation.references": n.outputs,
    };
    return table[tail] || [];
  }

  mapRows(c, value, path, depth) {
    const keys = [...new Set([...this.mapNames(path), ...Object.keys(value)])];
    if (!keys.length) return [el("p", { class: "hint" }, "(none)")];
    return keys.map((k) => {
      const box = el("fieldset", { class: "map-item", dataset: { path: `${path}.${k}` } }, el("legend", {}, k));
      const item = classify(this.schema, c.item);
      if (item.kind === "object") {
        for (const [key, sub] of Object.entries(item.node.properties)) {
          box.append(this.field(sub, value[k] ? value[k][key] : undefined, `${path}.${k}.${key}`, key, depth + 1));
        }
      } else {
        box.append(this.field(c.item, value[k], `${path}.${k}`, k, depth + 1));
      }
      this.fields.set(`${path}.${k}`, box);
      return box;
    });
  }

  field(raw, value, path, key, depth) {
    const c = classify(this.schema, raw);
    const node = c.node;
    const title = label(node, key);
    const help = node.description || "";
    let wrap;
    if (c.kind === "object") {
      wrap = el("details", { class: "group", open: depth <= 2 && /weights|bounds|references|estimator|plant/.test(key), dataset: { path } }, el("summary", { title: help }, groupLabel(key)));
      this.renderInto(wrap, raw, value, path, depth);
    } else if (c.kind === "map") {
      wrap = el("details", { class: "group", open: /bounds|references/.test(path), dataset: { path } }, el("summary", { title: help }, groupLabel(key)));
      wrap.append(...this.mapRows(c, value || {}, path, depth));
    } else if (c.kind === "union") {
      wrap = this.unionField(c, raw, value, path, title, help, depth);
    } else {
      const w = this.widget(c, value, path, key);
      wrap = el("div", { class: w.classList.contains("weights") || w.classList.contains("weight") ? "field wide" : "field", dataset: { path } }, el("label", { title: help }, title));
      wrap.append(w);
      if (help) wrap.append(el("small", { class: "help" }, help));
    }
    this.fields.set(path, wrap);
    return wrap;
  }

  unionField(c, raw, value, path, title, help, depth) {
    const prop = c.node.discriminator.propertyName;
    const mapping = c.node.discriminator.mapping;
    const current = value && value[prop] ? value[prop] : Object.keys(mapping)[0];
    const wrap = el("details", { class: "group", open: depth <= 3, dataset: { path } }, el("summary", { title: help }, `${title}`));
    const body = el("div", {});
    const sel = el("select", { dataset: { path: `${path}.${prop}` }, "aria-label": `${title} type` }, Object.keys(mapping).map((k) => el("option", { value: k, selected: k === current }, k)));
    const draw = (kind, v) => {
      body.replaceChildren();
      const branch = resolve(this.schema, { $ref: mapping[kind] });
      for (const [key, sub] of Object.entries(branch.properties || {})) {
        if (key === prop) continue;
        body.append(this.field(sub, v ? v[key] : undefined, `${path}.${key}`, key, depth + 1));
      }
    };
    sel.addEventListener("change", () => {
      draw(sel.value, null);
      this.emit(path, { [prop]: sel.value });
    });
    wrap.append(el("div", { class: "field" }, el("label", {}, prop), sel), body);
    draw(current, value);
    return wrap;
  }

  widget(c, value, path, key) {
    const isWeight = /\.weights\./.test(path) && (c.kind === "number" || c.kind === "numlist");
    switch (c.kind) {
      case "number":
        return isWeight ? this.weightRow(value, path, key, null) : this.numberInput(value, path, c);
      case "numlist": {
        const names = this.weightNames(path, key);
        if (isWeight && names.length && (Array.isArray(value) || value === undefined || value === null || typeof value === "number")) {
          return this.weightList(value, path, names);
        }
        return this.listInput(value, path, c);
      }
      case "boolean":
        if (c.nullable) return this.triState(value, path);
        return el("input", { type: "checkbox", checked: Boolean(value), dataset: { path }, onchange: (e) => this.emit(path, e.target.checked) });
      case "enum":
        return el("select", { dataset: { path }, onchange: (e) => this.emit(path, e.target.value) }, c.options.map((o) => el("option", { value: o, selected: o === value }, String(o))));
      case "const":
        return el("span", { class: "const" }, String(c.node.const));
      case "string":
        return el("input", { type: "text", value: value ?? "", dataset: { path }, onchange: (e) => this.emit(path, e.target.value) });
      default:
        return this.jsonInput(value, path);
    }
  }

  weightNames(path, key) {
    if (!/\.weights\./.test(path)) return [];
    if (key === "outputs" || key === "terminal") return this.names.outputs;
    if (key === "inputs" || key === "input_rates") return this.names.inputs;
    return [];
  }

  numberInput(value, path, c) {
    const attrs = { type: "number", step: c.integer ? "1" : "any", value: value ?? "", dataset: { path }, placeholder: c.nullable ? "default" : "" };
    if (c.node.minimum !== undefined) attrs.min = c.node.minimum;
    if (c.node.maximum !== undefined) attrs.max = c.node.maximum;
    const input = el("input", attrs);
    input.addEventListener("change", () => {
      const t = input.value.trim();
      if (t === "") return this.emit(path, null);
      const v = Number(t);
      if (!Number.isFinite(v)) return this.showError(path, "expected a number");
      this.emit(path, v);
    });
    return input;
  }

  listInput(value, path, c) {
    const text = Array.isArray(value) ? value.join(", ") : value ?? "";
    const input = el("input", { type: "text", value: text, dataset: { path }, placeholder: c.nullable ? "default" : "" });
    input.addEventListener("change", () => {
      const t = input.value.trim();
      if (t === "") return this.emit(path, null);
      if (!c.listOnly && /^[^,\s;]+$/.test(t) && Number.isFinite(Number(t))) return this.emit(path, Number(t));
      const r = parseNumList(t, c.integer);
      if (r.error) return this.showError(path, r.error);
      this.emit(path, r.value);
    });
    return input;
  }

  triState(value, path) {
    const sel = el("select", { dataset: { path } },
      el("option", { value: "", selected: value === null || value === undefined }, "default"),
      el("option", { value: "true", selected: value === true }, "yes"),
      el("option", { value: "false", selected: value === false }, "no"));
    sel.addEventListener("change", () => this.emit(path, sel.value === "" ? null : sel.value === "true"));
    return sel;
  }

  jsonInput(value, path) {
    const text = value === undefined || value === null ? "" : JSON.stringify(value);
    const ta = el("textarea", { class: "json", rows: Math.min(6, Math.max(1, Math.ceil(text.length / 48))), spellcheck: "false", dataset: { path } });
    ta.value = text;
    ta.addEventListener("change", () => {
      const t = ta.value.trim();
      if (t === "") return this.emit(path, null);
      try {
        this.emit(path, JSON.parse(t));
      } catch (err) {
        this.showError(path, `not valid JSON: ${err.message}`);
      }
    });
    return ta;
  }

  // a weight list: one row per signal, each a number box and a log slider; emits the list
  weightList(value, path, names) {
    const vals = names.map((_, i) => (Array.isArray(value) ? value[i] : value));
    const box = el("div", { class: "weights", dataset: { path } });
    const current = vals.slice();
    names.forEach((name, i) => {
      box.append(this.weightRow(vals[i], `${path}.${i}`, name, (v) => {
        current[i] = v;
        const list = current.map((x) => (x === undefined || x === null ? null : x));
        if (list.some((x) => x === null)) return this.showError(path, `set every element (${names.join(", ")})`);
        this.emit(path, list);
      }));
    });
    return box;
  }

  // number box + logarithmic slider; onValue(v) or emit(path, v)
  weightRow(value, path, name, onValue) {
    const send = onValue || ((v) => this.emit(path, v));
    const v0 = typeof value === "number" ? value : null;
    const centre = v0 && v0 > 0 ? Math.log10(v0) : -1;
    const num = el("input", { type: "number", step: "any", min: "0", value: v0 ?? "", dataset: { path }, placeholder: "default", class: "weight-value" });
    const slider = el("input", {
      type: "range", min: String(centre - DECADES), max: String(centre + DECADES), step: "0.01",
      value: String(v0 && v0 > 0 ? centre : centre - DECADES), dataset: { path, slider: "1" }, "aria-label": `${name} weight (log scale)`,
    });
    const fromSlider = () => {
      const lv = Number(slider.value);
      // the slider's left end is zero (a weight may be switched off)
      const v = lv <= centre - DECADES + 1e-9 ? 0 : Number((10 ** lv).toPrecision(3));
      num.value = String(v);
      return v;
    };
    slider.addEventListener("input", fromSlider);
    slider.addEventListener("change", () => send(fromSlider()));
    num.addEventListener("change", () => {
      const v = Number(num.value);
      if (num.value.trim() === "" || !Number.isFinite(v) || v < 0) return this.showError(path, "a weight is a number >= 0");
      if (v > 0) slider.value = String(Math.max(Number(slider.min), Math.min(Number(slider.max), Math.log10(v))));
      else slider.value = slider.min;
      send(v);
    });
    return el("div", { class: "weight", dataset: { path } }, el("span", { class: "weight-name" }, name), slider, num);
  }

  // --- errors ---
  fieldFor(path) {
    let p = path;
    while (p) {
      if (this.fields.has(p)) return this.fields.get(p);
      const input = this.root.querySelector(`[data-path="${CSS.escape(p)}"]`);
      if (input) return input.closest(".field, .weight, .map-item, details") || input;
      p = p.includes(".") ? p.slice(0, p.lastIndexOf(".")) : "";
    }
    return null;
  }

  showError(path, message) {
    const f = this.fieldFor(path);
    if (!f) return false;
    f.classList.add("invalid");
    let msg = f.querySelector(":scope > .error");
    if (!msg) {
      msg = el("div", { class: "error", role: "alert" });
      f.append(msg);
    }
    msg.textContent = message;
    msg.dataset.path = path;
    for (let d = f.closest("details"); d; d = d.parentElement && d.parentElement.closest("details")) d.open = true;
    return true;
  }

  clearError(path) {
    const f = this.fieldFor(path);
    if (!f) return;
    f.classList.remove("invalid");
    const msg = f.querySelector(":scope > .error");
    if (msg) msg.remove();
  }

  clearErrors() {
    for (const f of this.root.querySelectorAll(".invalid")) f.classList.remove("invalid");
    for (const m of this.root.querySelectorAll(".error")) m.remove();
  }

  // a 422's detail list onto the fields; returns the items no field took
  markErrors(detail) {
    const rest = [];
    for (const d of detail || []) if (!d.path || !this.showError(d.path, d.message)) rest.push(d);
    return rest;
  }
}

export { same };
