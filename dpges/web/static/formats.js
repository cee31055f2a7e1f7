// Model files for the browser viewer, parsed as their bytes arrive (used by loader-worker.js).
//
// * model.dpweb (dpges/web/format.py): already packed GPU rows, surfels first, Gaussians in
//   chunks; each block is uploaded as it is (a_g0 float32, the rest float16).
// * model.ply (GES layout, dpges/scene/ply.py): rows are classified (the `kind` column, else
//   opacity >= 1000 = surfel) and packed here exactly as dpges/scene/pack.py packs them.
//
// Both parsers take bytes in pieces (push) and emit events: {type: "header", ...},
// {type: "rows", set, start, count, a, b, half}, {type: "done", skipped}. A malformed file
// throws FormatError with a message naming the problem.

export class FormatError extends Error {}

const SB_BETA = 10.0 * Math.log(2.0);

/** A queue of byte pieces with exact reads, so parsing never copies the whole file. */
export class ByteQueue {
  constructor() { this.pieces = []; this.length = 0; this.consumed = 0; }
  push(bytes) { if (bytes.length) { this.pieces.push(bytes); this.length += bytes.length; } }
  /** The next n bytes as one Uint8Array (removed from the queue), or null if fewer are queued. */
  take(n) {
    if (this.length < n) return null;
    const out = new Uint8Array(n);
    let o = 0;
    while (o < n) {
      const p = this.pieces[0];
      const k = Math.min(p.length, n - o);
      out.set(p.subarray(0, k), o);
      o += k;
      if (k === p.length) this.pieces.shift(); else this.pieces[0] = p.subarray(k);
    }
    this.length -= n;
    this.consumed += n;
    return out;
  }
  /** The first n bytes without removing them (null if fewer). */
  peek(n) {
    if (this.length < n) return null;
    const out = new Uint8Array(n);
    let o = 0;
    for (const p of this.pieces) {
      const k = Math.min(p.length, n - o);
      out.set(p.subarray(0, k), o);
      o += k;
      if (o === n) break;
    }
    return out;
  }
}

export function shVec4(degree) { return Math.ceil((degree + 1) * (degree + 1) / 4); }
export function vec4Count(degree, lobes) { return 3 + 3 * shVec4(degree) + 2 * lobes; }

// The colour layouts the shaders draw (dpges/scene/pack.py MAX_LOBES): SH degree -> most lobes.
const MAX_LOBES = {0: 4, 1: 4, 2: 2, 3: 0};

/** Throw FormatError unless the viewer can draw these settings and colour layouts. */
export function checkModel(settings, sets) {
  const k = settings.num_layers;
  if (!(Number.isInteger(k) && k >= 1 && k <= 4)) throw new FormatError(`render settings: num_layers must be 1..4, got ${k}`);
  for (const key of ["rim_weight", "near", "cutoff", "clamp"]) {
    if (!(settings[key] > 0 && Number.isFinite(settings[key]))) throw new FormatError(`render settings: ${key} must be > 0, got ${settings[key]}`);
  }
  for (const [name, s] of Object.entries(sets)) {
    if (!(s.sh_degree in MAX_LOBES) || !(s.sb_lobes >= 0 && s.sb_lobes <= MAX_LOBES[s.sh_degree])) {
      throw new FormatError(`${name}: SH degree ${s.sh_degree} with ${s.sb_lobes} spherical-beta lobes cannot be drawn (at most 4 lobes over SH degree <= 1, 2 over degree 2, none over 3)`);
    }
    if (s.vec4s !== undefined && s.vec4s !== vec4Count(s.sh_degree, s.sb_lobes)) throw new FormatError(`${name}: ${s.vec4s} vec4s per row do not match its colour layout`);
  }
}

// ---------------------------------------------------------------------------------------
// dpweb

const DPWEB_MAGIC = "DPWEB001";

export class DpwebParser {
  constructor(emit) { this.emit = emit; this.q = new ByteQueue(); this.header = null; this.blocks = []; }
  push(bytes) {
    this.q.push(bytes);
    if (!this.header) {
      const head = this.q.peek(12);
      if (!head) return;
      const magic = String.fromCharCode(...head.subarray(0, 8));
      if (magic !== DPWEB_MAGIC) throw new FormatError("not a dpges web-format file (bad magic)");
      const n = new DataView(head.buffer).getUint32(8, true);
      if (n > 64 * 1024 * 1024) throw new FormatError("corrupt header length");
      const all = this.q.peek(12 + n);
      if (!all) return;
      this.q.take(12 + n);
      this.dataStart = 12 + n;  // block offsets count from here
      let h;
      try { h = JSON.parse(new TextDecoder().decode(all.subarray(12))); }
      catch (e) { throw new FormatError(`unreadable header: ${e.message}`); }
      if (h.format !== "dpweb" || h.version !== 1) throw new FormatError(`unsupported web format ${h.format} v${h.version}`);
      checkModel(h.settings, {surfels: h.surfels, gaussians: h.gaussians});
      this.header = h;
      for (const set of ["surfels", "gaussians"]) {
        let start = 0;
        for (const b of h[set].blocks) { this.blocks.push({set, start, ...b, vec4s: h[set].vec4s}); start += b.count; }
      }
      this.blocks.sort((x, y) => x.offset - y.offset);
      this.emit({type: "header", format: "dpweb", settings: h.settings, bounds: h.bounds, up: h.up, cameras: h.cameras,
                 surfels: h.surfels, gaussians: h.gaussians, totalBytes: null});
    }
    while (this.blocks.length) {
      const b = this.blocks[0];
      const gap = this.dataStart + b.offset - this.q.consumed;
      if (gap < 0) throw new FormatError("overlapping blocks");
      if (gap > 0 && !this.q.take(gap)) return;
      const nA = b.count * 16, nB = b.count * (b.vec4s - 1) * 8;
      const bytes = this.q.take(nA + nB);
      if (!bytes) return;
      this.blocks.shift();
      this.emit({type: "rows", set: b.set, start: b.start, count: b.count, half: true,
                 a: new Float32Array(bytes.buffer, 0, b.count * 4), b: new Uint16Array(bytes.buffer, nA, nB / 2)});
    }
  }
  finish() {
    if (!this.header) throw new FormatError("the file ended inside its header (truncated)");
    if (this.blocks.length) throw new FormatError(`the file ended early: ${this.blocks.length} block(s) missing (truncated)`);
    this.emit({type: "done", skipped: 0});
  }
}

// ---------------------------------------------------------------------------------------
// PLY (GES layout + dpges extensions)

const PLY_TYPES = {float: ["getFloat32", 4], float32: ["getFloat32", 4], double: ["getFloat64", 8],
  float64: ["getFloat64", 8], uchar: ["getUint8", 1], uint8: ["getUint8", 1], char: ["getInt8", 1],
  int8: ["getInt8", 1], short: ["getInt16", 2], int16: ["getInt16", 2], ushort: ["getUint16", 2],
  uint16: ["getUint16", 2], int: ["getInt32", 4], int32: ["getInt32", 4], uint: ["getUint32", 4],
  uint32: ["getUint32", 4]};

function parseRenderComment(line) {
  const w = line.split(/\s+/).slice(2);
  const s = {};
  for (let i = 0; i < w.length;) {
    if (w[i] === "background") {
      if (w[i + 1] === "none") { s.background = null; i += 2; }
      else { s.background = w.slice(i + 1, i + 4).map(Number); i += 4; }
    } else { s[w[i]] = Number(w[i + 1]); i += 2; }
  }
  return s;
}

const DEFAULT_SETTINGS = {num_layers: 3, rim_weight: 30, near: 0.2, cutoff: 3.4, mip: 0.1, clamp: 1.3, background: null};

export class PlyParser {
  constructor(emit, batch = 16384) {
    this.emit = emit; this.q = new ByteQueue(); this.batch = batch; this.header = null;
    this.rowsLeft = 0; this.skipped = 0; this.counts = {surfels: 0, gaussians: 0};
  }

  _parseHeader(text) {
    const lines = text.split("\n").map((l) => l.trim());
    if (lines[0] !== "ply") throw new FormatError("not a PLY file (no 'ply' magic)");
    const fmt = lines.find((l) => l.startsWith("format "));
    if (!fmt || !fmt.includes("binary_little_endian")) {
      throw new FormatError(`only binary little-endian PLY is supported in the browser (${fmt || "no format line"}); export it with dpges`);
    }
    let inVertex = false, vertexCount = null, elementsBefore = false;
    const props = [];
    const comments = [];
    for (const l of lines) {
      if (l.startsWith("comment ")) comments.push(l.slice(8));
      else if (l.startsWith("element ")) {
        const [, name, n] = l.split(/\s+/);
        if (name === "vertex") { inVertex = true; vertexCount = Number(n); }
        else { if (vertexCount === null) elementsBefore = true; inVertex = false; }
      } else if (l.startsWith("property ") && inVertex) {
        const w = l.split(/\s+/);
        if (w[1] === "list") throw new FormatError(`property ${w[w.length - 1]} is a list; splat PLY properties are scalars`);
        if (!(w[1] in PLY_TYPES)) throw new FormatError(`unknown property type ${w[1]}`);
        props.push({name: w[2], type: w[1]});
      }
    }
    if (vertexCount === null) throw new FormatError("no 'vertex' element");
    if (elementsBefore) throw new FormatError("elements before 'vertex' are not supported");
    const names = new Set(props.map((p) => p.name));
    const need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "rot_0", "rot_1", "rot_2", "rot_3"];
    const missing = need.filter((n) => !names.has(n));
    if (missing.length) throw new FormatError(`vertex element lacks ${missing.join(", ")}: not a GES/3DGS splat file`);
    let off = 0;
    const at = {};
    for (const p of props) {
      at[p.name] = {off, get: PLY_TYPES[p.type][0], f32: PLY_TYPES[p.type][0] === "getFloat32"};
      off += PLY_TYPES[p.type][1];
    }
    const floatCols = props.filter((p) => at[p.name].f32 && p.name !== "kind").map((p) => at[p.name].off);
    const otherCols = props.filter((p) => !at[p.name].f32 && p.name !== "kind").map((p) => at[p.name]);
    const nRest = props.filter((p) => p.name.startsWith("f_rest_")).length;
    const fileDeg = [0, 9, 24, 45].indexOf(nRest);
    if (fileDeg < 0) throw new FormatError(`${nRest} f_rest properties; expected 0, 9, 24 or 45`);
    const nSb = props.filter((p) => p.name.startsWith("sb_params_")).length;
    if (nSb % 6) throw new FormatError(`${nSb} sb_params properties is not a multiple of 6 (r, g, b, theta, phi, beta per lobe)`);
    const kFile = nSb / 6;
    const sets = {gaussians: {deg: fileDeg, lobes: kFile}, surfels: {deg: fileDeg, lobes: kFile}};
    let settings = null;
    const dpges = comments.some((c) => c.startsWith("dpges "));
    for (const c of comments) {
      const m = /^dpges (gaussians|surfels) (\d+) sh_degree (\d+) sb_lobes (\d+)/.exec(c);
      if (m) sets[m[1]] = {deg: Number(m[3]), lobes: Number(m[4]), count: Number(m[2])};
      if (c.startsWith("dpges render")) settings = {...DEFAULT_SETTINGS, ...parseRenderComment(c)};
    }
    if (!settings) settings = dpges ? {...DEFAULT_SETTINGS} : {...DEFAULT_SETTINGS, num_layers: 1, rim_weight: 255};
    for (const [name, s] of Object.entries(sets)) {
      if (s.deg > fileDeg || s.lobes > kFile) throw new FormatError(`header comments give ${name} more SH/SB coefficients than the file holds`);
    }
    checkModel(settings, {surfels: {sh_degree: sets.surfels.deg, sb_lobes: sets.surfels.lobes},
                          gaussians: {sh_degree: sets.gaussians.deg, sb_lobes: sets.gaussians.lobes}});
    const sigmoid = !dpges && names.has("nx") && names.has("ny") && names.has("nz");
    return {rowBytes: off, at, vertexCount, fileDeg, kFile, sets, settings, sigmoid, floatCols, otherCols};
  }

  push(bytes) {
    this.q.push(bytes);
    if (!this.header) {
      const all = this.q.peek(Math.min(this.q.length, 1 << 20));
      if (!all) return;
      const text = new TextDecoder("latin1").decode(all);
      const end = text.indexOf("end_header\n");
      if (end < 0) {
        if (this.q.length >= (1 << 20)) throw new FormatError("no end_header in the first MB: not a PLY file");
        if (all.length >= 3 && text.slice(0, 3) !== "ply") throw new FormatError("not a PLY file (no 'ply' magic)");
        return;
      }
      const h = this._parseHeader(text.slice(0, end));
      this.q.take(end + "end_header\n".length);
      this.header = h;
      this.rowsLeft = h.vertexCount;
      const desc = (set) => ({count: h.sets[set].count ?? null, sh_degree: h.sets[set].deg, sb_lobes: h.sets[set].lobes,
                              vec4s: vec4Count(h.sets[set].deg, h.sets[set].lobes)});
      this.emit({type: "header", format: "ply", settings: h.settings, bounds: null, up: null, cameras: [],
                 surfels: desc("surfels"), gaussians: desc("gaussians"), totalRows: h.vertexCount});
    }
    const h = this.header;
    while (this.rowsLeft > 0) {
      const n = Math.min(this.batch, this.rowsLeft, Math.floor(this.q.length / h.rowBytes));
      if (n <= 0) return;
      const bytes = this.q.take(n * h.rowBytes);
      this.rowsLeft -= n;
      this._rows(new DataView(bytes.buffer), n);
    }
  }

  /** Byte offsets of the columns packRow reads, per set, computed once (no name lookups per row). */
  _columns(set) {
    const h = this.header, at = h.at;
    const col = (name) => at[name] || null;
    const {deg, lobes} = h.sets[set];
    const m = (h.fileDeg + 1) * (h.fileDeg + 1) - 1;
    const nCoef = (deg + 1) * (deg + 1), nvSh = shVec4(deg);
    const sh = [];
    for (let c = 0; c < 3; c++) {
      for (let k = 0; k < nvSh * 4; k++) sh.push(k >= nCoef ? null : col(k === 0 ? `f_dc_${c}` : `f_rest_${c * m + k - 1}`));
    }
    const sb = [];
    for (let l = 0; l < lobes; l++) sb.push([0, 1, 2, 3, 4, 5].map((q) => col(`sb_params_${q * h.kFile + l}`)));
    return {set, deg, lobes, nv: vec4Count(deg, lobes), xyz: ["x", "y", "z"].map(col), opacity: col("opacity"),
            scale: ["scale_0", "scale_1", "scale_2"].map(col), rot: ["rot_0", "rot_1", "rot_2", "rot_3"].map(col), sh, sb};
  }

  _rows(dv, n) {
    const h = this.header, rb = h.rowBytes;
    if (!this.cols) this.cols = {surfels: this._columns("surfels"), gaussians: this._columns("gaussians")};
    const read = (base, c) => (c === null ? 0 : c.f32 ? dv.getFloat32(base + c.off, true) : dv[c.get](base + c.off, true));
    const floats = h.floatCols, kind = h.at.kind, opacity = h.at.opacity;
    const S = [], G = [];
    for (let i = 0; i < n; i++) {
      const base = i * rb;
      let finite = true;
      for (let j = 0; j < floats.length; j++) {
        if (!Number.isFinite(dv.getFloat32(base + floats[j], true))) { finite = false; break; }
      }
      if (finite) for (const c of h.otherCols) if (!Number.isFinite(read(base, c))) { finite = false; break; }
      if (!finite) { this.skipped++; continue; }
      let isSurfel;
      if (kind) {
        const k = read(base, kind);
        if (k !== 0 && k !== 1) throw new FormatError(`'kind' must be 0 (Gaussian) or 1 (surfel), a row has ${k}`);
        isSurfel = k === 1;
      } else isSurfel = read(base, opacity) >= 1000;
      if (isSurfel && read(base, opacity) < 1000) throw new FormatError("a surfel row (kind 1) has opacity < 1000: negative depth margin");
      (isSurfel ? S : G).push(base);
    }
    if (G.length && !h.at.scale_2) throw new FormatError("vertex element lacks scale_2, which 3D Gaussians need");
    for (const [set, bases] of [["surfels", S], ["gaussians", G]]) {
      if (!bases.length) continue;
      const c = this.cols[set];
      const a = new Float32Array(bases.length * 4);
      const b = new Float32Array(bases.length * (c.nv - 1) * 4);
      bases.forEach((base, r) => packRow(c, (col) => read(base, col), h.sigmoid, a, b, r));
      this.emit({type: "rows", set, start: this.counts[set], count: bases.length, half: false, a, b});
      this.counts[set] += bases.length;
    }
  }

  finish() {
    if (!this.header) throw new FormatError("the file ended inside its header (truncated or not a PLY file)");
    if (this.rowsLeft > 0) throw new FormatError(`the file ended early: ${this.rowsLeft} of ${this.header.vertexCount} rows missing (truncated)`);
    this.emit({type: "done", skipped: this.skipped, counts: this.counts});
  }
}

/** One row packed as dpges/scene/pack.py does: a gets a_g0, b the other vec4s (module doc). */
function packRow(c, v, sigmoid, a, b, r) {
  const x = v(c.xyz[0]), y = v(c.xyz[1]), z = v(c.xyz[2]);
  let qw = v(c.rot[0]), qx = v(c.rot[1]), qy = v(c.rot[2]), qz = v(c.rot[3]);
  const qn = Math.hypot(qw, qx, qy, qz) || 1;
  qw /= qn; qx /= qn; qy /= qn; qz /= qn;
  const o = r * (c.nv - 1) * 4;
  if (c.set === "surfels") {
    a.set([x, y, z, v(c.opacity) - 1000], r * 4);
    const su = Math.exp(v(c.scale[0])), sv = Math.exp(v(c.scale[1]));
    // columns 0 and 1 of R(q) (dpges/kernels/projection.py quat_to_rotmat)
    b[o] = (1 - 2 * (qy * qy + qz * qz)) * su; b[o + 1] = 2 * (qx * qy + qw * qz) * su; b[o + 2] = 2 * (qx * qz - qw * qy) * su;
    b[o + 3] = 0;
    b[o + 4] = 2 * (qx * qy - qw * qz) * sv; b[o + 5] = (1 - 2 * (qx * qx + qz * qz)) * sv; b[o + 6] = 2 * (qy * qz + qw * qx) * sv;
    b[o + 7] = 0;
  } else {
    let op = v(c.opacity);
    op = sigmoid ? 1 / (1 + Math.exp(-op)) : Math.max(op, 0);
    a.set([x, y, z, op], r * 4);
    b[o] = qw; b[o + 1] = qx; b[o + 2] = qy; b[o + 3] = qz;
    b[o + 4] = Math.exp(v(c.scale[0])); b[o + 5] = Math.exp(v(c.scale[1])); b[o + 6] = Math.exp(v(c.scale[2])); b[o + 7] = 0;
  }
  // SH, channel-major: vec4 j of channel c holds coefficients 4j..4j+3 (zero past the degree)
  let p = o + 8;
  for (let k = 0; k < c.sh.length; k++) b[p++] = c.sh[k] === null ? 0 : v(c.sh[k]);
  for (const lobe of c.sb) {  // DBS layout: sb_params_{q*K + l} = parameter q (r, g, b, theta, phi, beta~) of lobe l
    const th = v(lobe[3]), ph = v(lobe[4]);
    const sp = (t) => { const u = SB_BETA * t; return (u > 20 ? u : Math.log1p(Math.exp(u))) / SB_BETA; };
    b[p] = Math.sin(th) * Math.cos(ph); b[p + 1] = Math.sin(th) * Math.sin(ph); b[p + 2] = Math.cos(th);
    b[p + 3] = 4 * Math.exp(v(lobe[5]));
    b[p + 4] = sp(v(lobe[0])); b[p + 5] = sp(v(lobe[1])); b[p + 6] = sp(v(lobe[2])); b[p + 7] = 0;
    p += 8;
  }
}

/** Pick the parser from the first bytes. */
export function parserFor(firstBytes, emit) {
  const s = String.fromCharCode(...firstBytes.subarray(0, Math.min(8, firstBytes.length)));
  if (s.startsWith("DPWEB")) return new DpwebParser(emit);
  if (s.startsWith("ply")) return new PlyParser(emit);
  throw new FormatError("neither a PLY nor a dpges web-format file (unknown first bytes)");
}
