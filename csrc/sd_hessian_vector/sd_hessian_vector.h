// Matrix-free projected symmetric Dirichlet Hessian times a vector field (the hot loop of
// the projected Newton CG, torch_flatten/optim.py::NewtonDirection).  The schema is in
// ext.cpp; sd_hessian_vector_cpu.cpp registers the CPU kernel under the CPU dispatch key
// and sd_hessian_vector.cu the CUDA one under CUDA.
//
// Shapes (N vertices, K tets), float32 or float64 (v, u, rv, lam_sym, lam_anti share one
// dtype), one device; non-contiguous inputs are made contiguous:
//   v        (N, 3)     the vector field the Hessian is applied to
//   tets     (K, 4)     int64 vertex indices, in [0, N)
//   u        (K, 3, 3)  left rotations U of F = U diag(s) V^T
//   rv       (K, 3, 3)  (Z_k B)^-1 V, so that dF V = dE rv
//   lam_sym  (K, 3, 3)  weights of sym(R) (scaling / flip modes), times the tet weights
//   lam_anti (K, 3, 3)  weights of skew(R) (clamped twist modes), times the tet weights
// (the frames of torch_flatten.symmetric_dirichlet.sd_projected_hessian_frames).
// Per tet (sd_hessian_vector_reference, operation for operation):
//   E (3x3), column j = v[tets[k, j+1]] - v[tets[k, 0]];  R = (U^T E) rv;
//   out = lam_sym * ((R + R^T) / 2) + lam_anti * ((R - R^T) / 2)  (elementwise);
//   G = (U out) rv^T;  vertex j+1 gets column j of G, vertex 0 minus the sum of the columns.
//
//   sd_hessian_vector(v, tets, u, rv, lam_sym, lam_anti) -> (N, 3)
//
// Determinism: on CPU bitwise reproducible (one thread; each tet adds its corners to its
// vertices in tet order, the order of common/gather.h).  On CUDA
// the corners are scattered with atomicAdd (last bits may vary run to run).
#pragma once

#include <ATen/core/Tensor.h>

#include "common/tet_math.h"

namespace torch_flatten {
namespace tet {

// Per-corner values g[c][xyz] of the projected Hessian-vector product of one tet (see
// above).  e is the edge matrix of v; u, rv, ls, la the tet's frames.
template <typename scalar_t>
TF_HD void sd_hvp_corners(const scalar_t e[3][3], const scalar_t u[3][3],
                          const scalar_t rv[3][3], const scalar_t ls[3][3],
                          const scalar_t la[3][3], scalar_t g[4][3]) {
  scalar_t a[3][3], r[3][3], o[3][3], b[3][3], gm[3][3];
  // a = U^T E
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j)
      a[i][j] = u[0][i] * e[0][j] + u[1][i] * e[1][j] + u[2][i] * e[2][j];
  matmul(a, rv, r);
  const scalar_t half = scalar_t(0.5);
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j)
      o[i][j] = ls[i][j] * (half * (r[i][j] + r[j][i])) + la[i][j] * (half * (r[i][j] - r[j][i]));
  matmul(u, o, b);
  matmul_bt(b, rv, gm);
#pragma unroll
  for (int i = 0; i < 3; ++i) {
    g[0][i] = -(gm[i][0] + gm[i][1] + gm[i][2]);
    g[1][i] = gm[i][0];
    g[2][i] = gm[i][1];
    g[3][i] = gm[i][2];
  }
}

}  // namespace tet

// The four frames of sd_hessian_frames: each (K, 3, 3), of the dtype and device of `like`
// (named `like_name` in the error).
inline void check_frame_tensors(const at::Tensor& u, const at::Tensor& rv,
                                const at::Tensor& lam_sym, const at::Tensor& lam_anti,
                                int64_t k, const at::Tensor& like, const char* like_name,
                                const char* what) {
  const at::Tensor* frames[4] = {&u, &rv, &lam_sym, &lam_anti};
  const char* names[4] = {"u", "rv", "lam_sym", "lam_anti"};
  for (int i = 0; i < 4; ++i) {
    const at::Tensor& f = *frames[i];
    TORCH_CHECK(f.dim() == 3 && f.size(0) == k && f.size(1) == 3 && f.size(2) == 3,
                what, ": ", names[i], " must be (K, 3, 3), got ", f.sizes());
    TORCH_CHECK(f.scalar_type() == like.scalar_type(), what, ": ", names[i],
                " dtype must match ", like_name);
    TORCH_CHECK(f.device() == like.device(), what, ": all tensors must be on one device");
  }
}

// Shape / dtype / device checks, run first by the CPU and CUDA entry points.
inline void check_hvp_args(const at::Tensor& v, const at::Tensor& tets, const at::Tensor& u,
                           const at::Tensor& rv, const at::Tensor& lam_sym,
                           const at::Tensor& lam_anti,
                           const char* what = "sd_hessian_vector") {
  TORCH_CHECK(v.dim() == 2 && v.size(1) == 3, what, ": v must be (N, 3), got ", v.sizes());
  TORCH_CHECK(v.scalar_type() == at::kFloat || v.scalar_type() == at::kDouble, what,
              ": v must be float32 or float64, got ", v.scalar_type());
  TORCH_CHECK(tets.dim() == 2 && tets.size(1) == 4, what, ": tets must be (K, 4), got ",
              tets.sizes());
  TORCH_CHECK(tets.scalar_type() == at::kLong, what, ": tets must be int64");
  TORCH_CHECK(tets.device() == v.device(), what, ": all tensors must be on one device");
  check_frame_tensors(u, rv, lam_sym, lam_anti, tets.size(0), v, "v", what);
}

}  // namespace torch_flatten
