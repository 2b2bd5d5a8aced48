"""The rest-Laplacian preconditioners (LU and algebraic multigrid) and their selection."""
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

import torch_flatten as tf
from torch_flatten import precondition as pc
from torch_flatten.energy import FlattenEnergy
from torch_flatten.metrics import count_flipped
from torch_flatten.optim import _identity_rows
from torch_flatten.phantoms import curved_slab_mesh

SMALL = dict(semi_axes=(30.0, 20.0), half_thickness=6.0, layers=2, radius=60.0)


@pytest.fixture(scope="module")
def bowl():
    return curved_slab_mesh(shape="bowl", spacing=3.0, **SMALL)        # 741 vertices


def _metric(v, t, fit_h=False, n=1):
    """``8 L + T + eps I`` assembled by hand from the energy's parts, as a scipy matrix."""
    parts = []
    for b in range(n):
        sign = np.where(v[:, 2] > v[:, 2].mean(), 1.0, -1.0)
        w = np.full(len(v), 1.0 / len(v))
        parts.append({"rest": v * (1 + 0.1 * b), "tets": t,
                      "tet_weight": np.full(len(t), 1.0 / len(t)), "target": sign * 3.0,
                      "vert_weight": w, "fit_h": fit_h, "h0": 2.5, "side_sign": sign})
    e = FlattenEnergy.concatenate(parts)
    lap = 8.0 * e.laplacian()
    eps = 1e-9 * float(lap.diagonal().mean())
    return (lap + e.template_hessian() + eps * sp.identity(lap.shape[0])).tocsr()


def _rhs(n, seed=0):
    return np.random.default_rng(seed).standard_normal((n, 3))


def _cg_iterations(m, prec, b):
    """CG on ``m x = b`` (one column) preconditioned by ``prec``: (x, iterations, info)."""
    n = m.shape[0]
    op = spla.LinearOperator((n, n), matvec=lambda y: prec.solve(y.reshape(-1, 1))[:, 0])
    count = [0]
    x, info = spla.cg(m, b, M=op, rtol=1e-8, atol=0.0, maxiter=200,
                      callback=lambda _: count.__setitem__(0, count[0] + 1))
    return x, count[0], info


# ---- the preconditioners against dense linear algebra ------------------------------------
def test_both_follow_the_protocol(bowl):
    m = _metric(*bowl[:2])
    for cls in (pc.LUPreconditioner, pc.AMGPreconditioner):
        p = cls(m)
        assert isinstance(p, pc.Preconditioner) and p.name in pc.PRECONDITIONERS


def test_lu_is_the_exact_inverse(bowl):
    m = _metric(*bowl[:2], fit_h=True)
    b = _rhs(m.shape[0])
    x = pc.LUPreconditioner(m).solve(b)
    assert np.allclose(m @ x, b, atol=1e-9 * np.abs(b).max())


def test_one_v_cycle_cuts_the_residual_by_a_fixed_factor(bowl):
    m = _metric(*bowl[:2])
    amg = pc.AMGPreconditioner(m)
    assert len(amg.levels) >= 2                  # a real hierarchy, not one dense solve
    b = _rhs(m.shape[0])
    r = np.linalg.norm(b - m @ amg.solve(b), axis=0) / np.linalg.norm(b, axis=0)
    assert np.all(r < 0.3)                       # measured about 0.13 on these meshes


@pytest.mark.parametrize("fit_h", [False, True])
def test_cg_with_one_v_cycle_solves_to_1e_8(bowl, fit_h):
    m = _metric(*bowl[:2], fit_h=fit_h)
    amg = pc.AMGPreconditioner(m)
    assert amg.dense.size == int(fit_h)          # the fitted-h row is split off
    b = _rhs(m.shape[0], 1)[:, 0]
    x, its, info = _cg_iterations(m, amg, b)
    exact = np.linalg.solve(m.toarray(), b)
    assert info == 0 and its <= 25               # an unpreconditioned CG needs hundreds
    assert np.linalg.norm(x - exact) <= 1e-6 * np.linalg.norm(exact)
    assert np.linalg.norm(m @ x - b) <= 1e-8 * np.linalg.norm(b)


@pytest.mark.parametrize("fit_h", [False, True])
def test_v_cycle_is_symmetric_positive_definite(bowl, fit_h):
    """CG needs an SPD preconditioner: u.M b = b.M u and b.M b > 0."""
    m = _metric(*bowl[:2], fit_h=fit_h)
    amg = pc.AMGPreconditioner(m)
    u, b = _rhs(m.shape[0], 2), _rhs(m.shape[0], 3)
    ub, bu = np.sum(u * amg.solve(b), 0), np.sum(b * amg.solve(u), 0)
    assert np.allclose(ub, bu, rtol=1e-10, atol=1e-12 * np.abs(ub).max())
    assert np.all(np.sum(b * amg.solve(b), 0) > 0)


@pytest.mark.parametrize("n", [1, 2])
def test_dense_rows_are_eliminated_exactly(n):
    """With a one-level hierarchy the V-cycle is an exact solve, so the split of the
    fitted-h rows (one per mesh, in separate components) must give exactly P^{-1}."""
    m = _metric(*curved_slab_mesh(shape="bowl", spacing=5.0, **SMALL)[:2], fit_h=True, n=n)
    amg = pc.AMGPreconditioner(m, max_coarse=10 ** 6)
    assert len(amg.levels) == 1 and amg.dense.size == n
    b = _rhs(m.shape[0], 4)
    assert np.allclose(amg.solve(b), np.linalg.solve(m.toarray(), b), rtol=1e-7,
                       atol=1e-9 * np.abs(np.linalg.solve(m.toarray(), b)).max())


def test_fixed_vertices_keep_identity_rows(bowl):
    m = _metric(*bowl[:2])
    fixed = np.arange(0, m.shape[0], 7)
    mf = _identity_rows(m, fixed)
    b = _rhs(m.shape[0], 5)
    for p in (pc.LUPreconditioner(mf), pc.AMGPreconditioner(mf)):
        x = p.solve(b)
        assert np.array_equal(x[fixed], b[fixed]) if p.name == "amg" else \
            np.allclose(x[fixed], b[fixed], rtol=1e-12)
    x, its, info = _cg_iterations(mf, pc.AMGPreconditioner(mf), b[:, 0])
    assert info == 0 and np.linalg.norm(mf @ x - b[:, 0]) <= 1e-8 * np.linalg.norm(b[:, 0])


def test_inputs_any_layout_and_empty_columns(bowl):
    m = _metric(*bowl[:2], fit_h=True)
    amg = pc.AMGPreconditioner(m)
    b = _rhs(m.shape[0], 6)
    ref = amg.solve(b)
    assert np.array_equal(amg.solve(np.asfortranarray(b)), ref)
    wide = np.repeat(b, 2, axis=1)[:, ::2]                 # non-contiguous view of b
    assert not wide.flags.c_contiguous and np.array_equal(amg.solve(wide), ref)
    assert np.allclose(amg.solve(b[:, 1]), ref[:, 1], rtol=1e-13, atol=0)  # a vector
    assert amg.solve(np.zeros((m.shape[0], 0))).shape == (m.shape[0], 0)
    assert np.array_equal(amg.solve(np.zeros_like(b)), np.zeros_like(b))


def test_deterministic_set_up_and_application(bowl):
    m = _metric(*bowl[:2], fit_h=True)
    b = _rhs(m.shape[0], 7)
    assert np.array_equal(pc.AMGPreconditioner(m).solve(b), pc.AMGPreconditioner(m).solve(b))


# ---- selection and arguments -------------------------------------------------------------
def test_auto_rule_switches_at_the_threshold():
    assert pc.choose_preconditioner("auto", pc.AMG_MIN_VERTS - 1) == "lu"
    assert pc.choose_preconditioner("auto", pc.AMG_MIN_VERTS) == "amg"
    n = pc.NEWTON_AMG_MIN_VERTS
    assert pc.choose_preconditioner("auto", n - 1, n) == "lu"
    assert pc.choose_preconditioner("auto", n, n) == "amg"
    assert pc.choose_preconditioner("lu", 10 ** 9) == "lu"
    assert pc.choose_preconditioner("amg", 10) == "amg"


def _solver(v, t, preconditioner, method="newton"):
    """FlipFreeGD on a small energy, to read which preconditioner its direction built."""
    e = FlattenEnergy.concatenate([{"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
                                    "target": np.zeros(len(v)), "vert_weight": np.zeros(len(v))}])
    x = e.rest.clone().requires_grad_(True)
    return tf.FlipFreeGD([x], e.tets, method, energy=e, preconditioner=preconditioner)


def test_solver_builds_the_chosen_preconditioner(bowl, monkeypatch):
    v, t, _ = bowl
    assert _solver(v, t, "auto").direction.preconditioner.name == "lu"   # 741 < threshold
    assert _solver(v, t, "amg", "lbfgs").direction.preconditioner.name == "amg"
    # Newton switches to AMG at its own (lower) threshold, the first-order directions not.
    monkeypatch.setattr(pc, "NEWTON_AMG_MIN_VERTS", 100)
    assert _solver(v, t, "auto").direction.preconditioner.name == "amg"
    assert _solver(v, t, "auto", "lbfgs").direction.preconditioner.name == "lu"
    monkeypatch.setattr(pc, "AMG_MIN_VERTS", 100)
    assert _solver(v, t, "auto", "lbfgs").direction.preconditioner.name == "amg"


def test_auto_rule_for_a_batch_goes_by_its_largest_mesh(bowl, monkeypatch):
    """A batch's P is block diagonal: "auto" decides by its largest mesh, so a subject
    gets the same preconditioner alone and in a batch."""
    v, t, _ = bowl
    n = len(v)
    monkeypatch.setattr(pc, "NEWTON_AMG_MIN_VERTS", n + 1)
    part = {"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
            "target": np.zeros(n), "vert_weight": np.zeros(n)}
    e = FlattenEnergy.concatenate([part, part, part])       # 3n rows, each mesh n
    x = e.rest.clone().requires_grad_(True)
    opt = tf.FlipFreeGD([x], e.tets, "newton", energy=e, vert_mesh=e.vert_mesh,
                        n_meshes=3, preconditioner="auto")
    assert opt.direction.preconditioner.name == "lu"
    monkeypatch.setattr(pc, "NEWTON_AMG_MIN_VERTS", n)
    opt = tf.FlipFreeGD([x], e.tets, "newton", energy=e, vert_mesh=e.vert_mesh,
                        n_meshes=3, preconditioner="auto")
    assert opt.direction.preconditioner.name == "amg"


def test_bad_preconditioner_names_the_argument(bowl):
    v, t, _ = bowl
    for call in (lambda: tf.flatten_mesh(v, t, preconditioner="ilu"),
                 lambda: tf.flatten_batch([(v, t)], preconditioner=None),
                 lambda: tf.relax(v, t, v, preconditioner="LU"),
                 lambda: _solver(v, t, 3)):
        with pytest.raises(tf.ArgumentError, match="preconditioner"):
            call()
    m = _metric(v, t)
    for key, bad in (("sweeps", 0), ("max_coarse", 1.5), ("sweeps", True)):
        with pytest.raises(tf.ArgumentError, match=key):
            pc.AMGPreconditioner(m, **{key: bad})


# ---- whole solves ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def coarse_bowl():
    return curved_slab_mesh(shape="bowl", spacing=5.0, **SMALL)        # 303 vertices


@pytest.mark.parametrize("method", ["newton", "lbfgs"])
def test_amg_solve_reaches_the_lu_minimum_without_a_flip(coarse_bowl, method):
    v, t, _ = coarse_bowl
    kw = dict(voxel_size=2.0, method=method, tol=1e-6)
    lu = tf.flatten_mesh(v, t, preconditioner="lu", **kw)
    amg = tf.flatten_mesh(v, t, preconditioner="amg", **kw)
    assert lu.converged and amg.converged and amg.grad_norm < 1e-6
    assert amg.metrics["flipped_tets"] == 0
    assert abs(amg.metrics["energy"] - lu.metrics["energy"]) <= 1e-9 * lu.metrics["energy"]
    assert amg.iterations <= 2 * lu.iterations
    again = tf.flatten_mesh(v, t, preconditioner="amg", **kw)
    assert np.array_equal(again.verts, amg.verts)           # deterministic, bitwise


def test_amg_batch_equals_single_solves(coarse_bowl):
    v, t, _ = coarse_bowl
    v2, t2, _ = curved_slab_mesh(shape="wrap", spacing=5.0, **SMALL)
    kw = dict(voxel_size=2.0, tol=1e-6, preconditioner="amg")
    batch = tf.flatten_batch([(v, t), (v2, t2)], **kw)
    for (vv, tt), b in zip([(v, t), (v2, t2)], batch):
        s = tf.flatten_mesh(vv, tt, **kw)
        assert b.converged and b.metrics["flipped_tets"] == 0
        assert abs(b.metrics["energy"] - s.metrics["energy"]) <= 1e-9 * s.metrics["energy"]


def test_relax_with_fixed_vertices_and_amg():
    v, t, _ = curved_slab_mesh(semi_axes=(20.0, 15.0), half_thickness=5.0, spacing=4.0,
                               layers=2, shape="flat")
    start = v * np.array([1.3, 1.0, 0.8])
    fixed = np.flatnonzero(v[:, 0] == v[:, 0].min())
    lu = tf.relax(start, t, v, fixed=fixed, tol=1e-7, preconditioner="lu")
    amg = tf.relax(start, t, v, fixed=fixed, tol=1e-7, preconditioner="amg")
    assert lu.converged and amg.converged
    assert np.array_equal(amg.verts[fixed], start[fixed])
    assert abs(amg.energy - lu.energy) <= 1e-10 * lu.energy
    assert count_flipped(amg.verts, t) == 0


def test_rough_coupling_falls_back_to_block_diagonal(bowl, monkeypatch):
    """A Schur complement that is not positive definite (forced here by inflating M C)
    drops the dense-row coupling: still SPD, and CG still solves P x = b."""
    m = _metric(*bowl[:2], fit_h=True)
    rough = pc.AMGPreconditioner._low_rank_columns
    monkeypatch.setattr(pc.AMGPreconditioner, "_low_rank_columns",
                        lambda self, a: 1e3 * rough(self, a))
    amg = pc.AMGPreconditioner(m)
    assert not np.any(amg._w)
    b = _rhs(m.shape[0], 8)
    assert np.all(np.sum(b * amg.solve(b), 0) > 0)
    x, its, info = _cg_iterations(m, amg, b[:, 0])
    assert info == 0 and np.linalg.norm(m @ x - b[:, 0]) <= 1e-8 * np.linalg.norm(b[:, 0])


# ---- the compiled V-cycle against the Python one -----------------------------------------
from kernel_params import requires_extension  # noqa: E402


def _python_path(monkeypatch):
    monkeypatch.setattr(pc, "_vcycle_kernels", lambda: None)


@requires_extension
@pytest.mark.parametrize("q", [1, 3, 5])
@pytest.mark.parametrize("sweeps", [1, 2])
def test_compiled_v_cycle_equals_the_python_one(bowl, monkeypatch, q, sweeps):
    # Same operations in the same order (pyamg's Gauss-Seidel, scipy's row products):
    # equal to rounding, here bitwise on this machine.
    m = _metric(*bowl[:2], fit_h=True)
    amg = pc.AMGPreconditioner(m, sweeps=sweeps)
    assert len(amg.levels) >= 2 and pc._vcycle_kernels() is not None
    b = np.random.default_rng(q).standard_normal((m.shape[0], q))
    fast = amg.solve(b)
    with monkeypatch.context() as mp:
        _python_path(mp)
        slow = amg.solve(b)
    assert fast.shape == slow.shape == b.shape and fast.flags.c_contiguous
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-14 * np.abs(slow).max())


@pytest.mark.parametrize("max_coarse, max_levels", [(16, 10), (16, 2), (4096, 10)])
def test_a_hierarchy_built_a_level_a_call_is_pyamgs_in_one(bowl, max_coarse, max_levels):
    # pyamg's own smoothed_aggregation_solver on the same matrix with the same options is
    # the reference: every level's A, P and R the same to the bit (sorted CSR), with more
    # levels than the default gives (max_coarse 16), a level cap, and a single level.
    import pyamg
    m = _metric(*bowl[:2], fit_h=True)
    a = pc.AMGPreconditioner(m).levels[0][0]          # the fine matrix, dense row split off
    sa = dict(symmetry="hermitian", max_coarse=max_coarse, coarse_solver="pinv",
              smooth=("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}))
    got = pc._sa_levels(a, sa, max_levels=max_levels)
    ref = pyamg.smoothed_aggregation_solver(a, max_levels=max_levels, **sa).levels
    assert len(got) == len(ref) == (1 if max_coarse > a.shape[0] else
                                    min(max_levels, len(ref))) and len(ref) <= max_levels
    if max_coarse == 16 and max_levels == 10:
        assert len(got) >= 3                          # coarse levels built from products

    def canon(x):
        x = sp.csr_matrix(x)
        x.sum_duplicates()
        x.sort_indices()
        return x

    for (ga, gp, gr), lv in zip(got, ref):
        pairs = [(ga, lv.A)] + ([(gp, lv.P), (gr, lv.R)] if hasattr(lv, "P") else [])
        assert (gp is None) == (not hasattr(lv, "P"))
        for x, y in pairs:
            x, y = canon(x), canon(y)
            assert x.shape == y.shape and np.array_equal(x.indptr, y.indptr)
            assert np.array_equal(x.indices, y.indices) and np.array_equal(x.data, y.data)


@requires_extension
def test_the_cycle_on_tensors_made_once_is_symmetric_vcycles(bowl):
    # The preconditioner converts its levels to tensors on the first application and
    # keeps them: the same cycle as symmetric_vcycle on the scipy levels, to the bit, for
    # the hierarchy it was built with and for a reweighted one (whose tensors are its own).
    m0, m1 = _reweighted_metric(*bowl[:2], seed=3)
    amg = pc.AMGPreconditioner(m0)
    b = _rhs(m0.shape[0], 4)
    for prec in (amg, amg.reweighted(m1), amg):
        want = pc.symmetric_vcycle(prec.levels[:-1], lambda r: prec._coarse @ r, b)
        assert np.array_equal(prec._vcycle(b), want)
        assert prec._level_tensors and len(prec._level_tensors) == len(prec.levels) - 1
    assert not np.array_equal(amg.reweighted(m1)._vcycle(b), amg._vcycle(b))


@requires_extension
@pytest.mark.parametrize("index_dtype", [np.int32, np.int64])
def test_compiled_level_is_gauss_seidel_and_the_residual(index_dtype):
    # One level by hand: forward sweep x_i = (b_i - sum_{j != i} a_ij x_j) / a_ii in row
    # order, r_c = R (b - A x); up: x + P e, then the sweep in reverse row order.
    down, up = pc._vcycle_kernels()
    rng = np.random.default_rng(3)
    n, nc, q = 40, 7, 3
    a = sp.random(n, n, density=0.15, random_state=4)
    a = (a + a.T + sp.diags(np.full(n, 5.0))).tocsr()
    a.sort_indices()
    r = sp.random(nc, n, density=0.3, random_state=5, format="csr")
    p = r.T.tocsr()
    b = rng.standard_normal((n, q))
    e = rng.standard_normal((nc, q))
    dense = a.toarray()

    def sweep(x, order):
        for i in order:
            x[i] = (b[i] - dense[i] @ x + dense[i, i] * x[i]) / dense[i, i]
        return x

    def t(m):
        return [torch.from_numpy(np.ascontiguousarray(v, dtype=d)) for v, d in
                ((m.indptr, index_dtype), (m.indices, index_dtype), (m.data, np.float64))]

    b_before = b.copy()
    x, rc = down(*t(a), *t(r), torch.from_numpy(b), 1)
    x_ref = sweep(np.zeros((n, q)), range(n))
    np.testing.assert_allclose(x.numpy(), x_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(rc.numpy(), r @ (b - dense @ x_ref), rtol=1e-12, atol=1e-12)
    x_up = up(*t(a), *t(p), x, torch.from_numpy(e), torch.from_numpy(b), 2)
    ref = sweep(sweep(x_ref + p @ e, range(n - 1, -1, -1)), range(n - 1, -1, -1))
    np.testing.assert_allclose(x_up.numpy(), ref, rtol=1e-12, atol=1e-12)
    x_again = down(*t(a), *t(r), torch.from_numpy(b), 1)[0]
    np.testing.assert_array_equal(b, b_before)            # the inputs are not modified
    np.testing.assert_array_equal(x.numpy(), x_again.numpy())


@requires_extension
def test_compiled_level_refuses_bad_csr():
    down, _ = pc._vcycle_kernels()
    a = sp.identity(4, format="csr")
    ip, ix, dx = (torch.from_numpy(a.indptr), torch.from_numpy(a.indices.copy()),
                  torch.from_numpy(a.data))
    b = torch.zeros(4, 3, dtype=torch.float64)
    bad = ix.clone()
    bad[2] = 9
    with pytest.raises(RuntimeError, match="column index 9 outside"):
        down(ip, bad, dx, ip, ix, dx, b, 1)
    with pytest.raises(RuntimeError, match="indptr must run from 0 to nnz"):
        down(torch.tensor([0, 1, 2, 3, 3], dtype=ip.dtype), ix, dx, ip, ix, dx, b, 1)
    with pytest.raises(RuntimeError, match="data must be float64"):
        down(ip, ix, dx.float(), ip, ix, dx, b, 1)
    with pytest.raises(RuntimeError, match="b must be"):
        down(ip, ix, dx, ip, ix, dx, b[:3], 1)
    with pytest.raises(RuntimeError, match="indptr must not decrease"):
        down(torch.tensor([0, 2, 1, 3, 4], dtype=ip.dtype), ix, dx, ip, ix, dx, b, 1)


@requires_extension
def test_compiled_path_serves_the_solver_with_the_same_result(coarse_bowl, monkeypatch):
    v, t = coarse_bowl[:2]
    kw = dict(voxel_size=3.0, preconditioner="amg", max_iter=6)
    fast = tf.flatten_mesh(v, t, **kw)
    _python_path(monkeypatch)
    slow = tf.flatten_mesh(v, t, **kw)
    assert fast.iterations == slow.iterations
    np.testing.assert_allclose(fast.verts, slow.verts, rtol=0, atol=1e-9 * np.abs(slow.verts).max())


def _superlu(m):
    return spla.splu(sp.csc_matrix(m), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options=dict(SymmetricMode=True))


@requires_extension
@pytest.mark.parametrize("q", [1, 3, 5])
@pytest.mark.parametrize("fit_h", [False, True])
def test_compiled_lu_solve_is_superlus_solve(bowl, q, fit_h, monkeypatch):
    # SuperLU's factor (the preconditioner's where the compiled LDL^T is not taken),
    # substituted row by row with the columns together: equal to SuperLU's own solve and
    # to a dense solve up to rounding.
    monkeypatch.setattr(pc, "symmetric_ldl", lambda m: None)
    m = _metric(*bowl[:2], fit_h=fit_h)
    lu = pc.LUPreconditioner(m)
    assert lu._kernel is not None
    b = np.random.default_rng(q).standard_normal((m.shape[0], q))
    x = lu.solve(b)
    ref = _superlu(m).solve(b)
    assert x.shape == b.shape and x.flags.c_contiguous
    np.testing.assert_allclose(x, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(x, np.linalg.solve(m.toarray(), b), rtol=1e-8,
                               atol=1e-10 * np.abs(ref).max())
    np.testing.assert_array_equal(x, lu.solve(b))                     # deterministic
    np.testing.assert_array_equal(x, lu.solve(np.asfortranarray(b)))  # any layout
    assert lu.nnz == _superlu(m).L.nnz + _superlu(m).U.nnz


@requires_extension
def test_compiled_lu_solve_by_hand_and_in_scipy():
    # A 5 x 5 nonsymmetric system with known permutations, against the substitution
    # written out, and against the scipy path kept for shapes the kernel does not take.
    rng = np.random.default_rng(7)
    n = 5
    low = np.tril(rng.standard_normal((n, n)), -1)
    up = np.triu(rng.standard_normal((n, n)), 1)
    d = rng.uniform(1.0, 2.0, n)
    pr, pcol = rng.permutation(n), rng.permutation(n)
    b = rng.standard_normal((n, 3))
    w = np.empty_like(b)
    w[pr] = b
    for i in range(n):                                   # L y = Pr b, unit diagonal
        w[i] -= low[i] @ w
    for i in reversed(range(n)):                         # U z = y
        w[i] = (w[i] - up[i] @ w) / d[i]
    want = w[pcol]
    lcsr, ucsr = sp.csr_matrix(low), sp.csr_matrix(up)
    factor = tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in (
        lcsr.indptr, lcsr.indices, lcsr.data, ucsr.indptr, ucsr.indices, ucsr.data, d,
        pr.astype(np.int64), pcol.astype(np.int64)))
    got = pc._lu_solve_kernel()(*factor, torch.from_numpy(b)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(pc._lu_reference_solve(factor, b), want, rtol=1e-12,
                               atol=1e-12)
    # P_r^T L U P_c^T is the matrix it inverts
    lfull, ufull = np.eye(n) + low, up + np.diag(d)
    prm, pcm = np.eye(n)[:, pr], np.eye(n)[pcol]      # (Pr b)[pr[i]] = b[i]; x[i] = z[pc[i]]
    a = prm.T @ lfull @ ufull @ pcm.T
    np.testing.assert_allclose(a @ got, b, rtol=1e-10, atol=1e-10)


@requires_extension
def test_compiled_lu_solve_refuses_bad_factors():
    k = pc._lu_solve_kernel()
    n = 4
    low = sp.csr_matrix(np.tril(np.ones((n, n)), -1))
    up = sp.csr_matrix(np.triu(np.ones((n, n)), 1))

    def args(low=low, up=up, d=np.ones(n), pr=np.arange(n), pcol=np.arange(n)):
        return [torch.from_numpy(np.ascontiguousarray(a)) for a in (
            low.indptr, low.indices, low.data, up.indptr, up.indices, up.data, d,
            np.asarray(pr, np.int64), np.asarray(pcol, np.int64))]

    b = torch.ones(n, 3, dtype=torch.float64)
    k(*args(), b)
    wrong = sp.csr_matrix(np.tril(np.ones((n, n)), 0))             # diagonal stored in L
    with pytest.raises(RuntimeError, match="L row 0 has the column index 0"):
        k(*args(low=wrong), b)
    with pytest.raises(RuntimeError, match=r"U row 1 has the column index 0, not strictly above the diagonal \(4 rows\)"):
        k(*args(up=sp.csr_matrix(np.triu(np.ones((n, n)), 1) + np.eye(n, k=-1))), b)
    with pytest.raises(RuntimeError, match="perm_r is not a permutation"):
        k(*args(pr=[0, 1, 1, 3]), b)
    with pytest.raises(RuntimeError, match="perm_c must be an int64 CPU tensor of 4 entries"):
        k(*args()[:8], torch.arange(3), b)
    with pytest.raises(RuntimeError, match="zero on its diagonal at row 2"):
        k(*args(d=np.array([1.0, 1.0, 0.0, 1.0])), b)
    with pytest.raises(RuntimeError, match="b must be"):
        k(*args(), b[:3])


@requires_extension
def test_compiled_lu_serves_the_solver_as_superlu(coarse_bowl, monkeypatch):
    v, t = coarse_bowl[:2]
    kw = dict(voxel_size=3.0, preconditioner="lu", max_iter=6)
    fast = tf.flatten_mesh(v, t, **kw)
    monkeypatch.setattr(pc, "_lu_solve_kernel", lambda: None)
    slow = tf.flatten_mesh(v, t, **kw)
    assert fast.iterations == slow.iterations and fast.metrics["flipped_tets"] == 0
    np.testing.assert_allclose(fast.verts, slow.verts, rtol=0, atol=1e-9 * np.abs(slow.verts).max())


@pytest.mark.parametrize("fit_h", [False, True])
def test_template_hessian_operator_is_the_assembled_hessian(bowl, fit_h):
    # The matrix-free product the Newton CG applies against the scipy matrix of the same
    # term, assembled separately (template_hessian).
    v, t = bowl[:2]
    parts = [{"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
              "target": np.where(v[:, 2] > v[:, 2].mean(), 3.0, -3.0),
              "vert_weight": np.random.default_rng(1).random(len(v)), "fit_h": fit_h,
              "h0": 2.5, "side_sign": np.where(v[:, 2] > v[:, 2].mean(), 1.0, -1.0)}]
    e = FlattenEnergy.concatenate(parts)
    x = torch.as_tensor(np.random.default_rng(2).standard_normal((e.n_verts, 3)))
    out = e.template_hessian_operator()(x)
    ref = e.template_hessian() @ x[:, 2].numpy()
    np.testing.assert_allclose(out[:, 2].numpy(), ref, rtol=1e-12, atol=1e-15)
    assert not out[:, :2].any()
    assert torch.equal(e.template_hessian_vector(x), out)


# ---- the Hessian-weighted metric: its Laplacian and the reweighted V-cycle ---------------
def test_weighted_laplacian_equals_rest_laplacian(bowl):
    from torch_flatten.energy import WeightedLaplacian, rest_laplacian
    v, t = bowl[:2]
    e = FlattenEnergy.concatenate([{"rest": v, "tets": t, "tet_weight": np.ones(len(t)),
                                    "target": np.zeros(len(v)), "vert_weight": np.zeros(len(v))}])
    wl = WeightedLaplacian(e.rest_inv, e.tets, e.n_verts)
    for seed in (0, 1):
        w = torch.as_tensor(np.random.default_rng(seed).random(len(t)) + 0.1)
        ref = rest_laplacian(e.rest_inv, e.tets, w, e.n_verts)
        got = wl(w)
        assert np.array_equal(got.indptr, ref.indptr) and np.array_equal(got.indices, ref.indices)
        np.testing.assert_allclose(got.data, ref.data, rtol=1e-13, atol=1e-15 * abs(ref.data).max())


def _reweighted_metric(v, t, seed):
    """The metric of _metric(fit_h=True) with the Laplacian's tets weighted at random."""
    from torch_flatten.energy import rest_laplacian
    m0 = _metric(v, t, fit_h=True)
    parts = [{"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
              "target": np.zeros(len(v)), "vert_weight": np.zeros(len(v))}]
    e = FlattenEnergy.concatenate(parts)
    w = torch.as_tensor(np.random.default_rng(seed).uniform(0.2, 5.0, len(t)) / len(t))
    lap = rest_laplacian(e.rest_inv, e.tets, 8.0 * w, e.n_verts)
    n = m0.shape[0]
    lap = sp.block_diag([lap, sp.csr_matrix((n - lap.shape[0], n - lap.shape[0]))])
    return m0, (m0 - 8.0 * _lap_only(v, t, n) + lap).tocsr()


def _lap_only(v, t, n):
    from torch_flatten.energy import rest_laplacian
    e = FlattenEnergy.concatenate([{"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
                                    "target": np.zeros(len(v)), "vert_weight": np.zeros(len(v))}])
    lap = rest_laplacian(e.rest_inv, e.tets, e.tet_weight, e.n_verts)
    return sp.block_diag([lap, sp.csr_matrix((n - lap.shape[0], n - lap.shape[0]))]).tocsr()


def test_reweighted_v_cycle_is_the_galerkin_hierarchy_of_the_new_matrix(bowl):
    m0, m1 = _reweighted_metric(*bowl[:2], seed=3)
    amg = pc.AMGPreconditioner(m0)
    new = amg.reweighted(m1)
    assert amg.dense.size == 1 and np.array_equal(new.dense, amg.dense)
    # Same transfers; each coarse matrix is R A P of the one above, the finest is m1
    # with the dense (fitted-h) row split off.
    a = new.levels[0][0]
    keep = np.ones(m1.shape[0])
    keep[amg.dense] = 0.0
    split = sp.diags(keep) @ m1 @ sp.diags(keep) + sp.diags(m1.diagonal() * (1 - keep))
    assert abs(a - split).max() <= 1e-14 * abs(split).max()
    for (fine, p, r), (coarse, _, _), (_, p0, r0) in zip(new.levels, new.levels[1:], amg.levels):
        assert p is p0 and r is r0
        np.testing.assert_allclose((r @ fine @ p).toarray(), coarse.toarray(), rtol=0,
                                   atol=1e-13 * abs(coarse).max())
    # A preconditioner for m1: symmetric, positive, and CG on m1 converges with it.
    b, c = _rhs(m1.shape[0], 8), _rhs(m1.shape[0], 9)
    mb, mc = new.solve(b), new.solve(c)
    assert np.allclose(np.sum(c * mb, 0), np.sum(b * mc, 0), rtol=1e-10)
    assert (np.sum(b * mb, 0) > 0).all()
    x, its, info = _cg_iterations(m1, new, b[:, 0])
    assert info == 0 and np.linalg.norm(m1 @ x - b[:, 0]) <= 1e-7 * np.linalg.norm(b[:, 0])
    # Reweighting with the matrix it was built from changes nothing but rounding.
    same = amg.reweighted(m0)
    np.testing.assert_allclose(same.solve(b), amg.solve(b), rtol=1e-10, atol=1e-12)
    with pytest.raises(tf.ArgumentError, match="m"):
        amg.reweighted(m0[:-1, :-1])
