// The photometric loss's two image terms, L1 and SSIM, in one pass with their gradient
// (CPU/OpenMP).  Reference: dpges/kernels/ssim.py (SSIM; docs/METHOD.md §7, "How L_rgb is computed here") and
// dpges/train/losses.py::l1; the Python side is dpges/kernels/_image_loss_cpp.py.
//
// Why compiled: the reference SSIM is ~20 torch ops on (H, W, 3) images plus two grouped
// convolutions, and autograd adds as many again for the backward; at 200x200 they cost ~8 ms of a
// training iteration, every iteration of every stage, for ~20 M multiply-adds of work.
//
// Inputs x (rendered) and y (ground truth), both (H, W, C) contiguous in the dpges image layout.
// With the separable zero-padded Gaussian window w = g g^T (g of odd length K, radius R = K/2):
//
//   mu_x = w * x,  mu_y = w * y,  e_xx = w * x^2,  e_yy = w * y^2,  e_xy = w * (x y)
//   S    = N1 N2 / (D1 D2),  N1 = 2 mu_x mu_y + C1,  N2 = 2 (e_xy - mu_x mu_y) + C2,
//          D1 = mu_x^2 + mu_y^2 + C1,  D2 = (e_xx - mu_x^2) + (e_yy - mu_y^2) + C2
//   ssim = mean(S) over every pixel and channel,   l1 = mean |x - y|
//
// Gradient of ssim in x (y is a constant: the ground truth).  With the per-pixel partials
//   A1 = dS/dmu_x = 2 mu_y (N2 - N1) / (D1 D2) + 2 mu_x S (1/D2 - 1/D1),
//   A2 = dS/de_xx = -S / D2,   A3 = dS/de_xy = 2 N1 / (D1 D2),
// and since the zero-padded blur's adjoint is the same blur (g is symmetric),
//   d ssim / d x = (w * A1 + 2 x (w * A2) + y (w * A3)) / (H W C).
// The forward computes that map when asked (training always back-propagates; it saves keeping
// five statistics maps alive for a separate backward), the backward only scales and adds.
//
// Every output element is computed by one thread in a fixed order and the means are sums of
// per-row double partial sums added in row order, so results do not depend on the thread count.
#include "dpges_torch.h"

#include <cmath>
#include <memory>
#include <vector>

namespace {

using torch::Tensor;

constexpr double kC1 = 0.01 * 0.01;
constexpr double kC2 = 0.03 * 0.03;

// out[j] = sum_k g[k] in[j + (k - R) * C] over the k where that index lies in the row [0, M):
// the horizontal zero-padded blur of one image row of M = W * C interleaved values.
template <typename T>
inline void blur_row(const T* in, T* out, int64_t M, int64_t C, const T* g, int K) {
    const int R = K / 2;
    for (int64_t j = 0; j < M; ++j) out[j] = T(0);
    for (int k = 0; k < K; ++k) {
        const int64_t off = int64_t(k - R) * C;
        const int64_t j0 = std::max<int64_t>(0, -off), j1 = std::min<int64_t>(M, M - off);
        const T gk = g[k];
#pragma omp simd
        for (int64_t j = j0; j < j1; ++j) out[j] += gk * in[j + off];
    }
}

// out[j] = sum_k g[k] rows[r + k - R][j] over the rows inside [0, H): the vertical blur of row r.
template <typename T>
inline void blur_col(const T* plane, T* out, int64_t r, int64_t H, int64_t M, const T* g, int K) {
    const int R = K / 2;
    for (int64_t j = 0; j < M; ++j) out[j] = T(0);
    for (int k = 0; k < K; ++k) {
        const int64_t rr = r + k - R;
        if (rr < 0 || rr >= H) continue;
        const T* src = plane + rr * M;
        const T gk = g[k];
#pragma omp simd
        for (int64_t j = 0; j < M; ++j) out[j] += gk * src[j];
    }
}

template <typename T>
void l1_ssim_impl(const T* x, const T* y, int64_t H, int64_t W, int64_t C, const T* g, int K, bool want_grad,
                  double* l1_out, double* ssim_out, T* grad) {
    const int64_t M = W * C, P = H * M;
    // Horizontally blurred statistics, 5 planes of (H, M), reused for the 3 partials' blur; not
    // zero-initialised (every element is written before it is read).
    std::unique_ptr<T[]> hb(new T[5 * P]);
    std::unique_ptr<T[]> part(new T[want_grad ? 3 * P : 1]);
    std::vector<double> row_l1(H), row_s(H);
    const T c1 = T(kC1), c2 = T(kC2);

    dpges::parallel_for(0, H, 8, [&](int64_t r0, int64_t r1) {
        std::unique_ptr<T[]> st(new T[5 * M]);
        for (int64_t r = r0; r < r1; ++r) {
            const T* xr = x + r * M;
            const T* yr = y + r * M;
            T *sx = st.get(), *sy = sx + M, *sxx = sy + M, *syy = sxx + M, *sxy = syy + M;
#pragma omp simd
            for (int64_t j = 0; j < M; ++j) {
                sx[j] = xr[j];
                sy[j] = yr[j];
                sxx[j] = xr[j] * xr[j];
                syy[j] = yr[j] * yr[j];
                sxy[j] = xr[j] * yr[j];
            }
            for (int s = 0; s < 5; ++s) blur_row<T>(st.get() + s * M, hb.get() + s * P + r * M, M, C, g, K);
        }
    });

    dpges::parallel_for(0, H, 8, [&](int64_t r0, int64_t r1) {
        std::unique_ptr<T[]> v(new T[9 * M]);
        for (int64_t r = r0; r < r1; ++r) {
            for (int s = 0; s < 5; ++s) blur_col<T>(hb.get() + s * P, v.get() + s * M, r, H, M, g, K);
            const T *mx = v.get(), *my = mx + M, *exx = my + M, *eyy = exx + M, *exy = eyy + M;
            T* sr = v.get() + 5 * M;  // S of this row, summed below in double
            // the partials go to the gradient's planes, or to scratch rows when none is wanted
            T* a1 = want_grad ? part.get() + r * M : v.get() + 6 * M;
            T* a2 = want_grad ? part.get() + P + r * M : v.get() + 7 * M;
            T* a3 = want_grad ? part.get() + 2 * P + r * M : v.get() + 8 * M;
#pragma omp simd
            for (int64_t j = 0; j < M; ++j) {
                const T mxy = mx[j] * my[j], mx2 = mx[j] * mx[j], my2 = my[j] * my[j];
                const T n1 = T(2) * mxy + c1, n2 = T(2) * (exy[j] - mxy) + c2;
                const T d1 = mx2 + my2 + c1, d2 = (exx[j] - mx2) + (eyy[j] - my2) + c2;
                const T inv_den = T(1) / (d1 * d2), s = n1 * n2 * inv_den;
                sr[j] = s;
                a1[j] = T(2) * my[j] * (n2 - n1) * inv_den + T(2) * mx[j] * s * (T(1) / d2 - T(1) / d1);
                a2[j] = -s / d2;
                a3[j] = T(2) * n1 * inv_den;
            }
            const T* xr = x + r * M;
            const T* yr = y + r * M;
            double sum_s = 0.0, sum_l1 = 0.0;
#pragma omp simd reduction(+ : sum_s, sum_l1)
            for (int64_t j = 0; j < M; ++j) {
                sum_s += double(sr[j]);
                sum_l1 += double(std::abs(xr[j] - yr[j]));
            }
            row_s[r] = sum_s;
            row_l1[r] = sum_l1;
        }
    });
    double ts = 0.0, tl = 0.0;
    for (int64_t r = 0; r < H; ++r) {
        ts += row_s[r];
        tl += row_l1[r];
    }
    *ssim_out = ts / double(P);
    *l1_out = tl / double(P);
    if (!want_grad) return;

    dpges::parallel_for(0, H, 8, [&](int64_t r0, int64_t r1) {
        for (int64_t r = r0; r < r1; ++r)
            for (int s = 0; s < 3; ++s) blur_row<T>(part.get() + s * P + r * M, hb.get() + s * P + r * M, M, C, g, K);
    });
    const T inv_n = T(1.0 / double(P));
    dpges::parallel_for(0, H, 8, [&](int64_t r0, int64_t r1) {
        std::unique_ptr<T[]> v(new T[3 * M]);
        for (int64_t r = r0; r < r1; ++r) {
            for (int s = 0; s < 3; ++s) blur_col<T>(hb.get() + s * P, v.get() + s * M, r, H, M, g, K);
            const T *b1 = v.get(), *b2 = b1 + M, *b3 = b2 + M;
            const T* xr = x + r * M;
            const T* yr = y + r * M;
            T* gr = grad + r * M;
#pragma omp simd
            for (int64_t j = 0; j < M; ++j) gr[j] = (b1[j] + T(2) * xr[j] * b2[j] + yr[j] * b3[j]) * inv_n;
        }
    });
}

// (a pragma may not stand inside the dispatch macro's argument, hence a function)
template <typename T>
void l1_ssim_backward_impl(const T* x, const T* y, const T* dssim, int64_t n, double g_l1, double g_ssim, T* out) {
    const T a = T(g_l1 / double(n)), b = T(g_ssim);
    dpges::parallel_for(0, n, 16384, [&](int64_t i0, int64_t i1) {
#pragma omp simd
        for (int64_t i = i0; i < i1; ++i) {
            const T d = x[i] - y[i];
            const T sg = d > T(0) ? T(1) : (d < T(0) ? T(-1) : T(0));
            out[i] = a * sg + b * dssim[i];
        }
    });
}

void check_images(const Tensor& x, const Tensor& y, const Tensor& g) {
    TORCH_CHECK(x.dim() == 3 && x.is_contiguous(), "img must be a contiguous (H, W, C) tensor");
    TORCH_CHECK(y.sizes() == x.sizes() && y.is_contiguous() && y.scalar_type() == x.scalar_type(),
                "gt must be a contiguous tensor of img's shape and dtype");
    TORCH_CHECK(g.dim() == 1 && g.size(0) % 2 == 1 && g.is_contiguous() && g.scalar_type() == x.scalar_type(),
                "window must be a contiguous 1-D tensor of odd length and img's dtype");
}

// l1_ssim_forward(img, gt, window, want_grad) -> [l1 (0-dim), ssim (0-dim), d ssim / d img (H, W, C)
// or empty], in img's dtype (the means are summed in double)
std::vector<Tensor> l1_ssim_forward(Tensor x, Tensor y, Tensor g, bool want_grad) {
    check_images(x, y, g);
    const int64_t H = x.size(0), W = x.size(1), C = x.size(2);
    Tensor l1 = torch::empty({}, x.options()), s = torch::empty({}, x.options());
    Tensor grad = want_grad ? torch::empty_like(x) : torch::empty({0}, x.options());
    AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "l1_ssim_forward", [&] {
        double l1v = 0.0, sv = 0.0;
        l1_ssim_impl<scalar_t>(x.data_ptr<scalar_t>(), y.data_ptr<scalar_t>(), H, W, C, g.data_ptr<scalar_t>(),
                               int(g.size(0)), want_grad, &l1v, &sv, want_grad ? grad.data_ptr<scalar_t>() : nullptr);
        *l1.data_ptr<scalar_t>() = scalar_t(l1v);
        *s.data_ptr<scalar_t>() = scalar_t(sv);
    });
    return {l1, s, grad};
}

// l1_ssim_backward(img, gt, d_ssim_map, g_l1, g_ssim) -> d img = g_l1 sign(img - gt) / (H W C)
// + g_ssim d_ssim_map  (sign(0) = 0, as torch's abs)
Tensor l1_ssim_backward(Tensor x, Tensor y, Tensor dssim, double g_l1, double g_ssim) {
    TORCH_CHECK(dssim.sizes() == x.sizes() && dssim.is_contiguous() && dssim.scalar_type() == x.scalar_type(),
                "d_ssim_map must be contiguous, of img's shape and dtype");
    TORCH_CHECK(y.sizes() == x.sizes() && y.is_contiguous() && x.is_contiguous() && y.scalar_type() == x.scalar_type(),
                "img and gt must be contiguous, of one shape and dtype");
    Tensor out = torch::empty_like(x);
    AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "l1_ssim_backward", [&] {
        l1_ssim_backward_impl<scalar_t>(x.data_ptr<scalar_t>(), y.data_ptr<scalar_t>(), dssim.data_ptr<scalar_t>(),
                                        x.numel(), g_l1, g_ssim, out.data_ptr<scalar_t>());
    });
    return out;
}


// ---- 2DGS normal consistency against the depth-derived normal (stage A's L_n) -----------------
//
// Reference: dpges/kernels/geometry.py::normal_consistency_from_depth (backend "torch": its
// depth_to_normal times the weight, then the mean; docs/METHOD.md §7).  Inputs: the rendered normal n (H, W, 3), the
// surface depth D (H, W), a per-pixel weight a (H, W) (the detached alpha: a constant), the
// world->camera [R | t] and intrinsics (fx, fy, cx, cy).  With the pixel ray r = ((i + 0.5 - cx) /
// fx, (j + 0.5 - cy) / fy, 1) of pixel (row j, column i), its world point P = R^T (D r - t), and on
// interior pixels
//   dy = P[j+1, i] - P[j-1, i],  dx = P[j, i+1] - P[j, i-1],  c = dy x dx,
//   v = c / max(|c|, 1e-12)  (v = 0 on the 1-pixel border),
//   L = (1 / HW) sum_x (1 - a(x) n(x) . v(x)).
// Gradients (g = dL_total / dL):
//   dL/dn = -g a v / HW;   with g_v = -g a n / HW,  g_c = (g_v - v (v . g_v)) / |c|  (g_v / 1e-12
//   when |c| <= 1e-12, as F.normalize's clamp),  g_dy = dx x g_c,  g_dx = g_c x dy,
//   g_P[j, i] = g_dy[j-1, i] - g_dy[j+1, i] + g_dx[j, i-1] - g_dx[j, i+1]  (zero outside the interior),
//   dL/dD = g_P . (R^T r)   (the translation cancels in the differences but not in P itself).
// The backward gathers instead of scattering, so every output is written by one thread.

constexpr double kNormalEps = 1e-12;

struct DepthCamera {
    double R[9], t[3], fx, fy, cx, cy;
};

DepthCamera depth_camera(const Tensor& viewmat, const Tensor& K) {
    TORCH_CHECK(viewmat.sizes() == torch::IntArrayRef({4, 4}) && K.sizes() == torch::IntArrayRef({3, 3}),
                "viewmat must be (4, 4) and K (3, 3)");
    Tensor V = viewmat.to(torch::kDouble).contiguous(), k = K.to(torch::kDouble).contiguous();
    const double *v = V.data_ptr<double>(), *kk = k.data_ptr<double>();
    DepthCamera c;
    for (int a = 0; a < 3; ++a) {
        for (int b = 0; b < 3; ++b) c.R[3 * a + b] = v[4 * a + b];
        c.t[a] = v[4 * a + 3];
    }
    c.fx = kk[0], c.fy = kk[4], c.cx = kk[2], c.cy = kk[5];
    return c;
}

// P (H, W, 3) world points and w (H, W, 3) = R^T r (dP/dD) of every pixel.
template <typename T>
void depth_points(const T* D, int64_t H, int64_t W, const DepthCamera& c, T* P, T* w) {
    T R[9], t[3];
    for (int q = 0; q < 9; ++q) R[q] = T(c.R[q]);
    for (int q = 0; q < 3; ++q) t[q] = T(c.t[q]);
    const T fx = T(c.fx), fy = T(c.fy), cx = T(c.cx), cy = T(c.cy);
    dpges::parallel_for(0, H, 16, [&](int64_t j0, int64_t j1) {
        for (int64_t j = j0; j < j1; ++j) {
            const T ry = (T(j) + T(0.5) - cy) / fy;
            for (int64_t i = 0; i < W; ++i) {
                const T rx = (T(i) + T(0.5) - cx) / fx, d = D[j * W + i];
                const T cam[3] = {rx * d - t[0], ry * d - t[1], d - t[2]}, r[3] = {rx, ry, T(1)};
                T* p = P + 3 * (j * W + i);
                T* ww = w + 3 * (j * W + i);
                for (int k = 0; k < 3; ++k) {
                    p[k] = R[k] * cam[0] + R[3 + k] * cam[1] + R[6 + k] * cam[2];
                    ww[k] = R[k] * r[0] + R[3 + k] * r[1] + R[6 + k] * r[2];
                }
            }
        }
    });
}

// dy, dx, c = dy x dx and |c| at interior pixel (j, i).
template <typename T>
inline void depth_cross(const T* P, int64_t W, int64_t j, int64_t i, T* dy, T* dx, T* c, T& nc) {
    const T *pu = P + 3 * ((j + 1) * W + i), *pd = P + 3 * ((j - 1) * W + i);
    const T *pr = P + 3 * (j * W + i + 1), *pl = P + 3 * (j * W + i - 1);
    for (int k = 0; k < 3; ++k) dy[k] = pu[k] - pd[k], dx[k] = pr[k] - pl[k];
    c[0] = dy[1] * dx[2] - dy[2] * dx[1];
    c[1] = dy[2] * dx[0] - dy[0] * dx[2];
    c[2] = dy[0] * dx[1] - dy[1] * dx[0];
    nc = std::sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
}

template <typename T>
double normal_consistency_impl(const T* n, const T* D, const T* a, int64_t H, int64_t W, const DepthCamera& cam,
                               bool want_grad, T g, T* g_n, T* g_D) {
    std::vector<T> P(3 * H * W), w(3 * H * W);
    depth_points<T>(D, H, W, cam, P.data(), w.data());
    std::vector<double> rows(H, 0.0);
    std::vector<T> gdy, gdx;
    if (want_grad) gdy.assign(3 * H * W, T(0)), gdx.assign(3 * H * W, T(0));
    const T inv_hw = T(1.0 / double(H * W));
    dpges::parallel_for(0, H, 16, [&](int64_t j0, int64_t j1) {
        for (int64_t j = j0; j < j1; ++j) {
            double acc = 0.0;
            for (int64_t i = 0; i < W; ++i) {
                const int64_t x = j * W + i;
                T v[3] = {T(0), T(0), T(0)}, dy[3], dx[3], c[3], nc = T(0);
                const bool inner = j > 0 && j < H - 1 && i > 0 && i < W - 1;
                if (inner) {
                    depth_cross<T>(P.data(), W, j, i, dy, dx, c, nc);
                    const T den = nc > T(kNormalEps) ? nc : T(kNormalEps);
                    for (int k = 0; k < 3; ++k) v[k] = c[k] / den;
                }
                const T* nx = n + 3 * x;
                const T dot = nx[0] * v[0] + nx[1] * v[1] + nx[2] * v[2];
                acc += double(T(1) - a[x] * dot);
                if (!want_grad) continue;
                for (int k = 0; k < 3; ++k) g_n[3 * x + k] = -g * a[x] * v[k] * inv_hw;
                if (!inner) continue;
                T gv[3], gc[3];
                for (int k = 0; k < 3; ++k) gv[k] = -g * a[x] * nx[k] * inv_hw;
                if (nc > T(kNormalEps)) {
                    const T vg = v[0] * gv[0] + v[1] * gv[1] + v[2] * gv[2];
                    for (int k = 0; k < 3; ++k) gc[k] = (gv[k] - v[k] * vg) / nc;
                } else {
                    for (int k = 0; k < 3; ++k) gc[k] = gv[k] / T(kNormalEps);
                }
                T* ga = gdy.data() + 3 * x;
                T* gb = gdx.data() + 3 * x;
                ga[0] = dx[1] * gc[2] - dx[2] * gc[1];
                ga[1] = dx[2] * gc[0] - dx[0] * gc[2];
                ga[2] = dx[0] * gc[1] - dx[1] * gc[0];
                gb[0] = gc[1] * dy[2] - gc[2] * dy[1];
                gb[1] = gc[2] * dy[0] - gc[0] * dy[2];
                gb[2] = gc[0] * dy[1] - gc[1] * dy[0];
            }
            rows[j] = acc;
        }
    });
    if (want_grad) {
        // gdy / gdx are zero outside the interior, so the neighbours below are read only in range
        dpges::parallel_for(0, H, 16, [&](int64_t j0, int64_t j1) {
            for (int64_t j = j0; j < j1; ++j)
                for (int64_t i = 0; i < W; ++i) {
                    T gp[3] = {T(0), T(0), T(0)};
                    for (int k = 0; k < 3; ++k) {
                        if (j > 0) gp[k] += gdy[3 * ((j - 1) * W + i) + k];
                        if (j < H - 1) gp[k] -= gdy[3 * ((j + 1) * W + i) + k];
                        if (i > 0) gp[k] += gdx[3 * (j * W + i - 1) + k];
                        if (i < W - 1) gp[k] -= gdx[3 * (j * W + i + 1) + k];
                    }
                    const T* ww = w.data() + 3 * (j * W + i);
                    g_D[j * W + i] = gp[0] * ww[0] + gp[1] * ww[1] + gp[2] * ww[2];
                }
        });
    }
    double total = 0.0;
    for (int64_t j = 0; j < H; ++j) total += rows[j];
    return total / double(H * W);
}

void check_normal_inputs(const Tensor& n, const Tensor& D, const Tensor& a) {
    TORCH_CHECK(D.dim() == 2 && D.is_contiguous(), "depth must be a contiguous (H, W) tensor");
    TORCH_CHECK(n.dim() == 3 && n.size(0) == D.size(0) && n.size(1) == D.size(1) && n.size(2) == 3 &&
                    n.is_contiguous() && n.scalar_type() == D.scalar_type(),
                "normal must be a contiguous (H, W, 3) tensor of depth's dtype");
    TORCH_CHECK(a.sizes() == D.sizes() && a.is_contiguous() && a.scalar_type() == D.scalar_type(),
                "weight must be a contiguous (H, W) tensor of depth's dtype");
}

// normal_consistency_forward(normal, depth, weight, viewmat, K, want_grad) -> [L (0-dim), dL/dnormal
// (H, W, 3), dL/ddepth (H, W)] (the gradients of L itself, empty unless want_grad)
std::vector<Tensor> normal_consistency_forward(Tensor n, Tensor D, Tensor a, Tensor viewmat, Tensor K,
                                               bool want_grad) {
    check_normal_inputs(n, D, a);
    const DepthCamera cam = depth_camera(viewmat, K);
    const int64_t H = D.size(0), W = D.size(1);
    Tensor loss = torch::empty({}, D.options());
    Tensor g_n = want_grad ? torch::empty_like(n) : torch::empty({0}, D.options());
    Tensor g_D = want_grad ? torch::empty_like(D) : torch::empty({0}, D.options());
    AT_DISPATCH_FLOATING_TYPES(D.scalar_type(), "normal_consistency_forward", [&] {
        const double l = normal_consistency_impl<scalar_t>(
            n.data_ptr<scalar_t>(), D.data_ptr<scalar_t>(), a.data_ptr<scalar_t>(), H, W, cam, want_grad,
            scalar_t(1), want_grad ? g_n.data_ptr<scalar_t>() : nullptr, want_grad ? g_D.data_ptr<scalar_t>() : nullptr);
        *loss.data_ptr<scalar_t>() = scalar_t(l);
    });
    return {loss, g_n, g_D};
}
}  // namespace

// L1 + SSIM of two images with the gradient in the first, and 2DGS normal consistency (CPU/OpenMP).
// Called as torch.ops.dpges_image_loss.<op>(...) (positional arguments).
TORCH_LIBRARY(dpges_image_loss, m) {
    DPGES_THREAD_OPS(m);
    m.def("l1_ssim_forward", &l1_ssim_forward);
    m.def("l1_ssim_backward", &l1_ssim_backward);
    // normal_consistency_forward(normal, depth, weight, viewmat, K, want_grad) -> [L, dL/dnormal, dL/ddepth]
    m.def("normal_consistency_forward", &normal_consistency_forward);
}
