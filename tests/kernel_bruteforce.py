"""Brute-force DP-GES renderer: plain Python/numpy loops over pixels and primitives.

Written from the spec formulas (§2.1, §2.2, §4), independently of the vectorised reference:
surfels are intersected geometrically (ray through the pixel centre vs. the surfel plane, local
(u, v) by solving P - p = u t_u + v t_v), not through the 2DGS transmats; screen boxes are not
used for surfels at all (so the conservativeness of the projected boxes is tested too).
Slow by design: only for tiny scenes (<= 16x16, a handful of primitives). Float64 throughout.
"""

from __future__ import annotations

import math

import numpy as np

MIN_A = 1.0 / 255.0


def np_quat_to_R(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def surfel_fragments(means, quats, scales, viewmat, K, width, height, near=0.2):
    """frags[j][i] = list of (z, id, G) of every surfel fragment at pixel centre (i+.5, j+.5)."""
    V = np.asarray(viewmat, dtype=np.float64)
    Kn = np.asarray(K, dtype=np.float64)
    Rc, tc = V[:3, :3], V[:3, 3]
    cam = -Rc.T @ tc
    Kinv = np.linalg.inv(Kn)
    frags = [[[] for _ in range(width)] for _ in range(height)]
    for n in range(len(means)):
        p = np.asarray(means[n], dtype=np.float64)
        if (Rc @ p + tc)[2] <= near:  # centre behind the near plane: surfel culled
            continue
        R = np_quat_to_R(quats[n])
        tu, tv = scales[n][0] * R[:, 0], scales[n][1] * R[:, 1]
        nrm = np.cross(tu, tv)
        B = np.stack([tu, tv], 1)  # (3,2)
        gram = B.T @ B
        for j in range(height):
            for i in range(width):
                d = Rc.T @ (Kinv @ np.array([i + 0.5, j + 0.5, 1.0]))  # view z of d is 1
                den = nrm @ d
                if den == 0:
                    continue
                s = nrm @ (p - cam) / den
                X = cam + s * d
                u, v = np.linalg.solve(gram, B.T @ (X - p))
                z = s
                G = math.exp(-0.5 * (u * u + v * v))
                if z >= near and G >= MIN_A:
                    frags[j][i].append((z, n, G))
    return frags


def gaussian_footprints(means, quats, scales, opacities, viewmat, K, width, height, near=0.2, mip=0.1,
                        cutoff=3.4, clamp=1.3):
    """Per Gaussian: None (culled) or (mean2d, inverse 2D covariance, effective opacity, depth, radius)."""
    V = np.asarray(viewmat, dtype=np.float64)
    Kn = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = Kn[0, 0], Kn[1, 1], Kn[0, 2], Kn[1, 2]
    out = []
    for n in range(len(means)):
        X = V[:3, :3] @ np.asarray(means[n], dtype=np.float64) + V[:3, 3]
        if X[2] <= near:
            out.append(None)
            continue
        R = np_quat_to_R(quats[n])
        S = np.diag(np.asarray(scales[n], dtype=np.float64))
        cov3 = V[:3, :3] @ R @ S @ S @ R.T @ V[:3, :3].T
        lx, ly = clamp * width / (2 * fx), clamp * height / (2 * fy)
        xz = min(max(X[0] / X[2], -lx), lx)
        yz = min(max(X[1] / X[2], -ly), ly)
        J = np.array([[fx / X[2], 0, -fx * xz / X[2]], [0, fy / X[2], -fy * yz / X[2]]])
        cov2 = J @ cov3 @ J.T
        det0 = np.linalg.det(cov2)
        if mip is not None:
            cov2 = cov2 + mip * np.eye(2)
            det1 = np.linalg.det(cov2)
            coef = math.sqrt(max(det0 / (det1 + 1e-6), 0.0) + 1e-6)
        else:
            det1, coef = det0, 1.0
        if det1 <= 0:
            out.append(None)
            continue
        lam = np.linalg.eigvalsh(cov2).max()
        mean2d = np.array([fx * X[0] / X[2] + cx, fy * X[1] / X[2] + cy])
        out.append((mean2d, np.linalg.inv(cov2), opacities[n] * coef, X[2], math.ceil(cutoff * math.sqrt(lam))))
    return out


def render(frags, gfoot, surfel_colours, surfel_eps, gauss_colours, width, height, background, num_layers=3,
           w=30.0):
    """Per-pixel DP-GES composite (METHOD.md §4) from fragments and Gaussian footprints.

    Returns a dict of numpy arrays: color_s (H,W,3), trans (H,W,K+1), ids, depths, depths_adj (H,W,K),
    d_cull, n_layers (H,W), color_g (H,W,3), weight_g (H,W), color (H,W,3).
    """
    Kl = num_layers
    H, W = height, width
    res = {
        "color_s": np.zeros((H, W, 3)),
        "trans": np.zeros((H, W, Kl + 1)),
        "ids": -np.ones((H, W, Kl), dtype=np.int64),
        "depths": np.full((H, W, Kl), np.inf),
        "depths_adj": np.full((H, W, Kl), np.inf),
        "d_cull": np.zeros((H, W)),
        "n_layers": np.zeros((H, W), dtype=np.int64),
        "color_g": np.zeros((H, W, 3)),
        "weight_g": np.zeros((H, W)),
        "color": np.zeros((H, W, 3)),
    }
    bg = np.asarray(background, dtype=np.float64)
    for j in range(H):
        for i in range(W):
            layers = sorted(frags[j][i], key=lambda f: (f[0], f[1]))[:Kl]
            T = [1.0]
            cs = np.zeros(3)
            dadj = []
            for k, (z, n, G) in enumerate(layers):
                a = min(1.0, w * G)
                cs += a * T[-1] * np.asarray(surfel_colours[n])
                T.append(T[-1] * (1 - a))
                res["ids"][j, i, k] = n
                res["depths"][j, i, k] = z
                dadj.append(max(z + surfel_eps[n], dadj[-1] if dadj else -np.inf))
            while len(T) < Kl + 1:
                T.append(T[-1])
            while len(dadj) < Kl:
                dadj.append(np.inf)
            cs += T[Kl] * bg
            kstar = next((k for k in range(1, Kl + 1) if T[k] == 0.0), Kl)
            dcull = dadj[kstar - 1]
            cg = np.zeros(3)
            wg = 0.0
            for n, fp in enumerate(gfoot):
                if fp is None:
                    continue
                m2, conic, op, dep, rad = fp
                dv = np.array([i + 0.5, j + 0.5]) - m2
                if abs(dv[0]) > rad or abs(dv[1]) > rad:
                    continue
                a = op * math.exp(-0.5 * dv @ conic @ dv)
                if a < MIN_A or not dep < dcull:
                    continue
                mlay = sum(1 for jj in range(Kl - 1) if dadj[jj] <= dep)
                cg += np.asarray(gauss_colours[n]) * a * T[mlay]
                wg += a * T[mlay]
            res["color_s"][j, i] = cs
            res["trans"][j, i] = T
            res["depths_adj"][j, i] = dadj
            res["d_cull"][j, i] = dcull
            res["n_layers"][j, i] = len(layers)
            res["color_g"][j, i] = cg
            res["weight_g"][j, i] = wg
            res["color"][j, i] = (cs + cg) / (1 + wg)
    return res
