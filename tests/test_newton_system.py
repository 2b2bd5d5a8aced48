"""The assembled Newton system (torch_flatten.newton_system) and NewtonDirection's direct
solve: the per-tet blocks against autograd's Hessian of the reference density, the
assembled matrix against autograd's Hessian of the whole objective (template term, fitted h
and fixed vertices included), the positive-definiteness test on matrices of known inertia,
and the direct step against the system it says it solved."""
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from torch_flatten import ops
from torch_flatten.errors import ArgumentError
from torch_flatten.newton_system import (NewtonSystem, factor_if_positive_definite,
                                         hessian_blocks)
from torch_flatten.optim import FlipFreeGD, NewtonDirection
from torch_flatten.symmetric_dirichlet import (edge_matrices, sd_density_reference,
                                               sd_hessian_blocks, sd_hessian_vector_reference)

from kernel_params import C, RTOL, requires_extension
from slab_energy import dense_hessian, slab_energy, solve_from


def _random_tets(k, seed):
    """``k`` separate tets: random rest shapes, each deformed by a map with singular values
    in [0.4, 2] (compressions make negative twist eigenvalues)."""
    gen = torch.Generator().manual_seed(seed)
    rest = torch.randn(k, 4, 3, generator=gen, dtype=torch.float64)
    q1, _ = torch.linalg.qr(torch.randn(k, 3, 3, generator=gen, dtype=torch.float64))
    q2, _ = torch.linalg.qr(torch.randn(k, 3, 3, generator=gen, dtype=torch.float64))
    s = 0.4 + 1.6 * torch.rand(k, 3, generator=gen, dtype=torch.float64)
    a = q1 @ torch.diag_embed(s) @ q2
    a = a * torch.sign(torch.linalg.det(a))[:, None, None]        # proper: det > 0
    x = rest @ a.transpose(1, 2) + torch.randn(k, 1, 3, generator=gen, dtype=torch.float64)
    tets = torch.arange(4 * k).reshape(k, 4)
    rest, x = rest.reshape(-1, 3), x.reshape(-1, 3)
    em = edge_matrices(rest, tets)
    flip = torch.linalg.det(em) < 0                                 # orient every rest tet
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    rest_inv = torch.linalg.inv(edge_matrices(rest, tets))
    w = 0.5 + torch.rand(k, generator=gen, dtype=torch.float64)
    return x, tets, rest_inv, w


def test_blocks_are_the_autograd_hessian_of_the_density():
    x, tets, rest_inv, w = _random_tets(6, seed=3)
    blocks = sd_hessian_blocks(*ops.sd_hessian_frames(x, tets, rest_inv, w, clamp=False))
    assert blocks.shape == (6, 12, 12)
    for k in range(6):
        def density(y, k=k):
            v = x.clone()
            v[tets[k]] = y.reshape(4, 3)
            return w[k] * sd_density_reference(v, tets[k:k + 1], rest_inv[k:k + 1])[0]
        want = torch.autograd.functional.hessian(density, x[tets[k]].reshape(-1))
        assert torch.allclose(blocks[k], want, rtol=1e-9, atol=1e-9 * float(want.abs().max()))


def test_projected_blocks_are_psd_and_apply_as_the_hessian_vector_product():
    x, tets, rest_inv, w = _random_tets(40, seed=4)
    frames = ops.sd_hessian_frames(x, tets, rest_inv, w)            # clamped
    assert bool((ops.sd_hessian_frames(x, tets, rest_inv, w, clamp=False)[3] < 0).any())
    blocks = sd_hessian_blocks(*frames)
    assert torch.allclose(blocks, blocks.transpose(1, 2), atol=1e-12)
    lam = torch.linalg.eigvalsh(blocks)
    assert float(lam.min()) > -1e-10 * float(lam.max())
    gen = torch.Generator().manual_seed(5)
    v = torch.randn(x.shape, generator=gen, dtype=torch.float64)
    by_blocks = (blocks @ v[tets].reshape(-1, 12, 1)).reshape(-1, 3)  # separate tets
    want = sd_hessian_vector_reference(v, tets, *frames)
    assert torch.allclose(by_blocks, want[tets.reshape(-1)], atol=1e-11)


@requires_extension
@pytest.mark.parametrize("clamp", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_blocks_are_the_reference_blocks_exactly_symmetric(dtype, clamp):
    x, tets, rest_inv, w = _random_tets(50, seed=6)
    frames = [f.to(dtype) for f in ops.sd_hessian_frames(x, tets, rest_inv, w, clamp=clamp)]
    got = C.sd_hessian_blocks(*frames)
    want = sd_hessian_blocks(*frames)
    assert got.dtype == dtype and got.shape == (50, 12, 12)
    scale = float(want.abs().max())
    assert float((got - want).abs().max()) <= RTOL[dtype] * scale
    assert torch.equal(got, got.transpose(1, 2))
    assert torch.equal(hessian_blocks(*frames), got)          # the helper takes the kernel


@requires_extension
def test_compiled_blocks_empty_non_contiguous_and_bad_arguments():
    x, tets, rest_inv, w = _random_tets(6, seed=7)
    frames = ops.sd_hessian_frames(x, tets, rest_inv, w)
    assert C.sd_hessian_blocks(*(f[:0] for f in frames)).shape == (0, 12, 12)
    strided = [torch.stack([f, f], 1)[:, 0] for f in frames]     # every other tet's frames
    assert not strided[0].is_contiguous()
    assert torch.equal(C.sd_hessian_blocks(*strided), C.sd_hessian_blocks(*frames))
    u, rv, ls, la = frames
    with pytest.raises(RuntimeError, match="rv must be"):
        C.sd_hessian_blocks(u, rv[:-1], ls, la)
    with pytest.raises(RuntimeError, match="lam_sym dtype must match u"):
        C.sd_hessian_blocks(u, rv, ls.float(), la)
    with pytest.raises(RuntimeError, match="float32 or float64"):
        C.sd_hessian_blocks(*(f.to(torch.int64) for f in frames))


def test_unique_keys_by_marks_equal_numpy_unique(monkeypatch):
    """The marked table of newton_system._unique_keys gives np.unique's sorted values and
    inverse exactly, with repeats, both ends of the range and one key; above the table
    size it sorts."""
    from torch_flatten import newton_system
    gen = np.random.default_rng(3)
    for bound, m in ((1, 5), (97, 400), (600 * 600, 50000)):
        key = gen.integers(0, bound, m)
        key[:2] = (0, bound - 1)
        got, want = newton_system._unique_keys(key, bound), np.unique(key, return_inverse=True)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1].reshape(-1))
    monkeypatch.setattr(newton_system, "_MARK_KEYS", 10)
    key = gen.integers(0, 97, 400)
    got, want = newton_system._unique_keys(key, 97), np.unique(key, return_inverse=True)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


@pytest.mark.parametrize("fit_h", [False, True])
def test_system_factor_solves_its_matrix_and_refuses_an_indefinite_one(fit_h):
    """NewtonSystem.factor (the compiled factorisation straight from the blocks, its
    ordering kept between calls) against its own matrix, exact and projected, and None
    where factor_if_positive_definite of that matrix says it is not positive definite."""
    e = _energy(fit_h)
    n = e.n_verts
    free = np.ones(n, dtype=bool)
    free[[0, 5]] = False
    system = NewtonSystem(e.tets, n, free, e.template_hessian())
    gen = np.random.default_rng(1)
    seen = set()
    for seed, scale in ((1, 0.05), (2, 0.6), (3, 0.6)):
        x = _deformed(e, seed=seed, scale=scale)
        for clamp in (False, True):
            blocks = hessian_blocks(*ops.sd_hessian_frames(x, e.tets, e.rest_inv,
                                                           e.tet_weight, clamp=clamp))
            m = system.matrix(blocks)
            lu = system.factor(blocks)
            assert (lu is None) == (factor_if_positive_definite(m) is None)
            want_pd = bool(np.linalg.eigvalsh(m.toarray()).min() > 0)
            assert (lu is not None) == want_pd
            seen.add(want_pd)
            if lu is not None:
                b = gen.standard_normal(system.size)
                r = m @ lu.solve(b) - b
                assert np.abs(r).max() <= 1e-9 * np.abs(b).max()
    assert seen == {True, False}                 # both outcomes were exercised


def _energy(fit_h):
    return slab_energy(fit_h, semi_axes=(14.0, 10.0), half_thickness=3.0)


def _objective(e):
    """The whole objective in plain torch ops (the reference density, the template term by
    its definition), as a function of the flattened (N, 3) positions."""
    def f(y):
        x = y.reshape(-1, 3)
        sd = (e.tet_weight * sd_density_reference(x, e.tets, e.rest_inv)).sum()
        r = x[:, 2] - e.targets(x)
        return sd + (e.vert_weight * r * r).sum()
    return f


def _deformed(e, seed, scale=0.05):
    gen = torch.Generator().manual_seed(seed)
    return e.rest + scale * torch.randn(e.rest.shape, generator=gen, dtype=torch.float64)


@pytest.mark.parametrize("fit_h", [False, True])
def test_assembled_matrix_is_the_autograd_hessian_of_the_objective(fit_h):
    e = _energy(fit_h)
    x = _deformed(e, seed=1)
    n = e.n_verts
    free = np.ones(n, dtype=bool)
    free[[0, 5, 9]] = False
    system = NewtonSystem(e.tets, n, free, e.template_hessian())
    blocks = sd_hessian_blocks(*ops.sd_hessian_frames(x, e.tets, e.rest_inv, e.tet_weight,
                                                      clamp=False))
    got = system.matrix(blocks).toarray()
    full = torch.autograd.functional.hessian(_objective(e), x.reshape(-1)).numpy()
    dofs = (np.flatnonzero(free)[:, None] * 3 + np.arange(3)).reshape(-1)
    assert np.array_equal(system.free_dofs, dofs)
    want = full[np.ix_(dofs, dofs)]
    want = want + np.eye(len(dofs)) * 1e-9 * np.trace(want) / len(dofs)
    assert np.abs(got - want).max() <= 1e-10 * np.abs(want).max()


def test_positive_definite_test_on_matrices_of_known_inertia():
    gen = np.random.default_rng(0)
    q, _ = np.linalg.qr(gen.standard_normal((30, 30)))
    lam = np.linspace(0.5, 3.0, 30)
    spd = sp.csc_matrix(q @ np.diag(lam) @ q.T)
    lu = factor_if_positive_definite(spd)
    b = gen.standard_normal(30)
    assert lu is not None and np.allclose(spd @ lu.solve(b), b, atol=1e-12)
    lam[7] = -0.1                             # one negative eigenvalue
    assert factor_if_positive_definite(sp.csc_matrix(q @ np.diag(lam) @ q.T)) is None
    lam[7] = 0.0                              # singular
    singular = np.diag(np.r_[np.ones(29), 0.0])
    assert factor_if_positive_definite(sp.csc_matrix(singular)) is None
    # positive diagonal, indefinite: a test on the diagonal alone would pass it
    assert factor_if_positive_definite(sp.csc_matrix([[1.0, 2.0], [2.0, 1.0]])) is None


def _direction_at(e, x, fixed, direct_dofs):
    d = NewtonDirection(direct_dofs=direct_dofs)
    y = x.clone().requires_grad_(True)
    FlipFreeGD([y], e.tets, d, energy=e, tol=1e-6, fixed=fixed, local_solve=False)
    _, g = e.energy_and_grad(x)
    g[fixed] = 0
    return d, g


@pytest.mark.parametrize("squeeze", [1.0, 0.55])
def test_direct_step_solves_the_system_it_names(squeeze):
    """At a mild deformation the summed exact Hessian is positive definite and the step
    solves it; squeezed to 0.55 in z (twists negative in most tets) it is not, and the step
    solves the projected system instead."""
    e = _energy(False)
    x = _deformed(e, seed=2) * torch.tensor([1.0, 1.0, squeeze], dtype=torch.float64)
    fixed = torch.tensor([0, 5, 9])
    d, g = _direction_at(e, x, fixed, direct_dofs=10 ** 6)
    p = d(x, g)
    (kind,) = d.direct_steps[-1]
    assert d.cg_iterations[-1] == 0
    exact = ops.sd_hessian_frames(x, e.tets, e.rest_inv, e.tet_weight, clamp=False)
    h_exact, dofs = dense_hessian(e, exact, fixed)
    lam_min = np.linalg.eigvalsh(h_exact).min()
    assert kind == ("exact" if squeeze == 1.0 else "projected")
    assert (lam_min > 0) == (kind == "exact")
    frames = exact if kind == "exact" else ops.sd_hessian_frames(x, e.tets, e.rest_inv,
                                                                 e.tet_weight)
    h, _ = dense_hessian(e, frames, fixed)
    gf = g.reshape(-1)[dofs].numpy()
    pf = p.reshape(-1)[dofs].numpy()
    assert np.abs(h @ pf + gf).max() < 1e-6 * np.abs(gf).max()
    assert torch.equal(p[fixed], torch.zeros(3, 3, dtype=torch.float64))
    assert float((g * p).sum()) < 0                                 # a descent direction


def test_direct_dofs_is_checked_and_bounds_the_direct_solve():
    for bad in (-1, 1.5, True, "600"):
        with pytest.raises(ArgumentError, match="direct_dofs"):
            NewtonDirection(direct_dofs=bad)
    e = _energy(False)
    x = _deformed(e, seed=2)
    fixed = torch.tensor([0])
    free_dofs = 3 * (e.n_verts - 1)
    d, g = _direction_at(e, x, fixed, direct_dofs=free_dofs - 1)    # one too few: CG
    d(x, g)
    assert d.direct_steps == [] and d.cg_iterations[-1] > 0
    d, g = _direction_at(e, x, fixed, direct_dofs=free_dofs)
    d(x, g)
    assert len(d.direct_steps) == 1 and d.cg_iterations[-1] == 0


def test_a_direct_solve_reaches_the_cg_solves_minimum():
    """The same problem to a tight tolerance along both directions: one minimum, no
    flipped tet.  (The objective does not see an in-plane rigid motion, so the maps are
    compared after the best one: z as it is, x and y by Kabsch.)"""
    e = _energy(True)
    x0 = _deformed(e, seed=3, scale=0.3)
    ends = []
    for direct_dofs in (0, 10 ** 6):
        d = NewtonDirection(direct_dofs=direct_dofs)
        opt, x = solve_from(e, x0, d, local_solve=False)
        assert bool(opt.converged[0])
        assert bool((d.direct_steps != []) == (direct_dofs > 0))
        ends.append((float(e(x)[0]), x.clone()))
        vol = torch.linalg.det(edge_matrices(x, e.tets))
        assert float(vol.min()) > 0
    assert abs(ends[0][0] - ends[1][0]) < 1e-12 * abs(ends[0][0]) + 1e-14
    a, b = ends[0][1], ends[1][1]
    assert float((a[:, 2] - b[:, 2]).abs().max()) < 1e-5          # h too (its row's z)
    in_tet = torch.unique(e.tets.reshape(-1))                       # the h row's x, y are free
    a, b = a[in_tet], b[in_tet]
    pa, pb = a[:, :2] - a[:, :2].mean(0), b[:, :2] - b[:, :2].mean(0)
    uu, _, vt = torch.linalg.svd(pb.T @ pa)
    rot = uu @ vt
    assert float(torch.linalg.det(rot)) > 0
    assert float((pb @ rot - pa).abs().max()) < 1e-5


def test_a_system_that_cannot_be_factorised_falls_back_to_cg(monkeypatch):
    """With every factorisation refused, the step is CG's on the projected frames, with the
    preconditioner (left out of the direct set-up) factorised on first use: the step of a
    direction that never tried the direct solve."""
    from torch_flatten import optim
    e = _energy(False)
    x = _deformed(e, seed=2)
    fixed = torch.tensor([0, 5])
    cg, g = _direction_at(e, x, fixed, direct_dofs=0)
    want = cg(x, g)
    d, _ = _direction_at(e, x, fixed, direct_dofs=10 ** 6)
    assert d._precond is None                                      # not factorised yet
    assert d.ctx.laplacian is None                                 # nor the Laplacian built
    assert cg.ctx.laplacian is not None
    monkeypatch.setattr(optim.NewtonSystem, "factor", lambda self, blocks: None)
    p = d(x, g)
    assert d.direct_steps == [] and d.cg_iterations == cg.cg_iterations
    assert d._precond is not None and d.preconditioner.name == cg.preconditioner.name
    assert (d.ctx.laplacian != cg.ctx.laplacian).nnz == 0
    assert torch.equal(p, want)


def test_a_direction_that_reads_the_laplacian_directly_still_gets_it():
    """The Laplacian is left to ``DirectionContext.rest_laplacian`` only for a direction
    that says so (``lazy_laplacian``); one that reads ``ctx.laplacian`` in ``setup`` (the
    protocol before it) finds it there, the energy's."""
    e = _energy(False)
    seen = {}

    class Reads:
        name, unit_step, needs_laplacian, needs_energy = "reads", True, True, False

        def setup(self, ctx):
            seen["lap"] = ctx.laplacian

        def __call__(self, x, g):
            return -g

        def update(self, s, y, accepted):
            pass

        def reset(self, meshes):
            pass

    y = e.rest.clone().requires_grad_(True)
    FlipFreeGD([y], e.tets, Reads(), energy=e, tol=1e-6)
    assert sp.issparse(seen["lap"]) and (seen["lap"] != e.laplacian()).nnz == 0
    d = NewtonDirection(direct_dofs=10 ** 6)
    FlipFreeGD([e.rest.clone().requires_grad_(True)], e.tets, d, energy=e, tol=1e-6,
               fixed=torch.tensor([0]), local_solve=False)
    assert d.ctx.laplacian is None
    assert (d.ctx.rest_laplacian() != e.laplacian()).nnz == 0 and d.ctx.laplacian is not None
