// CPU kernel of ldl_factor (see ldl_factor.h), registered under the CPU dispatch key of
// torch_flatten_C (schema in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "ldl_factor/ldl_factor.h"

#include <ATen/ops/empty.h>
#include <ATen/ops/scalar_tensor.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <tuple>
#include <vector>

#include "common/csr.h"
#include "lu_solve/lu_solve_cpu.h"  // lu_cpu::permutation

namespace torch_flatten {
namespace {

constexpr const char* kOp = "ldl_factor";

using Factor = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor,
                          at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

// The upper triangle of Q A Q^T by columns: column k holds (i, a) with i <= k.
struct Upper {
  std::vector<int64_t> p, i;
  std::vector<double> x;
};

template <typename index_t>
Upper permuted_upper(const index_t* ap, const index_t* aj, const double* ax, int64_t n,
                     const int64_t* order, const std::vector<int64_t>& inv) {
  Upper u;
  u.p.assign(n + 1, 0);
  for (int64_t k = 0; k < n; ++k) {
    const int64_t row = order[k];
    for (index_t jj = ap[row]; jj < ap[row + 1]; ++jj) {
      const int64_t j = aj[jj];
      TORCH_CHECK(j >= 0 && j < n, kOp, ": column index ", j, " outside [0, ", n, ")");
      if (inv[j] <= k) ++u.p[k + 1];
    }
  }
  for (int64_t k = 0; k < n; ++k) u.p[k + 1] += u.p[k];
  u.i.resize(u.p[n]);
  u.x.resize(u.p[n]);
  for (int64_t k = 0; k < n; ++k) {
    int64_t q = u.p[k];
    const int64_t row = order[k];
    for (index_t jj = ap[row]; jj < ap[row + 1]; ++jj) {
      const int64_t i = inv[aj[jj]];
      if (i <= k) {
        u.i[q] = i;
        u.x[q++] = ax[jj];
      }
    }
  }
  return u;
}

template <typename out_t>
at::Tensor index_tensor(const std::vector<int64_t>& v, at::ScalarType dtype) {
  auto t = at::empty({static_cast<int64_t>(v.size())}, at::TensorOptions().dtype(dtype));
  out_t* p = t.data_ptr<out_t>();
  for (size_t k = 0; k < v.size(); ++k) p[k] = static_cast<out_t>(v[k]);
  return t;
}

at::Tensor double_tensor(const std::vector<double>& v) {
  auto t = at::empty({static_cast<int64_t>(v.size())},
                     at::TensorOptions().dtype(at::kDouble));
  std::copy(v.begin(), v.end(), t.data_ptr<double>());
  return t;
}

Factor ldl_factor_cpu(const at::Tensor& indptr, const at::Tensor& indices,
                      const at::Tensor& data, const at::Tensor& order_) {
  const int64_t n = indptr.size(0) - 1;
  const Csr a = csr_inputs(indptr, indices, data, n, kOp, "A");
  const at::Tensor order_t = lu_cpu::permutation(order_, n, kOp, "order");
  const int64_t* order = order_t.data_ptr<int64_t>();
  std::vector<int64_t> inv(n);
  for (int64_t k = 0; k < n; ++k) inv[order[k]] = k;
  Upper up;
  with_index(a, [&](auto* ap, auto* aj) {
    up = permuted_upper(ap, aj, a.data.data_ptr<double>(), n, order, inv);
  });

  // Elimination tree and column counts of L.
  std::vector<int64_t> parent(n), flag(n, -1), lnz(n, 0);
  for (int64_t k = 0; k < n; ++k) {
    parent[k] = -1;
    flag[k] = k;
    for (int64_t q = up.p[k]; q < up.p[k + 1]; ++q) {
      for (int64_t j = up.i[q]; flag[j] != k; j = parent[j]) {
        if (parent[j] == -1) parent[j] = k;
        ++lnz[j];
        flag[j] = k;
      }
    }
  }
  std::vector<int64_t> lp(n + 1, 0);
  for (int64_t k = 0; k < n; ++k) lp[k + 1] = lp[k] + lnz[k];
  const int64_t nnz = lp[n];

  // Numeric: row k of L from the sparse triangular solve with the rows above it, its
  // pattern the reach of column k's entries in the elimination tree, in topological order.
  std::vector<int64_t> li(nnz), pattern(n);
  std::vector<double> lx(nnz), d(n), y(n, 0.0);
  int64_t info = -1;
  std::fill(lnz.begin(), lnz.end(), 0);
  std::fill(flag.begin(), flag.end(), -1);
  for (int64_t k = 0; k < n && info < 0; ++k) {
    int64_t top = n;
    flag[k] = k;
    for (int64_t q = up.p[k]; q < up.p[k + 1]; ++q) {
      int64_t i = up.i[q];
      y[i] += up.x[q];
      int64_t len = 0;
      for (; flag[i] != k; i = parent[i]) {
        pattern[len++] = i;
        flag[i] = k;
      }
      while (len > 0) pattern[--top] = pattern[--len];
    }
    double dk = y[k];
    y[k] = 0.0;
    for (; top < n; ++top) {
      const int64_t i = pattern[top];
      const double yi = y[i];
      y[i] = 0.0;
      const int64_t end = lp[i] + lnz[i];
      for (int64_t q = lp[i]; q < end; ++q) y[li[q]] -= lx[q] * yi;
      const double lki = yi / d[i];
      dk -= lki * yi;
      li[end] = k;
      lx[end] = lki;
      ++lnz[i];
    }
    d[k] = dk;
    if (!(dk > 0) || !std::isfinite(dk)) info = k;
  }

  // L by columns is U's pattern by rows: U = D L^T.  L by rows is its transpose.
  std::vector<double> ux(nnz);
  for (int64_t i = 0; i < n; ++i)
    for (int64_t q = lp[i]; q < lp[i + 1]; ++q) ux[q] = d[i] * lx[q];
  std::vector<int64_t> rp(n + 1, 0), rj(nnz);
  std::vector<double> rx(nnz);
  for (int64_t q = 0; q < nnz; ++q) ++rp[li[q] + 1];
  for (int64_t k = 0; k < n; ++k) rp[k + 1] += rp[k];
  std::vector<int64_t> next(rp.begin(), rp.end() - 1);
  for (int64_t i = 0; i < n; ++i)
    for (int64_t q = lp[i]; q < lp[i + 1]; ++q) {
      const int64_t r = next[li[q]]++;
      rj[r] = i;
      rx[r] = lx[q];
    }
  const bool small = nnz < std::numeric_limits<int32_t>::max() &&
                     n < std::numeric_limits<int32_t>::max();
  const auto dtype = small ? at::kInt : at::kLong;
  auto idx = [&](const std::vector<int64_t>& v) {
    return small ? index_tensor<int32_t>(v, dtype) : index_tensor<int64_t>(v, dtype);
  };
  return {idx(rp), idx(rj), double_tensor(rx), idx(lp), idx(li), double_tensor(ux),
          double_tensor(d), index_tensor<int64_t>(inv, at::kLong),
          index_tensor<int64_t>(inv, at::kLong),
          at::scalar_tensor(static_cast<double>(info), at::TensorOptions().dtype(at::kLong))};
}

// Nested dissection by breadth-first level structures (George's automatic nested
// dissection): a connected part of the graph is split at the middle level of a BFS from a
// far vertex (found by BFS from the last vertex of the previous BFS, twice); the separator is that level's vertices
// that touch the next level.  The two sides are ordered first, recursively, the
// separator last; parts of at most `leaf` vertices keep their BFS order.  On the tet
// meshes' Laplacians the fill of L is within about 7 % of SuperLU's minimum degree.
class Dissection {
 public:
  template <typename index_t>
  Dissection(const index_t* ap, const index_t* aj, int64_t n, const std::vector<char>& skip,
             int64_t leaf)
      : leaf_(leaf), part_(n, kDone), level_(n, -1) {
    adj_p_.assign(n + 1, 0);
    for (int64_t i = 0; i < n; ++i) {
      if (skip[i]) continue;
      for (index_t jj = ap[i]; jj < ap[i + 1]; ++jj) {
        const int64_t j = aj[jj];
        TORCH_CHECK(j >= 0 && j < n, "nd_order: column index ", j, " outside [0, ", n, ")");
        if (j != i && !skip[j]) ++adj_p_[i + 1];
      }
    }
    for (int64_t i = 0; i < n; ++i) adj_p_[i + 1] += adj_p_[i];
    adj_j_.resize(adj_p_[n]);
    for (int64_t i = 0, q = 0; i < n; ++i) {
      if (skip[i]) continue;
      for (index_t jj = ap[i]; jj < ap[i + 1]; ++jj) {
        const int64_t j = aj[jj];
        if (j != i && !skip[j]) adj_j_[q++] = j;
      }
    }
  }

  // Appends the order of the vertices `verts` (one part, maybe disconnected) to `out`.
  void order(const std::vector<int64_t>& verts, std::vector<int64_t>& out) {
    const int64_t id = next_id_++;
    for (int64_t v : verts) part_[v] = id;
    for (int64_t start : verts) {
      if (part_[start] != id) continue;          // ordered with an earlier component
      std::vector<int64_t> comp = bfs(start, id);
      dissect(comp, out);
    }
  }

 private:
  // BFS from `root` over part `id`, the levels in level_; moves the vertices it reaches
  // to a new part and returns them in visit order.
  std::vector<int64_t> bfs(int64_t root, int64_t id) {
    const int64_t mine = next_id_++;
    std::vector<int64_t> seen{root};
    part_[root] = mine;
    level_[root] = 0;
    for (size_t h = 0; h < seen.size(); ++h) {
      const int64_t v = seen[h];
      for (int64_t q = adj_p_[v]; q < adj_p_[v + 1]; ++q) {
        const int64_t w = adj_j_[q];
        if (part_[w] == id) {
          part_[w] = mine;
          level_[w] = level_[v] + 1;
          seen.push_back(w);
        }
      }
    }
    return seen;
  }

  // `comp`: a connected part in BFS order (its own part id).
  void dissect(std::vector<int64_t>& comp, std::vector<int64_t>& out) {
    if (static_cast<int64_t>(comp.size()) > leaf_)    // again, twice, from a far vertex
      for (int pass = 0; pass < 2; ++pass) comp = bfs(comp.back(), part_[comp.back()]);
    const int64_t depth = level_[comp.back()];
    if (static_cast<int64_t>(comp.size()) <= leaf_ || depth < 2) {
      for (int64_t v : comp) {
        out.push_back(v);
        part_[v] = kDone;
      }
      return;
    }
    const int64_t id = part_[comp[0]];
    const int64_t mid = std::max<int64_t>(1, std::min<int64_t>(depth - 1,
                                                               level_[comp[comp.size() / 2]]));
    std::vector<int64_t> near, far, sep;
    for (int64_t v : comp) {
      const int64_t l = level_[v];
      if (l != mid) {
        (l < mid ? near : far).push_back(v);
        continue;
      }
      bool touches = false;
      for (int64_t q = adj_p_[v]; q < adj_p_[v + 1] && !touches; ++q) {
        const int64_t w = adj_j_[q];
        touches = part_[w] == id && level_[w] == mid + 1;
      }
      (touches ? sep : near).push_back(v);
    }
    for (int64_t v : sep) part_[v] = kDone;     // cut: the two sides no longer touch
    order(near, out);
    order(far, out);
    for (int64_t v : sep) out.push_back(v);
  }

  static constexpr int64_t kDone = -1;
  int64_t leaf_, next_id_ = 0;
  std::vector<int64_t> adj_p_, adj_j_, part_, level_;
};

at::Tensor nd_order_cpu(const at::Tensor& indptr, const at::Tensor& indices,
                        const at::Tensor& last_, int64_t leaf) {
  const char* op = "nd_order";
  const int64_t n = indptr.size(0) - 1;
  TORCH_CHECK(indptr.dim() == 1 && n >= 0, op, ": indptr must be 1-D with rows + 1 entries");
  TORCH_CHECK(indptr.scalar_type() == at::kInt || indptr.scalar_type() == at::kLong, op,
              ": indptr must be int32 or int64");
  TORCH_CHECK(indices.scalar_type() == indptr.scalar_type() && indices.dim() == 1, op,
              ": indices must be 1-D of the dtype of indptr");
  TORCH_CHECK(indptr.device().is_cpu() && indices.device().is_cpu() && last_.device().is_cpu(),
              op, ": all tensors must be on the CPU");
  TORCH_CHECK(last_.dim() == 1 && last_.scalar_type() == at::kLong, op,
              ": last must be a 1-D int64 tensor");
  TORCH_CHECK(leaf >= 1, op, ": leaf must be >= 1, got ", leaf);
  auto last = last_.contiguous();
  const int64_t* lp = last.data_ptr<int64_t>();
  std::vector<char> skip(n, 0);
  for (int64_t k = 0; k < last.size(0); ++k) {
    TORCH_CHECK(lp[k] >= 0 && lp[k] < n && !skip[lp[k]], op, ": last has ", lp[k],
                ", outside [0, ", n, ") or repeated");
    skip[lp[k]] = 1;
  }
  std::vector<int64_t> out;
  out.reserve(n);
  Csr m{indptr.contiguous(), indices.contiguous(), at::Tensor()};
  if (m.indptr.scalar_type() == at::kInt) {
    check_indptr<int32_t>(m.indptr, m.indices.size(0), op, "A");
  } else {
    check_indptr<int64_t>(m.indptr, m.indices.size(0), op, "A");
  }
  with_index(m, [&](auto* ap, auto* aj) {
    Dissection nd(ap, aj, n, skip, leaf);
    std::vector<int64_t> all;
    all.reserve(n);
    for (int64_t i = 0; i < n; ++i)
      if (!skip[i]) all.push_back(i);
    nd.order(all, out);
  });
  for (int64_t k = 0; k < last.size(0); ++k) out.push_back(lp[k]);
  return index_tensor<int64_t>(out, at::kLong);
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("ldl_factor", &torch_flatten::ldl_factor_cpu);
  m.impl("nd_order", &torch_flatten::nd_order_cpu);
}
