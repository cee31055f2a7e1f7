// CPU (OpenMP) launcher of the per-primitive projection maths in projection_math.h: surfel
// ray-splat transforms and Gaussian EWA projection, forward and backward.  One primitive per loop
// iteration and no reductions, so results are independent of the thread count.  Python side:
// dpges/kernels/_projection_cpp.py (inputs are validated there / in projection.py).
#include "dpges_torch.h"

#include <vector>

#include "projection_math.h"

using torch::Tensor;
using namespace dpges::proj;

namespace {

template <typename T>
Camera<T> make_camera(const Tensor& viewmat, const Tensor& K) {
    const T* V = viewmat.data_ptr<T>();
    const T* k = K.data_ptr<T>();
    Camera<T> cam;
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) cam.R[3 * i + j] = V[4 * i + j];
        cam.t[i] = V[4 * i + 3];
    }
    for (int i = 0; i < 9; ++i) cam.K[i] = k[i];
    // campos = -Rc^T tc (camera_position)
    mat_t_vec(cam.R, cam.t, cam.campos);
    for (int i = 0; i < 3; ++i) cam.campos[i] = -cam.campos[i];
    return cam;
}

// A grad tensor is either empty (the output got no gradient: zero) or contiguous of `shape`;
// empty ones are replaced by zeros so that the loops need no per-output branches.
Tensor grad_or_zeros(const Tensor& g, const Tensor& like, torch::IntArrayRef shape, const char* what) {
    if (g.numel() == 0) return torch::zeros(shape, like.options());
    TORCH_CHECK(g.sizes() == shape && g.is_contiguous() && g.scalar_type() == like.scalar_type(), "grad of ", what,
                " must be contiguous ", shape, " of the input dtype");
    return g;
}

void check_common(const Tensor& means, const Tensor& quats, const Tensor& scales, int64_t sdim,
                  const Tensor& viewmat, const Tensor& K) {
    const int64_t n = means.size(0);
    TORCH_CHECK(means.dim() == 2 && means.size(1) == 3 && means.is_contiguous(), "means must be contiguous (N, 3)");
    TORCH_CHECK(quats.dim() == 2 && quats.size(1) == 4 && quats.size(0) == n && quats.is_contiguous(),
                "quats must be contiguous (N, 4)");
    TORCH_CHECK(scales.dim() == 2 && scales.size(1) == sdim && scales.size(0) == n && scales.is_contiguous(),
                "scales must be contiguous (N, ", sdim, ")");
    TORCH_CHECK(viewmat.dim() == 2 && viewmat.size(0) == 4 && viewmat.size(1) == 4 && viewmat.is_contiguous(),
                "viewmat must be contiguous (4, 4)");
    TORCH_CHECK(K.dim() == 2 && K.size(0) == 3 && K.size(1) == 3 && K.is_contiguous(), "K must be contiguous (3, 3)");
    for (const Tensor* t : {&quats, &scales, &viewmat, &K})
        TORCH_CHECK(t->scalar_type() == means.scalar_type(), "all inputs must share the dtype of means");
    TORCH_CHECK(means.device().is_cpu(), "the compiled projection runs on CPU tensors");
}

// ------------------------------------------------------------------------------------------
// surfels

template <typename T>
void surfels_forward_impl(const Camera<T>& cam, const T* p, const T* q, const T* s, int64_t N, T W, T H, T nr, T qd,
                          T* oM, T* od, T* om, T* orad, T* on, bool* ov, bool* of) {
#pragma omp parallel for schedule(static) num_threads(dpges::kernel_threads())
    for (int64_t i = 0; i < N; ++i) {
        SurfelOut<T> o;
        surfel_forward<T>(cam, p + 3 * i, q + 4 * i, s + 2 * i, W, H, nr, qd, o);
        for (int k = 0; k < 9; ++k) oM[9 * i + k] = o.M[k];
        od[i] = o.depth;
        om[2 * i] = o.m2[0], om[2 * i + 1] = o.m2[1];
        orad[2 * i] = o.radii[0], orad[2 * i + 1] = o.radii[1];
        for (int k = 0; k < 3; ++k) on[3 * i + k] = o.normal[k];
        ov[i] = o.valid;
        of[i] = o.flip;
    }
}

std::vector<Tensor> surfels_forward(Tensor means, Tensor quats, Tensor scales, Tensor viewmat, Tensor K, int64_t width,
                                    int64_t height, double near, double qd2) {
    check_common(means, quats, scales, 2, viewmat, K);
    const int64_t N = means.size(0);
    auto opt = means.options();
    Tensor M = torch::empty({N, 3, 3}, opt), depths = torch::empty({N}, opt), m2 = torch::empty({N, 2}, opt);
    Tensor radii = torch::empty({N, 2}, opt), normals = torch::empty({N, 3}, opt);
    Tensor valid = torch::empty({N}, opt.dtype(torch::kBool)), flip = torch::empty({N}, opt.dtype(torch::kBool));
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "surfels_forward", [&] {
        using T = scalar_t;
        surfels_forward_impl<T>(make_camera<T>(viewmat, K), means.data_ptr<T>(), quats.data_ptr<T>(),
                                scales.data_ptr<T>(), N, T(width), T(height), T(near), T(qd2), M.data_ptr<T>(),
                                depths.data_ptr<T>(), m2.data_ptr<T>(), radii.data_ptr<T>(), normals.data_ptr<T>(),
                                valid.data_ptr<bool>(), flip.data_ptr<bool>());
    });
    return {M, depths, m2, radii, normals, valid, flip};
}

template <typename T>
void surfels_backward_impl(const Camera<T>& cam, const T* p, const T* q, const T* s, const bool* v, const bool* fl,
                           int64_t N, const T* pgM, const T* pgd, const T* pgm, const T* pgn, T* odm, T* odq,
                           T* ods) {
#pragma omp parallel for schedule(static) num_threads(dpges::kernel_threads())
    for (int64_t i = 0; i < N; ++i) {
        // computed for every surfel (branch-free), then zeroed where the forward was invalid
        T dp[3], dq[4], ds[2];
        surfel_backward<T>(cam, p + 3 * i, q + 4 * i, s + 2 * i, fl[i], pgM + 9 * i, pgd[i], pgm + 2 * i, pgn + 3 * i,
                           dp, dq, ds);
        const bool vi = v[i];
        for (int k = 0; k < 3; ++k) odm[3 * i + k] = vi ? dp[k] : T(0);
        for (int k = 0; k < 4; ++k) odq[4 * i + k] = vi ? dq[k] : T(0);
        for (int k = 0; k < 2; ++k) ods[2 * i + k] = vi ? ds[k] : T(0);
    }
}

// Gradients of invalid surfels are zero (their outputs are constant zeros in the forward).
std::vector<Tensor> surfels_backward(Tensor means, Tensor quats, Tensor scales, Tensor viewmat, Tensor K, Tensor valid,
                                     Tensor flip, Tensor g_M, Tensor g_depths, Tensor g_m2, Tensor g_normals) {
    check_common(means, quats, scales, 2, viewmat, K);
    const int64_t N = means.size(0);
    TORCH_CHECK(valid.numel() == N && flip.numel() == N && valid.scalar_type() == torch::kBool &&
                    flip.scalar_type() == torch::kBool && valid.is_contiguous() && flip.is_contiguous(),
                "valid / flip must be contiguous bool (N,)");
    const Tensor gM = grad_or_zeros(g_M, means, {N, 3, 3}, "transmats");
    const Tensor gd = grad_or_zeros(g_depths, means, {N}, "depths");
    const Tensor gm = grad_or_zeros(g_m2, means, {N, 2}, "means2d");
    const Tensor gn = grad_or_zeros(g_normals, means, {N, 3}, "normals");
    Tensor dm = torch::empty_like(means), dq = torch::empty_like(quats), ds = torch::empty_like(scales);
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "surfels_backward", [&] {
        using T = scalar_t;
        surfels_backward_impl<T>(make_camera<T>(viewmat, K), means.data_ptr<T>(), quats.data_ptr<T>(),
                                 scales.data_ptr<T>(), valid.data_ptr<bool>(), flip.data_ptr<bool>(), N,
                                 gM.data_ptr<T>(), gd.data_ptr<T>(), gm.data_ptr<T>(), gn.data_ptr<T>(),
                                 dm.data_ptr<T>(), dq.data_ptr<T>(), ds.data_ptr<T>());
    });
    return {dm, dq, ds};
}

// ------------------------------------------------------------------------------------------
// Gaussians

template <typename T>
GaussOpts<T> make_opts(int64_t width, int64_t height, double near, double cutoff, bool has_mip, double mip,
                       double lim_x, double lim_y) {
    GaussOpts<T> o;
    o.W = T(width), o.H = T(height), o.near = T(near), o.cutoff = T(cutoff), o.mip = T(mip);
    o.lim_x = T(lim_x), o.lim_y = T(lim_y), o.has_mip = has_mip;
    return o;
}

template <typename T>
void gaussians_forward_impl(const Camera<T>& cam, const GaussOpts<T>& op, const T* p, const T* q, const T* s,
                            const T* sg, int64_t N, T* om, T* oc, T* oo, T* od, T* orad, bool* ov) {
#pragma omp parallel for schedule(static) num_threads(dpges::kernel_threads())
    for (int64_t i = 0; i < N; ++i) {
        GaussOut<T> o;
        gaussian_forward<T>(cam, op, p + 3 * i, q + 4 * i, s + 3 * i, sg[i], o);
        om[2 * i] = o.m2[0], om[2 * i + 1] = o.m2[1];
        for (int k = 0; k < 3; ++k) oc[3 * i + k] = o.conic[k];
        oo[i] = o.opac;
        od[i] = o.depth;
        orad[i] = o.radius;
        ov[i] = o.valid;
    }
}

template <typename T>
void gaussians_backward_impl(const Camera<T>& cam, const GaussOpts<T>& op, const T* p, const T* q, const T* s,
                             const T* sg, const bool* v, int64_t N, const T* pgm, const T* pgc, const T* pgo,
                             const T* pgd, T* odm, T* odq, T* ods, T* odo) {
#pragma omp parallel for schedule(static) num_threads(dpges::kernel_threads())
    for (int64_t i = 0; i < N; ++i) {
        // computed for every Gaussian (branch-free), then zeroed where the forward was invalid
        T dp[3], dq[4], ds[3], dsg;
        gaussian_backward<T>(cam, op, p + 3 * i, q + 4 * i, s + 3 * i, sg[i], pgm + 2 * i, pgc + 3 * i, pgo[i], pgd[i],
                             dp, dq, ds, dsg);
        const bool vi = v[i];
        for (int k = 0; k < 3; ++k) odm[3 * i + k] = vi ? dp[k] : T(0);
        for (int k = 0; k < 4; ++k) odq[4 * i + k] = vi ? dq[k] : T(0);
        for (int k = 0; k < 3; ++k) ods[3 * i + k] = vi ? ds[k] : T(0);
        odo[i] = vi ? dsg : T(0);
    }
}

void check_opacities(const Tensor& opacities, const Tensor& means) {
    TORCH_CHECK(opacities.dim() == 1 && opacities.size(0) == means.size(0) && opacities.is_contiguous() &&
                    opacities.scalar_type() == means.scalar_type(),
                "opacities must be contiguous (N,) of the dtype of means");
}

std::vector<Tensor> gaussians_forward(Tensor means, Tensor quats, Tensor scales, Tensor opacities, Tensor viewmat,
                                      Tensor K, int64_t width, int64_t height, double near, double cutoff,
                                      bool has_mip, double mip, double lim_x, double lim_y) {
    check_common(means, quats, scales, 3, viewmat, K);
    const int64_t N = means.size(0);
    check_opacities(opacities, means);
    auto opt = means.options();
    Tensor m2 = torch::empty({N, 2}, opt), conics = torch::empty({N, 3}, opt), opac = torch::empty({N}, opt);
    Tensor depths = torch::empty({N}, opt), radii = torch::empty({N}, opt);
    Tensor valid = torch::empty({N}, opt.dtype(torch::kBool));
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gaussians_forward", [&] {
        using T = scalar_t;
        gaussians_forward_impl<T>(make_camera<T>(viewmat, K),
                                  make_opts<T>(width, height, near, cutoff, has_mip, mip, lim_x, lim_y),
                                  means.data_ptr<T>(), quats.data_ptr<T>(), scales.data_ptr<T>(),
                                  opacities.data_ptr<T>(), N, m2.data_ptr<T>(), conics.data_ptr<T>(),
                                  opac.data_ptr<T>(), depths.data_ptr<T>(), radii.data_ptr<T>(),
                                  valid.data_ptr<bool>());
    });
    return {m2, conics, opac, depths, radii, valid};
}

std::vector<Tensor> gaussians_backward(Tensor means, Tensor quats, Tensor scales, Tensor opacities, Tensor viewmat,
                                       Tensor K, Tensor valid, int64_t width, int64_t height, double near,
                                       double cutoff, bool has_mip, double mip, double lim_x, double lim_y,
                                       Tensor g_m2, Tensor g_conics, Tensor g_opac, Tensor g_depths) {
    check_common(means, quats, scales, 3, viewmat, K);
    const int64_t N = means.size(0);
    check_opacities(opacities, means);
    TORCH_CHECK(valid.numel() == N && valid.scalar_type() == torch::kBool && valid.is_contiguous(),
                "valid must be contiguous bool (N,)");
    const Tensor gm = grad_or_zeros(g_m2, means, {N, 2}, "means2d");
    const Tensor gc = grad_or_zeros(g_conics, means, {N, 3}, "conics");
    const Tensor go = grad_or_zeros(g_opac, means, {N}, "opacities");
    const Tensor gd = grad_or_zeros(g_depths, means, {N}, "depths");
    Tensor dm = torch::empty_like(means), dq = torch::empty_like(quats), ds = torch::empty_like(scales),
           dsg = torch::empty_like(opacities);
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gaussians_backward", [&] {
        using T = scalar_t;
        gaussians_backward_impl<T>(make_camera<T>(viewmat, K),
                                   make_opts<T>(width, height, near, cutoff, has_mip, mip, lim_x, lim_y),
                                   means.data_ptr<T>(), quats.data_ptr<T>(), scales.data_ptr<T>(),
                                   opacities.data_ptr<T>(), valid.data_ptr<bool>(), N, gm.data_ptr<T>(),
                                   gc.data_ptr<T>(), go.data_ptr<T>(), gd.data_ptr<T>(), dm.data_ptr<T>(),
                                   dq.data_ptr<T>(), ds.data_ptr<T>(), dsg.data_ptr<T>());
    });
    return {dm, dq, ds, dsg};
}

}  // namespace

// DP-GES projection of surfels and Gaussians, forward and backward (CPU/OpenMP).
// Called as torch.ops.dpges_projection.<op>(...) (positional arguments; schemas inferred from the C++ types).
TORCH_LIBRARY(dpges_projection, m) {
    // surfels_forward(means, quats, scales, viewmat, K, width, height, near, qd2)
    //   -> [transmats, depths, means2d, radii, normals, valid, flip]
    DPGES_THREAD_OPS(m);
    m.def("surfels_forward", &surfels_forward);
    // surfels_backward(means, quats, scales, viewmat, K, valid, flip, g_transmats, g_depths, g_means2d, g_normals)
    //   -> [d_means, d_quats, d_scales]; empty grads mean zero
    m.def("surfels_backward", &surfels_backward);
    // gaussians_forward(means, quats, scales, opacities, viewmat, K, width, height, near, cutoff, has_mip, mip,
    //                   lim_x, lim_y) -> [means2d, conics, opacities, depths, radii, valid]
    m.def("gaussians_forward", &gaussians_forward);
    // gaussians_backward(means, quats, scales, opacities, viewmat, K, valid, width, height, near, cutoff, has_mip,
    //                    mip, lim_x, lim_y, g_means2d, g_conics, g_opacities, g_depths)
    //   -> [d_means, d_quats, d_scales, d_opacities]; empty grads mean zero
    m.def("gaussians_backward", &gaussians_backward);
}
