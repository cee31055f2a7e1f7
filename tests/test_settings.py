"""Render settings recorded in model.ply (``comment dpges render ...``) and how renderers resolve them."""

from __future__ import annotations

import json

import plyfile
import pytest
import torch

from dpges.render.model import open_model
from dpges.scene.params import GaussianSet, Model, SceneError, SurfelSet
from dpges.scene.ply import load_ply, load_ply_skipping_nonfinite, save_ply
from dpges.scene.settings import RenderSettings


def _model(settings=None, ng=4, ns=3):
    s = SurfelSet.empty(ns, sh_degree=0, sb_lobes=2)
    s.eps = torch.full((ns,), 0.01)
    return Model(GaussianSet.empty(ng, sh_degree=0, sb_lobes=2, opacity_activation="linear"), s, settings)


@pytest.mark.parametrize("settings", [
    RenderSettings(),
    RenderSettings.ges(background=(1.0, 1.0, 1.0)),
    RenderSettings(num_layers=4, rim_weight=12.5, near=0.05, cutoff=3.7, mip=0.3, clamp=1.1,
                   background=(0.25, 0.5, 0.125)),
])
def test_settings_round_trip_exactly(tmp_path, settings):
    save_ply(tmp_path / "m.ply", _model(settings))
    assert load_ply(tmp_path / "m.ply").settings == settings


def test_file_without_render_comment(tmp_path):
    """An older dpges file has no render comment: settings None, then config.json, then defaults."""
    save_ply(tmp_path / "model.ply", _model(None))
    assert load_ply(tmp_path / "model.ply").settings is None
    assert open_model(tmp_path / "model.ply").settings == RenderSettings()
    (tmp_path / "config.json").write_text(json.dumps({"num_layers": 1, "rim_weight": 255.0, "background": "white"}))
    opened = open_model(tmp_path)
    assert (opened.settings.num_layers, opened.settings.rim_weight, opened.settings.background) == (
        1, 255.0, (1.0, 1.0, 1.0))
    assert opened.settings_source == "config.json"


def test_recorded_settings_win_over_config_json(tmp_path):
    save_ply(tmp_path / "model.ply", _model(RenderSettings.ges()))
    (tmp_path / "config.json").write_text(json.dumps({"num_layers": 3, "rim_weight": 30.0}))
    assert open_model(tmp_path).settings == RenderSettings.ges()


@pytest.mark.parametrize("comment,match", [
    ("dpges render num_layers three", "unreadable"),
    ("dpges render num_layers 7", "num_layers must be 1..4"),
    ("dpges render rim_weight -1", "rim_weight"),
    ("dpges render background 1 1", "unreadable"),
])
def test_bad_render_comment_is_named(tmp_path, comment, match):
    save_ply(tmp_path / "m.ply", _model(RenderSettings()))
    ply = plyfile.PlyData.read(str(tmp_path / "m.ply"))
    comments = [c for c in ply.comments if not c.startswith("dpges render")] + [comment]
    plyfile.PlyData([ply["vertex"]], text=False, byte_order="<", comments=comments).write(str(tmp_path / "bad.ply"))
    with pytest.raises(SceneError, match=match) as e:
        load_ply(tmp_path / "bad.ply")
    assert "bad.ply" in str(e.value)


def test_unknown_render_keys_are_ignored(tmp_path):
    save_ply(tmp_path / "m.ply", _model(RenderSettings()))
    ply = plyfile.PlyData.read(str(tmp_path / "m.ply"))
    comments = [c for c in ply.comments if not c.startswith("dpges render")]
    comments.append("dpges render num_layers 2 future_option 7 rim_weight 20.0")
    plyfile.PlyData([ply["vertex"]], text=False, byte_order="<", comments=comments).write(str(tmp_path / "new.ply"))
    s = load_ply(tmp_path / "new.ply").settings
    assert (s.num_layers, s.rim_weight) == (2, 20.0)


def test_nan_rows_are_skipped_and_counted_for_viewing(tmp_path):
    m = _model(RenderSettings(), ng=6, ns=3)
    save_ply(tmp_path / "m.ply", m)
    ply = plyfile.PlyData.read(str(tmp_path / "m.ply"))
    v = ply["vertex"].data.copy()
    v["x"][1] = float("nan")      # a Gaussian
    v["scale_0"][7] = float("inf")  # a surfel (rows 6..8)
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=False, byte_order="<",
                    comments=list(ply.comments)).write(str(tmp_path / "nan.ply"))
    with pytest.raises(SceneError, match="non-finite"):
        load_ply(tmp_path / "nan.ply")
    model, skipped = load_ply_skipping_nonfinite(tmp_path / "nan.ply")
    assert skipped == 2 and (model.num_gaussians, model.num_surfels) == (5, 2)
    assert open_model(tmp_path / "nan.ply", quiet=True).skipped == 2
