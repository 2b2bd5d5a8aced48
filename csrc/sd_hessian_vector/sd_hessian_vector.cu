// CUDA kernel of the projected symmetric Dirichlet Hessian-vector product (see
// sd_hessian_vector.h).  One thread per tet (grid-stride) on the current stream; the
// corner values are scattered with atomicAdd, so the last bits may differ run to run.
// Registered under the CUDA dispatch key of torch_flatten_C (schema in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_hessian_vector/sd_hessian_vector.h"

#include <ATen/Dispatch.h>
#include <ATen/ops/zeros.h>
// c10/cuda/CUDAStream.h, not ATen/cuda/CUDAContext.h (see sd_density.cu).
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/macros/Macros.h>
#include <torch/library.h>

#include <algorithm>

#include "common/cuda_launch.cuh"
#include "common/tet_math.h"

namespace torch_flatten {
namespace {

using cuda_launch::kThreads;
using cuda_launch::n_blocks;
using cuda_launch::load3x3;

template <typename scalar_t>
__global__ void sd_hessian_vector_kernel(const scalar_t* __restrict__ x,
                                         const int64_t* __restrict__ tets,
                                         const scalar_t* __restrict__ u,
                                         const scalar_t* __restrict__ rv,
                                         const scalar_t* __restrict__ ls,
                                         const scalar_t* __restrict__ la, int64_t n_tets,
                                         int64_t n_verts, scalar_t* __restrict__ out) {
  for (int64_t k = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; k < n_tets;
       k += (int64_t)blockDim.x * gridDim.x) {
    int64_t t[4];
    tet::load_tet_indices(tets, k, n_verts, t);
    scalar_t e[3][3], uk[3][3], rk[3][3], lsk[3][3], lak[3][3], g[4][3];
    tet::edge_matrix(x, t, e);
    load3x3(u + 9 * k, uk);
    load3x3(rv + 9 * k, rk);
    load3x3(ls + 9 * k, lsk);
    load3x3(la + 9 * k, lak);
    tet::sd_hvp_corners(e, uk, rk, lsk, lak, g);
#pragma unroll
    for (int c = 0; c < 4; ++c)
#pragma unroll
      for (int i = 0; i < 3; ++i) atomicAdd(out + 3 * t[c] + i, g[c][i]);
  }
}

at::Tensor sd_hessian_vector_cuda(const at::Tensor& v_, const at::Tensor& tets_,
                                  const at::Tensor& u_, const at::Tensor& rv_,
                                  const at::Tensor& lam_sym_, const at::Tensor& lam_anti_) {
  check_hvp_args(v_, tets_, u_, rv_, lam_sym_, lam_anti_);
  c10::cuda::CUDAGuard guard(v_.device());
  auto v = v_.contiguous();
  auto tets = tets_.contiguous();
  auto u = u_.contiguous(), rv = rv_.contiguous();
  auto ls = lam_sym_.contiguous(), la = lam_anti_.contiguous();
  const int64_t n_tets = tets.size(0), n_verts = v.size(0);
  auto out = at::zeros({n_verts, 3}, v.options());
  if (n_tets == 0) return out;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "sd_hessian_vector_cuda", [&] {
    sd_hessian_vector_kernel<scalar_t><<<n_blocks(n_tets), kThreads, 0, stream>>>(
        v.data_ptr<scalar_t>(), tets.data_ptr<int64_t>(), u.data_ptr<scalar_t>(),
        rv.data_ptr<scalar_t>(), ls.data_ptr<scalar_t>(), la.data_ptr<scalar_t>(), n_tets,
        n_verts, out.data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CUDA, m) {
  m.impl("sd_hessian_vector", &torch_flatten::sd_hessian_vector_cuda);
}
