"""torch_flatten.nn.Flatten: the implicit gradient of the converged flat map.

Gradients are checked against central finite differences of full re-solves (float64),
``torch.autograd.gradcheck`` on a box of six Kuhn tets, the layer's torch energy against
the solver's :class:`FlattenEnergy`, its frame against ``align.template_frame`` and its
output against :func:`flatten_mesh` up to the in-plane gauge.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_flatten import flatten_mesh
from torch_flatten.align import template_frame
from torch_flatten.energy import FlattenEnergy
from torch_flatten.errors import ArgumentError
from torch_flatten.mesh import TetMesh
from torch_flatten.nn import (Flatten, _System, _Topology, flatten_energy,
                              flatten_energy_gradient, template_frame_torch)
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten.template import FETAL, MATERNAL, template_targets

from test_mesh import cube_mesh

VS = 2.0


@pytest.fixture(scope="module")
def slab():
    """A bent elliptic slab: 105 vertices, 288 tets, truth labels."""
    v, t, truth = curved_slab_mesh(semi_axes=(20.0, 14.0), spacing=6.0, layers=2)
    return v, t, truth["labels"]


@pytest.fixture(scope="module")
def slab2():
    """A second, different slab (another topology) for the batch tests."""
    v, t, truth = curved_slab_mesh(semi_axes=(18.0, 12.0), spacing=6.0, layers=2,
                                   shape="wrap", radius=40.0)
    return v, t, truth["labels"]


def box():
    """Six Kuhn tets of one jittered, bent, anisotropic box; top fetal, bottom maternal."""
    g, t = cube_mesh(1)
    rng = np.random.default_rng(3)
    v = g * np.array([6.0, 4.0, 2.0]) + 0.3 * rng.standard_normal(g.shape)
    v[:, 2] += 0.05 * v[:, 0] ** 2
    labels = np.where(g[:, 2] > 0.5, FETAL, MATERNAL)
    return v, t, labels


def directional_fd(fn, x, d, eps=1e-5):
    with torch.no_grad():
        return (fn(x + eps * d) - fn(x - eps * d)) / (2 * eps)


def tet_volumes(y, tets):
    e = y[tets[:, 1:]] - y[tets[:, :1]]
    return torch.linalg.det(e) / 6.0


# ---- the pieces against independent implementations -------------------------------------
@pytest.mark.parametrize("fit_h", [False, True])
def test_torch_energy_is_the_solvers_energy(slab, fit_h):
    v, t, labels = slab
    mesh = TetMesh(v, t)
    sign = np.where(labels == FETAL, 1.0, np.where(labels == MATERNAL, -1.0, 0.0))
    h, lam = 7.0 / VS, 1.7
    target, weight = template_targets(labels, mesh.normalized_boundary_areas(), h)
    part = {"rest": mesh.verts / VS, "tets": mesh.tets,
            "tet_weight": lam * mesh.normalized_volumes(), "target": target, "vert_weight": weight, "fit_h": fit_h, "h0": h, "side_sign": sign}
    fe = FlattenEnergy.concatenate([part])
    top = _Topology(torch.tensor(mesh.tets), torch.tensor(mesh.boundary_faces), labels,
                    torch.as_tensor(sign), mesh.n_verts, None if fit_h else 7.0, None, VS)
    rng = np.random.default_rng(0)
    x = fe.rest + 0.02 * torch.as_tensor(rng.standard_normal(tuple(fe.rest.shape)))
    if fit_h:
        x[-1, 2] = 5.0
    # A rigid motion of the rest changes nothing: pass it unaligned and rotated.
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.linalg.det(q))
    rest = torch.as_tensor(mesh.verts / VS @ q.T + 3.0)
    h_arg = None if fit_h else torch.tensor(h, dtype=torch.float64)
    lam_t = torch.tensor(lam, dtype=torch.float64)
    xg = x.clone().requires_grad_(True)
    ours = flatten_energy(xg, rest, lam_t, top, h_arg)
    assert torch.allclose(ours, fe(x)[0], rtol=1e-12)
    # The analytic gradient (used for the mixed derivatives) is the autograd one.
    auto, = torch.autograd.grad(ours, xg)
    assert torch.allclose(flatten_energy_gradient(x, rest, lam_t, top, h_arg), auto,
                          rtol=1e-10, atol=1e-14)


def test_frame_is_align_template_frame(slab):
    v, t, labels = slab
    mesh = TetMesh(v, t)
    center, rot = template_frame(mesh, labels)
    sign = np.where(labels == FETAL, 1.0, np.where(labels == MATERNAL, -1.0, 0.0))
    top = _Topology(torch.tensor(mesh.tets), torch.tensor(mesh.boundary_faces), labels,
                    torch.as_tensor(sign), mesh.n_verts, 7.0, None, 1.0)
    c, r = template_frame_torch(torch.tensor(mesh.verts), top)
    assert np.allclose(c.numpy(), center, atol=1e-10)
    assert np.allclose(r.numpy(), rot, atol=1e-10)


def test_output_is_flatten_mesh_up_to_in_plane_motion(slab):
    v, t, labels = slab
    ref = flatten_mesh(v, t, labels=labels, voxel_size=VS, lam=1.3, tol=1e-8)
    out = Flatten(t, labels=labels, voxel_size=VS, lam=1.3)(torch.as_tensor(v))
    assert out.converged and out.grad_norm < 1e-11
    y = out.verts.numpy()
    # The reference stops at |g| < 1e-8, the layer polishes on: they agree to ~1e-6 mm.
    assert abs(float(out.h) - ref.h) < 1e-5
    assert np.allclose(y[:, 2], ref.verts[:, 2], atol=1e-5)
    d_ours = np.linalg.norm(y[:, None, :2] - y[None, :, :2], axis=-1)
    d_ref = np.linalg.norm(ref.verts[:, None, :2] - ref.verts[None, :, :2], axis=-1)
    assert np.abs(d_ours - d_ref).max() < 1e-5
    # The gauge: aligned to the rest in template axes (centred, same in-plane orientation).
    from torch_flatten.align import template_frame
    centre, rot = template_frame(TetMesh(v, t), labels)
    rest = (v - centre) @ rot.T
    m = np.bincount(t.ravel(), np.repeat(TetMesh(v, t).volumes() / 4, 4))
    assert np.allclose(m @ (y[:, :2] - rest[:, :2]) / m.sum(), 0.0, atol=1e-9)
    assert tet_volumes(out.verts, torch.as_tensor(t)).min() > 0


def test_implicit_gradient_solves_keep_the_exact_factor(slab, monkeypatch):
    """Its PCG solves go to cg_tol (1e-11): the layer keeps the LU factor up to the
    first-order threshold, below which Newton's inexact CG would already use AMG."""
    from torch_flatten import precondition as pc
    v, t, labels = slab
    layer = Flatten(t, labels=labels, voxel_size=VS)
    out = layer(torch.as_tensor(v))
    top = layer._tops[0]
    x = torch.cat([out.verts.double() / VS, torch.tensor([[0.0, 0.0, float(out.h) / VS]])])
    args = (x, torch.as_tensor(v) / VS, torch.tensor(1.0, dtype=torch.float64), top, "exact")
    monkeypatch.setattr(pc, "NEWTON_AMG_MIN_VERTS", 10)
    assert _System(*args).direction.preconditioner.name == "lu"
    monkeypatch.setattr(pc, "AMG_MIN_VERTS", 10)
    assert _System(*args).direction.preconditioner.name == "amg"


def test_exact_hessian_is_autograd_hessian_and_kills_the_gauge(slab):
    v, t, labels = slab
    layer = Flatten(t, labels=labels, voxel_size=VS)
    out = layer(torch.as_tensor(v))
    top = layer._tops[0]
    # Recover the solver-gauge minimiser: the output is one, up to in-plane motion.
    x = torch.cat([out.verts.double() / VS, torch.tensor([[0.0, 0.0, float(out.h) / VS]])])
    rest = torch.as_tensor(v) / VS
    lam = torch.tensor(1.0, dtype=torch.float64)
    exact = _System(x, rest, lam, top, "exact")
    auto = _System(x, rest, lam, top, "autograd")
    g = torch.Generator().manual_seed(0)
    p = torch.randn(x.shape, generator=g, dtype=torch.float64)
    he, ha = exact.hvp(p), auto.hvp(p)
    assert torch.allclose(he, ha, rtol=1e-9, atol=1e-12 * float(ha.abs().max()))
    n = top.n_verts
    rot = torch.zeros_like(x)
    rot[:n, 0], rot[:n, 1] = -x[:n, 1], x[:n, 0]
    shift = torch.zeros_like(x)
    shift[:n, 0] = 1.0
    scale = float(he.norm() / p.norm()) * float(rot.norm())
    assert float(exact.hvp(rot).norm()) < 1e-8 * scale
    assert float(exact.hvp(shift).norm()) < 1e-10 * scale


# ---- gradients against finite differences of full re-solves ------------------------------
@pytest.mark.parametrize("h", [7.0, None])
def test_gradient_matches_finite_differences(slab, h):
    v, t, labels = slab
    tets = torch.as_tensor(t)
    layer = Flatten(t, labels=labels, h=h, voxel_size=VS)

    def loss(x):
        out = layer(x)
        y = out.verts
        # Gauge-invariant (heights, flat tet volumes, h) and not (in-plane positions).
        return ((y[:, 2] ** 2).sum() + 30.0 * (tet_volumes(y, tets) ** 2).sum()
                + 3.0 * out.h + 0.01 * (y[:, 0] * torch.arange(len(y))).sum())

    x = torch.as_tensor(v).clone().requires_grad_(True)
    loss(x).backward()
    d = torch.randn(x.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    fd = float(directional_fd(loss, x.detach(), d))
    an = float((x.grad * d).sum())
    assert abs(an - fd) <= 1e-4 * abs(fd), (an, fd)


def test_lambda_gradient_matches_finite_differences(slab):
    v, t, labels = slab
    layer = Flatten(t, labels=labels, voxel_size=VS)
    x = torch.as_tensor(v)

    def loss(lam):
        out = layer(x, lam=lam)
        return (out.verts[:, 2] ** 3).sum() + out.h

    lam = torch.tensor(0.8, dtype=torch.float64, requires_grad=True)
    loss(lam).backward()
    fd = float(directional_fd(loss, lam.detach(), torch.tensor(1.0, dtype=torch.float64), 1e-5))
    assert abs(float(lam.grad) - fd) <= 1e-4 * abs(fd), (float(lam.grad), fd)


@pytest.mark.parametrize("fast", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_gradcheck_on_six_tets(fast):
    # Every output coordinate (the gauge makes x, y functions of the rest) and the fitted h.
    v, t, labels = box()
    layer = Flatten(t, labels=labels, voxel_size=1.0, lam=0.7)

    def fn(x):
        out = layer(x)
        return out.verts, out.h

    x = torch.as_tensor(v).clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=fast)


# ---- batches, determinism and refusals ---------------------------------------------------
def test_batch_is_per_mesh(slab, slab2):
    meshes = [slab, slab2]
    batched = Flatten([m[1] for m in meshes], labels=[m[2] for m in meshes], voxel_size=VS)
    xs = [torch.as_tensor(m[0]).clone().requires_grad_(True) for m in meshes]
    lam = torch.tensor([0.9, 1.4], dtype=torch.float64, requires_grad=True)
    outs = batched(xs, lam=lam)
    sum(((o.verts[:, 2] ** 2).sum() + o.h) for o in outs).backward()
    for b, (v, t, labels) in enumerate(meshes):
        single = Flatten(t, labels=labels, voxel_size=VS)
        x = torch.as_tensor(v).clone().requires_grad_(True)
        lb = lam.detach()[b].clone().requires_grad_(True)
        out = single(x, lam=lb)
        ((out.verts[:, 2] ** 2).sum() + out.h).backward()
        assert torch.allclose(outs[b].verts, out.verts, atol=1e-9)
        assert torch.allclose(xs[b].grad, x.grad, rtol=1e-7, atol=1e-9)
        assert torch.allclose(lam.grad[b], lb.grad, rtol=1e-7)


def test_same_input_same_output(slab):
    v, t, labels = slab
    a = Flatten(t, labels=labels)(torch.as_tensor(v)).verts
    b = Flatten(t, labels=labels)(torch.as_tensor(v)).verts
    assert torch.equal(a, b)


def test_labels_are_computed_once_from_the_first_input(slab):
    v, t, _ = slab
    layer = Flatten(t, voxel_size=VS, h=7.0)
    x = torch.as_tensor(v)
    assert layer.labels() is None
    layer(x)
    first = layer.labels()
    assert (first == FETAL).any() and (first == MATERNAL).any()
    layer(x * 1.1)
    assert np.array_equal(layer.labels(), first)


def test_bad_input_is_refused(slab):
    v, t, labels = slab
    x = torch.as_tensor(v)
    layer = Flatten(t, labels=labels)
    with pytest.raises(ArgumentError, match="verts: must have shape"):
        layer(x[:, :2])
    bad = x.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ArgumentError, match="NaN"):
        layer(bad)
    with pytest.raises(ArgumentError, match="lam"):
        layer(x, lam=-1.0)
    with pytest.raises(ArgumentError, match="lam"):
        layer(x, lam=torch.tensor([1.0, 2.0]))
    with pytest.raises(ArgumentError, match="verts: must be an"):
        layer(v)
    with pytest.raises(ArgumentError, match="float32 or float64"):
        layer(x.to(torch.int64))
    with pytest.raises(ArgumentError, match="hessian"):
        Flatten(t, hessian="newton")
    with pytest.raises(ArgumentError, match="tets"):
        Flatten(t[:, :3])
    with pytest.raises(ArgumentError, match="lam"):
        Flatten(t, lam=0.0)
    two = Flatten([t, t], labels=[labels, labels])
    with pytest.raises(ArgumentError, match="one position tensor per mesh"):
        two([x])
    with pytest.raises(ArgumentError, match="labels"):
        Flatten([t, t], labels=[labels])
    extra = torch.cat([x, torch.zeros(1, 3, dtype=x.dtype)])
    with pytest.raises(ArgumentError, match="used by no tet"):
        Flatten(t, labels=np.append(labels, 0))(extra)
    layer(x)
    with pytest.raises(ArgumentError, match="must have 105 vertices"):
        layer(x[:50])


def test_shapes_of_one_mesh_batch_like_single_calls():
    v, t, labels = box()
    layer = Flatten(t, labels=labels, lam=0.7)
    x = torch.stack([torch.as_tensor(v), torch.as_tensor(v) * 1.1]).requires_grad_(True)
    outs = layer(x)                                   # (B, N, 3): one topology, two shapes
    sum((o.verts[:, 2] ** 2).sum() for o in outs).backward()
    for b in range(2):
        xb = x.detach()[b].clone().requires_grad_(True)
        out = layer(xb)
        (out.verts[:, 2] ** 2).sum().backward()
        assert torch.allclose(outs[b].verts, out.verts, atol=1e-10)
        assert torch.allclose(x.grad[b], xb.grad, rtol=1e-8, atol=1e-10)


def test_an_unpolished_map_is_flagged_not_passed_off():
    v, t, labels = box()
    x = torch.as_tensor(v)
    with pytest.warns(RuntimeWarning, match="not exact"):
        out = Flatten(t, labels=labels, polish_tol=1e-30, polish_steps=1)(x)
    assert not out.converged and out.grad_norm > 1e-30
    with pytest.raises(RuntimeError, match="polish_tol"):
        Flatten(t, labels=labels, polish_tol=1e-30, polish_steps=1, strict=True)(x)
