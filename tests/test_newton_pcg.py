"""The compiled Newton CG (``csrc/newton_pcg``, ``NewtonDirection._cg_one`` with the
extension and the LU or the multigrid preconditioner): the step against the dense Newton
system it solves, against the Python loop it replaces under every stopping rule, a whole
solve against the Python one, and the kernels' refusals of bad input."""
import numpy as np
import pytest
import torch

from torch_flatten import ops, optim
from torch_flatten.energy import FlattenEnergy
from torch_flatten.optim import FlipFreeGD, NewtonDirection
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten.symmetric_dirichlet import edge_matrices

from kernel_params import C, requires_extension
from slab_energy import dense_hessian, slab_energy, solve_from

pytestmark = requires_extension
KERNEL = optim._newton_pcg_kernel             # before any test patches it
PRECONDITIONERS = ["lu", "amg"]


def _python_loop(*_):
    return None


def _energy(fit_h, preconditioner="lu", n_meshes=1):
    """The small slab for LU; for AMG a bowl whose template term weighs every vertex,
    so that a fitted h's row is dense enough to be split off (one per mesh)."""
    if preconditioner == "lu":
        return slab_energy(fit_h, n_meshes=n_meshes, semi_axes=(14.0, 10.0),
                           half_thickness=3.0)
    v, t, _ = curved_slab_mesh(shape="bowl", spacing=3.0, semi_axes=(20.0, 14.0),
                               half_thickness=4.0, layers=2, radius=60.0)    # 375 vertices
    sign = np.where(v[:, 2] > v[:, 2].mean(), 1.0, -1.0)
    return FlattenEnergy.concatenate([
        {"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
         "target": sign * 3.0, "vert_weight": np.full(len(v), 1.0 / len(v)),
         "fit_h": fit_h, "h0": 2.5, "side_sign": sign} for _ in range(n_meshes)])


def _deformed(e, seed, scale=0.05):
    gen = torch.Generator().manual_seed(seed)
    return e.rest + scale * torch.randn(e.rest.shape, generator=gen, dtype=torch.float64)


def _step(e, x, fixed, compiled, monkeypatch, preconditioner="lu", **options):
    """One Newton direction at ``x`` (its CG compiled or not, preconditioned by LU or
    AMG) and the gradient it saw."""
    monkeypatch.setattr(optim, "_newton_pcg_kernel", KERNEL if compiled else _python_loop)
    d = NewtonDirection(**options)
    y = x.clone().requires_grad_(True)
    FlipFreeGD([y], e.tets, d, energy=e, tol=1e-6, fixed=fixed, local_solve=False,
               preconditioner=preconditioner)
    assert d.preconditioner.name == preconditioner
    if preconditioner == "amg":               # a real cycle: levels and the fitted h's row
        assert len(d.preconditioner.levels) >= 2
        fitted_h = e.n_verts > len(torch.unique(e.tets))     # its vertex is in no tet
        assert len(d.preconditioner.dense) == int(fitted_h)
    _, g = e.energy_and_grad(x)
    if fixed is not None:
        g[fixed] = 0
    calls = []
    if compiled:                              # the step must come from the kernel
        monkeypatch.setattr(optim, "_newton_pcg_kernel", lambda kind="lu": (
            lambda *a: calls.append(kind) or KERNEL(kind)(*a)))
    p = d(x, g)
    assert calls == ([preconditioner] if compiled else [])
    return p, d.cg_iterations[-1], g


@pytest.mark.parametrize("preconditioner", PRECONDITIONERS)
@pytest.mark.parametrize("fit_h", [False, True])
@pytest.mark.parametrize("fixed", [None, [0, 5, 9]])
def test_compiled_step_solves_the_newton_system(fit_h, fixed, preconditioner, monkeypatch):
    """Run to a residual of 1e-10 |g|, the step solves the projected Newton system built
    column by column from the reference product (template term, fitted h, fixed rows)."""
    e = _energy(fit_h, preconditioner)
    x = _deformed(e, seed=1) * torch.tensor([1.0, 1.0, 0.7], dtype=torch.float64)
    fx = None if fixed is None else torch.tensor(fixed)
    p, its, g = _step(e, x, fx, True, monkeypatch, preconditioner, cg_max=400, forcing=1e-10,
                      model_stop=0.0, tol_share=0.0)
    frames = ops.sd_hessian_frames(x, e.tets, e.rest_inv, e.tet_weight)
    h, dofs = dense_hessian(e, frames, [] if fixed is None else fixed)
    gf, pf = g.reshape(-1)[dofs].numpy(), p.reshape(-1)[dofs].numpy()
    assert 1 < its < 400
    assert np.abs(h @ pf + gf).max() < 1e-8 * np.abs(gf).max()
    if fixed is not None:
        assert torch.equal(p[fx], torch.zeros(len(fixed), 3, dtype=torch.float64))


@pytest.mark.parametrize("options", [
    {},                                            # the default model test
    {"cg_max": 3, "model_stop": 0.0},              # the iteration cap
    {"model_stop": 0.0, "forcing": 0.3},           # the residual test alone
    {"model_stop": 0.0, "tol_share": 0.0, "cg_max": 7},
], ids=["model", "cap", "residual", "cap-only"])
@pytest.mark.parametrize("fit_h,fixed", [(False, None), (True, [0, 5, 9])])
@pytest.mark.parametrize("preconditioner", PRECONDITIONERS)
def test_compiled_loop_is_the_python_loop(options, fit_h, fixed, preconditioner, monkeypatch):
    """The same iterations and the same step to rounding: the kernel runs the Python
    loop's operations, with its sums in another order."""
    e = _energy(fit_h, preconditioner)
    x = _deformed(e, seed=4, scale=0.2)
    fx = None if fixed is None else torch.tensor(fixed)
    want, its_py, _ = _step(e, x, fx, False, monkeypatch, preconditioner, **options)
    got, its, _ = _step(e, x, fx, True, monkeypatch, preconditioner, **options)
    assert its == its_py
    if "cg_max" in options:
        assert its == options["cg_max"]
    assert float((got - want).abs().max()) <= 1e-10 * float(want.abs().max())


@pytest.mark.parametrize("options", [{}, {"model_stop": 0.0, "forcing": 1e-4}],
                         ids=["model", "residual"])
@pytest.mark.parametrize("preconditioner", PRECONDITIONERS)
def test_compiled_loop_is_the_batched_python_loop(options, preconditioner, monkeypatch):
    """Two meshes in one solve, each with its own alpha, beta and stopping, the second
    with a zero gradient (it must not move): the per-mesh Python loop's iterations and
    step, to rounding."""
    e = _energy(True, preconditioner, n_meshes=2)            # AMG: two dense rows
    x = _deformed(e, seed=5, scale=0.2)
    steps = []
    for compiled in (False, True):
        monkeypatch.setattr(optim, "_newton_pcg_kernel", KERNEL if compiled else _python_loop)
        d = NewtonDirection(**options)
        y = x.clone().requires_grad_(True)
        FlipFreeGD([y], e.tets, d, energy=e, vert_mesh=e.vert_mesh, n_meshes=2,
                   tol=1e-6, local_solve=False, preconditioner=preconditioner)
        assert d.ctx.n_meshes == 2 and d.preconditioner.name == preconditioner
        if preconditioner == "amg":
            assert len(d.preconditioner.dense) == 2
        _, g = e.energy_and_grad(x)
        second = d.ctx.vert_mesh == 1
        g[second] = 0
        steps.append((d(x, g), d.cg_iterations[-1], second))
    (want, its_py, second), (got, its, _) = steps
    assert its == its_py > 1
    assert torch.equal(got[second], torch.zeros_like(got[second]))
    assert float((got - want).abs().max()) <= 1e-10 * float(want.abs().max())


@pytest.mark.parametrize("preconditioner", PRECONDITIONERS)
def test_compiled_and_python_solves_reach_one_minimum(preconditioner, monkeypatch):
    e = _energy(True, preconditioner)
    x0 = _deformed(e, seed=3, scale=0.3)
    ends = []
    for compiled in (False, True):
        monkeypatch.setattr(optim, "_newton_pcg_kernel", KERNEL if compiled else _python_loop)
        # The bowl's gradient floors at about 5e-9 in float64.
        opt, x = solve_from(e, x0, NewtonDirection(), local_solve=False,
                            preconditioner=preconditioner,
                            tol=1e-9 if preconditioner == "lu" else 1e-7)
        assert bool(opt.converged[0])
        assert float(torch.linalg.det(edge_matrices(x, e.tets)).min()) > 0
        ends.append(float(e(x)[0]))
    assert abs(ends[0] - ends[1]) < 1e-12 * abs(ends[0])


def test_float32_model_keeps_the_python_loop(monkeypatch):
    e = _energy(False)
    x = _deformed(e, seed=2)
    calls = []
    monkeypatch.setattr(optim, "_newton_pcg_kernel", lambda kind="lu": (
        lambda *a: calls.append(1) or KERNEL(kind)(*a)))
    for options, preconditioner in (({"model_dtype": torch.float32}, "lu"),
                                    ({"model_dtype": torch.float32}, "amg")):
        d = NewtonDirection(**options)
        y = x.clone().requires_grad_(True)
        FlipFreeGD([y], e.tets, d, energy=e, tol=1e-6, local_solve=False,
                   preconditioner=preconditioner)
        _, g = e.energy_and_grad(x)
        p = d(x, g)
        assert d.cg_iterations[-1] > 1 and float((g * p).sum()) < 0
    assert calls == []


def _kernel_args(preconditioner="lu", n_fixed=0):
    """The raw ``newton_pcg`` (LU, on the slab) or ``newton_pcg_amg`` (on the bowl, its
    fitted h one dense row) arguments at a deformed start."""
    e = _energy(True, preconditioner)
    x = _deformed(e, seed=2)
    d = NewtonDirection()
    y = x.clone().requires_grad_(True)
    FlipFreeGD([y], e.tets, d, energy=e, tol=1e-6, local_solve=False,
               preconditioner=preconditioner)
    _, g = e.energy_and_grad(x)
    frames = ops.sd_hessian_frames(x, e.tets, e.rest_inv, e.tet_weight)
    _, (t_ip, t_ix, t_x, _, vm), factor = d._compiled_cg_args(g, frames)
    fixed = torch.arange(n_fixed, dtype=torch.int64)
    gn = torch.sqrt((g * g).sum()).reshape(1)
    return [g, e.tets, *frames, t_ip, t_ix, t_x, fixed, vm, gn, torch.full_like(gn, 1e-8),
            *factor, 60, 0.05]


def test_kernel_takes_non_contiguous_inputs():
    args = _kernel_args()
    want, its = C.newton_pcg(*args)
    g = args[0]
    wide = torch.zeros(g.shape[0], 6, dtype=g.dtype)
    wide[:, ::2] = g
    args[0] = wide[:, ::2]                         # a strided view of the same values
    assert not args[0].is_contiguous()
    got, its2 = C.newton_pcg(*args)
    assert torch.equal(got, want) and int(its2) == int(its)


def test_kernel_refuses_bad_input():
    args = _kernel_args()
    n = args[0].shape[0]

    def refused(i, value, match):
        bad = list(args)
        bad[i] = value
        with pytest.raises(RuntimeError, match=match):
            C.newton_pcg(*bad)

    refused(0, args[0].float(), "float64")
    refused(9, torch.tensor([n]), f"fixed vertex {n} outside")
    refused(7, torch.full_like(args[7], n), "template column index")
    refused(10, torch.ones_like(args[10]), r"vert_mesh\[0\] = 1 outside \[0, 1\)")
    refused(11, args[11].repeat(2), "gn and eta must be")
    refused(13, args[13][:-1], "rows")                        # a factor of n - 1 rows
    refused(20, torch.zeros_like(args[20]), "perm_r is not a permutation")
    tets = args[1].clone()
    tets[3, 2] = n
    refused(1, tets, r"tets\[3\] has a vertex index outside")
    refused(22, 0, "cg_max must be >= 1")


def test_amg_kernel_refuses_bad_input():
    args = _kernel_args("amg")
    n = args[0].shape[0]
    levels, coarse, dense, w, s_chol = args[13], args[14], args[15], args[19], args[20]
    assert len(levels) >= 9 and len(dense) == 1

    def refused(i, value, match):
        bad = list(args)
        bad[i] = value
        with pytest.raises(RuntimeError, match=match):
            C.newton_pcg_amg(*bad)

    refused(13, levels[:-1], "nine tensors per level")
    refused(13, [levels[0][:-1]] + levels[1:], "A indptr must have")   # a level of n - 1 rows
    bad_a = levels[1].clone()
    bad_a[0] = n + 5
    refused(13, [levels[0], bad_a] + levels[2:], "A has a column index")
    refused(14, coarse[:-1], "coarse inverse must be")
    refused(15, torch.tensor([n]), f"dense row {n} outside")
    refused(19, w[:-1], "w must be")
    refused(20, torch.zeros_like(s_chol), "zero on its diagonal")
    refused(21, -1, "sweeps must be >= 0")
    refused(0, args[0].float(), "float64")


def test_amg_kernel_without_dense_rows_or_levels(monkeypatch):
    """No dense row (no fitted h) and a single level (the coarse inverse alone): the
    compiled step equals the Python loop's."""
    e = _energy(False, "amg")
    x = _deformed(e, seed=6, scale=0.2)
    for max_coarse in (64, 10 ** 6):
        steps = []
        for compiled in (False, True):
            monkeypatch.setattr(optim, "_newton_pcg_kernel", KERNEL if compiled else _python_loop)
            d = NewtonDirection(model_stop=0.0, forcing=1e-6)
            y = x.clone().requires_grad_(True)
            FlipFreeGD([y], e.tets, d, energy=e, tol=1e-6, local_solve=False,
                       preconditioner="amg")
            if max_coarse > 64:               # the same matrix as one dense level
                pcd = d.preconditioner
                d.preconditioner = type(pcd)(pcd.levels[0][0], max_coarse=max_coarse)
            assert len(d.preconditioner.dense) == 0
            assert (len(d.preconditioner.levels) == 1) == (max_coarse > 64)
            _, g = e.energy_and_grad(x)
            steps.append((d(x, g), d.cg_iterations[-1]))
        (want, its_py), (got, its) = steps
        assert its == its_py > 1
        assert float((got - want).abs().max()) <= 1e-10 * float(want.abs().max())
