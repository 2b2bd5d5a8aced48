// CPU kernels of the symmetric Dirichlet density (see sd_density.h for shapes), registered
// under the CPU dispatch key of torch_flatten_C (schemas in ext.cpp).
// One pass per tet with at::parallel_for; deterministic gathers and reductions.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include "sd_density/sd_density.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/scalar_tensor.h>
#include <torch/library.h>

#include <tuple>
#include <vector>

#include "common/gather.h"
#include "common/tet_math.h"

namespace torch_flatten {
namespace {

// Tets per parallel task: a mesh below it (a few ms of work) runs on one thread.  On a
// busy machine a preempted worker stalls the join for longer than splitting less
// saves (docs/solver.md, "relax against SLIM").
constexpr int64_t kGrain = 32768;
constexpr int64_t kEnergyChunk = 4096;   // fixed reduction chunk (determinism)

template <typename scalar_t>
inline void load3x3(const scalar_t* p, scalar_t r[3][3]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r[i][j] = p[3 * i + j];
}

// Per-tet weighted corner gradients into buf (K, 4, 3); if partial != nullptr also
// sum_{w_k != 0} w_k D_k per fixed chunk of kEnergyChunk tets into partial[chunk].
template <typename scalar_t>
void corner_grads_kernel(const scalar_t* x, const int64_t* tets, const scalar_t* rinv,
                         const scalar_t* w, int64_t n_tets, int64_t n_verts, scalar_t* buf,
                         double* partial) {
  const int64_t n_chunks = (n_tets + kEnergyChunk - 1) / kEnergyChunk;
  at::parallel_for(0, n_chunks, kGrain / kEnergyChunk, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      const int64_t k0 = c * kEnergyChunk, k1 = std::min(n_tets, k0 + kEnergyChunk);
      double acc = 0.0;
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t* t = tets + 4 * k;
        check_tet_indices(t, n_verts, k);
        scalar_t e[3][3], r[3][3], g[4][3];
        tet::edge_matrix(x, t, e);
        load3x3(rinv + 9 * k, r);
        const scalar_t wk = w[k];
        const scalar_t d = tet::sd_corner_grads(e, r, wk, g);
        scalar_t* b = buf + 12 * k;
        for (int a = 0; a < 4; ++a)
          for (int i = 0; i < 3; ++i) b[3 * a + i] = g[a][i];
        if (wk != scalar_t(0)) acc += static_cast<double>(wk) * static_cast<double>(d);
      }
      if (partial != nullptr) partial[c] = acc;
    }
  });
}

struct Contig {
  at::Tensor verts, tets, rest_inv;
};

Contig contig(const at::Tensor& verts, const at::Tensor& tets, const at::Tensor& rest_inv) {
  return {verts.contiguous(), tets.contiguous(), rest_inv.contiguous()};
}

at::Tensor sd_density_cpu(const at::Tensor& verts_, const at::Tensor& tets_,
                          const at::Tensor& rest_inv_) {
  check_sd_args(verts_, tets_, rest_inv_, nullptr, "sd_density");
  auto in = contig(verts_, tets_, rest_inv_);
  const int64_t n_tets = in.tets.size(0), n_verts = in.verts.size(0);
  auto out = at::empty({n_tets}, in.verts.options());
  AT_DISPATCH_FLOATING_TYPES(in.verts.scalar_type(), "sd_density_cpu", [&] {
    const scalar_t* x = in.verts.data_ptr<scalar_t>();
    const scalar_t* rinv = in.rest_inv.data_ptr<scalar_t>();
    const int64_t* tets = in.tets.data_ptr<int64_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    at::parallel_for(0, n_tets, kGrain, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t* t = tets + 4 * k;
        check_tet_indices(t, n_verts, k);
        scalar_t e[3][3], r[3][3];
        tet::edge_matrix(x, t, e);
        load3x3(rinv + 9 * k, r);
        o[k] = tet::sd_density_of(e, r);
      }
    });
  });
  return out;
}

at::Tensor sd_density_backward_cpu(const at::Tensor& grad_density, const at::Tensor& verts_,
                                   const at::Tensor& tets_, const at::Tensor& rest_inv_) {
  check_sd_args(verts_, tets_, rest_inv_, &grad_density, "sd_density_backward");
  auto in = contig(verts_, tets_, rest_inv_);
  auto gd = grad_density.contiguous();
  const int64_t n_tets = in.tets.size(0), n_verts = in.verts.size(0);
  auto out = at::empty({n_verts, 3}, in.verts.options());
  AT_DISPATCH_FLOATING_TYPES(in.verts.scalar_type(), "sd_density_backward_cpu", [&] {
    auto buf = at::empty({n_tets, 4, 3}, in.verts.options());
    corner_grads_kernel<scalar_t>(in.verts.data_ptr<scalar_t>(), in.tets.data_ptr<int64_t>(),
                                  in.rest_inv.data_ptr<scalar_t>(), gd.data_ptr<scalar_t>(),
                                  n_tets, n_verts, buf.data_ptr<scalar_t>(), nullptr);
    gather_corner_grads<scalar_t>(buf.data_ptr<scalar_t>(), in.tets.data_ptr<int64_t>(),
                                  n_tets, n_verts, out.data_ptr<scalar_t>());
  });
  return out;
}

at::Tensor sd_energy_fused_cpu(const at::Tensor& verts_, const at::Tensor& tets_,
                               const at::Tensor& rest_inv_, const at::Tensor& weights) {
  check_sd_args(verts_, tets_, rest_inv_, &weights, "sd_energy_fused");
  auto in = contig(verts_, tets_, rest_inv_);
  auto w = weights.contiguous();
  const int64_t n_tets = in.tets.size(0), n_verts = in.verts.size(0);
  const int64_t n_chunks = (n_tets + kEnergyChunk - 1) / kEnergyChunk;
  std::vector<double> partial(static_cast<size_t>(n_chunks), 0.0);
  AT_DISPATCH_FLOATING_TYPES(in.verts.scalar_type(), "sd_energy_fused_cpu", [&] {
    const scalar_t* x = in.verts.data_ptr<scalar_t>();
    const scalar_t* rinv = in.rest_inv.data_ptr<scalar_t>();
    const scalar_t* wp = w.data_ptr<scalar_t>();
    const int64_t* tets = in.tets.data_ptr<int64_t>();
    at::parallel_for(0, n_chunks, kGrain / kEnergyChunk, [&](int64_t c0, int64_t c1) {
      for (int64_t c = c0; c < c1; ++c) {
        const int64_t k0 = c * kEnergyChunk, k1 = std::min(n_tets, k0 + kEnergyChunk);
        double acc = 0.0;
        for (int64_t k = k0; k < k1; ++k) {
          const scalar_t wk = wp[k];
          if (wk == scalar_t(0)) continue;
          const int64_t* t = tets + 4 * k;
          check_tet_indices(t, n_verts, k);
          scalar_t e[3][3], r[3][3];
          tet::edge_matrix(x, t, e);
          load3x3(rinv + 9 * k, r);
          acc += static_cast<double>(wk) * static_cast<double>(tet::sd_density_of(e, r));
        }
        partial[c] = acc;
      }
    });
  });
  double total = 0.0;
  for (double p : partial) total += p;  // fixed order
  return at::scalar_tensor(total, in.verts.options());
}

std::tuple<at::Tensor, at::Tensor> sd_energy_and_grad_cpu(const at::Tensor& verts_,
                                                          const at::Tensor& tets_,
                                                          const at::Tensor& rest_inv_,
                                                          const at::Tensor& weights) {
  check_sd_args(verts_, tets_, rest_inv_, &weights, "sd_energy_and_grad");
  auto in = contig(verts_, tets_, rest_inv_);
  auto w = weights.contiguous();
  const int64_t n_tets = in.tets.size(0), n_verts = in.verts.size(0);
  const int64_t n_chunks = (n_tets + kEnergyChunk - 1) / kEnergyChunk;
  std::vector<double> partial(static_cast<size_t>(n_chunks), 0.0);
  auto grad = at::empty({n_verts, 3}, in.verts.options());
  AT_DISPATCH_FLOATING_TYPES(in.verts.scalar_type(), "sd_energy_and_grad_cpu", [&] {
    auto buf = at::empty({n_tets, 4, 3}, in.verts.options());
    corner_grads_kernel<scalar_t>(in.verts.data_ptr<scalar_t>(), in.tets.data_ptr<int64_t>(),
                                  in.rest_inv.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(),
                                  n_tets, n_verts, buf.data_ptr<scalar_t>(), partial.data());
    gather_corner_grads<scalar_t>(buf.data_ptr<scalar_t>(), in.tets.data_ptr<int64_t>(),
                                  n_tets, n_verts, grad.data_ptr<scalar_t>());
  });
  double total = 0.0;
  for (double p : partial) total += p;
  return {at::scalar_tensor(total, in.verts.options()), grad};
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("sd_density", &torch_flatten::sd_density_cpu);
  m.impl("sd_density_backward", &torch_flatten::sd_density_backward_cpu);
  m.impl("sd_energy_fused", &torch_flatten::sd_energy_fused_cpu);
  m.impl("sd_energy_and_grad", &torch_flatten::sd_energy_and_grad_cpu);
}
