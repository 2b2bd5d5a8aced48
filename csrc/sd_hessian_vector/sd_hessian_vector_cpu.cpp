// CPU kernel of the projected symmetric Dirichlet Hessian-vector product (see
// sd_hessian_vector.h), registered under the CPU dispatch key of torch_flatten_C (schema in
// ext.cpp).  One pass over the tets on one thread, in blocks of kLanes tets held in lane
// arrays (the per-tet 3x3 algebra, vectorised across the lanes), each tet adding its
// corners to its vertices in tet order (sd_hessian_vector_cpu.h).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_hessian_vector/sd_hessian_vector.h"

#include <ATen/Dispatch.h>
#include <torch/library.h>
#include <ATen/ops/empty.h>

#include "sd_hessian_vector/sd_hessian_vector_cpu.h"

namespace torch_flatten {
namespace {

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
    const T* frames[4] = {u.data_ptr<T>(), rv.data_ptr<T>(), ls.data_ptr<T>(), la.data_ptr<T>()};
    hvp_cpu::apply<T, true>(v.data_ptr<T>(), tets.data_ptr<int64_t>(), frames, n_tets,
                            n_verts, out.data_ptr<T>());
  });
  return out;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("sd_hessian_vector", &torch_flatten::sd_hessian_vector_cpu);
}
