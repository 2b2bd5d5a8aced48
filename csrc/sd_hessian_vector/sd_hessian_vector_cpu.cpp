// CPU kernel of the projected symmetric Dirichlet Hessian-vector product (see
// sd_hessian_vector.h), registered under the CPU dispatch key of torch_flatten_C (schema in
// ext.cpp).  One pass over the tets with at::parallel_for writing per-(tet,
// corner) values, then the deterministic per-vertex gather of common/gather.h.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_hessian_vector/sd_hessian_vector.h"

#include <ATen/Dispatch.h>
#include <torch/library.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include "common/gather.h"
#include "common/tet_math.h"

namespace torch_flatten {
namespace {

// Tets per parallel task: a mesh below it (a few ms of work) runs on one thread.  On a
// busy machine a preempted worker stalls the join for longer than splitting less
// saves (docs/solver.md, "relax against SLIM").
constexpr int64_t kGrain = 32768;

template <typename scalar_t>
inline void load3x3(const scalar_t* p, scalar_t r[3][3]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r[i][j] = p[3 * i + j];
}

at::Tensor sd_hessian_vector_cpu(const at::Tensor& v_, const at::Tensor& tets_,
                                 const at::Tensor& u_, const at::Tensor& rv_,
                                 const at::Tensor& lam_sym_, const at::Tensor& lam_anti_) {
  check_hvp_args(v_, tets_, u_, rv_, lam_sym_, lam_anti_);
  auto v = v_.contiguous();
  auto tets = tets_.contiguous();
  auto u = u_.contiguous(), rv = rv_.contiguous();
  auto ls = lam_sym_.contiguous(), la = lam_anti_.contiguous();
  const int64_t n_tets = tets.size(0), n_verts = v.size(0);
  auto out = at::empty({n_verts, 3}, v.options());
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "sd_hessian_vector_cpu", [&] {
    auto buf = at::empty({n_tets, 4, 3}, v.options());
    const scalar_t* x = v.data_ptr<scalar_t>();
    const int64_t* tp = tets.data_ptr<int64_t>();
    const scalar_t* up = u.data_ptr<scalar_t>();
    const scalar_t* rp = rv.data_ptr<scalar_t>();
    const scalar_t* lsp = ls.data_ptr<scalar_t>();
    const scalar_t* lap = la.data_ptr<scalar_t>();
    scalar_t* bp = buf.data_ptr<scalar_t>();
    at::parallel_for(0, n_tets, kGrain, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t* t = tp + 4 * k;
        check_tet_indices(t, n_verts, k);
        scalar_t e[3][3], uk[3][3], rk[3][3], lsk[3][3], lak[3][3], g[4][3];
        tet::edge_matrix(x, t, e);
        load3x3(up + 9 * k, uk);
        load3x3(rp + 9 * k, rk);
        load3x3(lsp + 9 * k, lsk);
        load3x3(lap + 9 * k, lak);
        tet::sd_hvp_corners(e, uk, rk, lsk, lak, g);
        scalar_t* b = bp + 12 * k;
        for (int c = 0; c < 4; ++c)
          for (int i = 0; i < 3; ++i) b[3 * c + i] = g[c][i];
      }
    });
    gather_corner_grads<scalar_t>(bp, tp, n_tets, n_verts, out.data_ptr<scalar_t>());
  });
  return out;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("sd_hessian_vector", &torch_flatten::sd_hessian_vector_cpu);
}
