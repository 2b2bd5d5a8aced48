// CPU kernel of the projected symmetric Dirichlet Hessian's per-tet frames (see
// sd_hessian_frames.h), registered under the CPU dispatch key of torch_flatten_C (schema in
// ext.cpp).  One pass over the tets with at::parallel_for: gather, F, SVD and eigenvalues
// in registers, four (K, 3, 3) outputs written once.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_hessian_frames/sd_hessian_frames.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <tuple>

#include "common/gather.h"
#include "common/tet_math.h"

namespace torch_flatten {
namespace {

constexpr int64_t kGrain = 2048;  // tets per parallel task

template <typename scalar_t>
inline void load3x3(const scalar_t* p, scalar_t r[3][3]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r[i][j] = p[3 * i + j];
}

template <typename scalar_t>
inline void store3x3(const scalar_t r[3][3], scalar_t* p) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) p[3 * i + j] = r[i][j];
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> sd_hessian_frames_cpu(
    const at::Tensor& verts_, const at::Tensor& tets_, const at::Tensor& rest_inv_,
    const at::Tensor& weights_, bool clamp) {
  check_frames_args(verts_, tets_, rest_inv_, weights_);
  auto verts = verts_.contiguous();
  auto tets = tets_.contiguous();
  auto ri = rest_inv_.contiguous();
  auto w = weights_.contiguous();
  const int64_t n_tets = tets.size(0), n_verts = verts.size(0);
  auto u = at::empty({n_tets, 3, 3}, verts.options());
  auto rv = at::empty({n_tets, 3, 3}, verts.options());
  auto ls = at::empty({n_tets, 3, 3}, verts.options());
  auto la = at::empty({n_tets, 3, 3}, verts.options());
  AT_DISPATCH_FLOATING_TYPES(verts.scalar_type(), "sd_hessian_frames_cpu", [&] {
    const scalar_t* x = verts.data_ptr<scalar_t>();
    const int64_t* tp = tets.data_ptr<int64_t>();
    const scalar_t* rp = ri.data_ptr<scalar_t>();
    const scalar_t* wp = w.data_ptr<scalar_t>();
    scalar_t* up = u.data_ptr<scalar_t>();
    scalar_t* rvp = rv.data_ptr<scalar_t>();
    scalar_t* lsp = ls.data_ptr<scalar_t>();
    scalar_t* lap = la.data_ptr<scalar_t>();
    at::parallel_for(0, n_tets, kGrain, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t* t = tp + 4 * k;
        check_tet_indices(t, n_verts, k);
        scalar_t e[3][3], rik[3][3], f[3][3], uk[3][3], rvk[3][3], lsk[3][3], lak[3][3];
        tet::edge_matrix(x, t, e);
        load3x3(rp + 9 * k, rik);
        tet::matmul(e, rik, f);
        tet::sd_hessian_frames_of(f, rik, wp[k], clamp, uk, rvk, lsk, lak);
        store3x3(uk, up + 9 * k);
        store3x3(rvk, rvp + 9 * k);
        store3x3(lsk, lsp + 9 * k);
        store3x3(lak, lap + 9 * k);
      }
    });
  });
  return std::make_tuple(u, rv, ls, la);
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("sd_hessian_frames", &torch_flatten::sd_hessian_frames_cpu);
}
