"""Kernel benchmark: PyTorch reference vs compiled C++/OpenMP kernels, forward + backward.

One command::

    dpges bench kernels [-- --sizes A B --ops peel splat render ... --out kernels.json]
    (or python -m dpges.bench.kernels ...; default output ./dpges-bench/kernels.json)

For every size, op and backend (``torch`` = reference, ``cpp`` = compiled) a fresh worker
process (``OMP_NUM_THREADS`` = ``torch.set_num_threads`` = ``--threads``, default 2) builds the
scene, warms the backend up on a tiny problem (so the extension load / first-touch costs are
excluded), then:

* peak memory: returns freed heap memory to the OS (``malloc_trim``), resets the kernel's RSS
  high-water mark (``/proc/self/clear_refs`` = 5), runs one forward + backward and reports
  ``VmHWM - RSS before`` in MB, i.e. the memory the op needs on top of its inputs (every
  allocation: torch tensors, autograd buffers and the kernel's own buffers);
* time: the median over ``--repeats`` runs of the forward (loss included) and of the backward,
  in ms (``time.perf_counter``; the CPU ops are synchronous).

Ops (see ``OPS``; add an entry to benchmark another op):

* ``peel``:   :func:`dpges.kernels.peel.surfel_peel` on projected surfels; loss = a fixed random
  weighting of C_s, T and A.
* ``splat``:  :func:`dpges.kernels.splat.gaussian_splat` on projected Gaussians and the peel's
  (T, D~, d_cull); loss = a fixed random weighting of C_G and W_G (gradient into T included).
* ``render``: the full DP-GES training render, :func:`dpges.kernels.composite.render_dpges`
  (projection + SH colour + peel + splat + composite) with the stage-C loss
  L1(C, I) + 0.01 L1(C_s, I) + 0.08 mean(M (1 - T_K)^2), gradients to all primitive parameters.
* ``projection``: :func:`~dpges.kernels.projection.project_surfels` and
  :func:`~dpges.kernels.projection.project_gaussians` of the scene's primitives together; loss =
  a fixed random weighting of every differentiable output (transmats, depths, means2d, normals;
  means2d, conics, opacities, depths), gradients to means, quats, scales, opacities.
* ``raster2dgs`` / ``raster3dgs``: the stage A/B sorted rasterizers on their own
  ``benchmark_case`` scenes (n = the size's Gaussian count); run only if the modules exist.

Scenes (``make_scene``, seeded): a camera looking at a sphere on a ground plane in front of a
back wall.  Surfels lie on the three surfaces, oriented along the surface normal, with unit
radius sigma in [0.9, 4.5] px (visible disc radius 3.33 sigma = 3-15 px) and anisotropy 0.6-1.
Gaussians sit near the surfaces (normal offset sd 0.01) with random rotations, largest screen
sigma in [0.5, 2.8] px (box radius ceil(3.4 sqrt(sigma^2 + 0.1)) = 2-10 px), other axes 0.3-1x,
opacity 0.05-0.9.  Colours are SH degree 3 (DC random, rest small).  All in float32.

Sizes: A = 200x200, 3k surfels + 20k Gaussians; B = 400x400, 15k surfels + 100k Gaussians.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: the installed package (the benchmark runs from an installed dpges, no checkout needed)
PKG = Path(__file__).resolve().parents[1]
REPO = PKG.parent
SIZES = {"A": (200, 200, 3000, 20000), "B": (400, 400, 15000, 100000)}


# ----------------------------------------------------------------------------------------------
# scene


def make_scene(width: int, height: int, n_surfels: int, n_gaussians: int, seed: int = 0):
    """The benchmark scene (module doc).  Returns (SurfelParams, GaussianParams, viewmat, K,
    background, target image (H,W,3)), float32, nothing requiring grad."""
    import torch

    from dpges.kernels.composite import GaussianParams, SurfelParams

    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    fov = math.radians(50.0)
    f = 0.5 * width / math.tan(fov / 2)
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=f64)
    campos = torch.tensor([0.0, -3.2, 1.3], dtype=f64)
    target = torch.tensor([0.0, 0.0, 0.3], dtype=f64)
    zax = target - campos
    zax = zax / zax.norm()
    xax = torch.linalg.cross(zax, torch.tensor([0.0, 0.0, 1.0], dtype=f64))
    xax = xax / xax.norm()
    yax = torch.linalg.cross(zax, xax)
    R = torch.stack([xax, yax, zax], 0)
    V = torch.eye(4, dtype=f64)
    V[:3, :3] = R
    V[:3, 3] = -R @ campos

    def surface_points(n):
        """n points on the visible surfaces (inside the image), with outward normals."""
        pts, nrms = [], []
        have = 0
        while have < n:
            m = 4 * (n - have) + 64
            kind = torch.rand(m, generator=g, dtype=f64)
            p = torch.empty(m, 3, dtype=f64)
            nr = torch.empty(m, 3, dtype=f64)
            # sphere (40 %): radius 0.8 centred at (0, 0, 0.5)
            s = kind < 0.4
            d = torch.randn(int(s.sum()), 3, generator=g, dtype=f64)
            d = d / d.norm(dim=1, keepdim=True)
            p[s] = torch.tensor([0.0, 0.0, 0.5], dtype=f64) + 0.8 * d
            nr[s] = d
            # ground z = -0.3 (40 %)
            gr = (kind >= 0.4) & (kind < 0.8)
            k = int(gr.sum())
            p[gr] = torch.stack([4 * torch.rand(k, generator=g, dtype=f64) - 2,
                                 4 * torch.rand(k, generator=g, dtype=f64) - 1.5, torch.full((k,), -0.3, dtype=f64)], 1)
            nr[gr] = torch.tensor([0.0, 0.0, 1.0], dtype=f64)
            # back wall y = 1.6 (20 %)
            wl = kind >= 0.8
            k = int(wl.sum())
            p[wl] = torch.stack([5 * torch.rand(k, generator=g, dtype=f64) - 2.5, torch.full((k,), 1.6, dtype=f64),
                                 3 * torch.rand(k, generator=g, dtype=f64) - 0.3], 1)
            nr[wl] = torch.tensor([0.0, -1.0, 0.0], dtype=f64)
            # keep what is in front of the camera, inside the image, and faces it (sphere back hidden)
            pc = p @ V[:3, :3].T + V[:3, 3]
            x = f * pc[:, 0] / pc[:, 2] + width / 2
            y = f * pc[:, 1] / pc[:, 2] + height / 2
            facing = ((campos - p) * nr).sum(1) > 0
            ok = (pc[:, 2] > 0.5) & (x > 0) & (x < width) & (y > 0) & (y < height) & facing
            pts.append(p[ok])
            nrms.append(nr[ok])
            have += int(ok.sum())
        return torch.cat(pts)[:n], torch.cat(nrms)[:n]

    def depth_of(p):
        return p @ V[2, :3] + V[2, 3]

    def frame_quats(nrm):
        """Quaternions (w,x,y,z) of frames whose third axis is ``nrm``, random spin."""
        a = torch.where(nrm[:, 2:3].abs() < 0.9, torch.tensor([[0.0, 0.0, 1.0]], dtype=f64),
                        torch.tensor([[1.0, 0.0, 0.0]], dtype=f64))
        t1 = torch.linalg.cross(a, nrm)
        t1 = t1 / t1.norm(dim=1, keepdim=True)
        t2 = torch.linalg.cross(nrm, t1)
        phi = 2 * math.pi * torch.rand(nrm.shape[0], generator=g, dtype=f64)[:, None]
        u = torch.cos(phi) * t1 + torch.sin(phi) * t2
        v = torch.linalg.cross(nrm, u)
        Rm = torch.stack([u, v, nrm], 2)  # columns
        return _rotmat_to_quat(Rm)

    def sh3(n):
        sh = torch.zeros(n, 16, 3, dtype=f64)
        sh[:, 0] = (0.1 + 0.8 * torch.rand(n, 3, generator=g, dtype=f64) - 0.5) / 0.28209479177387814
        sh[:, 1:] = 0.05 * torch.randn(n, 15, 3, generator=g, dtype=f64)
        return sh

    ps, ns = surface_points(n_surfels)
    zs = depth_of(ps)
    sig = 0.9 + 3.6 * torch.rand(n_surfels, generator=g, dtype=f64)
    aniso = 0.6 + 0.4 * torch.rand(n_surfels, generator=g, dtype=f64)
    s_scales = torch.stack([sig, sig * aniso], 1) * zs[:, None] / f
    surf = SurfelParams(means=ps, quats=frame_quats(ns), scales=s_scales, sh=sh3(n_surfels),
                        eps=torch.full((n_surfels,), 0.02, dtype=f64))

    pg, ng = surface_points(n_gaussians)
    pg = pg + 0.01 * torch.randn(n_gaussians, 1, generator=g, dtype=f64) * ng
    zg = depth_of(pg)
    sg = 0.5 + 2.3 * torch.rand(n_gaussians, generator=g, dtype=f64)
    ratios = torch.cat([torch.ones(n_gaussians, 1, dtype=f64),
                        0.3 + 0.7 * torch.rand(n_gaussians, 2, generator=g, dtype=f64)], 1)
    g_scales = sg[:, None] * ratios * zg[:, None] / f
    gaus = GaussianParams(means=pg, quats=torch.randn(n_gaussians, 4, generator=g, dtype=f64), scales=g_scales,
                          opacities=0.05 + 0.85 * torch.rand(n_gaussians, generator=g, dtype=f64), sh=sh3(n_gaussians))
    img = torch.rand(height, width, 3, generator=g, dtype=f64)
    f32 = torch.float32
    for p in (surf, gaus):
        for k, v in vars(p).items():
            if isinstance(v, torch.Tensor):
                setattr(p, k, v.to(f32))
    return surf, gaus, V.to(f32), K.to(f32), torch.tensor([1.0, 1.0, 1.0], dtype=f32), img.to(f32)


def _rotmat_to_quat(R):
    """(N,3,3) rotations -> (N,4) (w,x,y,z); Shepperd's method."""
    import torch

    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    cand = torch.stack([1 + tr, 1 + R[:, 0, 0] - R[:, 1, 1] - R[:, 2, 2], 1 - R[:, 0, 0] + R[:, 1, 1] - R[:, 2, 2],
                        1 - R[:, 0, 0] - R[:, 1, 1] + R[:, 2, 2]], -1)
    k = cand.argmax(-1)
    s = 2.0 * torch.sqrt(torch.clamp(cand.gather(1, k[:, None])[:, 0], min=1e-300))
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    q = torch.stack([
        torch.stack([s / 4, d21 / s, d02 / s, d10 / s], -1),
        torch.stack([d21 / s, s / 4, s01 / s, s02 / s], -1),
        torch.stack([d02 / s, s01 / s, s / 4, s12 / s], -1),
        torch.stack([d10 / s, s02 / s, s12 / s, s / 4], -1),
    ], 1)
    return q.gather(1, k[:, None, None].expand(-1, 1, 4))[:, 0]


# ----------------------------------------------------------------------------------------------
# ops: each builder returns (forward() -> scalar loss, description); leaves carry requires_grad


def _weights(shape, seed):
    import torch

    return torch.randn(shape, generator=torch.Generator().manual_seed(seed))


def _leaf(t):
    return t.detach().clone().requires_grad_(True)


def op_peel(size, backend):
    from dpges.kernels.colour import sh_colour, view_dirs
    from dpges.kernels.peel import surfel_peel
    from dpges.kernels.projection import camera_position, project_surfels

    W, H, ns, ng = size
    s, _, V, K, bg, _ = make_scene(W, H, ns, ng)
    sp = project_surfels(s.means, s.quats, s.scales, V, K, W, H)
    col = sh_colour(s.sh, view_dirs(s.means, camera_position(V)), 3)
    M, c = _leaf(sp.transmats), _leaf(col)
    w1, w2, w3 = _weights((H, W, 3), 1), _weights((H, W, 4), 2), _weights((H, W, 3), 3)

    def forward():
        o = surfel_peel(M, c, s.eps, sp.means2d, sp.radii, sp.valid, W, H, background=bg, backend=backend)
        return (o.color * w1).sum() + (o.trans * w2).sum() + (o.alphas * w3).sum()

    return forward, f"{int(sp.valid.sum())} valid surfels"


def op_splat(size, backend):
    from dpges.kernels.colour import sh_colour, view_dirs
    from dpges.kernels.peel import surfel_peel
    from dpges.kernels.projection import camera_position, project_gaussians, project_surfels
    from dpges.kernels.splat import gaussian_splat

    W, H, ns, ng = size
    s, gs, V, K, bg, _ = make_scene(W, H, ns, ng)
    sp = project_surfels(s.means, s.quats, s.scales, V, K, W, H)
    cam = camera_position(V)
    peel = surfel_peel(sp.transmats, sh_colour(s.sh, view_dirs(s.means, cam), 3), s.eps, sp.means2d, sp.radii,
                       sp.valid, W, H, background=bg)
    gp = project_gaussians(gs.means, gs.quats, gs.scales, gs.opacities, V, K, W, H)
    col = sh_colour(gs.sh, view_dirs(gs.means, cam), 3)
    m2, cn, op, c, tr = _leaf(gp.means2d), _leaf(gp.conics), _leaf(gp.opacities), _leaf(col), _leaf(peel.trans)
    w1, w2 = _weights((H, W, 3), 4), _weights((H, W), 5)

    def forward():
        o = gaussian_splat(m2, cn, op, c, gp.depths, gp.radii, gp.valid, tr, peel.depths_adj, peel.d_cull,
                           backend=backend)
        return (o.color * w1).sum() + (o.weight * w2).sum()

    return forward, f"{int(gp.valid.sum())} valid Gaussians"


def op_render(size, backend):
    from dpges.kernels.composite import GaussianParams, RenderOptions, SurfelParams, render_dpges

    W, H, ns, ng = size
    s, gs, V, K, bg, img = make_scene(W, H, ns, ng)
    s = SurfelParams(means=_leaf(s.means), quats=_leaf(s.quats), scales=_leaf(s.scales), sh=_leaf(s.sh), eps=s.eps)
    gs = GaussianParams(means=_leaf(gs.means), quats=_leaf(gs.quats), scales=_leaf(gs.scales),
                        opacities=_leaf(gs.opacities), sh=_leaf(gs.sh))
    opts = RenderOptions(backend=backend)

    def forward():
        out = render_dpges(s, gs, V, K, W, H, bg, opts)
        p = out.peel
        mask = (p.n_layers >= 2).to(img.dtype)
        l_t = (mask * (1 - p.trans[..., -1]) ** 2).mean()
        return (out.color - img).abs().mean() + 0.01 * (p.color - img).abs().mean() + 0.08 * l_t

    return forward, "projection + SH-3 colour + peel + splat + composite, stage-C loss"


def op_projection(size, backend):
    from dpges.kernels.projection import project_gaussians, project_surfels

    W, H, ns, ng = size
    s, gs, V, K, _, _ = make_scene(W, H, ns, ng)
    leaves = [_leaf(t) for t in (s.means, s.quats, s.scales, gs.means, gs.quats, gs.scales, gs.opacities)]
    wts = []

    def forward():
        sp = project_surfels(*leaves[:3], V, K, W, H, backend=backend)
        gp = project_gaussians(*leaves[3:], V, K, W, H, backend=backend)
        outs = (sp.transmats, sp.depths, sp.means2d, sp.normals, gp.means2d, gp.conics, gp.opacities, gp.depths)
        if not wts:
            wts.extend(_weights(tuple(o.shape), 10 + i) for i, o in enumerate(outs))
        return sum((o * w).sum() for o, w in zip(outs, wts))

    return forward, f"project_surfels ({ns}) + project_gaussians ({ng}), all differentiable outputs"


def _op_raster(modname, fname):
    def build(size, backend):
        import importlib

        mod = importlib.import_module(f"dpges.kernels.{modname}")
        W, H, ns, ng = size
        kw = mod.benchmark_case(size=W, n=ng)
        fn = getattr(mod, fname)
        wts = {}

        def forward():
            out = fn(**kw, backend=backend)
            if "c" not in wts:
                wts["c"] = _weights(tuple(out.color.shape), 6)
            return (out.color * wts["c"]).sum()

        return forward, f"{modname}.benchmark_case(size={W}, n={ng})"

    return build


def _module_exists(name):
    return (PKG / "kernels" / f"{name}.py").exists()


OPS = {"peel": op_peel, "splat": op_splat, "render": op_render, "projection": op_projection}
if _module_exists("raster2dgs"):
    OPS["raster2dgs"] = _op_raster("raster2dgs", "rasterize_2dgs")
if _module_exists("raster3dgs"):
    OPS["raster3dgs"] = _op_raster("raster3dgs", "rasterize_3dgs")

TINY = (24, 20, 30, 60)


# ----------------------------------------------------------------------------------------------
# measurement (worker process)


def _rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _hwm_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _trim_heap():
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def worker(size_name, op, backend, repeats, threads):
    import torch

    torch.set_num_threads(threads)
    size = SIZES[size_name]
    build = OPS[op]
    # Warm-up on a tiny problem: builds/loads the extension, first-touch of code pages.
    f_tiny, _ = build(TINY, backend)
    f_tiny().backward()
    forward, desc = build(size, backend)
    # Peak memory of one cold forward + backward, above the inputs.  Freed heap memory kept by
    # the allocator would hide new allocations, so it is returned to the OS first.
    _trim_heap()
    rss0 = _rss_mb()
    ok = _reset_hwm()
    forward().backward()
    peak = (_hwm_mb() - rss0) if ok else float("nan")
    fwd, bwd = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        loss = forward()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        fwd.append(1e3 * (t1 - t0))
        bwd.append(1e3 * (t2 - t1))
    return dict(size=size_name, op=op, backend=backend, desc=desc, fwd_ms=statistics.median(fwd),
                bwd_ms=statistics.median(bwd), total_ms=statistics.median([a + b for a, b in zip(fwd, bwd)]),
                fwd_all=fwd, bwd_all=bwd, peak_mb=peak, threads=threads, repeats=repeats)


def run_worker(size_name, op, backend, repeats, threads, timeout):
    pp = os.environ.get("PYTHONPATH")
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(REPO) + (os.pathsep + pp if pp else ""))
    cmd = [sys.executable, "-m", "dpges.bench.kernels", "--worker", size_name, op, backend, "--repeats", str(repeats),
           "--threads", str(threads)]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return dict(size=size_name, op=op, backend=backend, error=f"timed out after {timeout} s")
    for line in reversed(r.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return dict(size=size_name, op=op, backend=backend, error=(r.stderr or r.stdout)[-2000:])


def _fmt(v, nd=1):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def print_table(results):
    by = {}
    for r in results:
        by.setdefault((r["size"], r["op"]), {})[r["backend"]] = r
    hdr = (f"{'size':4} {'op':11} | {'ref fwd':>8} {'ref bwd':>8} {'ref MB':>7} | {'cpp fwd':>8} {'cpp bwd':>8} "
           f"{'cpp MB':>7} | {'speedup':>7}")
    print(hdr)
    print("-" * len(hdr))
    for (size, op), d in by.items():
        t, c = d.get("torch", {}), d.get("cpp", {})
        sp = (t["total_ms"] / c["total_ms"]) if ("total_ms" in t and "total_ms" in c) else None
        print(f"{size:4} {op:11} | {_fmt(t.get('fwd_ms')):>8} {_fmt(t.get('bwd_ms')):>8} {_fmt(t.get('peak_mb'), 0):>7} "
              f"| {_fmt(c.get('fwd_ms')):>8} {_fmt(c.get('bwd_ms')):>8} {_fmt(c.get('peak_mb'), 0):>7} "
              f"| {_fmt(sp, 1) + 'x' if sp else '-':>7}")
        for b, r in d.items():
            if "error" in r:
                print(f"     {op} [{b}] failed: {r['error'].strip().splitlines()[-1] if r['error'].strip() else '?'}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", default=["A", "B"], choices=sorted(SIZES))
    ap.add_argument("--ops", nargs="+", default=list(OPS), choices=list(OPS))
    ap.add_argument("--backends", nargs="+", default=["torch", "cpp"], choices=["torch", "cpp"])
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats per case (median reported)")
    ap.add_argument("--threads", type=int, default=2, help="torch / OpenMP threads")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per worker process")
    ap.add_argument("--out", default=str(Path.cwd() / "dpges-bench" / "kernels.json"))
    ap.add_argument("--worker", nargs=3, metavar=("SIZE", "OP", "BACKEND"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(*a.worker, a.repeats, a.threads)))
        return 0
    results = []
    for size in a.sizes:
        for op in a.ops:
            for b in a.backends:
                reps = a.repeats
                print(f"[{size} {op} {b}] ...", file=sys.stderr, flush=True)
                r = run_worker(size, op, b, reps, a.threads, a.timeout)
                results.append(r)
                if "error" in r:
                    print(f"   error: {r['error'][-300:]}", file=sys.stderr)
                else:
                    print(f"   fwd {r['fwd_ms']:.1f} ms  bwd {r['bwd_ms']:.1f} ms  peak {r['peak_mb']:.0f} MB",
                          file=sys.stderr)
    print_table(results)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(sizes={k: dict(width=v[0], height=v[1], surfels=v[2], gaussians=v[3]) for k, v in SIZES.items()},
                threads=a.threads, repeats=a.repeats, python=sys.version.split()[0], host=os.uname().nodename,
                cpus=os.cpu_count(), time=time.strftime("%Y-%m-%d %H:%M:%S"))
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=".kernels-", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(dict(meta=meta, results=results), f, indent=1)
    os.chmod(tmp, 0o644)  # mkstemp creates 0600
    os.replace(tmp, out)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
