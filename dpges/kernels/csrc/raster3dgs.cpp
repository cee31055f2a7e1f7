// Sorted 3DGS rasterizer with a Gaussian kernel (stage B, METHOD.md §8.2): CPU launcher.
//
// The maths is in raster3dgs_math.h; this file does tile binning, the OpenMP loops, and the
// deterministic gradient reduction. The contract (and the PyTorch oracle) is
// dpges/kernels/raster3dgs.py.
//
// Layout of the work:
//   * binning: every drawable Gaussian (valid, r > 0, opacity >= 1/255) is listed in the 16x16
//     tiles its square box touches (with one pixel of slack: the exact per-pixel box test in the
//     inner loop decides, so the result is independent of the tiling). The Gaussians are sorted
//     once by (depth, index) and appended to the tile lists in that order, so every tile list is
//     sorted without a per-tile sort.
//   * forward: OpenMP over tiles (dynamic); per tile the pixel state lives in small arrays and
//     the innermost loop runs over the 16 pixels of one tile row for one Gaussian, written with
//     selects so that gcc vectorises it (exp inline: exp_fast, vector_math.h).
//   * backward: per pixel back to front from the saved last contributor and final T
//     (T_k = T_{k+1} / (1 - alpha_k)), same loop structure. Each (tile, Gaussian) pair owns
//     one gradient slot, so there are no races; a second pass sums every Gaussian's slots in a
//     fixed order, which makes the gradients bitwise deterministic for any thread count.
#include "dpges_torch.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <optional>
#include <vector>

#include "depth_sort.h"
#include "raster3dgs_math.h"
#include "vector_math.h"  // exp_fast: an inline exp for the `omp simd` lane loops

namespace {

using namespace dpges;
using namespace dpges::r3;
constexpr int kPix = kTile * kTile;

// One Gaussian's data packed per tile (read together for every pixel row of the tile).
template <typename T>
struct Rec {
  T mx, my, a, b, c, o, r, cr, cg, cb, d;
};

struct Rect {
  int x0, x1, y0, y1;  // inclusive pixel range (conservative), x0 > x1 if empty
};

// Conservative pixel range of the box |p + 0.5 - m| <= r along one axis, clipped to [0, n-1].
inline void axis_range(double m, double r, int n, int& lo, int& hi) {
  const double l = std::floor(m - r - 0.5) - 1.0;
  const double h = std::ceil(m + r - 0.5) + 1.0;
  if (h < 0.0 || l > double(n - 1)) {
    lo = 1;
    hi = 0;
    return;
  }
  lo = int(std::max(l, 0.0));
  hi = int(std::min(h, double(n - 1)));
}

template <typename T>
Rect gaussian_rect(const T* means2d, const T* opac, const T* radii, const bool* valid, int64_t g, int W, int H) {
  Rect rc{1, 0, 1, 0};
  const double r = double(radii[g]);
  if (!valid[g] || !(r > 0.0) || !(opac[g] >= T(kMinAlpha))) return rc;
  axis_range(double(means2d[2 * g]), r, W, rc.x0, rc.x1);
  if (rc.x0 > rc.x1) return rc;
  axis_range(double(means2d[2 * g + 1]), r, H, rc.y0, rc.y1);
  return rc;
}

struct Binning {
  at::Tensor tile_offsets;  // (n_tiles + 1) int64
  at::Tensor tile_ids;      // (P) int32: Gaussian index per pair, tile-major, (depth, index) order
  at::Tensor g_offsets;     // (M + 1) int64
  at::Tensor g_slots;       // (P) int64: for Gaussian g, its pair slots in tile row-major order
};

template <typename T>
Binning bin_gaussians(const T* means2d, const T* opac, const T* depths, const T* radii, const bool* valid,
                      int64_t M, int W, int H) {
  const int ntx = (W + kTile - 1) / kTile, nty = (H + kTile - 1) / kTile;
  const int64_t ntiles = int64_t(ntx) * nty;
  std::vector<int> trect(4 * M);  // tile rectangle per Gaussian
  std::vector<int64_t> gcount(M, 0);
  dpges::parallel_for(0, M, 1024, [&](int64_t b, int64_t e) {
    for (int64_t g = b; g < e; ++g) {
      const Rect rc = gaussian_rect(means2d, opac, radii, valid, g, W, H);
      if (rc.x0 > rc.x1 || rc.y0 > rc.y1) continue;
      const int tx0 = rc.x0 / kTile, tx1 = rc.x1 / kTile, ty0 = rc.y0 / kTile, ty1 = rc.y1 / kTile;
      trect[4 * g] = tx0;
      trect[4 * g + 1] = tx1;
      trect[4 * g + 2] = ty0;
      trect[4 * g + 3] = ty1;
      gcount[g] = int64_t(tx1 - tx0 + 1) * (ty1 - ty0 + 1);
    }
  });
  Binning bn;
  bn.g_offsets = torch::empty({M + 1}, torch::kInt64);
  int64_t* goff = bn.g_offsets.data_ptr<int64_t>();
  goff[0] = 0;
  for (int64_t g = 0; g < M; ++g) goff[g + 1] = goff[g] + gcount[g];
  const int64_t P = goff[M];

  std::vector<int64_t> order;
  order.reserve(M);
  for (int64_t g = 0; g < M; ++g)
    if (gcount[g] > 0) order.push_back(g);
  // Ties in depth are broken by index: the same order as the reference's stable sorts.
  dpges::sort_by_depth(order, depths);

  bn.tile_offsets = torch::zeros({ntiles + 1}, torch::kInt64);
  int64_t* toff = bn.tile_offsets.data_ptr<int64_t>();
  for (int64_t g : order)
    for (int ty = trect[4 * g + 2]; ty <= trect[4 * g + 3]; ++ty)
      for (int tx = trect[4 * g]; tx <= trect[4 * g + 1]; ++tx) ++toff[int64_t(ty) * ntx + tx + 1];
  for (int64_t t = 0; t < ntiles; ++t) toff[t + 1] += toff[t];

  bn.tile_ids = torch::empty({P}, torch::kInt32);
  bn.g_slots = torch::empty({P}, torch::kInt64);
  int32_t* tid = bn.tile_ids.data_ptr<int32_t>();
  int64_t* gs = bn.g_slots.data_ptr<int64_t>();
  std::vector<int64_t> cursor(toff, toff + ntiles);
  for (int64_t g : order) {
    int64_t local = goff[g];
    for (int ty = trect[4 * g + 2]; ty <= trect[4 * g + 3]; ++ty)
      for (int tx = trect[4 * g]; tx <= trect[4 * g + 1]; ++tx) {
        const int64_t s = cursor[int64_t(ty) * ntx + tx]++;
        tid[s] = int32_t(g);
        gs[local++] = s;
      }
  }
  return bn;
}

template <typename T>
void gather_tile(std::vector<Rec<T>>& rec, const int32_t* ids, int64_t L, const T* means2d, const T* conics,
                 const T* opac, const T* colours, const T* depths, const T* radii) {
  rec.resize(size_t(L));
  for (int64_t k = 0; k < L; ++k) {
    const int64_t g = ids[k];
    rec[k] = Rec<T>{means2d[2 * g], means2d[2 * g + 1], conics[3 * g], conics[3 * g + 1], conics[3 * g + 2],
                    opac[g],        radii[g],           colours[3 * g], colours[3 * g + 1], colours[3 * g + 2],
                    depths[g]};
  }
}

// Rows of a tile (tile-local, clipped to [0, ny-1]) that the box of g may touch.
template <typename T>
inline void row_range(const Rec<T>& g, int y0, int ny, int& r0, int& r1) {
  const double l = std::floor(double(g.my) - double(g.r) - 0.5) - 1.0 - y0;
  const double h = std::ceil(double(g.my) + double(g.r) - 0.5) + 1.0 - y0;
  r0 = int(std::max(l, 0.0));
  r1 = int(std::min(h, double(ny - 1)));
}

template <typename T>
void forward_impl(const T* means2d, const T* conics, const T* opac, const T* colours, const T* depths,
                  const T* radii, const Binning& bn, int W, int H, T* out_color, T* out_depth, T* out_T,
                  int32_t* out_last, T* pair_maxw, int32_t* pair_cnt, int32_t* pair_rows) {
  const int ntx = (W + kTile - 1) / kTile, nty = (H + kTile - 1) / kTile;
  const int64_t ntiles = int64_t(ntx) * nty;
  const int64_t* toff = bn.tile_offsets.data_ptr<int64_t>();
  const int32_t* tid = bn.tile_ids.data_ptr<int32_t>();
  // Never more threads than tiles: waking idle OpenMP threads costs more than a tiny image.
  const int nthreads = int(std::max<int64_t>(1, std::min<int64_t>(dpges::kernel_threads(), ntiles)));

#pragma omp parallel num_threads(nthreads)
  {
    std::vector<Rec<T>> rec;
#pragma omp for schedule(dynamic, 1)
    for (int64_t tile = 0; tile < ntiles; ++tile) {
      const int x0 = int(tile % ntx) * kTile, y0 = int(tile / ntx) * kTile;
      const int nx = std::min(kTile, W - x0), ny = std::min(kTile, H - y0);
      const int64_t off = toff[tile], L = toff[tile + 1] - off;
      gather_tile(rec, tid + off, L, means2d, conics, opac, colours, depths, radii);

      alignas(64) T Tr[kPix], aR[kPix], aG[kPix], aB[kPix], aD[kPix], done[kPix];
      alignas(64) int32_t last[kPix];
      alignas(64) T px[kTile];
      for (int c = 0; c < kTile; ++c) px[c] = T(x0 + c) + T(0.5);
      for (int p = 0; p < kPix; ++p) {
        Tr[p] = T(1);
        aR[p] = aG[p] = aB[p] = aD[p] = T(0);
        last[p] = -1;
        done[p] = ((p % kTile) < nx && (p / kTile) < ny) ? T(0) : T(1);  // pixels off the image never blend
      }
      for (int64_t k = 0; k < L; ++k) {
        const Rec<T> g = rec[k];
        int r0, r1;
        row_range(g, y0, ny, r0, r1);
        T maxw = T(0), cnt = T(0);
        int32_t rows_blended = 0;
        const int32_t kk = int32_t(k);
        for (int row = r0; row <= r1; ++row) {
          const T dy = (T(y0 + row) + T(0.5)) - g.my;
          if (!(std::fabs(dy) <= g.r)) continue;
          const T cnt_before = cnt;
          T* Trr = Tr + row * kTile;
          T* aRr = aR + row * kTile;
          T* aGr = aG + row * kTile;
          T* aBr = aB + row * kTile;
          T* aDr = aD + row * kTile;
          T* dn = done + row * kTile;
          int32_t* lr = last + row * kTile;
#pragma omp simd reduction(max : maxw) reduction(+ : cnt)
          for (int c = 0; c < kTile; ++c) {
            const T dx = px[c] - g.mx;
            const T pw = conic_power(g.a, g.b, g.c, dx, dy);
            const T v = g.o * exp_fast(pw);
            const T alpha = clamp_alpha(v);
            const bool ok = contributes(std::fabs(dx) <= g.r, pw, v) & (dn[c] == T(0));
            const T t = Trr[c];
            const T tn = t * (T(1) - alpha);
            const bool term = ok & (tn < T(kMinTrans));
            const bool blend = ok & !term;
            const T w = blend ? alpha * t : T(0);
            aRr[c] += w * g.cr;
            aGr[c] += w * g.cg;
            aBr[c] += w * g.cb;
            aDr[c] += w * g.d;
            Trr[c] = blend ? tn : t;
            dn[c] = term ? T(1) : dn[c];
            lr[c] = blend ? kk : lr[c];
            maxw = std::max(maxw, w);
            cnt += blend ? T(1) : T(0);
          }
          if (cnt > cnt_before) rows_blended |= int32_t(1) << row;
        }
        pair_maxw[off + k] = maxw;
        pair_cnt[off + k] = int32_t(cnt);
        pair_rows[off + k] = rows_blended;
        if ((k & 31) == 31) {  // stop the tile once every pixel has terminated
          T nd = T(0);
          for (int p = 0; p < kPix; ++p) nd += done[p];
          if (nd == T(kPix)) break;
        }
      }
      for (int row = 0; row < ny; ++row)
        for (int c = 0; c < nx; ++c) {
          const int p = row * kTile + c;
          const int64_t pix = int64_t(y0 + row) * W + (x0 + c);
          out_color[3 * pix] = aR[p];
          out_color[3 * pix + 1] = aG[p];
          out_color[3 * pix + 2] = aB[p];
          out_depth[pix] = aD[p];
          out_T[pix] = Tr[p];
          out_last[pix] = last[p];
        }
    }
  }
}

template <typename T>
void backward_impl(const T* means2d, const T* conics, const T* opac, const T* colours, const T* depths,
                   const T* radii, const int64_t* toff, const int32_t* tid, int W, int H, const T* T_final,
                   const int32_t* last_in, const T* g_color, const T* g_depth, const T* g_T, const int32_t* pair_rows,
                   T* pair_grad) {
  const int ntx = (W + kTile - 1) / kTile, nty = (H + kTile - 1) / kTile;
  const int64_t ntiles = int64_t(ntx) * nty;
  // Never more threads than tiles: waking idle OpenMP threads costs more than a tiny image.
  const int nthreads = int(std::max<int64_t>(1, std::min<int64_t>(dpges::kernel_threads(), ntiles)));

#pragma omp parallel num_threads(nthreads)
  {
    std::vector<Rec<T>> rec;
#pragma omp for schedule(dynamic, 1)
    for (int64_t tile = 0; tile < ntiles; ++tile) {
      const int x0 = int(tile % ntx) * kTile, y0 = int(tile / ntx) * kTile;
      const int nx = std::min(kTile, W - x0), ny = std::min(kTile, H - y0);
      const int64_t off = toff[tile], L = toff[tile + 1] - off;
      if (L == 0) continue;

      alignas(64) T Tr[kPix], S[kPix], gR[kPix], gG[kPix], gB[kPix], gD[kPix];
      alignas(64) int32_t last[kPix];
      alignas(64) T px[kTile];
      for (int c = 0; c < kTile; ++c) px[c] = T(x0 + c) + T(0.5);
      int32_t kmax = -1;
      for (int row = 0; row < kTile; ++row)
        for (int c = 0; c < kTile; ++c) {
          const int p = row * kTile + c;
          if (row < ny && c < nx) {
            const int64_t pix = int64_t(y0 + row) * W + (x0 + c);
            Tr[p] = T_final[pix];
            gR[p] = g_color[3 * pix];
            gG[p] = g_color[3 * pix + 1];
            gB[p] = g_color[3 * pix + 2];
            gD[p] = g_depth[pix];
            S[p] = g_T[pix] * T_final[pix];  // T_final depends on every contributor
            last[p] = last_in[pix];
          } else {
            Tr[p] = T(1);
            gR[p] = gG[p] = gB[p] = gD[p] = S[p] = T(0);
            last[p] = -1;
          }
          kmax = std::max(kmax, last[p]);
        }
      if (kmax < 0) continue;
      gather_tile(rec, tid + off, int64_t(kmax) + 1, means2d, conics, opac, colours, depths, radii);

      for (int32_t k = kmax; k >= 0; --k) {
        // Rows where the forward blended nothing of pair k add exact zeros (see pair_rows).
        const int32_t rows = pair_rows ? pair_rows[off + k] : ~int32_t(0);
        if (rows == 0) continue;  // its pair_grad stays 0
        const Rec<T> g = rec[k];
        int r0, r1;
        row_range(g, y0, ny, r0, r1);
        T s_mx = 0, s_my = 0, s_a = 0, s_b = 0, s_c = 0, s_o = 0, s_cr = 0, s_cg = 0, s_cb = 0, s_d = 0;
        for (int row = r0; row <= r1; ++row) {
          if (!((rows >> row) & 1)) continue;
          const T dy = (T(y0 + row) + T(0.5)) - g.my;
          if (!(std::fabs(dy) <= g.r)) continue;
          T* Trr = Tr + row * kTile;
          T* Sr = S + row * kTile;
          const T* gRr = gR + row * kTile;
          const T* gGr = gG + row * kTile;
          const T* gBr = gB + row * kTile;
          const T* gDr = gD + row * kTile;
          const int32_t* lr = last + row * kTile;
#pragma omp simd reduction(+ : s_mx, s_my, s_a, s_b, s_c, s_o, s_cr, s_cg, s_cb, s_d)
          for (int c = 0; c < kTile; ++c) {
            const T dx = px[c] - g.mx;
            const T pw = conic_power(g.a, g.b, g.c, dx, dy);
            const T G = exp_fast(pw);
            const T v = g.o * G;
            const T alpha = clamp_alpha(v);
            const bool ok = contributes(std::fabs(dx) <= g.r, pw, v) & (k <= lr[c]);
            const T om = T(1) - alpha;
            const T t = Trr[c];
            const T tk = t / om;  // T before k, recovered back to front
            const T w = alpha * tk;
            const T gdot = gRr[c] * g.cr + gGr[c] * g.cg + gBr[c] * g.cb + gDr[c] * g.d;
            const T s = Sr[c];
            const T dla = dL_dalpha(tk, gdot, s, alpha);
            Sr[c] = ok ? s + w * gdot : s;
            Trr[c] = ok ? tk : t;
            s_cr += ok ? w * gRr[c] : T(0);
            s_cg += ok ? w * gGr[c] : T(0);
            s_cb += ok ? w * gBr[c] : T(0);
            s_d += ok ? w * gDr[c] : T(0);
            // Selects (not multiplications by a mask) keep inf/NaN of skipped pairs out.
            const bool unclamped = ok & (v <= T(kMaxAlpha));
            s_o += unclamped ? dla * G : T(0);
            const T gp = unclamped ? dla * v : T(0);  // dL/dpower, alpha = v when unclamped
            T gmx, gmy, ga, gb, gc;
            power_backward(g.a, g.b, g.c, dx, dy, gp, gmx, gmy, ga, gb, gc);
            s_mx += gmx;
            s_my += gmy;
            s_a += ga;
            s_b += gb;
            s_c += gc;
          }
        }
        T* pg = pair_grad + (off + k) * kGrad;
        pg[0] = s_mx;
        pg[1] = s_my;
        pg[2] = s_a;
        pg[3] = s_b;
        pg[4] = s_c;
        pg[5] = s_o;
        pg[6] = s_cr;
        pg[7] = s_cg;
        pg[8] = s_cb;
        pg[9] = s_d;
      }
    }
  }
}

void check_cpu_contig(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// Returns {color_fg (H,W,3), depth (H,W), T_final (H,W), last (H,W) int32, max_weight (M),
//          count (M) int32, tile_offsets, tile_ids, g_offsets, g_slots, pair_rows (P) int32}.
// pair_rows: per (tile, Gaussian) pair, bit r set iff tile row r has a pixel where the Gaussian
// was blended.  Only blended fragments have a gradient (at or before a pixel's last blended
// position a contributing fragment is blended), so the backward skips the other rows and pairs:
// it adds exact zeros there, and the gradients are bit-identical to evaluating everything.
std::vector<at::Tensor> raster3dgs_forward(const at::Tensor& means2d, const at::Tensor& conics,
                                           const at::Tensor& opacities, const at::Tensor& colours,
                                           const at::Tensor& depths, const at::Tensor& radii,
                                           const at::Tensor& valid, int64_t width, int64_t height) {
  for (auto& pr : {std::make_pair(&means2d, "means2d"), std::make_pair(&conics, "conics"),
                   std::make_pair(&opacities, "opacities"), std::make_pair(&colours, "colours"),
                   std::make_pair(&depths, "depths"), std::make_pair(&radii, "radii"),
                   std::make_pair(&valid, "valid")})
    check_cpu_contig(*pr.first, pr.second);
  TORCH_CHECK(valid.scalar_type() == at::kBool, "valid must be bool");
  const int64_t M = means2d.size(0);
  const int W = int(width), H = int(height);
  TORCH_CHECK(M < (int64_t(1) << 31), "too many Gaussians for int32 ids");
  auto fopt = means2d.options();
  at::Tensor color = torch::empty({H, W, 3}, fopt);
  at::Tensor depth = torch::empty({H, W}, fopt);
  at::Tensor Tfin = torch::empty({H, W}, fopt);
  at::Tensor last = torch::empty({H, W}, fopt.dtype(torch::kInt32));
  at::Tensor maxw = torch::zeros({M}, fopt);
  at::Tensor count = torch::zeros({M}, fopt.dtype(torch::kInt32));
  Binning bn;
  at::Tensor prows;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "raster3dgs_forward", [&] {
    using T = scalar_t;
    const T* m2 = means2d.data_ptr<T>();
    const T* op = opacities.data_ptr<T>();
    const T* dp = depths.data_ptr<T>();
    const T* rp = radii.data_ptr<T>();
    bn = bin_gaussians<T>(m2, op, dp, rp, valid.data_ptr<bool>(), M, W, H);
    const int64_t P = bn.tile_ids.numel();
    at::Tensor pmax = torch::zeros({P}, fopt);
    at::Tensor pcnt = torch::zeros({P}, fopt.dtype(torch::kInt32));
    prows = torch::zeros({P}, fopt.dtype(torch::kInt32));
    forward_impl<T>(m2, conics.data_ptr<T>(), op, colours.data_ptr<T>(), dp, rp, bn, W, H, color.data_ptr<T>(),
                    depth.data_ptr<T>(), Tfin.data_ptr<T>(), last.data_ptr<int32_t>(), pmax.data_ptr<T>(),
                    pcnt.data_ptr<int32_t>(), prows.data_ptr<int32_t>());
    const int64_t* goff = bn.g_offsets.data_ptr<int64_t>();
    const int64_t* gs = bn.g_slots.data_ptr<int64_t>();
    const T* pm = pmax.data_ptr<T>();
    const int32_t* pc = pcnt.data_ptr<int32_t>();
    T* mw = maxw.data_ptr<T>();
    int32_t* cn = count.data_ptr<int32_t>();
    dpges::parallel_for(0, M, 1024, [&](int64_t b, int64_t e) {
      for (int64_t g = b; g < e; ++g) {
        T m = T(0);
        int64_t n = 0;
        for (int64_t i = goff[g]; i < goff[g + 1]; ++i) {
          m = std::max(m, pm[gs[i]]);
          n += pc[gs[i]];
        }
        mw[g] = m;
        cn[g] = int32_t(std::min<int64_t>(n, INT32_MAX));
      }
    });
  });
  return {color, depth, Tfin, last, maxw, count, bn.tile_offsets, bn.tile_ids, bn.g_offsets, bn.g_slots, prows};
}

// Returns {d_means2d (M,2), d_conics (M,3), d_opacities (M), d_colours (M,3), d_depths (M)}.
std::vector<at::Tensor> raster3dgs_backward(const at::Tensor& means2d, const at::Tensor& conics,
                                            const at::Tensor& opacities, const at::Tensor& colours,
                                            const at::Tensor& depths, const at::Tensor& radii, int64_t width,
                                            int64_t height, const at::Tensor& T_final, const at::Tensor& last,
                                            const at::Tensor& tile_offsets, const at::Tensor& tile_ids,
                                            const at::Tensor& g_offsets, const at::Tensor& g_slots,
                                            const at::Tensor& grad_color, const at::Tensor& grad_depth,
                                            const at::Tensor& grad_T,
                                            const std::optional<at::Tensor>& pair_rows) {
  for (auto& pr :
       {std::make_pair(&means2d, "means2d"), std::make_pair(&conics, "conics"),
        std::make_pair(&opacities, "opacities"), std::make_pair(&colours, "colours"),
        std::make_pair(&depths, "depths"), std::make_pair(&radii, "radii"), std::make_pair(&T_final, "T_final"),
        std::make_pair(&last, "last"), std::make_pair(&tile_offsets, "tile_offsets"),
        std::make_pair(&tile_ids, "tile_ids"), std::make_pair(&g_offsets, "g_offsets"),
        std::make_pair(&g_slots, "g_slots"), std::make_pair(&grad_color, "grad_color"),
        std::make_pair(&grad_depth, "grad_depth"), std::make_pair(&grad_T, "grad_T")})
    check_cpu_contig(*pr.first, pr.second);
  const int64_t M = means2d.size(0);
  const int W = int(width), H = int(height);
  auto fopt = means2d.options();
  at::Tensor d_m = torch::zeros({M, 2}, fopt);
  at::Tensor d_q = torch::zeros({M, 3}, fopt);
  at::Tensor d_o = torch::zeros({M}, fopt);
  at::Tensor d_c = torch::zeros({M, 3}, fopt);
  at::Tensor d_d = torch::zeros({M}, fopt);
  const int64_t P = tile_ids.numel();
  if (pair_rows) {
    check_cpu_contig(*pair_rows, "pair_rows");
    TORCH_CHECK(pair_rows->scalar_type() == at::kInt && pair_rows->numel() == P,
                "pair_rows must be the forward's int32 (pairs,) output");
  }
  const int32_t* prows = pair_rows ? pair_rows->data_ptr<int32_t>() : nullptr;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "raster3dgs_backward", [&] {
    using T = scalar_t;
    at::Tensor pgrad = torch::zeros({P, kGrad}, fopt);
    backward_impl<T>(means2d.data_ptr<T>(), conics.data_ptr<T>(), opacities.data_ptr<T>(),
                     colours.data_ptr<T>(), depths.data_ptr<T>(), radii.data_ptr<T>(),
                     tile_offsets.data_ptr<int64_t>(), tile_ids.data_ptr<int32_t>(), W, H, T_final.data_ptr<T>(),
                     last.data_ptr<int32_t>(), grad_color.data_ptr<T>(), grad_depth.data_ptr<T>(),
                     grad_T.data_ptr<T>(), prows, pgrad.data_ptr<T>());
    const int64_t* goff = g_offsets.data_ptr<int64_t>();
    const int64_t* gs = g_slots.data_ptr<int64_t>();
    const T* pg = pgrad.data_ptr<T>();
    T* dm = d_m.data_ptr<T>();
    T* dq = d_q.data_ptr<T>();
    T* dop = d_o.data_ptr<T>();
    T* dc = d_c.data_ptr<T>();
    T* dd = d_d.data_ptr<T>();
    dpges::parallel_for(0, M, 1024, [&](int64_t b, int64_t e) {
      for (int64_t g = b; g < e; ++g) {
        T acc[kGrad] = {};
        for (int64_t i = goff[g]; i < goff[g + 1]; ++i) {
          const T* q = pg + gs[i] * kGrad;
          for (int j = 0; j < kGrad; ++j) acc[j] += q[j];
        }
        dm[2 * g] = acc[0];
        dm[2 * g + 1] = acc[1];
        dq[3 * g] = acc[2];
        dq[3 * g + 1] = acc[3];
        dq[3 * g + 2] = acc[4];
        dop[g] = acc[5];
        dc[3 * g] = acc[6];
        dc[3 * g + 1] = acc[7];
        dc[3 * g + 2] = acc[8];
        dd[g] = acc[9];
      }
    });
  });
  return {d_m, d_q, d_o, d_c, d_d};
}

}  // namespace

// dpges sorted 3DGS rasterizer (stage B), CPU/OpenMP.
// Called as torch.ops.dpges_raster3dgs.<op>(...) (positional arguments; schemas inferred from the C++ types,
// except backward's, written out for its optional pair_rows).
TORCH_LIBRARY(dpges_raster3dgs, m) {
  DPGES_THREAD_OPS(m);
  m.def("forward", &raster3dgs_forward);    // sorted 3DGS forward (last output: pair_rows, for the backward)
  // sorted 3DGS backward; pair_rows (the forward's last output) is optional: without it every row
  // of every pair is evaluated (same result)
  m.def("backward(Tensor means2d, Tensor conics, Tensor opacities, Tensor colours, Tensor depths, Tensor radii, "
        "int width, int height, Tensor T_final, Tensor last, Tensor tile_offsets, Tensor tile_ids, "
        "Tensor g_offsets, Tensor g_slots, Tensor grad_color, Tensor grad_depth, Tensor grad_T, "
        "Tensor? pair_rows=None) -> Tensor[]",
        &raster3dgs_backward);
}
