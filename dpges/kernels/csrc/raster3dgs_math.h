// Per-(pixel, Gaussian) maths of the sorted 3DGS rasterizer (stage B, METHOD.md §8.2).
//
// Header-only and device-agnostic (DPGES_HD) so that a CUDA launcher can reuse it; the CPU
// launcher is raster3dgs.cpp. Every function works on scalars so that the launcher's pixel
// loops stay vectorisable (masks are expressed as selects, not branches).
//
// Model, per pixel centre x = (i + 0.5, j + 0.5) and Gaussian g (d = x - mean2d_g):
//   power = -0.5 (a dx^2 + 2 b dx dy + c dy^2)                    conic (a, b, c)
//   alpha = min(0.99, o exp(power))
//   g contributes iff |dx| <= r and |dy| <= r (square box), power <= 0 and alpha >= 1/255,
//   and the pixel has not terminated. Front to back in (depth, index) order with T_1 = 1:
//   T_next = T (1 - alpha); if T_next < 1e-4 the pixel terminates before blending g;
//   otherwise w = alpha T is g's weight and T <- T_next.
#pragma once
#include <cmath>

#include "dpges_common.h"

namespace dpges {
namespace r3 {

constexpr double kMaxAlpha = 0.99;   // 3DGS alpha clamp
constexpr double kMinTrans = 1e-4;   // 3DGS early termination threshold on T_next
constexpr int kTile = 16;            // tile side in pixels (binning only; results do not depend on it)
constexpr int kGrad = 10;            // per-pair gradient slots: mx, my, a, b, c, o, r, g, b, depth

template <typename T>
DPGES_HD T conic_power(T a, T b, T c, T dx, T dy) {
  return T(-0.5) * (a * dx * dx + T(2) * b * dx * dy + c * dy * dy);
}

// alpha before the 0.99 clamp is v = o G with G = exp(power); the clamp blocks the gradient
// (torch.clamp semantics: gradient passes where v <= 0.99).
template <typename T>
DPGES_HD T clamp_alpha(T v) {
  return v > T(kMaxAlpha) ? T(kMaxAlpha) : v;
}

template <typename T>
DPGES_HD bool in_box(T dx, T dy, T r) {
  return std::fabs(dx) <= r && std::fabs(dy) <= r;
}

// Whether g may blend at this pixel (before the early-termination test), from the unclamped
// v = o exp(power): min(0.99, v) >= 1/255 iff v >= 1/255 because 1/255 < 0.99. Testing v (not
// the clamped alpha) is the same decision and lets gcc vectorise the pixel loops.
template <typename T>
DPGES_HD bool contributes(bool inbox, T power, T v) {
  return inbox & (power <= T(0)) & (v >= T(kMinAlpha));
}

// dL/dalpha_k for a blended pair, from the back-to-front state of its pixel.
//   T_k: transmittance before k;  gdot = dL/dC . c_k + dL/dD d_k;
//   S = dL/dT_final T_final + sum_{j>k} w_j gdot_j (suffix over later contributors).
// Derivation: w_k = alpha_k T_k gives T_k gdot; every later w_j and T_final carry a factor
// (1 - alpha_k), giving -S / (1 - alpha_k).
template <typename T>
DPGES_HD T dL_dalpha(T T_k, T gdot, T S, T alpha) {
  return T_k * gdot - S / (T(1) - alpha);
}

// Chain rule from dL/dpower to the mean (d = x - mean) and to the conic entries.
template <typename T>
DPGES_HD void power_backward(T a, T b, T c, T dx, T dy, T g_power, T& g_mx, T& g_my, T& g_a, T& g_b,
                             T& g_c) {
  g_mx = g_power * (a * dx + b * dy);
  g_my = g_power * (b * dx + c * dy);
  g_a = g_power * (T(-0.5) * dx * dx);
  g_b = g_power * (-dx * dy);
  g_c = g_power * (T(-0.5) * dy * dy);
}

}  // namespace r3
}  // namespace dpges
