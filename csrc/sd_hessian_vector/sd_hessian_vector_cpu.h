// The CPU loop of sd_hessian_vector (see sd_hessian_vector.h), shared by its kernel
// (sd_hessian_vector_cpu.cpp) and the compiled Newton CG (newton_pcg/newton_pcg_cpu.cpp),
// which checks its inputs once and then applies it every iteration.
#pragma once

#include <algorithm>
#include <cstdint>

#include "common/gather.h"  // check_tet_indices
#include "common/tet_math.h"

namespace torch_flatten {
namespace hvp_cpu {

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
inline void hvp_lanes(Block<T>& b) {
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

// out (n_verts, 3) = the product with x (n_verts, 3); frames[0..3] are u, rv, lam_sym and
// lam_anti, (n_tets, 3, 3) each.  One pass in tet order, each tet adding its corners to
// its vertices: the order of a serial index_add_, so the same sums whatever the thread
// count.  Memory-bound: at 1.2M tets one thread this way took 90-98 ms against 137-141 ms
// on two threads through a per-corner buffer and the parallel gather of common/gather.h.
// kCheck: range-check every tet's indices (off where the caller checked them once).
template <typename T, bool kCheck>
void apply(const T* x, const int64_t* tp, const T* const frames[4], int64_t n_tets,
           int64_t n_verts, T* out) {
  std::fill(out, out + 3 * n_verts, T(0));
  Block<T> b;
  T (*lanes[4])[3][kLanes] = {b.u, b.rv, b.ls, b.la};
  for (int64_t kb = 0; kb < n_tets; kb += kLanes) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, n_tets - kb));
    for (int l = 0; l < kLanes; ++l) {
      if (l < n) {
        const int64_t k = kb + l;
        const int64_t* t = tp + 4 * k;
        if (kCheck) check_tet_indices(t, n_verts, k);
        T e[3][3];
        tet::edge_matrix(x, t, e);
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) b.e[i][j][l] = e[i][j];
        for (int f = 0; f < 4; ++f) {
          const T* src = frames[f] + 9 * k;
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
        out[3 * t[0] + i] += -(g0 + g1 + g2);
        out[3 * t[1] + i] += g0;
        out[3 * t[2] + i] += g1;
        out[3 * t[3] + i] += g2;
      }
    }
  }
}

}  // namespace hvp_cpu
}  // namespace torch_flatten
