// CPU kernels of one multigrid level (see amg_vcycle.h), registered under the CPU
// dispatch key of torch_flatten_C (schemas in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "amg_vcycle/amg_vcycle.h"
#include "amg_vcycle/amg_vcycle_cpu.h"

#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <cstdint>
#include <tuple>

namespace torch_flatten {
namespace {

constexpr const char* kOp = "amg_vcycle";

std::tuple<at::Tensor, at::Tensor> amg_smooth_down_cpu(
    const at::Tensor& a_indptr, const at::Tensor& a_indices, const at::Tensor& a_data,
    const at::Tensor& r_indptr, const at::Tensor& r_indices, const at::Tensor& r_data,
    const at::Tensor& b_, int64_t sweeps) {
  const int64_t n = a_indptr.size(0) - 1;
  check_field(b_, n, kOp, "b");
  TORCH_CHECK(b_.size(1) <= 16, "amg_vcycle: at most 16 columns, got ", b_.size(1));
  TORCH_CHECK(sweeps >= 0, "amg_vcycle: sweeps must be >= 0");
  const int64_t nc = r_indptr.size(0) - 1, q = b_.size(1);
  const Csr a = csr_inputs(a_indptr, a_indices, a_data, n, kOp, "A");
  const Csr r = csr_inputs(r_indptr, r_indices, r_data, nc, kOp, "R");
  auto b = b_.contiguous();
  auto x = at::zeros({n, q}, b.options());
  auto res = at::empty({n, q}, b.options());
  auto rc = at::empty({nc, q}, b.options());
  amg_cpu::level_down(a, r, n, nc, b.data_ptr<double>(), x.data_ptr<double>(),
                      res.data_ptr<double>(), rc.data_ptr<double>(), q, sweeps);
  return {x, rc};
}

at::Tensor amg_smooth_up_cpu(const at::Tensor& a_indptr, const at::Tensor& a_indices,
                             const at::Tensor& a_data, const at::Tensor& p_indptr,
                             const at::Tensor& p_indices, const at::Tensor& p_data,
                             const at::Tensor& x_, const at::Tensor& e_, const at::Tensor& b_,
                             int64_t sweeps) {
  const int64_t n = a_indptr.size(0) - 1;
  check_field(x_, n, kOp, "x");
  check_field(b_, n, kOp, "b");
  const int64_t q = x_.size(1);
  TORCH_CHECK(b_.size(1) == q && e_.dim() == 2 && e_.size(1) == q, "amg_vcycle: x, e and b "
              "must have the same number of columns");
  TORCH_CHECK(q <= 16, "amg_vcycle: at most 16 columns, got ", q);
  TORCH_CHECK(sweeps >= 0, "amg_vcycle: sweeps must be >= 0");
  const int64_t nc = e_.size(0);
  check_field(e_, nc, kOp, "e");
  const Csr a = csr_inputs(a_indptr, a_indices, a_data, n, kOp, "A");
  const Csr p = csr_inputs(p_indptr, p_indices, p_data, n, kOp, "P");
  auto x0 = x_.contiguous(), e = e_.contiguous(), b = b_.contiguous();
  auto x = at::empty({n, q}, b.options());
  amg_cpu::level_up(a, p, n, nc, x0.data_ptr<double>(), e.data_ptr<double>(),
                    b.data_ptr<double>(), x.data_ptr<double>(), q, sweeps);
  return x;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("amg_smooth_down", &torch_flatten::amg_smooth_down_cpu);
  m.impl("amg_smooth_up", &torch_flatten::amg_smooth_up_cpu);
}
