// CUDA kernels of the symmetric Dirichlet density (see sd_density.h for shapes).
// One thread per tet (grid-stride), the per-tet math of common/tet_math.h, on the current
// stream.  The backward scatters corner gradients with atomicAdd: the result is correct
// but its last bits may differ run to run (summation order).  The energy is reduced per
// block into float64 partials whose grid depends only on K, then summed by at::sum, so it
// is reproducible.  Registered under the CUDA dispatch key of torch_flatten_C (schemas in
// ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_density/sd_density.h"

#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
// c10/cuda/CUDAStream.h, not ATen/cuda/CUDAContext.h: the stream is all we need, and the
// latter pulls in the cuBLAS/cuSPARSE/cuSOLVER headers (absent from a bare toolkit).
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

template <typename scalar_t>
__device__ __forceinline__ void load_tet(const scalar_t* __restrict__ x,
                                         const int64_t* __restrict__ tets,
                                         const scalar_t* __restrict__ rinv, int64_t k,
                                         int64_t n_verts, int64_t t[4], scalar_t e[3][3],
                                         scalar_t r[3][3]) {
  tet::load_tet_indices(tets, k, n_verts, t);
  tet::edge_matrix(x, t, e);
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j) r[i][j] = rinv[9 * k + 3 * i + j];
}

template <typename scalar_t>
__global__ void sd_density_kernel(const scalar_t* __restrict__ x,
                                  const int64_t* __restrict__ tets,
                                  const scalar_t* __restrict__ rinv, int64_t n_tets,
                                  int64_t n_verts, scalar_t* __restrict__ out) {
  for (int64_t k = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; k < n_tets;
       k += (int64_t)blockDim.x * gridDim.x) {
    int64_t t[4];
    scalar_t e[3][3], r[3][3];
    load_tet(x, tets, rinv, k, n_verts, t, e, r);
    out[k] = tet::sd_density_of(e, r);
  }
}

// grad != nullptr: scatter w_k dD_k/dx into grad (atomicAdd).  partial != nullptr:
// per-block sum of w_k D_k (w_k != 0) into partial[blockIdx.x] (float64).
template <typename scalar_t>
__global__ void sd_grad_energy_kernel(const scalar_t* __restrict__ x,
                                      const int64_t* __restrict__ tets,
                                      const scalar_t* __restrict__ rinv,
                                      const scalar_t* __restrict__ w, int64_t n_tets,
                                      int64_t n_verts, scalar_t* __restrict__ grad,
                                      double* __restrict__ partial) {
  double acc = 0.0;
  for (int64_t k = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; k < n_tets;
       k += (int64_t)blockDim.x * gridDim.x) {
    const scalar_t wk = w[k];
    if (wk == scalar_t(0)) continue;  // exactly zero contribution, even if inverted
    int64_t t[4];
    scalar_t e[3][3], r[3][3];
    load_tet(x, tets, rinv, k, n_verts, t, e, r);
    if (grad != nullptr) {
      scalar_t g[4][3];
      const scalar_t d = tet::sd_corner_grads(e, r, wk, g);
      acc += static_cast<double>(wk) * static_cast<double>(d);
#pragma unroll
      for (int c = 0; c < 4; ++c)
#pragma unroll
        for (int i = 0; i < 3; ++i) atomicAdd(grad + 3 * t[c] + i, g[c][i]);
    } else {
      acc += static_cast<double>(wk) * static_cast<double>(tet::sd_density_of(e, r));
    }
  }
  if (partial == nullptr) return;
  // Block reduction in a fixed tree order (deterministic).
  __shared__ double sh[kThreads];
  sh[threadIdx.x] = acc;
  __syncthreads();
  for (int s = kThreads / 2; s > 0; s >>= 1) {
    if (threadIdx.x < s) sh[threadIdx.x] += sh[threadIdx.x + s];
    __syncthreads();
  }
  if (threadIdx.x == 0) partial[blockIdx.x] = sh[0];
}

struct Contig {
  at::Tensor verts, tets, rest_inv;
};

Contig contig(const at::Tensor& verts, const at::Tensor& tets, const at::Tensor& rest_inv) {
  return {verts.contiguous(), tets.contiguous(), rest_inv.contiguous()};
}

// Shared body of backward / energy / energy_and_grad.
std::tuple<at::Tensor, at::Tensor> grad_energy(const at::Tensor& verts_, const at::Tensor& tets_,
                                               const at::Tensor& rest_inv_,
                                               const at::Tensor& w_, bool want_grad,
                                               bool want_energy) {
  c10::cuda::CUDAGuard guard(verts_.device());
  auto in = contig(verts_, tets_, rest_inv_);
  auto w = w_.contiguous();
  const int64_t n_tets = in.tets.size(0), n_verts = in.verts.size(0);
  at::Tensor grad = want_grad ? at::zeros({n_verts, 3}, in.verts.options()) : at::Tensor();
  const int64_t blocks = n_blocks(n_tets);
  at::Tensor partial = at::zeros({want_energy ? blocks : 0}, in.verts.options().dtype(at::kDouble));
  if (n_tets > 0) {
    auto stream = c10::cuda::getCurrentCUDAStream();
    AT_DISPATCH_FLOATING_TYPES(in.verts.scalar_type(), "sd_grad_energy_cuda", [&] {
      sd_grad_energy_kernel<scalar_t><<<blocks, kThreads, 0, stream>>>(
          in.verts.data_ptr<scalar_t>(), in.tets.data_ptr<int64_t>(),
          in.rest_inv.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(), n_tets, n_verts,
          want_grad ? grad.data_ptr<scalar_t>() : nullptr,
          want_energy ? partial.data_ptr<double>() : nullptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  at::Tensor energy =
      want_energy ? partial.sum().to(in.verts.scalar_type()) : at::Tensor();
  return {energy, grad};
}

at::Tensor sd_density_cuda(const at::Tensor& verts_, const at::Tensor& tets_,
                           const at::Tensor& rest_inv_) {
  check_sd_args(verts_, tets_, rest_inv_, nullptr, "sd_density");
  c10::cuda::CUDAGuard guard(verts_.device());
  auto in = contig(verts_, tets_, rest_inv_);
  const int64_t n_tets = in.tets.size(0), n_verts = in.verts.size(0);
  auto out = at::empty({n_tets}, in.verts.options());
  if (n_tets == 0) return out;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(in.verts.scalar_type(), "sd_density_cuda", [&] {
    sd_density_kernel<scalar_t><<<n_blocks(n_tets), kThreads, 0, stream>>>(
        in.verts.data_ptr<scalar_t>(), in.tets.data_ptr<int64_t>(),
        in.rest_inv.data_ptr<scalar_t>(), n_tets, n_verts, out.data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

at::Tensor sd_density_backward_cuda(const at::Tensor& grad_density, const at::Tensor& verts,
                                    const at::Tensor& tets, const at::Tensor& rest_inv) {
  check_sd_args(verts, tets, rest_inv, &grad_density, "sd_density_backward");
  return std::get<1>(grad_energy(verts, tets, rest_inv, grad_density, true, false));
}

at::Tensor sd_energy_fused_cuda(const at::Tensor& verts, const at::Tensor& tets,
                                const at::Tensor& rest_inv, const at::Tensor& weights) {
  check_sd_args(verts, tets, rest_inv, &weights, "sd_energy_fused");
  return std::get<0>(grad_energy(verts, tets, rest_inv, weights, false, true));
}

std::tuple<at::Tensor, at::Tensor> sd_energy_and_grad_cuda(const at::Tensor& verts,
                                                           const at::Tensor& tets,
                                                           const at::Tensor& rest_inv,
                                                           const at::Tensor& weights) {
  check_sd_args(verts, tets, rest_inv, &weights, "sd_energy_and_grad");
  return grad_energy(verts, tets, rest_inv, weights, true, true);
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CUDA, m) {
  m.impl("sd_density", &torch_flatten::sd_density_cuda);
  m.impl("sd_density_backward", &torch_flatten::sd_density_backward_cuda);
  m.impl("sd_energy_fused", &torch_flatten::sd_energy_fused_cuda);
  m.impl("sd_energy_and_grad", &torch_flatten::sd_energy_and_grad_cuda);
}
