"""The compiled Newton CG (``csrc/newton_pcg``, ``NewtonDirection._cg_one`` with the
extension and the LU preconditioner): the step against the dense Newton system it solves,
against the Python loop it replaces under every stopping rule, a whole solve against the
Python one, and the kernel's refusals of bad input."""
import numpy as np
import pytest
import torch

from torch_flatten import ops, optim
from torch_flatten.optim import FlipFreeGD, NewtonDirection
from torch_flatten.symmetric_dirichlet import edge_matrices

from kernel_params import C, requires_extension
from slab_energy import dense_hessian, slab_energy, solve_from

pytestmark = requires_extension
KERNEL = optim._newton_pcg_kernel             # before any test patches it


def _energy(fit_h):
    return slab_energy(fit_h, semi_axes=(14.0, 10.0), half_thickness=3.0)


def _deformed(e, seed, scale=0.05):
    gen = torch.Generator().manual_seed(seed)
    return e.rest + scale * torch.randn(e.rest.shape, generator=gen, dtype=torch.float64)


def _step(e, x, fixed, compiled, monkeypatch, **options):
    """One Newton direction at ``x`` (its CG compiled or not) and the gradient it saw."""
    monkeypatch.setattr(optim, "_newton_pcg_kernel",
                        KERNEL if compiled else (lambda: None))
    d = NewtonDirection(**options)
    y = x.clone().requires_grad_(True)
    FlipFreeGD([y], e.tets, d, energy=e, tol=1e-6, fixed=fixed, local_solve=False)
    _, g = e.energy_and_grad(x)
    if fixed is not None:
        g[fixed] = 0
    calls = []
    if compiled:                              # the step must come from the kernel
        kernel = KERNEL()
        monkeypatch.setattr(optim, "_newton_pcg_kernel",
                            lambda: (lambda *a: calls.append(1) or kernel(*a)))
    p = d(x, g)
    assert len(calls) == int(compiled)
    return p, d.cg_iterations[-1], g


@pytest.mark.parametrize("fit_h", [False, True])
@pytest.mark.parametrize("fixed", [None, [0, 5, 9]])
def test_compiled_step_solves_the_newton_system(fit_h, fixed, monkeypatch):
    """Run to a residual of 1e-10 |g|, the step solves the projected Newton system built
    column by column from the reference product (template term, fitted h, fixed rows)."""
    e = _energy(fit_h)
    x = _deformed(e, seed=1) * torch.tensor([1.0, 1.0, 0.7], dtype=torch.float64)
    fx = None if fixed is None else torch.tensor(fixed)
    p, its, g = _step(e, x, fx, True, monkeypatch, cg_max=400, forcing=1e-10, model_stop=0.0,
                      tol_share=0.0)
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
def test_compiled_loop_is_the_python_loop(options, fit_h, fixed, monkeypatch):
    """The same iterations and the same step to rounding: the kernel runs the Python
    loop's operations, with its sums in another order."""
    e = _energy(fit_h)
    x = _deformed(e, seed=4, scale=0.2)
    fx = None if fixed is None else torch.tensor(fixed)
    want, its_py, _ = _step(e, x, fx, False, monkeypatch, **options)
    got, its, _ = _step(e, x, fx, True, monkeypatch, **options)
    assert its == its_py
    if "cg_max" in options:
        assert its == options["cg_max"]
    assert float((got - want).abs().max()) <= 1e-10 * float(want.abs().max())


@pytest.mark.parametrize("options", [{}, {"model_stop": 0.0, "forcing": 1e-4}],
                         ids=["model", "residual"])
def test_compiled_loop_is_the_batched_python_loop(options, monkeypatch):
    """Two meshes in one solve, each with its own alpha, beta and stopping, the second
    with a zero gradient (it must not move): the per-mesh Python loop's iterations and
    step, to rounding."""
    e = slab_energy(True, n_meshes=2, semi_axes=(14.0, 10.0), half_thickness=3.0)
    x = _deformed(e, seed=5, scale=0.2)
    steps = []
    for compiled in (False, True):
        monkeypatch.setattr(optim, "_newton_pcg_kernel",
                            KERNEL if compiled else (lambda: None))
        d = NewtonDirection(**options)
        y = x.clone().requires_grad_(True)
        FlipFreeGD([y], e.tets, d, energy=e, vert_mesh=e.vert_mesh, n_meshes=2,
                   tol=1e-6, local_solve=False)
        assert d.ctx.n_meshes == 2
        _, g = e.energy_and_grad(x)
        second = d.ctx.vert_mesh == 1
        g[second] = 0
        steps.append((d(x, g), d.cg_iterations[-1], second))
    (want, its_py, second), (got, its, _) = steps
    assert its == its_py > 1
    assert torch.equal(got[second], torch.zeros_like(got[second]))
    assert float((got - want).abs().max()) <= 1e-10 * float(want.abs().max())


def test_compiled_and_python_solves_reach_one_minimum(monkeypatch):
    e = _energy(True)
    x0 = _deformed(e, seed=3, scale=0.3)
    ends = []
    for compiled in (False, True):
        monkeypatch.setattr(optim, "_newton_pcg_kernel",
                            KERNEL if compiled else (lambda: None))
        opt, x = solve_from(e, x0, NewtonDirection(), local_solve=False)
        assert bool(opt.converged[0])
        assert float(torch.linalg.det(edge_matrices(x, e.tets)).min()) > 0
        ends.append(float(e(x)[0]))
    assert abs(ends[0] - ends[1]) < 1e-12 * abs(ends[0])


def test_float32_model_and_amg_keep_the_python_loop(monkeypatch):
    e = _energy(False)
    x = _deformed(e, seed=2)
    kernel = KERNEL()
    calls = []
    monkeypatch.setattr(optim, "_newton_pcg_kernel",
                        lambda: (lambda *a: calls.append(1) or kernel(*a)))
    for options, preconditioner in (({"model_dtype": torch.float32}, "auto"), ({}, "amg")):
        d = NewtonDirection(**options)
        y = x.clone().requires_grad_(True)
        FlipFreeGD([y], e.tets, d, energy=e, tol=1e-6, local_solve=False,
                   preconditioner=preconditioner)
        _, g = e.energy_and_grad(x)
        p = d(x, g)
        assert d.cg_iterations[-1] > 1 and float((g * p).sum()) < 0
    assert calls == []


def _kernel_args(n_fixed=0):
    """The raw kernel's arguments on the slab at a deformed start."""
    e = _energy(True)
    x = _deformed(e, seed=2)
    d = NewtonDirection()
    y = x.clone().requires_grad_(True)
    FlipFreeGD([y], e.tets, d, energy=e, tol=1e-6, local_solve=False)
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
