// The projected Newton step's preconditioned CG on the CPU with the LU or the multigrid
// preconditioner, for one mesh or a batch: the loop of
// torch_flatten/optim.py::NewtonDirection._cg_batched (and of _cg_one, the same arithmetic
// for one mesh), operation for operation, in one call
// (in Python each iteration is about 20 tensor operations, a third of an iteration's time
// on a mesh of a few thousand tets).  CPU only, float64; the schema is in ext.cpp and
// newton_pcg_cpu.cpp registers the kernel.
//
//   newton_pcg(g, tets, u, rv, lam_sym, lam_anti, t_indptr, t_indices, t_data, fixed,
//              vert_mesh, gn, eta, l_indptr, l_indices, l_data, u_indptr, u_indices,
//              u_data, u_diag, perm_r, perm_c, cg_max, model_stop) -> (p, its)
//
// Solves H p = -g from p = 0, where H v = sd_hessian_vector(v, tets, u, rv, lam_sym,
// lam_anti) plus the template term T (N x N CSR) on the z column, with the rows of the
// `fixed` vertices (int64 indices) replaced by the identity; the preconditioner is
// lu_solve's factor (lu_solve.h).  g is (N, 3); the frames (K, 3, 3) as for
// sd_hessian_vector; all float64.  vert_mesh (N,) int64 gives each vertex's mesh in
// [0, B); gn and eta are (B,) float64: the gradient norms and forcing terms.  Each mesh
// has its own alpha, beta and stopping, and keeps its p once it stops: a mesh with
// gn = 0 from the start, then at the first d.Hd <= 0 (d discarded), once |r| <= eta gn,
// or once its quadratic model Q < 0 gained less than model_stop times its average gain
// (i dQ >= model_stop Q; model_stop 0: off); all after cg_max iterations.  Returns p
// (N, 3) and the iterations run (int64, 0-dim; the loop's, whichever mesh stopped last).
// Inner products are float64 sums in vertex order; deterministic, one thread.
//
//   newton_pcg_amg(g, tets, u, rv, lam_sym, lam_anti, t_indptr, t_indices, t_data, fixed,
//                  vert_mesh, gn, eta, levels, coarse, dense, ct_indptr, ct_indices,
//                  ct_data, w, s_chol, sweeps, cg_max, model_stop) -> (p, its)
//
// The same loop with the preconditioner of precondition.py::AMGPreconditioner.solve
// (amg_vcycle_cpu.h): `levels` the CSR arrays of A, P and R of every level above the
// coarsest, nine tensors a level (A n x n from n = N down, P n x n_c, R n_c x n); `coarse`
// the coarsest level's dense inverse (n_L x n_L); the k split-off dense rows as their
// indices `dense` (k,) int64, C^T (k x N CSR), w = M C (N x k) and the lower Cholesky
// factor `s_chol` (k x k) of the Schur complement D - C^T w; `sweeps` Gauss-Seidel sweeps
// down and up.  Its V-cycle runs the level kernels' operations (amg_vcycle.h); the coarse
// and dense-row products are plain loops, so the step agrees with the Python loop's to
// rounding.  A level of at least 32,768 rows runs its products on the intra-op threads,
// row by row, so the step does not depend on the thread count.
#pragma once
