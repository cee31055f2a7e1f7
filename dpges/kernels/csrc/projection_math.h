// Per-primitive projection maths, forward and backward: surfels (2DGS ray-splat transforms) and
// 3D Gaussians (EWA with the mip filter and opacity compensation).  Header-only (DPGES_HD) so that
// a CUDA launcher can reuse it; the CPU launcher is projection.cpp.
// Reference: dpges/kernels/projection.py (_project_surfels_reference,
// _project_gaussians_reference), METHOD.md §2.1, §2.2.
//
// Matrices are row-major 3x3 arrays, m[3 * row + col].  Every scalar constant of the reference
// that torch casts to the tensor dtype (near, cutoff, mip, 1e-6, the clamp limits, -1/cutoff^2)
// is cast to T here too, so the discrete decisions (front, det > 0, bounded, box hits, ceil) are
// taken on the same numbers.  The gradient masks follow torch 2.x: clamp(x, lo, hi) passes the
// gradient only where lo < x < hi (strict), clamp_min likewise.
//
// The functions are branch-free (selects, no early returns, no optional pointers) and forced
// inline: measured 25 % faster backward than with calls and branches (gcc does not vectorise the
// loops over primitives either way; a SoA layout would be needed for that).
#pragma once
#include <cmath>
#include <limits>

#include "dpges_common.h"

#if defined(__CUDACC__)
#define DPGES_PROJ_HD DPGES_HD
#else
#define DPGES_PROJ_HD inline __attribute__((always_inline))
#endif

namespace dpges {
namespace proj {

//: F.normalize's eps: q / max(|q|, 1e-12).
constexpr double kNormEps = 1e-12;
//: the 1e-6 guards of the opacity compensation coef = sqrt(max(det0 / (det1 + 1e-6), 0) + 1e-6).
constexpr double kCoefEps = 1e-6;

// World->camera rotation Rc / translation tc, intrinsics K (full 3x3: the surfel transmat uses
// every entry; the Gaussian path uses fx, fy, cx, cy only) and the camera centre -Rc^T tc.
template <typename T>
struct Camera {
    T R[9];
    T t[3];
    T K[9];
    T campos[3];
};

// Rotation of a raw quaternion q = (w, x, y, z): qn = q / n, n = max(|q|, eps) (F.normalize),
// R = the unit-quaternion formula of qn, e.g. R00 = 1 - 2 (y^2 + z^2).
template <typename T>
struct QuatRot {
    T qn[4];
    T n;
    bool clamped;  // |q| <= eps: n is the constant eps (torch's strict clamp_min mask)
    T R[9];
};

template <typename T>
DPGES_PROJ_HD void quat_rotmat(const T* q, QuatRot<T>& o) {
    const T nrm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    o.clamped = !(nrm > T(kNormEps));
    o.n = o.clamped ? T(kNormEps) : nrm;
    for (int i = 0; i < 4; ++i) o.qn[i] = q[i] / o.n;
    const T w = o.qn[0], x = o.qn[1], y = o.qn[2], z = o.qn[3];
    T* R = o.R;
    R[0] = T(1) - T(2) * (y * y + z * z);
    R[1] = T(2) * (x * y - w * z);
    R[2] = T(2) * (x * z + w * y);
    R[3] = T(2) * (x * y + w * z);
    R[4] = T(1) - T(2) * (x * x + z * z);
    R[5] = T(2) * (y * z - w * x);
    R[6] = T(2) * (x * z - w * y);
    R[7] = T(2) * (y * z + w * x);
    R[8] = T(1) - T(2) * (x * x + y * y);
}

// dq (raw quaternion) from dR: first dqn = sum_ij dR_ij dR_ij/dqn (the formula's partials), then
// through the normalisation, dq = (dqn - qn (qn . dqn)) / n  (the Jacobian (I - qn qn^T) / |q|);
// when n is clamped to eps it is a constant and dq = dqn / eps.
template <typename T>
DPGES_PROJ_HD void quat_rotmat_vjp(const QuatRot<T>& o, const T* dR, T* dq) {
    const T w = o.qn[0], x = o.qn[1], y = o.qn[2], z = o.qn[3];
    const T dw = T(2) * (-z * dR[1] + y * dR[2] + z * dR[3] - x * dR[5] - y * dR[6] + x * dR[7]);
    const T dx = T(2) * (y * dR[1] + z * dR[2] + y * dR[3] - T(2) * x * dR[4] - w * dR[5] + z * dR[6] + w * dR[7] -
                         T(2) * x * dR[8]);
    const T dy = T(2) * (-T(2) * y * dR[0] + x * dR[1] + w * dR[2] + x * dR[3] + z * dR[5] - w * dR[6] + z * dR[7] -
                         T(2) * y * dR[8]);
    const T dz = T(2) * (-T(2) * z * dR[0] - w * dR[1] + x * dR[2] + w * dR[3] - T(2) * z * dR[4] + y * dR[5] +
                         x * dR[6] + y * dR[7]);
    const T g[4] = {dw, dx, dy, dz};
    const T dot = o.clamped ? T(0) : w * dw + x * dx + y * dy + z * dz;
    for (int i = 0; i < 4; ++i) dq[i] = (g[i] - o.qn[i] * dot) / o.n;
}

// p_c = Rc p + tc.
template <typename T>
DPGES_PROJ_HD void to_camera(const Camera<T>& cam, const T* p, T* pc) {
    for (int i = 0; i < 3; ++i)
        pc[i] = cam.R[3 * i] * p[0] + cam.R[3 * i + 1] * p[1] + cam.R[3 * i + 2] * p[2] + cam.t[i];
}

// y = A^T x for a row-major 3x3 A.
template <typename T>
DPGES_PROJ_HD void mat_t_vec(const T* A, const T* x, T* y) {
    for (int k = 0; k < 3; ++k) y[k] = A[k] * x[0] + A[3 + k] * x[1] + A[6 + k] * x[2];
}

// The screen box means2d +- (rx, ry) overlaps the image rectangle [0, W] x [0, H].  NaN radii
// compare false (such primitives are already invalid).
template <typename T>
DPGES_PROJ_HD bool box_hits_image(T x, T y, T rx, T ry, T W, T H) {
    return (x + rx >= T(0)) && (x - rx <= W) && (y + ry >= T(0)) && (y - ry <= H);
}

// |v| <= max: false for inf and NaN (a plain compare, branch-free)
template <typename T>
DPGES_PROJ_HD bool finite(T v) {
    return std::fabs(v) <= std::numeric_limits<T>::max();
}

// ------------------------------------------------------------------------------------------
// surfels

template <typename T>
struct SurfelOut {
    T M[9];       // transmat, rows T_u, T_v, T_w
    T depth;      // view z of the centre
    T m2[2];      // projected centre
    T radii[2];   // screen-box half-extents
    T normal[3];  // camera-facing world normal
    bool valid;
    bool flip;    // the normal is -R[:,2]
};

// Forward of one surfel (p (3), raw q (4), scales s (2)):
//   t_u = Rc (R[:,0] s_u), t_v = Rc (R[:,1] s_v), p_c = Rc p + tc,  M = K [t_u | t_v | p_c];
//   depth = p_c.z; means2d = (M02, M12) / depth (depth > near, else / 1);
//   normal = R[:,2], negated when (p - campos) . R[:,2] > 0 (faces the camera).
// Box (no grad): dual conic C* = M diag(1, 1, qd2) M^T with qd2 = -1/cutoff^2; bounded iff
// C*_22 < 0, then the centre (xc, yc) = (C*_02, C*_12) / C*_22 and half-widths
// sqrt(xc^2 - C*_00 / C*_22) (resp. y); rx = |xc - m2x| + hx.  Unbounded: a box around means2d
// covering the image, rx = max(|m2x|, |W - m2x|) + 1.  valid = depth > near, all outputs and radii
// finite, box hits the image.  Invalid surfels get all-zero outputs.
template <typename T>
DPGES_PROJ_HD void surfel_forward(const Camera<T>& cam, const T* p, const T* q, const T* s, T W, T H, T near, T qd2,
                             SurfelOut<T>& o) {
    QuatRot<T> qr;
    quat_rotmat(q, qr);
    const T* R = qr.R;
    const T cu[3] = {R[0] * s[0], R[3] * s[0], R[6] * s[0]};
    const T cv[3] = {R[1] * s[1], R[4] * s[1], R[7] * s[1]};
    T cols[3][3];  // cols[j] = column j of [t_u | t_v | p_c], in camera space
    for (int i = 0; i < 3; ++i) {
        cols[0][i] = cam.R[3 * i] * cu[0] + cam.R[3 * i + 1] * cu[1] + cam.R[3 * i + 2] * cu[2];
        cols[1][i] = cam.R[3 * i] * cv[0] + cam.R[3 * i + 1] * cv[1] + cam.R[3 * i + 2] * cv[2];
    }
    to_camera(cam, p, cols[2]);
    T M[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            M[3 * i + j] = cam.K[3 * i] * cols[j][0] + cam.K[3 * i + 1] * cols[j][1] + cam.K[3 * i + 2] * cols[j][2];
    const T depth = cols[2][2];
    const bool front = depth > near;
    const T zs = front ? depth : T(1);
    const T m2x = M[2] / zs, m2y = M[5] / zs;

    const T facing = (p[0] - cam.campos[0]) * R[2] + (p[1] - cam.campos[1]) * R[5] + (p[2] - cam.campos[2]) * R[8];
    o.flip = facing > T(0);
    const T sg = o.flip ? T(-1) : T(1);
    const T nrm[3] = {sg * R[2], sg * R[5], sg * R[8]};

    // screen box from the dual conic (rows Tu, Tv, Tw of M; qd = (1, 1, qd2))
    const T *Tu = M, *Tv = M + 3, *Tw = M + 6;
    const T c22 = Tw[0] * Tw[0] + Tw[1] * Tw[1] + Tw[2] * Tw[2] * qd2;
    const T c02 = Tu[0] * Tw[0] + Tu[1] * Tw[1] + Tu[2] * Tw[2] * qd2;
    const T c12 = Tv[0] * Tw[0] + Tv[1] * Tw[1] + Tv[2] * Tw[2] * qd2;
    const T c00 = Tu[0] * Tu[0] + Tu[1] * Tu[1] + Tu[2] * Tu[2] * qd2;
    const T c11 = Tv[0] * Tv[0] + Tv[1] * Tv[1] + Tv[2] * Tv[2] * qd2;
    const bool bounded = c22 < T(0);
    const T c22s = bounded ? c22 : T(-1);
    const T xc = c02 / c22s, yc = c12 / c22s;
    const T hx2 = xc * xc - c00 / c22s, hy2 = yc * yc - c11 / c22s;
    // (v > 0 ? v : 0) keeps NaN out of the sqrt's argument only where torch's clamp would give 0;
    // a NaN argument stays NaN in both and the surfel becomes invalid.
    const T hx = std::sqrt(hx2 < T(0) ? T(0) : hx2), hy = std::sqrt(hy2 < T(0) ? T(0) : hy2);
    const T ax = std::fabs(m2x), bx = std::fabs(W - m2x), ay = std::fabs(m2y), by = std::fabs(H - m2y);
    const T rx = bounded ? std::fabs(xc - m2x) + hx : (ax > bx ? ax : bx) + T(1);
    const T ry = bounded ? std::fabs(yc - m2y) + hy : (ay > by ? ay : by) + T(1);
    bool fin = finite(m2x) && finite(m2y) && finite(rx) && finite(ry) && finite(nrm[0]) && finite(nrm[1]) &&
               finite(nrm[2]);
    for (int i = 0; i < 9; ++i) fin = fin && finite(M[i]);
    const bool valid = front && fin && box_hits_image(m2x, m2y, rx, ry, W, H);
    o.valid = valid;
    for (int i = 0; i < 9; ++i) o.M[i] = valid ? M[i] : T(0);
    o.depth = valid ? depth : T(0);
    o.m2[0] = valid ? m2x : T(0);
    o.m2[1] = valid ? m2y : T(0);
    o.radii[0] = valid ? rx : T(0);
    o.radii[1] = valid ? ry : T(0);
    for (int i = 0; i < 3; ++i) o.normal[i] = valid ? nrm[i] : T(0);
}

// Backward of one surfel, valid in the forward (depth > near; the launcher zeroes the results of
// invalid ones).  Upstream gradients gM (9), gdepth, gm2 (2), gn (3).  flip: the forward's
// normal flip.
//   means2d = (M02, M12) / z:  dM02 += g_x / z, dM12 += g_y / z, dz -= (g_x m2x + g_y m2y) / z;
//   d[t_u | t_v | p_c] = K^T dM;  dp = Rc^T dp_c (dp_c.z includes dz and gdepth);
//   a_u = Rc^T dt_u: dR[:,0] = a_u s_u, ds_u = a_u . R[:,0] (same for v);  dR[:,2] = +-gn;
//   dq from dR through the quaternion formula and its normalisation.
template <typename T>
DPGES_PROJ_HD void surfel_backward(const Camera<T>& cam, const T* p, const T* q, const T* s, bool flip, const T* gM,
                              T gdepth, const T* gm2, const T* gn, T* dp, T* dq, T* ds) {
    QuatRot<T> qr;
    quat_rotmat(q, qr);
    const T* R = qr.R;
    T pc[3];
    to_camera(cam, p, pc);
    const T z = pc[2];
    T dM[9];
    for (int i = 0; i < 9; ++i) dM[i] = gM[i];
    const T M02 = cam.K[0] * pc[0] + cam.K[1] * pc[1] + cam.K[2] * pc[2];
    const T M12 = cam.K[3] * pc[0] + cam.K[4] * pc[1] + cam.K[5] * pc[2];
    const T m2x = M02 / z, m2y = M12 / z;
    dM[2] += gm2[0] / z;
    dM[5] += gm2[1] / z;
    const T dz = gdepth - (gm2[0] * m2x + gm2[1] * m2y) / z;
    // dcols[j][k] = sum_i K_ik dM_ij
    T dcols[3][3];
    for (int j = 0; j < 3; ++j)
        for (int k = 0; k < 3; ++k)
            dcols[j][k] = cam.K[k] * dM[j] + cam.K[3 + k] * dM[3 + j] + cam.K[6 + k] * dM[6 + j];
    dcols[2][2] += dz;
    mat_t_vec(cam.R, dcols[2], dp);
    T au[3], av[3];
    mat_t_vec(cam.R, dcols[0], au);
    mat_t_vec(cam.R, dcols[1], av);
    const T sg = flip ? T(-1) : T(1);
    T dR[9];
    for (int i = 0; i < 3; ++i) {
        dR[3 * i] = au[i] * s[0];
        dR[3 * i + 1] = av[i] * s[1];
        dR[3 * i + 2] = sg * gn[i];
    }
    ds[0] = au[0] * R[0] + au[1] * R[3] + au[2] * R[6];
    ds[1] = av[0] * R[1] + av[1] * R[4] + av[2] * R[7];
    quat_rotmat_vjp(qr, dR, dq);
}

// ------------------------------------------------------------------------------------------
// Gaussians

// Options of the Gaussian projection, already cast to T as torch casts the Python scalars.
template <typename T>
struct GaussOpts {
    T W, H, near, cutoff, mip, lim_x, lim_y;
    bool has_mip;
};

template <typename T>
struct GaussOut {
    T m2[2];
    T conic[3];
    T opac;
    T depth;
    T radius;
    bool valid;
};

// Shared forward intermediates of one Gaussian (the backward recomputes them).
template <typename T>
struct GaussFwd {
    QuatRot<T> qr;
    T S[9];      // R diag(s)
    T Sig[9];    // S S^T
    T pc[3];     // camera-space centre
    T zs;        // depth if in front of near, else 1
    T ux, uy;    // x/z, y/z before the clamp
    T kx, ky;    // clamp(x/z, -lim_x, lim_x), clamp(y/z, -lim_y, lim_y)
    T tx, ty;    // kx z, ky z
    T Tm[6];     // J Rc (2x3, row-major)
    T A[6];      // Tm Sigma (2x3)
    T a0, b, c0; // Sigma2D before the filter
    T a, c;      // after the filter (a0 + mip, c0 + mip; = a0, c0 without)
    T det0, det1, coef;
    bool front;
};

// EWA forward up to the 2D covariance (the formulas of project_gaussians):
//   Sigma = R S S^T R^T;  J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]] with
//   tx = clamp(x/z, -lim_x, lim_x) z;  Sigma2D = (J Rc) Sigma (J Rc)^T = [[a0, b], [b, c0]];
//   det0 = a0 c0 - b^2;  mip: a = a0 + mip, c = c0 + mip, det1 = a c - b^2,
//   coef = sqrt(max(det0 / (det1 + 1e-6), 0) + 1e-6);  no mip: det1 = det0, coef = 1.
template <typename T>
DPGES_PROJ_HD void gaussian_core(const Camera<T>& cam, const GaussOpts<T>& op, const T* p, const T* q, const T* s,
                            GaussFwd<T>& f) {
    quat_rotmat(q, f.qr);
    const T* R = f.qr.R;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) f.S[3 * i + j] = R[3 * i + j] * s[j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            f.Sig[3 * i + j] =
                f.S[3 * i] * f.S[3 * j] + f.S[3 * i + 1] * f.S[3 * j + 1] + f.S[3 * i + 2] * f.S[3 * j + 2];
    to_camera(cam, p, f.pc);
    const T z = f.pc[2];
    f.front = z > op.near;
    const T zs = f.front ? z : T(1);
    f.zs = zs;
    f.ux = f.pc[0] / zs;
    f.uy = f.pc[1] / zs;
    // torch.clamp(u, lo, hi) = min(max(u, lo), hi)
    const T lx = f.ux < -op.lim_x ? -op.lim_x : f.ux;
    const T ly = f.uy < -op.lim_y ? -op.lim_y : f.uy;
    f.kx = lx > op.lim_x ? op.lim_x : lx;
    f.ky = ly > op.lim_y ? op.lim_y : ly;
    f.tx = f.kx * zs;
    f.ty = f.ky * zs;
    const T fx = cam.K[0], fy = cam.K[4];
    const T J00 = fx / zs, J02 = -fx * f.tx / (zs * zs);
    const T J11 = fy / zs, J12 = -fy * f.ty / (zs * zs);
    for (int k = 0; k < 3; ++k) {
        f.Tm[k] = J00 * cam.R[k] + J02 * cam.R[6 + k];
        f.Tm[3 + k] = J11 * cam.R[3 + k] + J12 * cam.R[6 + k];
    }
    for (int r = 0; r < 2; ++r)
        for (int k = 0; k < 3; ++k)
            f.A[3 * r + k] = f.Tm[3 * r] * f.Sig[k] + f.Tm[3 * r + 1] * f.Sig[3 + k] + f.Tm[3 * r + 2] * f.Sig[6 + k];
    f.a0 = f.A[0] * f.Tm[0] + f.A[1] * f.Tm[1] + f.A[2] * f.Tm[2];
    f.b = f.A[0] * f.Tm[3] + f.A[1] * f.Tm[4] + f.A[2] * f.Tm[5];
    f.c0 = f.A[3] * f.Tm[3] + f.A[4] * f.Tm[4] + f.A[5] * f.Tm[5];
    f.det0 = f.a0 * f.c0 - f.b * f.b;
    // (selects on the loop-invariant has_mip keep the body branch-free)
    f.a = op.has_mip ? f.a0 + op.mip : f.a0;
    f.c = op.has_mip ? f.c0 + op.mip : f.c0;
    const T det1 = f.a * f.c - f.b * f.b;
    f.det1 = op.has_mip ? det1 : f.det0;
    const T u = f.det0 / (f.det1 + T(kCoefEps));
    f.coef = op.has_mip ? std::sqrt((u < T(0) ? T(0) : u) + T(kCoefEps)) : T(1);
}

// Forward of one Gaussian: conic = (c, -b, a) / det1, means2d = (fx x / z + cx, fy y / z + cy),
// opacity = sigma coef, depth = z.  Radius (no grad): ceil(cutoff sqrt(lambda_max)) with
// lambda_max = mid + sqrt(max(mid^2 - det1, 0)), mid = (a + c) / 2.  valid = z > near, det1 > 0,
// outputs and radius finite, box hits the image; invalid Gaussians get all-zero outputs.
template <typename T>
DPGES_PROJ_HD void gaussian_forward(const Camera<T>& cam, const GaussOpts<T>& op, const T* p, const T* q, const T* s,
                               T sigma, GaussOut<T>& o) {
    GaussFwd<T> f;
    gaussian_core(cam, op, p, q, s, f);
    const bool det_ok = f.det1 > T(0);
    const T dets = det_ok ? f.det1 : T(1);
    const T con[3] = {f.c / dets, -f.b / dets, f.a / dets};
    const T fx = cam.K[0], fy = cam.K[4], cx = cam.K[2], cy = cam.K[5];
    const T m2x = fx * f.pc[0] / f.zs + cx, m2y = fy * f.pc[1] / f.zs + cy;
    const T opac = sigma * f.coef;
    const T mid = T(0.5) * (f.a + f.c);
    const T disc = mid * mid - f.det1;
    const T lam = mid + std::sqrt(disc < T(0) ? T(0) : disc);
    const T r = std::ceil(op.cutoff * std::sqrt(lam < T(0) ? T(0) : lam));
    const bool fin = finite(con[0]) && finite(con[1]) && finite(con[2]) && finite(m2x) && finite(m2y) &&
                     finite(opac) && finite(r);
    bool valid = f.front && det_ok && fin;
    valid = valid && box_hits_image(m2x, m2y, r, r, op.W, op.H);
    o.valid = valid;
    o.m2[0] = valid ? m2x : T(0);
    o.m2[1] = valid ? m2y : T(0);
    for (int i = 0; i < 3; ++i) o.conic[i] = valid ? con[i] : T(0);
    o.opac = valid ? opac : T(0);
    o.depth = valid ? f.pc[2] : T(0);
    o.radius = valid ? r : T(0);
}

// Backward of one Gaussian, valid in the forward (z > near, det1 > 0; the launcher zeroes the
// results of invalid ones).  Upstream gm2 (2), gcon (3), gop, gdep.  Outputs dp (3), dq (4),
// ds (3), dsigma.
//   opacity: dsigma = g_o coef, dcoef = g_o sigma;
//   conic (c, -b, a) / det1: da += g2 / det1, db -= g1 / det1, dc += g0 / det1,
//     ddet1 -= (g . conic) / det1;
//   det1 = a c - b^2: da += ddet1 c, dc += ddet1 a, db -= 2 b ddet1 (a = a0 + mip, c = c0 + mip);
//   coef (mip): u = det0 / (det1 + 1e-6), du = dcoef / (2 coef) where u > 0, and du/d(a0, b, c0)
//     in closed form (see the body: the plain chain rule cancels for large Gaussians);
//   Sigma2D = Tm Sigma Tm^T with G = [[da, db], [0, dc]] (only b = Sigma2D_01 is used):
//     dTm = (G + G^T) Tm Sigma,  dSigma = Tm^T G Tm  ->  dS = (dSigma + dSigma^T) S;
//   S = R diag(s): dR_ij = dS_ij s_j, ds_j = sum_i dS_ij R_ij;
//   Tm = J Rc: dJ = dTm Rc^T, then J's entries -> (z, tx, ty), the clamp (strict mask) -> x/z, and
//   x/z, means2d, depth -> p_c;  dp = Rc^T dp_c.
template <typename T>
DPGES_PROJ_HD void gaussian_backward(const Camera<T>& cam, const GaussOpts<T>& op, const T* p, const T* q, const T* s,
                                T sigma, const T* gm2, const T* gcon, T gop, T gdep, T* dp, T* dq, T* ds,
                                T& dsigma) {
    GaussFwd<T> f;
    gaussian_core(cam, op, p, q, s, f);
    const T fx = cam.K[0], fy = cam.K[4];
    const T zs = f.zs;
    dsigma = gop * f.coef;
    const T dcoef = gop * sigma;
    // conic (c, -b, a) / det1; ddet1 written with the conic itself, (g . conic) / det1, not
    // g . (c, -b, a) / det1^2: det1^2 underflows in float32 for sub-pixel Gaussians without the
    // filter (det1 ~ 1e-24 px^4)
    const T d = f.det1;
    const T k0 = f.c / d, k1 = -f.b / d, k2 = f.a / d;
    const T da = gcon[2] / d, dc = gcon[0] / d;
    T db = -gcon[1] / d;
    const T ddet1 = -(gcon[0] * k0 + gcon[1] * k1 + gcon[2] * k2) / d;
    // det1 = a c - b^2 (a = a0 + mip, c = c0 + mip with the filter, else a0, c0: the same formula)
    T da0 = da + ddet1 * f.c;
    T dc0 = dc + ddet1 * f.a;
    db -= T(2) * f.b * ddet1;
    // coef path (filter only): u = det0 / (det1 + e), in closed form because the direct chain rule
    // (c0 den - det0 c) / den^2 cancels for large Gaussians (u ~ 1 - 1e-7 at 1e3 px: ~1e-2
    // relative error in float32):
    //   du/da0 = (m (c0^2 + b^2 + m c0) + e c0) / den^2,  du/dc0 likewise with a0,
    //   du/db = -2 b (m (a0 + c0) + m^2 + e) / den^2,  den = det1 + e, m = mip, e = 1e-6.
    const T e = T(kCoefEps), m = op.mip;
    const T den = f.det1 + e;
    const T u = f.det0 / den;
    const T k = (op.has_mip && u > T(0)) ? dcoef * T(0.5) / f.coef / den / den : T(0);
    const T bb = f.b * f.b;
    da0 += k * (m * (f.c0 * f.c0 + bb + m * f.c0) + e * f.c0);
    dc0 += k * (m * (f.a0 * f.a0 + bb + m * f.a0) + e * f.a0);
    db -= T(2) * f.b * k * (m * (f.a0 + f.c0) + m * m + e);
    // Gs = G + G^T = [[2 da0, db], [db, 2 dc0]]
    const T g00 = T(2) * da0, g11 = T(2) * dc0;
    T dTm[6];
    for (int k = 0; k < 3; ++k) {
        dTm[k] = g00 * f.A[k] + db * f.A[3 + k];
        dTm[3 + k] = db * f.A[k] + g11 * f.A[3 + k];
    }
    // Hs = Tm^T Gs Tm (symmetric) = dSigma + dSigma^T;  dS = Hs S
    T Hs[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            Hs[3 * i + j] = g00 * f.Tm[i] * f.Tm[j] + db * (f.Tm[i] * f.Tm[3 + j] + f.Tm[3 + i] * f.Tm[j]) +
                            g11 * f.Tm[3 + i] * f.Tm[3 + j];
    const T* R = f.qr.R;
    T dR[9];
    for (int j = 0; j < 3; ++j) ds[j] = T(0);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            const T dS = Hs[3 * i] * f.S[j] + Hs[3 * i + 1] * f.S[3 + j] + Hs[3 * i + 2] * f.S[6 + j];
            dR[3 * i + j] = dS * s[j];
            ds[j] += dS * R[3 * i + j];
        }
    quat_rotmat_vjp(f.qr, dR, dq);
    // dJ = dTm Rc^T (J01 = J10 = 0 are constants)
    const T dJ00 = dTm[0] * cam.R[0] + dTm[1] * cam.R[1] + dTm[2] * cam.R[2];
    const T dJ02 = dTm[0] * cam.R[6] + dTm[1] * cam.R[7] + dTm[2] * cam.R[8];
    const T dJ11 = dTm[3] * cam.R[3] + dTm[4] * cam.R[4] + dTm[5] * cam.R[5];
    const T dJ12 = dTm[3] * cam.R[6] + dTm[4] * cam.R[7] + dTm[5] * cam.R[8];
    // Partials of J through J itself (dJ00/dz = -J00 / z, dJ02/dz = -2 J02 / z at fixed tx,
    // dJ02/dtx = -J00 / z): no z^2, z^3, which overflow float32 for far primitives.
    const T J00 = fx / zs, J11 = fy / zs;
    const T J02 = -fx * f.tx / (zs * zs), J12 = -fy * f.ty / (zs * zs);
    T dzs = -(dJ00 * J00 + dJ11 * J11) / zs - T(2) * (dJ02 * J02 + dJ12 * J12) / zs;
    const T dtx = -dJ02 * J00 / zs, dty = -dJ12 * J11 / zs;
    // means2d = f p_c / z + c
    T dpc[3] = {gm2[0] * J00, gm2[1] * J11, gdep};
    dzs -= (gm2[0] * (fx * f.pc[0] / zs) + gm2[1] * (fy * f.pc[1] / zs)) / zs;
    // t = clamp(u) z:  dz += dt clamp(u);  du = dt z inside the clamp (strict);  u = p_c / z
    dzs += dtx * f.kx + dty * f.ky;
    const T dux = (f.ux > -op.lim_x && f.ux < op.lim_x) ? dtx * zs : T(0);
    const T duy = (f.uy > -op.lim_y && f.uy < op.lim_y) ? dty * zs : T(0);
    dpc[0] += dux / zs;
    dpc[1] += duy / zs;
    dzs -= (dux * f.ux + duy * f.uy) / zs;
    dpc[2] += dzs;
    mat_t_vec(cam.R, dpc, dp);
}

}  // namespace proj
}  // namespace dpges
