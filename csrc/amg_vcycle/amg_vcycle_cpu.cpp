// CPU kernels of one multigrid level (see amg_vcycle.h), registered under the CPU
// dispatch key of torch_flatten_C (schemas in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "amg_vcycle/amg_vcycle.h"

#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <cstdint>
#include <tuple>

namespace torch_flatten {
namespace {

// Rows per parallel task of the products (a level below it runs on one thread).
constexpr int64_t kRowGrain = 32768;

// Sweeps of Gauss-Seidel over rows [first, last) stepping `step` (+1 forward, -1
// backward), all q columns of x (rows, q) at once.  Q > 0: the column count at compile
// time (the common q = 3); Q == 0: q at run time.
template <int Q, typename index_t>
void gauss_seidel(const index_t* ap, const index_t* aj, const double* ax, double* x,
                  const double* b, int64_t n, int64_t q_rt, bool forward, int64_t sweeps) {
  const uint64_t cols = static_cast<uint64_t>(n);
  const int64_t q = Q > 0 ? Q : q_rt;
  double rsum_rt[16];
  for (int64_t s = 0; s < sweeps; ++s) {
    for (int64_t step = 0; step < n; ++step) {
      const int64_t i = forward ? step : n - 1 - step;
      double rsum[Q > 0 ? Q : 1];
      double* rs = Q > 0 ? rsum : rsum_rt;
      for (int64_t k = 0; k < q; ++k) rs[k] = 0.0;
      double diag = 0.0;
      for (index_t jj = ap[i]; jj < ap[i + 1]; ++jj) {
        const int64_t j = aj[jj];
        const double a = ax[jj];
        TORCH_CHECK(static_cast<uint64_t>(j) < cols, "amg_vcycle: A has a column index ", j,
                    " outside [0, ", n, ")");
        if (j == i) {
          diag = a;
        } else {
          const double* xj = x + q * j;
          for (int64_t k = 0; k < q; ++k) rs[k] += a * xj[k];
        }
      }
      if (diag != 0.0) {
        double* xi = x + q * i;
        const double* bi = b + q * i;
        for (int64_t k = 0; k < q; ++k) xi[k] = (bi[k] - rs[k]) / diag;
      }
    }
  }
}

template <typename index_t>
void smooth(const index_t* ap, const index_t* aj, const double* ax, double* x,
            const double* b, int64_t n, int64_t q, bool forward, int64_t sweeps) {
  switch (q) {
    case 1: gauss_seidel<1>(ap, aj, ax, x, b, n, q, forward, sweeps); break;
    case 2: gauss_seidel<2>(ap, aj, ax, x, b, n, q, forward, sweeps); break;
    case 3: gauss_seidel<3>(ap, aj, ax, x, b, n, q, forward, sweeps); break;
    default: gauss_seidel<0>(ap, aj, ax, x, b, n, q, forward, sweeps); break;
  }
}

// y (rows, q) = M x, or y = base - M x (minus), or y = base + M x (plus): per row, the
// products summed in index order first, as scipy's CSR product followed by the
// elementwise operation.
enum class Combine { kSet, kBaseMinus, kBasePlus };

template <int Q, typename index_t>
void csr_product_q(const index_t* mp, const index_t* mj, const double* mx, const double* xin,
                   int64_t cols, const double* base, double* y, int64_t rows, int64_t q_rt,
                   Combine how, const char* what) {
  const int64_t q = Q > 0 ? Q : q_rt;
  at::parallel_for(0, rows, kRowGrain, [&](int64_t r0, int64_t r1) {
    double acc_rt[16];
    for (int64_t i = r0; i < r1; ++i) {
      double acc_c[Q > 0 ? Q : 1];
      double* acc = Q > 0 ? acc_c : acc_rt;
      for (int64_t k = 0; k < q; ++k) acc[k] = 0.0;
      for (index_t jj = mp[i]; jj < mp[i + 1]; ++jj) {
        const double a = mx[jj];
        const int64_t j = mj[jj];
        TORCH_CHECK(static_cast<uint64_t>(j) < static_cast<uint64_t>(cols), "amg_vcycle: ",
                    what, " has a column index ", j, " outside [0, ", cols, ")");
        const double* xj = xin + q * j;
        for (int64_t k = 0; k < q; ++k) acc[k] += a * xj[k];
      }
      double* yi = y + q * i;
      const double* bi = base + q * i;
      for (int64_t k = 0; k < q; ++k)
        yi[k] = how == Combine::kSet ? acc[k]
                : how == Combine::kBaseMinus ? bi[k] - acc[k] : bi[k] + acc[k];
    }
  });
}

// The q columns' count fixed at compile time for the common q = 3 (x, y, z): the same
// operations, with the accumulators in registers.
template <typename index_t>
void csr_product(const index_t* mp, const index_t* mj, const double* mx, const double* xin,
                 int64_t cols, const double* base, double* y, int64_t rows, int64_t q,
                 Combine how, const char* what) {
  if (q == 3)
    csr_product_q<3>(mp, mj, mx, xin, cols, base, y, rows, q, how, what);
  else
    csr_product_q<0>(mp, mj, mx, xin, cols, base, y, rows, q, how, what);
}

constexpr const char* kOp = "amg_vcycle";

std::tuple<at::Tensor, at::Tensor> amg_smooth_down_cpu(
    const at::Tensor& a_indptr, const at::Tensor& a_indices, const at::Tensor& a_data,
    const at::Tensor& r_indptr, const at::Tensor& r_indices, const at::Tensor& r_data,
    const at::Tensor& b_, int64_t sweeps) {
  const int64_t n = a_indptr.size(0) - 1;
  check_field(b_, n, kOp, "b");
  TORCH_CHECK(b_.size(1) <= 16, "amg_vcycle: at most 16 columns, got ", b_.size(1));
  TORCH_CHECK(sweeps >= 0, "amg_vcycle: sweeps must be >= 0");
  const int64_t nc = r_indptr.size(0) - 1, q = b_.size(1);
  const Csr a = csr_inputs(a_indptr, a_indices, a_data, n, kOp, "A");
  const Csr r = csr_inputs(r_indptr, r_indices, r_data, nc, kOp, "R");
  auto b = b_.contiguous();
  auto x = at::zeros({n, q}, b.options());
  auto res = at::empty({n, q}, b.options());
  auto rc = at::empty({nc, q}, b.options());
  with_index(a, [&](auto* ap, auto* aj) {
    smooth(ap, aj, a.data.data_ptr<double>(), x.data_ptr<double>(), b.data_ptr<double>(),
           n, q, true, sweeps);
    csr_product(ap, aj, a.data.data_ptr<double>(), x.data_ptr<double>(), n,
                b.data_ptr<double>(), res.data_ptr<double>(), n, q, Combine::kBaseMinus, "A");
  });
  with_index(r, [&](auto* rp, auto* rj) {
    csr_product(rp, rj, r.data.data_ptr<double>(), res.data_ptr<double>(), n, nullptr,
                rc.data_ptr<double>(), nc, q, Combine::kSet, "R");
  });
  return {x, rc};
}

at::Tensor amg_smooth_up_cpu(const at::Tensor& a_indptr, const at::Tensor& a_indices,
                             const at::Tensor& a_data, const at::Tensor& p_indptr,
                             const at::Tensor& p_indices, const at::Tensor& p_data,
                             const at::Tensor& x_, const at::Tensor& e_, const at::Tensor& b_,
                             int64_t sweeps) {
  const int64_t n = a_indptr.size(0) - 1;
  check_field(x_, n, kOp, "x");
  check_field(b_, n, kOp, "b");
  const int64_t q = x_.size(1);
  TORCH_CHECK(b_.size(1) == q && e_.dim() == 2 && e_.size(1) == q, "amg_vcycle: x, e and b "
              "must have the same number of columns");
  TORCH_CHECK(q <= 16, "amg_vcycle: at most 16 columns, got ", q);
  TORCH_CHECK(sweeps >= 0, "amg_vcycle: sweeps must be >= 0");
  const int64_t nc = e_.size(0);
  check_field(e_, nc, kOp, "e");
  const Csr a = csr_inputs(a_indptr, a_indices, a_data, n, kOp, "A");
  const Csr p = csr_inputs(p_indptr, p_indices, p_data, n, kOp, "P");
  auto x0 = x_.contiguous(), e = e_.contiguous(), b = b_.contiguous();
  auto x = at::empty({n, q}, b.options());
  with_index(p, [&](auto* pp, auto* pj) {
    csr_product(pp, pj, p.data.data_ptr<double>(), e.data_ptr<double>(), nc,
                x0.data_ptr<double>(), x.data_ptr<double>(), n, q, Combine::kBasePlus, "P");
  });
  with_index(a, [&](auto* ap, auto* aj) {
    smooth(ap, aj, a.data.data_ptr<double>(), x.data_ptr<double>(), b.data_ptr<double>(),
           n, q, false, sweeps);
  });
  return x;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("amg_smooth_down", &torch_flatten::amg_smooth_down_cpu);
  m.impl("amg_smooth_up", &torch_flatten::amg_smooth_up_cpu);
}
