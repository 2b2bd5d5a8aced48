// CPU kernel of the per-tet flip-free step (see flip_free_step.h), registered under the
// CPU dispatch key of torch_flatten_C (schema in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "flip_free_step/flip_free_step.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/scalar_tensor.h>
#include <torch/library.h>

#include <limits>
#include <tuple>

#include "common/gather.h"
#include "common/tet_math.h"

namespace torch_flatten {
namespace {

// Tets per parallel task: a mesh below it (a few ms of work) runs on one thread.  On a
// busy machine a preempted worker stalls the join for longer than splitting less
// saves (docs/solver.md, "relax against SLIM").
constexpr int64_t kGrain = 32768;

// The checked inputs as the loops read them: verts and direction of one floating dtype
// (flip_free_step_inputs), and tets, all contiguous.
std::tuple<at::Tensor, at::Tensor, at::Tensor> step_inputs(const at::Tensor& verts,
                                                           const at::Tensor& direction,
                                                           const at::Tensor& tets) {
  auto [v, d] = flip_free_step_inputs(verts, direction, tets);
  return {v.contiguous(), d.contiguous(), tets.contiguous()};
}

// The edge matrices of tet t in float64: a of the positions x, b of the direction p.
template <typename scalar_t>
inline void step_edges(const scalar_t* x, const scalar_t* p, const int64_t* t, double a[3][3],
                       double b[3][3]) {
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) {
      a[i][j] = static_cast<double>(x[3 * t[j + 1] + i]) - static_cast<double>(x[3 * t[0] + i]);
      b[i][j] = static_cast<double>(p[3 * t[j + 1] + i]) - static_cast<double>(p[3 * t[0] + i]);
    }
}

at::Tensor flip_free_step_cpu(const at::Tensor& verts_, const at::Tensor& direction_,
                              const at::Tensor& tets_) {
  at::Tensor verts, direction, tets;
  std::tie(verts, direction, tets) = step_inputs(verts_, direction_, tets_);
  const int64_t n_tets = tets.size(0), n_verts = verts.size(0);
  auto out = at::empty({n_tets}, verts.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(verts.scalar_type(), "flip_free_step_cpu", [&] {
    const scalar_t* x = verts.data_ptr<scalar_t>();
    const scalar_t* p = direction.data_ptr<scalar_t>();
    const int64_t* tp = tets.data_ptr<int64_t>();
    double* o = out.data_ptr<double>();
    at::parallel_for(0, n_tets, kGrain, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t* t = tp + 4 * k;
        check_tet_indices(t, n_verts, k);
        double a[3][3], b[3][3];
        step_edges(x, p, t, a, b);
        o[k] = tet::flip_free_step_of(a, b);
      }
    });
  });
  return out;
}

// The least flip_free_step over the tets (inf for none), without the cubic's root where
// flip_free_root_above shows that the tet's step exceeds the least one found so far (on the
// family meshes' Newton directions 0.1–26 % of the tets needed it).  The least of the
// computed steps is the same number whatever the order or the split into tasks, so the
// result is the one flip_free_step(...).amin() gives.
at::Tensor flip_free_step_min_cpu(const at::Tensor& verts_, const at::Tensor& direction_,
                                  const at::Tensor& tets_) {
  at::Tensor verts, direction, tets;
  std::tie(verts, direction, tets) = step_inputs(verts_, direction_, tets_);
  const int64_t n_tets = tets.size(0), n_verts = verts.size(0);
  constexpr double kInf = std::numeric_limits<double>::infinity();
  double least = kInf;
  AT_DISPATCH_FLOATING_TYPES(verts.scalar_type(), "flip_free_step_min_cpu", [&] {
    const scalar_t* x = verts.data_ptr<scalar_t>();
    const scalar_t* p = direction.data_ptr<scalar_t>();
    const int64_t* tp = tets.data_ptr<int64_t>();
    least = at::parallel_reduce(
        0, n_tets, kGrain, kInf,
        [&](int64_t k0, int64_t k1, double m) {
          for (int64_t k = k0; k < k1; ++k) {
            const int64_t* t = tp + 4 * k;
            check_tet_indices(t, n_verts, k);
            if (m == 0.0) continue;  // no step is below 0: only the indices are left
            double a[3][3], b[3][3], c[3];
            step_edges(x, p, t, a, b);
            if (!tet::flip_free_cubic(a, b, c)) {
              m = 0.0;
            } else if (!tet::flip_free_root_above(c, m)) {
              const double s = tet::flip_free_root(c);
              if (s < m) m = s;
            }
          }
          return m;
        },
        [](double a, double b) { return a < b ? a : b; });
  });
  return at::scalar_tensor(least, verts.options().dtype(at::kDouble));
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("flip_free_step", &torch_flatten::flip_free_step_cpu);
  m.impl("flip_free_step_min", &torch_flatten::flip_free_step_min_cpu);
}
