// Shared macros for dpges kernels. The per-pixel / per-primitive maths lives in header-only
// functions marked DPGES_HD so that a CUDA launcher can reuse them unchanged later; the CPU
// launchers (OpenMP) live in the .cpp files.
#pragma once
#include <cmath>
#include <cstdint>

#if defined(__CUDACC__)
#define DPGES_HD __host__ __device__ __forceinline__
#else
#define DPGES_HD inline
#endif

namespace dpges {
// Alpha / support threshold shared by every kernel (GES, 2DGS, 3DGS): 1/255.
constexpr double kMinAlpha = 1.0 / 255.0;
}  // namespace dpges
