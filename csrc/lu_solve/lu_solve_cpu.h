// The CPU substitution of lu_solve (see lu_solve.h), shared by its kernel
// (lu_solve_cpu.cpp) and the compiled Newton CG (newton_pcg/newton_pcg_cpu.cpp): the
// factor is checked once (Factor), then solved as often as needed without checks.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <vector>

#include "common/csr.h"

namespace torch_flatten {
namespace lu_cpu {

// The checked factor Pr A Pc = L U of an n x n matrix (lu_solve.h): contiguous CSR arrays
// of the strictly triangular L and U whose column indices lie strictly on their side of
// the diagonal, U's inverted diagonal, and the two permutations.
struct Factor {
  int64_t n = 0;
  Csr l, u;
  std::vector<double> inv_diag;
  at::Tensor perm_r, perm_c;
};

// Column indices strictly on their side of the diagonal (one unsigned compare): a wrong
// one would read an unsolved row, or outside the work field.
template <typename index_t>
void check_sides(const index_t* mp, const index_t* mj, int64_t n, bool lower, const char* op) {
  for (int64_t i = 0; i < n; ++i) {
    const uint64_t first = lower ? 0 : static_cast<uint64_t>(i + 1);
    const uint64_t span = lower ? static_cast<uint64_t>(i) : static_cast<uint64_t>(n - 1 - i);
    for (index_t jj = mp[i]; jj < mp[i + 1]; ++jj) {
      const int64_t j = mj[jj];
      TORCH_CHECK(static_cast<uint64_t>(j) - first < span, op, ": ", lower ? "L" : "U",
                  " row ", i, " has the column index ", j, ", not strictly ",
                  lower ? "below" : "above", " the diagonal (", n, " rows)");
    }
  }
}

// The int64 permutation `perm` of 0..n-1, checked (a repeated entry would leave a row of
// the work field unset); returns it contiguous.
inline at::Tensor permutation(const at::Tensor& perm, int64_t n, const char* op,
                              const char* what) {
  TORCH_CHECK(perm.dim() == 1 && perm.size(0) == n && perm.scalar_type() == at::kLong &&
              perm.device().is_cpu(), op, ": ", what,
              " must be an int64 CPU tensor of ", n, " entries");
  auto c = perm.contiguous();
  const int64_t* p = c.data_ptr<int64_t>();
  std::vector<char> seen(n, 0);
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(p[i] >= 0 && p[i] < n && !seen[p[i]], op, ": ", what,
                " is not a permutation of 0..", n - 1);
    seen[p[i]] = 1;
  }
  return c;
}

inline Factor factor_inputs(const at::Tensor& l_indptr, const at::Tensor& l_indices,
                            const at::Tensor& l_data, const at::Tensor& u_indptr,
                            const at::Tensor& u_indices, const at::Tensor& u_data,
                            const at::Tensor& u_diag, const at::Tensor& perm_r,
                            const at::Tensor& perm_c, const char* op) {
  Factor f;
  f.n = l_indptr.size(0) - 1;
  const int64_t n = f.n;
  f.l = csr_inputs(l_indptr, l_indices, l_data, n, op, "L");
  f.u = csr_inputs(u_indptr, u_indices, u_data, n, op, "U");
  with_index(f.l, [&](auto* mp, auto* mj) { check_sides(mp, mj, n, true, op); });
  with_index(f.u, [&](auto* mp, auto* mj) { check_sides(mp, mj, n, false, op); });
  TORCH_CHECK(u_diag.dim() == 1 && u_diag.size(0) == n && u_diag.scalar_type() == at::kDouble &&
              u_diag.device().is_cpu(), op, ": u_diag must be (", n, ") float64 on the CPU");
  f.perm_r = permutation(perm_r, n, op, "perm_r");
  f.perm_c = permutation(perm_c, n, op, "perm_c");
  auto d = u_diag.contiguous();
  const double* dp = d.data_ptr<double>();
  f.inv_diag.resize(n);
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(dp[i] != 0.0, op, ": U has a zero on its diagonal at row ", i);
    f.inv_diag[i] = 1.0 / dp[i];
  }
  return f;
}

// One triangular sweep of the strictly triangular CSR matrix (mp, mj, mx) on w (n, Q):
// w_i = (w_i - sum_j m_ij w_j) * inv_diag_i, rows in increasing order for `lower`, in
// decreasing order otherwise; inv_diag null for a unit diagonal.  Each row's products
// are summed in index order in registers, the Q columns in one pass.
template <int Q, typename index_t>
void sweep(const index_t* mp, const index_t* mj, const double* mx, const double* inv_diag,
           double* w, int64_t n, int64_t q_rt, bool lower) {
  const int64_t q = Q > 0 ? Q : q_rt;
  double acc_rt[16];
  for (int64_t step = 0; step < n; ++step) {
    const int64_t i = lower ? step : n - 1 - step;
    double acc_c[Q > 0 ? Q : 1];
    double* acc = Q > 0 ? acc_c : acc_rt;
    double* wi = w + q * i;
    for (int64_t k = 0; k < q; ++k) acc[k] = wi[k];
    for (index_t jj = mp[i]; jj < mp[i + 1]; ++jj) {
      const double m = mx[jj];
      const double* wj = w + q * mj[jj];
      for (int64_t k = 0; k < q; ++k) acc[k] -= m * wj[k];
    }
    const double s = inv_diag ? inv_diag[i] : 1.0;
    for (int64_t k = 0; k < q; ++k) wi[k] = acc[k] * s;
  }
}

inline void solve_triangle(const Csr& m, const double* inv_diag, double* w, int64_t n,
                           int64_t q, bool lower) {
  with_index(m, [&](auto* mp, auto* mj) {
    const double* mx = m.data.data_ptr<double>();
    switch (q) {
      case 1: sweep<1>(mp, mj, mx, inv_diag, w, n, q, lower); break;
      case 3: sweep<3>(mp, mj, mx, inv_diag, w, n, q, lower); break;
      default: sweep<0>(mp, mj, mx, inv_diag, w, n, q, lower); break;
    }
  });
}

// x (n, q) = A^{-1} b (n, q), q <= 16, through the work field w (n * q).  x may be b.
inline void solve(const Factor& f, const double* b, double* x, double* w, int64_t q) {
  const int64_t n = f.n;
  const int64_t* pr = f.perm_r.data_ptr<int64_t>();
  const int64_t* pc = f.perm_c.data_ptr<int64_t>();
  for (int64_t i = 0; i < n; ++i)
    for (int64_t k = 0; k < q; ++k) w[q * pr[i] + k] = b[q * i + k];
  solve_triangle(f.l, nullptr, w, n, q, true);
  solve_triangle(f.u, f.inv_diag.data(), w, n, q, false);
  for (int64_t i = 0; i < n; ++i)
    for (int64_t k = 0; k < q; ++k) x[q * i + k] = w[q * pc[i] + k];
}

}  // namespace lu_cpu
}  // namespace torch_flatten
