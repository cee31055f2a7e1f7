"""``dpges synth``: plan the seeded scene, render it, write a NeRF-Synthetic folder."""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera
from . import files
from .config import SynthConfig, SynthError
from .geometry import SceneLayout, build_layout, sample_surface
from .views import fibonacci_band, gap_directions, make_cameras

FORMAT_VERSION = 1


@dataclass
class SynthScene:
    """Everything about one seeded scene that needs no GL: geometry, cameras, the point samples."""

    layout: SceneLayout
    train: list[Camera]
    test: list[Camera]
    points_clean: np.ndarray
    """(N, 3) float64 surface samples before noise (they lie exactly on the rendered triangles)."""
    normals: np.ndarray
    """(N, 3) float64 unit surface normals at the samples."""
    loc: np.ndarray
    """(N, 3) float32 texture coordinates of the samples."""
    mesh_index: np.ndarray
    """(N,) int64 index into ``layout.meshes`` (sorted)."""
    points: np.ndarray
    """(N, 3) float32 ``points_clean + noise``, noise ~ N(0, point_noise^2 I): what points3d.ply holds."""


def plan_scene(cfg: SynthConfig) -> SynthScene:
    """The scene of ``cfg`` without rendering it (deterministic in ``cfg.seed``).

    Random streams are separate (``default_rng([seed, k])``) so that, e.g., changing the number
    of views does not move the objects or the points.
    """
    cfg.validate()
    layout = build_layout(cfg.seed)
    cam_rng = np.random.default_rng([cfg.seed, 0xCA3])
    train_dirs = fibonacci_band(cfg.num_train, cam_rng.uniform(0.0, 2 * np.pi))
    test_dirs = gap_directions(train_dirs, cfg.num_test, cam_rng.uniform(0.0, 2 * np.pi))
    train = make_cameras(train_dirs, cfg.radius, cfg.width, cfg.height, cfg.camera_angle_x, "train")
    test = make_cameras(test_dirs, cfg.radius, cfg.width, cfg.height, cfg.camera_angle_x, "test")
    pt_rng = np.random.default_rng([cfg.seed, 0x9015])
    P, N, L, I = sample_surface(layout, cfg.num_points, pt_rng)
    noisy = (P + pt_rng.normal(0.0, cfg.point_noise, size=P.shape)).astype(np.float32)
    return SynthScene(layout, train, test, P, N, L, I, noisy)


def _to_rgba8(prem: np.ndarray, alpha: np.ndarray, background: str) -> np.ndarray:
    """Premultiplied RGB (H, W, 3) + coverage (H, W) -> 8-bit RGBA.

    transparent: straight colour ``rgb / alpha`` (0 where empty) and alpha = coverage, so that
    ``rgb * a + bg * (1 - a)`` gives the supersampled composite on any background;
    white/black: composited ``prem + (1 - alpha) * bg`` with alpha 255.
    """
    a = alpha[..., None].astype(np.float64)
    if background == "transparent":
        rgb = np.where(a > 0, prem / np.maximum(a, 1e-12), 0.0)
        out_a = alpha
    else:
        bg = 1.0 if background == "white" else 0.0
        rgb = prem + (1.0 - a) * bg
        out_a = np.ones_like(alpha)
    rgba = np.concatenate([rgb, out_a[..., None]], -1)
    return np.round(np.clip(rgba, 0.0, 1.0) * 255.0).astype(np.uint8)


def _transforms(cams: list[Camera], split: str, camera_angle_x: float) -> dict:
    return {
        "camera_angle_x": float(camera_angle_x),
        "frames": [
            {"file_path": f"./{split}/r_{i}", "transform_matrix": c.to_nerf_synthetic().tolist()}
            for i, c in enumerate(cams)
        ],
    }


def _config_dict(cfg: SynthConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["out_dir"] = str(cfg.out_dir)
    return d


def generate_scene(cfg: SynthConfig) -> dict:
    """Render the scene of ``cfg`` and write it to ``cfg.out_dir``.

    Layout (NeRF-Synthetic): ``transforms_{train,val,test}.json`` (val = test) with
    ``camera_angle_x`` and frames ``{"file_path": "./train/r_i", "transform_matrix": c2w}``
    (Blender/OpenGL camera-to-world: camera looks along its -z, +y up); RGBA PNGs
    ``train/r_i.png``, ``test/r_i.png``; with ``depth_normals``, ``<split>/r_i_depth.npy``
    (float32 (H, W) view-space z at the pixel centre, 0 where empty) and ``<split>/r_i_normal.npy``
    (float32 (H, W, 3) world unit normals, 0 where empty); ``points3d.ply``; ``mesh_gt.ply`` (the
    ground-truth triangle mesh of every object, world frame, for ``dpges bench geometry``); ``scene.json``.

    Returns:
        A summary dict: out_dir, objects, num_train, num_test, width, height, num_points,
        files (count), bytes (by kind), seconds, renderer.
    """
    t0 = time.perf_counter()
    scene = plan_scene(cfg)
    out = Path(cfg.out_dir)
    files.prepare_folder(out, cfg.overwrite)
    (out / "train").mkdir(exist_ok=True)
    (out / "test").mkdir(exist_ok=True)

    meta = {
        "generator": files.GENERATOR,
        "format_version": FORMAT_VERSION,
        "complete": False,  # flipped at the end; a crashed run still marks the folder as ours
        "config": _config_dict(cfg),
    }
    files.write_json(out / "scene.json", meta)

    from .render import SceneRenderer  # GL only when rendering, so planning works without EGL

    written: dict[str, int] = {}
    keep: set[str] = set()

    def record(rel: str, kind: str) -> None:
        keep.add(rel)
        written[kind] = written.get(kind, 0) + (out / rel).stat().st_size

    with SceneRenderer(scene.layout) as r:
        renderer_name = r.renderer_name
        for split, cams in (("train", scene.train), ("test", scene.test)):
            for i, cam in enumerate(cams):
                prem, alpha = r.render_color(cam, cfg.samples)
                rel = f"{split}/r_{i}.png"
                files.write_png(out / rel, _to_rgba8(prem, alpha, cfg.background))
                record(rel, "images")
                if cfg.depth_normals:
                    depth, normal = r.render_maps(cam)
                    for suffix, arr in (("_depth.npy", depth), ("_normal.npy", normal)):
                        rel = f"{split}/r_{i}{suffix}"
                        files.write_npy(out / rel, arr)
                        record(rel, "maps")
        colors = r.point_colors(scene.normals, scene.loc, scene.mesh_index)

    rgb8 = np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)
    files.write_ply(out / "points3d.ply", scene.points, rgb8, scene.normals.astype(np.float32))
    record("points3d.ply", "points")
    P, N, T = scene.layout.merged()
    files.write_mesh_ply(out / "mesh_gt.ply", P, N, T)
    record("mesh_gt.ply", "mesh")
    for split, cams in (("train", scene.train), ("val", scene.test), ("test", scene.test)):
        src = "test" if split == "val" else split
        files.write_json(out / f"transforms_{split}.json", _transforms(cams, src, cfg.camera_angle_x))
        record(f"transforms_{split}.json", "json")
    files.remove_stale(out, keep)

    lo, hi = scene.layout.bounds()
    objects = [{"name": m.name, "material": m.material.kind, "triangles": int(len(m.triangles)),
                "points": int((scene.mesh_index == k).sum())} for k, m in enumerate(scene.layout.meshes)]
    meta.update({
        "complete": True,
        "objects": objects,
        "bounds": [lo.tolist(), hi.tolist()],
        "light_dir": scene.layout.light_dir.tolist(),
        "num_train": len(scene.train),
        "num_test": len(scene.test),
        "width": cfg.width,
        "height": cfg.height,
        "num_points": int(len(scene.points)),
        "mesh_gt": "mesh_gt.ply",
    })
    files.write_json(out / "scene.json", meta)
    record("scene.json", "json")
    return {
        "out_dir": str(out),
        "objects": objects,
        "num_train": len(scene.train),
        "num_test": len(scene.test),
        "width": cfg.width,
        "height": cfg.height,
        "num_points": int(len(scene.points)),
        "files": len(keep),
        "bytes": written,
        "seconds": time.perf_counter() - t0,
        "renderer": renderer_name,
    }


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def run_synth(cfg: SynthConfig) -> int:
    """CLI entry: generate and print what was written. Returns 0, or 2 on a :class:`SynthError`
    (bad option, unusable folder, no EGL) after printing the message to stderr."""
    try:
        s = generate_scene(cfg)
    except SynthError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    names = [o["name"] for o in s["objects"]]
    groups: dict[str, int] = {}
    for n in names:  # post_0, post_1 -> post x2
        base = n.rsplit("_", 1)[0] if n.rsplit("_", 1)[-1].isdigit() else n
        groups[base] = groups.get(base, 0) + 1
    objs = ", ".join(f"{k} x{v}" if v > 1 else k for k, v in groups.items())
    tris = sum(o["triangles"] for o in s["objects"])
    total = sum(s["bytes"].values())
    by_kind = ", ".join(f"{k} {_mb(v)}" for k, v in s["bytes"].items())
    print(f"dpges synth: wrote {s['out_dir']}")
    print(f"  objects   : {objs} ({len(names)} meshes, {tris} triangles)")
    print(f"  views     : {s['num_train']} train + {s['num_test']} test (val = test), "
          f"{s['width']}x{s['height']}, {cfg.samples}x{cfg.samples} supersampling, "
          f"background {cfg.background}{', depth + normal maps' if cfg.depth_normals else ''}")
    print(f"  points    : {s['num_points']} in points3d.ply (noise std {cfg.point_noise})")
    print(f"  files     : {s['files']} files, {_mb(total)} ({by_kind})")
    print(f"  renderer  : {s['renderer']}")
    print(f"  time      : {s['seconds']:.2f} s (seed {cfg.seed})")
    return 0
