// DP-GES in WebGL2: the passes of dpges/render/gl.py with the same GLSL files (docs/METHOD.md §14.3).
//
// 1. peel pass k = 1..K (surfels as instanced quads, exact ray-plane intersection, layer k =
//    the fragment after layer k-1 in (depth key, id) order), 2. blend pass (C_s, the packed
//    (D~1, D~2, T1, T2) texture, the culling depth), 3. additive sort-free Gaussian pass,
//    4. display: (C_s + C_G) / (1 + W_G). No sorting anywhere: rows that arrive later are just
//    more instances.

const MODES = {all: 0, surfels: 0, gaussians: 0, layer: 1, transmittance: 2, depth: 3, layers: 4};
export const VIEW_MODES = Object.keys(MODES);

export class WebGLError extends Error {}

/** Compile-time sources: programs.json (headers, constants, file lists) + the shader files. */
export async function loadPrograms(base = "") {
  const doc = await (await fetch(`${base}programs.json`)).json();
  const names = new Set();
  for (const p of Object.values(doc.programs)) for (const f of [...p.vertex, ...p.fragment]) names.add(f);
  const files = {};
  await Promise.all([...names].map(async (n) => {
    const r = await fetch(`${base}shaders/${n}`);
    if (!r.ok) throw new WebGLError(`shader ${n}: HTTP ${r.status}`);
    files[n] = await r.text();
  }));
  return {doc, files};
}

class GrowBuffer {
  // A vertex buffer that grows (copyBufferSubData) when more rows arrive than it holds.
  constructor(gl, bytesPerRow) { this.gl = gl; this.bpr = bytesPerRow; this.cap = 0; this.buf = gl.createBuffer(); }
  ensure(rows) {
    if (rows <= this.cap) return false;
    const gl = this.gl;
    const cap = Math.max(rows, Math.ceil(this.cap * 1.5), 1024);
    const nb = gl.createBuffer();
    gl.bindBuffer(gl.COPY_WRITE_BUFFER, nb);
    gl.bufferData(gl.COPY_WRITE_BUFFER, cap * this.bpr, gl.STATIC_DRAW);
    if (this.cap) {
      gl.bindBuffer(gl.COPY_READ_BUFFER, this.buf);
      gl.copyBufferSubData(gl.COPY_READ_BUFFER, gl.COPY_WRITE_BUFFER, 0, 0, this.cap * this.bpr);
    }
    gl.deleteBuffer(this.buf);
    this.buf = nb;
    this.cap = cap;
    return true;  // VAOs must be rebuilt
  }
  write(row, data) {
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buf);
    gl.bufferSubData(gl.ARRAY_BUFFER, row * this.bpr, data);
  }
}

class PrimitiveSet {
  constructor(gl, desc, half) {
    this.gl = gl;
    this.shDegree = desc.sh_degree; this.sbLobes = desc.sb_lobes; this.vec4s = desc.vec4s;
    this.half = half;  // float16 attributes (web format) or float32 (parsed PLY)
    this.count = 0;
    this.a = new GrowBuffer(gl, 16);
    this.b = new GrowBuffer(gl, (this.vec4s - 1) * (half ? 8 : 16));
    this.version = 0;
    if (desc.count) this.reserve(desc.count);
  }
  get nShVec4() { return Math.ceil((this.shDegree + 1) ** 2 / 4); }
  reserve(n) { if (this.a.ensure(n) | this.b.ensure(n)) this.version++; }
  append(start, count, a, b) {
    this.reserve(start + count);
    this.a.write(start, a);
    this.b.write(start, b);
    this.count = Math.max(this.count, start + count);
  }
}

export class Renderer {
  constructor(canvas, programs) {
    const gl = canvas.getContext("webgl2", {antialias: false, depth: false, alpha: false, preserveDrawingBuffer: true,
                                            premultipliedAlpha: false, powerPreference: "high-performance"});
    if (!gl) throw new WebGLError("this browser has no WebGL2: the viewer needs it (every current desktop and mobile browser has it; check that hardware acceleration or WebGL is not disabled)");
    this.gl = gl;
    this.canvas = canvas;
    this.programs = programs;
    this.notes = [];
    if (!gl.getExtension("EXT_color_buffer_float")) {
      throw new WebGLError("this browser lacks EXT_color_buffer_float: the DP-GES passes render into float textures, so nothing can be drawn here");
    }
    this.floatBlend = !!gl.getExtension("EXT_float_blend");
    if (!this.floatBlend) this.notes.push("EXT_float_blend missing: the Gaussians accumulate in half floats (slightly less precise)");
    this.timerExt = gl.getExtension("EXT_disjoint_timer_query_webgl2");
    this.compiled = {};
    this.vaos = {};
    this.targets = null;
    this.sets = null;
    this.settings = null;
    this.bounds = {lo: [Infinity, Infinity, Infinity], hi: [-Infinity, -Infinity, -Infinity], reach: 0, maxEps: 0};
    this.fixedBounds = null;
    this.empty = gl.createVertexArray();
  }

  info() {
    const gl = this.gl;
    const dbg = gl.getExtension("WEBGL_debug_renderer_info");
    return {vendor: gl.getParameter(dbg ? dbg.UNMASKED_VENDOR_WEBGL : gl.VENDOR),
            renderer: gl.getParameter(dbg ? dbg.UNMASKED_RENDERER_WEBGL : gl.RENDERER),
            version: gl.getParameter(gl.VERSION), floatBlend: this.floatBlend};
  }

  /** Start a model: settings + the two sets' colour layouts (rows come with append). */
  setModel(header) {
    if (this.sets) {  // a new model replaces the old one: free its buffers and VAOs
      for (const set of Object.values(this.sets)) { this.gl.deleteBuffer(set.a.buf); this.gl.deleteBuffer(set.b.buf); }
      for (const v of Object.values(this.vaos)) this.gl.deleteVertexArray(v.vao);
    }
    this.settings = header.settings;
    const half = header.format === "dpweb";
    this.sets = {surfels: new PrimitiveSet(this.gl, header.surfels, half),
                 gaussians: new PrimitiveSet(this.gl, header.gaussians, half)};
    this.fixedBounds = header.bounds ? {centre: header.bounds.centre, radius: header.bounds.radius} : null;
    this.bounds = {lo: [Infinity, Infinity, Infinity], hi: [-Infinity, -Infinity, -Infinity], reach: 0, maxEps: 0};
    this.vaos = {};
  }

  append(set, start, count, a, b) {
    const s = this.sets[set];
    s.append(start, count, a, b);
    const bd = this.bounds;
    for (let i = 0; i < count; i++) {
      for (let k = 0; k < 3; k++) { const v = a[4 * i + k]; if (v < bd.lo[k]) bd.lo[k] = v; if (v > bd.hi[k]) bd.hi[k] = v; }
      if (set === "surfels") bd.maxEps = Math.max(bd.maxEps, a[4 * i + 3]);
    }
    if (!s.half) {  // parsed PLY: float32 rows, the extents are at hand (web format: in its header)
      const n = s.vec4s - 1;
      for (let i = 0; i < count; i++) {
        const o = i * n * 4;
        const r = set === "surfels" ? Math.max(Math.hypot(b[o], b[o + 1], b[o + 2]), Math.hypot(b[o + 4], b[o + 5], b[o + 6]))
                                    : Math.max(b[o + 4], b[o + 5], b[o + 6]);
        if (r > bd.reach) bd.reach = r;
      }
    }
  }

  sphere() {
    if (this.fixedBounds) return this.fixedBounds;
    const {lo, hi, reach} = this.bounds;
    if (!(lo[0] <= hi[0])) return {centre: [0, 0, 0], radius: 1};
    const centre = [0, 1, 2].map((k) => 0.5 * (lo[k] + hi[k]));
    const radius = 0.5 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) + 4 * reach;
    return {centre, radius};
  }

  _program(name, K, extra = {}) {
    const set = name === "gaussian" ? this.sets.gaussians : this.sets.surfels;
    const defines = {DP_SH_VEC4: set.nShVec4, DP_SB_LOBES: set.sbLobes, DP_NCOL: set.vec4s - 3};
    if (name !== "peel") defines.DP_NUM_LAYERS = K;  // the peel program is the same for every K
    Object.assign(defines, extra);
    const key = `${name}|${JSON.stringify(defines)}|${JSON.stringify(this._constants())}`;
    if (this.compiled[key]) return this.compiled[key];
    const gl = this.gl, {doc, files} = this.programs;
    let consts = doc.constants;
    for (const [k, v] of Object.entries(this._constants())) {
      consts = consts.replace(new RegExp(`#define ${k} .*\\n`), `#define ${k} ${Number(v).toPrecision(17)}\n`);
    }
    const head = doc.headers.es300 + consts + Object.entries(defines).map(([k, v]) => `#define ${k} ${v}\n`).join("");
    const p = doc.programs[name];
    const compile = (type, list) => {
      const sh = gl.createShader(type);
      gl.shaderSource(sh, head + list.map((f) => files[f]).join(""));
      gl.compileShader(sh);
      if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new WebGLError(`${name} shader: ${gl.getShaderInfoLog(sh)}`);
      return sh;
    };
    const prog = gl.createProgram();
    gl.attachShader(prog, compile(gl.VERTEX_SHADER, p.vertex));
    gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, p.fragment));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new WebGLError(`${name} program: ${gl.getProgramInfoLog(prog)}`);
    const uniforms = {};
    const n = gl.getProgramParameter(prog, gl.ACTIVE_UNIFORMS);
    for (let i = 0; i < n; i++) { const u = gl.getActiveUniform(prog, i); uniforms[u.name] = gl.getUniformLocation(prog, u.name); }
    return (this.compiled[key] = {prog, uniforms, name, set});
  }

  _constants() {
    const s = this.settings || {};
    return {DP_CUTOFF: s.cutoff ?? 3.4, DP_MIP_FILTER: s.mip ?? 0.1, DP_FRUSTUM_CLAMP: s.clamp ?? 1.3};
  }

  _vao(p) {
    const gl = this.gl, set = p.set;
    const key = `${p.name}|${set.vec4s}`;
    const cached = this.vaos[key];
    if (cached && cached.prog === p.prog && cached.version === set.version) return cached.vao;
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const restStride = (set.vec4s - 1) * (set.half ? 8 : 16);
    for (let i = 0; i < set.vec4s; i++) {
      const name = i < 3 ? `a_g${i}` : `a_c${i - 3}`;
      const loc = gl.getAttribLocation(p.prog, name);
      if (loc < 0) continue;
      gl.enableVertexAttribArray(loc);
      if (i === 0) {
        gl.bindBuffer(gl.ARRAY_BUFFER, set.a.buf);
        gl.vertexAttribPointer(loc, 4, gl.FLOAT, false, 16, 0);
      } else {
        gl.bindBuffer(gl.ARRAY_BUFFER, set.b.buf);
        gl.vertexAttribPointer(loc, 4, set.half ? gl.HALF_FLOAT : gl.FLOAT, false, restStride, (i - 1) * (set.half ? 8 : 16));
      }
      gl.vertexAttribDivisor(loc, 1);
    }
    gl.bindVertexArray(null);
    if (cached) gl.deleteVertexArray(cached.vao);
    this.vaos[key] = {vao, prog: p.prog, version: set.version};
    return vao;
  }

  /** Render targets for w x h and K layers (layer textures only for the layers in use: at 4K a
   * layer costs 24 bytes a pixel). */
  _targets(w, h, K) {
    if (this.targets && this.targets.w === w && this.targets.h === h && this.targets.K >= K) return this.targets;
    const gl = this.gl;
    if (this.targets) {
      for (const t of this.targets.textures) gl.deleteTexture(t);
      for (const f of this.targets.fbos) gl.deleteFramebuffer(f);
    }
    const tex = (fmt) => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texStorage2D(gl.TEXTURE_2D, 1, fmt, w, h);
      for (const [p, v] of [[gl.TEXTURE_MIN_FILTER, gl.NEAREST], [gl.TEXTURE_MAG_FILTER, gl.NEAREST],
                            [gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE], [gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE]]) {
        gl.texParameteri(gl.TEXTURE_2D, p, v);
      }
      return t;
    };
    const depth = tex(gl.DEPTH_COMPONENT24);
    const layers = [...Array(K).keys()];
    const col = layers.map(() => tex(gl.RGBA16F));
    const key = layers.map(() => tex(gl.RGBA32F));
    const acc = tex(this.floatBlend ? gl.RGBA32F : gl.RGBA16F);
    const dt = tex(gl.RGBA32F), dt2 = tex(gl.RGBA32F);
    const fbo = (colours) => {
      const f = gl.createFramebuffer();
      gl.bindFramebuffer(gl.FRAMEBUFFER, f);
      colours.forEach((t, i) => gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0 + i, gl.TEXTURE_2D, t, 0));
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.TEXTURE_2D, depth, 0);
      gl.drawBuffers(colours.map((_, i) => gl.COLOR_ATTACHMENT0 + i));
      const st = gl.checkFramebufferStatus(gl.FRAMEBUFFER);
      if (st !== gl.FRAMEBUFFER_COMPLETE) throw new WebGLError(`render target incomplete (0x${st.toString(16)})`);
      return f;
    };
    const peel = layers.map((k) => fbo([col[k], key[k]]));
    // the blend pass writes only what the frame reads: DT for K >= 2, DT2 for K = 4 and two views
    const blend = {"00": fbo([acc]), "10": fbo([acc, dt]), "11": fbo([acc, dt, dt2])};
    const gauss = fbo([acc]);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    this.targets = {w, h, K, depth, col, key, acc, dt, dt2, peel, blend, gauss,
                    textures: [depth, ...col, ...key, acc, dt, dt2], fbos: [...peel, ...Object.values(blend), gauss]};
    return this.targets;
  }

  _bind(unit, tex) { const gl = this.gl; gl.activeTexture(gl.TEXTURE0 + unit); gl.bindTexture(gl.TEXTURE_2D, tex); }

  _cameraUniforms(p, cam, near) {
    const gl = this.gl, u = p.uniforms, R = cam.R, t = cam.t;
    // column-major world->camera matrix
    const m = new Float32Array([R[0], R[3], R[6], 0, R[1], R[4], R[7], 0, R[2], R[5], R[8], 0, t[0], t[1], t[2], 1]);
    if (u.u_view) gl.uniformMatrix4fv(u.u_view, false, m);
    if (u.u_intr) gl.uniform4f(u.u_intr, cam.fx, cam.fy, cam.cx, cam.cy);
    if (u.u_size) gl.uniform2f(u.u_size, cam.width, cam.height);
    const c = cameraCentre(cam);
    if (u.u_campos) gl.uniform3f(u.u_campos, c[0], c[1], c[2]);
    if (u.u_near) gl.uniform1f(u.u_near, near);
  }

  /** Draw one frame into the canvas (its size = the camera's). opts: numLayers, rimWeight,
   * mode (VIEW_MODES), layer (0-based), background [r, g, b]. */
  draw(cam, opts = {}) {
    const gl = this.gl;
    if (!this.sets) return;
    const s = this.settings;
    const K = opts.numLayers || s.num_layers;
    const w = opts.rimWeight ?? s.rim_weight;
    const mode = opts.mode || "all";
    const bg = opts.background || s.background || [0, 0, 0];
    const near = s.near;
    const sph = this.sphere();
    const c = cameraCentre(cam);
    const dist = Math.hypot(c[0] - sph.centre[0], c[1] - sph.centre[1], c[2] - sph.centre[2]);
    const far = Math.max((dist + sph.radius + this.bounds.maxEps) * 1.05, near * 4);
    const depthMap = [Math.log(near), 1 / Math.log(far / near)];
    const shownDepth = [Math.max(near, dist - sph.radius), Math.max(dist + sph.radius, 2 * near)];
    if (this.canvas.width !== cam.width || this.canvas.height !== cam.height) {
      this.canvas.width = cam.width; this.canvas.height = cam.height;
    }
    const tg = this._targets(cam.width, cam.height, K);
    gl.viewport(0, 0, cam.width, cam.height);
    gl.disable(gl.BLEND); gl.disable(gl.CULL_FACE); gl.enable(gl.DEPTH_TEST);

    // 1. peel passes
    const S = this.sets.surfels;
    const peel = this._program("peel", K);
    gl.useProgram(peel.prog);
    this._cameraUniforms(peel, cam, near);
    const pu = peel.uniforms;
    gl.uniform2f(pu.u_depth_map, depthMap[0], depthMap[1]);
    gl.uniform1f(pu.u_w, w);
    if (pu.u_prev_key) gl.uniform1i(pu.u_prev_key, 0);
    gl.depthFunc(gl.LESS); gl.depthMask(true);
    const drawSurfels = mode !== "gaussians" && S.count > 0;
    const vaoS = drawSurfels ? this._vao(peel) : null;
    for (let k = 0; k < K; k++) {
      gl.bindFramebuffer(gl.FRAMEBUFFER, tg.peel[k]);
      gl.clearBufferfv(gl.COLOR, 0, [0, 0, 0, 0]);
      gl.clearBufferfv(gl.COLOR, 1, [0, 0, 0, 0]);
      gl.clearBufferfv(gl.DEPTH, 0, [1]);
      if (!drawSurfels) continue;
      // layer k-1's key (nothing for k = 0: a texture that is also a render target is an error)
      this._bind(0, k > 0 ? tg.key[k - 1] : null);
      gl.uniform1i(pu.u_layer, k);
      gl.bindVertexArray(vaoS);
      gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, S.count);
    }
    // 2. blend pass
    const dt2 = K === 4 || mode === "transmittance" || mode === "layers";
    const dt = K >= 2 || dt2;
    const blend = this._program("blend", K, {DP_BLEND_DT: dt ? 1 : 0, DP_BLEND_DT2: dt2 ? 1 : 0});
    gl.useProgram(blend.prog);
    const bu = blend.uniforms;
    gl.uniform2f(bu.u_depth_map, depthMap[0], depthMap[1]);
    gl.uniform3f(bu.u_bg, bg[0], bg[1], bg[2]);
    for (let k = 0; k < K; k++) {
      this._bind(2 * k, tg.col[k]); this._bind(2 * k + 1, tg.key[k]);
      gl.uniform1i(bu[`u_col${k}`], 2 * k); gl.uniform1i(bu[`u_key${k}`], 2 * k + 1);
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, tg.blend[`${dt ? 1 : 0}${dt2 ? 1 : 0}`]);
    gl.depthFunc(gl.ALWAYS); gl.depthMask(true);
    gl.bindVertexArray(this.empty);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    for (let k = 0; k < 2 * K; k++) this._bind(k, null);
    // 3. Gaussians
    const G = this.sets.gaussians;
    if (mode !== "surfels" && G.count > 0) {
      const gp = this._program("gaussian", K);
      gl.useProgram(gp.prog);
      this._cameraUniforms(gp, cam, near);
      const gu = gp.uniforms;
      gl.uniform2f(gu.u_depth_map, depthMap[0], depthMap[1]);
      this._bind(0, tg.dt); this._bind(1, tg.dt2);
      if (gu.u_dt) gl.uniform1i(gu.u_dt, 0);
      if (gu.u_dt2) gl.uniform1i(gu.u_dt2, 1);
      gl.bindFramebuffer(gl.FRAMEBUFFER, tg.gauss);
      gl.depthFunc(gl.LESS); gl.depthMask(false);
      gl.enable(gl.BLEND); gl.blendFunc(gl.ONE, gl.ONE); gl.blendEquation(gl.FUNC_ADD);
      gl.bindVertexArray(this._vao(gp));
      gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, G.count);
      gl.disable(gl.BLEND); gl.depthMask(true);
      this._bind(0, null); this._bind(1, null);
    }
    // 4. display into the canvas (image row 0 at the top)
    const dp = this._program("display", K, {DP_DISPLAY_MODE: MODES[mode]});
    gl.useProgram(dp.prog);
    const du = dp.uniforms;
    const lk = Math.min(Math.max(opts.layer || 0, 0), K - 1);
    [tg.acc, tg.dt, tg.dt2, tg.col[lk], tg.key[lk]].forEach((t, i) => this._bind(i, t));
    ["u_acc", "u_dt", "u_dt2", "u_layer_col", "u_layer_key"].forEach((n, i) => { if (du[n]) gl.uniform1i(du[n], i); });
    gl.uniform1i(du.u_flip, 1);
    if (du.u_depth_map) gl.uniform2f(du.u_depth_map, depthMap[0], depthMap[1]);
    if (du.u_bg) gl.uniform3f(du.u_bg, bg[0], bg[1], bg[2]);
    if (du.u_depth_range) gl.uniform2f(du.u_depth_range, shownDepth[0], shownDepth[1]);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.disable(gl.DEPTH_TEST);
    gl.bindVertexArray(this.empty);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    for (let i = 0; i < 5; i++) this._bind(i, null);
    gl.bindVertexArray(null);
  }

  /** Wait until the GPU has finished (a 1-pixel readPixels forces it, gl.finish alone may not). */
  sync() {
    const gl = this.gl;
    const px = new Uint8Array(4);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
  }

  /** The canvas as RGBA bytes, row 0 = the image's top row. */
  pixels() {
    const gl = this.gl, w = this.canvas.width, h = this.canvas.height;
    const raw = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, raw);
    const out = new Uint8Array(w * h * 4);
    for (let y = 0; y < h; y++) out.set(raw.subarray((h - 1 - y) * w * 4, (h - y) * w * 4), y * w * 4);
    return out;
  }
}

/** Camera centre -R^T t of an OpenCV camera {R (row-major 9), t}. */
export function cameraCentre(cam) {
  const R = cam.R, t = cam.t;
  return [-(R[0] * t[0] + R[3] * t[1] + R[6] * t[2]), -(R[1] * t[0] + R[4] * t[1] + R[7] * t[2]),
          -(R[2] * t[0] + R[5] * t[1] + R[8] * t[2])];
}
