// Per-(Gaussian, pixel) maths of the transmittance-modulated sort-free splat (METHOD.md §4.3,
// §5.1 G3, §5.2 G3').
//
// Header-only and launcher-agnostic (DPGES_HD) so a CUDA launcher can reuse it.
//
// Gaussian i contributes at pixel centre x iff valid_i, |x - mean2d_i|_inf <= radius_i,
// alpha = opacity_i exp(power) >= 1/255 with power = -0.5 (a dx^2 + 2 b dx dy + c dy^2),
// d = x - mean2d, and depth_i < d_cull(x).  Its transmittance is t_s = T_m with
// m = #{j in 1..K-1 : D~_j(x) <= depth_i}.  C_G += c alpha t_s, W_G += alpha t_s.
#pragma once
#include <cmath>
#include <cstdint>

#include "dpges_common.h"
#include "vector_math.h"  // exp_fast

namespace dpges {

/// Gaussian power at offset (dx, dy) = pixel - mean for conic (a, b, c).
template <typename T>
DPGES_HD T gauss_power(T a, T b, T c, T dx, T dy) {
    return T(-0.5) * (a * dx * dx + T(2) * b * dx * dy + c * dy * dy);
}

/// Layer index m in 0..K-1 of a Gaussian at depth d, given D~_1, D~_2, D~_3 with +inf in the
/// unused slots j >= K (K <= 4 layers; unused slots are never counted).  A fixed-length sum of
/// comparisons, so it vectorises and does not assume that D~ is monotone.
template <typename T>
DPGES_HD int layer_index(T d1, T d2, T d3, T d) {
    return (d1 <= d ? 1 : 0) + (d2 <= d ? 1 : 0) + (d3 <= d ? 1 : 0);
}

/// Gradient of one contribution (not accumulated, so a SIMD loop can mask it).  Given the
/// upstream per-pixel gradients gc = dL/dC_G (3) and gw = dL/dW_G, the transmittance t and the
/// forward quantities G = exp(power), alpha = opacity G:
///   dL/dalpha = t (c . gc + gw);  dL/dopacity = dL/dalpha G;  dL/dpower = dL/dalpha alpha;
///   dL/d(a, b, c) = dL/dpower (-dx^2/2, -dx dy, -dy^2/2);
///   dL/dmean = -dL/dd = dL/dpower (a dx + b dy, b dx + c dy);  dL/dc = alpha t gc;
///   dT = alpha (c . gc + gw), the contribution to dL/dt_s (dL/dT_m of the pixel).
/// Outputs go to references (not a returned struct) so that the call vectorises inside a
/// SIMD lane loop.
template <typename T>
DPGES_HD void splat_pair_grad(T a, T b, T c, T dx, T dy, T G, T alpha, T t, T col0, T col1, T col2, T gc0, T gc1,
                              T gc2, T gw, T& g_mx, T& g_my, T& g_a, T& g_b, T& g_c, T& g_op, T& g_c0, T& g_c1,
                              T& g_c2, T& g_t) {
    const T cg = col0 * gc0 + col1 * gc1 + col2 * gc2 + gw;
    const T dalpha = t * cg;
    const T dpow = dalpha * alpha;
    g_op = dalpha * G;
    g_a = T(-0.5) * dpow * dx * dx;
    g_b = -dpow * dx * dy;
    g_c = T(-0.5) * dpow * dy * dy;
    g_mx = dpow * (a * dx + b * dy);
    g_my = dpow * (b * dx + c * dy);
    const T at = alpha * t;
    g_c0 = at * gc0;
    g_c1 = at * gc1;
    g_c2 = at * gc2;
    g_t = alpha * cg;
}

}  // namespace dpges
