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
