// CPU/OpenMP launcher of the sorted 2DGS rasterizer (stage A, METHOD.md §8.1).
// The maths is in raster2dgs_math.h; this file does binning, the tile loops and the reductions.
//
// Binning: each valid primitive g gets the integer pixel box of centres inside
// |x - m_x| <= rx, |y - m_y| <= ry (rx, ry given, already widened for the low-pass filter),
// clipped to the image.  Primitives are sorted once by (centre depth, index) and appended to
// every 16x16 tile their box touches, so each tile list is sorted; the box test per pixel keeps
// the result independent of the tiling.  One OpenMP task per tile, pixels of a tile are owned
// by it (no races on per-pixel outputs).  Per-primitive results (gradients, statistics) are
// written per (tile, primitive) pair and reduced per primitive in a fixed order, so the output
// is deterministic whatever the thread count.
//
// Forward -> backward hand-over: per (tile, primitive) pair the forward records which tile rows
// had a blended fragment (``pair_rows``, bit r = row r).  Only blended fragments have a gradient
// (a fragment at or before a pixel's last blended position is blended iff it exists), so the
// backward evaluates only those rows and skips the pairs without any: the skipped work adds
// exact zeros, and the gradients are bit-identical to evaluating everything (which the backward
// still does when pair_rows is not given).
#include "dpges_torch.h"

#include <algorithm>
#if defined(__SSE__)
#include <xmmintrin.h>
#endif
#include <cstdint>
#include <numeric>
#include <optional>
#include <vector>

#include "depth_sort.h"
#include "raster2dgs_math.h"
#include "vector_math.h"  // lane_sum (exp_fast comes through raster2dgs_math.h)


namespace {

using dpges::r2::Fragment;
using dpges::r2::kGrad;
using dpges::r2::kTile;
using dpges::r2::PixelBwdIn;
using dpges::r2::PixelFwd;
using dpges::r2::kGM;
using dpges::r2::kGC;
using dpges::r2::kGO;
using dpges::r2::kGMean;
using dpges::r2::kGN;

// Flush denormals to zero (FTZ + DAZ) while a tile is processed, restoring the caller's mode
// after.  Lanes outside a primitive's disc carry tiny values (exp_fast stops at 1.6e-38, and
// products of it go lower) that are discarded by selects but would otherwise run through the
// slow denormal path (measured 2.5x on the backward, with libm's exp).  Only values below
// ~1e-38 (float) / 1e-308 (double) are affected.
struct FlushDenormals {
#if defined(__SSE__)
  unsigned int saved;
  FlushDenormals() : saved(_mm_getcsr()) { _mm_setcsr(saved | 0x8040u); }
  ~FlushDenormals() { _mm_setcsr(saved); }
#endif
};

void check_cpu_contig(const torch::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// ---------------------------------------------------------------------------------------------
// Binning
// ---------------------------------------------------------------------------------------------

template <typename T>
std::vector<torch::Tensor> bin_impl(const torch::Tensor& means2d, const torch::Tensor& half, const torch::Tensor& depths,
                                    const torch::Tensor& valid, int64_t W, int64_t H) {
  const int64_t N = means2d.size(0);
  const T* m = means2d.data_ptr<T>();
  const T* r = half.data_ptr<T>();
  const T* d = depths.data_ptr<T>();
  const bool* ok = valid.data_ptr<bool>();
  auto opt_i = torch::TensorOptions().dtype(torch::kInt32);
  torch::Tensor boxes = torch::empty({N, 4}, opt_i);
  int32_t* bx = boxes.data_ptr<int32_t>();
  const int64_t tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  const int64_t n_tiles = tiles_x * tiles_y;

  std::vector<int32_t> order;
  order.reserve(N);
  std::vector<int64_t> n_pairs_of(N, 0);
  for (int64_t i = 0; i < N; ++i) {
    int32_t* b = bx + 4 * i;
    b[0] = 0, b[1] = -1, b[2] = 0, b[3] = -1;  // empty
    if (!ok[i]) continue;
    // Pixel centres i + 0.5 in [m - r, m + r]  <=>  ceil(m - r - 0.5) <= i <= floor(m + r - 0.5).
    const T lo_x = std::ceil(m[2 * i] - r[2 * i] - T(0.5)), hi_x = std::floor(m[2 * i] + r[2 * i] - T(0.5));
    const T lo_y = std::ceil(m[2 * i + 1] - r[2 * i + 1] - T(0.5)),
            hi_y = std::floor(m[2 * i + 1] + r[2 * i + 1] - T(0.5));
    const T x0 = std::max(lo_x, T(0)), x1 = std::min(hi_x, T(W - 1));
    const T y0 = std::max(lo_y, T(0)), y1 = std::min(hi_y, T(H - 1));
    if (!(x0 <= x1 && y0 <= y1)) continue;  // also false for NaN
    b[0] = int32_t(x0), b[1] = int32_t(x1), b[2] = int32_t(y0), b[3] = int32_t(y1);
    order.push_back(int32_t(i));
    n_pairs_of[i] = int64_t(b[1] / kTile - b[0] / kTile + 1) * int64_t(b[3] / kTile - b[2] / kTile + 1);
  }
  dpges::sort_by_depth(order, d);

  std::vector<int64_t> tile_count(n_tiles + 1, 0);
  for (int32_t i : order) {
    const int32_t* b = bx + 4 * i;
    for (int32_t ty = b[2] / kTile; ty <= b[3] / kTile; ++ty)
      for (int32_t tx = b[0] / kTile; tx <= b[1] / kTile; ++tx) tile_count[ty * tiles_x + tx + 1] += 1;
  }
  std::partial_sum(tile_count.begin(), tile_count.end(), tile_count.begin());
  const int64_t P = tile_count[n_tiles];
  TORCH_CHECK(P < (int64_t(1) << 31), "raster2dgs: too many (tile, primitive) pairs: ", P);

  torch::Tensor tile_off = torch::empty({n_tiles + 1}, opt_i);
  torch::Tensor tile_prims = torch::empty({P}, opt_i);
  torch::Tensor prim_off = torch::empty({N + 1}, opt_i);
  torch::Tensor prim_pairs = torch::empty({P}, opt_i);
  int32_t* to = tile_off.data_ptr<int32_t>();
  int32_t* tp = tile_prims.data_ptr<int32_t>();
  int32_t* po = prim_off.data_ptr<int32_t>();
  int32_t* pp = prim_pairs.data_ptr<int32_t>();
  for (int64_t t = 0; t <= n_tiles; ++t) to[t] = int32_t(tile_count[t]);
  po[0] = 0;
  for (int64_t i = 0; i < N; ++i) po[i + 1] = po[i] + int32_t(n_pairs_of[i]);

  std::vector<int64_t> cursor(tile_count.begin(), tile_count.end() - 1);
  for (int32_t i : order) {  // in sorted order, so every tile list is sorted
    const int32_t* b = bx + 4 * i;
    int32_t k = po[i];
    for (int32_t ty = b[2] / kTile; ty <= b[3] / kTile; ++ty)
      for (int32_t tx = b[0] / kTile; tx <= b[1] / kTile; ++tx) {
        const int64_t pos = cursor[ty * tiles_x + tx]++;
        tp[pos] = i;
        pp[k++] = int32_t(pos);
      }
  }
  return {boxes, tile_off, tile_prims, prim_off, prim_pairs};
}

std::vector<torch::Tensor> bin(torch::Tensor means2d, torch::Tensor half, torch::Tensor depths, torch::Tensor valid,
                               int64_t W, int64_t H) {
  check_cpu_contig(means2d, "means2d");
  check_cpu_contig(half, "half extents");
  check_cpu_contig(depths, "depths");
  check_cpu_contig(valid, "valid");
  TORCH_CHECK(valid.scalar_type() == torch::kBool, "valid must be bool");
  if (means2d.scalar_type() == torch::kDouble) return bin_impl<double>(means2d, half, depths, valid, W, H);
  TORCH_CHECK(means2d.scalar_type() == torch::kFloat, "raster2dgs: float32 or float64 only");
  return bin_impl<float>(means2d, half, depths, valid, W, H);
}

// ---------------------------------------------------------------------------------------------
// Per-row fragment evaluation (shared by forward and backward)
// ---------------------------------------------------------------------------------------------

struct TileGeom {
  int32_t x0, y0, w, h;
};

inline TileGeom tile_geom(int64_t t, int64_t tiles_x, int64_t W, int64_t H) {
  const int32_t tx = int32_t(t % tiles_x), ty = int32_t(t / tiles_x);
  TileGeom g;
  g.x0 = tx * kTile;
  g.y0 = ty * kTile;
  g.w = int32_t(std::min<int64_t>(kTile, W - g.x0));
  g.h = int32_t(std::min<int64_t>(kTile, H - g.y0));
  return g;
}

constexpr int kPix = kTile * kTile;

// The fragments of one primitive on the 16 pixel centres of one tile row, field by field.
template <typename T>
struct FragRow {
  alignas(64) T k0[kTile], k1[kTile], k2[kTile], l0[kTile], l1[kTile], l2[kTile];
  alignas(64) T p2[kTile], u[kTile], v[kTile], dx[kTile], dy[kTile];
  alignas(64) T G[kTile], oG[kTile], alpha[kTile], z[kTile], use3d[kTile], ok[kTile];

  Fragment<T> get(int c) const {
    Fragment<T> f;
    f.k0 = k0[c], f.k1 = k1[c], f.k2 = k2[c], f.l0 = l0[c], f.l1 = l1[c], f.l2 = l2[c];
    f.p2 = p2[c], f.u = u[c], f.v = v[c], f.dx = dx[c], f.dy = dy[c];
    f.G = G[c], f.oG = oG[c], f.alpha = alpha[c], f.z = z[c], f.use3d = use3d[c] != T(0);
    return f;
  }
};

// Evaluate primitive (M, m, o) on the row's pixel centres xs[0..15] at height y; lanes outside
// [c_lo, c_hi] (the primitive's box) get ok = 0.  Kept out of line so that the forward and the
// backward run the same machine code and therefore take identical decisions (same alpha, same
// threshold tests) even where the compiler vectorises exp differently in the two passes.
// Returns the number of lanes with a fragment (0: the row can be skipped).
template <typename T>
__attribute__((noinline)) int eval_row(const T* M, T mx, T my, T o, const T* xs, T y, T near_z, int c_lo, int c_hi,
                                       FragRow<T>& r) {
  T Mc[9];
  for (int q = 0; q < 9; ++q) Mc[q] = M[q];
  // The lane test on the (exact, small-integer + 0.5) x values keeps every mask a float compare,
  // which gcc vectorises; mixing int and float masks defeats it.
  const T xlo = xs[0] + T(c_lo), xhi = xs[0] + T(c_hi);
  T n_ok = T(0);
#pragma omp simd reduction(+ : n_ok)
  for (int c = 0; c < kTile; ++c) {
    Fragment<T> f;
    const bool ok = dpges::r2::eval_fragment(Mc, mx, my, o, xs[c], y, near_z, f) & (xs[c] >= xlo) & (xs[c] <= xhi);
    r.k0[c] = f.k0, r.k1[c] = f.k1, r.k2[c] = f.k2, r.l0[c] = f.l0, r.l1[c] = f.l1, r.l2[c] = f.l2;
    r.p2[c] = f.p2, r.u[c] = f.u, r.v[c] = f.v, r.dx[c] = f.dx, r.dy[c] = f.dy;
    r.G[c] = f.G, r.oG[c] = f.oG, r.alpha[c] = f.alpha, r.z[c] = f.z;
    r.use3d[c] = f.use3d ? T(1) : T(0);
    r.ok[c] = ok ? T(1) : T(0);
    n_ok += ok ? T(1) : T(0);
  }
  return int(n_ok);
}

// Forward state of a tile's pixels, one array per PixelFwd field (row-major 16x16).
template <typename T>
struct FwdTile {
  alignas(64) T tr[kPix], c0[kPix], c1[kPix], c2[kPix], n0[kPix], n1[kPix], n2[kPix];
  alignas(64) T ds[kPix], m1[kPix], m2[kPix], di[kPix], md[kPix], dn[kPix];
  alignas(64) int32_t la[kPix], mp[kPix], ct[kPix];
};

// Blend one primitive's fragments (fr) into one row (pixels base..base+15) of the tile.
template <typename T>
__attribute__((noinline)) void fwd_row(const FragRow<T>& fr, int base, const T* col, const T* nrm, int32_t pos,
                                       T near_z, T far_z, FwdTile<T>& st, T* wmax_l, T* cnt_l) {
#pragma omp simd
  for (int c = 0; c < kTile; ++c) {
    const int p = base + c;
    PixelFwd<T> s;
    s.trans = st.tr[p], s.c0 = st.c0[p], s.c1 = st.c1[p], s.c2 = st.c2[p];
    s.n0 = st.n0[p], s.n1 = st.n1[p], s.n2 = st.n2[p];
    s.dsum = st.ds[p], s.m1 = st.m1[p], s.m2 = st.m2[p], s.dist = st.di[p], s.median = st.md[p];
    s.done = st.dn[p], s.last = st.la[p], s.med_pos = st.mp[p], s.count = st.ct[p];
    const bool ok = (fr.ok[c] != T(0)) & (s.done == T(0));
    const T w = dpges::r2::fwd_blend(ok, fr.alpha[c], fr.z[c], col, nrm, pos, near_z, far_z, s);
    const T wcur = wmax_l[c];  // not std::max: its reference return becomes a masked load
    wmax_l[c] = w > wcur ? w : wcur;
    cnt_l[c] += (s.last == pos) ? T(1) : T(0);
    st.tr[p] = s.trans, st.c0[p] = s.c0, st.c1[p] = s.c1, st.c2[p] = s.c2;
    st.n0[p] = s.n0, st.n1[p] = s.n1, st.n2[p] = s.n2;
    st.ds[p] = s.dsum, st.m1[p] = s.m1, st.m2[p] = s.m2, st.di[p] = s.dist, st.md[p] = s.median;
    st.dn[p] = s.done, st.la[p] = s.last, st.mp[p] = s.med_pos, st.ct[p] = s.count;
  }
}

// After fwd_row: whether the primitive at pos was blended in some lane of the row, and the
// number of terminated lanes (a sum of 0/1 values: exact in any order, so the loop vectorises).
template <typename T>
inline void row_counts(const FwdTile<T>& st, int base, int32_t pos, bool& any_blend, T& n_done) {
  int32_t hit = 0;
#pragma omp simd reduction(| : hit)
  for (int c = 0; c < kTile; ++c) hit |= int32_t(st.la[base + c] == pos);
  T nd = T(0);
#pragma omp simd reduction(+ : nd)
  for (int c = 0; c < kTile; ++c) nd += st.dn[base + c];
  any_blend = hit != 0;
  n_done = nd;
}

// Backward state of a tile's pixels: upstream gradients, saved totals, T and R.
template <typename T>
struct BwdTile {
  alignas(64) T gc0[kPix], gc1[kPix], gc2[kPix], gn0[kPix], gn1[kPix], gn2[kPix];
  alignas(64) T ga[kPix], gd[kPix], gmd[kPix], gdi[kPix], at[kPix], am1[kPix], am2[kPix];
  alignas(64) T trans[kPix], R[kPix];
  alignas(64) int32_t lastp[kPix], medp[kPix];
};

// Gradients of one primitive's fragments on one row, accumulated per lane into acc_l.
template <typename T>
__attribute__((noinline)) void bwd_row(const FragRow<T>& fr, int base, const T* M, const T* xs, T y, T o,
                                       const T* col, const T* nrm, int32_t pos, T near_z, T far_z, BwdTile<T>& bs,
                                       T (*acc_l)[kTile]) {
#pragma omp simd
  for (int c = 0; c < kTile; ++c) {
    const int p = base + c;
    const Fragment<T> f = fr.get(c);
    // Blended here iff it is a fragment and not after the pixel's last blended one.
    const bool ok = (fr.ok[c] != T(0)) & (pos <= bs.lastp[p]);
    PixelBwdIn<T> g;
    g.gc0 = bs.gc0[p], g.gc1 = bs.gc1[p], g.gc2 = bs.gc2[p], g.gn0 = bs.gn0[p], g.gn1 = bs.gn1[p], g.gn2 = bs.gn2[p];
    g.galpha = bs.ga[p], g.gdsum = bs.gd[p], g.gmed = bs.gmd[p], g.gdist = bs.gdi[p];
    g.a_tot = bs.at[p], g.m1 = bs.am1[p], g.m2 = bs.am2[p];
    dpges::r2::FragGrad<T> fg;
    dpges::r2::bwd_fragment(ok, f, M, xs[c], y, o, col, nrm, pos == bs.medp[p], g, near_z, far_z, bs.trans[p],
                            bs.R[p], fg);
#pragma GCC unroll 18
    for (int q = 0; q < kGrad; ++q) acc_l[q][c] += fg.g[q];
  }
}

// ---------------------------------------------------------------------------------------------
// Forward
// ---------------------------------------------------------------------------------------------

template <typename T>
std::vector<torch::Tensor> forward_impl(const torch::Tensor& transmats, const torch::Tensor& colours,
                                        const torch::Tensor& opacities, const torch::Tensor& means2d,
                                        const torch::Tensor& normals, const torch::Tensor& background,
                                        const torch::Tensor& boxes, const torch::Tensor& tile_off,
                                        const torch::Tensor& tile_prims, const torch::Tensor& prim_off,
                                        const torch::Tensor& prim_pairs, int64_t W, int64_t H, double near_d,
                                        double far_d) {
  const int64_t N = transmats.size(0);
  const T* Ms = transmats.data_ptr<T>();
  const T* cols = colours.data_ptr<T>();
  const T* ops = opacities.data_ptr<T>();
  const T* mus = means2d.data_ptr<T>();
  const T* nrms = normals.data_ptr<T>();
  const T* bg = background.data_ptr<T>();
  const int32_t* bx = boxes.data_ptr<int32_t>();
  const int32_t* to = tile_off.data_ptr<int32_t>();
  const int32_t* tp = tile_prims.data_ptr<int32_t>();
  const int32_t* po = prim_off.data_ptr<int32_t>();
  const int32_t* pp = prim_pairs.data_ptr<int32_t>();
  const T near_z = T(near_d), far_z = T(far_d);
  const int64_t tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  const int64_t n_tiles = tiles_x * tiles_y;
  const int64_t P = tile_prims.size(0);

  auto opt = transmats.options();
  auto opt_i = torch::TensorOptions().dtype(torch::kInt32);
  torch::Tensor color = torch::empty({H, W, 3}, opt);
  torch::Tensor alpha = torch::empty({H, W}, opt);
  torch::Tensor dsum = torch::empty({H, W}, opt);
  torch::Tensor median = torch::empty({H, W}, opt);
  torch::Tensor normal = torch::empty({H, W, 3}, opt);
  torch::Tensor dist = torch::empty({H, W}, opt);
  torch::Tensor count = torch::empty({H, W}, opt_i);
  // Saved for the backward: T_final, last / median list positions, sum w m, sum w m^2.
  torch::Tensor t_final = torch::empty({H, W}, opt);
  torch::Tensor last = torch::empty({H, W}, opt_i);
  torch::Tensor med_pos = torch::empty({H, W}, opt_i);
  torch::Tensor m1 = torch::empty({H, W}, opt);
  torch::Tensor m2 = torch::empty({H, W}, opt);
  std::vector<T> pair_wmax(P, T(0));
  std::vector<int32_t> pair_cnt(P, 0);
  torch::Tensor pair_rows = torch::zeros({P}, opt_i);  // bit r: tile row r has a blended fragment
  int32_t* o_prows = pair_rows.data_ptr<int32_t>();

  T* o_col = color.data_ptr<T>();
  T* o_alpha = alpha.data_ptr<T>();
  T* o_dsum = dsum.data_ptr<T>();
  T* o_med = median.data_ptr<T>();
  T* o_nrm = normal.data_ptr<T>();
  T* o_dist = dist.data_ptr<T>();
  int32_t* o_cnt = count.data_ptr<int32_t>();
  T* o_tf = t_final.data_ptr<T>();
  int32_t* o_last = last.data_ptr<int32_t>();
  int32_t* o_mpos = med_pos.data_ptr<int32_t>();
  T* o_m1 = m1.data_ptr<T>();
  T* o_m2 = m2.data_ptr<T>();
  const int nthreads = dpges::kernel_threads();

#pragma omp parallel for schedule(dynamic, 1) num_threads(nthreads) if (n_tiles > 1)
  for (int64_t t = 0; t < n_tiles; ++t) {
    const FlushDenormals ftz;
    const TileGeom tg = tile_geom(t, tiles_x, W, H);
    FwdTile<T> st;
    alignas(64) T xs[kTile], wmax_l[kTile], cnt_l[kTile];
    FragRow<T> fr;
    for (int c = 0; c < kTile; ++c) xs[c] = T(tg.x0 + c) + T(0.5);
    // row_done[r]: every pixel of tile row r has terminated (or is off the image), so no later
    // primitive changes it and the row is skipped: exact, and most of the work behind opaque
    // surfaces.  n_rows_done == kTile ends the tile.
    bool row_done[kTile];
    int n_rows_done = 0;
    for (int r = 0; r < kTile; ++r) {
      row_done[r] = r >= tg.h;
      n_rows_done += row_done[r] ? 1 : 0;
    }
    for (int p = 0; p < kPix; ++p) {
      st.tr[p] = T(1);
      st.c0[p] = st.c1[p] = st.c2[p] = st.n0[p] = st.n1[p] = st.n2[p] = T(0);
      st.ds[p] = st.m1[p] = st.m2[p] = st.di[p] = st.md[p] = T(0);
      st.dn[p] = ((p % kTile) < tg.w && (p / kTile) < tg.h) ? T(0) : T(1);  // off-image pixels never blend
      st.la[p] = -1, st.mp[p] = -1, st.ct[p] = 0;
    }
    for (int32_t pos = to[t]; pos < to[t + 1]; ++pos) {
      const int32_t g = tp[pos];
      const int32_t* b = bx + 4 * g;
      const int c_lo = std::max(b[0], tg.x0) - tg.x0, c_hi = std::min(b[1], tg.x0 + tg.w - 1) - tg.x0;
      const int32_t r0 = std::max(b[2], tg.y0), r1 = std::min(b[3], tg.y0 + tg.h - 1);
      const T* M = Ms + 9 * g;
      const T mx = mus[2 * g], my = mus[2 * g + 1], o = ops[g];
      const T col[3] = {cols[3 * g], cols[3 * g + 1], cols[3 * g + 2]};
      const T nrm[3] = {nrms[3 * g], nrms[3 * g + 1], nrms[3 * g + 2]};
      for (int c = 0; c < kTile; ++c) wmax_l[c] = cnt_l[c] = T(0);
      int32_t rows_blended = 0;
      for (int32_t row = r0; row <= r1; ++row) {
        const int rl = row - tg.y0;
        if (row_done[rl]) continue;
        if (eval_row(M, mx, my, o, xs, T(row) + T(0.5), near_z, c_lo, c_hi, fr) == 0) continue;
        const int base = rl * kTile;
        bool blended;
        T nd;
        fwd_row(fr, base, col, nrm, pos, near_z, far_z, st, wmax_l, cnt_l);
        row_counts(st, base, pos, blended, nd);
        if (blended) rows_blended |= int32_t(1) << rl;
        if (nd == T(kTile)) row_done[rl] = true, ++n_rows_done;
      }
      o_prows[pos] = rows_blended;
      T wm = T(0), cn = T(0);
      for (int c = 0; c < kTile; ++c) wm = std::max(wm, wmax_l[c]), cn += cnt_l[c];
      pair_wmax[pos] = wm;
      pair_cnt[pos] = int32_t(cn);
      if (n_rows_done == kTile) break;  // every pixel has terminated; later pairs keep 0 / 0
    }
    for (int32_t row = 0; row < tg.h; ++row)
      for (int32_t cc = 0; cc < tg.w; ++cc) {
        const int p = row * kTile + cc;
        const int64_t pix = int64_t(tg.y0 + row) * W + (tg.x0 + cc);
        o_col[3 * pix + 0] = st.c0[p] + st.tr[p] * bg[0];
        o_col[3 * pix + 1] = st.c1[p] + st.tr[p] * bg[1];
        o_col[3 * pix + 2] = st.c2[p] + st.tr[p] * bg[2];
        o_nrm[3 * pix + 0] = st.n0[p];
        o_nrm[3 * pix + 1] = st.n1[p];
        o_nrm[3 * pix + 2] = st.n2[p];
        o_alpha[pix] = T(1) - st.tr[p];
        o_dsum[pix] = st.ds[p];
        o_med[pix] = st.md[p];
        o_dist[pix] = st.di[p];
        o_cnt[pix] = st.ct[p];
        o_tf[pix] = st.tr[p];
        o_last[pix] = st.la[p];
        o_mpos[pix] = st.mp[p];
        o_m1[pix] = st.m1[p];
        o_m2[pix] = st.m2[p];
      }
  }

  torch::Tensor max_weight = torch::zeros({N}, opt);
  torch::Tensor n_pixels = torch::zeros({N}, opt_i);
  T* o_wmax = max_weight.data_ptr<T>();
  int32_t* o_npix = n_pixels.data_ptr<int32_t>();
#pragma omp parallel for schedule(static) num_threads(nthreads) if (N > 4096)
  for (int64_t i = 0; i < N; ++i) {
    T wm = T(0);
    int32_t c = 0;
    for (int32_t k = po[i]; k < po[i + 1]; ++k) {
      wm = std::max(wm, pair_wmax[pp[k]]);
      c += pair_cnt[pp[k]];
    }
    o_wmax[i] = wm;
    o_npix[i] = c;
  }
  return {color, alpha, dsum, median, normal, dist, count, max_weight, n_pixels, t_final, last, med_pos, m1, m2,
          pair_rows};
}

std::vector<torch::Tensor> forward(torch::Tensor transmats, torch::Tensor colours, torch::Tensor opacities,
                                   torch::Tensor means2d, torch::Tensor normals, torch::Tensor background,
                                   torch::Tensor boxes, torch::Tensor tile_off, torch::Tensor tile_prims,
                                   torch::Tensor prim_off, torch::Tensor prim_pairs, int64_t W, int64_t H,
                                   double near_z, double far_z) {
  for (auto& pr : std::vector<std::pair<const torch::Tensor*, const char*>>{
           {&transmats, "transmats"}, {&colours, "colours"}, {&opacities, "opacities"}, {&means2d, "means2d"},
           {&normals, "normals"}, {&background, "background"}, {&boxes, "boxes"}, {&tile_off, "tile_off"},
           {&tile_prims, "tile_prims"}, {&prim_off, "prim_off"}, {&prim_pairs, "prim_pairs"}})
    check_cpu_contig(*pr.first, pr.second);
  if (transmats.scalar_type() == torch::kDouble)
    return forward_impl<double>(transmats, colours, opacities, means2d, normals, background, boxes, tile_off,
                                tile_prims, prim_off, prim_pairs, W, H, near_z, far_z);
  TORCH_CHECK(transmats.scalar_type() == torch::kFloat, "raster2dgs: float32 or float64 only");
  return forward_impl<float>(transmats, colours, opacities, means2d, normals, background, boxes, tile_off,
                             tile_prims, prim_off, prim_pairs, W, H, near_z, far_z);
}

// ---------------------------------------------------------------------------------------------
// Backward
// ---------------------------------------------------------------------------------------------

template <typename T>
std::vector<torch::Tensor> backward_impl(const torch::Tensor& transmats, const torch::Tensor& colours,
                                         const torch::Tensor& opacities, const torch::Tensor& means2d,
                                         const torch::Tensor& normals, const torch::Tensor& background,
                                         const torch::Tensor& boxes, const torch::Tensor& tile_off,
                                         const torch::Tensor& tile_prims, const torch::Tensor& prim_off,
                                         const torch::Tensor& prim_pairs, const torch::Tensor& t_final,
                                         const torch::Tensor& last, const torch::Tensor& med_pos,
                                         const torch::Tensor& m1, const torch::Tensor& m2, const torch::Tensor& g_color,
                                         const torch::Tensor& g_alpha, const torch::Tensor& g_dsum,
                                         const torch::Tensor& g_median, const torch::Tensor& g_normal,
                                         const torch::Tensor& g_dist, int64_t W, int64_t H, double near_d,
                                         double far_d, const std::optional<torch::Tensor>& pair_rows) {
  using A = double;  // per-pair accumulators (cheap, and float32 sums lose little precision)
  const int64_t N = transmats.size(0);
  const T* Ms = transmats.data_ptr<T>();
  const T* cols = colours.data_ptr<T>();
  const T* ops = opacities.data_ptr<T>();
  const T* mus = means2d.data_ptr<T>();
  const T* nrms = normals.data_ptr<T>();
  const T* bg = background.data_ptr<T>();
  const int32_t* bx = boxes.data_ptr<int32_t>();
  const int32_t* to = tile_off.data_ptr<int32_t>();
  const int32_t* tp = tile_prims.data_ptr<int32_t>();
  const int32_t* po = prim_off.data_ptr<int32_t>();
  const int32_t* pp = prim_pairs.data_ptr<int32_t>();
  const T* i_tf = t_final.data_ptr<T>();
  const int32_t* i_last = last.data_ptr<int32_t>();
  const int32_t* i_mpos = med_pos.data_ptr<int32_t>();
  const T* i_m1 = m1.data_ptr<T>();
  const T* i_m2 = m2.data_ptr<T>();
  const T* gC = g_color.data_ptr<T>();
  const T* gA = g_alpha.data_ptr<T>();
  const T* gD = g_dsum.data_ptr<T>();
  const T* gMd = g_median.data_ptr<T>();
  const T* gN = g_normal.data_ptr<T>();
  const T* gDi = g_dist.data_ptr<T>();
  const T near_z = T(near_d), far_z = T(far_d);
  const int64_t tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  const int64_t n_tiles = tiles_x * tiles_y;
  const int64_t P = tile_prims.size(0);
  std::vector<A> pair_grad(size_t(P) * kGrad, A(0));
  const int32_t* i_prows = pair_rows ? pair_rows->data_ptr<int32_t>() : nullptr;
  const int nthreads = dpges::kernel_threads();

#pragma omp parallel for schedule(dynamic, 1) num_threads(nthreads) if (n_tiles > 1)
  for (int64_t t = 0; t < n_tiles; ++t) {
    const FlushDenormals ftz;
    const TileGeom tg = tile_geom(t, tiles_x, W, H);
    BwdTile<T> bs;
    alignas(64) T xs[kTile];
    alignas(64) T acc_l[kGrad][kTile];
    FragRow<T> fr;
    for (int c = 0; c < kTile; ++c) xs[c] = T(tg.x0 + c) + T(0.5);
    // row_last[r]: the last list position blended by any pixel of tile row r; a primitive
    // after it has no fragment blended in that row (exactly the rows the forward skipped or
    // where it came after every pixel's last), so the row is skipped.
    int32_t pos_max = -1, row_last[kTile];
    for (int r = 0; r < kTile; ++r) row_last[r] = -1;
    for (int p = 0; p < kPix; ++p) {
      const int row = p / kTile, cc = p % kTile;
      if (row >= tg.h || cc >= tg.w) {
        bs.gc0[p] = bs.gc1[p] = bs.gc2[p] = bs.gn0[p] = bs.gn1[p] = bs.gn2[p] = T(0);
        bs.ga[p] = bs.gd[p] = bs.gmd[p] = bs.gdi[p] = bs.at[p] = bs.am1[p] = bs.am2[p] = bs.R[p] = T(0);
        bs.trans[p] = T(1);
        bs.lastp[p] = bs.medp[p] = -1;
        continue;
      }
      const int64_t pix = int64_t(tg.y0 + row) * W + (tg.x0 + cc);
      bs.gc0[p] = gC[3 * pix], bs.gc1[p] = gC[3 * pix + 1], bs.gc2[p] = gC[3 * pix + 2];
      bs.gn0[p] = gN[3 * pix], bs.gn1[p] = gN[3 * pix + 1], bs.gn2[p] = gN[3 * pix + 2];
      bs.ga[p] = gA[pix], bs.gd[p] = gD[pix], bs.gmd[p] = gMd[pix], bs.gdi[p] = gDi[pix];
      bs.at[p] = T(1) - i_tf[pix], bs.am1[p] = i_m1[pix], bs.am2[p] = i_m2[pix];
      bs.trans[p] = i_tf[pix];
      bs.R[p] = bg[0] * bs.gc0[p] + bg[1] * bs.gc1[p] + bg[2] * bs.gc2[p];  // dL/dT_final
      bs.lastp[p] = i_last[pix];
      bs.medp[p] = i_mpos[pix];
      pos_max = std::max(pos_max, bs.lastp[p]);
      row_last[row] = std::max(row_last[row], bs.lastp[p]);
    }
    for (int32_t pos = pos_max; pos >= to[t]; --pos) {
      const int32_t rows = i_prows ? i_prows[pos] : ~int32_t(0);
      if (rows == 0) continue;  // nothing blended: its pair_grad stays 0
      const int32_t gi = tp[pos];
      const int32_t* b = bx + 4 * gi;
      const int c_lo = std::max(b[0], tg.x0) - tg.x0, c_hi = std::min(b[1], tg.x0 + tg.w - 1) - tg.x0;
      const int32_t r0 = std::max(b[2], tg.y0), r1 = std::min(b[3], tg.y0 + tg.h - 1);
      const T* Mg = Ms + 9 * gi;
      T M[9];
      for (int q = 0; q < 9; ++q) M[q] = Mg[q];
      const T mx = mus[2 * gi], my = mus[2 * gi + 1], o = ops[gi];
      const T col[3] = {cols[3 * gi], cols[3 * gi + 1], cols[3 * gi + 2]};
      const T nrm[3] = {nrms[3 * gi], nrms[3 * gi + 1], nrms[3 * gi + 2]};
      for (int q = 0; q < kGrad; ++q)
        for (int c = 0; c < kTile; ++c) acc_l[q][c] = T(0);
      for (int32_t row = r0; row <= r1; ++row) {
        if (pos > row_last[row - tg.y0] || !((rows >> (row - tg.y0)) & 1)) continue;
        const T y = T(row) + T(0.5);
        if (eval_row(Mg, mx, my, o, xs, y, near_z, c_lo, c_hi, fr) == 0) continue;
        const int base = (row - tg.y0) * kTile;
        bwd_row(fr, base, M, xs, y, o, col, nrm, pos, near_z, far_z, bs, acc_l);
      }
      A* dst = pair_grad.data() + size_t(pos) * kGrad;
      for (int q = 0; q < kGrad; ++q) dst[q] = dpges::lane_sum<A, kTile>(acc_l[q]);
    }
  }

  auto opt = transmats.options();
  torch::Tensor d_trans = torch::zeros({N, 9}, opt);
  torch::Tensor d_col = torch::zeros({N, 3}, opt);
  torch::Tensor d_op = torch::zeros({N}, opt);
  torch::Tensor d_mean = torch::zeros({N, 2}, opt);
  torch::Tensor d_nrm = torch::zeros({N, 3}, opt);
  T* o_dM = d_trans.data_ptr<T>();
  T* o_dc = d_col.data_ptr<T>();
  T* o_do = d_op.data_ptr<T>();
  T* o_dm = d_mean.data_ptr<T>();
  T* o_dn = d_nrm.data_ptr<T>();
#pragma omp parallel for schedule(static) num_threads(nthreads) if (N > 4096)
  for (int64_t i = 0; i < N; ++i) {
    A s[kGrad];
    for (int k = 0; k < kGrad; ++k) s[k] = A(0);
    for (int32_t k = po[i]; k < po[i + 1]; ++k) {
      const A* src = pair_grad.data() + size_t(pp[k]) * kGrad;
      for (int q = 0; q < kGrad; ++q) s[q] += src[q];
    }
    for (int q = 0; q < 9; ++q) o_dM[9 * i + q] = T(s[kGM + q]);
    for (int q = 0; q < 3; ++q) o_dc[3 * i + q] = T(s[kGC + q]);
    o_do[i] = T(s[kGO]);
    o_dm[2 * i] = T(s[kGMean]);
    o_dm[2 * i + 1] = T(s[kGMean + 1]);
    for (int q = 0; q < 3; ++q) o_dn[3 * i + q] = T(s[kGN + q]);
  }
  return {d_trans, d_col, d_op, d_mean, d_nrm};
}

std::vector<torch::Tensor> backward(torch::Tensor transmats, torch::Tensor colours, torch::Tensor opacities,
                                    torch::Tensor means2d, torch::Tensor normals, torch::Tensor background,
                                    torch::Tensor boxes, torch::Tensor tile_off, torch::Tensor tile_prims,
                                    torch::Tensor prim_off, torch::Tensor prim_pairs, torch::Tensor t_final,
                                    torch::Tensor last, torch::Tensor med_pos, torch::Tensor m1, torch::Tensor m2,
                                    torch::Tensor g_color, torch::Tensor g_alpha, torch::Tensor g_dsum,
                                    torch::Tensor g_median, torch::Tensor g_normal, torch::Tensor g_dist, int64_t W,
                                    int64_t H, double near_z, double far_z, std::optional<torch::Tensor> pair_rows) {
  for (auto& pr : std::vector<std::pair<const torch::Tensor*, const char*>>{
           {&transmats, "transmats"}, {&colours, "colours"},   {&opacities, "opacities"}, {&means2d, "means2d"},
           {&normals, "normals"},     {&background, "background"}, {&boxes, "boxes"},   {&tile_off, "tile_off"},
           {&tile_prims, "tile_prims"}, {&prim_off, "prim_off"}, {&prim_pairs, "prim_pairs"}, {&t_final, "t_final"},
           {&last, "last"},           {&med_pos, "med_pos"},   {&m1, "m1"},               {&m2, "m2"},
           {&g_color, "g_color"},     {&g_alpha, "g_alpha"},   {&g_dsum, "g_dsum"},       {&g_median, "g_median"},
           {&g_normal, "g_normal"},   {&g_dist, "g_dist"}})
    check_cpu_contig(*pr.first, pr.second);
  if (pair_rows) {
    check_cpu_contig(*pair_rows, "pair_rows");
    TORCH_CHECK(pair_rows->scalar_type() == torch::kInt32 && pair_rows->numel() == tile_prims.numel(),
                "pair_rows must be the forward's int32 (pairs,) output");
  }
  if (transmats.scalar_type() == torch::kDouble)
    return backward_impl<double>(transmats, colours, opacities, means2d, normals, background, boxes, tile_off,
                                 tile_prims, prim_off, prim_pairs, t_final, last, med_pos, m1, m2, g_color, g_alpha,
                                 g_dsum, g_median, g_normal, g_dist, W, H, near_z, far_z, pair_rows);
  TORCH_CHECK(transmats.scalar_type() == torch::kFloat, "raster2dgs: float32 or float64 only");
  return backward_impl<float>(transmats, colours, opacities, means2d, normals, background, boxes, tile_off,
                              tile_prims, prim_off, prim_pairs, t_final, last, med_pos, m1, m2, g_color, g_alpha,
                              g_dsum, g_median, g_normal, g_dist, W, H, near_z, far_z, pair_rows);
}

}  // namespace

// dpges sorted 2DGS rasterizer (CPU, OpenMP).
// Called as torch.ops.dpges_raster2dgs.<op>(...) (positional arguments; schemas inferred from the C++ types,
// except backward's, written out for its optional pair_rows).
TORCH_LIBRARY(dpges_raster2dgs, m) {
  DPGES_THREAD_OPS(m);
  m.def("bin", &bin);            // integer pixel boxes and per-tile sorted primitive lists
  m.def("forward", &forward);    // 2DGS forward (last output: pair_rows, for the backward)
  // 2DGS backward; pair_rows (the forward's last output) is optional: without it every row is evaluated
  m.def("backward(Tensor transmats, Tensor colours, Tensor opacities, Tensor means2d, Tensor normals, "
        "Tensor background, Tensor boxes, Tensor tile_off, Tensor tile_prims, Tensor prim_off, Tensor prim_pairs, "
        "Tensor t_final, Tensor last, Tensor med_pos, Tensor m1, Tensor m2, Tensor g_color, Tensor g_alpha, "
        "Tensor g_dsum, Tensor g_median, Tensor g_normal, Tensor g_dist, int W, int H, float near_z, float far_z, "
        "Tensor? pair_rows=None) -> Tensor[]",
        &backward);
}
