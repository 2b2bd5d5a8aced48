// Deterministic per-vertex gather of per-(tet, corner) contributions on CPU.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/Parallel.h>
#include <algorithm>
#include <cstdint>

namespace torch_flatten {

// out[v] = sum over (k, c) with tets[k, c] == v of buf[k, c], summed in increasing (k, c)
// order, for every vertex v (out is (N, 3), zero where no tet touches v).
//
// The vertices are split into P contiguous ranges, one per task; each task scans all tet
// indices in order and adds the entries of its own range.  The summation order of every
// vertex is the tet order whatever P or the thread count, so the result is bitwise
// reproducible (and equal to a serial index_add_ in that order).  Each task reads the 4K
// indices once; P is capped so the redundant index reads stay small beside the kernel,
// and is 1 below 32768 tets, the kernels' grain (a preempted task stalls the join).
template <typename scalar_t>
void gather_corner_grads(const scalar_t* buf, const int64_t* tets, int64_t n_tets,
                         int64_t n_verts, scalar_t* out) {
  if (n_verts == 0) return;
  std::fill(out, out + 3 * n_verts, scalar_t(0));
  if (n_tets == 0) return;
  const int64_t n_entries = 4 * n_tets;
  int64_t parts = std::min<int64_t>(at::get_num_threads(), 8);
  parts = std::max<int64_t>(1, std::min(parts, (n_entries + 4 * 32768 - 1) / (4 * 32768)));
  at::parallel_for(0, parts, 1, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      const int64_t v0 = n_verts * p / parts, v1 = n_verts * (p + 1) / parts;
      const uint64_t span = static_cast<uint64_t>(v1 - v0);
      for (int64_t e = 0; e < n_entries; ++e) {
        const int64_t v = tets[e];
        if (static_cast<uint64_t>(v - v0) < span) {
          scalar_t* o = out + 3 * v;
          const scalar_t* b = buf + 3 * e;
          o[0] += b[0];
          o[1] += b[1];
          o[2] += b[2];
        }
      }
    }
  });
}

// Throws unless every index of tets (K, 4) lies in [0, n_verts).  Used inside kernels'
// parallel loops on the tets they touch (cheap, and avoids out-of-bounds reads).
inline void check_tet_indices(const int64_t* t, int64_t n_verts, int64_t k) {
  TORCH_CHECK(t[0] >= 0 && t[0] < n_verts && t[1] >= 0 && t[1] < n_verts && t[2] >= 0 &&
                  t[2] < n_verts && t[3] >= 0 && t[3] < n_verts,
              "tets[", k, "] has a vertex index outside [0, ", n_verts, ")");
}

}  // namespace torch_flatten
