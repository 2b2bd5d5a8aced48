// Per-tet 12x12 matrices of the Hessian that sd_hessian_vector applies, for the Newton
// direction's direct steps (torch_flatten/newton_system.py assembles them into the sparse
// Newton system of a small problem).  CPU only; the schema is in ext.cpp and
// sd_hessian_blocks_cpu.cpp registers the kernel.
//
//   sd_hessian_blocks(u, rv, lam_sym, lam_anti) -> (K, 12, 12)
//
// u, rv, lam_sym, lam_anti: (K, 3, 3) frames of sd_hessian_frames (projected or exact, as
// they were made), float32 or float64, one dtype; non-contiguous inputs are made
// contiguous.  Row and column 3 v + a of a block is coordinate a of the tet's vertex v
// (its order in tets).  With W = S^T rv (S maps the 4 vertices to the 3 edges,
// W[v][j] = rv[v-1][j] for v >= 1 and -(rv[0][j] + rv[1][j] + rv[2][j]) for v = 0) and
// B[(i, j), (v, a)] = U[a][i] W[v][j], the block is B^T (l_d B + l_o B_T):
// l_d = (lam_sym + lam_anti) / 2 weighs R_ij and l_o = (lam_sym - lam_anti) / 2 weighs
// R_ji (rows of B_T: B's rows (j, i)), the product of
// torch_flatten.symmetric_dirichlet.sd_hessian_blocks, the reference.  The upper
// triangle is computed and mirrored, so each block is exactly symmetric.  No reduction
// across tets: deterministic whatever the thread count.
#pragma once

#include <ATen/core/Tensor.h>
