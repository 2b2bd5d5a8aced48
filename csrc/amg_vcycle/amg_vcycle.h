// The two halves of one level of a symmetric multigrid V-cycle on CSR matrices, for the
// solver's algebraic-multigrid preconditioner (torch_flatten/precondition.py,
// symmetric_vcycle).  CPU only, float64; the schemas are in ext.cpp and
// amg_vcycle_cpu.cpp registers the kernels under the CPU dispatch key.
//
// A level is a square CSR matrix A (n x n), the restriction R (n_c x n) and the
// prolongation P (n x n_c), each as (indptr, indices, data): indptr int32 or int64 of
// length rows + 1, indices of the same dtype, data float64.  Fields are (rows, q) float64,
// row-major: the q columns (x, y, z) share one pass over each matrix.
//
//   amg_smooth_down(A, R, b, sweeps) -> (x, r_c)
//       x: `sweeps` forward Gauss-Seidel sweeps on A x = b from x = 0;
//       r_c = R (b - A x), the next level's right-hand side.
//   amg_smooth_up(A, P, x, e, b, sweeps) -> x'
//       x' = x + P e, then `sweeps` backward Gauss-Seidel sweeps on A x' = b.
//
// Operation for operation as pyamg.amg_core.gauss_seidel on each column and scipy's CSR
// products (the Python path of symmetric_vcycle), so both paths agree to rounding: per
// row, the off-diagonal products are summed in index order and
// x_i = (b_i - sum) / a_ii (unchanged where a_ii == 0).  Deterministic (the sweeps are
// sequential; the products are per row).
#pragma once

#include <ATen/core/Tensor.h>

namespace torch_flatten {

// Shape / dtype checks of a CSR matrix with `rows` rows and column indices < `cols`
// (`cols` < 0: not checked here); `what` names the argument in the error.
inline void check_csr(const at::Tensor& indptr, const at::Tensor& indices,
                      const at::Tensor& data, int64_t rows, const char* what) {
  TORCH_CHECK(indptr.dim() == 1 && indptr.size(0) == rows + 1, "amg_vcycle: ", what,
              " indptr must have ", rows + 1, " entries, got ", indptr.sizes());
  TORCH_CHECK(indptr.scalar_type() == at::kInt || indptr.scalar_type() == at::kLong,
              "amg_vcycle: ", what, " indptr must be int32 or int64");
  TORCH_CHECK(indices.scalar_type() == indptr.scalar_type(), "amg_vcycle: ", what,
              " indices must have the dtype of indptr");
  TORCH_CHECK(data.scalar_type() == at::kDouble, "amg_vcycle: ", what, " data must be float64");
  TORCH_CHECK(indices.dim() == 1 && data.dim() == 1 && indices.size(0) == data.size(0),
              "amg_vcycle: ", what, " indices and data must be 1-D of one length");
  TORCH_CHECK(indptr.device().is_cpu() && indices.device().is_cpu() && data.device().is_cpu(),
              "amg_vcycle: ", what, " must be on the CPU");
}

inline void check_field(const at::Tensor& f, int64_t rows, const char* what) {
  TORCH_CHECK(f.dim() == 2 && f.size(0) == rows, "amg_vcycle: ", what, " must be (", rows,
              ", q), got ", f.sizes());
  TORCH_CHECK(f.scalar_type() == at::kDouble && f.device().is_cpu(), "amg_vcycle: ", what,
              " must be float64 on the CPU");
}

}  // namespace torch_flatten
