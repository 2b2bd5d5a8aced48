// CPU kernel of newton_pcg (see newton_pcg.h), registered under the CPU dispatch key of
// torch_flatten_C (schema in ext.cpp).  Every input is checked once; the iterations run
// the unchecked loops of sd_hessian_vector_cpu.h and lu_solve_cpu.h.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "newton_pcg/newton_pcg.h"

#include <ATen/ops/scalar_tensor.h>
#include <ATen/ops/zeros_like.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <tuple>
#include <vector>

#include "common/csr.h"
#include "lu_solve/lu_solve_cpu.h"
#include "sd_hessian_vector/sd_hessian_vector.h"
#include "sd_hessian_vector/sd_hessian_vector_cpu.h"

namespace torch_flatten {
namespace {

constexpr const char* kOp = "newton_pcg";

double dot(const double* a, const double* b, int64_t m) {
  double s = 0.0;
  for (int64_t i = 0; i < m; ++i) s += a[i] * b[i];
  return s;
}

// hd = H d: the tets' product, the template term on z, the fixed rows the identity.
template <typename index_t>
void hessian(const double* d, double* hd, const int64_t* tp, const double* const frames[4],
             int64_t n_tets, int64_t n, const index_t* tp_, const index_t* tj,
             const double* tx, const int64_t* fixed, int64_t n_fixed) {
  hvp_cpu::apply<double, false>(d, tp, frames, n_tets, n, hd);
  for (int64_t i = 0; i < n; ++i) {
    double acc = 0.0;
    for (index_t jj = tp_[i]; jj < tp_[i + 1]; ++jj) acc += tx[jj] * d[3 * tj[jj] + 2];
    hd[3 * i + 2] += acc;
  }
  for (int64_t f = 0; f < n_fixed; ++f)
    for (int k = 0; k < 3; ++k) hd[3 * fixed[f] + k] = d[3 * fixed[f] + k];
}

std::tuple<at::Tensor, at::Tensor> newton_pcg_cpu(
    const at::Tensor& g_, const at::Tensor& tets_, const at::Tensor& u_, const at::Tensor& rv_,
    const at::Tensor& lam_sym_, const at::Tensor& lam_anti_, const at::Tensor& t_indptr,
    const at::Tensor& t_indices, const at::Tensor& t_data, const at::Tensor& fixed_,
    const at::Tensor& l_indptr, const at::Tensor& l_indices, const at::Tensor& l_data,
    const at::Tensor& u_indptr, const at::Tensor& u_indices, const at::Tensor& u_data,
    const at::Tensor& u_diag, const at::Tensor& perm_r, const at::Tensor& perm_c,
    int64_t cg_max, double model_stop, double stop) {
  TORCH_CHECK(g_.scalar_type() == at::kDouble && g_.device().is_cpu(), kOp,
              ": g and the frames must be float64 on the CPU");
  check_hvp_args(g_, tets_, u_, rv_, lam_sym_, lam_anti_, kOp);
  const int64_t n = g_.size(0);
  TORCH_CHECK(l_indptr.dim() == 1 && l_indptr.size(0) == n + 1, kOp,
              ": the factor must have ", n, " rows (one per vertex)");
  const lu_cpu::Factor lu = lu_cpu::factor_inputs(l_indptr, l_indices, l_data, u_indptr,
                                                  u_indices, u_data, u_diag, perm_r, perm_c,
                                                  kOp);
  const Csr tpl = csr_inputs(t_indptr, t_indices, t_data, n, kOp, "template");
  with_index(tpl, [&](auto* mp, auto* mj) {
    for (int64_t jj = 0; jj < mp[n]; ++jj)
      TORCH_CHECK(mj[jj] >= 0 && mj[jj] < n, kOp, ": template column index ", mj[jj],
                  " outside [0, ", n, ")");
  });
  TORCH_CHECK(fixed_.dim() == 1 && fixed_.scalar_type() == at::kLong && fixed_.device().is_cpu(),
              kOp, ": fixed must be a 1-D int64 CPU tensor");
  auto fixed = fixed_.contiguous();
  const int64_t n_fixed = fixed.size(0);
  const int64_t* fp = fixed.data_ptr<int64_t>();
  for (int64_t f = 0; f < n_fixed; ++f)
    TORCH_CHECK(fp[f] >= 0 && fp[f] < n, kOp, ": fixed vertex ", fp[f], " outside [0, ", n, ")");
  TORCH_CHECK(cg_max >= 1, kOp, ": cg_max must be >= 1, got ", cg_max);
  TORCH_CHECK(model_stop >= 0, kOp, ": model_stop must be >= 0, got ", model_stop);
  auto g = g_.contiguous();
  auto tets = tets_.contiguous();
  auto u = u_.contiguous(), rv = rv_.contiguous();
  auto ls = lam_sym_.contiguous(), la = lam_anti_.contiguous();
  const int64_t n_tets = tets.size(0);
  const int64_t* tp = tets.data_ptr<int64_t>();
  for (int64_t k = 0; k < n_tets; ++k) check_tet_indices(tp + 4 * k, n, k);
  const double* frames[4] = {u.data_ptr<double>(), rv.data_ptr<double>(), ls.data_ptr<double>(),
                             la.data_ptr<double>()};

  const int64_t m = 3 * n;
  auto p_t = at::zeros_like(g);
  double* p = p_t.data_ptr<double>();
  const double* gp = g.data_ptr<double>();
  std::vector<double> r(m), z(m), d(m), hd(m), w(m);
  for (int64_t i = 0; i < m; ++i) r[i] = -gp[i];
  lu_cpu::solve(lu, r.data(), z.data(), w.data(), 3);
  d = z;
  double rz = dot(r.data(), z.data(), m);
  double q = 0.0;
  int64_t its = 0;
  with_index(tpl, [&](auto* mp, auto* mj) {
    const double* tx = tpl.data.data_ptr<double>();
    for (its = 1; its <= cg_max; ++its) {
      hessian(d.data(), hd.data(), tp, frames, n_tets, n, mp, mj, tx, fp, n_fixed);
      const double dhd = dot(d.data(), hd.data(), m);
      if (!(dhd > 0)) break;
      const double alpha = rz / dhd;
      for (int64_t i = 0; i < m; ++i) {
        p[i] += d[i] * alpha;
        r[i] -= hd[i] * alpha;
      }
      if (!(std::sqrt(dot(r.data(), r.data(), m)) > stop)) break;
      if (model_stop > 0) {
        const double dq = -0.5 * alpha * rz;
        q += dq;
        if (q < 0 && static_cast<double>(its) * dq >= model_stop * q) break;
      }
      lu_cpu::solve(lu, r.data(), z.data(), w.data(), 3);
      const double rz_new = dot(r.data(), z.data(), m);
      const double beta = rz != 0 ? rz_new / rz : rz_new;
      for (int64_t i = 0; i < m; ++i) d[i] = z[i] + d[i] * beta;
      rz = rz_new;
    }
    if (its > cg_max) its = cg_max;
  });
  return {p_t, at::scalar_tensor(static_cast<double>(its), g.options().dtype(at::kLong))};
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("newton_pcg", &torch_flatten::newton_pcg_cpu);
}
