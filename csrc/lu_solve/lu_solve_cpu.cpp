// CPU kernel of lu_solve (see lu_solve.h), registered under the CPU dispatch key of
// torch_flatten_C (schema in ext.cpp); the substitution is lu_solve_cpu.h's.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "lu_solve/lu_solve.h"

#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cstdint>
#include <vector>

#include "lu_solve/lu_solve_cpu.h"

namespace torch_flatten {
namespace {

constexpr const char* kOp = "lu_solve";

at::Tensor lu_solve_cpu(const at::Tensor& l_indptr, const at::Tensor& l_indices,
                        const at::Tensor& l_data, const at::Tensor& u_indptr,
                        const at::Tensor& u_indices, const at::Tensor& u_data,
                        const at::Tensor& u_diag, const at::Tensor& perm_r,
                        const at::Tensor& perm_c, const at::Tensor& b_) {
  const int64_t n = l_indptr.size(0) - 1;
  check_field(b_, n, kOp, "b");
  const int64_t q = b_.size(1);
  TORCH_CHECK(q <= 16, kOp, ": at most 16 columns, got ", q);
  const lu_cpu::Factor f = lu_cpu::factor_inputs(l_indptr, l_indices, l_data, u_indptr,
                                                 u_indices, u_data, u_diag, perm_r, perm_c,
                                                 kOp);
  auto b = b_.contiguous();
  std::vector<double> w(n * q);
  auto x = at::empty({n, q}, b.options());
  lu_cpu::solve(f, b.data_ptr<double>(), x.data_ptr<double>(), w.data(), q);
  return x;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("lu_solve", &torch_flatten::lu_solve_cpu);
}
