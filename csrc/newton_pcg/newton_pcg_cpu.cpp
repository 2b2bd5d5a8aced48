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
#include "amg_vcycle/amg_vcycle_cpu.h"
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
             int64_t n_tets, int64_t n, const index_t* t_p, const index_t* t_j,
             const double* t_x, const int64_t* fixed, int64_t n_fixed) {
  hvp_cpu::apply<double, false>(d, tp, frames, n_tets, n, hd);
  for (int64_t i = 0; i < n; ++i) {
    double acc = 0.0;
    for (index_t jj = t_p[i]; jj < t_p[i + 1]; ++jj) acc += t_x[jj] * d[3 * t_j[jj] + 2];
    hd[3 * i + 2] += acc;
  }
  for (int64_t f = 0; f < n_fixed; ++f)
    for (int k = 0; k < 3; ++k) hd[3 * fixed[f] + k] = d[3 * fixed[f] + k];
}

// Per-mesh inner products of two (N, 3) fields: out[b] = sum over mesh b's vertices, in
// vertex order.
void mesh_dots(const double* a, const double* b, const int64_t* mesh, int64_t n,
               std::vector<double>& out) {
  std::fill(out.begin(), out.end(), 0.0);
  if (out.size() == 1) {
    out[0] = dot(a, b, 3 * n);
    return;
  }
  for (int64_t i = 0; i < n; ++i)
    out[mesh[i]] += a[3 * i] * b[3 * i] + a[3 * i + 1] * b[3 * i + 1] + a[3 * i + 2] * b[3 * i + 2];
}

// The checked inputs of both kernels other than the preconditioner, and the loop itself:
// `precond(r, z)` writes z = P^-1 r for (N, 3) fields.
template <typename Precond>
std::tuple<at::Tensor, at::Tensor> pcg(
    const at::Tensor& g_, const at::Tensor& tets_, const at::Tensor& u_, const at::Tensor& rv_,
    const at::Tensor& lam_sym_, const at::Tensor& lam_anti_, const at::Tensor& t_indptr,
    const at::Tensor& t_indices, const at::Tensor& t_data, const at::Tensor& fixed_,
    const at::Tensor& vert_mesh_, const at::Tensor& gn_, const at::Tensor& eta_,
    int64_t cg_max, double model_stop, Precond&& precond) {
  const int64_t n = g_.size(0);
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
  TORCH_CHECK(gn_.dim() == 1 && gn_.size(0) >= 1 && gn_.scalar_type() == at::kDouble &&
              eta_.sizes() == gn_.sizes() && eta_.scalar_type() == at::kDouble &&
              gn_.device().is_cpu() && eta_.device().is_cpu(), kOp,
              ": gn and eta must be (B,) float64 CPU tensors, B >= 1");
  const int64_t n_meshes = gn_.size(0);
  TORCH_CHECK(vert_mesh_.dim() == 1 && vert_mesh_.size(0) == n &&
              vert_mesh_.scalar_type() == at::kLong && vert_mesh_.device().is_cpu(), kOp,
              ": vert_mesh must be an int64 CPU tensor of ", n, " entries");
  auto vert_mesh = vert_mesh_.contiguous();
  const int64_t* mesh = vert_mesh.data_ptr<int64_t>();
  for (int64_t i = 0; i < n; ++i)
    TORCH_CHECK(mesh[i] >= 0 && mesh[i] < n_meshes, kOp, ": vert_mesh[", i, "] = ", mesh[i],
                " outside [0, ", n_meshes, ")");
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
  auto gn_c = gn_.contiguous(), eta_c = eta_.contiguous();
  const double* gn = gn_c.data_ptr<double>();
  const double* eta = eta_c.data_ptr<double>();

  // The per-mesh loop of NewtonDirection._cg_batched: each mesh its own alpha, beta and
  // stopping; a mesh that stopped keeps its p, r and d.
  const int64_t m = 3 * n;
  const size_t nb = static_cast<size_t>(n_meshes);
  auto p_t = at::zeros_like(g);
  double* p = p_t.data_ptr<double>();
  const double* gp = g.data_ptr<double>();
  std::vector<double> r(m), z(m), d(m), hd(m);
  std::vector<double> rz(nb), rz_new(nb), dhd(nb), rr(nb), q(nb, 0.0), alpha(nb), beta(nb),
      stop(nb);
  std::vector<char> active(nb), ok(nb);
  for (size_t b = 0; b < nb; ++b) {
    active[b] = gn[b] > 0;
    stop[b] = eta[b] * gn[b];
  }
  for (int64_t i = 0; i < m; ++i) r[i] = -gp[i];
  precond(r.data(), z.data());
  d = z;
  mesh_dots(r.data(), z.data(), mesh, n, rz);
  int64_t its = 0;
  with_index(tpl, [&](auto* mp, auto* mj) {
    const double* tx = tpl.data.data_ptr<double>();
    for (its = 1; its <= cg_max; ++its) {
      hessian(d.data(), hd.data(), tp, frames, n_tets, n, mp, mj, tx, fp, n_fixed);
      mesh_dots(d.data(), hd.data(), mesh, n, dhd);
      for (size_t b = 0; b < nb; ++b) {
        ok[b] = active[b] && dhd[b] > 0;
        alpha[b] = ok[b] ? rz[b] / dhd[b] : 0.0;
      }
      for (int64_t i = 0; i < n; ++i) {
        const double a = alpha[nb == 1 ? 0 : mesh[i]];
        for (int k = 0; k < 3; ++k) {
          p[3 * i + k] += d[3 * i + k] * a;
          r[3 * i + k] -= hd[3 * i + k] * a;
        }
      }
      mesh_dots(r.data(), r.data(), mesh, n, rr);
      bool any = false;
      for (size_t b = 0; b < nb; ++b) {
        active[b] = ok[b] && std::sqrt(rr[b]) > stop[b];
        if (model_stop > 0) {
          const double dq = -0.5 * alpha[b] * rz[b];
          q[b] += dq;
          if (q[b] < 0 && static_cast<double>(its) * dq >= model_stop * q[b]) active[b] = 0;
        }
        any = any || active[b];
      }
      if (!any) break;
      precond(r.data(), z.data());
      mesh_dots(r.data(), z.data(), mesh, n, rz_new);
      for (size_t b = 0; b < nb; ++b)
        beta[b] = active[b] ? rz_new[b] / (rz[b] != 0 ? rz[b] : 1.0) : 0.0;
      for (int64_t i = 0; i < n; ++i) {
        const size_t b = nb == 1 ? 0 : static_cast<size_t>(mesh[i]);
        if (!active[b]) continue;
        for (int k = 0; k < 3; ++k) d[3 * i + k] = z[3 * i + k] + d[3 * i + k] * beta[b];
      }
      for (size_t b = 0; b < nb; ++b)
        if (active[b]) rz[b] = rz_new[b];
    }
    if (its > cg_max) its = cg_max;
  });
  return {p_t, at::scalar_tensor(static_cast<double>(its), g.options().dtype(at::kLong))};
}


void check_step_args(const at::Tensor& g, const at::Tensor& tets, const at::Tensor& u,
                     const at::Tensor& rv, const at::Tensor& lam_sym,
                     const at::Tensor& lam_anti) {
  TORCH_CHECK(g.scalar_type() == at::kDouble && g.device().is_cpu(), kOp,
              ": g and the frames must be float64 on the CPU");
  check_hvp_args(g, tets, u, rv, lam_sym, lam_anti, kOp);
}

std::tuple<at::Tensor, at::Tensor> newton_pcg_cpu(
    const at::Tensor& g, const at::Tensor& tets, const at::Tensor& u, const at::Tensor& rv,
    const at::Tensor& lam_sym, const at::Tensor& lam_anti, const at::Tensor& t_indptr,
    const at::Tensor& t_indices, const at::Tensor& t_data, const at::Tensor& fixed,
    const at::Tensor& vert_mesh, const at::Tensor& gn, const at::Tensor& eta,
    const at::Tensor& l_indptr, const at::Tensor& l_indices, const at::Tensor& l_data,
    const at::Tensor& u_indptr, const at::Tensor& u_indices, const at::Tensor& u_data,
    const at::Tensor& u_diag, const at::Tensor& perm_r, const at::Tensor& perm_c,
    int64_t cg_max, double model_stop) {
  check_step_args(g, tets, u, rv, lam_sym, lam_anti);
  const int64_t n = g.size(0);
  TORCH_CHECK(l_indptr.dim() == 1 && l_indptr.size(0) == n + 1, kOp,
              ": the factor must have ", n, " rows (one per vertex)");
  const lu_cpu::Factor lu = lu_cpu::factor_inputs(l_indptr, l_indices, l_data, u_indptr,
                                                  u_indices, u_data, u_diag, perm_r, perm_c,
                                                  kOp);
  std::vector<double> w(3 * n);
  return pcg(g, tets, u, rv, lam_sym, lam_anti, t_indptr, t_indices, t_data, fixed, vert_mesh,
             gn, eta, cg_max, model_stop, [&](const double* r, double* z) {
               lu_cpu::solve(lu, r, z, w.data(), 3);
             });
}

std::tuple<at::Tensor, at::Tensor> newton_pcg_amg_cpu(
    const at::Tensor& g, const at::Tensor& tets, const at::Tensor& u, const at::Tensor& rv,
    const at::Tensor& lam_sym, const at::Tensor& lam_anti, const at::Tensor& t_indptr,
    const at::Tensor& t_indices, const at::Tensor& t_data, const at::Tensor& fixed,
    const at::Tensor& vert_mesh, const at::Tensor& gn, const at::Tensor& eta,
    at::TensorList levels, const at::Tensor& coarse, const at::Tensor& dense,
    const at::Tensor& ct_indptr, const at::Tensor& ct_indices, const at::Tensor& ct_data,
    const at::Tensor& w, const at::Tensor& s_chol, int64_t sweeps, int64_t cg_max,
    double model_stop) {
  check_step_args(g, tets, u, rv, lam_sym, lam_anti);
  const amg_cpu::Hierarchy h = amg_cpu::hierarchy_inputs(
      levels.vec(), coarse, dense, ct_indptr, ct_indices, ct_data, w, s_chol, sweeps,
      g.size(0), kOp);
  amg_cpu::Work work(h);
  return pcg(g, tets, u, rv, lam_sym, lam_anti, t_indptr, t_indices, t_data, fixed, vert_mesh,
             gn, eta, cg_max, model_stop, [&](const double* r, double* z) {
               amg_cpu::solve(h, r, z, work);
             });
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("newton_pcg", &torch_flatten::newton_pcg_cpu);
  m.impl("newton_pcg_amg", &torch_flatten::newton_pcg_amg_cpu);
}
