"""The compiled sparse LDL^T (``csrc/ldl_factor``: ``nd_order``, ``ldl_factor``) behind
the LU preconditioner and the direct Newton steps: the factor against the permuted matrix
it claims, its solve against SuperLU's, the positive-definiteness test on matrices of known
inertia, and the ordering's contract (a permutation, dense rows last, fill near minimum
degree's) on the solver's own matrices."""
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from torch_flatten import precondition as pc
from torch_flatten.newton_system import factor_if_positive_definite
from torch_flatten.phantoms import curved_slab_mesh

from kernel_params import C, requires_extension

pytestmark = requires_extension


def _t(a):
    return torch.from_numpy(np.ascontiguousarray(a))


def _metric(fit_h, spacing=3.0):
    """The Newton preconditioner's matrix ``8 L + T + eps I`` of a bowl slab."""
    from torch_flatten import optim
    from torch_flatten.energy import FlattenEnergy
    v, t, truth = curved_slab_mesh(shape="bowl", semi_axes=(40.0, 28.0), half_thickness=6.0,
                                   spacing=spacing, layers=3)
    side = truth["labels"]                               # 1 fetal top, 2 maternal bottom
    target = np.where(side == 1, 1.0, -1.0) * 6.0
    weight = np.where((side == 1) | (side == 2), 1.0 / len(v), 0.0)
    part = {"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
            "target": target, "vert_weight": weight}
    if fit_h:
        part.update(fit_h=True, h0=6.0, side_sign=np.sign(target) * (weight > 0))
    e = FlattenEnergy.concatenate([part])
    d = optim.NewtonDirection()
    x = e.rest.clone().requires_grad_(True)
    optim.FlipFreeGD([x], e.tets, d, energy=e, tol=1e-6, local_solve=False)
    return d._metric(d.ctx.laplacian * d.scale).tocsr()


def _random_spd(n, seed, density=0.02):
    gen = np.random.default_rng(seed)
    b = sp.random(n, n, density=density, random_state=gen, format="csr")
    return (b @ b.T + sp.identity(n)).tocsr()


def _dense_factor(out, n):
    lp, li, lx, up, ui, ux, d, pr, pc_ = (t.numpy() for t in out[:9])
    lower = sp.csr_matrix((lx, li, lp), shape=(n, n)).toarray() + np.eye(n)
    upper = sp.csr_matrix((ux, ui, up), shape=(n, n)).toarray() + np.diag(d)
    return lower, upper, d, pr, pc_


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_factor_is_ldlt_of_the_permuted_matrix(seed):
    a = _random_spd(120, seed)
    order = np.random.default_rng(seed + 10).permutation(120)
    out = C.ldl_factor(_t(a.indptr), _t(a.indices), _t(a.data), _t(order.astype(np.int64)))
    assert int(out[9]) == -1
    lower, upper, d, pr, pc_ = _dense_factor(out, 120)
    perm = a.toarray()[np.ix_(order, order)]
    assert np.allclose(lower @ np.diag(d) @ lower.T, perm, atol=1e-12 * np.abs(perm).max())
    assert np.allclose(upper, np.diag(d) @ lower.T, atol=0)            # U = D L^T
    assert np.array_equal(pr, np.argsort(order)) and np.array_equal(pc_, pr)
    assert np.all(np.diff(out[0].numpy()) >= 0) and np.all(np.diff(out[3].numpy()) >= 0)


@pytest.mark.parametrize("fit_h", [False, True])
def test_solve_is_superlus_solve(fit_h):
    m = _metric(fit_h)
    f = pc.symmetric_ldl(m)
    assert f is not None
    b = np.random.default_rng(3).standard_normal((m.shape[0], 3))
    want = pc.symmetric_splu(m).solve(b)
    assert np.abs(f.solve(b) - want).max() <= 1e-12 * np.abs(want).max()
    assert np.abs(f.solve(b[:, 0]) - want[:, 0]).max() <= 1e-12 * np.abs(want).max()
    # The preconditioner takes this factor, with the compiled solve.
    p = pc.LUPreconditioner(m)
    assert p.factor_tensors is not None and p.nnz == f.nnz
    assert np.abs(p.solve(b) - want).max() <= 1e-12 * np.abs(want).max()


def test_positive_definiteness_on_matrices_of_known_inertia():
    gen = np.random.default_rng(0)
    q, _ = np.linalg.qr(gen.standard_normal((30, 30)))
    lam = np.linspace(0.5, 3.0, 30)
    spd = sp.csr_matrix(q @ np.diag(lam) @ q.T)
    f = pc.symmetric_ldl(spd)
    b = gen.standard_normal(30)
    assert f is not None and np.allclose(spd @ f.solve(b), b, atol=1e-12)
    assert factor_if_positive_definite(spd) is not None
    lam[7] = -0.1                                        # one negative eigenvalue
    assert pc.symmetric_ldl(sp.csr_matrix(q @ np.diag(lam) @ q.T)) is None
    singular = sp.csr_matrix(np.diag(np.r_[np.ones(29), 0.0]))
    assert pc.symmetric_ldl(singular) is None
    indefinite = sp.csr_matrix([[1.0, 2.0], [2.0, 1.0]])  # a positive diagonal
    assert pc.symmetric_ldl(indefinite) is None
    assert factor_if_positive_definite(indefinite) is None
    out = C.ldl_factor(*(_t(a) for a in (indefinite.indptr, indefinite.indices,
                                         indefinite.data)), torch.arange(2))
    assert int(out[9]) == 1                              # the pivot that failed


def test_order_is_a_permutation_with_dense_rows_last_and_little_fill():
    m = _metric(True)
    n = m.shape[0]
    dense = pc.dense_rows(m)
    assert dense.tolist() == [n - 1]                     # the fitted h
    order = C.nd_order(_t(m.indptr), _t(m.indices), _t(dense.astype(np.int64)), pc.ND_LEAF)
    o = order.numpy()
    assert np.array_equal(np.sort(o), np.arange(n)) and o[-1] == n - 1
    again = C.nd_order(_t(m.indptr), _t(m.indices), _t(dense.astype(np.int64)), pc.ND_LEAF)
    assert torch.equal(order, again)
    ours = pc.symmetric_ldl(m)
    lu = pc.symmetric_splu(m)
    assert ours.nnz <= 1.15 * (lu.L.nnz + lu.U.nnz)     # minimum degree's fill, about
    shuffled = np.random.default_rng(0).permutation(n)
    out = C.ldl_factor(_t(m.indptr), _t(m.indices), _t(m.data), _t(shuffled))
    assert ours.nnz < 0.2 * 2 * (out[1].shape[0] + n)   # against no ordering at all


def test_order_of_disconnected_graphs_and_isolated_vertices():
    a = sp.block_diag([_metric(False, spacing=6.0), sp.identity(5),
                       _metric(False, spacing=6.0)]).tocsr()
    n = a.shape[0]
    for leaf in (1, 8, 10 ** 6):
        o = C.nd_order(_t(a.indptr), _t(a.indices), torch.zeros(0, dtype=torch.int64), leaf)
        assert np.array_equal(np.sort(o.numpy()), np.arange(n))
    f = pc.symmetric_ldl(a)
    b = np.random.default_rng(1).standard_normal((n, 3))
    assert np.allclose(a @ f.solve(b), b, atol=1e-10 * np.abs(b).max())


def test_kernels_refuse_bad_input():
    a = _random_spd(10, 0)
    args = [_t(a.indptr), _t(a.indices), _t(a.data)]
    with pytest.raises(RuntimeError, match="order is not a permutation"):
        C.ldl_factor(*args, torch.zeros(10, dtype=torch.int64))
    with pytest.raises(RuntimeError, match="order must be an int64 CPU tensor of 10"):
        C.ldl_factor(*args, torch.arange(9))
    bad = a.indices.copy()
    bad[0] = 10
    with pytest.raises(RuntimeError, match="column index 10 outside"):
        C.ldl_factor(args[0], _t(bad), args[2], torch.arange(10))
    with pytest.raises(RuntimeError, match="column index 10 outside"):
        C.nd_order(args[0], _t(bad), torch.zeros(0, dtype=torch.int64), 8)
    with pytest.raises(RuntimeError, match="last has 10"):
        C.nd_order(args[0], args[1], torch.tensor([10]), 8)
    with pytest.raises(RuntimeError, match="leaf must be >= 1"):
        C.nd_order(args[0], args[1], torch.zeros(0, dtype=torch.int64), 0)
