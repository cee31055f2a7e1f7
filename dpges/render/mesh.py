"""``dpges mesh RUN OUT.ply``: a triangle mesh from the surfels by TSDF fusion (METHOD.md §15).

The 2DGS recipe for bounded scenes (facts; code written here): render the surface depth of every
training view, integrate the depth maps with their colour renders into a scalable (voxel-block hashed) TSDF
volume, extract the zero level set by marching cubes, and keep the
largest connected components.

The TSDF is Open3D's hashed voxel-block grid (``open3d.t.geometry.VoxelBlockGrid``), the scalable
volume of its current API: in the open3d-cpu 0.20.0 wheel the legacy ``ScalableTSDFVolume``
integrates nothing (an empty mesh even for a flat depth map, measured here).

* Depth: the peel's alpha-normalised surfel depth D_s = Σ_k A_k T_{k−1} D_k / max(1 − T_K, 1e-6)
  (view-space z), kept where the surfels cover the pixel (1 − T_K > ``min_alpha``); colour: the
  full DP-GES render C.  With ``--surfels stage-a`` the run's stage-A 2DGS model is meshed
  instead (its median depth for bounded scenes, expected depth otherwise, and its colour), the
  reference 2DGS geometry.
* Defaults from the scene extent r (3DGS: 1.1 × the largest camera distance from their mean):
  depth cut-off 2r, voxel 2r / ``resolution`` (1024: 2DGS's ``mesh_res``) but no finer than half
  a pixel's footprint on the surface, truncation 5 voxels (2DGS).  Each is overridable.
* Unbounded scenes: ``--bbox x0,y0,z0,x1,y1,z1`` drops depth samples whose 3D point falls
  outside the box before fusion (so distant background allocates no voxels) and crops the mesh.
* Clean-up: connected components by shared triangle edges; the ``keep_components`` largest ones
  stay (2DGS's ``num_cluster`` 50), then unreferenced vertices are removed.

Open3D's pinhole model puts pixel centres at integer coordinates, ours at i + 0.5 (METHOD.md
§14.1), so its principal point is (cx − 0.5, cy − 0.5).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch

__all__ = ["MeshConfig", "MeshError", "SurfaceView", "fusion_defaults", "pixel_footprint", "fuse_tsdf", "keep_largest_components",
           "surface_views", "run_mesh", "write_mesh", "read_mesh", "parse_bbox"]


class MeshError(ValueError):
    """A run, dataset or option that ``dpges mesh`` cannot use."""


@dataclass
class MeshConfig:
    """Extract a triangle mesh from a trained model: TSDF fusion (Open3D) of the surfel depth
    rendered from every training view, coloured by the renders, largest connected components kept.
    Writes a binary PLY (vertex colours and normals) that Open3D, trimesh and MeshLab open."""

    model: Path
    """Training run folder (or a model.ply beside its config.json)."""
    out: Path
    """Output mesh (.ply)."""
    data: Optional[Path] = None
    """Dataset folder for the training cameras (default: the one the run was trained on)."""
    surfels: Literal["final", "stage-a"] = "final"
    """Which geometry: final (the trained DP-GES surfels' depth D_s) or stage-a (the run's stage-A
    2DGS model, from RUN/checkpoints/stage_A.pt: the 2DGS reference)."""
    resolution: int = field(default=1024, metadata={"min": 16, "max": 8192})
    """Voxel size = depth cut-off / resolution when --voxel-size is not given (2DGS: 1024), but
    at least half the median pixel footprint on the surface (low-resolution images)."""
    voxel_size: Optional[float] = field(default=None, metadata={"gt": 0})
    """TSDF voxel edge in scene units (default: from --resolution)."""
    sdf_trunc: Optional[float] = field(default=None, metadata={"gt": 0})
    """TSDF truncation distance in scene units (default: 5 voxels)."""
    depth_trunc: Optional[float] = field(default=None, metadata={"gt": 0})
    """Ignore depth beyond this view-space z (default: twice the scene extent)."""
    min_alpha: float = field(default=0.5, metadata={"min": 0, "lt": 1})
    """Fuse a pixel only where the surfels cover it: 1 - T_K (or the 2DGS alpha) > this."""
    bbox: Optional[str] = None
    """Unbounded scenes: x0,y0,z0,x1,y1,z1 world box; depth samples outside it are dropped and
    the mesh is cropped to it (write --bbox=-1,-1,-1,1,1,1 when it starts with a minus sign)."""
    min_weight: float = field(default=1.0, metadata={"gt": 0})
    """Mesh only voxels observed (within the truncation band) by at least this many views."""
    keep_components: int = field(default=50, metadata={"min": 0})
    """Keep the N largest connected components (0: keep all)."""
    backend: Literal["auto", "cpp", "torch"] = "auto"
    """Rasterizer implementation for the renders."""
    progress: bool = True
    """Show a progress bar."""

    def check(self) -> None:
        from dpges.configs import OptionError

        if Path(self.out).suffix.lower() != ".ply":
            raise OptionError(f"OUT {self.out}: the mesh is written as PLY; give a path ending in .ply")
        if self.bbox is not None:
            parse_bbox(self.bbox)


def parse_bbox(text: str) -> tuple[np.ndarray, np.ndarray]:
    """"x0,y0,z0,x1,y1,z1" -> (lo (3,), hi (3,)); raises OptionError."""
    from dpges.configs import OptionError

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not all(math.isfinite(x) for x in v) or not all(v[i] < v[i + 3] for i in range(3)):
        raise OptionError(f"--bbox {text!r}: give six numbers x0,y0,z0,x1,y1,z1 with x0 < x1, y0 < y1, z0 < z1")
    return np.array(v[:3]), np.array(v[3:])


@dataclass
class SurfaceView:
    """One training view's surface render."""

    camera: object
    """dpges.data.camera.Camera."""
    depth: np.ndarray
    """(H,W) float32 view-space z; 0 where nothing is fused."""
    color: np.ndarray
    """(H,W,3) uint8 render."""


def pixel_footprint(views) -> float:
    """Median over the fused pixels of all views of D / f (the size of a pixel on the surface)."""
    per = [np.median(v.depth[v.depth > 0]) / (0.5 * (v.camera.fx + v.camera.fy)) for v in views if (v.depth > 0).any()]
    return float(np.median(per)) if per else 0.0


def fusion_defaults(extent: float, cfg: MeshConfig, footprint: float = 0.0) -> dict[str, float]:
    """depth_trunc = 2 r; voxel = max(depth_trunc / resolution, footprint / 2); sdf_trunc = 5 voxels.

    The footprint floor (half the median pixel size on the surface) only acts on low-resolution
    images: a voxel far finer than a pixel leaves the mesh full of holes (at 48x48, 2r/1024 is a
    sixth of a pixel); at NeRF-Synthetic's 800x800 the 2DGS value 2r/1024 is kept.
    """
    depth_trunc = cfg.depth_trunc if cfg.depth_trunc is not None else 2.0 * extent
    voxel = cfg.voxel_size if cfg.voxel_size is not None else max(depth_trunc / cfg.resolution, 0.5 * footprint)
    trunc = cfg.sdf_trunc if cfg.sdf_trunc is not None else 5.0 * voxel
    return {"depth_trunc": float(depth_trunc), "voxel_size": float(voxel), "sdf_trunc": float(trunc)}


def _to_u8(img: torch.Tensor) -> np.ndarray:
    return (img.detach().clamp(0, 1).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)


def _final_views(opened, cameras, backend: str, min_alpha: float, progress):
    """Surfel depth D_s and the DP-GES colour of each camera (generator of SurfaceView)."""
    from .offline import model_params, options_from_settings, render_view

    params = model_params(opened.model, "cpu")
    opts = options_from_settings(opened.settings, backend)
    opts.return_maps = True
    for cam in progress(cameras):
        out = render_view(params, cam, opts)
        cover = 1.0 - out.peel.trans[..., -1]
        depth = torch.where(cover > min_alpha, out.peel.depth, torch.zeros_like(out.peel.depth))
        yield SurfaceView(cam, depth.float().cpu().numpy(), _to_u8(out.color))


def _stage_a_views(run: Path, run_cfg: dict, data, min_alpha: float, progress):
    """The stage-A 2DGS model's surface depth (median if bounded, else expected) and colour."""
    import dataclasses

    from dpges.train.checkpoint import load_checkpoint
    from dpges.train.config import TrainConfig
    from dpges.train.stage_a import StageA

    ck = run / "checkpoints" / "stage_A.pt"
    if not ck.exists():
        raise MeshError(f"{ck} does not exist: --surfels stage-a needs a training run folder whose stage A ran "
                        "(its checkpoint holds the 2DGS model)")
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in run_cfg.items() if k in names})
    cfg = dataclasses.replace(cfg, geo=False)
    stage = StageA(cfg, data, torch.device("cpu"))
    stage.load_state_dict(load_checkpoint(ck)["state"])
    with torch.no_grad():
        for i in progress(range(len(data.train))):
            out, _ = stage.render(i)
            depth = stage._surface_depth(out)
            depth = torch.where(out.alpha > min_alpha, depth, torch.zeros_like(depth))
            yield SurfaceView(data.train[i].camera, depth.float().cpu().numpy(), _to_u8(out.color))


def surface_views(cfg: MeshConfig, progress=None) -> tuple[list | object, object, dict]:
    """(iterator of SurfaceView over the training cameras, dataset, run config)."""
    from .model import open_model

    progress = progress or (lambda it: it)
    ply_or_run = Path(cfg.model)
    if cfg.surfels == "stage-a":
        if not ply_or_run.is_dir():
            raise MeshError(f"{ply_or_run}: --surfels stage-a needs the training run folder, not a model file")
        run_cfg = _read_config(ply_or_run)
        data = _dataset(cfg, run_cfg)
        return _stage_a_views(ply_or_run, run_cfg, data, cfg.min_alpha, progress), data, run_cfg
    opened = open_model(ply_or_run)
    opened.require_dpges("dpges mesh (surfel depth fusion)")
    if opened.model.num_surfels == 0:
        raise MeshError(f"{opened.path}: the model has no surfels; the mesh is built from the surfel depth")
    data = _dataset(cfg, opened.run_config)
    return _final_views(opened, [v.camera for v in data.train], cfg.backend, cfg.min_alpha, progress), data, \
        opened.run_config


def _read_config(run: Path) -> dict:
    import json

    p = run / "config.json"
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise MeshError(f"{run} has no config.json: not a training run folder") from None
    except (OSError, ValueError) as exc:
        raise MeshError(f"{p}: not a readable run configuration ({exc})") from None


def _dataset(cfg: MeshConfig, run_cfg: dict):
    from dpges.data.dataset import load_dataset

    path = cfg.data or run_cfg.get("data")
    if path is None:
        raise MeshError(f"{cfg.model}: no dataset is known for the training cameras; pass --data DATASET_FOLDER")
    if not Path(path).exists():
        raise MeshError(f"dataset {path} (from the run's config.json) does not exist; pass --data DATASET_FOLDER")
    data = load_dataset(path, downscale=int(run_cfg.get("downscale") or 1), background=run_cfg.get("background"),
                        num_random_points=0)
    if not data.train:
        raise MeshError(f"{path} has no training views to fuse")
    return data


def _crop_depth(depth: np.ndarray, cam, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Zero the depth of pixels whose back-projected point is outside [lo, hi]."""
    h, w = depth.shape
    x = (np.arange(w) + 0.5 - cam.cx) / cam.fx
    y = (np.arange(h) + 0.5 - cam.cy) / cam.fy
    X, Y = np.meshgrid(x, y)
    pc = np.stack([X * depth, Y * depth, depth], -1)
    pw = (pc - cam.t) @ cam.R  # R^T (p - t)
    inside = np.all((pw >= lo) & (pw <= hi), -1)
    return np.where(inside, depth, 0.0).astype(np.float32)


def fuse_tsdf(views, voxel_size: float, sdf_trunc: float, depth_trunc: float, bbox=None, min_weight: float = 1.0):
    """Integrate SurfaceViews into a hashed voxel-block TSDF (Open3D ``t.geometry.VoxelBlockGrid``,
    16^3-voxel blocks allocated only where depth lands) and run marching cubes.

    Returns (legacy open3d TriangleMesh with vertex colours, number of views fused).  Voxels whose
    summed weight (one per view that saw them within the truncation band) is below ``min_weight``
    are not meshed.
    """
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                        attr_channels=((1), (1), (3)), voxel_size=float(voxel_size),
                                        block_resolution=16, block_count=50_000, device=dev)
    mult = float(sdf_trunc) / float(voxel_size)  # Open3D takes the truncation in voxels
    n = 0
    for v in views:
        cam = v.camera
        depth = v.depth if bbox is None else _crop_depth(v.depth, cam, *bbox)
        depth = np.where(depth <= depth_trunc, depth, 0.0).astype(np.float32)
        if not (depth > 0).any():
            continue
        d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth)))
        c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(v.color, dtype=np.float32) / 255.0))
        K = o3c.Tensor(np.array([[cam.fx, 0.0, cam.cx - 0.5], [0.0, cam.fy, cam.cy - 0.5], [0.0, 0.0, 1.0]]),
                       o3c.float64)
        E = o3c.Tensor(cam.world_to_camera(), o3c.float64)
        blocks = vbg.compute_unique_block_coordinates(d, K, E, 1.0, float(depth_trunc), mult)
        vbg.integrate(blocks, d, c, K, K, E, 1.0, float(depth_trunc), mult)
        n += 1
    if n == 0:
        return o3d.geometry.TriangleMesh(), 0
    return vbg.extract_triangle_mesh(weight_threshold=float(min_weight)).to_legacy(), n


def keep_largest_components(mesh, n: int):
    """Keep the ``n`` largest edge-connected components of an open3d TriangleMesh (0: all)."""
    if n <= 0 or len(mesh.triangles) == 0:
        return mesh
    labels, counts, _ = mesh.cluster_connected_triangles()
    labels, counts = np.asarray(labels), np.asarray(counts)
    if len(counts) <= n:
        return mesh
    keep = np.argsort(-counts, kind="stable")[:n]
    mesh.remove_triangles_by_mask(~np.isin(labels, keep))
    mesh.remove_unreferenced_vertices()
    return mesh


def write_mesh(path: Path, mesh) -> None:
    """Binary little-endian PLY (float x, y, z, nx, ny, nz, uchar red, green, blue; int faces),
    written atomically."""
    import io

    from plyfile import PlyData, PlyElement

    from dpges.atomic import atomic_write_bytes

    mesh.compute_vertex_normals()
    P = np.asarray(mesh.vertices, dtype=np.float32)
    N = np.asarray(mesh.vertex_normals, dtype=np.float32)
    C = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full((len(P), 3), 0.7)
    v = np.empty(len(P), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"),
                                ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, name in enumerate("xyz"):
        v[name] = P[:, k]
        v["n" + name] = N[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        v[name] = np.clip(np.round(C[:, k] * 255.0), 0, 255).astype(np.uint8)
    f = np.empty(len(mesh.triangles), dtype=[("vertex_indices", "i4", (3,))])
    f["vertex_indices"] = np.asarray(mesh.triangles, dtype=np.int32)
    buf = io.BytesIO()
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face", len_types={"vertex_indices": "u1"})],
            byte_order="<").write(buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def read_mesh(path: Path):
    """An open3d TriangleMesh from a PLY/OBJ/... file; MeshError if missing, unreadable or empty."""
    import open3d as o3d

    path = Path(path)
    if not path.exists():
        raise MeshError(f"{path} does not exist (expected a triangle mesh, e.g. from `dpges mesh`)")
    if path.is_dir():
        raise MeshError(f"{path} is a folder; give the mesh file")
    mesh = o3d.io.read_triangle_mesh(str(path), print_progress=False)
    if len(mesh.triangles) == 0 or not np.isfinite(np.asarray(mesh.vertices)).all():
        raise MeshError(f"{path}: not a readable triangle mesh, or it has no triangles (or non-finite vertices)")
    return mesh


def run_mesh(cfg: MeshConfig) -> int:
    import time

    from tqdm import tqdm

    t0 = time.perf_counter()

    def progress(it):
        items = list(it)
        return tqdm(items, desc=f"mesh: fuse ({cfg.surfels})", unit="view", file=sys.stderr,
                    disable=not cfg.progress)

    views, data, _ = surface_views(cfg, progress)
    views = list(views)
    fp = fusion_defaults(float(data.scene_extent), cfg, pixel_footprint(views))
    bbox = parse_bbox(cfg.bbox) if cfg.bbox else None
    mesh, n = fuse_tsdf(views, fp["voxel_size"], fp["sdf_trunc"], fp["depth_trunc"], bbox, cfg.min_weight)
    if n == 0 or len(mesh.triangles) == 0:
        raise MeshError(f"{cfg.model}: no surface to mesh (no training view has surfel coverage above "
                        f"--min-alpha {cfg.min_alpha} within --depth-trunc {fp['depth_trunc']:.3g})")
    n_raw = len(mesh.triangles)
    if bbox is not None:
        import open3d as o3d

        mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(bbox[0], bbox[1]))
    mesh = keep_largest_components(mesh, cfg.keep_components)
    write_mesh(cfg.out, mesh)
    print(f"dpges mesh: wrote {cfg.out}: {len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles "
          f"({n_raw} before clean-up) from {n} views; voxel {fp['voxel_size']:.4g}, truncation "
          f"{fp['sdf_trunc']:.4g}, depth cut-off {fp['depth_trunc']:.4g} ({time.perf_counter() - t0:.1f} s)")
    return 0
