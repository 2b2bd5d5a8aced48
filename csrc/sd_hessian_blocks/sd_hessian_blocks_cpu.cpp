// CPU kernel of sd_hessian_blocks (see sd_hessian_blocks.h), registered under the CPU
// dispatch key of torch_flatten_C (schema in ext.cpp).
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_hessian_blocks/sd_hessian_blocks.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cstdint>

#include "sd_hessian_vector/sd_hessian_vector.h"  // check_frame_tensors

namespace torch_flatten {
namespace {

constexpr const char* kOp = "sd_hessian_blocks";
constexpr int64_t kGrain = 256;

// The block of one tet (see sd_hessian_blocks.h) into h (144, row-major).
template <typename T>
void block_of(const T* u, const T* rv, const T* ls, const T* la, T* h) {
  T w[4][3];
  for (int j = 0; j < 3; ++j) {
    w[1][j] = rv[j];
    w[2][j] = rv[3 + j];
    w[3][j] = rv[6 + j];
    w[0][j] = -(rv[j] + rv[3 + j] + rv[6 + j]);
  }
  T b[9][12], c[9][12];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      for (int v = 0; v < 4; ++v)
        for (int a = 0; a < 3; ++a) b[3 * i + j][3 * v + a] = u[3 * a + i] * w[v][j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const int m = 3 * i + j, mt = 3 * j + i;
      const T ld = T(0.5) * (ls[m] + la[m]), lo = T(0.5) * (ls[m] - la[m]);
      for (int q = 0; q < 12; ++q) c[m][q] = ld * b[m][q] + lo * b[mt][q];
    }
  for (int p = 0; p < 12; ++p)
    for (int q = p; q < 12; ++q) {
      T acc = T(0);
      for (int m = 0; m < 9; ++m) acc += b[m][p] * c[m][q];
      h[12 * p + q] = acc;
      h[12 * q + p] = acc;
    }
}

at::Tensor sd_hessian_blocks_cpu(const at::Tensor& u_, const at::Tensor& rv_,
                                 const at::Tensor& ls_, const at::Tensor& la_) {
  TORCH_CHECK(u_.scalar_type() == at::kFloat || u_.scalar_type() == at::kDouble, kOp,
              ": u must be float32 or float64, got ", u_.scalar_type());
  TORCH_CHECK(u_.device().is_cpu(), kOp, ": u must be on the CPU");
  TORCH_CHECK(u_.dim() == 3, kOp, ": u must be (K, 3, 3), got ", u_.sizes());
  check_frame_tensors(u_, rv_, ls_, la_, u_.size(0), u_, "u", kOp);
  auto u = u_.contiguous();
  auto rv = rv_.contiguous();
  auto ls = ls_.contiguous();
  auto la = la_.contiguous();
  const int64_t n_tets = u.size(0);
  auto out = at::empty({n_tets, 12, 12}, u.options());
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "sd_hessian_blocks_cpu", [&] {
    const scalar_t* up = u.data_ptr<scalar_t>();
    const scalar_t* rp = rv.data_ptr<scalar_t>();
    const scalar_t* sp = ls.data_ptr<scalar_t>();
    const scalar_t* ap = la.data_ptr<scalar_t>();
    scalar_t* hp = out.data_ptr<scalar_t>();
    at::parallel_for(0, n_tets, kGrain, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k)
        block_of(up + 9 * k, rp + 9 * k, sp + 9 * k, ap + 9 * k, hp + 144 * k);
    });
  });
  return out;
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("sd_hessian_blocks", &torch_flatten::sd_hessian_blocks_cpu);
}
