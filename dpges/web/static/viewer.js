// The page: loading (URL, ?url=, drag-and-drop, file picker), controls, toggles, stats, and the
// test/automation API `window.dpges`. Rendering is renderer.js, parsing loader-worker.js.
//
// URL: ?url=MODEL opens a model (default: viewer-config.json's "url"); ?size=WxH fixes the
// canvas size (1:1 pixels; tests and screenshots); #eye=..&target=..&up=..&fov=.. is the view,
// kept up to date so a view can be shared.
import {ViewCamera} from "./camera.js";
import {Renderer, VIEW_MODES, WebGLError, loadPrograms} from "./renderer.js";

const $ = (id) => document.getElementById(id);
const canvas = $("view");
const params = new URLSearchParams(location.search);
const fixedSize = /^(\d+)x(\d+)$/.exec(params.get("size") || "");

const state = {mode: "all", layer: 0, numLayers: null, ges: false, background: null, loading: false,
               header: null, counts: {surfels: 0, gaussians: 0}, expected: {surfels: null, gaussians: null},
               bytes: 0, total: null, skipped: 0, error: null, frameMs: [], lastMs: null, userMoved: false,
               exactCamera: null, t0: 0, firstSurfelMs: null, doneMs: null};
let renderer = null;
let view = null;
let worker = null;
let dirty = true;
let resolveReady, resolveSurfels;
const ready = new Promise((r) => { resolveReady = r; });
const surfelsReady = new Promise((r) => { resolveSurfels = r; });

function showError(msg) {
  state.error = msg;
  const e = $("error");
  e.textContent = msg;
  e.classList.add("show");
  resolveReady({error: msg});
  resolveSurfels({error: msg});
}

function size() {
  if (fixedSize) return [Number(fixedSize[1]), Number(fixedSize[2])];
  const dpr = Math.min(window.devicePixelRatio || 1, 2);
  return [Math.max(1, Math.round(canvas.clientWidth * dpr)), Math.max(1, Math.round(canvas.clientHeight * dpr))];
}

function camera() {
  if (state.exactCamera) return state.exactCamera;
  const [w, h] = size();
  return view.opencv(w, h);
}

function settingsNow() {
  const s = state.header.settings;
  return {numLayers: state.ges ? 1 : (state.numLayers || s.num_layers), rimWeight: state.ges ? 255 : s.rim_weight,
          mode: state.mode, layer: state.layer, background: state.background || s.background || [0, 0, 0]};
}

function render() {
  if (!renderer || !state.header || !view || state.broken) return null;
  const t0 = performance.now();
  try {
    renderer.draw(camera(), settingsNow());
    renderer.sync();  // forced completion: the time below is the frame's real cost
  } catch (e) {
    state.broken = true;  // a shader or render-target failure: say so once, stop drawing
    showError(e instanceof WebGLError ? e.message : `drawing failed: ${e.message}`);
    return null;
  }
  const ms = performance.now() - t0;
  state.lastMs = ms;
  state.frameMs.push(ms);
  if (state.frameMs.length > 30) state.frameMs.shift();
  return ms;
}

function median(a) { const s = [...a].sort((x, y) => x - y); return s.length ? s[Math.floor(s.length / 2)] : null; }

function updateStats() {
  const el = $("stats");
  if (!state.header) { el.textContent = state.error ? "error" : (state.loading ? "loading…" : "no model loaded"); return; }
  const c = state.counts, e = state.expected, s = settingsNow();
  const [w, h] = state.exactCamera ? [state.exactCamera.width, state.exactCamera.height] : size();
  const of = (k) => (e[k] != null && e[k] !== c[k] ? ` / ${e[k]}` : "");
  const med = median(state.frameMs);
  el.textContent = [
    `surfels   ${c.surfels}${of("surfels")}`,
    `Gaussians ${c.gaussians}${of("gaussians")}`,
    `${w} x ${h}   K = ${s.numLayers}   w = ${s.rimWeight}${state.ges ? "  (GES mode)" : ""}`,
    `view: ${state.mode}${state.mode === "layer" || state.mode === "depth" ? ` ${state.layer + 1}` : ""}`,
    `frame ${med == null ? "–" : med.toFixed(1)} ms (median of ${state.frameMs.length}, draw + forced sync)`,
    state.skipped ? `${state.skipped} row(s) with NaN/inf skipped` : "",
  ].filter(Boolean).join("\n");
  for (const b of document.querySelectorAll("#modes button")) b.classList.toggle("on", b.dataset.mode === state.mode);
  $("ges").classList.toggle("on", state.ges);
}

let hashTimer = null;
function updateHash() {
  if (!view || state.exactCamera) return;
  clearTimeout(hashTimer);
  hashTimer = setTimeout(() => history.replaceState(null, "", `${location.pathname}${location.search}#${view.toHash()}`), 150);
}

// ---- the frame loop: draws when something changed, never on a timer ------------------------
const keys = new Set();
let lastFrame = performance.now();
function frame(now) {
  const dt = Math.min((now - lastFrame) / 1000, 0.1);
  lastFrame = now;
  if (view && keys.size) {
    const speed = (state.header ? Math.max(renderer.sphere().radius, 1e-3) : 1) * (keys.has("Shift") ? 4 : 1) * dt;
    const f = (keys.has("w") ? 1 : 0) - (keys.has("s") ? 1 : 0);
    const r = (keys.has("d") ? 1 : 0) - (keys.has("a") ? 1 : 0);
    const u = (keys.has("e") ? 1 : 0) - (keys.has("q") ? 1 : 0);
    if (f || r || u) { view.fly(f * speed, r * speed, u * speed); moved(); }
  }
  // While a model streams in, new rows alone redraw at most every max(250 ms, 4 frame times): on
  // a slow renderer a frame per chunk would hold up the chunks behind it (a move still redraws).
  const waitMs = state.loading && !keys.size && !state.moving ? Math.max(250, 4 * (state.lastMs || 0)) : 0;
  if (dirty && now - (state.lastDraw || 0) >= waitMs) {
    dirty = false;
    state.moving = false;
    state.lastDraw = now;
    render();
    updateStats();
  }
  requestAnimationFrame(frame);
}
function moved() { state.userMoved = true; state.moving = true; state.exactCamera = null; dirty = true; updateHash(); }

// ---- loading ---------------------------------------------------------------------------------
function homeCamera() {
  const h = state.header;
  const sph = renderer.sphere();
  if (h.cameras && h.cameras.length) {
    const c = h.cameras[0];
    const eye = ViewCamera.fromOpenCV(c, 1, null).eye;
    const dist = Math.hypot(eye[0] - sph.centre[0], eye[1] - sph.centre[1], eye[2] - sph.centre[2]);
    return ViewCamera.fromOpenCV(c, dist, h.up);
  }
  return ViewCamera.around(sph.centre, sph.radius, h.up || [0, 0, 1]);
}

/** Reset (R) returns to the model's start view, whatever view the page was opened with. */
function setHome() { if (view) view.home = homeCamera().home; }

function load(source) {
  if (worker) worker.terminate();
  $("error").classList.remove("show");
  state.broken = false;
  Object.assign(state, {header: null, loading: true, counts: {surfels: 0, gaussians: 0}, bytes: 0, total: null,
                        skipped: 0, error: null, t0: performance.now(), firstSurfelMs: null, doneMs: null});
  $("progress").style.display = "block";
  worker = new Worker(new URL("./loader-worker.js", import.meta.url), {type: "module"});
  worker.onerror = (e) => showError(`the loader failed: ${e.message || e}`);
  worker.onmessage = ({data: m}) => {
    if (m.type === "size") state.total = m.total;
    else if (m.type === "progress") {
      state.bytes = m.loaded;
      const frac = state.total ? m.loaded / state.total : 0;
      $("bar").style.width = `${(100 * frac).toFixed(1)}%`;
      $("progress-text").textContent = `${(m.loaded / 1e6).toFixed(1)}${state.total ? ` / ${(state.total / 1e6).toFixed(1)}` : ""} MB`;
    } else if (m.type === "header") {
      state.header = m;
      state.expected = {surfels: m.surfels.count, gaussians: m.gaussians.count};
      renderer.setModel(m);
      const fromHash = ViewCamera.fromHash(location.hash);
      if (fromHash) { view = fromHash; state.userMoved = true; if (m.bounds) setHome(); }
      else if (m.bounds) view = homeCamera();
      if (m.surfels.count === 0) surfelsArrived();
      dirty = true;
    } else if (m.type === "rows") {
      renderer.append(m.set, m.start, m.count, m.a, m.b);
      state.counts[m.set] = Math.max(state.counts[m.set], m.start + m.count);
      if (!view) view = homeCamera();
      if (m.set === "surfels" && state.expected.surfels != null && state.counts.surfels >= state.expected.surfels) surfelsArrived();
      dirty = true;
    } else if (m.type === "done") {
      state.skipped = m.skipped;
      state.loading = false;
      state.doneMs = performance.now() - state.t0;
      $("progress").style.display = "none";
      if (!state.userMoved && state.header.bounds == null) view = homeCamera();  // PLY: bounds known now
      else setHome();
      surfelsArrived();
      dirty = true;
      render();
      updateStats();
      resolveReady({counts: state.counts, skipped: state.skipped, ms: state.doneMs});
    } else if (m.type === "error") {
      $("progress").style.display = "none";
      state.loading = false;
      showError(`could not open ${source.name || source.url}: ${m.message}`);
    }
  };
  worker.postMessage(source);
}

function surfelsArrived() {
  if (state.firstSurfelMs != null) return;
  state.firstSurfelMs = performance.now() - state.t0;
  render();  // the surfel picture, before the Gaussians are in
  updateStats();
  resolveSurfels({counts: {...state.counts}, ms: state.firstSurfelMs});
}

// ---- input -------------------------------------------------------------------------------------
function press(key) {
  const k = key.length === 1 ? key.toLowerCase() : key;
  const idx = "1234567".indexOf(k);
  if (idx >= 0) state.mode = VIEW_MODES[idx];
  else if (k === "[") state.layer = Math.max(0, state.layer - 1);
  else if (k === "]") state.layer = Math.min(settingsNow().numLayers - 1, state.layer + 1);
  else if (k === "k") { state.numLayers = (settingsNow().numLayers % 4) + 1; state.ges = false; }
  else if (k === "g") state.ges = !state.ges;
  else if (k === "b") { const bg = settingsNow().background; state.background = bg[0] > 0.5 ? [0, 0, 0] : [1, 1, 1]; }
  else if (k === "r") { if (view) { view.reset(); moved(); } }
  else if (k === "h") $("panel").classList.toggle("hidden");
  else return false;
  state.layer = Math.min(state.layer, settingsNow().numLayers - 1);
  dirty = true;
  return true;
}

window.addEventListener("keydown", (e) => {
  if (e.target.tagName === "INPUT") return;
  const k = e.key.length === 1 ? e.key.toLowerCase() : e.key;
  if ("wasdqe".includes(k) && k.length === 1) { keys.add(k); e.preventDefault(); return; }
  if (k === "Shift") { keys.add("Shift"); return; }
  if (press(e.key)) e.preventDefault();
});
window.addEventListener("keyup", (e) => { keys.delete(e.key.length === 1 ? e.key.toLowerCase() : e.key); });
window.addEventListener("blur", () => keys.clear());

const pointers = new Map();
let gesture = null;
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("pointerdown", (e) => {
  canvas.setPointerCapture(e.pointerId);
  pointers.set(e.pointerId, {x: e.clientX, y: e.clientY, button: e.button, shift: e.shiftKey});
  gesture = null;
});
canvas.addEventListener("pointerup", (e) => { pointers.delete(e.pointerId); gesture = null; });
canvas.addEventListener("pointercancel", (e) => { pointers.delete(e.pointerId); gesture = null; });
canvas.addEventListener("pointermove", (e) => {
  const p = pointers.get(e.pointerId);
  if (!p || !view) return;
  const dx = e.clientX - p.x, dy = e.clientY - p.y;
  const h = canvas.clientHeight || 1;
  if (pointers.size === 1) {
    if (p.button === 0 && !p.shift && !e.shiftKey) view.orbit(dx * Math.PI / h, dy * Math.PI / h);
    else view.pan(dx, dy, h);
  } else if (pointers.size === 2) {  // two fingers: pan by the midpoint, pinch to dolly
    const [a, b] = [...pointers.values()];
    const before = {mx: (a.x + b.x) / 2, my: (a.y + b.y) / 2, d: Math.hypot(a.x - b.x, a.y - b.y)};
    p.x = e.clientX; p.y = e.clientY;
    const [a2, b2] = [...pointers.values()];
    const after = {mx: (a2.x + b2.x) / 2, my: (a2.y + b2.y) / 2, d: Math.hypot(a2.x - b2.x, a2.y - b2.y)};
    view.pan(after.mx - before.mx, after.my - before.my, h);
    if (before.d > 0 && after.d > 0) view.dolly(Math.log(after.d / before.d) / Math.log(1 / 0.85));
    moved();
    return;
  }
  p.x = e.clientX; p.y = e.clientY;
  moved();
});
canvas.addEventListener("wheel", (e) => { if (view) { view.dolly(-Math.sign(e.deltaY)); moved(); } e.preventDefault(); },
                        {passive: false});
window.addEventListener("resize", () => { dirty = true; });
canvas.addEventListener("webglcontextlost", (e) => {
  e.preventDefault();
  state.broken = true;
  showError("the WebGL context was lost (GPU reset or out of GPU memory); reload the page to view the model again");
});

for (const b of document.querySelectorAll("#modes button")) b.onclick = () => press(String(VIEW_MODES.indexOf(b.dataset.mode) + 1));
$("layer-prev").onclick = () => press("[");
$("layer-next").onclick = () => press("]");
$("cycle-k").onclick = () => press("k");
$("ges").onclick = () => press("g");
$("bg").onclick = () => press("b");
$("reset").onclick = () => press("r");
$("hide").onclick = () => press("h");
$("file").onchange = (e) => { const f = e.target.files[0]; if (f) load({file: f, name: f.name}); };
window.addEventListener("dragover", (e) => { e.preventDefault(); $("drop").classList.add("show"); });
window.addEventListener("dragleave", () => $("drop").classList.remove("show"));
window.addEventListener("drop", (e) => {
  e.preventDefault();
  $("drop").classList.remove("show");
  const f = e.dataTransfer.files[0];
  if (f) load({file: f, name: f.name});
});

// ---- start ---------------------------------------------------------------------------------------
async function main() {
  if (fixedSize) {
    document.body.classList.add("fixed");
    canvas.style.width = `${fixedSize[1]}px`;
    canvas.style.height = `${fixedSize[2]}px`;
  }
  try {
    renderer = new Renderer(canvas, await loadPrograms(""));
  } catch (e) {
    showError(e instanceof WebGLError ? e.message : `the viewer could not start: ${e.message}`);
    return;
  }
  $("notes").textContent = renderer.notes.join("\n");
  let url = params.get("url");
  if (!url) {
    try { url = (await (await fetch("viewer-config.json")).json()).url; } catch (e) { url = null; }
  }
  if (url) load({url, name: url});
  else { state.error = null; updateStats(); }
  requestAnimationFrame(frame);
}

// The automation API (tests, benchmarks, scripts).
window.dpges = {
  ready, surfelsReady,
  state: () => ({mode: state.mode, counts: {...state.counts}, expected: {...state.expected}, error: state.error,
                 loading: state.loading, hash: view ? view.toHash() : null, firstSurfelMs: state.firstSurfelMs,
                 doneMs: state.doneMs, info: renderer ? renderer.info() : null, lastMs: state.lastMs}),
  /** Render with an exact OpenCV camera {R (9, row-major), t, fx, fy, cx, cy, width, height}. */
  setCamera(cam) { state.exactCamera = cam; render(); updateStats(); },
  setView(hash) {
    const home = view ? view.home : null;
    view = ViewCamera.fromHash(hash);
    if (home) view.home = home;
    state.exactCamera = null; render(); updateStats(); return view.toHash();
  },
  press(key) { press(key); render(); updateStats(); },
  render: () => render(),
  /** The canvas as base64 RGBA, rows top to bottom. */
  pixels() {
    render();
    const px = renderer.pixels();
    let s = "";
    for (let i = 0; i < px.length; i += 0x8000) s += String.fromCharCode(...px.subarray(i, i + 0x8000));
    return btoa(s);
  },
  /** n frames of the current view, each drawn and forced to complete: the median ms. */
  benchmark(n = 20, opts = {}) {
    if (opts.ges !== undefined) state.ges = opts.ges;
    if (opts.numLayers !== undefined) state.numLayers = opts.numLayers;
    const times = [];
    for (let i = 0; i < n; i++) times.push(render());
    return {median: median(times), times};
  },
};

main();
