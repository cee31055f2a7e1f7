"""Temporal consistency ("popping"): warp one rendered frame onto another with the exact flow
given by rendered depth and known cameras, and score the difference with LDR-FLIP
(docs/METHOD.md §16).

StopThePop's protocol (METHOD.md §10) warps frame t onto frame t+k with RAFT optical flow and a
flow-based occlusion mask.  RAFT's weights cannot be fetched here, so dpges uses the *exact* flow
instead: every pixel of frame t+k is unprojected with its rendered depth and projected into
frame t, and a depth test replaces the flow-consistency test.  This departs from StopThePop's
optical-flow protocol; the numbers are comparable only between models scored by this module,
never with published ꟻLIP_1 / ꟻLIP_7 values.

Conventions (``dpges/data/camera.py``, METHOD.md §14.1): world->camera ``x = R X + t``, OpenCV
axes (+z forward), pixel (i, j) has its centre at (i + 0.5, j + 0.5), depth is the view-space
z, and depth 0 (or non-finite) means no surface was hit.  Images are (H, W, 3) float RGB in
[0, 1], depths (H, W); torch tensors or numpy arrays.  Everything runs on the CPU in float64
(results in float32).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["DEPTH_REL_TOL", "DEPTH_ABS_TOL", "MIN_VALID_FRACTION", "warp_to", "pair_flip", "temporal_flip",
           "curve_summary"]

#: Occlusion test, relative part: the source depth sampled at the projected point must agree with
#: the point's z in the source camera within DEPTH_REL_TOL * z + DEPTH_ABS_TOL.  2 % leaves room
#: for the depth of a rendered surface changing with the view (D_s blends up to K surfel layers
#: within the depth margin ε at disc rims, METHOD.md §6) while still rejecting any occluder more
#: than 2 % of the distance in front of the surface.
DEPTH_REL_TOL = 0.02
#: Occlusion test, absolute part (scene units): keeps the test meaningful for very near surfaces.
DEPTH_ABS_TOL = 1e-3
#: A frame pair whose valid pixels are fewer than this fraction of the destination image (and at
#: least one pixel) is skipped and counted, not scored.
MIN_VALID_FRACTION = 0.01
#: Sample positions within this many pixels of a pixel centre are snapped onto it, so that the
#: identity warp returns the source exactly (not up to float64 round-off).
_SNAP = 1e-6


def _tensor(x: Any, name: str, shape_tail: tuple, dims: int) -> Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(x).__name__}")
    if x.dim() != dims or tuple(x.shape[2:]) != shape_tail:
        want = "(H, W, 3)" if shape_tail else "(H, W)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    return x.detach().cpu().to(torch.float64)


def _check_size(x: Tensor, cam, name: str) -> None:
    if tuple(x.shape[:2]) != (cam.height, cam.width):
        raise ValueError(f"{name} is {x.shape[1]}x{x.shape[0]} but its camera is {cam.width}x{cam.height}")


def warp_to(src_rgb, dst_depth, cam_src, cam_dst, src_depth, *, rel_tol: float = DEPTH_REL_TOL,
            abs_tol: float = DEPTH_ABS_TOL) -> tuple[Tensor, Tensor]:
    """Backward-warp the source frame into the destination camera with the exact flow.

    Args:
        src_rgb: (Hs, Ws, 3) source image.
        dst_depth: (H, W) destination depth (view-space z; 0 or non-finite: no surface).
        cam_src, cam_dst: :class:`dpges.data.camera.Camera` of the two frames (their sizes must
            match the arrays).
        src_depth: (Hs, Ws) source depth, same convention (for the occlusion test).
        rel_tol, abs_tol: occlusion tolerance (:data:`DEPTH_REL_TOL`, :data:`DEPTH_ABS_TOL`).
    Returns:
        ``warped`` (H, W, 3) float32 (0 where not valid) and ``valid`` (H, W) bool.

    For destination pixel centre (u, v) = (i + 0.5, j + 0.5) with depth z = dst_depth[j, i]:

        X   = R_d^T (z K_d^-1 [u, v, 1]^T - t_d)               (world point)
        x_s = R_s X + t_s,  (u_s, v_s) = (f_x x_s/z_s + c_x, f_y y_s/z_s + c_y)   (source camera)
        warped[j, i] = bilinear(src_rgb, u_s - 0.5, v_s - 0.5)  (pixel centres at integers)

    ``valid`` is true where all of these hold:

    * z > 0 and finite (the destination pixel shows a surface);
    * z_s > 0 and 0.5 <= u_s <= Ws - 0.5, 0.5 <= v_s <= Hs - 0.5 (the point lands inside the
      source image, within its grid of pixel centres, so bilinear sampling never extrapolates);
    * every bilinear tap with non-zero weight has source depth > 0 (no blending with empty
      pixels), and the bilinearly sampled source depth D satisfies
      |D - z_s| <= rel_tol z_s + abs_tol (occlusion test: the source shows this point, not
      something in front of it or behind it).

    Sample positions within 1e-6 px of a pixel centre are snapped onto it, so an identity
    motion (same camera, same depth) returns ``src_rgb`` exactly on its valid pixels.
    """
    src = _tensor(src_rgb, "src_rgb", (3,), 3)
    sd = _tensor(src_depth, "src_depth", (), 2)
    dd = _tensor(dst_depth, "dst_depth", (), 2)
    _check_size(src, cam_src, "src_rgb")
    _check_size(sd, cam_src, "src_depth")
    _check_size(dd, cam_dst, "dst_depth")
    H, W = dd.shape
    Hs, Ws = sd.shape
    f64 = dict(dtype=torch.float64)
    jj, ii = torch.meshgrid(torch.arange(H, **f64), torch.arange(W, **f64), indexing="ij")
    hit = torch.isfinite(dd) & (dd > 0)
    z = torch.where(hit, dd, torch.zeros_like(dd))
    cam_pts = torch.stack([(ii + 0.5 - cam_dst.cx) / cam_dst.fx * z, (jj + 0.5 - cam_dst.cy) / cam_dst.fy * z, z], -1)
    Rd, td = torch.as_tensor(cam_dst.R, **f64), torch.as_tensor(cam_dst.t, **f64)
    Rs, ts = torch.as_tensor(cam_src.R, **f64), torch.as_tensor(cam_src.t, **f64)
    world = (cam_pts - td) @ Rd  # R^T (x - t), row vectors
    xs = world @ Rs.T + ts
    zs = xs[..., 2]
    front = hit & (zs > 0)
    zsafe = torch.where(front, zs, torch.ones_like(zs))
    us = cam_src.fx * xs[..., 0] / zsafe + cam_src.cx
    vs = cam_src.fy * xs[..., 1] / zsafe + cam_src.cy
    # continuous pixel-index coordinates (pixel centres at integers), snapped near centres
    px, py = us - 0.5, vs - 0.5
    px = torch.where((px - px.round()).abs() < _SNAP, px.round(), px)
    py = torch.where((py - py.round()).abs() < _SNAP, py.round(), py)
    inside = front & (px >= 0) & (px <= Ws - 1) & (py >= 0) & (py <= Hs - 1)
    px = torch.where(inside, px, torch.zeros_like(px))
    py = torch.where(inside, py, torch.zeros_like(py))
    x0, y0 = px.floor(), py.floor()
    wx, wy = px - x0, py - y0
    x0i, y0i = x0.long(), y0.long()
    xs_i = (x0i.clamp(0, Ws - 1), (x0i + 1).clamp(0, Ws - 1))
    ys_i = (y0i.clamp(0, Hs - 1), (y0i + 1).clamp(0, Hs - 1))
    wxs, wys = (1.0 - wx, wx), (1.0 - wy, wy)
    rgb = torch.zeros(H, W, 3, **f64)
    depth = torch.zeros(H, W, **f64)
    taps_ok = torch.ones(H, W, dtype=torch.bool)
    for a in range(2):
        for b in range(2):
            w = wys[a] * wxs[b]
            d = sd[ys_i[a], xs_i[b]]
            taps_ok &= (w == 0) | (torch.isfinite(d) & (d > 0))
            d = torch.where(w == 0, torch.zeros_like(d), d)
            depth += w * d
            rgb += w[..., None] * src[ys_i[a], xs_i[b]]
    agree = (depth - zs).abs() <= rel_tol * zs + abs_tol
    valid = inside & taps_ok & agree
    warped = torch.where(valid[..., None], rgb, torch.zeros_like(rgb)).to(torch.float32)
    return warped, valid


def _unit_image(x: Any, name: str) -> np.ndarray:
    t = _tensor(x, name, (3,), 3)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf")
    lo, hi = float(t.min()), float(t.max())
    if lo < 0.0 or hi > 1.0:
        raise ValueError(f"{name} has values in [{lo:g}, {hi:g}], outside [0, 1]; clamp renders first "
                         "(LDR-FLIP is defined on sRGB values in [0, 1])")
    return t.to(torch.float32).numpy()


def pair_flip(src_rgb, src_depth, dst_rgb, dst_depth, cam_src, cam_dst, *, rel_tol: float = DEPTH_REL_TOL,
              abs_tol: float = DEPTH_ABS_TOL, min_valid: float = MIN_VALID_FRACTION) -> float:
    """Mean LDR-FLIP between the source frame warped into the destination and the destination
    frame, over the valid pixels of :func:`warp_to`; ``math.nan`` when fewer than
    ``max(1, ceil(min_valid * H * W))`` pixels are valid (the pair is skipped).

        score = Σ_p valid_p F_p / Σ_p valid_p,   F = FLIP(reference = dst_rgb, test = warped)

    F is flip-evaluator's LDR error map (sRGB inputs in [0, 1], default 67 pixels per degree).
    Before FLIP, invalid pixels of the warped image are set to the destination's values, so they
    add no difference to FLIP's spatial filters around the valid pixels; the warped image is
    clamped to [0, 1] (only float round-off can leave it).
    """
    dst = _unit_image(dst_rgb, "dst_rgb")
    _unit_image(src_rgb, "src_rgb")
    warped, valid = warp_to(src_rgb, dst_depth, cam_src, cam_dst, src_depth, rel_tol=rel_tol, abs_tol=abs_tol)
    H, W = valid.shape
    n = int(valid.sum())
    if n < max(1, math.ceil(min_valid * H * W)):
        return math.nan
    v = valid.numpy()
    test = np.where(v[..., None], np.clip(warped.numpy(), 0.0, 1.0), dst).astype(np.float32)
    try:
        import flip_evaluator
    except ImportError as e:
        raise RuntimeError(f"the popping metric needs the flip-evaluator package ({e}); pip install "
                           "flip-evaluator") from e
    err, _, _ = flip_evaluator.evaluate(np.ascontiguousarray(dst), np.ascontiguousarray(test), "LDR",
                                        applyMagma=False)
    err = np.asarray(err, dtype=np.float64).reshape(H, W)
    return float(err[v].mean())


def temporal_flip(frames: Sequence, depths: Sequence, cameras: Sequence, offset: int, *,
                  rel_tol: float = DEPTH_REL_TOL, abs_tol: float = DEPTH_ABS_TOL,
                  min_valid: float = MIN_VALID_FRACTION) -> list[float]:
    """Per-frame temporal FLIP of a rendered sequence at frame offset k = ``offset``.

    Args:
        frames: T images (H, W, 3) in [0, 1] (sRGB display values, e.g. clamped renders).
        depths: T depth maps (H, W), view-space z, 0 where empty.
        cameras: the T cameras the frames were rendered with.
        offset: k >= 1 (StopThePop: 1 short range, 7 long range).
    Returns:
        A list of T - k floats (empty when T <= k): entry t is
        :func:`pair_flip` (frame t warped onto frame t + k), ``math.nan`` for a skipped pair
        (almost no valid pixels).  The sequence's score is the mean of the non-NaN entries and
        the skipped pairs are the NaN ones (:func:`curve_summary`).

    This departs from StopThePop's optical-flow protocol (exact flow from depth and cameras,
    a depth-based occlusion test, no 20 px border, no mask shared across methods and no
    per-pixel minimum subtraction): the values are comparable only within this tool.
    """
    if not (len(frames) == len(depths) == len(cameras)):
        raise ValueError(f"frames, depths and cameras differ in length: {len(frames)}, {len(depths)}, {len(cameras)}")
    if int(offset) != offset or offset < 1:
        raise ValueError(f"offset must be an integer >= 1, got {offset}")
    k = int(offset)
    return [pair_flip(frames[t], depths[t], frames[t + k], depths[t + k], cameras[t], cameras[t + k],
                      rel_tol=rel_tol, abs_tol=abs_tol, min_valid=min_valid) for t in range(len(frames) - k)]


def curve_summary(curve: Sequence[float]) -> dict:
    """``{"mean": mean of the scored pairs (None if none), "pairs": scored, "skipped": NaN entries}``."""
    scored = [float(v) for v in curve if not math.isnan(v)]
    return {"mean": (sum(scored) / len(scored)) if scored else None, "pairs": len(scored),
            "skipped": len(curve) - len(scored)}
