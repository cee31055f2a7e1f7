// CPU/OpenMP launchers of the DP-GES surfel peel and the sort-free Gaussian splat, forward and
// hand-written backward (extension "dpges_peel_splat").  The per-pixel maths is in peel_math.h
// and splat_math.h; this file does binning, the tile loops and the gradient reductions.
//
// Design (measured on these 2-core machines; docs/ARCHITECTURE.md):
//  * Binning: every primitive's exact-test screen box (|x - mean|_inf <= radius per axis) is
//    widened by one pixel and mapped to 16x16 tiles.  An "entry" is one (primitive, tile) pair;
//    entries are numbered primitive-major, and each tile lists its entries in increasing order
//    (so in primitive index order).  Memory grows with entries, not with (primitive, pixel) pairs.
//  * Forward / backward: OpenMP over tiles (dynamic schedule).  Inside a tile the loop is
//    primitive-major: for each entry, the rows of its box clipped to the tile, with SIMD over
//    8-pixel chunks of a row.  Per-pixel state lives in tile-local SoA arrays (a tile owns its
//    pixels: no atomics), and per-pixel sums run in primitive index order, whatever the tiling.
//  * Peel: a branch-free (z, id)-ordered k-buffer per pixel, updated in the SIMD lanes; each
//    layer remembers its entry, so the backward revisits only the <= K stored layers and adds
//    their gradients straight into the entry (METHOD.md §5.2 S3').
//  * Splat: per-Gaussian constants are gathered once into tile order; rows and columns outside
//    the ellipse alpha >= 1/255 are skipped (a conservative bound; lanes are tested exactly),
//    and so are the tiles, rows and 8-pixel chunks where d_cull hides the Gaussian at every
//    pixel (about half of the in-ellipse pairs of a trained lego scene lie behind a surfel);
//    exp is inlined (splat_math.h) so that the lane loops need no library call.
//  * Per-primitive gradients go to a per-entry buffer, then one deterministic reduction per
//    primitive sums its entries in tile order.  Results do not depend on the thread count.
//  * Supports are the exact formulas of the contract, evaluated per pixel; the tiles only
//    prune.  Inputs are validated in Python before the call.
#include "dpges_torch.h"
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <optional>
#include <type_traits>
#include <vector>

#include "peel_math.h"
#include "splat_math.h"
#include "vector_math.h"  // exp/expf in the `omp simd` lane loops: glibc's libmvec


namespace {

using torch::Tensor;
using namespace dpges;

constexpr int TS = 16;        // tile side (pixels)
constexpr int TP = TS * TS;   // pixels per tile
constexpr int CH = 8;         // SIMD chunk: pixels of a tile row per lane loop
static_assert(TS % CH == 0, "a tile row is a whole number of chunks");
constexpr int NPG_PEEL = 15;  // per-entry peel gradient: transmat 9, colour 3, normal 3
constexpr int NPG_SPLAT = 9;  // per-entry splat gradient: mean 2, conic 3, opacity 1, colour 3

int num_threads() { return dpges::kernel_threads(); }

// Per-primitive loops shorter than this run on one thread: starting a parallel region costs more
// than the work (and on a busy machine a region waits for a descheduled thread).
constexpr int64_t kMinParallel = 4096;

/// Pixel index range [lo, hi] of |i + 0.5 - m| <= r, widened by one pixel against rounding and
/// clipped to [0, n-1].  False when empty.  NaN-safe.
inline bool pixel_range(double m, double r, int n, int& lo, int& hi) {
    double a = std::ceil(m - r - 0.5) - 1.0;
    double b = std::floor(m + r - 0.5) + 1.0;
    if (!(a <= b)) return false;
    a = std::max(a, 0.0);
    b = std::min(b, double(n - 1));
    if (!(a <= b)) return false;
    lo = int(a);
    hi = int(b);
    return true;
}

/// Tile binning result (all int64 offsets, int32 indices).
struct Binning {
    Tensor tile_ptr;  // (ntiles+1,) first entry of each tile in tile_ent
    Tensor tile_ent;  // (E,) entry ids, tile-major, increasing within a tile
    Tensor ent_prim;  // (E,) primitive of each entry
    Tensor prim_ptr;  // (N+1,) first entry of each primitive (entries are primitive-major)
};

/// Bin boxes centred at means (N,2) with half-extents (rx, ry) into 16x16 tiles.
template <typename T>
Binning bin_boxes(const T* means, const T* rad, int rad_stride, int ry_off, const bool* valid, int64_t N, int W,
                  int H) {
    const int tx_n = (W + TS - 1) / TS, ty_n = (H + TS - 1) / TS;
    const int64_t ntiles = int64_t(tx_n) * ty_n;
    auto i64 = torch::TensorOptions().dtype(torch::kInt64);
    auto i32 = torch::TensorOptions().dtype(torch::kInt32);
    Tensor prim_ptr = torch::empty({N + 1}, i64);
    int64_t* pp = prim_ptr.data_ptr<int64_t>();
    std::vector<int32_t> rect(size_t(N) * 4);
    const int nt = num_threads();
#pragma omp parallel for schedule(static) num_threads(nt) if (N > kMinParallel)
    for (int64_t i = 0; i < N; ++i) {
        int x0, x1, y0, y1;
        int64_t cnt = 0;
        if (valid[i] && pixel_range(double(means[2 * i]), double(rad[i * rad_stride]), W, x0, x1) &&
            pixel_range(double(means[2 * i + 1]), double(rad[i * rad_stride + ry_off]), H, y0, y1)) {
            x0 /= TS;
            x1 /= TS;
            y0 /= TS;
            y1 /= TS;
            cnt = int64_t(x1 - x0 + 1) * (y1 - y0 + 1);
        } else {
            x0 = 0;
            x1 = -1;
            y0 = 0;
            y1 = -1;
        }
        rect[4 * i] = x0;
        rect[4 * i + 1] = x1;
        rect[4 * i + 2] = y0;
        rect[4 * i + 3] = y1;
        pp[i + 1] = cnt;
    }
    pp[0] = 0;
    for (int64_t i = 0; i < N; ++i) pp[i + 1] += pp[i];
    const int64_t E = pp[N];
    TORCH_CHECK(E < int64_t(std::numeric_limits<int32_t>::max()), "too many (primitive, tile) pairs: ", E);
    Tensor ent_prim = torch::empty({E}, i32);
    std::vector<int32_t> ent_tile(static_cast<size_t>(E));
    int32_t* ep = ent_prim.data_ptr<int32_t>();
#pragma omp parallel for schedule(static) num_threads(nt) if (N > kMinParallel)
    for (int64_t i = 0; i < N; ++i) {
        int64_t e = pp[i];
        for (int ty = rect[4 * i + 2]; ty <= rect[4 * i + 3]; ++ty)
            for (int tx = rect[4 * i]; tx <= rect[4 * i + 1]; ++tx) {
                ep[e] = int32_t(i);
                ent_tile[size_t(e)] = ty * tx_n + tx;
                ++e;
            }
    }
    // Stable counting sort of entries by tile (serial: O(E), cheap next to the pixel loops).
    Tensor tile_ptr = torch::zeros({ntiles + 1}, i64);
    int64_t* tp = tile_ptr.data_ptr<int64_t>();
    for (int64_t e = 0; e < E; ++e) ++tp[ent_tile[size_t(e)] + 1];
    for (int64_t t = 0; t < ntiles; ++t) tp[t + 1] += tp[t];
    Tensor tile_ent = torch::empty({E}, i32);
    int32_t* te = tile_ent.data_ptr<int32_t>();
    std::vector<int64_t> fill(tp, tp + ntiles);
    for (int64_t e = 0; e < E; ++e) te[fill[ent_tile[size_t(e)]]++] = int32_t(e);
    return {tile_ptr, tile_ent, ent_prim, prim_ptr};
}

inline void check_binning(const Binning& b, int W, int H, int64_t N) {
    const int64_t ntiles = int64_t((W + TS - 1) / TS) * ((H + TS - 1) / TS);
    TORCH_CHECK(b.tile_ptr.numel() == ntiles + 1 && b.prim_ptr.numel() == N + 1 &&
                    b.tile_ent.numel() == b.ent_prim.numel(),
                "binning tensors do not match the image size / primitive count");
}

// ------------------------------------------------------------------------------------------
// Surfel peel
// ------------------------------------------------------------------------------------------

template <typename T, int K>
void peel_forward_impl(const Tensor& transmats, const Tensor& colours, const Tensor& eps, const Tensor& means2d,
                       const Tensor& radii, const Tensor& valid, const Tensor& normals, const Tensor& background,
                       int W, int H, T w, T near_z, bool maps, const Binning& bin, std::vector<Tensor>& out) {
    const T* M = transmats.data_ptr<T>();
    const T* col = colours.data_ptr<T>();
    const T* ep = eps.data_ptr<T>();
    const T* mn = means2d.data_ptr<T>();
    const T* rd = radii.data_ptr<T>();
    const bool has_nrm = maps && normals.numel() > 0;
    const T* nr = has_nrm ? normals.data_ptr<T>() : nullptr;
    const T* bg = background.data_ptr<T>();
    T* o_col = out[0].data_ptr<T>();
    T* o_tr = out[1].data_ptr<T>();
    T* o_al = out[2].data_ptr<T>();
    int32_t* o_id = out[3].data_ptr<int32_t>();
    T* o_dp = out[4].data_ptr<T>();
    T* o_da = out[5].data_ptr<T>();
    T* o_dc = out[6].data_ptr<T>();
    int32_t* o_nl = out[7].data_ptr<int32_t>();
    T* o_depth = maps ? out[8].data_ptr<T>() : nullptr;
    T* o_nrm = has_nrm ? out[9].data_ptr<T>() : nullptr;
    int32_t* o_le = out[10].data_ptr<int32_t>();
    const int64_t* tp = bin.tile_ptr.data_ptr<int64_t>();
    const int32_t* te = bin.tile_ent.data_ptr<int32_t>();
    const int32_t* epr = bin.ent_prim.data_ptr<int32_t>();
    const int tx_n = (W + TS - 1) / TS;
    const int64_t ntiles = bin.tile_ptr.numel() - 1;
    const T inf = std::numeric_limits<T>::infinity();
    (void)valid;  // invalid primitives have no entries

#pragma omp parallel num_threads(num_threads()) if (ntiles > 1)
    {
        // Per-thread k-buffers (SoA over the tile pixels): depth, entry id, G; fragment counts.
        std::vector<T> kzv(static_cast<size_t>(K * TP)), kgv(static_cast<size_t>(K * TP));
        std::vector<int32_t> kev(static_cast<size_t>(K * TP)), nfv(static_cast<size_t>(TP));
        T* kz = kzv.data();
        T* kg = kgv.data();
        int32_t* ke = kev.data();
        int32_t* nf = nfv.data();
#pragma omp for schedule(dynamic, 1)
        for (int64_t t = 0; t < ntiles; ++t) {
            const int tx = int(t % tx_n), ty = int(t / tx_n);
            const int X0 = tx * TS, Y0 = ty * TS;
            const int X1 = std::min(X0 + TS, W) - 1, Y1 = std::min(Y0 + TS, H) - 1;
            const T nz = near_z;  // thread-local copies (see splat_forward_impl)
            for (int i = 0; i < K * TP; ++i) {
                kz[i] = inf;
                kg[i] = T(0);
                ke[i] = -1;
            }
            for (int i = 0; i < TP; ++i) nf[i] = 0;
            // Fragments carry their entry id e instead of the surfel id: within one tile entries are
            // numbered in surfel order, so the key (z, e) orders exactly as (z, id), and the backward
            // can accumulate into the entry without a search.
            for (int64_t q = tp[t]; q < tp[t + 1]; ++q) {
                const int32_t e = te[q];
                const int32_t g = epr[e];
                const T* Mg = M + 9 * int64_t(g);
                const T Ml[9] = {Mg[0], Mg[1], Mg[2], Mg[3], Mg[4], Mg[5], Mg[6], Mg[7], Mg[8]};
                const T mx = mn[2 * g], my = mn[2 * g + 1], rx = rd[2 * g], ry = rd[2 * g + 1];
                int lo, hi, ylo, yhi;
                if (!pixel_range(double(mx), double(rx), W, lo, hi) || !pixel_range(double(my), double(ry), H, ylo, yhi))
                    continue;
                const int l = std::max(lo, X0) - X0, h = std::min(hi, X1) - X0;
                ylo = std::max(ylo, Y0);
                yhi = std::min(yhi, Y1);
                if (l > h) continue;
                for (int py = ylo; py <= yhi; ++py) {
                    const T yc = T(py) + T(0.5);
                    if (!(std::abs(yc - my) <= ry)) continue;
                    const int base = (py - Y0) * TS;
                    for (int c0 = (l / CH) * CH; c0 <= h; c0 += CH) {
#pragma omp simd
                        for (int j = 0; j < CH; ++j) {
                            const int lx = c0 + j;
                            const int p = base + lx;
                            const T xc = T(X0 + lx) + T(0.5);
                            T u, v, z, G;
                            const bool frag = surfel_intersect(Ml, xc, yc, nz, u, v, z, G);
                            const bool hit = frag & (std::abs(xc - mx) <= rx) & (lx >= l) & (lx <= h);
                            nf[p] += hit ? 1 : 0;
                            kbuffer_insert<K>(kz + p, ke + p, kg + p, TP, hit, z, e, G);
                        }
                    }
                }
            }
            // Per-pixel composite.
            for (int py = Y0; py <= Y1; ++py)
                for (int px = X0; px <= X1; ++px) {
                    const int p = (py - Y0) * TS + (px - X0);
                    const int64_t pix = int64_t(py) * W + px;
                    const int n = std::min(nf[p], K);
                    T G[K], z[K], e[K], c[K][3], nm[K][3];
                    int32_t ids[K];
                    for (int k = 0; k < K; ++k) {
                        const bool pr = k < n;
                        const int32_t id = ids[k] = pr ? epr[ke[k * TP + p]] : 0;
                        G[k] = pr ? kg[k * TP + p] : T(0);
                        z[k] = pr ? kz[k * TP + p] : T(0);
                        e[k] = pr ? ep[id] : T(0);
                        for (int ch = 0; ch < 3; ++ch) {
                            c[k][ch] = pr ? col[3 * int64_t(id) + ch] : T(0);
                            nm[k][ch] = pr && has_nrm ? nr[3 * int64_t(id) + ch] : T(0);
                        }
                    }
                    PeelPixelOut<T> o;
                    peel_composite_forward<K>(n, G, z, c, e, nm, bg, w, maps, o);
                    for (int ch = 0; ch < 3; ++ch) o_col[3 * pix + ch] = o.color[ch];
                    for (int k = 0; k <= K; ++k) o_tr[(K + 1) * pix + k] = o.trans[k];
                    for (int k = 0; k < K; ++k) {
                        o_al[K * pix + k] = o.alpha[k];
                        o_id[K * pix + k] = k < n ? ids[k] : -1;
                        o_le[K * pix + k] = k < n ? ke[k * TP + p] : -1;
                        o_dp[K * pix + k] = k < n ? z[k] : inf;
                        o_da[K * pix + k] = o.depth_adj[k];
                    }
                    o_dc[pix] = o.d_cull;
                    o_nl[pix] = n;
                    if (maps) {
                        o_depth[pix] = o.depth;
                        if (has_nrm)
                            for (int ch = 0; ch < 3; ++ch) o_nrm[3 * pix + ch] = o.normal[ch];
                    }
                }
        }
    }
}

std::vector<Tensor> peel_forward(Tensor transmats, Tensor colours, Tensor eps, Tensor means2d, Tensor radii,
                                 Tensor valid, Tensor normals, Tensor background, int64_t W, int64_t H, int64_t K,
                                 double w, double near_z, bool maps) {
    TORCH_CHECK(K >= 1 && K <= kMaxLayers, "num_layers must be in 1..4");
    TORCH_CHECK(W > 0 && H > 0, "image size must be positive");
    const int64_t N = transmats.size(0);
    auto opt = transmats.options();
    auto i32 = opt.dtype(torch::kInt32);
    std::vector<Tensor> out = {
        torch::empty({H, W, 3}, opt),     torch::empty({H, W, K + 1}, opt), torch::empty({H, W, K}, opt),
        torch::empty({H, W, K}, i32),     torch::empty({H, W, K}, opt),     torch::empty({H, W, K}, opt),
        torch::empty({H, W}, opt),        torch::empty({H, W}, i32),
        maps ? torch::empty({H, W}, opt) : torch::empty({0}, opt),
        maps && normals.numel() > 0 ? torch::empty({H, W, 3}, opt) : torch::empty({0}, opt),
        torch::empty({H, W, K}, i32),  // layer entries (binning entry of each layer, for the backward)
    };
    Binning bin;
    AT_DISPATCH_FLOATING_TYPES(transmats.scalar_type(), "peel_forward", [&] {
        bin = bin_boxes<scalar_t>(means2d.data_ptr<scalar_t>(), radii.data_ptr<scalar_t>(), 2, 1,
                                  valid.data_ptr<bool>(), N, int(W), int(H));
        // K as a template parameter, so the k-buffer insertion and the layer loops unroll.
        auto run = [&](auto kk) {
            peel_forward_impl<scalar_t, decltype(kk)::value>(transmats, colours, eps, means2d, radii, valid, normals,
                                                             background, int(W), int(H), scalar_t(w),
                                                             scalar_t(near_z), maps, bin, out);
        };
        switch (K) {
            case 1: run(std::integral_constant<int, 1>{}); break;
            case 2: run(std::integral_constant<int, 2>{}); break;
            case 3: run(std::integral_constant<int, 3>{}); break;
            default: run(std::integral_constant<int, 4>{}); break;
        }
    });
    out.push_back(bin.tile_ptr);
    out.push_back(bin.tile_ent);
    out.push_back(bin.ent_prim);
    out.push_back(bin.prim_ptr);
    return out;
}

template <typename T, int K>
void peel_backward_impl(const Tensor& transmats, const Tensor& colours, const Tensor& normals, const Tensor& background,
                        const Tensor& ids, const Tensor& layer_ent, const Tensor& n_layers, const Binning& bin, int W,
                        int H, T w, T near_z, const T* gC, const T* gT, const T* gA, const T* gD, const T* gN,
                        T* d_M, T* d_col, T* d_nrm, T* d_bg) {
    const T* M = transmats.data_ptr<T>();
    const T* col = colours.data_ptr<T>();
    const bool has_nrm = normals.numel() > 0;
    const T* nr = has_nrm ? normals.data_ptr<T>() : nullptr;
    const T* bg = background.data_ptr<T>();
    const int32_t* idp = ids.data_ptr<int32_t>();
    const int32_t* lep = layer_ent.data_ptr<int32_t>();
    const int32_t* nlp = n_layers.data_ptr<int32_t>();
    const int64_t* tp = bin.tile_ptr.data_ptr<int64_t>();
    const int32_t* te = bin.tile_ent.data_ptr<int32_t>();
    const int32_t* epr = bin.ent_prim.data_ptr<int32_t>();
    const int64_t* pp = bin.prim_ptr.data_ptr<int64_t>();
    const int64_t N = transmats.size(0);
    const int64_t E = bin.tile_ent.numel();
    const int tx_n = (W + TS - 1) / TS;
    const int64_t ntiles = bin.tile_ptr.numel() - 1;
    // Per-entry partial gradients.  Every entry belongs to one tile, and a tile is processed by
    // one thread, so the pixels of a tile accumulate into their layers' entries without races.
    std::vector<T> part(size_t(E) * NPG_PEEL, T(0));
    std::vector<T> tile_bg(size_t(ntiles) * 3, T(0));
    int bad = 0;
    const int nt = num_threads();

#pragma omp parallel for schedule(dynamic, 1) num_threads(nt) reduction(+ : bad) if (ntiles > 1)
    for (int64_t t = 0; t < ntiles; ++t) {
        const int tx = int(t % tx_n), ty = int(t / tx_n);
        const int X0 = tx * TS, Y0 = ty * TS;
        const int X1 = std::min(X0 + TS, W) - 1, Y1 = std::min(Y0 + TS, H) - 1;
        const int64_t q0 = tp[t], q1 = tp[t + 1];
        T bgacc[3] = {T(0), T(0), T(0)};
        for (int py = Y0; py <= Y1; ++py)
            for (int px = X0; px <= X1; ++px) {
                const int64_t pix = int64_t(py) * W + px;
                const int n = std::min(std::max(nlp[pix], 0), K);
                const T xc = T(px) + T(0.5), yc = T(py) + T(0.5);
                T G[K], z[K], u[K], v[K], c[K][3], nm[K][3];
                int32_t id[K], en[K];
                for (int k = 0; k < K; ++k) {
                    G[k] = z[k] = u[k] = v[k] = T(0);
                    for (int ch = 0; ch < 3; ++ch) c[k][ch] = nm[k][ch] = T(0);
                    id[k] = en[k] = -1;
                    if (k >= n) continue;
                    id[k] = idp[K * pix + k];
                    en[k] = lep[K * pix + k];
                    // Cheap consistency checks: the entry exists, belongs to this surfel, and lies in
                    // the (increasing) range of this tile's entries.
                    if (id[k] < 0 || id[k] >= N || en[k] < 0 || en[k] >= E || epr[en[k]] != id[k] || q1 <= q0 ||
                        en[k] < te[q0] || en[k] > te[q1 - 1]) {
                        ++bad;
                        continue;
                    }
                    surfel_intersect(M + 9 * int64_t(id[k]), xc, yc, near_z, u[k], v[k], z[k], G[k]);
                    for (int ch = 0; ch < 3; ++ch) {
                        c[k][ch] = col[3 * int64_t(id[k]) + ch];
                        nm[k][ch] = has_nrm ? nr[3 * int64_t(id[k]) + ch] : T(0);
                    }
                }
                if (bad) continue;
                T dG[K], dz[K], dc[K][3], dn[K][3];
                peel_composite_backward<K>(n, G, z, c, nm, bg, w, gC ? gC + 3 * pix : nullptr,
                                           gT ? gT + (K + 1) * pix : nullptr, gA ? gA + K * pix : nullptr,
                                           gD ? gD + pix : nullptr, gN ? gN + 3 * pix : nullptr, dG, dz, dc, dn,
                                           d_bg ? bgacc : nullptr);
                for (int k = 0; k < n; ++k) {
                    T* dst = part.data() + size_t(en[k]) * NPG_PEEL;
                    const T gu = dG[k] * (-G[k] * u[k]);
                    const T gv = dG[k] * (-G[k] * v[k]);
                    surfel_intersect_backward(M + 9 * int64_t(id[k]), xc, yc, u[k], v[k], gu, gv, dz[k], dst);
                    for (int ch = 0; ch < 3; ++ch) {
                        dst[9 + ch] += dc[k][ch];
                        dst[12 + ch] += dn[k][ch];
                    }
                }
            }
        for (int ch = 0; ch < 3; ++ch) tile_bg[size_t(t) * 3 + ch] = bgacc[ch];
    }
    TORCH_CHECK(bad == 0, "peel backward: ", bad,
                " stored layers do not match the binning (ids / layer entries / n_layers must come from the same "
                "peel_forward call)");
#pragma omp parallel for schedule(static) num_threads(nt) if (N > kMinParallel)
    for (int64_t g = 0; g < N; ++g) {
        T acc[NPG_PEEL];
        for (int j = 0; j < NPG_PEEL; ++j) acc[j] = T(0);
        for (int64_t e = pp[g]; e < pp[g + 1]; ++e)
            for (int j = 0; j < NPG_PEEL; ++j) acc[j] += part[size_t(e) * NPG_PEEL + j];
        for (int j = 0; j < 9; ++j) d_M[9 * g + j] = acc[j];
        for (int j = 0; j < 3; ++j) {
            d_col[3 * g + j] = acc[9 + j];
            if (d_nrm) d_nrm[3 * g + j] = acc[12 + j];
        }
    }
    if (d_bg) {
        for (int ch = 0; ch < 3; ++ch) d_bg[ch] = T(0);
        for (int64_t t = 0; t < ntiles; ++t)
            for (int ch = 0; ch < 3; ++ch) d_bg[ch] += tile_bg[size_t(t) * 3 + ch];
    }
}

template <typename T>
const T* opt_ptr(const Tensor& t) {
    return t.numel() > 0 ? t.data_ptr<T>() : nullptr;
}

std::vector<Tensor> peel_backward(Tensor transmats, Tensor colours, Tensor normals, Tensor background, Tensor ids,
                                  Tensor layer_ent, Tensor n_layers, Tensor tile_ptr, Tensor tile_ent, Tensor ent_prim,
                                  Tensor prim_ptr, int64_t W, int64_t H, int64_t K, double w, double near_z, Tensor gC,
                                  Tensor gT, Tensor gA, Tensor gD, Tensor gN) {
    TORCH_CHECK(K >= 1 && K <= kMaxLayers, "num_layers must be in 1..4");
    Binning bin{tile_ptr, tile_ent, ent_prim, prim_ptr};
    const int64_t N = transmats.size(0);
    check_binning(bin, int(W), int(H), N);
    TORCH_CHECK(ids.numel() == H * W * K && layer_ent.numel() == H * W * K && n_layers.numel() == H * W,
                "ids / layer entries / n_layers do not match the image size");
    auto opt = transmats.options();
    Tensor dM = torch::empty({N, 3, 3}, opt);
    Tensor dcol = torch::empty({N, 3}, opt);
    Tensor dnrm = normals.numel() > 0 ? torch::empty({N, 3}, opt) : torch::empty({0}, opt);
    Tensor dbg = torch::empty({3}, opt);
    AT_DISPATCH_FLOATING_TYPES(transmats.scalar_type(), "peel_backward", [&] {
        using T = scalar_t;
        auto run = [&](auto kk) {
            peel_backward_impl<T, decltype(kk)::value>(
                transmats, colours, normals, background, ids, layer_ent, n_layers, bin, int(W), int(H), T(w),
                T(near_z), opt_ptr<T>(gC), opt_ptr<T>(gT), opt_ptr<T>(gA), opt_ptr<T>(gD), opt_ptr<T>(gN),
                dM.data_ptr<T>(), dcol.data_ptr<T>(), dnrm.numel() > 0 ? dnrm.data_ptr<T>() : nullptr,
                dbg.data_ptr<T>());
        };
        switch (K) {
            case 1: run(std::integral_constant<int, 1>{}); break;
            case 2: run(std::integral_constant<int, 2>{}); break;
            case 3: run(std::integral_constant<int, 3>{}); break;
            default: run(std::integral_constant<int, 4>{}); break;
        }
    });
    return {dM, dcol, dnrm, dbg};
}

// ------------------------------------------------------------------------------------------
// Gaussian splat
// ------------------------------------------------------------------------------------------

/// Per-tile pixel data of the splat, structure of arrays over the TP tile pixels (loaded once
/// per tile), plus the per-pixel accumulators of the passes.  Unused layers and out-of-image
/// pixels get harmless values (SIMD lanes read and discard them): T = 0, D~ = +inf (never
/// counted by layer_index), d_cull = -inf (the depth test fails).
///
/// The depth maxima let a row or an 8-pixel chunk whose pixels all cull the Gaussian (depth >=
/// d_cull: it lies behind an opaque surfel) be skipped without evaluating its lanes.  Skipped
/// lanes would only have added zeros, so every output keeps its bits.
template <typename T>
struct SplatTile {
    alignas(64) T tr[kMaxLayers + 1][TP];  // T_0..T_K
    alignas(64) T da[kMaxLayers - 1][TP];  // D~_1..D~_{K-1}
    alignas(64) T dc[TP];                  // d_cull
    alignas(64) T acc[9][TP];              // per-pixel sums / upstream gradients (per pass)
    T dc_chunk[TP / CH];                   // max d_cull over each 8-pixel chunk (p / CH)
    T dc_row[TS];                          // max d_cull over a tile row
    T dc_tile;                             // max d_cull over the tile
};

template <typename T>
void load_splat_tile(SplatTile<T>& st, const T* trans, const T* dadj, const T* dcull, int K, int W, int X0, int Y0,
                     int X1, int Y1) {
    const T inf = std::numeric_limits<T>::infinity();
    for (int i = 0; i < TP; ++i) {
        for (int k = 0; k <= kMaxLayers; ++k) st.tr[k][i] = T(0);
        for (int k = 0; k < kMaxLayers - 1; ++k) st.da[k][i] = inf;
        st.dc[i] = -inf;
        for (int k = 0; k < 9; ++k) st.acc[k][i] = T(0);
    }
    for (int py = Y0; py <= Y1; ++py)
        for (int px = X0; px <= X1; ++px) {
            const int p = (py - Y0) * TS + (px - X0);
            const int64_t pix = int64_t(py) * W + px;
            for (int k = 0; k <= K; ++k) st.tr[k][p] = trans[(K + 1) * pix + k];
            for (int k = 0; k + 1 < K; ++k) st.da[k][p] = dadj[K * pix + k];
            st.dc[p] = dcull[pix];
        }
    // Maxima that ignore NaN (a NaN d_cull fails the per-pixel test anyway), so the skips are
    // conservative: a skipped row or chunk has no pixel where depth < d_cull.
    for (int c = 0; c < TP / CH; ++c) {
        T m = -inf;
        for (int j = 0; j < CH; ++j) m = st.dc[c * CH + j] > m ? st.dc[c * CH + j] : m;
        st.dc_chunk[c] = m;
    }
    st.dc_tile = -inf;
    for (int r = 0; r < TS; ++r) {
        T m = -inf;
        for (int c = 0; c < TS / CH; ++c) m = st.dc_chunk[r * (TS / CH) + c] > m ? st.dc_chunk[r * (TS / CH) + c] : m;
        st.dc_row[r] = m;
        st.dc_tile = m > st.dc_tile ? m : st.dc_tile;
    }
}

/// Per-Gaussian values, precomputed once per call (not per entry) and gathered into tile order,
/// and the entry's box clipped to the tile.  64 bytes for float: the gather is a visible share
/// of the pass.
template <typename T>
struct GaussEntry {
    T mx, my, a, b, c, op, c0, c1, c2, d, r;  // screen mean, conic, opacity, colour, depth, radius
    // Inclusive pixel ranges of the box (image-clipped; then tile-clipped).  lo > hi: nothing
    // can contribute (invalid, off-screen, or a PD conic with opacity < 1/255).
    int lo, hi, ylo, yhi;
    int32_t rows;  // row py's column range is SplatPre::cols[2 (rows + py)] .. [2 (rows + py) + 1]
};
static_assert(sizeof(GaussEntry<float>) == 64, "one cache line per entry");

/// Row pruning of one Gaussian (the exact per-pixel test is unchanged): alpha >= 1/255 needs
/// q(d) = d^T Q d <= t2 with t2 = 2 ln(255 opacity) when Q is positive definite (then G <= 1);
/// at row offset dy that is a dx interval around -b dy / a.
struct EllipseRows {
    bool ellipse;  // Q positive definite: rows/columns can be pruned
    double t2, inv_a;
};

/// What every splat pass precomputes once per call, kept in tensors so that the forward can hand
/// it to the backward (the backward then skips it: ~a fifth of the forward's kernel time):
/// `entries` holds the GaussEntry<T> of every tile-list position as raw bytes (tile order), `cols`
/// the column range [l, h] (image columns, inclusive; l > h: empty) of every row of every live
/// Gaussian's box, computed once per call and clipped to each tile by tile_row_cols.
struct SplatPre {
    Tensor entries, cols;
};
/// Fills `ge` and `er` for Gaussian g; false if nothing of it can contribute.
template <typename T>
bool precompute_gauss(GaussEntry<T>& ge, EllipseRows& er, int64_t g, const T* mn, const T* cn, const T* op,
                      const T* col, const T* dep, const T* rad, const bool* valid, int W, int H) {
    ge.mx = mn[2 * g];
    ge.my = mn[2 * g + 1];
    ge.a = cn[3 * g];
    ge.b = cn[3 * g + 1];
    ge.c = cn[3 * g + 2];
    ge.op = op[g];
    ge.c0 = col[3 * g];
    ge.c1 = col[3 * g + 1];
    ge.c2 = col[3 * g + 2];
    ge.d = dep[g];
    ge.r = rad[g];
    ge.rows = 0;
    bool live = valid[g] && pixel_range(double(ge.mx), double(ge.r), W, ge.lo, ge.hi) &&
                pixel_range(double(ge.my), double(ge.r), H, ge.ylo, ge.yhi);
    const double a = ge.a, b = ge.b, c = ge.c, o = ge.op;
    er.ellipse = a > 0 && c > 0 && a * c - b * b > 0;
    // PD conic: G <= 1, so alpha <= opacity; nothing contributes when opacity < 1/255.
    if (er.ellipse && !(o * 255.0 >= 1.0 - 1e-6)) live = false;
    // Slack (relative 1e-3 on t2, plus one pixel on each side of the row interval) keeps the
    // pruning conservative against rounding and the exp approximation.
    er.t2 = er.ellipse ? 2.0 * std::log(std::max(255.0 * o, 1.0)) * (1.0 + 1e-3) + 1e-6 : 0.0;
    if (!std::isfinite(er.t2)) er.ellipse = false;
    er.inv_a = er.ellipse ? 1.0 / a : 0.0;
    if (!live) ge.lo = 1, ge.hi = 0, ge.ylo = 1, ge.yhi = 0;
    return live;
}

/// Column ranges of rows ylo..yhi of a live Gaussian: out[2 k], out[2 k + 1] = [l, h] of row
/// ylo + k, the box columns narrowed to the ellipse q(d) <= t2 (l > h: the ellipse misses the
/// row).  Rows are independent, so the loop is one SIMD stream (selects, no branches).
template <typename T>
void fill_rows(const GaussEntry<T>& ge, const EllipseRows& er, int32_t* out) {
    const int n = ge.yhi - ge.ylo + 1;
    if (!er.ellipse) {
        for (int k = 0; k < n; ++k) out[2 * k] = ge.lo, out[2 * k + 1] = ge.hi;
        return;
    }
    const double a = ge.a, b = ge.b, c = ge.c, mx = ge.mx, my = ge.my, t2 = er.t2, ia = er.inv_a;
    const double lo = ge.lo, hi = ge.hi;
    const int y0 = ge.ylo;
#pragma omp simd
    for (int k = 0; k < n; ++k) {
        const double dy = (double(y0 + k) + 0.5) - my;
        const double D = b * b * dy * dy - a * (c * dy * dy - t2);  // (b dy)^2 - a (c dy^2 - t2)
        const bool in = D >= 0;
        const double sq = std::sqrt(in ? D : 0.0);
        const double xm = mx - b * dy * ia - 0.5;  // pixel index of the centre
        const double x0 = std::ceil(xm - sq * ia) - 1.0, x1 = std::floor(xm + sq * ia) + 1.0;
        const double l = x0 > lo ? (x0 > hi ? hi + 1.0 : x0) : lo;  // in [lo, hi + 1]
        const double h = x1 < hi ? (x1 < l ? l - 1.0 : x1) : hi;    // in [l - 1, hi]
        out[2 * k] = in ? int(l) : 1;
        out[2 * k + 1] = in ? int(h) : 0;
    }
}

/// Per-Gaussian values for every tile-list position q (tile-major), so that a tile reads its
/// Gaussians sequentially instead of gathering them from all over memory (memory ~ entries;
/// measured: gathering through the entry lists instead makes the splat 1.2x slower), and the
/// row table.
template <typename T>
SplatPre precompute_all(const T* mn, const T* cn, const T* op, const T* col, const T* dep, const T* rad,
                        const bool* valid, int64_t M, int W, int H, const Binning& bin, int nt,
                        const at::TensorOptions& opt) {
    std::vector<GaussEntry<T>> pre(static_cast<size_t>(M));
    std::vector<EllipseRows> ell(static_cast<size_t>(M));
#pragma omp parallel for schedule(static) num_threads(nt) if (M > kMinParallel)
    for (int64_t g = 0; g < M; ++g)
        precompute_gauss(pre[size_t(g)], ell[size_t(g)], g, mn, cn, op, col, dep, rad, valid, W, H);
    // The rows' column ranges: an entry used to solve the ellipse per row in each of the ~3 tiles
    // a Gaussian meets; the tiles of one row share the answer.
    int64_t n = 0;
    for (int64_t g = 0; g < M; ++g) {
        GaussEntry<T>& ge = pre[size_t(g)];
        if (ge.lo > ge.hi) continue;
        ge.rows = int32_t(n - ge.ylo);
        n += int64_t(ge.yhi - ge.ylo + 1);
        TORCH_CHECK(n < (int64_t(1) << 30), "gaussian_splat: the Gaussians' screen boxes cover more than 2^30 rows "
                    "in all; render at a lower resolution or with fewer Gaussians");
    }
    SplatPre out;
    out.cols = torch::empty({2 * n}, opt.dtype(torch::kInt32));
    int32_t* rc = out.cols.data_ptr<int32_t>();
#pragma omp parallel for schedule(static) num_threads(nt) if (M > kMinParallel)
    for (int64_t g = 0; g < M; ++g) {
        const GaussEntry<T>& ge = pre[size_t(g)];
        if (ge.lo <= ge.hi) fill_rows(ge, ell[size_t(g)], rc + 2 * (int64_t(ge.rows) + ge.ylo));
    }
    const int64_t E = bin.tile_ent.numel();
    const int32_t* te = bin.tile_ent.data_ptr<int32_t>();
    const int32_t* epr = bin.ent_prim.data_ptr<int32_t>();
    out.entries = torch::empty({E * int64_t(sizeof(GaussEntry<T>))}, opt.dtype(at::kByte));
    GaussEntry<T>* by_q = reinterpret_cast<GaussEntry<T>*>(out.entries.data_ptr<uint8_t>());
#pragma omp parallel for schedule(static) num_threads(nt) if (E > kMinParallel)
    for (int64_t q = 0; q < E; ++q) by_q[q] = pre[size_t(epr[te[q]])];
    return out;
}

/// The handed-over precompute if it is one for these entries (else a new one), and typed
/// views of it.
template <typename T>
SplatPre reuse_or_precompute(const SplatPre& given, const T* mn, const T* cn, const T* op, const T* col,
                             const T* dep, const T* rad, const bool* valid, int64_t M, int W, int H,
                             const Binning& bin, int nt, const at::TensorOptions& opt) {
    const int64_t E = bin.tile_ent.numel();
    if (given.entries.defined() && given.entries.numel() > 0) {
        TORCH_CHECK(given.entries.scalar_type() == at::kByte &&
                        given.entries.numel() == E * int64_t(sizeof(GaussEntry<T>)) && given.entries.is_contiguous() &&
                        given.cols.defined() && given.cols.scalar_type() == torch::kInt32 && given.cols.is_contiguous(),
                    "splat_backward: the forward's precompute (entries, cols) does not belong to this binning");
        return given;
    }
    return precompute_all<T>(mn, cn, op, col, dep, rad, valid, M, W, H, bin, nt, opt);
}

/// The entry of Gaussian `src` in tile [X0, X1] x [Y0, Y1]: false if nothing can contribute
/// (also when it lies behind d_cull at every pixel of the tile: dc_max is the tile's maximum).
template <typename T>
inline bool load_gauss(GaussEntry<T>& ge, const GaussEntry<T>& src, int X0, int Y0, int X1, int Y1, T dc_max) {
    if (!(src.d < dc_max)) return false;
    ge = src;
    ge.lo = std::max(ge.lo, X0);
    ge.hi = std::min(ge.hi, X1);
    ge.ylo = std::max(ge.ylo, Y0);
    ge.yhi = std::min(ge.yhi, Y1);
    return ge.lo <= ge.hi && ge.ylo <= ge.yhi;
}

/// Tile-local column range [l, h] of row py of entry `ge` (clipped to the tile [X0, X1]) from
/// the row table (the box columns narrowed to the ellipse, then to the tile).  False if empty.
template <typename T>
inline bool tile_row_cols(const GaussEntry<T>& ge, const int32_t* rc, int py, int X0, int& l, int& h) {
    const int32_t* lh = rc + 2 * (int64_t(ge.rows) + py);
    l = std::max(int(lh[0]), ge.lo) - X0;
    h = std::min(int(lh[1]), ge.hi) - X0;
    return l <= h;
}

/// Prefetches the row-table entries of tile-list position q + 4: the table is in Gaussian
/// order and the entries in tile order, so each entry's first row lookup would otherwise wait on
/// memory (measured: a fifth of the backward).
template <typename T>
inline void prefetch_rows(const GaussEntry<T>* pre, int64_t q, int64_t qend, const int32_t* rc, int Y0) {
#if defined(__GNUC__)
    constexpr int64_t kAhead = 4;
    if (q + kAhead < qend) {
        const GaussEntry<T>& n = pre[q + kAhead];
        if (n.lo <= n.hi) __builtin_prefetch(rc + 2 * (int64_t(n.rows) + std::max(Y0, n.ylo)));
    }
#endif
}

// One SIMD lane of the splat passes: tile-local pixel p = base + j of an 8-pixel chunk of a
// tile row (dy is the row offset).  Evaluates the offset d = x - mean exactly as the contract
// (x = i + 0.5), alpha, the layer transmittance t_s and the contribution test (|d|_inf <= r,
// alpha >= 1/255, depth < d_cull, column in [l, h]).  Everything is unconditional (bitwise &,
// selects): each chunk is one masked SIMD stream; per-Gaussian values are local scalars.
#define SPLAT_LANE(g, j)                                                                            \
    const int lx_ = c0 + (j);                                                                       \
    const int p = base + lx_;                                                                       \
    const T dx = (T(X0 + lx_) + T(0.5)) - (g).mx;                                                   \
    const T G = exp_fast(gauss_power((g).a, (g).b, (g).c, dx, dy));                              \
    const T alpha = (g).op * G;                                                                     \
    const int m = layer_index(st.da[0][p], st.da[1][p], st.da[2][p], (g).d);                        \
    const T tv0 = st.tr[0][p], tv1 = st.tr[1][p], tv2 = st.tr[2][p], tv3 = st.tr[3][p];             \
    const T ts = m == 0 ? tv0 : (m == 1 ? tv1 : (m == 2 ? tv2 : tv3));                              \
    const bool ok = (lx_ >= l) & (lx_ <= h) & (std::abs(dx) <= (g).r) & (alpha >= thr) &           \
                    ((g).d < st.dc[p])

// Rows of the entry's box with |dy| <= r, a non-empty column range [l, h] and some pixel that
// does not cull the Gaussian, and the 8-pixel chunks c0 of the tile row that meet [l, h] and
// hold such a pixel (the body of the macro is the chunk; py, dy, l, h, base and c0 are in scope;
// st and the row table rc must be).
#define SPLAT_FOR_CHUNKS(g)                                                                         \
    for (int py = (g).ylo, l = 0, h = -1; py <= (g).yhi; ++py)                                      \
        if (const T dy = (T(py) + T(0.5)) - (g).my; !((g).d < st.dc_row[py - Y0]) ||                \
            !(std::abs(dy) <= (g).r) || !tile_row_cols((g), rc, py, X0, l, h)) {                    \
        } else                                                                                      \
            for (int c0 = (l / CH) * CH, base = (py - Y0) * TS; c0 <= h; c0 += CH)                  \
                if (!((g).d < st.dc_chunk[(base + c0) / CH])) {                                     \
                } else

template <typename T>
void splat_forward_impl(const Tensor& means2d, const Tensor& conics, const Tensor& opac, const Tensor& colours,
                        const Tensor& depths, const Tensor& radii, const Tensor& trans, const Tensor& dadj,
                        const Tensor& dcull, const bool* valid, int W, int H, int K, bool want_score,
                        const Binning& bin, T* o_col, T* o_w, T* o_score, SplatPre& sp) {
    const T *mn = means2d.data_ptr<T>(), *cn = conics.data_ptr<T>(), *op = opac.data_ptr<T>(),
            *col = colours.data_ptr<T>(), *dep = depths.data_ptr<T>(), *rad = radii.data_ptr<T>();
    const T *tr = trans.data_ptr<T>(), *da = dadj.data_ptr<T>(), *dc = dcull.data_ptr<T>();
    const int64_t* tp = bin.tile_ptr.data_ptr<int64_t>();
    const int32_t* te = bin.tile_ent.data_ptr<int32_t>();
    const int32_t* epr = bin.ent_prim.data_ptr<int32_t>();
    const int64_t* pp = bin.prim_ptr.data_ptr<int64_t>();
    const int64_t M = means2d.size(0);
    const int64_t E = bin.tile_ent.numel();
    const int tx_n = (W + TS - 1) / TS;
    const int64_t ntiles = bin.tile_ptr.numel() - 1;
    std::vector<T> part_score(want_score ? size_t(E) : 0);
    const int nt = num_threads();
    sp = precompute_all<T>(mn, cn, op, col, dep, rad, valid, M, W, H, bin, nt, means2d.options());
    const GaussEntry<T>* pre = reinterpret_cast<const GaussEntry<T>*>(sp.entries.data_ptr<uint8_t>());
    const int32_t* rc = sp.cols.data_ptr<int32_t>();

#pragma omp parallel num_threads(nt) if (ntiles > 1)
    {
        std::unique_ptr<SplatTile<T>> stp(new SplatTile<T>);  // per thread, reused across tiles
        SplatTile<T>& st = *stp;
        T* aw = st.acc[0];
        T* ac0 = st.acc[1];
        T* ac1 = st.acc[2];
        T* ac2 = st.acc[3];
#pragma omp for schedule(dynamic, 1)
        for (int64_t t = 0; t < ntiles; ++t) {
            const int tx = int(t % tx_n), ty = int(t / tx_n);
            const int X0 = tx * TS, Y0 = ty * TS;
            const int X1 = std::min(X0 + TS, W) - 1, Y1 = std::min(Y0 + TS, H) - 1;
            // Thread-local copy: a shared variable would be read through the OpenMP data
            // pointer inside the lane loop and block its vectorisation.
            const T thr = T(kMinAlpha);
            load_splat_tile(st, tr, da, dc, K, W, X0, Y0, X1, Y1);
            for (int64_t q = tp[t]; q < tp[t + 1]; ++q) {
                prefetch_rows(pre, q, tp[t + 1], rc, Y0);
                GaussEntry<T> g;
                if (!load_gauss(g, pre[q], X0, Y0, X1, Y1, st.dc_tile)) continue;
                SPLAT_FOR_CHUNKS(g) {
#pragma omp simd
                    for (int j = 0; j < CH; ++j) {
                        SPLAT_LANE(g, j);
                        const T wv = ok ? alpha * ts : T(0);
                        aw[p] += wv;
                        ac0[p] += wv * g.c0;
                        ac1[p] += wv * g.c1;
                        ac2[p] += wv * g.c2;
                    }
                }
            }
            for (int py = Y0; py <= Y1; ++py)
                for (int px = X0; px <= X1; ++px) {
                    const int p = (py - Y0) * TS + (px - X0);
                    const int64_t pix = int64_t(py) * W + px;
                    o_col[3 * pix] = ac0[p];
                    o_col[3 * pix + 1] = ac1[p];
                    o_col[3 * pix + 2] = ac2[p];
                    o_w[pix] = aw[p];
                }
            if (!want_score) continue;
            // Contribution score: max over pixels of max_ch|c| alpha t_s / (1 + W_G).
            for (int i = 0; i < TP; ++i) aw[i] = T(1) + aw[i];
            for (int64_t q = tp[t]; q < tp[t + 1]; ++q) {
                prefetch_rows(pre, q, tp[t + 1], rc, Y0);
                GaussEntry<T> g;
                T best = T(0);
                if (load_gauss(g, pre[q], X0, Y0, X1, Y1, st.dc_tile)) {
                    const T cm = std::max(std::abs(g.c0), std::max(std::abs(g.c1), std::abs(g.c2)));
                    SPLAT_FOR_CHUNKS(g) {
                        T bm = T(0);
#pragma omp simd reduction(max : bm)
                        for (int j = 0; j < CH; ++j) {
                            SPLAT_LANE(g, j);
                            const T s = ok ? cm * (alpha * ts) / aw[p] : T(0);
                            bm = s > bm ? s : bm;
                        }
                        best = bm > best ? bm : best;
                    }
                }
                part_score[size_t(te[q])] = best;
            }
        }
    }
    if (want_score) {
#pragma omp parallel for schedule(static) num_threads(nt) if (M > kMinParallel)
        for (int64_t g = 0; g < M; ++g) {
            T s = T(0);
            for (int64_t e = pp[g]; e < pp[g + 1]; ++e) s = std::max(s, part_score[size_t(e)]);
            o_score[g] = s;
        }
    }
}

template <typename T>
void splat_backward_impl(const Tensor& means2d, const Tensor& conics, const Tensor& opac, const Tensor& colours,
                         const Tensor& depths, const Tensor& radii, const Tensor& trans, const Tensor& dadj,
                         const Tensor& dcull, const bool* valid, int W, int H, int K, const Binning& bin,
                         const T* gC, const T* gW, T* d_mn, T* d_cn, T* d_op, T* d_col, T* d_tr,
                         const SplatPre& given) {
    const T *mn = means2d.data_ptr<T>(), *cn = conics.data_ptr<T>(), *op = opac.data_ptr<T>(),
            *col = colours.data_ptr<T>(), *dep = depths.data_ptr<T>(), *rad = radii.data_ptr<T>();
    const T *tr = trans.data_ptr<T>(), *da = dadj.data_ptr<T>(), *dc = dcull.data_ptr<T>();
    const int64_t* tp = bin.tile_ptr.data_ptr<int64_t>();
    const int32_t* te = bin.tile_ent.data_ptr<int32_t>();
    const int32_t* epr = bin.ent_prim.data_ptr<int32_t>();
    const int64_t* pp = bin.prim_ptr.data_ptr<int64_t>();
    const int64_t M = means2d.size(0);
    const int64_t E = bin.tile_ent.numel();
    const int tx_n = (W + TS - 1) / TS;
    const int64_t ntiles = bin.tile_ptr.numel() - 1;
    std::vector<T> part(size_t(E) * NPG_SPLAT);
    const int nt = num_threads();
    const SplatPre sp = reuse_or_precompute<T>(given, mn, cn, op, col, dep, rad, valid, M, W, H, bin, nt,
                                                means2d.options());
    const GaussEntry<T>* pre = reinterpret_cast<const GaussEntry<T>*>(sp.entries.data_ptr<uint8_t>());
    const int32_t* rc = sp.cols.data_ptr<int32_t>();

#pragma omp parallel num_threads(nt) if (ntiles > 1)
    {
        std::unique_ptr<SplatTile<T>> stp(new SplatTile<T>);
        SplatTile<T>& st = *stp;
        // Per-pixel upstream gradients dL/dC_G, dL/dW_G, and the dL/dT_0..3 accumulators.
        T* g0 = st.acc[0];
        T* g1 = st.acc[1];
        T* g2 = st.acc[2];
        T* gw = st.acc[3];
        T* q0 = st.acc[4];
        T* q1 = st.acc[5];
        T* q2 = st.acc[6];
        T* q3 = st.acc[7];
#pragma omp for schedule(dynamic, 1)
        for (int64_t t = 0; t < ntiles; ++t) {
            const int tx = int(t % tx_n), ty = int(t / tx_n);
            const int X0 = tx * TS, Y0 = ty * TS;
            const int X1 = std::min(X0 + TS, W) - 1, Y1 = std::min(Y0 + TS, H) - 1;
            const T thr = T(kMinAlpha);  // thread-local (see splat_forward_impl)
            load_splat_tile(st, tr, da, dc, K, W, X0, Y0, X1, Y1);
            for (int py = Y0; py <= Y1; ++py)
                for (int px = X0; px <= X1; ++px) {
                    const int p = (py - Y0) * TS + (px - X0);
                    const int64_t pix = int64_t(py) * W + px;
                    if (gC) {
                        g0[p] = gC[3 * pix];
                        g1[p] = gC[3 * pix + 1];
                        g2[p] = gC[3 * pix + 2];
                    }
                    if (gW) gw[p] = gW[pix];
                }
            for (int64_t q = tp[t]; q < tp[t + 1]; ++q) {
                prefetch_rows(pre, q, tp[t + 1], rc, Y0);
                GaussEntry<T> g;
                // Per-lane partial sums over the entry, reduced once at the end (a horizontal
                // reduction per chunk would cost more than the lane maths).
                alignas(64) T acc[NPG_SPLAT][CH];
                for (int k = 0; k < NPG_SPLAT; ++k)
                    for (int j = 0; j < CH; ++j) acc[k][j] = T(0);
                bool hit = false;  // some chunk was evaluated
                if (load_gauss(g, pre[q], X0, Y0, X1, Y1, st.dc_tile)) {
                    SPLAT_FOR_CHUNKS(g) {
                        hit = true;
#pragma omp simd
                        for (int j = 0; j < CH; ++j) {
                            SPLAT_LANE(g, j);
                            T d_mx, d_my, d_a, d_b, d_c, d_op, d_c0, d_c1, d_c2, d_t;
                            splat_pair_grad(g.a, g.b, g.c, dx, dy, G, alpha, ts, g.c0, g.c1, g.c2, g0[p], g1[p],
                                            g2[p], gw[p], d_mx, d_my, d_a, d_b, d_c, d_op, d_c0, d_c1, d_c2, d_t);
                            acc[0][j] += ok ? d_mx : T(0);
                            acc[1][j] += ok ? d_my : T(0);
                            acc[2][j] += ok ? d_a : T(0);
                            acc[3][j] += ok ? d_b : T(0);
                            acc[4][j] += ok ? d_c : T(0);
                            acc[5][j] += ok ? d_op : T(0);
                            acc[6][j] += ok ? d_c0 : T(0);
                            acc[7][j] += ok ? d_c1 : T(0);
                            acc[8][j] += ok ? d_c2 : T(0);
                            // Load, add, store every lane: written as `q[p] += m == k ? dT : 0`, gcc
                            // emits AVX-512 masked stores, which the next entry's loads of the same
                            // pixels cannot forward from (measured: the backward 1.15x slower).
                            const T dT = ok ? d_t : T(0);
                            const T e0 = m == 0 ? dT : T(0), e1 = m == 1 ? dT : T(0), e2 = m == 2 ? dT : T(0),
                                    e3 = m == 3 ? dT : T(0);
                            const T v0 = q0[p], v1 = q1[p], v2 = q2[p], v3 = q3[p];
                            q0[p] = v0 + e0;
                            q1[p] = v1 + e1;
                            q2[p] = v2 + e2;
                            q3[p] = v3 + e3;
                        }
                    }
                }
                // part starts zeroed: an entry without evaluated lanes (its ellipse misses the tile
                // or d_cull hides it there) skips its 9 reductions.
                if (!hit) continue;
                T* dst = part.data() + size_t(te[q]) * NPG_SPLAT;
                for (int k = 0; k < NPG_SPLAT; ++k) dst[k] = lane_sum<T, CH>(acc[k]);
            }
            if (d_tr) {
                for (int py = Y0; py <= Y1; ++py)
                    for (int px = X0; px <= X1; ++px) {
                        const int p = (py - Y0) * TS + (px - X0);
                        const int64_t pix = int64_t(py) * W + px;
                        for (int k = 0; k <= K; ++k) d_tr[(K + 1) * pix + k] = st.acc[4 + k][p];
                    }
            }
        }
    }
#pragma omp parallel for schedule(static) num_threads(nt) if (M > kMinParallel)
    for (int64_t g = 0; g < M; ++g) {
        T acc[NPG_SPLAT];
        for (int j = 0; j < NPG_SPLAT; ++j) acc[j] = T(0);
        for (int64_t e = pp[g]; e < pp[g + 1]; ++e)
            for (int j = 0; j < NPG_SPLAT; ++j) acc[j] += part[size_t(e) * NPG_SPLAT + j];
        d_mn[2 * g] = acc[0];
        d_mn[2 * g + 1] = acc[1];
        d_cn[3 * g] = acc[2];
        d_cn[3 * g + 1] = acc[3];
        d_cn[3 * g + 2] = acc[4];
        d_op[g] = acc[5];
        d_col[3 * g] = acc[6];
        d_col[3 * g + 1] = acc[7];
        d_col[3 * g + 2] = acc[8];
    }
}

std::vector<Tensor> splat_forward(Tensor means2d, Tensor conics, Tensor opac, Tensor colours, Tensor depths,
                                  Tensor radii, Tensor valid, Tensor trans, Tensor dadj, Tensor dcull, bool score,
                                  bool keep) {
    const int64_t H = trans.size(0), W = trans.size(1), K = trans.size(2) - 1;
    TORCH_CHECK(K >= 1 && K <= kMaxLayers, "trans must have 2..5 channels (K = 1..4 layers)");
    const int64_t M = means2d.size(0);
    auto opt = means2d.options();
    Tensor o_col = torch::empty({H, W, 3}, opt);
    Tensor o_w = torch::empty({H, W}, opt);
    Tensor o_score = score ? torch::empty({M}, opt) : torch::empty({0}, opt);
    Binning bin;
    SplatPre sp;
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "splat_forward", [&] {
        bin = bin_boxes<scalar_t>(means2d.data_ptr<scalar_t>(), radii.data_ptr<scalar_t>(), 1, 0,
                                  valid.data_ptr<bool>(), M, int(W), int(H));
        splat_forward_impl<scalar_t>(means2d, conics, opac, colours, depths, radii, trans, dadj, dcull,
                                     valid.data_ptr<bool>(), int(W), int(H), int(K), score, bin, o_col.data_ptr<scalar_t>(),
                                     o_w.data_ptr<scalar_t>(), score ? o_score.data_ptr<scalar_t>() : nullptr, sp);
    });
    if (!keep) sp = SplatPre{torch::empty({0}, opt.dtype(at::kByte)), torch::empty({0}, opt.dtype(torch::kInt32))};
    return {o_col, o_w, o_score, bin.tile_ptr, bin.tile_ent, bin.ent_prim, bin.prim_ptr, sp.entries, sp.cols};
}

std::vector<Tensor> splat_backward(Tensor means2d, Tensor conics, Tensor opac, Tensor colours, Tensor depths,
                                   Tensor radii, Tensor valid, Tensor trans, Tensor dadj, Tensor dcull, Tensor tile_ptr,
                                   Tensor tile_ent, Tensor ent_prim, Tensor prim_ptr, Tensor gC, Tensor gW,
                                   bool trans_grad, std::optional<Tensor> pre_entries, std::optional<Tensor> pre_cols) {
    const int64_t H = trans.size(0), W = trans.size(1), K = trans.size(2) - 1;
    TORCH_CHECK(K >= 1 && K <= kMaxLayers, "trans must have 2..5 channels (K = 1..4 layers)");
    const int64_t M = means2d.size(0);
    Binning bin{tile_ptr, tile_ent, ent_prim, prim_ptr};
    check_binning(bin, int(W), int(H), M);
    auto opt = means2d.options();
    Tensor d_mn = torch::empty({M, 2}, opt), d_cn = torch::empty({M, 3}, opt), d_op = torch::empty({M}, opt),
           d_col = torch::empty({M, 3}, opt);
    Tensor d_tr = trans_grad ? torch::empty({H, W, K + 1}, opt) : torch::empty({0}, opt);
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "splat_backward", [&] {
        splat_backward_impl<scalar_t>(means2d, conics, opac, colours, depths, radii, trans, dadj, dcull,
                                      valid.data_ptr<bool>(), int(W), int(H), int(K), bin, opt_ptr<scalar_t>(gC), opt_ptr<scalar_t>(gW),
                                      d_mn.data_ptr<scalar_t>(), d_cn.data_ptr<scalar_t>(),
                                      d_op.data_ptr<scalar_t>(), d_col.data_ptr<scalar_t>(),
                                      trans_grad ? d_tr.data_ptr<scalar_t>() : nullptr,
                                      SplatPre{pre_entries.value_or(Tensor()), pre_cols.value_or(Tensor())});
    });
    return {d_mn, d_cn, d_op, d_col, d_tr};
}

}  // namespace

// DP-GES surfel peel and sort-free Gaussian splat (CPU/OpenMP), forward and backward.
// Called as torch.ops.dpges_peel_splat.<op>(...) (positional arguments; schemas inferred from the C++ types).
TORCH_LIBRARY(dpges_peel_splat, m) {
    // peel_forward(transmats, colours, eps, means2d, radii, valid, normals, background, W, H, K, w, near, maps)
    //   -> [color, trans, alphas, ids, depths, depths_adj, d_cull, n_layers, depth, normal, layer_ent, tile_ptr,
    //       tile_ent, ent_prim, prim_ptr]
    m.def("peel_forward", &peel_forward);
    // peel_backward(transmats, colours, normals, background, ids, layer_ent, n_layers, tile_ptr, tile_ent, ent_prim,
    //               prim_ptr, W, H, K, w, near, gC, gT, gA, gD, gN) -> [d_transmats, d_colours, d_normals,
    //               d_background] (empty gradient tensors mean zero)
    m.def("peel_backward", &peel_backward);
    // splat_forward(means2d, conics, opacities, colours, depths, radii, valid, trans, depths_adj, d_cull, score,
    //               keep=False) -> [color, weight, score, tile_ptr, tile_ent, ent_prim, prim_ptr, pre_entries,
    //               pre_cols] (the last two, for splat_backward, empty unless keep)
    m.def("splat_forward(Tensor means2d, Tensor conics, Tensor opacities, Tensor colours, Tensor depths, "
          "Tensor radii, Tensor valid, Tensor trans, Tensor depths_adj, Tensor d_cull, bool score, "
          "bool keep=False) -> Tensor[]", &splat_forward);
    // splat_backward(means2d, conics, opacities, colours, depths, radii, valid, trans, depths_adj, d_cull, tile_ptr,
    //                tile_ent, ent_prim, prim_ptr, gC, gW, trans_grad, pre_entries=None, pre_cols=None)
    //   -> [d_means2d, d_conics, d_opacities, d_colours, d_trans]; without the forward's precompute it
    //   computes it again (same values)
    m.def("splat_backward(Tensor means2d, Tensor conics, Tensor opacities, Tensor colours, Tensor depths, "
          "Tensor radii, Tensor valid, Tensor trans, Tensor depths_adj, Tensor d_cull, Tensor tile_ptr, "
          "Tensor tile_ent, Tensor ent_prim, Tensor prim_ptr, Tensor gC, Tensor gW, bool trans_grad, "
          "Tensor? pre_entries=None, Tensor? pre_cols=None) -> Tensor[]", &splat_backward);
    m.def("tile_size", []() -> int64_t { return TS; });
    DPGES_THREAD_OPS(m);
    m.def("exp_fast", [](const Tensor& x) -> Tensor {
        // The kernels' inline exp, exposed for the accuracy test.
        Tensor xc = x.contiguous();
        Tensor y = torch::empty_like(xc);
        AT_DISPATCH_FLOATING_TYPES(xc.scalar_type(), "exp_fast", [&] {
            const scalar_t* a = xc.data_ptr<scalar_t>();
            scalar_t* b = y.data_ptr<scalar_t>();
            for (int64_t i = 0; i < xc.numel(); ++i) b[i] = exp_fast(a[i]);
        });
        return y;
    });
}
