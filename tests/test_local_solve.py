"""Local Newton solves (torch_flatten.local_solve): the pieces against hand-computed or
brute-force answers, the restricted energy against the whole one, and the solver with and
without them on a mesh where they run (a spur phantom through the pipeline) and on ones
where they must not."""
import dataclasses
import warnings

import numpy as np
import pytest
import torch

import torch_flatten as tf
from torch_flatten import phantoms as P
from torch_flatten.errors import ArgumentError
from torch_flatten.local_solve import (LocalSolver, _solve, concentrated_vertices,
                                       grow_region)
from torch_flatten.mesh import tet_signed_volumes
from torch_flatten.optim import FlipFreeGD, NewtonDirection

from kernel_params import BACKENDS, use_backend
from slab_energy import box_mesh, slab_energy, solve_from


# ---- the pieces ----------------------------------------------------------------------------

def test_concentrated_vertices_by_hand():
    g2 = torch.tensor([1.0, 8.0, 0.5, 0.5])
    # sorted 8, 1, .5, .5; cumulative 8, 9, 9.5, 10: 90 % (9) needs the first two
    assert concentrated_vertices(g2, 0.9).tolist() == [1, 0]
    assert concentrated_vertices(g2, 0.8).tolist() == [1]
    assert sorted(concentrated_vertices(g2, 1.0).tolist()) == [0, 1, 2, 3]
    # ties keep index order
    assert concentrated_vertices(torch.ones(4), 0.5).tolist() == [0, 1]
    assert concentrated_vertices(torch.zeros(0), 0.9).numel() == 0


def _neighbours(tets, v):
    return {int(w) for t in tets if v in t for w in t}


def test_grow_region_matches_brute_force():
    verts, tets = box_mesh()
    t = torch.as_tensor(tets)
    n = len(verts)
    seeds = torch.zeros(n, dtype=torch.bool)
    seeds[[0, n - 1]] = True
    for rings in range(3):
        free, touch = grow_region(t, seeds, rings)
        want = {0, n - 1}
        for _ in range(rings):
            want = set().union(*(_neighbours(tets.tolist(), v) for v in want))
        assert set(torch.nonzero(free).reshape(-1).tolist()) == want
        assert touch.tolist() == [bool(set(row) & want) for row in tets.tolist()]


@pytest.mark.parametrize("fit_h", [False, True])
def test_restricted_energy_changes_as_the_whole_one(fit_h):
    """Moving only vertices whose tets all lie in the mask changes the whole energy by
    exactly what the restricted energy changes, and their gradients agree."""
    e = slab_energy(fit_h, n_meshes=2)
    gen = torch.Generator().manual_seed(0)
    x = e.rest + 0.02 * torch.randn(e.rest.shape, generator=gen, dtype=torch.float64)
    n_mesh0 = int((e.vert_mesh == 0).sum()) - (1 if fit_h else 0)
    seeds = torch.zeros(e.n_verts, dtype=torch.bool)
    seeds[n_mesh0 + 7] = True                   # a vertex of mesh 1 only
    free, touch = grow_region(e.tets, seeds, 1)
    sub, verts = e.restrict(x, touch)
    assert sub.n_meshes == 1 and sub.h_row is None
    assert bool((e.vert_mesh[verts] == 1).all())
    move = torch.zeros_like(x)
    move[free] = 0.01 * torch.randn((int(free.sum()), 3), generator=gen, dtype=torch.float64)
    y = x + move
    whole = float(e(y).sum() - e(x).sum())
    part = float(sub(y[verts]) - sub(x[verts]))
    assert abs(whole - part) < 1e-13, (whole, part)
    g = e.energy_and_grad(y)[1]
    gs = sub.energy_and_grad(y[verts])[1]
    local_free = free[verts]
    assert torch.allclose(gs[local_free], g[verts[local_free]], atol=1e-14, rtol=0)


def test_local_solve_moves_only_free_vertices_and_lowers_the_energy():
    e = slab_energy(False)
    gen = torch.Generator().manual_seed(1)
    x = e.rest + 0.05 * torch.randn(e.rest.shape, generator=gen, dtype=torch.float64)
    assert tet_signed_volumes(x.numpy(), e.tets.numpy()).min() > 0
    seeds = torch.zeros(e.n_verts, dtype=torch.bool)
    seeds[12] = True
    free, touch = grow_region(e.tets, seeds, 1)
    sub, verts = e.restrict(x, touch)
    local_free = free[verts]
    xs, its = _solve(sub, x[verts], torch.nonzero(~local_free).reshape(-1), tol=1e-10,
                     max_iter=50, preconditioner="auto")
    assert int(its[0]) >= 1
    assert torch.equal(xs[~local_free], x[verts][~local_free])
    y = x.clone()
    y[verts] = xs
    assert float(e(y)) < float(e(x))
    assert tet_signed_volumes(y.numpy(), e.tets.numpy()).min() > 0
    assert float(sub.energy_and_grad(xs)[1][local_free].norm()) < 1e-10


# ---- the solver with them ------------------------------------------------------------------

def test_options_are_checked():
    v, t, _ = P.phantom_mesh(P.make_phantom("bowl", seed=1), spacing=8.0, layers=2)
    with pytest.raises(ArgumentError, match="local_solve"):
        tf.flatten_mesh(v, t, local_solve="yes")
    e = slab_energy(False)
    x = e.rest.clone().requires_grad_(True)
    with pytest.raises(ArgumentError, match="local_solve"):
        FlipFreeGD([x], e.tets, "lbfgs", energy=e, tol=1e-4, local_solve=True)
    with pytest.raises(ArgumentError, match="local_solve"):
        FlipFreeGD([x], e.tets, "newton", energy=e, tol=0.0, local_solve=True)
    assert FlipFreeGD([x], e.tets, "newton", energy=e, tol=1e-4).local is not None
    assert FlipFreeGD([x], e.tets, "newton", energy=e, tol=1e-4, local_solve=False).local is None
    assert FlipFreeGD([x], e.tets, "lbfgs", energy=e, tol=1e-4).local is None


def test_a_solve_that_converges_fast_is_unchanged_bitwise():
    """On a mesh whose gradient falls fast, the rule never fires: the same map, bitwise."""
    v, t, _ = P.phantom_mesh(P.make_phantom("bowl", seed=1), spacing=6.0, layers=2)
    on = tf.flatten_mesh(v, t, voxel_size=3.0)
    off = tf.flatten_mesh(v, t, voxel_size=3.0, local_solve=False)
    assert on.metrics["local_iterations"] == 0 and off.metrics["local_iterations"] == 0
    assert on.iterations == off.iterations
    assert np.array_equal(on.verts, off.verts)


@pytest.fixture(scope="module")
def spur_input(tmp_path_factory):
    """The pipeline's solver input of the spur phantom (seed 0) at 1,500 tets: a 2-voxel
    spur on the fetal side that the template folds over into its plane."""
    from torch_flatten.pipeline import prepare_subject
    d = tmp_path_factory.mktemp("spur")
    files = P.write_phantom(P.make_family("spur", 0), str(d), "spur", surroundings=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prep = prepare_subject(files["seg"], files["image"], target_tets=1500)
    inp = prep.solver_input()
    return {k: inp[k] for k in ("verts", "tets", "h_init", "voxel_size", "rim_vertices")}


def test_local_solves_cut_the_iterations_of_a_crawling_solve(spur_input):
    off = tf.flatten_mesh(**spur_input, local_solve=False)
    on = tf.flatten_mesh(**spur_input)
    assert off.metrics["local_iterations"] == 0
    assert on.metrics["local_iterations"] > 0
    assert on.converged and off.converged and on.grad_norm < 1e-4
    assert on.iterations < off.iterations, (on.iterations, off.iterations)
    # the same minimum, to what the gradient tolerance leaves open
    assert abs(on.metrics["energy"] - off.metrics["energy"]) < 2e-5
    assert on.metrics["flipped_tets"] == 0
    assert tet_signed_volumes(on.verts, on.tets).min() > 0
    again = tf.flatten_mesh(**spur_input)
    assert np.array_equal(again.verts, on.verts)      # deterministic


@pytest.mark.parametrize("backend", [b for b in BACKENDS if b.id != "cpu-cpp"])
def test_local_solves_on_every_backend(spur_input, backend, monkeypatch):
    """The pure-torch ops and CUDA reach the compiled CPU path's minimum with local solves
    (the Hessian product without the op picks the same backend as the ops)."""
    ref = tf.flatten_mesh(**spur_input)
    device = use_backend(backend, monkeypatch)
    r = tf.flatten_mesh(**spur_input, device=device)
    assert r.converged and r.metrics["local_iterations"] > 0
    assert abs(r.metrics["energy"] - ref.metrics["energy"]) < 2e-5
    assert r.metrics["flipped_tets"] == 0
    assert tet_signed_volumes(r.verts, r.tets).min() > 0


def test_in_a_batch_only_the_crawling_mesh_gets_local_solves(spur_input):
    v, t, _ = P.phantom_mesh(P.make_phantom("bowl", seed=1), spacing=6.0, layers=2)
    bowl = {"verts": v, "tets": t, "voxel_size": 3.0}
    spur = dict(spur_input)
    spur["rim_vertices"] = spur_input["rim_vertices"]
    on = tf.flatten_batch([bowl, spur])
    off = tf.flatten_batch([bowl, spur], local_solve=False)
    assert on[0].metrics["local_iterations"] == 0
    assert on[1].metrics["local_iterations"] > 0
    assert all(r.converged for r in on + off)
    assert on[1].iterations < off[1].iterations
    assert abs(on[1].metrics["energy"] - off[1].metrics["energy"]) < 2e-5
    assert abs(on[0].metrics["energy"] - off[0].metrics["energy"]) < 1e-6
    assert all(r.metrics["flipped_tets"] == 0 for r in on)


def _local_solver_with(share):
    """:class:`LocalSolver` with ``small_region = share`` (FlipFreeGD builds its own)."""
    @dataclasses.dataclass
    class WithSmallRegion(LocalSolver):
        small_region: float = share
    return WithSmallRegion


def test_a_small_region_is_solved_before_the_crawl(spur_input, monkeypatch):
    """Without the slowness test (every region counting as small), the spur's local solve
    comes before its gradient stops halving: fewer whole iterations, the same minimum.
    With the default share its regions (a fifth of its 1,500 tets and more) are not small,
    and the solve is the one without the rule, bitwise."""
    from torch_flatten import optim
    runs = {}
    for name, share in (("never", 0.0), ("default", None), ("every", 1.0)):
        with monkeypatch.context() as mp:
            if share is not None:
                mp.setattr(optim, "LocalSolver", _local_solver_with(share))
            runs[name] = tf.flatten_mesh(**spur_input)
    never, default, every = runs["never"], runs["default"], runs["every"]
    assert np.array_equal(default.verts, never.verts)
    assert every.iterations < never.iterations, (every.iterations, never.iterations)
    assert every.converged and every.grad_norm < 1e-4 and every.metrics["flipped_tets"] == 0
    assert abs(every.metrics["energy"] - never.metrics["energy"]) < 2e-5
    assert tet_signed_volumes(every.verts, every.tets).min() > 0


def test_a_region_counts_as_small_by_its_share_of_its_meshs_tets():
    """``_small_enough`` keeps a mesh there only for a small region when its region's tets
    are at most ``small_region`` of its tets (counted here by hand), takes a larger one out
    of the region and does not try it again for ``gap`` iterations; a crawling mesh stays
    whatever its region."""
    e = slab_energy(False, n_meshes=2)
    solver = LocalSolver(e, 1e-4)
    tm, vm = e.tet_mesh, e.vert_mesh
    per_mesh = torch.bincount(tm, minlength=2)
    first = [int(torch.nonzero(vm == b)[0]) for b in range(2)]
    seeds = torch.zeros(e.n_verts, dtype=torch.bool)
    seeds[first] = True
    free, touch = grow_region(e.tets, seeds, 0)
    share = [float(touch[tm == b].sum()) / float(per_mesh[b]) for b in range(2)]
    assert 0 < share[0] < 0.5 and 0 < share[1] < 0.5
    its = torch.tensor([5, 5])
    early = torch.tensor([True, True])
    solver.small_region = max(share) * 1.01                       # both small
    assert solver._small_enough([0, 1], early, free.clone(), touch.clone(), its) == [0, 1]
    solver.small_region = min(share) * 0.99                       # neither
    f, t = free.clone(), touch.clone()
    assert solver._small_enough([0, 1], early, f, t, its) == []
    assert not f.any() and not t.any() and solver._refused.tolist() == [5, 5]
    f, t = free.clone(), touch.clone()                           # mesh 0 is crawling
    assert solver._small_enough([0, 1], torch.tensor([False, True]), f, t, its) == [0]
    assert torch.equal(t, touch & (tm == 0)) and torch.equal(f, free & (vm == 0))


# ---- the inner loop ------------------------------------------------------------------------

@pytest.mark.parametrize("model_dtype", [torch.float64, torch.float32])
def test_hessian_vector_without_the_op_equals_the_op(model_dtype):
    """The product the CG applies is the op's (on ``v`` cast to the frames' dtype, and
    back, where the model is float32 in a float64 solve), bitwise."""
    from torch_flatten import ops
    e = slab_energy(True)
    gen = torch.Generator().manual_seed(2)
    x = e.rest + 0.02 * torch.randn(e.rest.shape, generator=gen, dtype=torch.float64)
    xx = x.clone().requires_grad_(True)
    opt = FlipFreeGD([xx], e.tets, NewtonDirection(model_dtype=model_dtype), energy=e,
                     tol=1e-4)
    d = opt.direction
    eig = d._eigensystem(x)
    assert eig[0].dtype == model_dtype
    v = torch.randn(x.shape, generator=gen, dtype=torch.float64)
    want = (ops.sd_hessian_vector(v.to(model_dtype), e.tets, *eig).double()
            + e.template_hessian_vector(v))
    assert torch.equal(d.hessian_vector(v, eig), want)
    assert torch.equal(d.hessian_vector(v.t().contiguous().t(), eig), want)  # any layout
    with pytest.raises(ValueError, match="hessian_vector"):
        d.hessian_vector(v[:-1], eig)
    with pytest.raises(ValueError, match="hessian_vector"):       # narrower than the frames
        d.hessian_vector(v.float(), [f.double() for f in eig])


@pytest.mark.parametrize("rule", [{"forcing": 1e-3, "model_stop": 0.0},    # residual test
                                  {"model_stop": 0.001}])                  # model test
def test_one_mesh_cg_is_the_batched_cg_bitwise(rule, monkeypatch):
    """The one-mesh CG in Python (Python-number tests; the loop that runs where the
    compiled ``newton_pcg`` does not) takes the same step as the per-mesh masked CG,
    bitwise, on a bent start where CG runs many iterations, whichever test stops it."""
    from torch_flatten import optim
    monkeypatch.setattr(optim, "_newton_pcg_kernel", lambda *_: None)
    e = slab_energy(True)
    x = e.rest.clone()
    x[:, 2] += 0.05 * x[:, 0] ** 2                     # bend it
    xx = x.clone().requires_grad_(True)
    opt = FlipFreeGD([xx], e.tets, NewtonDirection(**rule), energy=e, tol=1e-4)
    d = opt.direction
    g = e.energy_and_grad(x)[1]
    eig = d._eigensystem(x)
    gn = torch.sqrt(d._dot(g, g))
    eta = torch.full_like(gn, rule.get("forcing", 0.0))
    p1, its1 = d._cg_one(g, eig, eta, gn)
    p2, its2 = d._cg_batched(g, eig, eta, gn)
    assert its1 == its2 and 5 < its1 < d.cg_max
    assert torch.equal(p1, p2)


def test_fixed_vertices_stay_put_through_local_solves(spur_input, monkeypatch):
    """A FlipFreeGD solve with fixed vertices: local solves run, and neither they nor the
    whole steps move a fixed vertex."""
    from torch_flatten import flatten as fl
    got = {}

    def spy(energy, x0, **kw):
        got["energy"], got["x0"] = energy, x0
        return run(energy, x0, **kw)
    run = fl._run
    monkeypatch.setattr(fl, "_run", spy)
    tf.flatten_mesh(**spur_input, max_iter=1)
    e, x0 = got["energy"], got["x0"]
    fixed = torch.arange(0, 40, 4)
    opt, x = solve_from(e, x0, "newton", tol=1e-4, max_steps=60, fixed=fixed)
    assert bool(opt.converged[0])
    assert int(opt.local.solves[0]) >= 1
    assert torch.equal(x.detach()[fixed], x0[fixed])
    assert tet_signed_volumes(x.detach().numpy(), e.tets.numpy()).min() > 0


def test_local_solves_find_the_same_minimum(spur_input):
    """Solved far past the default tolerance, with and without local solves, the spur
    mesh ends at one minimum: the same energy, h and map (the default tolerance leaves
    1e-5 of energy open, which is where the two differ there)."""
    off = tf.flatten_mesh(**spur_input, tol=1e-7, local_solve=False)
    on = tf.flatten_mesh(**spur_input, tol=1e-7)
    assert off.converged and on.converged and on.metrics["local_iterations"] > 0
    assert abs(on.metrics["energy"] - off.metrics["energy"]) < 1e-9
    assert abs(on.h - off.h) < 1e-5
    assert np.abs(on.verts - off.verts).max() < 0.02          # mm, on a ~100 mm map


def test_meshes_that_qualify_together_share_one_local_solve(spur_input):
    """[bowl, spur, spur]: the two spurs qualify at the same iteration and are solved as
    meshes 0 and 1 of one local problem (renumbered from 1 and 2); both reach the single
    solve's minimum.  (Two copies of one mesh in a batch need not end bitwise equal, with
    or without local solves: the batch's preconditioner orders them differently.)"""
    v, t, _ = P.phantom_mesh(P.make_phantom("bowl", seed=1), spacing=6.0, layers=2)
    bowl = {"verts": v, "tets": t, "voxel_size": 3.0}
    single = tf.flatten_mesh(**spur_input)
    rs = tf.flatten_batch([bowl, dict(spur_input), dict(spur_input)])
    assert rs[0].metrics["local_iterations"] == 0
    assert rs[1].metrics["local_iterations"] > 0 and rs[2].metrics["local_iterations"] > 0
    for r in rs:
        assert r.converged and r.metrics["flipped_tets"] == 0
        assert tet_signed_volumes(r.verts, r.tets).min() > 0
    for r in rs[1:]:
        assert abs(r.metrics["energy"] - single.metrics["energy"]) < 2e-5


def test_small_local_problems_factorise_their_newton_systems(spur_input, monkeypatch):
    """By default a local problem of at most ``local_solve.DIRECT_DOFS`` unknowns solves
    each Newton system by factorisation (no CG iteration); forced back to CG, the solve
    reaches the same minimum."""
    from torch_flatten import local_solve as L
    seen = []
    setup = NewtonDirection.setup

    def spy(self, ctx):
        setup(self, ctx)
        seen.append(self)
    monkeypatch.setattr(NewtonDirection, "setup", spy)
    direct = tf.flatten_mesh(**spur_input, tol=1e-7)
    local = [d for d in seen[1:]]
    assert local and all(d.direct_dofs == L.DIRECT_DOFS > 0 for d in local)
    assert all(d.direct_steps and set(d.cg_iterations) == {0} for d in local)
    assert {k for d in local for step in d.direct_steps for k in step} <= {"exact", "projected"}
    solve = L._solve
    monkeypatch.setattr(L, "_solve", lambda *a, **k: solve(*a, **{**k, "direct_dofs": 0}))
    seen.clear()
    cg = tf.flatten_mesh(**spur_input, tol=1e-7)
    assert all(d.direct_steps == [] for d in seen)
    for r in (direct, cg):
        assert r.converged and r.metrics["local_iterations"] > 0
        assert r.metrics["flipped_tets"] == 0
    assert abs(direct.metrics["energy"] - cg.metrics["energy"]) < 1e-9
