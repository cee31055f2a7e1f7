// The viewer's camera: eye / target / up / vertical field of view -> an OpenCV pinhole
// (world->camera R rows = right, down, forward; t = -R eye; fx = fy = H / (2 tan(fov/2)),
// principal point at the centre), the same convention as dpges/data/camera.py.

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
const unit = (a) => mul(a, 1 / (norm(a) || 1));

/** Rotate v about the unit axis by angle (Rodrigues). */
function rotate(v, axis, angle) {
  const c = Math.cos(angle), s = Math.sin(angle);
  return add(add(mul(v, c), mul(cross(axis, v), s)), mul(axis, dot(axis, v) * (1 - c)));
}

export class ViewCamera {
  constructor(eye, target, up, fovDeg) {
    this.eye = [...eye]; this.target = [...target]; this.up = unit(up); this.fov = fovDeg;
    this.home = {eye: [...eye], target: [...target], up: [...this.up], fov: fovDeg};
  }

  /** A start camera from an OpenCV one ({R, t, fy, height}), looking at a point `dist` ahead. */
  static fromOpenCV(cam, dist, up) {
    const R = cam.R;
    const fwd = [R[6], R[7], R[8]];
    const eye = [-(R[0] * cam.t[0] + R[3] * cam.t[1] + R[6] * cam.t[2]), -(R[1] * cam.t[0] + R[4] * cam.t[1] + R[7] * cam.t[2]),
                 -(R[2] * cam.t[0] + R[5] * cam.t[1] + R[8] * cam.t[2])];
    const upv = up || [-R[3], -R[4], -R[5]];
    const fov = 2 * Math.atan(0.5 * cam.height / cam.fy) * 180 / Math.PI;
    return new ViewCamera(eye, add(eye, mul(fwd, dist)), upv, fov);
  }

  /** An orbit start: 30 degrees above the sphere's equator, the sphere filling the view. */
  static around(centre, radius, up = [0, 0, 1], fovDeg = 50) {
    const u = unit(up);
    let side = cross(u, [1, 0, 0]);
    if (norm(side) < 1e-3) side = cross(u, [0, 1, 0]);
    side = unit(side);
    const dist = radius / Math.sin(fovDeg * Math.PI / 360) * 1.1;
    const dir = add(mul(side, Math.cos(Math.PI / 6)), mul(u, Math.sin(Math.PI / 6)));
    return new ViewCamera(add(centre, mul(dir, dist)), centre, u, fovDeg);
  }

  reset() { const h = this.home; this.eye = [...h.eye]; this.target = [...h.target]; this.up = [...h.up]; this.fov = h.fov; }

  basis() {
    const f = unit(sub(this.target, this.eye));
    let r = cross(f, this.up);
    if (norm(r) < 1e-9) r = cross(f, [1, 0, 0]);
    r = unit(r);
    const d = cross(f, r);
    return {r, d, f};
  }

  /** The OpenCV camera for a width x height image. */
  opencv(width, height) {
    const {r, d, f} = this.basis();
    const R = [...r, ...d, ...f];
    const t = [-dot(r, this.eye), -dot(d, this.eye), -dot(f, this.eye)];
    const fy = 0.5 * height / Math.tan(this.fov * Math.PI / 360);
    return {R, t, fx: fy, fy, cx: width / 2, cy: height / 2, width, height};
  }

  /** Turntable orbit about the up axis (dx) and the right axis (dy), radians. */
  orbit(dx, dy) {
    let off = sub(this.eye, this.target);
    off = rotate(off, this.up, -dx);
    const {r} = this.basis();
    const next = rotate(off, r, -dy);
    const c = dot(unit(next), this.up);
    if (Math.abs(c) < 0.998) off = next;  // stop short of the poles
    this.eye = add(this.target, off);
  }

  /** Move eye and target in the image plane by (dx, dy) pixels of a `height`-pixel view. */
  pan(dx, dy, height) {
    const {r, d} = this.basis();
    const dist = norm(sub(this.eye, this.target));
    const s = 2 * dist * Math.tan(this.fov * Math.PI / 360) / height;
    const m = add(mul(r, -dx * s), mul(d, -dy * s));
    this.eye = add(this.eye, m); this.target = add(this.target, m);
  }

  /** Move towards the target by a factor per step (steps > 0: closer). */
  dolly(steps) {
    const off = sub(this.eye, this.target);
    const k = Math.pow(0.85, steps);
    if (norm(off) * k < 1e-4) return;
    this.eye = add(this.target, mul(off, k));
  }

  /** Fly: move eye and target along forward / right / up by the given distances. */
  fly(forward, right, up) {
    const {r, f} = this.basis();
    const m = add(add(mul(f, forward), mul(r, right)), mul(this.up, up));
    this.eye = add(this.eye, m); this.target = add(this.target, m);
  }

  distance() { return norm(sub(this.eye, this.target)); }

  /** "eye=x,y,z&target=x,y,z&up=x,y,z&fov=f" (the URL hash of a shared view). */
  toHash() {
    const f = (v) => v.map((x) => Number(x.toFixed(6))).join(",");
    return `eye=${f(this.eye)}&target=${f(this.target)}&up=${f(this.up)}&fov=${Number(this.fov.toFixed(4))}`;
  }

  static fromHash(hash) {
    const p = new URLSearchParams(hash.replace(/^#/, ""));
    const vec = (k) => { const v = (p.get(k) || "").split(",").map(Number); return v.length === 3 && v.every(Number.isFinite) ? v : null; };
    const eye = vec("eye"), target = vec("target"), up = vec("up"), fov = Number(p.get("fov"));
    if (!eye || !target || !up || !(fov > 0 && fov < 180)) return null;
    return new ViewCamera(eye, target, up, fov);
  }
}
