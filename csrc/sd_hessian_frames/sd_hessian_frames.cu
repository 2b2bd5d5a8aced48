// CUDA kernel of the projected symmetric Dirichlet Hessian's per-tet frames (see
// sd_hessian_frames.h).  One thread per tet (grid-stride) on the current stream, everything
// in registers; no atomics, so the frames are reproducible run to run.
// Registered under the CUDA dispatch key of torch_flatten_C (schema in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_hessian_frames/sd_hessian_frames.h"

#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
// c10/cuda/CUDAStream.h, not ATen/cuda/CUDAContext.h (see sd_density.cu).
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/macros/Macros.h>
#include <torch/library.h>

#include <algorithm>
#include <tuple>

#include "common/cuda_launch.cuh"
#include "common/tet_math.h"

namespace torch_flatten {
namespace {

using cuda_launch::kThreads;
using cuda_launch::n_blocks;
using cuda_launch::load3x3;
using cuda_launch::store3x3;

template <typename scalar_t>
__global__ void sd_hessian_frames_kernel(const scalar_t* __restrict__ x,
                                         const int64_t* __restrict__ tets,
                                         const scalar_t* __restrict__ rest_inv,
                                         const scalar_t* __restrict__ weights, bool clamp,
                                         int64_t n_tets, int64_t n_verts,
                                         scalar_t* __restrict__ u, scalar_t* __restrict__ rv,
                                         scalar_t* __restrict__ ls,
                                         scalar_t* __restrict__ la) {
  for (int64_t k = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; k < n_tets;
       k += (int64_t)blockDim.x * gridDim.x) {
    int64_t t[4];
    tet::load_tet_indices(tets, k, n_verts, t);
    scalar_t e[3][3], rik[3][3], f[3][3], uk[3][3], rvk[3][3], lsk[3][3], lak[3][3];
    tet::edge_matrix(x, t, e);
    load3x3(rest_inv + 9 * k, rik);
    tet::matmul(e, rik, f);
    tet::sd_hessian_frames_of(f, rik, weights[k], clamp, uk, rvk, lsk, lak);
    store3x3(uk, u + 9 * k);
    store3x3(rvk, rv + 9 * k);
    store3x3(lsk, ls + 9 * k);
    store3x3(lak, la + 9 * k);
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> sd_hessian_frames_cuda(
    const at::Tensor& verts_, const at::Tensor& tets_, const at::Tensor& rest_inv_,
    const at::Tensor& weights_, bool clamp) {
  check_frames_args(verts_, tets_, rest_inv_, weights_);
  c10::cuda::CUDAGuard guard(verts_.device());
  auto verts = verts_.contiguous();
  auto tets = tets_.contiguous();
  auto ri = rest_inv_.contiguous();
  auto w = weights_.contiguous();
  const int64_t n_tets = tets.size(0), n_verts = verts.size(0);
  auto u = at::empty({n_tets, 3, 3}, verts.options());
  auto rv = at::empty({n_tets, 3, 3}, verts.options());
  auto ls = at::empty({n_tets, 3, 3}, verts.options());
  auto la = at::empty({n_tets, 3, 3}, verts.options());
  if (n_tets == 0) return std::make_tuple(u, rv, ls, la);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(verts.scalar_type(), "sd_hessian_frames_cuda", [&] {
    sd_hessian_frames_kernel<scalar_t><<<n_blocks(n_tets), kThreads, 0, stream>>>(
        verts.data_ptr<scalar_t>(), tets.data_ptr<int64_t>(), ri.data_ptr<scalar_t>(),
        w.data_ptr<scalar_t>(), clamp, n_tets, n_verts, u.data_ptr<scalar_t>(),
        rv.data_ptr<scalar_t>(), ls.data_ptr<scalar_t>(), la.data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return std::make_tuple(u, rv, ls, la);
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CUDA, m) {
  m.impl("sd_hessian_frames", &torch_flatten::sd_hessian_frames_cuda);
}
