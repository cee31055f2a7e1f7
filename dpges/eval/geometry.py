"""``dpges bench geometry MESH --data SCENE``: an extracted mesh against the ground-truth mesh
(the built-in scene writes ``mesh_gt.ply``): chamfer distance, normal consistency, F-score,
and side-by-side normal maps.

Protocol (the usual point-sampled one; code written here):

* both meshes are sampled uniformly by area (``SAMPLES`` points each, seeded), each point with
  its triangle's normal;
* the ground-truth samples are kept only where some training camera sees them (inside its image
  and not occluded, by ray casting the ground-truth mesh with Open3D): surfaces no camera saw, such
  as the ground under an object, cannot be reconstructed, as DTU's observation masks say;
* accuracy = mean distance from the mesh samples to the nearest ground-truth sample,
  completeness = mean distance from the visible ground-truth samples to the nearest mesh sample,
  chamfer = (accuracy + completeness) / 2 (scene units);
* normal consistency = mean |n · n_nearest| over both directions (1: every normal agrees up to
  orientation);
* F-score at tau = 1% of the ground-truth bounding-box diagonal: precision = fraction of mesh
  samples within tau, recall = fraction of visible ground-truth samples within tau.

Normal maps: the first ``views`` test cameras, ground truth | mesh, ray cast, world normals as RGB
((n + 1) / 2, white where empty).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from dpges.render.mesh import MeshError, read_mesh

__all__ = ["SAMPLES", "sample_surface", "visible_mask", "mesh_metrics", "normal_map", "run_geometry"]

#: Points sampled on each mesh.
SAMPLES = 200_000
#: F-score threshold as a fraction of the ground-truth bounding-box diagonal.
TAU_FRACTION = 0.01


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform by area on a triangle mesh and their unit triangle normals ((n,3) each)."""
    V = np.asarray(vertices, dtype=np.float64)
    T = np.asarray(triangles, dtype=np.int64)
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    cr = np.cross(b - a, c - a)
    area = np.linalg.norm(cr, axis=1)
    ok = area > 0
    if not ok.any():
        raise MeshError("the mesh has only degenerate (zero-area) triangles")
    a, b, c, cr, area = a[ok], b[ok], c[ok], cr[ok], area[ok]
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform barycentrics: (1 - sqrt r1, sqrt r1 (1 - r2), sqrt r1 r2)
    p = (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]
    return p, cr[idx] / area[idx, None]


def _scene(mesh):
    import open3d as o3d

    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return sc


def visible_mask(mesh, points: np.ndarray, cameras) -> np.ndarray:
    """(N,) bool: the point projects inside some camera's image and the first hit of the ray from
    that camera's centre towards it is the point itself (up to 1e-4 of the distance)."""
    import open3d.core as o3c

    sc = _scene(mesh)
    seen = np.zeros(len(points), dtype=bool)
    for cam in cameras:
        pc = points @ cam.R.T + cam.t
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * pc[:, 0] / z + cam.cx
            v = cam.fy * pc[:, 1] / z + cam.cy
        inside = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & ~seen
        if not inside.any():
            continue
        p = points[inside]
        d = p - cam.center
        dist = np.linalg.norm(d, axis=1)
        rays = np.concatenate([np.broadcast_to(cam.center, p.shape), d / dist[:, None]], 1).astype(np.float32)
        t = sc.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()
        seen[np.flatnonzero(inside)[t >= dist * (1 - 1e-4) - 1e-6]] = True
    return seen


def mesh_metrics(mesh, gt, cameras=None, samples: int | None = None, seed: int = 0) -> dict:
    """Chamfer (accuracy, completeness, mean), normal consistency and F-score of ``mesh`` against
    ``gt`` (open3d TriangleMeshes); ``cameras``: the training cameras for the visibility mask."""
    from scipy.spatial import cKDTree

    samples = SAMPLES if samples is None else int(samples)
    p_m, n_m = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.triangles), samples, seed)
    p_g, n_g = sample_surface(np.asarray(gt.vertices), np.asarray(gt.triangles), samples, seed + 1)
    vis = visible_mask(gt, p_g, cameras) if cameras else np.ones(len(p_g), dtype=bool)
    if not vis.any():
        raise MeshError("no camera sees the ground-truth mesh: do the mesh and the cameras share a frame?")
    p_g, n_g = p_g[vis], n_g[vis]
    d_mg, i_mg = cKDTree(p_g).query(p_m)
    d_gm, i_gm = cKDTree(p_m).query(p_g)
    diag = float(np.linalg.norm(np.asarray(gt.get_max_bound()) - np.asarray(gt.get_min_bound())))
    tau = TAU_FRACTION * diag
    prec, rec = float((d_mg < tau).mean()), float((d_gm < tau).mean())
    nc_m = np.abs((n_m * n_g[i_mg]).sum(1)).mean()
    nc_g = np.abs((n_g * n_m[i_gm]).sum(1)).mean()
    return {
        "accuracy": float(d_mg.mean()), "completeness": float(d_gm.mean()),
        "chamfer": float(0.5 * (d_mg.mean() + d_gm.mean())),
        "normal_consistency": float(0.5 * (nc_m + nc_g)),
        "precision": prec, "recall": rec, "f_score": 2 * prec * rec / max(prec + rec, 1e-12), "tau": tau,
        "gt_visible_fraction": float(vis.mean()), "gt_bbox_diagonal": diag, "samples": samples,
        "mesh_triangles": int(len(mesh.triangles)),
    }


def normal_map(mesh, cam) -> np.ndarray:
    """(H,W,3) uint8: the camera-facing world normal of the first hit at each pixel centre as
    (n + 1) / 2, white where the ray misses."""
    import open3d.core as o3c

    sc = _scene(mesh)
    x = (np.arange(cam.width) + 0.5 - cam.cx) / cam.fx
    y = (np.arange(cam.height) + 0.5 - cam.cy) / cam.fy
    X, Y = np.meshgrid(x, y)
    d = np.stack([X, Y, np.ones_like(X)], -1) @ cam.R  # R^T d_cam
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    rays = np.concatenate([np.broadcast_to(cam.center, d.shape), d], -1).reshape(-1, 6).astype(np.float32)
    hit = sc.cast_rays(o3c.Tensor(rays))
    n = hit["primitive_normals"].numpy().reshape(cam.height, cam.width, 3)
    miss = ~np.isfinite(hit["t_hit"].numpy().reshape(cam.height, cam.width))
    n = np.where(((n * d).sum(-1) > 0)[..., None], -n, n)
    img = np.clip((n + 1) * 0.5 * 255 + 0.5, 0, 255).astype(np.uint8)
    img[miss] = 255
    return img


def run_geometry(cfg) -> int:
    """``dpges bench geometry``: cfg is the BenchConfig (model = the mesh, data, gt, views, out)."""
    from dpges.atomic import atomic_write_json
    from dpges.data.dataset import load_dataset
    from dpges.render.offline import save_png

    if cfg.model is None:
        raise MeshError("dpges bench geometry needs the mesh to score: dpges bench geometry MESH.ply --data SCENE")
    if cfg.data is None and cfg.gt is None:
        raise MeshError("dpges bench geometry needs the scene (--data SCENE, whose mesh_gt.ply is the ground "
                        "truth) or the ground-truth mesh (--gt GT.ply)")
    gt_path = Path(cfg.gt) if cfg.gt is not None else Path(cfg.data) / "mesh_gt.ply"
    if not gt_path.exists():
        raise MeshError(f"{gt_path} does not exist: the ground-truth mesh comes with scenes written by "
                        "`dpges synth` (regenerate the scene), or pass --gt GT.ply")
    mesh, gt = read_mesh(cfg.model), read_mesh(gt_path)
    data = load_dataset(cfg.data, num_random_points=0) if cfg.data is not None else None
    cams = [v.camera for v in data.train] if data is not None else None
    m = mesh_metrics(mesh, gt, cams)
    m.update(mesh=str(cfg.model), gt=str(gt_path), visibility="training cameras" if cams else "none (no --data)")
    out = Path(cfg.out) if cfg.out is not None else Path(cfg.model).with_suffix("").with_name(
        Path(cfg.model).stem + "_geometry")
    if out.suffix.lower() == ".json":
        out = out.with_suffix("")
    out.mkdir(parents=True, exist_ok=True)
    if data is not None:
        views = (data.test or data.train)[: max(1, cfg.views)]
        rows = [np.concatenate([normal_map(gt, v.camera), normal_map(mesh, v.camera)], 1) for v in views]
        save_png(out / "normals.png", np.concatenate(rows, 0))
        m["normal_maps"] = str(out / "normals.png")
    atomic_write_json(out / "geometry.json", m)
    print(f"{cfg.model} vs {gt_path}:")
    print(f"  chamfer {m['chamfer']:.5f} (accuracy {m['accuracy']:.5f}, completeness {m['completeness']:.5f})"
          f"  normal consistency {m['normal_consistency']:.4f}  F@{m['tau']:.4f} {m['f_score']:.4f}")
    print(f"  wrote {out / 'geometry.json'}" + (f" and {m['normal_maps']} (left: ground truth, right: mesh)"
                                               if "normal_maps" in m else ""))
    return 0
