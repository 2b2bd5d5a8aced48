// Triangular solves with a sparse LU factorisation, for the solver's LU preconditioner
// (torch_flatten/precondition.py, LUPreconditioner).  CPU only, float64; the schema is in
// ext.cpp and lu_solve_cpu.cpp registers the kernel under the CPU dispatch key.
//
//   lu_solve(L, U, u_diag, perm_r, perm_c, b) -> x
//
// For a factorisation Pr A Pc = L U (SuperLU's, as scipy.sparse.linalg.splu returns it),
// x = A^{-1} b: (Pr b)[perm_r[i]] = b[i], then L y = Pr b, U z = y, x[i] = z[perm_c[i]].
// L is the strictly lower part (unit diagonal implied) and U the strictly upper part, both
// CSR (see common/csr.h); u_diag (n,) is U's diagonal; perm_r and perm_c are int64
// permutations of 0..n-1; b is (n, q) float64, row-major.  Row-oriented substitution: each
// row's products are summed in index order in registers and the q columns (x, y, z) share
// one pass over the factor, which SuperLU's solve makes once per column.  Deterministic.
#pragma once

#include "common/csr.h"
