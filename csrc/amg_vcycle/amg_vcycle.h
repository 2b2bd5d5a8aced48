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

#include "common/csr.h"
