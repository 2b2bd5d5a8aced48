// Per-tet 3x3 math shared by the CPU (C++) and CUDA kernels of torch_flatten._C.
//
// Everything here mirrors, operation for operation, the pure-torch references in
// torch_flatten/symmetric_dirichlet.py and torch_flatten/step_bound.py, so the kernels
// match them to rounding.  Matrices are row-major scalar_t[3][3]; no allocation, no
// dependency on ATen, so the header compiles with a host compiler and with nvcc.
#pragma once

#include <cmath>
#include <cstdint>
#include <limits>

#if defined(__CUDACC__) || defined(__HIPCC__)
#define TF_HD __host__ __device__ __forceinline__
#define TF_ISFINITE(x) isfinite(x)
#else
#define TF_HD inline
#define TF_ISFINITE(x) std::isfinite(x)
#endif

namespace torch_flatten {
namespace tet {

// Edge matrix E (3x3) of one tet: column j is x[t[j+1]] - x[t[0]].
// x points at the (N, 3) row-major coordinates, t at the 4 vertex indices.
template <typename scalar_t>
TF_HD void edge_matrix(const scalar_t* x, const int64_t* t, scalar_t e[3][3]) {
  const scalar_t* p0 = x + 3 * t[0];
#pragma unroll
  for (int j = 0; j < 3; ++j) {
    const scalar_t* pj = x + 3 * t[j + 1];
#pragma unroll
    for (int i = 0; i < 3; ++i) e[i][j] = pj[i] - p0[i];
  }
}

#ifdef __CUDACC__
// The four vertex indices of tet k, each range-checked on the device (CUDA kernels only;
// the CPU kernels raise a RuntimeError instead).  Needs CUDA_KERNEL_ASSERT (c10 Macros.h).
__device__ __forceinline__ void load_tet_indices(const int64_t* __restrict__ tets, int64_t k,
                                                 int64_t n_verts, int64_t t[4]) {
#pragma unroll
  for (int c = 0; c < 4; ++c) {
    t[c] = tets[4 * k + c];
    CUDA_KERNEL_ASSERT(t[c] >= 0 && t[c] < n_verts);
  }
}
#endif

// c = a @ b
template <typename scalar_t>
TF_HD void matmul(const scalar_t a[3][3], const scalar_t b[3][3], scalar_t c[3][3]) {
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j)
      c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
}

// c = a @ b^T
template <typename scalar_t>
TF_HD void matmul_bt(const scalar_t a[3][3], const scalar_t b[3][3], scalar_t c[3][3]) {
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j)
      c[i][j] = a[i][0] * b[j][0] + a[i][1] * b[j][1] + a[i][2] * b[j][2];
}

// Cofactor expansion along the first row (same order as det3 in symmetric_dirichlet.py).
template <typename scalar_t>
TF_HD scalar_t det3(const scalar_t a[3][3]) {
  return a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) -
         a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0]) +
         a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
}

// Adjugate, adj(A) A = det(A) I.  Its rows are cross products of A's columns:
// row 0 = col1 x col2, row 1 = col2 x col0, row 2 = col0 x col1.
template <typename scalar_t>
TF_HD void adjugate3(const scalar_t a[3][3], scalar_t r[3][3]) {
  // cross(u, v) = (u1 v2 - u2 v1, u2 v0 - u0 v2, u0 v1 - u1 v0), u, v columns of a.
#pragma unroll
  for (int row = 0; row < 3; ++row) {
    const int cu = (row + 1) % 3, cv = (row + 2) % 3;
    r[row][0] = a[1][cu] * a[2][cv] - a[2][cu] * a[1][cv];
    r[row][1] = a[2][cu] * a[0][cv] - a[0][cu] * a[2][cv];
    r[row][2] = a[0][cu] * a[1][cv] - a[1][cu] * a[0][cv];
  }
}

template <typename scalar_t>
TF_HD scalar_t frob_sq(const scalar_t a[3][3]) {
  scalar_t s = 0;
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j) s += a[i][j] * a[i][j];
  return s;
}

template <typename scalar_t>
TF_HD scalar_t pos_inf() {
  return std::numeric_limits<scalar_t>::infinity();
}

// Symmetric Dirichlet density ||J||^2 + ||J^-1||^2 of J = E R, +inf where det J <= 0.
template <typename scalar_t>
TF_HD scalar_t sd_density_of(const scalar_t e[3][3], const scalar_t r[3][3]) {
  scalar_t j[3][3], adj[3][3];
  matmul(e, r, j);
  const scalar_t det = det3(j);
  adjugate3(j, adj);
  const scalar_t out = frob_sq(j) + frob_sq(adj) / (det * det);
  return det > scalar_t(0) ? out : pos_inf<scalar_t>();
}

// Weighted per-corner vertex gradients of w * D(E R) w.r.t. the tet's 4 vertices:
//   dD/dJ = 2J - 2 J^-T J^-1 J^-T,  dD/dE = dD/dJ R^T,
//   corner j+1 gets column j of w dD/dE, corner 0 minus the sum of the columns.
// g[c][xyz].  Returns D as a by-product (inf where det J <= 0).  w == 0 gives exact zeros.
template <typename scalar_t>
TF_HD scalar_t sd_corner_grads(const scalar_t e[3][3], const scalar_t r[3][3], scalar_t w,
                               scalar_t g[4][3]) {
  scalar_t j[3][3], inv[3][3];
  matmul(e, r, j);
  const scalar_t det = det3(j);
  adjugate3(j, inv);
  const scalar_t dens = frob_sq(j) + frob_sq(inv) / (det * det);
  if (w == scalar_t(0)) {
#pragma unroll
    for (int c = 0; c < 4; ++c) g[c][0] = g[c][1] = g[c][2] = scalar_t(0);
    return det > scalar_t(0) ? dens : pos_inf<scalar_t>();
  }
#pragma unroll
  for (int a = 0; a < 3; ++a)
#pragma unroll
    for (int b = 0; b < 3; ++b) inv[a][b] /= det;  // J^-1
  // m = J^-T J^-1 (m[a][b] = sum_l inv[l][a] inv[l][b]); gj = 2J - 2 m J^-T.
  scalar_t m[3][3], gj[3][3], ge[3][3];
#pragma unroll
  for (int a = 0; a < 3; ++a)
#pragma unroll
    for (int b = 0; b < 3; ++b)
      m[a][b] = inv[0][a] * inv[0][b] + inv[1][a] * inv[1][b] + inv[2][a] * inv[2][b];
#pragma unroll
  for (int a = 0; a < 3; ++a)
#pragma unroll
    for (int b = 0; b < 3; ++b)
      gj[a][b] = scalar_t(2) * j[a][b] -
                 scalar_t(2) * (m[a][0] * inv[b][0] + m[a][1] * inv[b][1] + m[a][2] * inv[b][2]);
  matmul_bt(gj, r, ge);  // dD/dE
#pragma unroll
  for (int i = 0; i < 3; ++i) {
    scalar_t s = 0;
#pragma unroll
    for (int c = 0; c < 3; ++c) {
      const scalar_t v = ge[i][c] * w;
      g[c + 1][i] = v;
      s += v;
    }
    g[0][i] = -s;
  }
  return det > scalar_t(0) ? dens : pos_inf<scalar_t>();
}

// ---- flip-free step (always double) -------------------------------------------------

// Guarded Newton steps on u^3 + c1 u^2 + c2 u + c3 (kept only if |f| drops): _polish.
TF_HD double polish_monic_cubic_root(double u, double c1, double c2, double c3, int steps) {
  for (int it = 0; it < steps; ++it) {
    const double f = ((u + c1) * u + c2) * u + c3;
    const double df = (3.0 * u + 2.0 * c1) * u + c2;
    const double un = u - f / (df != 0.0 ? df : 1.0);
    const double fn = ((un + c1) * un + c2) * un + c3;
    if (df != 0.0 && TF_ISFINITE(un) && std::fabs(fn) < std::fabs(f)) u = un;
  }
  return u;
}

// Largest real root of u^3 + c1 u^2 + c2 u + c3 (Cardano for one real root, the
// trigonometric form for three, guarded Newton polish, and the double-root candidate
// -w/2 when the discriminant is zero to rounding): largest_real_root_monic_cubic.
TF_HD double largest_real_root_monic_cubic(double c1, double c2, double c3) {
  const double p = c2 - c1 * c1 / 3.0;
  const double q = 2.0 * (c1 * c1 * c1) / 27.0 - c1 * c2 / 3.0 + c3;
  const double hq = q / 2.0, tp = p / 3.0;
  const double disc = hq * hq + tp * tp * tp;
  double w, w_one = 0.0;
  if (disc >= 0.0) {
    const double sq = std::sqrt(disc > 0.0 ? disc : 0.0);
    const double s = q >= 0.0 ? -1.0 : 1.0;
    const double a = s * std::pow(std::fabs(q) / 2.0 + sq, 1.0 / 3.0);
    const double b = a != 0.0 ? -p / (3.0 * a) : 0.0;
    w = w_one = a + b;
  } else {
    const double pn = p < 0.0 ? p : 0.0;
    const double m = 2.0 * std::sqrt(-pn / 3.0);
    double arg = pn < 0.0 ? 3.0 * q / (pn * (m != 0.0 ? m : 1.0)) : 0.0;
    arg = arg < -1.0 ? -1.0 : (arg > 1.0 ? 1.0 : arg);  // NaN stays NaN, as torch.clamp
    w = m * std::cos(std::acos(arg) / 3.0);
  }
  double u = polish_monic_cubic_root(w - c1 / 3.0, c1, c2, c3, 2);
  if (disc >= 0.0 && disc <= 1e-8 * (hq * hq + std::fabs(tp * tp * tp))) {
    const double u2 = polish_monic_cubic_root(-0.5 * w_one - c1 / 3.0, c1, c2, c3, 4);
    const double f2 = ((u2 + c1) * u2 + c2) * u2 + c3;
    const double size = std::fabs(u2 * u2 * u2) + std::fabs(c1 * u2 * u2) +
                        std::fabs(c2 * u2) + std::fabs(c3);
    if (std::fabs(f2) <= 1e-8 * size && u2 > u) u = u2;
  }
  return u;
}

// det(A + tB) / det(A) = 1 + c1 t + c2 t^2 + c3 t^3 (A, B 3x3 double): writes c and
// returns true, or returns false where det(A) <= 0 (or NaN).  det_cubic_coefficients.
TF_HD bool flip_free_cubic(const double a[3][3], const double b[3][3], double c[3]) {
  double adj_a[3][3], adj_b[3][3];
  adjugate3(a, adj_a);
  adjugate3(b, adj_b);
  const double d0 = det3(a);
  const double d3 = det3(b);
  double d1 = 0.0, d2 = 0.0;
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j) {
      d1 += adj_a[j][i] * b[i][j];
      d2 += adj_b[j][i] * a[i][j];
    }
  if (!(d0 > 0.0)) return false;  // inverted or collapsed (or NaN)
  c[0] = d1 / d0;
  c[1] = d2 / d0;
  c[2] = d3 / d0;
  return true;
}

// Smallest positive root t of 1 + c1 t + c2 t^2 + c3 t^3, inf when none is positive:
// smallest_positive_root.
TF_HD double flip_free_root(const double c[3]) {
  const double c1 = c[0], c2 = c[1], c3 = c[2];
  const double u = largest_real_root_monic_cubic(c1, c2, c3);
  // A root within rounding of u = 0 means t = inf (same rule as step_bound.py ROOT_EPS).
  // The scale is >= 0 (or NaN, comparing false), so it is needed only when u > 0.
  const bool positive =
      u > 0.0 && u > 1e-7 * (std::fabs(c1) + std::sqrt(std::fabs(c2)) + std::cbrt(std::fabs(c3)));
  return positive ? 1.0 / u : std::numeric_limits<double>::infinity();
}

// Smallest positive root t of det(A + tB) (A, B 3x3 double), inf when none is positive,
// 0 where det(A) <= 0: smallest_positive_root(det_cubic_coefficients).
TF_HD double flip_free_step_of(const double a[3][3], const double b[3][3]) {
  double c[3];
  return flip_free_cubic(a, b, c) ? flip_free_root(c) : 0.0;
}

// True when 1 + c1 t + c2 t^2 + c3 t^3 has no root in (0, m] with room to spare, so that
// flip_free_root(c) > m: no coefficient negative (Descartes: no positive root), or the
// negative terms alone at t = m take less than 0.99 of the 1 (each is largest at m on
// [0, m]).  The margin keeps the decision away from a root at m within rounding.  NaN
// coefficients count as not negative, so once m is finite such a tet is excluded; its
// flip_free_root is inf, so the least step is the same.
TF_HD bool flip_free_root_above(const double c[3], double m) {
  const double n1 = c[0] < 0.0 ? -c[0] : 0.0, n2 = c[1] < 0.0 ? -c[1] : 0.0,
               n3 = c[2] < 0.0 ? -c[2] : 0.0;
  if (c[0] >= 0.0 && c[1] >= 0.0 && c[2] >= 0.0) return true;
  if (!(m < std::numeric_limits<double>::infinity())) return false;  // 0 * inf
  return ((n3 * m + n2) * m + n1) * m < 0.99;
}

}  // namespace tet
}  // namespace torch_flatten
