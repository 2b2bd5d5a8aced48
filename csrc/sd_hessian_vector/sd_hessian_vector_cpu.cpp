// CPU kernel of the projected symmetric Dirichlet Hessian-vector product (see
// sd_hessian_vector.h), registered under the CPU dispatch key of torch_flatten_C (schema in
// ext.cpp).  One pass over the tets on one thread, in blocks of kLanes tets held in lane
// arrays (the per-tet 3x3 algebra, vectorised across the lanes), each tet adding its
// corners to its vertices in tet order.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_hessian_vector/sd_hessian_vector.h"

#include <ATen/Dispatch.h>
#include <torch/library.h>
#include <ATen/ops/empty.h>

#include <algorithm>

#include "common/gather.h"  // check_tet_indices
#include "common/tet_math.h"

namespace torch_flatten {
namespace {

constexpr int kLanes = 8;         // tets per block

// The lane arrays of one block: m[row][col][lane].
template <typename T>
struct Block {
  T e[3][3][kLanes], u[3][3][kLanes], rv[3][3][kLanes], ls[3][3][kLanes], la[3][3][kLanes];
  T g[3][3][kLanes];
};

// tet::sd_hvp_corners on every lane, operation for operation (the same result per tet
// whatever the blocking); the lanes are independent, so the compiler vectorises them.
template <typename T>
void hvp_lanes(Block<T>& b) {
  const T half = T(0.5);
#pragma omp simd
  for (int l = 0; l < kLanes; ++l) {
    T a[3][3], r[3][3], o[3][3], bm[3][3];
    for (int i = 0; i < 3; ++i)            // a = U^T E
      for (int j = 0; j < 3; ++j)
        a[i][j] = b.u[0][i][l] * b.e[0][j][l] + b.u[1][i][l] * b.e[1][j][l] +
                  b.u[2][i][l] * b.e[2][j][l];
    for (int i = 0; i < 3; ++i)            // r = a rv
      for (int j = 0; j < 3; ++j)
        r[i][j] = a[i][0] * b.rv[0][j][l] + a[i][1] * b.rv[1][j][l] + a[i][2] * b.rv[2][j][l];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
        o[i][j] = b.ls[i][j][l] * (half * (r[i][j] + r[j][i])) +
                  b.la[i][j][l] * (half * (r[i][j] - r[j][i]));
    for (int i = 0; i < 3; ++i)            // bm = U o
      for (int j = 0; j < 3; ++j)
        bm[i][j] = b.u[i][0][l] * o[0][j] + b.u[i][1][l] * o[1][j] + b.u[i][2][l] * o[2][j];
    for (int i = 0; i < 3; ++i)            // g = bm rv^T
      for (int j = 0; j < 3; ++j)
        b.g[i][j][l] = bm[i][0] * b.rv[j][0][l] + bm[i][1] * b.rv[j][1][l] +
                       bm[i][2] * b.rv[j][2][l];
  }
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
    using T = scalar_t;
    const T* x = v.data_ptr<T>();
    const int64_t* tp = tets.data_ptr<int64_t>();
    const T* in[4] = {u.data_ptr<T>(), rv.data_ptr<T>(), ls.data_ptr<T>(), la.data_ptr<T>()};
    // One pass in tet order, each tet adding its corners to its vertices: the order of
    // a serial index_add_, so the same sums whatever the thread count.  Memory-bound:
    // at 1.2M tets one thread this way took 90-98 ms against 137-141 ms on two threads
    // through a per-corner buffer and the parallel gather of common/gather.h.
    T* op = out.data_ptr<T>();
    std::fill(op, op + 3 * n_verts, T(0));
    Block<T> b;
    T (*lanes[4])[3][kLanes] = {b.u, b.rv, b.ls, b.la};
    for (int64_t kb = 0; kb < n_tets; kb += kLanes) {
      const int n = static_cast<int>(std::min<int64_t>(kLanes, n_tets - kb));
      for (int l = 0; l < kLanes; ++l) {
        if (l < n) {
          const int64_t k = kb + l;
          const int64_t* t = tp + 4 * k;
          check_tet_indices(t, n_verts, k);
          T e[3][3];
          tet::edge_matrix(x, t, e);
          for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) b.e[i][j][l] = e[i][j];
          for (int f = 0; f < 4; ++f) {
            const T* src = in[f] + 9 * k;
            for (int i = 0; i < 3; ++i)
              for (int j = 0; j < 3; ++j) lanes[f][i][j][l] = src[3 * i + j];
          }
        } else {  // padding lanes: zeros, not stored
          for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) {
              b.e[i][j][l] = T(0);
              for (int f = 0; f < 4; ++f) lanes[f][i][j][l] = T(0);
            }
        }
      }
      hvp_lanes(b);
      for (int l = 0; l < n; ++l) {  // corner j+1 gets column j of g, corner 0 minus their sum
        const int64_t* t = tp + 4 * (kb + l);
        for (int i = 0; i < 3; ++i) {
          const T g0 = b.g[i][0][l], g1 = b.g[i][1][l], g2 = b.g[i][2][l];
          op[3 * t[0] + i] += -(g0 + g1 + g2);
          op[3 * t[1] + i] += g0;
          op[3 * t[2] + i] += g1;
          op[3 * t[3] + i] += g2;
        }
      }
    }
  });
  return out;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("sd_hessian_vector", &torch_flatten::sd_hessian_vector_cpu);
}
