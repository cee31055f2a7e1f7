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
#include <cstring>

#include "dpges_common.h"

namespace dpges {

/// exp(x), inline, so that SIMD lane loops need no library call (a vector-libm call spills
/// every live register; this halved the splat backward here).  x = n ln2 + r with
/// n = round(x / ln2), |r| <= ln2/2, ln2 split Cody-Waite style (n ln2_hi is exact); exp(r) by
/// its Taylor series (degree 7 for float: remainder r^8/8! < 6e-9; degree 13 for double:
/// r^14/14! < 5e-18, both below half an ulp); times 2^n built in the exponent bits.  x is
/// clamped to [-87, 88] (float) / [-708, 709] (double): no overflow; below the clamp the exact
/// result is denormal or 0, and every caller compares it with 1/255 anyway.  Max error measured
/// against std::exp: see tests/test_kernels_cpp.py::test_exp_fast_accuracy.
DPGES_HD float exp_fast(float x) {
    x = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
    const float n = std::nearbyint(x * 1.44269504088896341f);
    const float r = (x - n * 0.693359375f) + n * 2.12194440054690583e-4f;  // ln2 = hi - lo
    float p = 1.0f / 5040.0f;
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const int32_t bits = (int32_t(n) + 127) << 23;
    float s;
    std::memcpy(&s, &bits, sizeof s);
    return p * s;
}

DPGES_HD double exp_fast(double x) {
    x = x < -708.0 ? -708.0 : (x > 709.0 ? 709.0 : x);
    const double n = std::nearbyint(x * 1.4426950408889634074);
    const double r = (x - n * 6.93147180369123816490e-01) - n * 1.90821492927058770002e-10;
    double p = 1.0 / 6227020800.0;  // 1/13!
    p = p * r + 1.0 / 479001600.0;
    p = p * r + 1.0 / 39916800.0;
    p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0;
    p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    const int64_t bits = (int64_t(n) + 1023) << 52;
    double s;
    std::memcpy(&s, &bits, sizeof s);
    return p * s;
}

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
