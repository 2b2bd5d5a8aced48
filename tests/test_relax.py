"""relax (symmetric Dirichlet alone) and its L-BFGS direction.

The direction is checked against a dense reference of the L-BFGS inverse Hessian with the
scaled initial metric; relax against the general energy path, for injectivity at every
iterate, the target energy and determinism.
"""
import numpy as np
import pytest
import torch

import torch_flatten as tf
from torch_flatten.energy import FlattenEnergy
from torch_flatten.flatten import _DirichletEnergy
from torch_flatten.metrics import tet_jacobians
from torch_flatten.optim import DirectionContext, LBFGSDirection
from torch_flatten.phantoms import curved_slab_mesh

SMALL = dict(semi_axes=(20.0, 12.0), half_thickness=5.0, spacing=5.0, layers=2, shape="flat")


@pytest.fixture(scope="module")
def slab():
    v, t, _ = curved_slab_mesh(**SMALL)
    return v, t


def twisted(v):
    """Injective but distorted: twisted 90 degrees about x and compressed to 80 %."""
    ang = (v[:, 0] - v[:, 0].min()) / np.ptp(v[:, 0]) * (np.pi / 2)
    y, z = v[:, 1], v[:, 2]
    return np.stack([0.8 * v[:, 0], np.cos(ang) * y - np.sin(ang) * z,
                     np.sin(ang) * y + np.cos(ang) * z], 1)


def min_det(x, tets):
    return float(np.linalg.det(tet_jacobians_edges(x, tets)).min())


def tet_jacobians_edges(x, tets):
    x = np.asarray(x, dtype=np.float64)
    return x[tets[:, 1:]] - x[tets[:, :1]]


def sd_energy(rest, x, tets):
    """Volume-weighted symmetric Dirichlet energy (minimum 6), in numpy."""
    j = tet_jacobians(rest, x, tets)
    vol = np.abs(np.linalg.det(tet_jacobians_edges(rest, tets)))
    d = (j ** 2).sum((1, 2)) + (np.linalg.inv(j) ** 2).sum((1, 2))
    return float((vol * d).sum() / vol.sum())


def _parts(v, t):
    mesh = tf.TetMesh(v, t)
    return mesh, {"rest": mesh.verts, "tets": mesh.tets, "tet_weight": mesh.normalized_volumes(),
                  "target": np.zeros(mesh.n_verts), "vert_weight": np.zeros(mesh.n_verts)}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_dirichlet_energy_equals_the_general_energy(slab, dtype):
    v, t = slab
    _, part = _parts(v, t)
    ref = FlattenEnergy.concatenate([part], dtype=dtype)
    ours = _DirichletEnergy.concatenate([part], dtype=dtype)
    x = torch.as_tensor(twisted(v), dtype=dtype)
    tol = 1e-13 if dtype == torch.float64 else 1e-6
    assert ours(x).dtype == torch.float64
    torch.testing.assert_close(ours(x), ref(x), rtol=tol, atol=0)
    (e1, g1), (e2, g2) = ours.energy_and_grad(x), ref.energy_and_grad(x)
    torch.testing.assert_close(e1, e2, rtol=tol, atol=0)
    torch.testing.assert_close(g1, g2, rtol=tol, atol=tol * float(g2.abs().max()))
    if dtype == torch.float32:
        # The Armijo reference (the gradient's energy) is the line search's own float64 sum.
        assert torch.equal(e1, ours(x))
    # An inverted tet makes the energy inf, as the line search needs.
    bad = x.clone()
    bad[t[0, 0]], bad[t[0, 1]] = x[t[0, 1]], x[t[0, 0]]
    assert torch.isinf(ours(bad)).all() and torch.isinf(ref(bad)).all()


def _dense_inverse_metric(d, n):
    """(n, n) P^{-1} of the direction's factorisation, column by column."""
    eye = np.eye(n)
    cols = [d.apply_inverse(torch.from_numpy(np.repeat(eye[:, [i]], 3, 1)))[:, 0].numpy()
            for i in range(n)]
    return np.stack(cols, 1)


def test_lbfgs_direction_matches_a_dense_reference(slab):
    v, t = slab
    mesh, part = _parts(v, t)
    energy = FlattenEnergy.concatenate([part])
    d = LBFGSDirection(memory=2)
    d.setup(DirectionContext(vert_mesh=energy.vert_mesh, n_meshes=1, laplacian=energy.laplacian(),
                             vert_weight=np.zeros(mesh.n_verts),
                             template_hessian=energy.template_hessian(), energy=energy))
    n = mesh.n_verts
    pinv = _dense_inverse_metric(d, n)
    gen = torch.Generator().manual_seed(0)
    x = energy.rest
    g = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    # No pair yet: the preconditioned gradient, H0 = P^{-1}.
    np.testing.assert_allclose(-d(x, g).numpy(), pinv @ g.numpy(), rtol=1e-10, atol=1e-12)
    pairs = []
    for _ in range(3):                    # three pairs, memory 2: the oldest is dropped
        s = torch.randn(n, 3, generator=gen, dtype=torch.float64)
        y = s + 0.3 * torch.randn(n, 3, generator=gen, dtype=torch.float64)   # s.y > 0
        d.update(s, y, torch.ones(1, dtype=torch.bool))
        g = g + y
        d(x, g)                           # stores the pair (P^{-1} y from P^{-1} g)
        pairs.append((s.numpy().ravel(), y.numpy().ravel()))
    pairs = pairs[-2:]
    big = np.kron(pinv, np.eye(3))        # P^{-1} on each coordinate of the (N*3,) field
    s_new, y_new = pairs[-1]
    gamma = (s_new @ y_new) / (y_new @ big @ y_new)
    h = gamma * big
    for s, y in pairs:                    # the BFGS update of the inverse Hessian
        rho = 1.0 / (s @ y)
        e = np.eye(len(s)) - rho * np.outer(s, y)
        h = e @ h @ e.T + rho * np.outer(s, s)
    w = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    got = -d(x, w).numpy().ravel()
    np.testing.assert_allclose(got, h @ w.numpy().ravel(), rtol=1e-9,
                               atol=1e-9 * np.abs(h @ w.numpy().ravel()).max())
    # The secant condition of the newest pair.
    yt = torch.from_numpy(y_new.reshape(n, 3).copy())
    np.testing.assert_allclose(-d(x, yt).numpy().ravel(), s_new, rtol=1e-8, atol=1e-9)


def test_lbfgs_skips_pairs_without_positive_curvature(slab):
    v, t = slab
    mesh, part = _parts(v, t)
    energy = FlattenEnergy.concatenate([part])
    d = LBFGSDirection()
    d.setup(DirectionContext(vert_mesh=energy.vert_mesh, n_meshes=1, laplacian=energy.laplacian(),
                             vert_weight=np.zeros(mesh.n_verts),
                             template_hessian=energy.template_hessian(), energy=energy))
    g = torch.ones(mesh.n_verts, 3, dtype=torch.float64)
    d(energy.rest, g)
    s = torch.ones_like(g)
    d.update(s, -s, torch.ones(1, dtype=torch.bool))          # s.y < 0
    d(energy.rest, g - s)
    d.update(s, s, torch.zeros(1, dtype=torch.bool))          # rejected by the line search
    d(energy.rest, g)
    assert d.pairs == [] and d.gamma is None


@pytest.mark.parametrize("method", ["lbfgs", "newton"])
def test_relax_reaches_the_target_injective_at_every_iterate(slab, method):
    v, t = slab
    start = twisted(v)
    e0 = sd_energy(v, start, t)
    dets, energies = [], []
    r = tf.relax(start, t, v, target_energy=6.001, tol=0.0, method=method, max_iter=200,
                 callback=lambda it, x, opt: (dets.append(min_det(x.numpy(), t)),
                                              energies.append(float(opt.history[-1]["energy"][0]))))
    assert r.converged and r.stop_reason == "target_energy"
    assert r.energy <= 6.001 < e0
    assert min(dets) > 0 and min_det(r.verts, t) > 0
    assert np.all(np.diff(energies) <= 0)
    # The reported energy is the map's, computed independently.
    assert abs(sd_energy(v, r.verts, t) - r.energy) < 1e-10


def test_relax_is_deterministic_and_tolerance_converged(slab):
    v, t = slab
    start = twisted(v)
    a = tf.relax(start, t, v, tol=1e-7, max_iter=500)
    b = tf.relax(start, t, v, tol=1e-7, max_iter=500)
    assert a.converged and a.stop_reason == "grad_norm" and a.grad_norm < 1e-7
    assert np.array_equal(a.verts, b.verts) and a.iterations == b.iterations
    assert abs(a.energy - 6.0) < 1e-6          # a rigid map of the flat slab


def test_relax_float32_reaches_the_target(slab):
    v, t = slab
    r = tf.relax(twisted(v), t, v, target_energy=6.01, tol=0.0, dtype=torch.float32,
                 max_iter=200)
    assert r.stop_reason == "target_energy" and r.energy <= 6.01
    assert min_det(r.verts, t) > 0
