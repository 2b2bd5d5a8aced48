// Launch geometry and 3x3 loads/stores shared by the CUDA kernels (one thread per tet,
// grid-stride).  The block count is capped at a fixed number so that the grid, and with it
// the order of the per-block float64 partial sums, depends on K only.
#pragma once

#include <algorithm>
#include <cstdint>

namespace torch_flatten {
namespace cuda_launch {

constexpr int kThreads = 256;
constexpr int64_t kMaxBlocks = 4096;

inline int64_t n_blocks(int64_t n) {
  return std::max<int64_t>(1, std::min<int64_t>((n + kThreads - 1) / kThreads, kMaxBlocks));
}

template <typename scalar_t>
__device__ __forceinline__ void load3x3(const scalar_t* __restrict__ p, scalar_t r[3][3]) {
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j) r[i][j] = p[3 * i + j];
}

template <typename scalar_t>
__device__ __forceinline__ void store3x3(const scalar_t r[3][3], scalar_t* __restrict__ p) {
#pragma unroll
  for (int i = 0; i < 3; ++i)
#pragma unroll
    for (int j = 0; j < 3; ++j) p[3 * i + j] = r[i][j];
}

}  // namespace cuda_launch
}  // namespace torch_flatten
