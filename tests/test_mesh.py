"""Geometry outputs: the synth ground-truth mesh, `dpges mesh`, `dpges bench geometry`, and
`dpges render --maps`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dpges.cli import main

o3d = pytest.importorskip("open3d")

#: metric samples in the tests (the command uses 200k)
SAMPLES = 30_000


@pytest.fixture(scope="module")
def scene_cams(tiny_scene):
    from dpges.data.dataset import load_dataset

    return [v.camera for v in load_dataset(tiny_scene, num_random_points=0).train]


@pytest.fixture(scope="module")
def gt(tiny_scene):
    from dpges.render.mesh import read_mesh

    return read_mesh(tiny_scene / "mesh_gt.ply")


def _footprint(cams):
    """Size of one pixel on a surface at the scene centre: camera distance / focal length."""
    return float(np.median([np.linalg.norm(c.center) / c.fx for c in cams]))


def test_synth_writes_its_ground_truth_mesh(tiny_scene, gt):
    from plyfile import PlyData
    from scipy.spatial import cKDTree

    from dpges.data.synth.geometry import build_layout
    from dpges.eval.geometry import sample_surface

    meta = json.loads((tiny_scene / "scene.json").read_text())
    assert meta["mesh_gt"] == "mesh_gt.ply"
    ply = PlyData.read(str(tiny_scene / "mesh_gt.ply"))
    assert ply["face"].count == sum(o["triangles"] for o in meta["objects"]) == len(gt.triangles)
    assert len(build_layout(3).merged()[2]) == len(gt.triangles)
    # the initial cloud (sampled on the surfaces, noise std 0.01) lies on the mesh
    v = ply["vertex"]
    pts = np.stack([PlyData.read(str(tiny_scene / "points3d.ply"))["vertex"][k] for k in "xyz"], 1)
    p, _ = sample_surface(np.stack([v["x"], v["y"], v["z"]], 1), np.asarray(gt.triangles), 200_000)
    d, _ = cKDTree(p).query(pts)
    assert np.median(d) < 0.02


def test_metrics_of_the_ground_truth_against_itself_and_shifted(gt, scene_cams):
    from dpges.eval.geometry import mesh_metrics

    same = mesh_metrics(gt, gt, scene_cams, samples=SAMPLES)
    # two independent 30k-point samplings of the same surface: the distances are the sample spacing
    # (~0.01 on its ~7 square units), the normals differ only on thin wires and at sharp edges
    assert same["chamfer"] < 0.015 and same["normal_consistency"] > 0.95 and same["f_score"] > 0.95
    assert 0.5 < same["gt_visible_fraction"] < 1.0  # e.g. the ground under the objects is never seen
    moved = o3d.geometry.TriangleMesh(gt)
    moved.translate((0.1, 0.0, 0.0))
    shifted = mesh_metrics(moved, gt, scene_cams, samples=SAMPLES)
    assert 0.02 < shifted["chamfer"] < 0.1 and shifted["f_score"] < same["f_score"]


@pytest.fixture(scope="module")
def tiny_mesh(tiny_full_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("mesh") / "mesh.ply"
    assert main(["mesh", str(tiny_full_run), str(out), "--no-progress"]) == 0
    return out


def test_mesh_of_the_tiny_run_is_near_the_ground_truth(tiny_mesh, gt, scene_cams):
    """Bound: 1.5 pixel footprints at the scene centre (48 px images, ~0.06 scene units a pixel):
    the TSDF cannot resolve finer than a pixel, and the bound is tight enough that trivial meshes
    of the scene's size (its ground disc alone, a sphere around the objects) fail it."""
    from plyfile import PlyData

    from dpges.eval.geometry import mesh_metrics
    from dpges.render.mesh import read_mesh

    mesh = read_mesh(tiny_mesh)
    ply = PlyData.read(str(tiny_mesh))
    assert {"x", "nx", "red"} <= {p.name for p in ply["vertex"].properties} and ply["face"].count > 1000
    assert mesh.has_vertex_colors() and np.asarray(mesh.vertex_colors).std() > 0.02  # coloured by the renders
    assert mesh.is_edge_manifold()
    _, counts, _ = mesh.cluster_connected_triangles()
    assert len(counts) <= 50  # the clean-up kept the 50 largest components
    bound = 1.5 * _footprint(scene_cams)
    m = mesh_metrics(mesh, gt, scene_cams, samples=SAMPLES)
    assert m["chamfer"] < bound, (m, bound)
    assert m["normal_consistency"] > 0.6, m
    disc = o3d.geometry.TriangleMesh.create_cylinder(radius=1.15, height=0.01, resolution=64)
    disc.translate((0.0, 0.0, -0.5))
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0)
    for trivial in (disc, sphere):
        assert mesh_metrics(trivial, gt, scene_cams, samples=SAMPLES)["chamfer"] > bound


def test_mesh_options_and_stage_a_source(tiny_full_run, tmp_path, gt, scene_cams):
    from dpges.eval.geometry import mesh_metrics
    from dpges.render.mesh import read_mesh

    out = tmp_path / "a.ply"
    # the stage-A 2DGS model, cropped to a box around the objects, one component
    assert main(["mesh", str(tiny_full_run), str(out), "--surfels", "stage-a", "--bbox=-1.3,-1.3,-0.6,1.3,1.3,1.3",
                 "--keep-components", "1", "--voxel-size", "0.04", "--no-progress"]) == 0
    mesh = read_mesh(out)
    lo, hi = np.asarray(mesh.get_min_bound()), np.asarray(mesh.get_max_bound())
    assert (lo >= np.array([-1.3, -1.3, -0.6]) - 1e-6).all() and (hi <= 1.3 + 1e-6).all()
    assert len(mesh.cluster_connected_triangles()[1]) == 1
    assert mesh_metrics(mesh, gt, scene_cams, samples=SAMPLES)["chamfer"] < 1.5 * _footprint(scene_cams)


def test_bench_geometry_writes_metrics_and_normal_maps(tiny_mesh, tiny_scene, tmp_path, monkeypatch):
    import dpges.eval.geometry as geo
    from PIL import Image

    monkeypatch.setattr(geo, "SAMPLES", SAMPLES)
    out = tmp_path / "bench"
    assert main(["bench", "geometry", str(tiny_mesh), "--data", str(tiny_scene), "--out", str(out),
                 "--views", "2"]) == 0
    m = json.loads((out / "geometry.json").read_text())
    assert {"chamfer", "accuracy", "completeness", "normal_consistency", "f_score"} <= m.keys()
    assert m["chamfer"] == pytest.approx(0.5 * (m["accuracy"] + m["completeness"]))
    img = np.asarray(Image.open(out / "normals.png"))
    assert img.shape == (2 * 48, 2 * 48, 3)
    gt_half, mesh_half = img[:, :48], img[:, 48:]
    assert (gt_half != 255).any(axis=-1).mean() > 0.2 and (mesh_half != 255).any(axis=-1).mean() > 0.1


def test_render_maps_decompose_the_render(tiny_full_run, tmp_path):
    out = tmp_path / "maps"
    assert main(["render", str(tiny_full_run), str(out), "--cameras", "test",
                 "--maps", "rgb,depth,normal,surfels,gaussians,transmittance"]) == 0
    raw = {k: np.load(out / k / "r_0.npy") for k in ("rgb", "depth", "normal", "surfels", "gaussians",
                                                     "transmittance")}
    assert (out / "normal" / "r_0.png").exists() and (out / "depth" / "r_1.png").exists()
    # Fig. 14: C_s/(W_s + W_G) + C_G/(W_s + W_G) = C
    assert np.abs(raw["surfels"] + raw["gaussians"] - raw["rgb"]).max() < 1e-5
    T = raw["transmittance"]
    assert T.shape == (48, 48, 4) and np.allclose(T[..., 0], 1) and (np.diff(T, axis=-1) <= 1e-7).all()
    cov = (1 - T[..., -1]) > 0.5
    assert cov.any() and (raw["depth"][cov] > 2).all() and (raw["depth"][~cov] == 0).all()
    assert np.allclose(np.linalg.norm(raw["normal"][cov], axis=-1), 1, atol=1e-4)


@pytest.mark.parametrize("args,msg", [
    (["mesh", "{missing}", "{tmp}/m.ply"], "does not exist"),
    (["mesh", "{run}", "{tmp}/m.obj"], "ending in .ply"),
    (["mesh", "{run}", "{tmp}/m.ply", "--bbox", "1,2,3"], "six numbers"),
    (["mesh", "{run}/model.ply", "{tmp}/m.ply", "--surfels", "stage-a"], "needs the training run folder"),
    (["mesh", "{run}", "{tmp}/m.ply", "--data", "{missing}"], "does not exist"),
    (["bench", "geometry", "{tmp}/corrupt.ply", "--data", "{scene}"], "not a readable triangle mesh"),
    (["bench", "geometry", "{tmp}/corrupt.ply"], "needs the scene"),
    (["bench", "geometry", "{tmp}/corrupt.ply", "--data", "{tmp}"], "mesh_gt.ply does not exist"),
    (["render", "{run}", "{tmp}/x.gif", "--maps", "depth"], "writes a folder"),
    (["render", "{run}", "{tmp}/x", "--maps", "rgb,height"], "unknown map height"),
])
def test_bad_inputs_give_one_line_errors(args, msg, tiny_full_run, tiny_scene, tmp_path, capsys):
    (tmp_path / "corrupt.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    subst = dict(missing=str(tmp_path / "nope"), tmp=str(tmp_path), run=str(tiny_full_run), scene=str(tiny_scene))
    try:
        rc = main([a.format(**subst) for a in args])
    except SystemExit as exc:  # option errors exit 2 through argparse, before any work
        rc = exc.code
    err = capsys.readouterr().err
    assert rc in (1, 2), err
    assert msg in err and "Traceback" not in err, err
