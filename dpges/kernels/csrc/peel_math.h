// Per-pixel maths of the DP-GES surfel peel (METHOD.md §4.1, §4.2, §5.1 S3, §5.2 S3').
//
// Header-only and launcher-agnostic (DPGES_HD): the CPU/OpenMP launcher in peel_splat.cpp and a
// future CUDA launcher call the same functions, so the two agree bit for bit on the maths.
//
// Conventions (kernels contract):
//   M = transmats[i] (3x3, row-major): rows T_u = M[0..2], T_v = M[3..5], T_w = M[6..8].
//   At the pixel centre (x, y): k = x T_w - T_u, l = y T_w - T_v, p = k x l,
//   (u, v) = (p0/p2, p1/p2) (no fragment if p2 == 0), z = u T_w[0] + v T_w[1] + T_w[2],
//   G = exp(-(u^2 + v^2)/2); a fragment exists iff p2 != 0, z >= near and G >= 1/255.
//   Layers are the K smallest fragments under the key (z, id); A_k = min(1, w G_k),
//   T_k = prod_{j<=k} (1 - A_j), C_s = sum_k A_k T_{k-1} C_k + T_K C_b.
#pragma once
#include <cmath>
#include <cstdint>
#include <limits>

#include "dpges_common.h"

namespace dpges {

constexpr int kMaxLayers = 4;

/// Ray-splat intersection at the pixel centre (x, y).  Returns true iff the surfel yields a
/// fragment; u, v, z, G are written in every case (garbage when false, never used then).
template <typename T>
DPGES_HD bool surfel_intersect(const T* M, T x, T y, T near_z, T& u, T& v, T& z, T& G) {
    const T k0 = x * M[6] - M[0], k1 = x * M[7] - M[1], k2 = x * M[8] - M[2];
    const T l0 = y * M[6] - M[3], l1 = y * M[7] - M[4], l2 = y * M[8] - M[5];
    const T p0 = k1 * l2 - k2 * l1;
    const T p1 = k2 * l0 - k0 * l2;
    const T p2 = k0 * l1 - k1 * l0;
    const bool nonzero = p2 != T(0);
    // Divide by a safe value so that masked-out SIMD lanes stay finite.
    const T inv = T(1) / (nonzero ? p2 : T(1));
    u = p0 * inv;
    v = p1 * inv;
    z = u * M[6] + v * M[7] + M[8];
    G = std::exp(-(u * u + v * v) / T(2));
    // NaN-safe: any NaN makes the comparisons false.
    return nonzero && (z >= near_z) && (G >= T(kMinAlpha));
}

/// Backward of surfel_intersect: given dL/du, dL/dv and dL/dz (z as a function of u, v and
/// T_w), accumulate dL/dM into dM (9 entries).  Chain (u, v) -> p = k x l -> (k, l) -> M,
/// as in 2DGS's backward (dL/dk = l x dL/dp, dL/dl = dL/dp x k).
template <typename T>
DPGES_HD void surfel_intersect_backward(const T* M, T x, T y, T u, T v, T gu, T gv, T gz, T* dM) {
    const T k0 = x * M[6] - M[0], k1 = x * M[7] - M[1], k2 = x * M[8] - M[2];
    const T l0 = y * M[6] - M[3], l1 = y * M[7] - M[4], l2 = y * M[8] - M[5];
    const T p2 = k0 * l1 - k1 * l0;
    // z = u T_w0 + v T_w1 + T_w2: partials to u, v and to T_w directly.
    gu += gz * M[6];
    gv += gz * M[7];
    const T inv = T(1) / p2;
    const T gp0 = gu * inv;
    const T gp1 = gv * inv;
    const T gp2 = -(gu * u + gv * v) * inv;
    // dL/dk = l x gp ; dL/dl = gp x k
    const T gk0 = l1 * gp2 - l2 * gp1;
    const T gk1 = l2 * gp0 - l0 * gp2;
    const T gk2 = l0 * gp1 - l1 * gp0;
    const T gl0 = gp1 * k2 - gp2 * k1;
    const T gl1 = gp2 * k0 - gp0 * k2;
    const T gl2 = gp0 * k1 - gp1 * k0;
    dM[0] -= gk0;
    dM[1] -= gk1;
    dM[2] -= gk2;
    dM[3] -= gl0;
    dM[4] -= gl1;
    dM[5] -= gl2;
    dM[6] += x * gk0 + y * gl0 + gz * u;
    dM[7] += x * gk1 + y * gl1 + gz * v;
    dM[8] += x * gk2 + y * gl2 + gz;
}

/// Lexicographic (z, id) order of fragments (bitwise ops: branch-free in SIMD lanes).
template <typename T>
DPGES_HD bool frag_less(T za, int32_t ia, T zb, int32_t ib) {
    return (za < zb) | ((za == zb) & (ia < ib));
}

/// Insert fragment (z, id, G) into a k-buffer of K entries sorted by the key (z, id), if
/// ``hit``.  Empty slots hold (+inf, -1, 0) and sort last.  Branch-free (selects only), so it
/// runs inside a SIMD loop over pixels (each lane its own k-buffer, SoA with ``stride``) and on a
/// GPU without divergence.  The buffer is sorted, so lt[k] (new < slot k) implies lt[k+1]:
///   slot[k] <- lt[k-1] ? slot[k-1] : (lt[k] ? new : slot[k]).
template <int K, typename T>
DPGES_HD void kbuffer_insert(T* zs, int32_t* ids, T* gs, int stride, bool hit, T z, int32_t id, T G) {
    bool lt[K];
    for (int k = 0; k < K; ++k) {
        const T zk = zs[k * stride];
        const int32_t ik = ids[k * stride];
        lt[k] = hit & frag_less(z, id, zk, ik);
    }
    for (int k = K - 1; k >= 1; --k) {
        const int o = k * stride, ob = (k - 1) * stride;
        zs[o] = lt[k - 1] ? zs[ob] : (lt[k] ? z : zs[o]);
        ids[o] = lt[k - 1] ? ids[ob] : (lt[k] ? id : ids[o]);
        gs[o] = lt[k - 1] ? gs[ob] : (lt[k] ? G : gs[o]);
    }
    zs[0] = lt[0] ? z : zs[0];
    ids[0] = lt[0] ? id : ids[0];
    gs[0] = lt[0] ? G : gs[0];
}

/// Per-pixel peel composite, forward.  Inputs for layers k = 0..K-1, of which the first n are
/// present (entries k >= n are ignored, but should be initialised so that the compiler can keep
/// the arrays in registers): G, z, colour (3), eps, normal (3, only if maps).  K is a template
/// parameter so that the layer loops unroll.  Outputs follow the PeelOutput fields.
template <typename T>
struct PeelPixelOut {
    T color[3];
    T trans[kMaxLayers + 1];
    T alpha[kMaxLayers];
    T depth_adj[kMaxLayers];
    T d_cull;
    T depth;   // only if maps
    T normal[3];
};

template <int K, typename T>
DPGES_HD void peel_composite_forward(int n, const T* G, const T* z, const T (*col)[3], const T* eps,
                                     const T (*nrm)[3], const T* bg, T w, bool maps, PeelPixelOut<T>& o) {
    const T inf = std::numeric_limits<T>::infinity();
    T Tprev = T(1);
    o.trans[0] = T(1);
    T c0 = T(0), c1 = T(0), c2 = T(0), dnum = T(0), n0 = T(0), n1 = T(0), n2 = T(0);
    T dmax = -inf;
    int kstar = -1;
    for (int k = 0; k < K; ++k) {
        if (k < n) {
            const T wg = w * G[k];
            const T A = wg < T(1) ? wg : T(1);
            const T wt = A * Tprev;
            c0 += wt * col[k][0];
            c1 += wt * col[k][1];
            c2 += wt * col[k][2];
            if (maps) {
                dnum += wt * z[k];
                n0 += wt * nrm[k][0];
                n1 += wt * nrm[k][1];
                n2 += wt * nrm[k][2];
            }
            Tprev = Tprev * (T(1) - A);
            o.alpha[k] = A;
            const T da = z[k] + eps[k];
            dmax = da > dmax ? da : dmax;  // monotone: cummax
            o.depth_adj[k] = dmax;
        } else {
            o.alpha[k] = T(0);
            o.depth_adj[k] = inf;
        }
        o.trans[k + 1] = Tprev;
        if (kstar < 0 && Tprev == T(0)) kstar = k;
    }
    if (kstar < 0) kstar = K - 1;
    o.d_cull = o.depth_adj[kstar];  // +inf when that layer is missing
    o.color[0] = c0 + Tprev * bg[0];
    o.color[1] = c1 + Tprev * bg[1];
    o.color[2] = c2 + Tprev * bg[2];
    if (maps) {
        const T den = T(1) - Tprev;
        o.depth = dnum / (den > T(1e-6) ? den : T(1e-6));
        o.normal[0] = n0;
        o.normal[1] = n1;
        o.normal[2] = n2;
    }
}

/// Per-pixel peel composite, backward.  Given the forward inputs of the n present layers and
/// the upstream gradients of the pixel outputs (colour gC, trans gT[0..K], alphas gA[0..K-1],
/// depth gD, normal gN; any may be null), returns per layer k < n:
///   dG[k]   = dL/dG_k (through the clamp gate, w G_k < 1 only),
///   dz[k]   = dL/dz_k (depth-map path), dcol[k] = dL/dC_k, dnrm[k] = dL/dn_k,
/// and adds T_K gC to dbg.  Back-to-front recursions (3DGS style, no division by 1 - A):
///   S_K = bg, S_{k-1} = A_k V_k + (1 - A_k) S_k       (normalised value behind layer k)
///   R_K = gT_K, R_k = gT_k + (1 - A_{k+1}) R_{k+1}    (transmittance terms)
///   dL/dA_k = gA_k + T_{k-1} (sum_ch g_ch (V_k - S_k) - R_k).
template <int K, typename T>
DPGES_HD void peel_composite_backward(int n, const T* G, const T* z, const T (*col)[3],
                                      const T (*nrm)[3], const T* bg, T w, const T* gC, const T* gT,
                                      const T* gA, const T* gDp, const T* gNp, T* dG, T* dz, T (*dcol)[3],
                                      T (*dnrm)[3], T* dbg) {
    T A[kMaxLayers], Tr[kMaxLayers + 1];
    Tr[0] = T(1);
    T dnum = T(0);
    for (int k = 0; k < K; ++k) {
        T a = T(0);
        if (k < n) {
            const T wg = w * G[k];
            a = wg < T(1) ? wg : T(1);
            dnum += a * Tr[k] * z[k];
        }
        A[k] = a;
        Tr[k + 1] = Tr[k] * (T(1) - a);
    }
    const T TK = Tr[K];
    // Depth map D_s = dnum / max(1 - T_K, 1e-6): gradient to dnum and (if not clamped) to T_K.
    T gnum = T(0), gTK_extra = T(0);
    if (gDp) {
        const T den = T(1) - TK;
        const bool live = den > T(1e-6);
        const T dd = live ? den : T(1e-6);
        gnum = *gDp / dd;
        if (live) gTK_extra = *gDp * dnum / (dd * dd);
    }
    const T g0 = gC ? gC[0] : T(0), g1 = gC ? gC[1] : T(0), g2 = gC ? gC[2] : T(0);
    const T gn0 = gNp ? gNp[0] : T(0), gn1 = gNp ? gNp[1] : T(0), gn2 = gNp ? gNp[2] : T(0);
    if (dbg) {
        dbg[0] += TK * g0;
        dbg[1] += TK * g1;
        dbg[2] += TK * g2;
    }
    T S0 = bg[0], S1 = bg[1], S2 = bg[2], Sd = T(0), Sn0 = T(0), Sn1 = T(0), Sn2 = T(0);
    T R = T(0);
    for (int k = K - 1; k >= 0; --k) {
        const T gTk = (gT ? gT[k + 1] : T(0)) + (k == K - 1 ? gTK_extra : T(0));
        R = (k == K - 1) ? gTk : gTk + (T(1) - A[k + 1]) * R;
        if (k >= n) continue;  // missing layer: A_k = 0 is constant, values are zero
        const T a = A[k];
        const T tp = Tr[k];
        const T c0 = col[k][0], c1 = col[k][1], c2 = col[k][2];
        T s = g0 * (c0 - S0) + g1 * (c1 - S1) + g2 * (c2 - S2);
        T zk = T(0), m0 = T(0), m1 = T(0), m2 = T(0);
        if (gDp) {
            zk = z[k];
            s += gnum * (zk - Sd);
        }
        if (gNp) {
            m0 = nrm[k][0];
            m1 = nrm[k][1];
            m2 = nrm[k][2];
            s += gn0 * (m0 - Sn0) + gn1 * (m1 - Sn1) + gn2 * (m2 - Sn2);
        }
        const T dA = (gA ? gA[k] : T(0)) + tp * (s - R);
        const T wg = w * G[k];
        dG[k] = wg < T(1) ? w * dA : T(0);
        const T wt = a * tp;
        dz[k] = wt * gnum;
        dcol[k][0] = wt * g0;
        dcol[k][1] = wt * g1;
        dcol[k][2] = wt * g2;
        dnrm[k][0] = wt * gn0;
        dnrm[k][1] = wt * gn1;
        dnrm[k][2] = wt * gn2;
        const T om = T(1) - a;
        S0 = a * c0 + om * S0;
        S1 = a * c1 + om * S1;
        S2 = a * c2 + om * S2;
        Sd = a * zk + om * Sd;
        Sn0 = a * m0 + om * Sn0;
        Sn1 = a * m1 + om * Sn1;
        Sn2 = a * m2 + om * Sn2;
    }
}

}  // namespace dpges
