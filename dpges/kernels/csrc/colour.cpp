// CPU (OpenMP) launcher of the per-primitive colour maths in colour_math.h: SH colour and
// spherical-beta colour, forward and backward.  One primitive per loop iteration, so results are
// independent of the thread count.  Python side: dpges/kernels/_colour_cpp.py.
#include "dpges_torch.h"

#include <algorithm>
#include <cmath>
#include <memory>
#include <vector>

#include "colour_math.h"

using torch::Tensor;
using namespace dpges::colour;

namespace {

constexpr int kMaxCoeffs = 16;
//: (primitive, lobe) entries per SIMD block: a whole number of vectors for float and double on
//: SSE2, AVX2 and AVX-512, so every entry runs through the same vector code (no scalar tail)
constexpr int kLanes = 16;
//: F.normalize's clamp of the norm (view directions)
constexpr double kDirEps = 1e-12;

// Where the SH coefficients of primitive n lie (channels innermost; P is const T for inputs, T
// for their gradients).  WholeSh: one (N, C, 3) tensor.  SplitSh: the trainers' DC (N, 1, 3) and
// rest (N, R, 3) leaves, read in place (no concatenated copy).  The loops read a whole tensor
// by rows (`kWhole`), as before the split existed.  Last bits against the build before colour_at
// (b583aac), checked output for output (float32 / float64, degrees 0-3, SH and SB): colours and
// coefficient gradients are identical; the direction gradient moves by 1-2 ulp at degree >= 2
// (gcc's -ffp-contract=fast FMA contraction follows the shape of the whole loop, and no variant
// tried kept both the forward's and the backward's bits).  Training uses colour_at only.
template <typename P>
struct WholeSh {
    static constexpr bool kWhole = true;
    P* sh;
    int64_t count;  // C
    P* row(int64_t n) const { return sh + n * count * 3; }
    P& at(int64_t n, int i, int ch) const { return row(n)[3 * i + ch]; }
};

template <typename P>
struct SplitSh {
    static constexpr bool kWhole = false;
    P* dc;
    P* rest;
    int64_t count;  // 1 + R
    P& at(int64_t n, int i, int ch) const {
        return i == 0 ? dc[3 * n + ch] : rest[n * (count - 1) * 3 + 3 * (i - 1) + ch];
    }
};

// Per (primitive, lobe) quantities of the spherical-beta colour, computed branch-free in SIMD
// blocks so that gcc vectorises sin/cos/exp/log/log1p (libmvec); the per-primitive loops then need
// no transcendental functions.
// They live in one buffer of kPerEntry values per entry: owned, or a tensor that the forward
// hands to the backward (colour_at), so training evaluates the transcendentals once per step.
template <typename T>
struct LobeTerms {
    static constexpr int64_t kPerEntry = 14;
    // one per (primitive, lobe) entry: value max(0, v.mu)^e, cos = v.mu, e, log(cos) (0 if cos <= 0)
    T *lobe = nullptr, *cs = nullptr, *e = nullptr, *lg = nullptr;
    // three per entry: rho = softplus(rgb), rho' (softplus derivative)
    T *rho = nullptr, *rhog = nullptr;
    // four per entry: sin th, cos th, sin ph, cos ph
    T* trig = nullptr;
    std::unique_ptr<T[]> own;
    void bind(T* base, int64_t M) {
        lobe = base, cs = lobe + M, e = cs + M, lg = e + M, rho = lg + M, rhog = rho + 3 * M, trig = rhog + 3 * M;
    }
    void allocate(int64_t M) {
        own.reset(new T[kPerEntry * M]);  // uninitialised: sb_lobes writes what is read
        bind(own.get(), M);
    }
};

// Entries are processed in fixed blocks of kLanes (the last one padded with copies of its first
// entry), gathered into lane arrays and evaluated by one fixed-length `omp simd` loop: the same
// machine code for every entry whatever the thread count and N, and for the forward (grads
// false) and the backward (grads true), which only differ in what they store.
template <typename T>
void sb_lobes(const T* sb, const T* dirs, int64_t N, int64_t L, bool grads, LobeTerms<T>& o) {
    const int64_t M = N * L;  // o is bound to kPerEntry * M values
    const int64_t blocks = (M + kLanes - 1) / kLanes;
#pragma omp parallel for schedule(static) num_threads(dpges::kernel_threads()) if (blocks > 64)
    for (int64_t b = 0; b < blocks; ++b) {
        const int64_t i0 = b * kLanes;
        const int n_in = int(std::min<int64_t>(kLanes, M - i0));
        alignas(64) T p[6][kLanes], dx[kLanes], dy[kLanes], dz[kLanes];
        // the lane results, one array per LobeTerm field (SoA: a struct copy does not vectorise)
        alignas(64) T lobe[kLanes], cs[kLanes], e[kLanes], lg[kLanes], rho[3][kLanes], rhog[3][kLanes],
            trig[4][kLanes];
        for (int j = 0; j < kLanes; ++j) {
            const int64_t i = i0 + (j < n_in ? j : 0), n = i / L;
            for (int q = 0; q < 6; ++q) p[q][j] = sb[6 * i + q];
            dx[j] = dirs[3 * n], dy[j] = dirs[3 * n + 1], dz[j] = dirs[3 * n + 2];
        }
#pragma omp simd
        for (int j = 0; j < kLanes; ++j) {
            LobeTerm<T> t;
            sb_lobe_terms<T>(p[0][j], p[1][j], p[2][j], p[3][j], p[4][j], p[5][j], dx[j], dy[j], dz[j], t);
            lobe[j] = t.lobe, cs[j] = t.cs, e[j] = t.e, lg[j] = t.lg;
            rho[0][j] = t.rho0, rho[1][j] = t.rho1, rho[2][j] = t.rho2;
            rhog[0][j] = t.rhog0, rhog[1][j] = t.rhog1, rhog[2][j] = t.rhog2;
            trig[0][j] = t.st, trig[1][j] = t.ct, trig[2][j] = t.sp, trig[3][j] = t.cp;
        }
        for (int j = 0; j < n_in; ++j) {
            const int64_t i = i0 + j;
            o.lobe[i] = lobe[j];
            for (int ch = 0; ch < 3; ++ch) o.rho[3 * i + ch] = rho[ch][j];
            if (grads) {
                o.cs[i] = cs[j], o.e[i] = e[j], o.lg[i] = lg[j];
                for (int ch = 0; ch < 3; ++ch) o.rhog[3 * i + ch] = rhog[ch][j];
                for (int q = 0; q < 4; ++q) o.trig[4 * i + q] = trig[q][j];
            }
        }
    }
}

// Per primitive n: the SH basis Y, the SH colour c0 = 0.5 + sum_i Y_i k_i and the colour before
// the final clamp, c = c0 (SH) or max(0, c0) + sum_l rho_l lobe_l (SB); shared by forward and backward.
template <typename T, typename Sh>
inline void colour_terms(int64_t n, int deg, const Sh& sh, bool has_sb, int64_t L, const T* dirs,
                         const LobeTerms<T>& lt, T* Y, T* c0, T* c) {
    const int nb = (deg + 1) * (deg + 1);
    sh_basis<T>(deg, dirs[3 * n], dirs[3 * n + 1], dirs[3 * n + 2], Y);
    for (int ch = 0; ch < 3; ++ch) c0[ch] = T(0.5);
    if constexpr (Sh::kWhole) {
        const T* k = sh.row(n);
        for (int i = 0; i < nb; ++i)
            for (int ch = 0; ch < 3; ++ch) c0[ch] += Y[i] * k[3 * i + ch];
    } else {
        for (int i = 0; i < nb; ++i)
            for (int ch = 0; ch < 3; ++ch) c0[ch] += Y[i] * sh.at(n, i, ch);
    }
    for (int ch = 0; ch < 3; ++ch) c[ch] = c0[ch];
    if (!has_sb) return;
    for (int ch = 0; ch < 3; ++ch) c[ch] = c0[ch] > T(0) ? c0[ch] : T(0);
    for (int64_t l = 0; l < L; ++l)
        for (int ch = 0; ch < 3; ++ch) c[ch] += lt.rho[3 * (n * L + l) + ch] * lt.lobe[n * L + l];
}

// out (N,3) = SH colour (sb empty) or SB colour.
template <typename T, typename Sh>
void colour_forward_impl(const Sh& sh, const T* sb, int64_t L, const T* dirs, int64_t N, int deg,
                         bool clamp, T* out, T* stash = nullptr) {
    LobeTerms<T> lt;
    if (sb) {  // with a stash, every term the backward needs (the same lane code: the same values)
        if (stash) lt.bind(stash, N * L); else lt.allocate(N * L);
        sb_lobes<T>(sb, dirs, N, L, stash != nullptr, lt);
    }
#pragma omp parallel for schedule(static) num_threads(dpges::kernel_threads())
    for (int64_t n = 0; n < N; ++n) {
        T Y[kMaxCoeffs], c0[3], c[3];
        colour_terms<T>(n, deg, sh, sb != nullptr, L, dirs, lt, Y, c0, c);
        for (int ch = 0; ch < 3; ++ch) out[3 * n + ch] = (clamp && c[ch] < T(0)) ? T(0) : c[ch];
    }
}

template <typename T, typename Sh, typename DSh>
void colour_backward_impl(const Sh& sh, const T* sb, int64_t L, const T* dirs, int64_t N, int deg,
                          bool clamp, const T* g_out, const DSh& d_sh, T* d_sb, T* d_dirs,
                          T* stash = nullptr) {
    const int nb = (deg + 1) * (deg + 1);
    LobeTerms<T> lt;
    if (sb && stash) {
        lt.bind(stash, N * L);  // the forward's terms
    } else if (sb) {
        lt.allocate(N * L);
        sb_lobes<T>(sb, dirs, N, L, true, lt);
    }
#pragma omp parallel for schedule(static) num_threads(dpges::kernel_threads())
    for (int64_t n = 0; n < N; ++n) {
        const T x = dirs[3 * n], y = dirs[3 * n + 1], z = dirs[3 * n + 2];
        T Y[kMaxCoeffs], c0[3], c[3];
        colour_terms<T>(n, deg, sh, sb != nullptr, L, dirs, lt, Y, c0, c);
        T g[3] = {g_out[3 * n], g_out[3 * n + 1], g_out[3 * n + 2]};
        T dd[3] = {T(0), T(0), T(0)};
        if (sb != nullptr) {
            // the final clamp and the c0 clamp gate the gradient (torch's clamp passes it where the
            // input is >= the bound)
            for (int ch = 0; ch < 3; ++ch)
                if (c[ch] < T(0)) g[ch] = T(0);
            for (int64_t l = 0; l < L; ++l) {
                const int64_t i = n * L + l;
                T* dp = d_sb + 6 * i;
                const T lobe = lt.lobe[i];
                T d_lobe = T(0);
                for (int ch = 0; ch < 3; ++ch) {
                    dp[ch] = g[ch] * lobe * lt.rhog[3 * i + ch];
                    d_lobe += g[ch] * lt.rho[3 * i + ch];
                }
                dp[3] = dp[4] = dp[5] = T(0);
                if (lt.cs[i] > T(0)) {
                    const T e = lt.e[i], d_cos = d_lobe * e * lobe / lt.cs[i];
                    dp[5] = d_lobe * lobe * lt.lg[i] * e;
                    const T dmu0 = d_cos * x, dmu1 = d_cos * y, dmu2 = d_cos * z;
                    const T st = lt.trig[4 * i], ct = lt.trig[4 * i + 1], sp = lt.trig[4 * i + 2],
                            cp = lt.trig[4 * i + 3];
                    dp[3] = dmu0 * ct * cp + dmu1 * ct * sp - dmu2 * st;
                    dp[4] = -dmu0 * st * sp + dmu1 * st * cp;
                    dd[0] += d_cos * st * cp;
                    dd[1] += d_cos * st * sp;
                    dd[2] += d_cos * ct;
                }
            }
            for (int ch = 0; ch < 3; ++ch)
                if (c0[ch] < T(0)) g[ch] = T(0);
        } else if (clamp) {
            for (int ch = 0; ch < 3; ++ch)
                if (c0[ch] < T(0)) g[ch] = T(0);
        }
        T a[kMaxCoeffs];
        if constexpr (Sh::kWhole) {
            const T* k = sh.row(n);
            T* dk = d_sh.row(n);
            for (int i = 0; i < nb; ++i) {
                a[i] = T(0);
                for (int ch = 0; ch < 3; ++ch) {
                    dk[3 * i + ch] = Y[i] * g[ch];
                    a[i] += g[ch] * k[3 * i + ch];
                }
            }
            for (int64_t i = 3 * nb; i < 3 * d_sh.count; ++i) dk[i] = T(0);
        } else {
            for (int i = 0; i < nb; ++i) {
                a[i] = T(0);
                for (int ch = 0; ch < 3; ++ch) {
                    d_sh.at(n, i, ch) = Y[i] * g[ch];
                    a[i] += g[ch] * sh.at(n, i, ch);
                }
            }
            for (int i = nb; i < d_sh.count; ++i)
                for (int ch = 0; ch < 3; ++ch) d_sh.at(n, i, ch) = T(0);
        }
        sh_basis_vjp<T>(deg, x, y, z, a, dd);
        for (int j = 0; j < 3; ++j) d_dirs[3 * n + j] = dd[j];
    }
}

void check_inputs(const Tensor& sh, const Tensor& sb, const Tensor& dirs, int64_t deg) {
    TORCH_CHECK(sh.dim() == 3 && sh.size(2) == 3 && sh.is_contiguous(), "sh must be contiguous (N, C, 3)");
    TORCH_CHECK(dirs.dim() == 2 && dirs.size(1) == 3 && dirs.size(0) == sh.size(0) && dirs.is_contiguous(),
                "dirs must be contiguous (N, 3)");
    TORCH_CHECK(deg >= 0 && deg <= 3 && sh.size(1) >= (deg + 1) * (deg + 1), "SH degree 0..3 within sh");
    TORCH_CHECK(sh.size(1) <= kMaxCoeffs, "at most 16 SH coefficients");
    if (sb.numel() > 0) {
        TORCH_CHECK(sb.dim() == 3 && sb.size(2) == 6 && sb.size(0) == sh.size(0) && sb.is_contiguous(),
                    "sb must be contiguous (N, L, 6)");
        TORCH_CHECK(sb.scalar_type() == sh.scalar_type(), "sb and sh dtypes differ");
    }
    TORCH_CHECK(dirs.scalar_type() == sh.scalar_type(), "dirs and sh dtypes differ");
}

template <typename P>
WholeSh<P> whole_sh(P* sh, int64_t C) {
    return {sh, C};
}

Tensor colour_forward(Tensor sh, Tensor sb, Tensor dirs, int64_t deg, bool clamp) {
    check_inputs(sh, sb, dirs, deg);
    const int64_t N = sh.size(0);
    Tensor out = torch::empty({N, 3}, sh.options());
    const bool has_sb = sb.numel() > 0;
    AT_DISPATCH_FLOATING_TYPES(sh.scalar_type(), "colour_forward", [&] {
        colour_forward_impl<scalar_t>(whole_sh<const scalar_t>(sh.data_ptr<scalar_t>(), sh.size(1)),
                                      has_sb ? sb.data_ptr<scalar_t>() : nullptr, has_sb ? sb.size(1) : 0,
                                      dirs.data_ptr<scalar_t>(), N, int(deg), clamp, out.data_ptr<scalar_t>());
    });
    return out;
}

std::vector<Tensor> colour_backward(Tensor sh, Tensor sb, Tensor dirs, int64_t deg, bool clamp, Tensor g_out) {
    check_inputs(sh, sb, dirs, deg);
    const int64_t N = sh.size(0);
    TORCH_CHECK(g_out.sizes() == torch::IntArrayRef({N, 3}) && g_out.is_contiguous() &&
                    g_out.scalar_type() == sh.scalar_type(),
                "grad of the colours must be contiguous (N, 3) of the input dtype");
    const bool has_sb = sb.numel() > 0;
    Tensor d_sh = torch::empty_like(sh), d_dirs = torch::empty_like(dirs);
    Tensor d_sb = has_sb ? torch::empty_like(sb) : torch::empty({0}, sh.options());
    AT_DISPATCH_FLOATING_TYPES(sh.scalar_type(), "colour_backward", [&] {
        colour_backward_impl<scalar_t>(whole_sh<const scalar_t>(sh.data_ptr<scalar_t>(), sh.size(1)),
                                       has_sb ? sb.data_ptr<scalar_t>() : nullptr, has_sb ? sb.size(1) : 0,
                                       dirs.data_ptr<scalar_t>(), N, int(deg), clamp, g_out.data_ptr<scalar_t>(),
                                       whole_sh<scalar_t>(d_sh.data_ptr<scalar_t>(), sh.size(1)),
                                       has_sb ? d_sb.data_ptr<scalar_t>() : nullptr, d_dirs.data_ptr<scalar_t>());
    });
    return {d_sh, d_sb, d_dirs};
}

// ---- colour at the primitives' positions: view directions and split SH inside the kernel ------
//
// v_n = (p_n - campos) / max(|p_n - campos|, 1e-12) (dpges.kernels.colour.view_dirs) and the
// colour of SH coefficients [sh_dc | sh_rest] (no concatenated copy); the backward maps the
// direction gradient g_v to the position, g_p = (g_v - v (v . g_v)) / |p - campos| (g_v / 1e-12
// below the clamp, as F.normalize).

template <typename T>
void view_dirs_impl(const T* means, const T* campos, int64_t N, T* dirs, T* norms) {
    const T cx = campos[0], cy = campos[1], cz = campos[2];
    dpges::parallel_for(0, N, 4096, [&](int64_t n0, int64_t n1) {
        for (int64_t n = n0; n < n1; ++n) {
            const T dx = means[3 * n] - cx, dy = means[3 * n + 1] - cy, dz = means[3 * n + 2] - cz;
            const T nrm = std::sqrt(dx * dx + dy * dy + dz * dz);
            const T den = nrm > T(kDirEps) ? nrm : T(kDirEps);
            dirs[3 * n] = dx / den, dirs[3 * n + 1] = dy / den, dirs[3 * n + 2] = dz / den;
            norms[n] = nrm;
        }
    });
}

template <typename T>
void dirs_to_means_impl(const T* dirs, const T* norms, const T* d_dirs, int64_t N, T* d_means) {
    dpges::parallel_for(0, N, 4096, [&](int64_t n0, int64_t n1) {
        for (int64_t n = n0; n < n1; ++n) {
            const T* v = dirs + 3 * n;
            const T* g = d_dirs + 3 * n;
            if (norms[n] > T(kDirEps)) {
                const T vg = v[0] * g[0] + v[1] * g[1] + v[2] * g[2];
                for (int k = 0; k < 3; ++k) d_means[3 * n + k] = (g[k] - v[k] * vg) / norms[n];
            } else {
                for (int k = 0; k < 3; ++k) d_means[3 * n + k] = g[k] / T(kDirEps);
            }
        }
    });
}

// An absent sh_rest or sb is passed as a 1-D empty tensor: presence is the 3-D shape, so that a
// present one may have 0 rows (an empty set of primitives).
inline bool present(const Tensor& t) { return t.dim() == 3; }

void check_at_inputs(const Tensor& means, const Tensor& campos, const Tensor& dc, const Tensor& rest, const Tensor& sb,
                     int64_t deg) {
    TORCH_CHECK(means.dim() == 2 && means.size(1) == 3 && means.is_contiguous(), "means must be contiguous (N, 3)");
    const int64_t N = means.size(0);
    TORCH_CHECK(campos.numel() == 3 && campos.is_contiguous() && campos.scalar_type() == means.scalar_type(),
                "campos must be a contiguous (3,) tensor of the means' dtype");
    TORCH_CHECK(dc.dim() == 3 && dc.size(0) == N && dc.size(2) == 3 && dc.is_contiguous() &&
                    dc.scalar_type() == means.scalar_type(),
                "sh_dc must be contiguous (N, C, 3) of the means' dtype");
    const bool has_rest = present(rest);
    TORCH_CHECK(has_rest || rest.numel() == 0, "sh_rest must be (N, R, 3) or empty");
    const int64_t n_coeffs = has_rest ? 1 + rest.size(1) : dc.size(1);
    TORCH_CHECK(!has_rest || dc.size(1) == 1, "with sh_rest, sh_dc must be (N, 1, 3)");
    if (has_rest)
        TORCH_CHECK(rest.size(0) == N && rest.size(2) == 3 && rest.is_contiguous() &&
                        rest.scalar_type() == means.scalar_type(),
                    "sh_rest must be contiguous (N, R, 3) of the means' dtype");
    TORCH_CHECK(deg >= 0 && deg <= 3 && n_coeffs >= (deg + 1) * (deg + 1), "SH degree 0..3 within sh_dc + sh_rest");
    TORCH_CHECK(n_coeffs <= kMaxCoeffs, "at most 16 SH coefficients");
    TORCH_CHECK(present(sb) || sb.numel() == 0, "sb must be (N, L, 6) or empty");
    if (present(sb))
        TORCH_CHECK(sb.size(2) == 6 && sb.size(0) == N && sb.is_contiguous() && sb.scalar_type() == means.scalar_type(),
                    "sb must be contiguous (N, L, 6) of the means' dtype");
}

// Runs f(view) with the coefficient view of the inputs: SplitSh for sh_dc + sh_rest, WholeSh for
// sh_dc alone.
template <typename P, typename F>
void with_sh(P* dc, int64_t C, P* rest, bool has_rest, int64_t R, const F& f) {
    if (has_rest)
        f(SplitSh<P>{dc, rest, 1 + R});
    else
        f(whole_sh<P>(dc, C));
}

// colour_at_forward(means, campos, sh_dc, sh_rest, sb, degree, clamp, stash) -> [(N,3) colours, lobe
// terms for the backward (14 N L values; empty unless stash and sb)]; sh_rest empty: sh_dc holds
// every coefficient; sb empty: SH colour
std::vector<Tensor> colour_at_forward(Tensor means, Tensor campos, Tensor dc, Tensor rest, Tensor sb, int64_t deg,
                                      bool clamp, bool stash) {
    check_at_inputs(means, campos, dc, rest, sb, deg);
    const bool has_rest = present(rest), has_sb = present(sb);
    const int64_t N = means.size(0), C = dc.size(1), R = has_rest ? rest.size(1) : 0, L = has_sb ? sb.size(1) : 0;
    Tensor out = torch::empty({N, 3}, means.options());
    Tensor terms = (stash && has_sb) ? torch::empty({LobeTerms<float>::kPerEntry * N * L}, means.options())
                                     : torch::empty({0}, means.options());
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "colour_at_forward", [&] {
        using T = scalar_t;
        std::vector<T> dirs(3 * N), norms(N);
        view_dirs_impl<T>(means.data_ptr<T>(), campos.data_ptr<T>(), N, dirs.data(), norms.data());
        T* stash_p = (stash && has_sb) ? terms.data_ptr<T>() : nullptr;
        with_sh<const T>(dc.data_ptr<T>(), C, has_rest ? rest.data_ptr<T>() : nullptr, has_rest, R, [&](const auto& v) {
            colour_forward_impl<T>(v, has_sb ? sb.data_ptr<T>() : nullptr, L, dirs.data(), N, int(deg), clamp,
                                   out.data_ptr<T>(), stash_p);
        });
    });
    return {out, terms};
}

// colour_at_backward(means, campos, sh_dc, sh_rest, sb, degree, clamp, g_out, terms) -> [d_sh_dc,
// d_sh_rest, d_sb, d_means] (d_sh_rest / d_sb empty when the input is absent); terms: the forward's
// stash, or empty (recomputed; the same values)
std::vector<Tensor> colour_at_backward(Tensor means, Tensor campos, Tensor dc, Tensor rest, Tensor sb, int64_t deg,
                                       bool clamp, Tensor g_out, Tensor terms) {
    check_at_inputs(means, campos, dc, rest, sb, deg);
    const bool has_rest = present(rest), has_sb = present(sb);
    const int64_t N = means.size(0), C = dc.size(1), R = has_rest ? rest.size(1) : 0, L = has_sb ? sb.size(1) : 0;
    TORCH_CHECK(g_out.sizes() == torch::IntArrayRef({N, 3}) && g_out.is_contiguous() &&
                    g_out.scalar_type() == means.scalar_type(),
                "grad of the colours must be contiguous (N, 3) of the input dtype");
    Tensor d_dc = torch::empty_like(dc), d_means = torch::empty_like(means);
    Tensor d_rest = has_rest ? torch::empty_like(rest) : torch::empty({0}, means.options());
    Tensor d_sb = has_sb ? torch::empty_like(sb) : torch::empty({0}, means.options());
    const bool use_terms = has_sb && terms.numel() > 0;
    if (use_terms)
        TORCH_CHECK(terms.numel() == LobeTerms<float>::kPerEntry * N * L && terms.is_contiguous() &&
                        terms.scalar_type() == means.scalar_type(),
                    "terms must be colour_at_forward's stash of these inputs");
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "colour_at_backward", [&] {
        using T = scalar_t;
        std::vector<T> dirs(3 * N), norms(N), d_dirs(3 * N);
        view_dirs_impl<T>(means.data_ptr<T>(), campos.data_ptr<T>(), N, dirs.data(), norms.data());
        T* d_rest_p = has_rest ? d_rest.data_ptr<T>() : nullptr;
        T* terms_p = use_terms ? terms.data_ptr<T>() : nullptr;
        auto run = [&](const auto& v, const auto& dv) {
            colour_backward_impl<T>(v, has_sb ? sb.data_ptr<T>() : nullptr, L, dirs.data(), N, int(deg), clamp,
                                    g_out.data_ptr<T>(), dv, has_sb ? d_sb.data_ptr<T>() : nullptr, d_dirs.data(),
                                    terms_p);
        };
        if (has_rest)
            run(SplitSh<const T>{dc.data_ptr<T>(), rest.data_ptr<T>(), 1 + R}, SplitSh<T>{d_dc.data_ptr<T>(), d_rest_p, 1 + R});
        else
            run(whole_sh<const T>(dc.data_ptr<T>(), C), whole_sh<T>(d_dc.data_ptr<T>(), C));
        dirs_to_means_impl<T>(dirs.data(), norms.data(), d_dirs.data(), N, d_means.data_ptr<T>());
    });
    return {d_dc, d_rest, d_sb, d_means};
}

}  // namespace

// DP-GES per-primitive colour (SH / spherical beta), forward and backward (CPU/OpenMP).
// Called as torch.ops.dpges_colour.<op>(...) (positional arguments; schemas inferred from the C++ types).
TORCH_LIBRARY(dpges_colour, m) {
    // colour_forward(sh, sb, dirs, degree, clamp) -> (N,3); sb empty = SH colour, else SB colour
    DPGES_THREAD_OPS(m);
    m.def("colour_forward", &colour_forward);
    // colour_backward(sh, sb, dirs, degree, clamp, g_out) -> [d_sh, d_sb, d_dirs]
    m.def("colour_backward", &colour_backward);
    // colour_at_forward(means, campos, sh_dc, sh_rest, sb, degree, clamp, stash) -> [(N,3), terms]:
    // view directions and the split SH inside the kernel; terms: the SB lobe terms for the backward
    m.def("colour_at_forward", &colour_at_forward);
    // colour_at_backward(means, campos, sh_dc, sh_rest, sb, degree, clamp, g_out, terms) -> [d_sh_dc,
    // d_sh_rest, d_sb, d_means]
    m.def("colour_at_backward", &colour_at_backward);
}
