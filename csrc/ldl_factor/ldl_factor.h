// Sparse LDL^T factorisation of a symmetric matrix under a given symmetric ordering, for
// the solver's LU preconditioner (torch_flatten/precondition.py, LUPreconditioner) and the
// Newton direction's direct steps (torch_flatten/newton_system.py).  CPU only, float64;
// the schema is in ext.cpp and ldl_factor_cpu.cpp registers the kernel.
//
//   ldl_factor(indptr, indices, data, order)
//     -> (l_indptr, l_indices, l_data, u_indptr, u_indices, u_data, u_diag, perm_r, perm_c,
//         info)
//
// A is n x n in CSR (indptr int32 or int64, indices of the same dtype, data float64), both
// triangles stored (only the entries A_ij with order-position of i <= that of j are read,
// so A must be symmetric); order (n,) int64 lists the rows in elimination order.  With
// Q the permutation of `order`, Q A Q^T = L D L^T, L unit lower triangular (up-looking,
// row by row, the pattern of row k found from the elimination tree; no pivoting).  The
// outputs are the arguments of lu_solve (lu_solve.h) for Pr A Pc = L U with U = D L^T:
// the strictly lower L and the strictly upper U in CSR (int32 indices where they fit, in
// increasing column order), D, and perm_r = perm_c = the inverse of `order`.  info
// (int64, 0-dim) is -1 when every pivot D_k is positive and finite, else the first k
// where it is not (then A is not positive definite, by Sylvester's law of inertia, and
// the factor is incomplete).  Deterministic.
#pragma once
