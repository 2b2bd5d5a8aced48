// CPU kernel of lu_solve (see lu_solve.h), registered under the CPU dispatch key of
// torch_flatten_C (schema in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "lu_solve/lu_solve.h"

#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cstdint>
#include <vector>

namespace torch_flatten {
namespace {

constexpr const char* kOp = "lu_solve";

// One triangular sweep of the strictly triangular CSR matrix (mp, mj, mx) on w (n, Q):
// w_i = (w_i - sum_j m_ij w_j) * inv_diag_i, rows in increasing order for `lower`, in
// decreasing order otherwise; inv_diag null for a unit diagonal.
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
    // Column indices strictly on their side of the diagonal (one unsigned compare): a
    // wrong one would read an unsolved row, or outside w.
    const uint64_t first = lower ? 0 : static_cast<uint64_t>(i + 1);
    const uint64_t span = lower ? static_cast<uint64_t>(i) : static_cast<uint64_t>(n - 1 - i);
    for (index_t jj = mp[i]; jj < mp[i + 1]; ++jj) {
      const int64_t j = mj[jj];
      TORCH_CHECK(static_cast<uint64_t>(j) - first < span, kOp, ": ", lower ? "L" : "U",
                  " row ", i, " has the column index ", j, ", not strictly ",
                  lower ? "below" : "above", " the diagonal (", n, " rows)");
      const double m = mx[jj];
      const double* wj = w + q * j;
      for (int64_t k = 0; k < q; ++k) acc[k] -= m * wj[k];
    }
    const double s = inv_diag ? inv_diag[i] : 1.0;
    for (int64_t k = 0; k < q; ++k) wi[k] = acc[k] * s;
  }
}

void solve_triangle(const Csr& m, const double* inv_diag, double* w, int64_t n, int64_t q,
                    bool lower) {
  with_index(m, [&](auto* mp, auto* mj) {
    const double* mx = m.data.data_ptr<double>();
    switch (q) {
      case 1: sweep<1>(mp, mj, mx, inv_diag, w, n, q, lower); break;
      case 3: sweep<3>(mp, mj, mx, inv_diag, w, n, q, lower); break;
      default: sweep<0>(mp, mj, mx, inv_diag, w, n, q, lower); break;
    }
  });
}

// The int64 permutation `perm` of 0..n-1, checked (a repeated entry would leave a row of
// the work field unset).
const int64_t* permutation(const at::Tensor& perm, int64_t n, const char* what,
                           std::vector<char>& seen) {
  TORCH_CHECK(perm.dim() == 1 && perm.size(0) == n && perm.scalar_type() == at::kLong &&
              perm.device().is_cpu() && perm.is_contiguous(), kOp, ": ", what,
              " must be a contiguous int64 CPU tensor of ", n, " entries");
  const int64_t* p = perm.data_ptr<int64_t>();
  seen.assign(n, 0);
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(p[i] >= 0 && p[i] < n && !seen[p[i]], kOp, ": ", what,
                " is not a permutation of 0..", n - 1);
    seen[p[i]] = 1;
  }
  return p;
}

at::Tensor lu_solve_cpu(const at::Tensor& l_indptr, const at::Tensor& l_indices,
                        const at::Tensor& l_data, const at::Tensor& u_indptr,
                        const at::Tensor& u_indices, const at::Tensor& u_data,
                        const at::Tensor& u_diag, const at::Tensor& perm_r,
                        const at::Tensor& perm_c, const at::Tensor& b_) {
  const int64_t n = l_indptr.size(0) - 1;
  check_field(b_, n, kOp, "b");
  const int64_t q = b_.size(1);
  TORCH_CHECK(q <= 16, kOp, ": at most 16 columns, got ", q);
  const Csr l = csr_inputs(l_indptr, l_indices, l_data, n, kOp, "L");
  const Csr u = csr_inputs(u_indptr, u_indices, u_data, n, kOp, "U");
  TORCH_CHECK(u_diag.dim() == 1 && u_diag.size(0) == n && u_diag.scalar_type() == at::kDouble &&
              u_diag.device().is_cpu(), kOp, ": u_diag must be (", n, ") float64 on the CPU");
  std::vector<char> seen;
  const int64_t* pr = permutation(perm_r, n, "perm_r", seen);
  const int64_t* pc = permutation(perm_c, n, "perm_c", seen);
  auto b = b_.contiguous();
  auto d = u_diag.contiguous();
  std::vector<double> inv(n);
  const double* dp = d.data_ptr<double>();
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(dp[i] != 0.0, kOp, ": U has a zero on its diagonal at row ", i);
    inv[i] = 1.0 / dp[i];
  }
  std::vector<double> w(n * q);
  const double* bp = b.data_ptr<double>();
  for (int64_t i = 0; i < n; ++i)
    for (int64_t k = 0; k < q; ++k) w[q * pr[i] + k] = bp[q * i + k];
  solve_triangle(l, nullptr, w.data(), n, q, true);
  solve_triangle(u, inv.data(), w.data(), n, q, false);
  auto x = at::empty({n, q}, b.options());
  double* xp = x.data_ptr<double>();
  for (int64_t i = 0; i < n; ++i)
    for (int64_t k = 0; k < q; ++k) xp[q * i + k] = w[q * pc[i] + k];
  return x;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("lu_solve", &torch_flatten::lu_solve_cpu);
}
