// Per-primitive view-dependent colour: real SH (3DGS basis) and spherical beta (DBS), forward and
// backward.  Header-only (DPGES_HD) so that a CUDA launcher can reuse it; the CPU launcher is
// colour.cpp.  Reference: dpges/kernels/colour.py (eval_sh, sh_colour, sb_colour), METHOD.md §2.3.
#pragma once
#include "dpges_common.h"
#include "vector_math.h"

namespace dpges {
namespace colour {

constexpr double C0 = 0.28209479177387814;
constexpr double C1 = 0.4886025119029199;
constexpr double C2[5] = {1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
                          0.5462742152960396};
constexpr double C3[7] = {-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
                          -0.4570457994644658, 1.445305721320277,  -0.5900435899266435};
//: softplus sharpness of the lobe colour: 10 ln 2 (raw 0 -> 0.1)
constexpr double kSBBeta = 6.931471805599453;
//: torch.nn.functional.softplus's linear threshold (beta x > 20 -> x)
constexpr double kSoftplusThreshold = 20.0;

// Y[i], i < (deg+1)^2, of unit direction (x, y, z).
template <typename T>
DPGES_HD void sh_basis(int deg, T x, T y, T z, T* Y) {
    Y[0] = T(C0);
    if (deg < 1) return;
    Y[1] = -T(C1) * y;
    Y[2] = T(C1) * z;
    Y[3] = -T(C1) * x;
    if (deg < 2) return;
    const T xx = x * x, yy = y * y, zz = z * z;
    Y[4] = T(C2[0]) * x * y;
    Y[5] = T(C2[1]) * y * z;
    Y[6] = T(C2[2]) * (T(2) * zz - xx - yy);
    Y[7] = T(C2[3]) * x * z;
    Y[8] = T(C2[4]) * (xx - yy);
    if (deg < 3) return;
    Y[9] = T(C3[0]) * y * (T(3) * xx - yy);
    Y[10] = T(C3[1]) * x * y * z;
    Y[11] = T(C3[2]) * y * (T(4) * zz - xx - yy);
    Y[12] = T(C3[3]) * z * (T(2) * zz - T(3) * xx - T(3) * yy);
    Y[13] = T(C3[4]) * x * (T(4) * zz - xx - yy);
    Y[14] = T(C3[5]) * z * (xx - yy);
    Y[15] = T(C3[6]) * x * (xx - T(3) * yy);
}

// d(dir) += sum_i a[i] dY_i/d(x, y, z), with a[i] = sum_c g_c k_ic.
template <typename T>
DPGES_HD void sh_basis_vjp(int deg, T x, T y, T z, const T* a, T* dd) {
    if (deg < 1) return;
    dd[0] += -T(C1) * a[3];
    dd[1] += -T(C1) * a[1];
    dd[2] += T(C1) * a[2];
    if (deg < 2) return;
    const T xx = x * x, yy = y * y, zz = z * z;
    dd[0] += T(C2[0]) * y * a[4] + T(C2[2]) * (-T(2) * x) * a[6] + T(C2[3]) * z * a[7] + T(C2[4]) * T(2) * x * a[8];
    dd[1] += T(C2[0]) * x * a[4] + T(C2[1]) * z * a[5] + T(C2[2]) * (-T(2) * y) * a[6] - T(C2[4]) * T(2) * y * a[8];
    dd[2] += T(C2[1]) * y * a[5] + T(C2[2]) * T(4) * z * a[6] + T(C2[3]) * x * a[7];
    if (deg < 3) return;
    dd[0] += T(C3[0]) * T(6) * x * y * a[9] + T(C3[1]) * y * z * a[10] + T(C3[2]) * (-T(2) * x * y) * a[11] +
             T(C3[3]) * (-T(6) * x * z) * a[12] + T(C3[4]) * (T(4) * zz - T(3) * xx - yy) * a[13] +
             T(C3[5]) * T(2) * x * z * a[14] + T(C3[6]) * (T(3) * xx - T(3) * yy) * a[15];
    dd[1] += T(C3[0]) * (T(3) * xx - T(3) * yy) * a[9] + T(C3[1]) * x * z * a[10] +
             T(C3[2]) * (T(4) * zz - xx - T(3) * yy) * a[11] + T(C3[3]) * (-T(6) * y * z) * a[12] +
             T(C3[4]) * (-T(2) * x * y) * a[13] + T(C3[5]) * (-T(2) * y * z) * a[14] +
             T(C3[6]) * (-T(6) * x * y) * a[15];
    dd[2] += T(C3[1]) * x * y * a[10] + T(C3[2]) * T(8) * y * z * a[11] +
             T(C3[3]) * (T(6) * zz - T(3) * xx - T(3) * yy) * a[12] + T(C3[4]) * T(8) * x * z * a[13] +
             T(C3[5]) * (xx - yy) * a[14];
}

// rho = softplus_beta(raw) with torch's linear branch above beta raw > 20, and d rho / d raw.
template <typename T>
DPGES_HD void sb_softplus(T raw, T& rho, T& rhog) {
    const T bx = T(kSBBeta) * raw;
    const bool lin = bx > T(kSoftplusThreshold);
    const T ex = std::exp(lin ? T(0) : bx);
    rho = lin ? raw : vmath::log1p(ex) / T(kSBBeta);
    rhog = lin ? T(1) : ex / (T(1) + ex);
}

// The per-(primitive, lobe) terms of the spherical-beta colour (fields, not arrays, so that a
// SIMD lane loop can hold one per lane).
template <typename T>
struct LobeTerm {
    T lobe, cs, e, lg;         // max(0, v.mu)^e, v.mu, e, log(v.mu) (0 where v.mu <= 0)
    T rho0, rho1, rho2;        // softplus_beta(rgb)
    T rhog0, rhog1, rhog2;     // its derivative
    T st, ct, sp, cp;          // sin th, cos th, sin ph, cos ph
};

// One spherical-beta lobe of one primitive, branch-free (so a lane loop over lobes vectorises):
// raw (r, g, b, theta, phi, b~); mu = (sin th cos ph, sin th sin ph, cos th), e = 4 exp(b~),
// cs = v . mu, lobe = max(0, cs)^e = exp(e log cs), rho = softplus_beta(rgb).
template <typename T>
DPGES_HD void sb_lobe_terms(T r, T g, T b, T theta, T phi, T bt, T x, T y, T z, LobeTerm<T>& o) {
    o.st = vmath::sin(theta), o.ct = vmath::cos(theta), o.sp = vmath::sin(phi), o.cp = vmath::cos(phi);
    o.cs = o.st * o.cp * x + o.st * o.sp * y + o.ct * z;
    o.e = T(4) * std::exp(bt);
    const bool pos = o.cs > T(0);
    o.lg = pos ? std::log(pos ? o.cs : T(1)) : T(0);
    const T lv = std::exp(o.e * o.lg);
    o.lobe = pos ? lv : T(0);
    sb_softplus(r, o.rho0, o.rhog0);
    sb_softplus(g, o.rho1, o.rhog1);
    sb_softplus(b, o.rho2, o.rhog2);
}

}  // namespace colour
}  // namespace dpges
