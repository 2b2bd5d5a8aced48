// Per-tet eigensystem of the weighted symmetric Dirichlet Hessian, projected to PSD (the
// frames that sd_hessian_vector consumes; torch_flatten/optim.py::NewtonDirection computes
// them once per Newton iteration).  The schema is in ext.cpp; sd_hessian_frames_cpu.cpp
// registers the CPU kernel under the CPU dispatch key and sd_hessian_frames.cu the CUDA one.
//
// Shapes (N vertices, K tets), float32 or float64 (verts, rest_inv, weights share one
// dtype; computed in that dtype), one device; non-contiguous inputs are made contiguous:
//   verts    (N, 3)     current positions
//   tets     (K, 4)     int64 vertex indices, in [0, N)
//   rest_inv (K, 3, 3)  (Z_k B)^-1
//   weights  (K,)       per-tet weights
//   clamp    bool       clamp the twist eigenvalues at 0 (projected Newton); false keeps
//                       the exact Hessian (torch_flatten/nn.py)
//
//   sd_hessian_frames(verts, tets, rest_inv, weights, clamp) -> (u, rv, lam_sym, lam_anti)
//   each (K, 3, 3), as torch_flatten.symmetric_dirichlet.sd_projected_hessian_frames.
//
// Per tet, in registers: F = E rest_inv; the rotation-variant SVD F = U diag(s) V^T of
// rotation_svd3 (cyclic Jacobi on F^T F in the planes (0,1), (0,2), (1,2) with NR's update
// formulas; a plane is rotated only while a_pq^2 > eps^2 a_pp a_qq for the dtype's eps,
// which keeps the small eigenvalues' relative accuracy: in float32, a test relative to
// the whole matrix, as the reference's, gave about 200x the reference's error on
// 1e4-aspect tets; at most 8 sweeps, stopping after a sweep without rotation; a sorting
// network on the eigenvalues, decreasing, that negates one column per swap; U by
// Gram-Schmidt of F V with u2 = u0 x u1; s_i = u_i . F v_i), so det U = det V = +1 and
// |s_0| >= |s_1| >= |s_2| (an inverted tet gets s_2 < 0, a collapsed one s_2 = 0: its
// eigenvalues are then those formulas at that s, negative or non-finite; the solver never
// evaluates such tets); then the eigenvalues of the Hessian of sum_i s_i^2 + s_i^-2 on
// R = U^T dF V: scaling 2 + 6 s_i^-4 (diagonal of lam_sym), flips
// 2 + 2 (s_i^2 + s_i s_j + s_j^2) / (s_i s_j)^3 (off-diagonal of lam_sym), twists
// 2 - 2 (s_i^2 - s_i s_j + s_j^2) / (s_i s_j)^3 (off-diagonal of lam_anti, clamped at 0
// when clamp; NaN stays NaN), all times the tet's weight; rv = rest_inv V.
//
// The Jacobi test is per plane and per tet (the reference rotates every plane until the
// whole batch has converged), so a tet may take fewer rotations than in the reference:
// the frames agree to rounding where the singular values are distinct; within a repeated
// singular value the vectors may differ, the Hessian they define does not.  No
// reduction: bitwise reproducible on CPU and CUDA, whatever the thread count.
#pragma once

#include <ATen/core/Tensor.h>

#include <limits>

#include "common/tet_math.h"

namespace torch_flatten {
namespace tet {

// Cyclic Jacobi sweeps at most (rotation_svd3's _JACOBI_SWEEPS).
constexpr int kJacobiSweeps = 8;

// Cosine, sine and tangent of the Jacobi rotation zeroing apq (_jacobi_rotation).
template <typename scalar_t>
TF_HD void jacobi_rotation(scalar_t app, scalar_t aqq, scalar_t apq, scalar_t& c, scalar_t& s,
                           scalar_t& t) {
  if (apq != scalar_t(0)) {
    const scalar_t theta = (aqq - app) / (scalar_t(2) * apq);
    if (theta == scalar_t(0)) {
      t = scalar_t(1);
    } else {
      const scalar_t sg = theta > scalar_t(0) ? scalar_t(1) : scalar_t(-1);
      t = sg / (std::fabs(theta) + std::sqrt(theta * theta + scalar_t(1)));
    }
  } else {
    t = scalar_t(0);
  }
  c = scalar_t(1) / std::sqrt(t * t + scalar_t(1));
  s = t * c;
}

// Columns p, q of v (row-major 3x3) rotated: (v_p, v_q) <- (c v_p - s v_q, s v_p + c v_q).
template <typename scalar_t>
TF_HD void rotate_columns(scalar_t v[3][3], int p, int q, scalar_t c, scalar_t s) {
#pragma unroll
  for (int r = 0; r < 3; ++r) {
    const scalar_t a = v[r][p], b = v[r][q];
    v[r][p] = c * a - s * b;
    v[r][q] = s * a + c * b;
  }
}

// (F^T F)[i][j]: the dot product of columns i and j of f.
template <typename scalar_t>
TF_HD scalar_t col_dot(const scalar_t f[3][3], int i, int j) {
  return f[0][i] * f[0][j] + f[1][i] * f[1][j] + f[2][i] * f[2][j];
}

// Swap eigenpair i, j when lam[j] > lam[i], negating the column moved to j (V stays a
// rotation).
template <typename scalar_t>
TF_HD void sort_pair(scalar_t lam[3], scalar_t v[3][3], int i, int j) {
  if (lam[j] > lam[i]) {
    const scalar_t l = lam[i];
    lam[i] = lam[j];
    lam[j] = l;
#pragma unroll
    for (int r = 0; r < 3; ++r) {
      const scalar_t a = v[r][i];
      v[r][i] = v[r][j];
      v[r][j] = -a;
    }
  }
}

// Rotation-variant SVD f = u diag(sv) v^T (rotation_svd3, operation for operation).
template <typename scalar_t>
TF_HD void rotation_svd3(const scalar_t f[3][3], scalar_t u[3][3], scalar_t sv[3],
                         scalar_t v[3][3]) {
  scalar_t a00 = col_dot(f, 0, 0), a11 = col_dot(f, 1, 1), a22 = col_dot(f, 2, 2);
  scalar_t a01 = col_dot(f, 0, 1), a02 = col_dot(f, 0, 2), a12 = col_dot(f, 1, 2);
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j) v[i][j] = i == j ? scalar_t(1) : scalar_t(0);
  const scalar_t eps = std::numeric_limits<scalar_t>::epsilon();
  const scalar_t eps2 = eps * eps;
  for (int sweep = 0; sweep < kJacobiSweeps; ++sweep) {
    bool rotated = false;
    scalar_t c, s, t, x, y;
    if (a01 != scalar_t(0) && a01 * a01 > eps2 * (a00 * a11)) {                 // plane (0, 1)
      jacobi_rotation(a00, a11, a01, c, s, t);
      a00 = a00 - t * a01;
      a11 = a11 + t * a01;
      x = c * a02 - s * a12;
      y = s * a02 + c * a12;
      a02 = x;
      a12 = y;
      a01 = scalar_t(0);
      rotate_columns(v, 0, 1, c, s);
      rotated = true;
    }
    if (a02 != scalar_t(0) && a02 * a02 > eps2 * (a00 * a22)) {                 // plane (0, 2)
      jacobi_rotation(a00, a22, a02, c, s, t);
      a00 = a00 - t * a02;
      a22 = a22 + t * a02;
      x = c * a01 - s * a12;
      y = s * a01 + c * a12;
      a01 = x;
      a12 = y;
      a02 = scalar_t(0);
      rotate_columns(v, 0, 2, c, s);
      rotated = true;
    }
    if (a12 != scalar_t(0) && a12 * a12 > eps2 * (a11 * a22)) {                 // plane (1, 2)
      jacobi_rotation(a11, a22, a12, c, s, t);
      a11 = a11 - t * a12;
      a22 = a22 + t * a12;
      x = c * a01 - s * a02;
      y = s * a01 + c * a02;
      a01 = x;
      a02 = y;
      a12 = scalar_t(0);
      rotate_columns(v, 1, 2, c, s);
      rotated = true;
    }
    if (!rotated) break;
  }
  // Sorting network (decreasing); a swap negates one column so that V stays a rotation.
  scalar_t lam[3] = {a00, a11, a22};
  sort_pair(lam, v, 0, 1);
  sort_pair(lam, v, 1, 2);
  sort_pair(lam, v, 0, 1);
  // fv[col][row] = (F V)[row][col]
  scalar_t fv[3][3];
#pragma unroll
  for (int cix = 0; cix < 3; ++cix)
#pragma unroll
    for (int r = 0; r < 3; ++r)
      fv[cix][r] = f[r][0] * v[0][cix] + f[r][1] * v[1][cix] + f[r][2] * v[2][cix];
  const scalar_t tiny = std::numeric_limits<scalar_t>::min();
  scalar_t u0[3], u1[3], u2[3], w[3];
  {
    scalar_t n = std::sqrt(fv[0][0] * fv[0][0] + fv[0][1] * fv[0][1] + fv[0][2] * fv[0][2]);
    n = n < tiny ? tiny : n;
#pragma unroll
    for (int r = 0; r < 3; ++r) u0[r] = fv[0][r] / n;
  }
  const scalar_t d = u0[0] * fv[1][0] + u0[1] * fv[1][1] + u0[2] * fv[1][2];
#pragma unroll
  for (int r = 0; r < 3; ++r) w[r] = fv[1][r] - d * u0[r];
  {
    scalar_t n = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    n = n < tiny ? tiny : n;
#pragma unroll
    for (int r = 0; r < 3; ++r) u1[r] = w[r] / n;
  }
  u2[0] = u0[1] * u1[2] - u0[2] * u1[1];
  u2[1] = u0[2] * u1[0] - u0[0] * u1[2];
  u2[2] = u0[0] * u1[1] - u0[1] * u1[0];
  sv[0] = u0[0] * fv[0][0] + u0[1] * fv[0][1] + u0[2] * fv[0][2];
  sv[1] = u1[0] * fv[1][0] + u1[1] * fv[1][1] + u1[2] * fv[1][2];
  sv[2] = u2[0] * fv[2][0] + u2[1] * fv[2][1] + u2[2] * fv[2][2];
#pragma unroll
  for (int r = 0; r < 3; ++r) {
    u[r][0] = u0[r];
    u[r][1] = u1[r];
    u[r][2] = u2[r];
  }
}

// Flip (lam_sym) and twist (lam_anti) eigenvalues of the pair of singular values i, j.
template <typename scalar_t>
TF_HD void pair_eigenvalues(const scalar_t s[3], int i, int j, scalar_t w, bool clamp,
                            scalar_t ls[3][3], scalar_t la[3][3]) {
  const scalar_t two = scalar_t(2);
  const scalar_t si = s[i], sj = s[j];
  const scalar_t pq = si * sj;
  const scalar_t p3 = pq * pq * pq;
  const scalar_t flip = w * (two + two * (si * si + si * sj + sj * sj) / p3);
  scalar_t twist = two - two * (si * si - si * sj + sj * sj) / p3;
  if (clamp && twist < scalar_t(0)) twist = scalar_t(0);   // NaN stays NaN, as torch.clamp
  ls[i][j] = ls[j][i] = flip;
  la[i][j] = la[j][i] = w * twist;
}

// The frames of one tet (see above) from its Jacobian f, rest inverse ri and weight w.
template <typename scalar_t>
TF_HD void sd_hessian_frames_of(const scalar_t f[3][3], const scalar_t ri[3][3], scalar_t w,
                                bool clamp, scalar_t u[3][3], scalar_t rv[3][3],
                                scalar_t ls[3][3], scalar_t la[3][3]) {
  scalar_t s[3], v[3][3];
  rotation_svd3(f, u, s, v);
  matmul(ri, v, rv);
  const scalar_t two = scalar_t(2);
#pragma unroll
  for (int i = 0; i < 3; ++i) {
    const scalar_t s2 = s[i] * s[i];
    ls[i][i] = w * (two + scalar_t(6) / (s2 * s2));
    la[i][i] = scalar_t(0);
  }
  pair_eigenvalues(s, 0, 1, w, clamp, ls, la);
  pair_eigenvalues(s, 0, 2, w, clamp, ls, la);
  pair_eigenvalues(s, 1, 2, w, clamp, ls, la);
}

}  // namespace tet

// Shape / dtype / device checks, run first by the CPU and CUDA entry points.
inline void check_frames_args(const at::Tensor& verts, const at::Tensor& tets,
                              const at::Tensor& rest_inv, const at::Tensor& weights) {
  const char* what = "sd_hessian_frames";
  TORCH_CHECK(verts.dim() == 2 && verts.size(1) == 3, what, ": verts must be (N, 3), got ",
              verts.sizes());
  TORCH_CHECK(verts.scalar_type() == at::kFloat || verts.scalar_type() == at::kDouble, what,
              ": verts must be float32 or float64, got ", verts.scalar_type());
  TORCH_CHECK(tets.dim() == 2 && tets.size(1) == 4, what, ": tets must be (K, 4), got ",
              tets.sizes());
  TORCH_CHECK(tets.scalar_type() == at::kLong, what, ": tets must be int64");
  TORCH_CHECK(tets.device() == verts.device(), what, ": all tensors must be on one device");
  TORCH_CHECK(rest_inv.dim() == 3 && rest_inv.size(0) == tets.size(0) &&
                  rest_inv.size(1) == 3 && rest_inv.size(2) == 3,
              what, ": rest_inv must be (K, 3, 3), got ", rest_inv.sizes());
  TORCH_CHECK(rest_inv.scalar_type() == verts.scalar_type(), what,
              ": rest_inv dtype must match verts");
  TORCH_CHECK(rest_inv.device() == verts.device(), what, ": all tensors must be on one device");
  TORCH_CHECK(weights.dim() == 1 && weights.size(0) == tets.size(0), what,
              ": weights must be (K,), got ", weights.sizes());
  TORCH_CHECK(weights.scalar_type() == verts.scalar_type(), what,
              ": weights dtype must match verts");
  TORCH_CHECK(weights.device() == verts.device(), what, ": all tensors must be on one device");
}

}  // namespace torch_flatten
