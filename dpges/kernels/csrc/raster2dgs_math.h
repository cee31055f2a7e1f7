// Per-(pixel, surfel) maths of the sorted 2DGS rasterizer (stage A, METHOD.md §8.1).
//
// Header-only and launcher-agnostic (DPGES_HD): the CPU/OpenMP launcher raster2dgs.cpp and a
// future CUDA launcher call the same functions.  Every function is branch-free (selects, not
// branches), so the CPU launcher can run it across the 16 pixels of a tile row with `omp simd`;
// results of skipped lanes are discarded by selects, never multiplied by a 0/1 mask (they may
// be inf/NaN).
//
// Model, at the pixel centre (x, y) = (i + 0.5, j + 0.5) for primitive g with transmat M
// (rows T_u = M[0..2], T_v = M[3..5], T_w = M[6..8]), projected centre m and opacity o:
//   k = x T_w - T_u, l = y T_w - T_v, p = k x l; no fragment if p2 == 0;
//   (u, v) = (p0 / p2, p1 / p2);  rho3 = u^2 + v^2;  rho2 = 2 |(x, y) - m|^2  (low-pass, 2DGS)
//   rho = min(rho3, rho2);  G = exp(-rho / 2) (exp_fast, vector_math.h);  alpha = min(0.99, o G)
//   z = u T_w0 + v T_w1 + T_w2 if rho3 <= rho2 else T_w2 (the centre depth)
//   the fragment exists iff z >= near and alpha >= 1/255 (and the pixel is inside g's box).
// Front to back in (centre depth, index) order from T = 1: T_next = T (1 - alpha); if
// T_next < 1e-4 the pixel stops and g is not blended; otherwise w = alpha T and T <- T_next.
#pragma once
#include <cmath>
#include <cstdint>

#include "dpges_common.h"
#include "vector_math.h"  // exp_fast

namespace dpges {
namespace r2 {

constexpr double kMaxAlpha = 0.99;   // 2DGS alpha clamp
constexpr double kMinTrans = 1e-4;   // 2DGS early termination threshold on T_next
constexpr double kMedianT = 0.5;     // median depth: last fragment blended while T > 0.5
constexpr int kTile = 16;            // tile side in pixels (binning only; results do not depend on it)
// Per-pair gradient slots: M (9), colour (3), opacity, mean2d (2), normal (3).
constexpr int kGrad = 18;
constexpr int kGM = 0, kGC = 9, kGO = 12, kGMean = 13, kGN = 15;

template <typename T>
struct Fragment {
  T k0, k1, k2, l0, l1, l2;  // plane vectors k, l
  T p2;                      // third component of k x l
  T u, v;                    // ray-splat intersection (local units)
  T dx, dy;                  // pixel centre - mean2d
  T G, oG, alpha, z;         // kernel value, unclamped / clamped alpha, depth used
  bool use3d;                // rho3 <= rho2 (ray-splat branch) vs low-pass branch
};

/// Evaluate primitive (M, m, o) at the pixel centre (x, y).  Returns true iff it yields a
/// fragment (p2 != 0, z >= near, alpha >= 1/255); f is filled in every case.
template <typename T>
DPGES_HD bool eval_fragment(const T* M, T mx, T my, T opac, T x, T y, T near_z, Fragment<T>& f) {
  f.k0 = x * M[6] - M[0];
  f.k1 = x * M[7] - M[1];
  f.k2 = x * M[8] - M[2];
  f.l0 = y * M[6] - M[3];
  f.l1 = y * M[7] - M[4];
  f.l2 = y * M[8] - M[5];
  const T p0 = f.k1 * f.l2 - f.k2 * f.l1;
  const T p1 = f.k2 * f.l0 - f.k0 * f.l2;
  f.p2 = f.k0 * f.l1 - f.k1 * f.l0;
  const bool nonzero = f.p2 != T(0);
  const T inv = T(1) / (nonzero ? f.p2 : T(1));  // keeps skipped lanes finite
  f.u = p0 * inv;
  f.v = p1 * inv;
  const T rho3 = f.u * f.u + f.v * f.v;
  f.dx = x - mx;
  f.dy = y - my;
  const T rho2 = T(2) * (f.dx * f.dx + f.dy * f.dy);
  f.use3d = rho3 <= rho2;
  const T rho = f.use3d ? rho3 : rho2;
  f.z = f.use3d ? (f.u * M[6] + f.v * M[7] + M[8]) : M[8];
  f.G = exp_fast(T(-0.5) * rho);  // inline: a vector-libm call spills the lane loop's registers
  f.oG = opac * f.G;
  f.alpha = f.oG > T(kMaxAlpha) ? T(kMaxAlpha) : f.oG;
  // NaN-safe: a NaN makes the comparisons false and the fragment is dropped.  oG >= 1/255 is
  // alpha >= 1/255 (1/255 < 0.99) in a form gcc can vectorise.
  return nonzero & (f.z >= near_z) & (f.oG >= T(kMinAlpha));
}

/// 2DGS normalised depth for the distortion loss: m = far/(far-near) (1 - near/z), and dm/dz.
template <typename T>
DPGES_HD T norm_depth(T z, T near_z, T far_z) {
  return far_z / (far_z - near_z) * (T(1) - near_z / z);
}
template <typename T>
DPGES_HD T norm_depth_dz(T z, T near_z, T far_z) {
  return far_z / (far_z - near_z) * near_z / (z * z);
}

/// Forward state of one pixel (the launcher may keep the fields in separate arrays).
template <typename T>
struct PixelFwd {
  T trans;          // T before the next fragment (1 at the start)
  T c0, c1, c2;     // sum w c
  T n0, n1, n2;     // sum w n
  T dsum;           // sum w z
  T m1, m2;         // sum w m, sum w m^2 (distortion running sums)
  T dist;           // sum_i w_i sum_{j<i} w_j (m_i - m_j)^2
  T median;         // depth of the median fragment (0 if none)
  T done;           // 1 once the pixel terminated early
  int32_t last;     // list position of the last blended fragment (-1 if none)
  int32_t med_pos;  // list position of the median fragment (-1 if none)
  int32_t count;    // number of blended fragments
};

/// One fragment (list position pos; ok = it exists here and the pixel has not terminated)
/// into the pixel state.  Returns the weight w = alpha T, 0 if not blended.
template <typename T>
DPGES_HD T fwd_blend(bool ok, T alpha, T z, const T* col, const T* nrm, int32_t pos, T near_z, T far_z,
                     PixelFwd<T>& s) {
  const T t = s.trans;
  const T tn = t * (T(1) - alpha);
  const bool term = ok & (tn < T(kMinTrans));
  const bool blend = ok & !term;
  const T w = blend ? alpha * t : T(0);
  const T zs = blend ? z : T(1);
  const T m = norm_depth(zs, near_z, far_z);
  // sum_{j<i} w_j (m_i - m_j)^2 = m_i^2 A + M2 - 2 m_i M1 with A = 1 - T = sum_{j<i} w_j.
  s.dist += w * (m * m * (T(1) - t) + s.m2 - T(2) * m * s.m1);
  s.m1 += w * m;
  s.m2 += w * m * m;
  s.dsum += w * zs;
  const bool med = blend & (t > T(kMedianT));
  s.median = med ? zs : s.median;
  s.med_pos = med ? pos : s.med_pos;
  s.c0 += w * col[0];
  s.c1 += w * col[1];
  s.c2 += w * col[2];
  s.n0 += w * nrm[0];
  s.n1 += w * nrm[1];
  s.n2 += w * nrm[2];
  s.trans = blend ? tn : t;
  s.last = blend ? pos : s.last;
  s.count += blend ? 1 : 0;
  s.done = term ? T(1) : s.done;
  return w;
}

/// Upstream gradients and saved totals of one pixel for the backward pass.
template <typename T>
struct PixelBwdIn {
  T gc0, gc1, gc2;  // dL/dcolor
  T gn0, gn1, gn2;  // dL/dnormal
  T galpha;         // dL/dalpha (alpha = 1 - T_final = sum w)
  T gdsum;          // dL/d(sum w z)
  T gmed;           // dL/d(median depth)
  T gdist;          // dL/d(distortion)
  T a_tot, m1, m2;  // totals sum w, sum w m, sum w m^2
};

/// Gradient contributions of one fragment (zero where it was not blended).
template <typename T>
struct FragGrad {
  T g[kGrad];
};

/// Backward of one fragment, walking back to front (ok = this fragment was blended here).
/// trans is T after the fragment on entry and T before it on exit; R is the normalised suffix
///   R_i = sum_{j>i} alpha_j prod_{i<k<j}(1 - alpha_k) g_j + prod_{k>i}(1 - alpha_k) gT,
/// with g_j = dL/dw_j and gT = dL/dT_final, so that dL/dalpha_i = T_i (g_i - R_i)
/// (w_i = alpha_i T_i; every later weight and T_final carry the factor 1 - alpha_i).
/// The distortion D = 1/2 sum_{i,j} w_i w_j (m_i - m_j)^2 gives dD/dw_i = m_i^2 A - 2 m_i M1 + M2
/// and dD/dm_i = 2 w_i (m_i A - M1) with the pixel totals A, M1, M2.
template <typename T>
DPGES_HD void bwd_fragment(bool ok, const Fragment<T>& f, const T* M, T x, T y, T opac, const T* col, const T* nrm,
                           bool is_median, const PixelBwdIn<T>& g, T near_z, T far_z, T& trans, T& R,
                           FragGrad<T>& out) {
  const T one_m = T(1) - f.alpha;  // >= 0.01
  const T t_i = trans / one_m;
  const T w = f.alpha * t_i;
  const T zs = ok ? f.z : T(1);
  const T m = norm_depth(zs, near_z, far_z);
  const T gw = col[0] * g.gc0 + col[1] * g.gc1 + col[2] * g.gc2 + nrm[0] * g.gn0 + nrm[1] * g.gn1 + nrm[2] * g.gn2 +
               g.galpha + zs * g.gdsum + g.gdist * (m * m * g.a_tot - T(2) * m * g.m1 + g.m2);
  const T galpha = t_i * (gw - R);
  R = ok ? f.alpha * gw + one_m * R : R;
  trans = ok ? t_i : trans;

  // dL/dz: expected-depth sum, distortion, median.
  const T gz = w * g.gdsum + T(2) * w * (m * g.a_tot - g.m1) * g.gdist * norm_depth_dz(zs, near_z, far_z) +
               (is_median ? g.gmed : T(0));
  // alpha = min(0.99, o G): the clamp blocks the gradient (torch.clamp: passes where oG <= 0.99).
  const bool pass = ok & (f.oG <= T(kMaxAlpha));
  const T gG = pass ? opac * galpha : T(0);

  // Ray-splat branch: G = exp(-(u^2+v^2)/2), z = u T_w0 + v T_w1 + T_w2, p = k x l.
  const T gu = -gG * f.G * f.u + gz * M[6];
  const T gv = -gG * f.G * f.v + gz * M[7];
  const T inv = T(1) / (f.p2 != T(0) ? f.p2 : T(1));
  const T gp0 = gu * inv;
  const T gp1 = gv * inv;
  const T gp2 = -(gu * f.u + gv * f.v) * inv;
  // dL/dk = l x gp, dL/dl = gp x k.
  const T gk0 = f.l1 * gp2 - f.l2 * gp1;
  const T gk1 = f.l2 * gp0 - f.l0 * gp2;
  const T gk2 = f.l0 * gp1 - f.l1 * gp0;
  const T gl0 = gp1 * f.k2 - gp2 * f.k1;
  const T gl1 = gp2 * f.k0 - gp0 * f.k2;
  const T gl2 = gp0 * f.k1 - gp1 * f.k0;
  const bool b3 = ok & f.use3d;
  const bool b2 = ok & !f.use3d;
  out.g[kGM + 0] = b3 ? -gk0 : T(0);
  out.g[kGM + 1] = b3 ? -gk1 : T(0);
  out.g[kGM + 2] = b3 ? -gk2 : T(0);
  out.g[kGM + 3] = b3 ? -gl0 : T(0);
  out.g[kGM + 4] = b3 ? -gl1 : T(0);
  out.g[kGM + 5] = b3 ? -gl2 : T(0);
  out.g[kGM + 6] = b3 ? x * gk0 + y * gl0 + gz * f.u : T(0);
  out.g[kGM + 7] = b3 ? x * gk1 + y * gl1 + gz * f.v : T(0);
  // Low-pass branch: G = exp(-|d|^2), d = x - m, so dG/dm = 2 G d; z = T_w2.
  out.g[kGM + 8] = b3 ? x * gk2 + y * gl2 + gz : (b2 ? gz : T(0));
  out.g[kGMean + 0] = b2 ? T(2) * f.G * gG * f.dx : T(0);
  out.g[kGMean + 1] = b2 ? T(2) * f.G * gG * f.dy : T(0);

  out.g[kGO] = pass ? f.G * galpha : T(0);
  out.g[kGC + 0] = ok ? w * g.gc0 : T(0);
  out.g[kGC + 1] = ok ? w * g.gc1 : T(0);
  out.g[kGC + 2] = ok ? w * g.gc2 : T(0);
  out.g[kGN + 0] = ok ? w * g.gn0 : T(0);
  out.g[kGN + 1] = ok ? w * g.gn1 : T(0);
  out.g[kGN + 2] = ok ? w * g.gn2 : T(0);
}

}  // namespace r2
}  // namespace dpges
