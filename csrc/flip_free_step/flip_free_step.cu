// CUDA kernel of the per-tet flip-free step (see flip_free_step.h): one thread per tet,
// float64 arithmetic, the cubic of common/tet_math.h, on the current stream.  Registered
// under the CUDA dispatch key of torch_flatten_C (schema in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "flip_free_step/flip_free_step.h"

#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
// c10/cuda/CUDAStream.h, not ATen/cuda/CUDAContext.h: the stream is all we need, and the
// latter pulls in the cuBLAS/cuSPARSE/cuSOLVER headers (absent from a bare toolkit).
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/macros/Macros.h>
#include <torch/library.h>

#include <algorithm>

#include "common/tet_math.h"

namespace torch_flatten {
namespace {

constexpr int kThreads = 256;

template <typename scalar_t>
__global__ void flip_free_step_kernel(const scalar_t* __restrict__ x,
                                      const scalar_t* __restrict__ p,
                                      const int64_t* __restrict__ tets, int64_t n_tets,
                                      int64_t n_verts, double* __restrict__ out) {
  for (int64_t k = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; k < n_tets;
       k += (int64_t)blockDim.x * gridDim.x) {
    int64_t t[4];
    tet::load_tet_indices(tets, k, n_verts, t);
    double a[3][3], b[3][3];
#pragma unroll
    for (int j = 0; j < 3; ++j)
#pragma unroll
      for (int i = 0; i < 3; ++i) {
        a[i][j] = static_cast<double>(x[3 * t[j + 1] + i]) - static_cast<double>(x[3 * t[0] + i]);
        b[i][j] = static_cast<double>(p[3 * t[j + 1] + i]) - static_cast<double>(p[3 * t[0] + i]);
      }
    out[k] = tet::flip_free_step_of(a, b);
  }
}

at::Tensor flip_free_step_cuda(const at::Tensor& verts_, const at::Tensor& direction_,
                               const at::Tensor& tets_) {
  auto [v, d] = flip_free_step_inputs(verts_, direction_, tets_);
  c10::cuda::CUDAGuard guard(v.device());
  auto verts = v.contiguous();
  auto direction = d.contiguous();
  auto tets = tets_.contiguous();
  const int64_t n_tets = tets.size(0), n_verts = verts.size(0);
  auto out = at::empty({n_tets}, verts.options().dtype(at::kDouble));
  if (n_tets == 0) return out;
  const int64_t blocks =
      std::max<int64_t>(1, std::min<int64_t>((n_tets + kThreads - 1) / kThreads, 65535));
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(verts.scalar_type(), "flip_free_step_cuda", [&] {
    flip_free_step_kernel<scalar_t><<<blocks, kThreads, 0, stream>>>(
        verts.data_ptr<scalar_t>(), direction.data_ptr<scalar_t>(), tets.data_ptr<int64_t>(),
        n_tets, n_verts, out.data_ptr<double>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CUDA, m) {
  m.impl("flip_free_step", &torch_flatten::flip_free_step_cuda);
}
