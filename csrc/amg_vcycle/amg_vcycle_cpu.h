// The CPU loops of one multigrid level (see amg_vcycle.h) and the whole preconditioner
// solve of torch_flatten/precondition.py::AMGPreconditioner built from them, shared by the
// level kernels (amg_vcycle_cpu.cpp) and the compiled Newton CG (newton_pcg/newton_pcg_cpu.cpp),
// which checks a hierarchy once (hierarchy_inputs) and then applies it every iteration.
#pragma once

#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>

#include <cstdint>
#include <vector>

#include "common/csr.h"

namespace torch_flatten {
namespace amg_cpu {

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

// The way down one level (q columns): `sweeps` forward Gauss-Seidel sweeps on A x = b
// from the x given (zero), res = b - A x, rc = R res.  A is n x n, R n_c x n.
inline void level_down(const Csr& a, const Csr& r, int64_t n, int64_t nc, const double* b,
                       double* x, double* res, double* rc, int64_t q, int64_t sweeps) {
  with_index(a, [&](auto* ap, auto* aj) {
    const double* ax = a.data.data_ptr<double>();
    smooth(ap, aj, ax, x, b, n, q, true, sweeps);
    csr_product(ap, aj, ax, x, n, b, res, n, q, Combine::kBaseMinus, "A");
  });
  with_index(r, [&](auto* rp, auto* rj) {
    csr_product(rp, rj, r.data.data_ptr<double>(), res, n, nullptr, rc, nc, q, Combine::kSet,
                "R");
  });
}

// The way up one level: x = x0 + P e, then `sweeps` backward Gauss-Seidel sweeps on
// A x = b.  P is n x n_c; x may not alias x0 or e.
inline void level_up(const Csr& a, const Csr& p, int64_t n, int64_t nc, const double* x0,
                     const double* e, const double* b, double* x, int64_t q, int64_t sweeps) {
  with_index(p, [&](auto* pp, auto* pj) {
    csr_product(pp, pj, p.data.data_ptr<double>(), e, nc, x0, x, n, q, Combine::kBasePlus,
                "P");
  });
  with_index(a, [&](auto* ap, auto* aj) {
    smooth(ap, aj, a.data.data_ptr<double>(), x, b, n, q, false, sweeps);
  });
}

// One level of a hierarchy: A (n x n), P (n x n_c), R (n_c x n), checked and contiguous.
struct Level {
  Csr a, p, r;
  int64_t n = 0, nc = 0;
};

// AMGPreconditioner's solve, checked once (hierarchy_inputs): the levels above the
// coarsest, the coarsest level's dense inverse, and the split-off dense rows (their
// indices, C^T, W = M C and the Cholesky factor of the Schur complement D - C^T W).
struct Hierarchy {
  std::vector<Level> levels;
  at::Tensor coarse;            // (n_L, n_L) float64
  int64_t n = 0, nc = 0, sweeps = 1;
  at::Tensor dense;             // (k,) int64
  Csr ct;                       // (k, n)
  at::Tensor w, s_chol;         // (n, k), (k, k) lower triangular
  int64_t k = 0;
};

// The hierarchy of the arguments (see newton_pcg.h): `levels` holds nine tensors per
// level, the CSR arrays of A, P and R in that order.  Every shape, dtype and index is
// checked here; the column indices of the products are checked as they run.
inline Hierarchy hierarchy_inputs(const std::vector<at::Tensor>& levels,
                                  const at::Tensor& coarse, const at::Tensor& dense,
                                  const at::Tensor& ct_indptr, const at::Tensor& ct_indices,
                                  const at::Tensor& ct_data, const at::Tensor& w,
                                  const at::Tensor& s_chol, int64_t sweeps, int64_t n,
                                  const char* op) {
  TORCH_CHECK(levels.size() % 9 == 0, op, ": levels must hold nine tensors per level, got ",
              levels.size());
  TORCH_CHECK(sweeps >= 0, op, ": sweeps must be >= 0, got ", sweeps);
  Hierarchy h;
  h.n = n;
  h.sweeps = sweeps;
  int64_t rows = n;
  for (size_t i = 0; i < levels.size(); i += 9) {
    Level lv;
    lv.n = rows;
    lv.a = csr_inputs(levels[i], levels[i + 1], levels[i + 2], rows, op, "A");
    lv.p = csr_inputs(levels[i + 3], levels[i + 4], levels[i + 5], rows, op, "P");
    // R's rows come from its indptr, read before csr_inputs checks it.
    TORCH_CHECK(levels[i + 6].dim() == 1, op, ": R indptr must be 1-D");
    lv.nc = levels[i + 6].size(0) - 1;
    TORCH_CHECK(lv.nc >= 0, op, ": R indptr must have at least one entry");
    lv.r = csr_inputs(levels[i + 6], levels[i + 7], levels[i + 8], lv.nc, op, "R");
    rows = lv.nc;
    h.levels.push_back(std::move(lv));
  }
  h.nc = rows;
  TORCH_CHECK(coarse.dim() == 2 && coarse.size(0) == rows && coarse.size(1) == rows &&
              coarse.scalar_type() == at::kDouble && coarse.device().is_cpu(), op,
              ": the coarse inverse must be (", rows, ", ", rows, ") float64 on the CPU, got ",
              coarse.sizes());
  h.coarse = coarse.contiguous();
  TORCH_CHECK(dense.dim() == 1 && dense.scalar_type() == at::kLong && dense.device().is_cpu(),
              op, ": dense must be a 1-D int64 CPU tensor");
  h.dense = dense.contiguous();
  h.k = h.dense.size(0);
  const int64_t* dp = h.dense.data_ptr<int64_t>();
  for (int64_t j = 0; j < h.k; ++j)
    TORCH_CHECK(dp[j] >= 0 && dp[j] < n, op, ": dense row ", dp[j], " outside [0, ", n, ")");
  h.ct = csr_inputs(ct_indptr, ct_indices, ct_data, h.k, op, "C^T");
  TORCH_CHECK(w.dim() == 2 && w.size(0) == n && w.size(1) == h.k &&
              w.scalar_type() == at::kDouble && w.device().is_cpu(), op, ": w must be (", n,
              ", ", h.k, ") float64 on the CPU, got ", w.sizes());
  TORCH_CHECK(s_chol.dim() == 2 && s_chol.size(0) == h.k && s_chol.size(1) == h.k &&
              s_chol.scalar_type() == at::kDouble && s_chol.device().is_cpu(), op,
              ": s_chol must be (", h.k, ", ", h.k, ") float64 on the CPU, got ",
              s_chol.sizes());
  h.w = w.contiguous();
  h.s_chol = s_chol.contiguous();
  const double* sp = h.s_chol.data_ptr<double>();
  for (int64_t j = 0; j < h.k; ++j)
    TORCH_CHECK(sp[j * h.k + j] != 0.0, op, ": s_chol has a zero on its diagonal at ", j);
  return h;
}

// Fields of one V-cycle, allocated once per solve of the Newton step.
struct Work {
  std::vector<std::vector<double>> x, rhs, res;   // per level: n, n_c, n rows
  std::vector<double> ec, b, y;
  explicit Work(const Hierarchy& h) {
    for (const Level& lv : h.levels) {
      x.emplace_back(3 * lv.n);
      res.emplace_back(3 * lv.n);
      rhs.emplace_back(3 * lv.nc);
    }
    ec.resize(3 * h.nc);
    b.resize(3 * h.n);
    y.resize(3 * h.k);
  }
};

// e (n, 3) = one V-cycle from zero for b (n, 3): symmetric_vcycle's operations (forward
// sweeps down, the coarse inverse, backward sweeps up).  e may not alias b.
inline void vcycle(const Hierarchy& h, const double* b, double* e, Work& wk) {
  const size_t nl = h.levels.size();
  const double* rhs = b;
  for (size_t l = 0; l < nl; ++l) {
    const Level& lv = h.levels[l];
    std::fill(wk.x[l].begin(), wk.x[l].end(), 0.0);
    level_down(lv.a, lv.r, lv.n, lv.nc, rhs, wk.x[l].data(), wk.res[l].data(),
               wk.rhs[l].data(), 3, h.sweeps);
    rhs = wk.rhs[l].data();
  }
  // The coarsest level: e_c = coarse rhs (e itself for a single level).
  const int64_t nc = h.nc;
  double* ec = nl ? wk.ec.data() : e;
  const double* ci = h.coarse.data_ptr<double>();
  for (int64_t i = 0; i < nc; ++i) {
    double acc[3] = {0.0, 0.0, 0.0};
    for (int64_t j = 0; j < nc; ++j)
      for (int k = 0; k < 3; ++k) acc[k] += ci[i * nc + j] * rhs[3 * j + k];
    for (int k = 0; k < 3; ++k) ec[3 * i + k] = acc[k];
  }
  // Up: level l's correction into its residual field (free since the way down), the
  // finest level's into e.
  for (size_t l = nl; l-- > 0;) {
    const Level& lv = h.levels[l];
    const double* lb = l ? wk.rhs[l - 1].data() : b;
    double* out = l ? wk.res[l].data() : e;
    level_up(lv.a, lv.p, lv.n, lv.nc, wk.x[l].data(), ec, lb, out, 3, h.sweeps);
    ec = out;
  }
}

// z (n, 3) = AMGPreconditioner.solve(b): the V-cycle on b with the dense rows zeroed,
// then the dense rows' exact Schur correction.  z may not alias b.
inline void solve(const Hierarchy& h, const double* b, double* z, Work& wk) {
  if (h.k == 0) {
    vcycle(h, b, z, wk);
    return;
  }
  const int64_t n = h.n, k = h.k;
  const int64_t* dense = h.dense.data_ptr<int64_t>();
  std::copy(b, b + 3 * n, wk.b.begin());
  for (int64_t j = 0; j < k; ++j)
    for (int c = 0; c < 3; ++c) wk.b[3 * dense[j] + c] = 0.0;
  vcycle(h, wk.b.data(), z, wk);
  double* y = wk.y.data();
  for (int64_t j = 0; j < k; ++j)
    for (int c = 0; c < 3; ++c) wk.b[3 * j + c] = b[3 * dense[j] + c];
  with_index(h.ct, [&](auto* tp, auto* tj) {     // rhs = b[dense] - C^T u
    csr_product(tp, tj, h.ct.data.data_ptr<double>(), z, n, wk.b.data(), y, k, 3,
                Combine::kBaseMinus, "C^T");
  });
  const double* s = h.s_chol.data_ptr<double>();   // y = S^-1 rhs = L^-T L^-1 rhs
  for (int64_t i = 0; i < k; ++i)
    for (int c = 0; c < 3; ++c) {
      double acc = y[3 * i + c];
      for (int64_t j = 0; j < i; ++j) acc -= s[i * k + j] * y[3 * j + c];
      y[3 * i + c] = acc / s[i * k + i];
    }
  for (int64_t i = k; i-- > 0;)
    for (int c = 0; c < 3; ++c) {
      double acc = y[3 * i + c];
      for (int64_t j = i + 1; j < k; ++j) acc -= s[j * k + i] * y[3 * j + c];
      y[3 * i + c] = acc / s[i * k + i];
    }
  const double* w = h.w.data_ptr<double>();       // z -= W y, then z[dense] = y
  for (int64_t r = 0; r < n; ++r)
    for (int c = 0; c < 3; ++c) {
      double acc = 0.0;
      for (int64_t j = 0; j < k; ++j) acc += w[r * k + j] * y[3 * j + c];
      z[3 * r + c] -= acc;
    }
  for (int64_t j = 0; j < k; ++j)
    for (int c = 0; c < 3; ++c) z[3 * dense[j] + c] = y[3 * j + c];
}

}  // namespace amg_cpu
}  // namespace torch_flatten
