// The studio's 3-D view: viser's own web client (served by the viser server inside the API
// process, loopback only) in an iframe, showing the run the studio shows.
//
// mountView3d(root, ctx): ctx.currentRun() -> run id or null; ctx.onRunChange(cb) calls
// cb(id) when the studio shows another run. PUT /api/viewer {run} selects the run viser
// shows; viser's panel (inside the iframe) has play/pause, the k slider, speed and "follow
// live". Plain ES module, no build step.

import { api, postJSON, el } from "./api.js";

const STYLE = {
  root: "display:flex;flex-direction:column;gap:6px;height:100%;min-height:480px",
  bar: "display:flex;gap:12px;align-items:center;font-size:13px",
  msg: "margin:0;padding:8px 10px;border-radius:4px;background:#f4f4f5;color:#333",
  frame: "flex:none;width:100%;height:calc(100vh - 170px);min-height:460px;border:1px solid #ccc;border-radius:4px;background:#fff",
};
const LOOPBACK = new Set(["127.0.0.1", "localhost", "[::1]", "::1"]);

export function mountView3d(root, ctx) {
  const msg = el("p", { id: "view3d-msg", role: "status", style: STYLE.msg });
  const open = el("a", { id: "view3d-open", target: "_blank", rel: "noopener", hidden: true }, "open in its own tab");
  const bar = el("div", { class: "view3d-bar", style: STYLE.bar }, msg, open);
  const frame = el("iframe", { id: "view3d-frame", title: "3-D view of the run (viser)", style: STYLE.frame, hidden: true });
  root.setAttribute("style", STYLE.root);
  root.replaceChildren(bar, frame);

  const state = { info: null, run: null, token: 0 };

  function say(text, kind = "info") {
    msg.textContent = text;
    msg.dataset.state = kind;
    msg.style.background = kind === "error" ? "#fdecea" : kind === "warn" ? "#fff6e0" : "#f4f4f5";
  }

  function embed(url) {
    if (frame.getAttribute("src") !== url) frame.setAttribute("src", url);
    frame.hidden = false;
    open.href = url;
    open.hidden = false;
  }

  async function info() {
    if (!state.info) state.info = await api("/viewer");
    return state.info;
  }

  async function show(runId) {
    const token = ++state.token;
    state.run = runId || null;
    let v;
    try {
      v = await info();
    } catch (err) {
      say(`The 3-D view is unavailable: ${err.message}`, "error");
      return;
    }
    if (token !== state.token) return;
    if (!v.enabled) {
      frame.hidden = true;
      open.hidden = true;
      say("The 3-D view is disabled on this server (MPC_STUDIO_VISER=false).", "warn");
      return;
    }
    if (!runId) {
      say("No run yet: run a problem with a scene (cartpole, quadrotor, …) to see it in 3-D.");
      embed(v.url);
      return;
    }
    say("Loading the run into the 3-D view…");
    try {
      const s = await postJSON("/viewer", { run: runId }, "PUT");
      if (token !== state.token) return;
      const where = LOOPBACK.has(location.hostname) ? "" : " (viser listens on the server's loopback only: if the view stays blank, reach it through a proxy, see docs/viewer.md)";
      say(`Run ${runId.slice(0, 8)}: ${s.live ? "live" : `${s.samples} samples`} — play, pause, scrub and speed are in viser's panel${where}.`);
      embed(s.url || v.url);
    } catch (err) {
      if (token !== state.token) return;
      frame.hidden = true;
      open.hidden = true;
      if (err.status === 422) say(`No 3-D view for this run: ${err.message}. A problem needs a scene section (docs/problem-format.md, section 9).`, "warn");
      else if (err.status === 409) say(`The 3-D view is unavailable: ${err.message}`, "warn");
      else say(`The 3-D view could not show run ${runId}: ${err.message}`, "error");
    }
  }

  ctx.onRunChange((id) => show(id));
  show(ctx.currentRun());
  return { show };
}
