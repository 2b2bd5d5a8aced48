// Per-tet largest flip-free step along a direction (Smith & Schaefer 2015).  The schema
// is in ext.cpp; flip_free_step_cpu.cpp registers the CPU kernel under the CPU dispatch
// key and flip_free_step.cu the CUDA one under CUDA (flip_free_step_min has none).
//
// Shapes: verts (N, 3) and direction (N, 3) float32/float64 (computed in float64 whatever
// the input precision; mixed dtypes are promoted to float64), tets (K, 4) int64 in [0, N),
// one device; non-contiguous inputs are made contiguous.
//   flip_free_step(verts, direction, tets) -> (K,) float64
// Per tet, A = E(verts), B = E(direction) (column j = p[t[j+1]] - p[t[0]]) and
// det(A + tB) = d0 + d1 t + d2 t^2 + d3 t^3; the result is the smallest positive root
// (from the largest real root u of the monic cubic in u = 1/t), +inf when none is
// positive, 0 where d0 <= 0 (tet already inverted or collapsed).
//   flip_free_step_min(verts, direction, tets) -> () float64, CPU only
// The least of those steps (inf for no tet), equal to flip_free_step(...).amin(): the
// solver's bound for one mesh, skipping the root of every tet whose step provably
// exceeds the least found so far (flip_free_root_above in common/tet_math.h).
#pragma once

#include <ATen/core/Tensor.h>

#include <utility>

namespace torch_flatten {

// The checks and dtype rule run first by the CPU and CUDA entry points: returns (verts,
// direction) as the kernels take them, both float32 or both float64 (anything else, or
// mixed, promoted to float64).
inline std::pair<at::Tensor, at::Tensor> flip_free_step_inputs(const at::Tensor& verts,
                                                               const at::Tensor& direction,
                                                               const at::Tensor& tets) {
  TORCH_CHECK(verts.dim() == 2 && verts.size(1) == 3, "flip_free_step: verts must be (N, 3)");
  TORCH_CHECK(direction.sizes() == verts.sizes(),
              "flip_free_step: direction must have verts' shape");
  TORCH_CHECK(at::isFloatingType(verts.scalar_type()) &&
                  at::isFloatingType(direction.scalar_type()),
              "flip_free_step: verts and direction must be floating point");
  TORCH_CHECK(tets.dim() == 2 && tets.size(1) == 4, "flip_free_step: tets must be (K, 4)");
  TORCH_CHECK(tets.scalar_type() == at::kLong, "flip_free_step: tets must be int64");
  TORCH_CHECK(direction.device() == verts.device() && tets.device() == verts.device(),
              "flip_free_step: all tensors must be on one device");
  const auto st = verts.scalar_type();
  if (st != direction.scalar_type() || (st != at::kFloat && st != at::kDouble))
    return {verts.to(at::kDouble), direction.to(at::kDouble)};
  return {verts, direction};
}

}  // namespace torch_flatten
