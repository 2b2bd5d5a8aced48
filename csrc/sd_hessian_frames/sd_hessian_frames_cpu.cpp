// CPU kernel of the projected symmetric Dirichlet Hessian's per-tet frames (see
// sd_hessian_frames.h), registered under the CPU dispatch key of torch_flatten_C (schema in
// ext.cpp).  One pass over the tets with at::parallel_for, in blocks of kLanes tets held
// in lane arrays: the SVD is a chain of dependent divisions and square roots per tet, so
// it is latency-bound one tet at a time; across the lanes of a block the same steps are
// independent, and the core overlaps them (tet by tet: 94 ms at 30k tets, one thread;
// in lanes: 33 ms, wall-clock medians, load 9-11 on 2 cores).  Each lane computes exactly what tet::sd_hessian_frames_of
// computes for its tet alone (a rotation a lane does not need is the identity, applied
// exactly), so the result does not depend on the blocking or the thread count.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_hessian_frames/sd_hessian_frames.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cmath>
#include <limits>
#include <tuple>

#include "common/gather.h"
#include "common/tet_math.h"

// sqrt without errno: the same IEEE square root, without GCC's branch to libm (for errno)
// after every call.  setup.py compiles every file with -fno-math-errno, with which GCC
// vectorises the last lane loop of frames_lanes (the U, s and eigenvalue formulas); the
// attribute keeps the lane functions so in a build without the flag.  (The rotations stay
// scalar: their select of a divisor could trap under -ftrapping-math, and vectorised two
// wide without it they ran no faster; the lanes give independent chains that the core
// overlaps.)
#if defined(__GNUC__) && !defined(__clang__)
#define TF_LANES __attribute__((optimize("no-math-errno")))
#else
#define TF_LANES
#endif

namespace torch_flatten {
namespace {

#if defined(__GNUC__) && !defined(__clang__)
TF_LANES inline double lane_sqrt(double x) { return __builtin_sqrt(x); }
TF_LANES inline float lane_sqrt(float x) { return __builtin_sqrtf(x); }
#else
inline double lane_sqrt(double x) { return std::sqrt(x); }
inline float lane_sqrt(float x) { return std::sqrt(x); }
#endif

// A frame costs about four energy evaluations per tet, so this grain is the work of the
// other kernels' 32768 tets: smaller meshes run on one thread (csrc/README.md).
constexpr int64_t kGrain = 8192;
constexpr int kLanes = 8;         // tets per block

// The lane arrays of one block: m[row][col][lane].
template <typename T>
struct Block {
  T f[3][3][kLanes], ri[3][3][kLanes], v[3][3][kLanes], u[3][3][kLanes];
  T rv[3][3][kLanes], ls[3][3][kLanes], la[3][3][kLanes];
  T a00[kLanes], a11[kLanes], a22[kLanes], a01[kLanes], a02[kLanes], a12[kLanes];
  T w[kLanes], s[3][kLanes];
};

// The Jacobi rotation of plane (p, q) on every lane that needs it (tet::rotation_svd3's
// test and formulas); r is the third index.  Returns whether any lane rotated.
template <typename T>
TF_LANES bool rotate_lanes(T* __restrict app, T* __restrict aqq, T* __restrict apq,
                           T* __restrict apr, T* __restrict aqr, T (*__restrict v)[3][kLanes],
                           int p, int q) {
  const T eps = std::numeric_limits<T>::epsilon();
  const T eps2 = eps * eps;
  T* __restrict v0p = v[0][p];
  T* __restrict v1p = v[1][p];
  T* __restrict v2p = v[2][p];
  T* __restrict v0q = v[0][q];
  T* __restrict v1q = v[1][q];
  T* __restrict v2q = v[2][q];
  bool any = false;  // the test alone first: a plane no lane needs costs no divisions
  for (int l = 0; l < kLanes; ++l) {
    const T o = apq[l];
    any |= (o != T(0)) & (o * o > eps2 * (app[l] * aqq[l]));
  }
  if (!any) return false;
  for (int l = 0; l < kLanes; ++l) {
    const T a = app[l], b = aqq[l], o = apq[l];
    const bool need = (o != T(0)) & (o * o > eps2 * (a * b));
    const T theta = (b - a) / (T(2) * (need ? o : T(1)));
    const T sg = theta > T(0) ? T(1) : T(-1);
    T t = sg / ((theta < T(0) ? -theta : theta) + lane_sqrt(theta * theta + T(1)));
    t = theta == T(0) ? T(1) : t;
    t = need ? t : T(0);
    const T c = T(1) / lane_sqrt(t * t + T(1));
    const T s = t * c;
    app[l] = a - t * o;
    aqq[l] = b + t * o;
    const T x = c * apr[l] - s * aqr[l];
    const T y = s * apr[l] + c * aqr[l];
    apr[l] = x;
    aqr[l] = y;
    apq[l] = need ? T(0) : o;
    T e = v0p[l], g = v0q[l];
    v0p[l] = c * e - s * g;
    v0q[l] = s * e + c * g;
    e = v1p[l], g = v1q[l];
    v1p[l] = c * e - s * g;
    v1q[l] = s * e + c * g;
    e = v2p[l], g = v2q[l];
    v2p[l] = c * e - s * g;
    v2q[l] = s * e + c * g;
  }
  return true;
}

// Sorting step of the eigenpairs i, j (tet::sort_pair) on every lane.
template <typename T>
inline void sort_lanes(T (*__restrict lam)[kLanes], T (*__restrict v)[3][kLanes], int i,
                       int j) {
#pragma omp simd
  for (int l = 0; l < kLanes; ++l) {
    const bool sw = lam[j][l] > lam[i][l];
    const T li = lam[i][l], lj = lam[j][l];
    lam[i][l] = sw ? lj : li;
    lam[j][l] = sw ? li : lj;
    for (int r = 0; r < 3; ++r) {
      const T vi = v[r][i][l], vj = v[r][j][l];
      v[r][i][l] = sw ? vj : vi;
      v[r][j][l] = sw ? -vi : vj;
    }
  }
}

// SVD of the block's F and the eigenvalues (tet::sd_hessian_frames_of), lane by lane.
template <typename T>
TF_LANES void frames_lanes(Block<T>& b, bool clamp) {
#pragma omp simd
  for (int l = 0; l < kLanes; ++l) {
    auto col_dot = [&](int i, int j) {
      return b.f[0][i][l] * b.f[0][j][l] + b.f[1][i][l] * b.f[1][j][l] +
             b.f[2][i][l] * b.f[2][j][l];
    };
    b.a00[l] = col_dot(0, 0);
    b.a11[l] = col_dot(1, 1);
    b.a22[l] = col_dot(2, 2);
    b.a01[l] = col_dot(0, 1);
    b.a02[l] = col_dot(0, 2);
    b.a12[l] = col_dot(1, 2);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) b.v[i][j][l] = i == j ? T(1) : T(0);
  }
  for (int sweep = 0; sweep < tet::kJacobiSweeps; ++sweep) {
    bool any = rotate_lanes(b.a00, b.a11, b.a01, b.a02, b.a12, b.v, 0, 1);
    any |= rotate_lanes(b.a00, b.a22, b.a02, b.a01, b.a12, b.v, 0, 2);
    any |= rotate_lanes(b.a11, b.a22, b.a12, b.a01, b.a02, b.v, 1, 2);
    if (!any) break;
  }
  T lam[3][kLanes];
  for (int l = 0; l < kLanes; ++l) {
    lam[0][l] = b.a00[l];
    lam[1][l] = b.a11[l];
    lam[2][l] = b.a22[l];
  }
  sort_lanes(lam, b.v, 0, 1);
  sort_lanes(lam, b.v, 1, 2);
  sort_lanes(lam, b.v, 0, 1);
  const T tiny = std::numeric_limits<T>::min();
  const T two = T(2);
#pragma omp simd
  for (int l = 0; l < kLanes; ++l) {
    T fv[3][3];  // fv[col][row] = (F V)[row][col]
    for (int c = 0; c < 3; ++c)
      for (int r = 0; r < 3; ++r)
        fv[c][r] = b.f[r][0][l] * b.v[0][c][l] + b.f[r][1][l] * b.v[1][c][l] +
                   b.f[r][2][l] * b.v[2][c][l];
    T n = lane_sqrt(fv[0][0] * fv[0][0] + fv[0][1] * fv[0][1] + fv[0][2] * fv[0][2]);
    n = n < tiny ? tiny : n;
    T u0[3], u1[3], u2[3], w[3];
    for (int r = 0; r < 3; ++r) u0[r] = fv[0][r] / n;
    const T d = u0[0] * fv[1][0] + u0[1] * fv[1][1] + u0[2] * fv[1][2];
    for (int r = 0; r < 3; ++r) w[r] = fv[1][r] - d * u0[r];
    n = lane_sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    n = n < tiny ? tiny : n;
    for (int r = 0; r < 3; ++r) u1[r] = w[r] / n;
    u2[0] = u0[1] * u1[2] - u0[2] * u1[1];
    u2[1] = u0[2] * u1[0] - u0[0] * u1[2];
    u2[2] = u0[0] * u1[1] - u0[1] * u1[0];
    T s[3];
    s[0] = u0[0] * fv[0][0] + u0[1] * fv[0][1] + u0[2] * fv[0][2];
    s[1] = u1[0] * fv[1][0] + u1[1] * fv[1][1] + u1[2] * fv[1][2];
    s[2] = u2[0] * fv[2][0] + u2[1] * fv[2][1] + u2[2] * fv[2][2];
    for (int r = 0; r < 3; ++r) {
      b.u[r][0][l] = u0[r];
      b.u[r][1][l] = u1[r];
      b.u[r][2][l] = u2[r];
    }
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
        b.rv[i][j][l] = b.ri[i][0][l] * b.v[0][j][l] + b.ri[i][1][l] * b.v[1][j][l] +
                        b.ri[i][2][l] * b.v[2][j][l];
    const T wl = b.w[l];
    for (int i = 0; i < 3; ++i) {
      const T s2 = s[i] * s[i];
      b.ls[i][i][l] = wl * (two + T(6) / (s2 * s2));
      b.la[i][i][l] = T(0);
    }
    for (int m = 0; m < 3; ++m) {
      const int i = m == 2 ? 1 : 0, j = m == 0 ? 1 : 2;  // (0, 1), (0, 2), (1, 2)
      const T si = s[i], sj = s[j];
      const T pq = si * sj;
      const T p3 = pq * pq * pq;
      const T flip = wl * (two + two * (si * si + si * sj + sj * sj) / p3);
      T twist = two - two * (si * si - si * sj + sj * sj) / p3;
      twist = (clamp && twist < T(0)) ? T(0) : twist;  // NaN stays NaN, as torch.clamp
      b.ls[i][j][l] = flip;
      b.ls[j][i][l] = flip;
      b.la[i][j][l] = wl * twist;
      b.la[j][i][l] = wl * twist;
    }
  }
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
    using T = scalar_t;
    const T* x = verts.data_ptr<T>();
    const int64_t* tp = tets.data_ptr<int64_t>();
    const T* rp = ri.data_ptr<T>();
    const T* wp = w.data_ptr<T>();
    T* out[4] = {u.data_ptr<T>(), rv.data_ptr<T>(), ls.data_ptr<T>(), la.data_ptr<T>()};
    at::parallel_for(0, n_tets, kGrain, [&](int64_t k0, int64_t k1) {
      Block<T> b;
      for (int64_t kb = k0; kb < k1; kb += kLanes) {
        const int n = static_cast<int>(std::min<int64_t>(kLanes, k1 - kb));
        for (int l = 0; l < kLanes; ++l) {
          T e[3][3], rik[3][3], f[3][3];
          if (l < n) {
            const int64_t k = kb + l;
            const int64_t* t = tp + 4 * k;
            check_tet_indices(t, n_verts, k);
            tet::edge_matrix(x, t, e);
            for (int i = 0; i < 3; ++i)
              for (int j = 0; j < 3; ++j) rik[i][j] = rp[9 * k + 3 * i + j];
            tet::matmul(e, rik, f);
            b.w[l] = wp[k];
          } else {  // padding lanes: the identity, converged from the start, not stored
            for (int i = 0; i < 3; ++i)
              for (int j = 0; j < 3; ++j) f[i][j] = rik[i][j] = i == j ? T(1) : T(0);
            b.w[l] = T(0);
          }
          for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) {
              b.f[i][j][l] = f[i][j];
              b.ri[i][j][l] = rik[i][j];
            }
        }
        frames_lanes(b, clamp);
        const T (*res[4])[3][kLanes] = {b.u, b.rv, b.ls, b.la};
        for (int o = 0; o < 4; ++o) {
          T* dst = out[o] + 9 * kb;
          for (int l = 0; l < n; ++l)
            for (int i = 0; i < 3; ++i)
              for (int j = 0; j < 3; ++j) dst[9 * l + 3 * i + j] = res[o][i][j][l];
        }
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
