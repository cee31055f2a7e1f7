// The part of libtorch the CPU launchers use: tensors, the three factories, the thread count and
// the op registry (TORCH_LIBRARY).  Deliberately not <torch/extension.h>: that header brings the
// whole C++ frontend and pybind11: parsing it took 18 s, most of each kernel's compile time on a
// 2-core machine; these take ~4 s (docs/ARCHITECTURE.md, "Kernel builds").  The ops are called
// from Python as torch.ops.<extension name>.<op> (dpges/kernels/_build.py).
#pragma once
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cstdint>

namespace torch {
// The launchers were written against the torch:: names; these are the same ATen objects.
using at::empty;
using at::empty_like;
using at::IntArrayRef;
using at::kBool;
using at::kDouble;
using at::kFloat;
constexpr auto kInt32 = at::kInt;  // as torch/types.h names them
constexpr auto kInt64 = at::kLong;
using at::Tensor;
using at::TensorOptions;
using at::zeros;
}  // namespace torch

namespace dpges {
namespace {  // one copy per extension (each is one translation unit)
// Threads of this extension's OpenMP regions; 0: torch's count.  Set through the op set_threads by
// dpges/kernels/_build.py::kernel_threads, so that training runs torch's own ops on one thread and
// the kernels on all cores without touching torch's setting around every call.
std::atomic<int> g_kernel_threads{0};
}  // namespace

inline int kernel_threads() {
  const int n = g_kernel_threads.load(std::memory_order_relaxed);
  return n > 0 ? n : std::max(1, at::get_num_threads());
}

// at::parallel_for on kernel_threads() OpenMP threads: f(b, e) on disjoint chunks of [begin, end)
// of at least `grain` elements (all at once when there are fewer).
template <typename F>
void parallel_for(int64_t begin, int64_t end, int64_t grain, const F& f) {
  const int64_t n = end - begin;
  if (n <= 0) return;
  const int nt = kernel_threads();
  const int64_t chunks = std::min<int64_t>(nt, std::max<int64_t>(1, n / std::max<int64_t>(1, grain)));
  if (chunks <= 1) return f(begin, end);
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t c = 0; c < chunks; ++c) f(begin + c * n / chunks, begin + (c + 1) * n / chunks);
}
}  // namespace dpges

// The thread ops every extension registers: set_threads(n) (0: torch's count) and num_threads().
#define DPGES_THREAD_OPS(m)                                                                          \
  m.def("set_threads", [](int64_t n) { dpges::g_kernel_threads.store(int(std::max<int64_t>(0, n))); }); \
  m.def("num_threads", []() -> int64_t { return dpges::kernel_threads(); })
