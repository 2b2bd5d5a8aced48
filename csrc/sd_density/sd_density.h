// Symmetric Dirichlet density of tet meshes: forward, analytic backward, fused weighted
// energy (and gradient).  The schemas are in ext.cpp; sd_density_cpu.cpp registers the
// CPU kernels under the CPU dispatch key and sd_density.cu the CUDA ones under CUDA.
//
// Shapes (N vertices, K tets), float32 or float64 (verts, rest_inv, grad_density and
// weights share one dtype), one device; non-contiguous inputs are made contiguous:
//   verts        (N, 3)     current vertex positions x
//   tets         (K, 4)     int64 vertex indices, in [0, N)
//   rest_inv     (K, 3, 3)  inverse rest edge matrices R = (Z_k B)^-1
//   grad_density (K,)       upstream gradient of the densities
//   weights      (K,)       per-tet weights w (e.g. normalised volumes)
// Per tet: E (3x3), column j = x[tets[k, j+1]] - x[tets[k, 0]];  J = E R;
//   D = ||J||_F^2 + ||J^-1||_F^2, +inf where det J <= 0.
//
//   sd_density(verts, tets, rest_inv) -> (K,) D
//   sd_density_backward(grad_density, verts, tets, rest_inv) -> (N, 3)
//       sum_k grad_density[k] dD_k/dx; tets with grad_density[k] == 0 add exactly 0.
//   sd_energy_fused(verts, tets, rest_inv, weights) -> () sum_{k: w_k != 0} w_k D_k
//   sd_energy_and_grad(verts, tets, rest_inv, weights) -> ((), (N, 3)) both in one pass.
//
// Determinism: on CPU every result is bitwise reproducible run to run and independent of
// the thread count (per-vertex sums in tet order, energy over fixed 4096-tet chunks).
// On CUDA the vertex gradients are scattered with atomicAdd (summation order, hence the
// last bits, may vary run to run); the energy is reduced deterministically.
#pragma once

#include <ATen/core/Tensor.h>

namespace torch_flatten {

// Shape / dtype / device checks, run first by every CPU and CUDA entry point.  per_tet:
// optional (K,) tensor (grad_density or weights) checked too.
inline void check_sd_args(const at::Tensor& verts, const at::Tensor& tets,
                          const at::Tensor& rest_inv, const at::Tensor* per_tet,
                          const char* what) {
  TORCH_CHECK(verts.dim() == 2 && verts.size(1) == 3, what, ": verts must be (N, 3), got ",
              verts.sizes());
  TORCH_CHECK(verts.scalar_type() == at::kFloat || verts.scalar_type() == at::kDouble, what,
              ": verts must be float32 or float64, got ", verts.scalar_type());
  TORCH_CHECK(tets.dim() == 2 && tets.size(1) == 4, what, ": tets must be (K, 4), got ",
              tets.sizes());
  TORCH_CHECK(tets.scalar_type() == at::kLong, what, ": tets must be int64");
  TORCH_CHECK(rest_inv.dim() == 3 && rest_inv.size(0) == tets.size(0) &&
                  rest_inv.size(1) == 3 && rest_inv.size(2) == 3,
              what, ": rest_inv must be (K, 3, 3), got ", rest_inv.sizes());
  TORCH_CHECK(rest_inv.scalar_type() == verts.scalar_type(), what,
              ": rest_inv dtype must match verts");
  TORCH_CHECK(tets.device() == verts.device() && rest_inv.device() == verts.device(), what,
              ": all tensors must be on one device");
  if (per_tet != nullptr) {
    TORCH_CHECK(per_tet->dim() == 1 && per_tet->size(0) == tets.size(0), what,
                ": per-tet tensor must be (K,), got ", per_tet->sizes());
    TORCH_CHECK(per_tet->scalar_type() == verts.scalar_type(), what,
                ": per-tet tensor dtype must match verts");
    TORCH_CHECK(per_tet->device() == verts.device(), what,
                ": all tensors must be on one device");
  }
}

}  // namespace torch_flatten
